"""The edge that talks to the dialog chain: starts dialogs, waits for system acts,
reports outcomes. It keeps only the latest state of its open sessions (DESIGN.md)."""
from __future__ import annotations

import queue
import threading

from schemas.codec import DecodeError, decode, encode
from schemas.messages import DialogState, Outcome, SystemAct, UserTurn
from services.runtime.bus import Bus


class DialogTimeout(TimeoutError):
    pass


class DialogClient:
    def __init__(self, bus: Bus, ns: str):
        self.bus = bus
        self.ns = ns
        self._lock = threading.Lock()
        self._inboxes: dict[str, queue.Queue] = {}
        self.rejected = 0
        self._undeclare = bus.subscribe(f"opal/{ns}/dialog/*/system", self._on_act)

    def _on_act(self, key: str, payload: bytes) -> None:
        session = key.split("/")[-2]
        with self._lock:
            inbox = self._inboxes.get(session)
        if inbox is None:
            return  # another client's session
        try:
            inbox.put(decode(payload))
        except DecodeError:
            self.rejected += 1

    def open(self, session: str) -> None:
        with self._lock:
            self._inboxes[session] = queue.Queue()

    def close(self, session: str) -> None:
        with self._lock:
            self._inboxes.pop(session, None)

    def say(self, state: DialogState, text: str) -> None:
        turn = UserTurn(state=state, text=text)
        self.bus.publish(turn.key(self.ns), encode(turn))

    def wait_act(self, session: str, timeout: float) -> SystemAct:
        with self._lock:
            inbox = self._inboxes[session]
        try:
            act = inbox.get(timeout=timeout)
        except queue.Empty:
            raise DialogTimeout(f"no system act for session {session} within {timeout:.0f}s") from None
        if not isinstance(act, SystemAct):
            raise DecodeError("type", f"expected SystemAct, got {type(act).__name__}")
        return act

    def report(self, outcome: Outcome) -> None:
        self.bus.publish(outcome.key(self.ns), encode(outcome))

    def shutdown(self) -> None:
        self._undeclare()
