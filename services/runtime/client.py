"""The edge that talks to the dialog chain: starts dialogs, waits for system acts,
reports outcomes. It keeps only the latest state of its open sessions (DESIGN.md)."""
from __future__ import annotations

import queue
import sys
import threading
import time
from collections.abc import Callable

import msgpack

from schemas.codec import DecodeError, decode_envelope, encode
from schemas.messages import BusError, Committed, DialogState, ModelVersion, Outcome, SystemAct, UserTurn
from services.runtime.bus import Bus


class DialogTimeout(TimeoutError):
    pass


class NotCommitted(DialogTimeout):
    """The dialog ended (its outcome stands) but no trainer stored its labels in time."""

    def __init__(self, message: str, outcome: Outcome):
        super().__init__(message)
        self.outcome = outcome


TRAINER_TIMEOUT_S = 600.0  # how long a stalled trainer is waited for before an experiment gives up
NOTICE_S = 10.0  # while waiting that long, say so this often


class DialogFailed(RuntimeError):
    """A service reported an error on this dialog's message (its BusError): no act will come."""

    def __init__(self, error: BusError):
        super().__init__(f"the {error.service} service {error.error}")
        self.error = error


class DialogClient:
    """`trainer_timeout`: how long report and barrier waits last by default; `on_wait(what, waited_s,
    timeout_s)` hears of a wait longer than NOTICE_S, every NOTICE_S (default: a line on stderr)."""

    def __init__(self, bus: Bus, ns: str, trainer_timeout: float = TRAINER_TIMEOUT_S,
                 on_wait: Callable[[str, float, float], None] | None = None):
        self.bus = bus
        self.ns = ns
        self.trainer_timeout = trainer_timeout
        self.on_wait = on_wait or self._say_waiting
        self._noticed = 0.0  # when a wait was last reported (one line per NOTICE_S for all waiters)
        self._lock = threading.Lock()
        self._inboxes: dict[str, queue.Queue] = {}
        self.rejected = 0
        self._versions: dict[tuple[str, str], ModelVersion] = {}  # (barrier batch, model name) -> the version answering it
        self._changed = threading.Condition(self._lock)  # a model version or a commit arrived
        self._committed: set[str] = set()  # sessions whose labels the trainer stored
        self._undeclare = [bus.subscribe(f"opal/{ns}/dialog/*/system", self._on_act),
                           bus.subscribe(f"opal/{ns}/models/**", self._on_model),
                           bus.subscribe(f"opal/{ns}/trainer/committed/*", self._on_committed),
                           bus.subscribe(f"opal/{ns}/errors", self._on_error)]

    def _decoded(self, payload: bytes):
        """The message, or None for bytes that are not one (counted as rejected) and for a replayed
        one (`opal replay play --into-live`: a recorded dialog, not an answer to this client)."""
        try:
            envelope = decode_envelope(payload)
        except DecodeError:
            self.rejected += 1
            return None
        return None if envelope.replayed else envelope.message

    def _on_committed(self, key: str, payload: bytes) -> None:
        committed = self._decoded(payload)
        if isinstance(committed, Committed):
            with self._changed:
                self._committed.add(committed.session)
                self._changed.notify_all()

    def _on_model(self, key: str, payload: bytes) -> None:
        announced = self._decoded(payload)
        if isinstance(announced, ModelVersion) and announced.barrier is not None:
            with self._changed:
                self._versions[(announced.barrier, announced.name)] = announced
                self._changed.notify_all()

    def _on_act(self, key: str, payload: bytes) -> None:
        session = key.split("/")[-2]
        with self._lock:
            inbox = self._inboxes.get(session)
        if inbox is None:
            return  # another client's session
        act = self._decoded(payload)
        if act is not None:
            inbox.put(act)

    def _on_error(self, key: str, payload: bytes) -> None:
        """A service's error about an open session's message ends that session's wait at once."""
        error = self._decoded(payload)
        if not isinstance(error, BusError):
            return
        parts = error.source_key.split("/")
        if len(parts) < 5 or parts[2] != "dialog":
            return
        with self._lock:
            inbox = self._inboxes.get(parts[3])
        if inbox is not None:
            inbox.put(error)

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
        if isinstance(act, BusError):
            raise DialogFailed(act)
        if not isinstance(act, SystemAct):
            raise DecodeError("type", f"expected SystemAct, got {type(act).__name__}")
        return act

    @staticmethod
    def _say_waiting(what: str, waited_s: float, timeout_s: float) -> None:
        print(f"waiting for the trainer: {what}, {waited_s:.0f} s so far (giving up after {timeout_s:.0f} s)",
              file=sys.stderr, flush=True)

    def report(self, outcome: Outcome, timeout: float | None = None, resend_s: float = 2.0) -> None:
        """Publish the outcome and wait until the trainer has committed its labels, re-sending
        it (labels deduplicate) while no trainer answers, e.g. during a restart or a stall.
        NotCommitted (with the outcome) after `timeout` (default: trainer_timeout)."""
        session = outcome.state.session
        timeout = self.trainer_timeout if timeout is None else timeout
        with self._changed:
            try:
                self._resend_until(lambda: session in self._committed,
                                   lambda: self.bus.publish(outcome.key(self.ns), encode(outcome)), resend_s,
                                   timeout, f"the labels of {session} are not committed",
                                   f"no trainer committed the labels of {session} within {timeout:.0f}s")
            except DialogTimeout as exc:
                raise NotCommitted(str(exc), outcome) from None
            self._committed.discard(session)

    def _resend_until(self, done: Callable[[], bool], publish: Callable[[], None], resend_s: float,
                      timeout: float, waiting: str, failure: str) -> None:
        """Publish, and again every `resend_s` (not on every wake-up: every commit and model
        announcement wakes every waiter) until `done()`; a long wait is reported (on_wait).
        Called holding `self._changed`."""
        sent = -float("inf")
        started = time.monotonic()
        deadline = started + timeout
        while not done():
            now = time.monotonic()
            if now > deadline:
                raise DialogTimeout(failure)
            if now - started >= NOTICE_S and now - self._noticed >= NOTICE_S:
                self._noticed = now
                self.on_wait(waiting, now - started, timeout)
            if now - sent >= resend_s:
                publish()
                sent = now
            self._changed.wait(timeout=max(0.0, min(sent + resend_s, deadline, now + NOTICE_S) - now))

    def await_versions(self, request, batch: str, expected: dict[str, list[str]], timeout: float | None = None
                       ) -> dict[str, ModelVersion]:
        """Publish `request` (again after a while, in case a trainer restarted) until the trainer
        announces a version of each expected model answering `batch`, then wait until every live
        instance of the services listed for it uses that version (default timeout: trainer_timeout)."""
        timeout = self.trainer_timeout if timeout is None else timeout
        deadline = time.monotonic() + timeout
        with self._changed:
            self._resend_until(lambda: all((batch, name) in self._versions for name in expected),
                               lambda: self.bus.publish(request.key(self.ns), encode(request)), 5.0, timeout,
                               f"no model version for barrier {batch} yet",
                               f"no model version for barrier {batch} within {timeout:.0f}s")
            announced = {name: self._versions.pop((batch, name)) for name in expected}
        for name, services in expected.items():
            for service in services:
                while not self._service_uses(announced[name], service):
                    if time.monotonic() > deadline:
                        raise DialogTimeout(f"{service} did not switch to {name} v{announced[name].version}")
                    time.sleep(0.005)
        return announced

    def _service_uses(self, announced: ModelVersion, service: str) -> bool:
        replies = self.bus.query(f"opal/{self.ns}/health/{service}/*", timeout=2.0)
        versions = [msgpack.unpackb(payload).get("models", {}).get(announced.name, 0) for _, payload in replies]
        return bool(versions) and min(versions) >= announced.version

    def shutdown(self) -> None:
        for undeclare in self._undeclare:
            undeclare()
