"""Actions out: the edge hands a command dialog's executed goal to an executor and waits for what it did.

When a dialog executes a goal, `Actions.perform` publishes an `Action` on `opal/<ns>/actions/<session>`
and waits up to `timeout` for the `ActionResult` on `opal/<ns>/actions/<session>/result`. An executor is
any process that joins as the `executor` identity, declares a liveliness token under
`opal/<ns>/alive/executor/`, takes Actions and answers each (examples/office_executor.py simulates the
office). With no executor live, nothing is published and nothing waits: the dialog ends as before.
The result goes into the dialog's Outcome, so the recorder logs it and the trainer keeps it.
"""
from __future__ import annotations

import queue
import threading

from schemas.codec import DecodeError, decode_envelope, encode
from schemas.messages import Action, ActionResult, CommandAct
from services.runtime.bus import Bus

EXECUTOR_TIMEOUT_S = 30.0


class Actions:
    def __init__(self, bus: Bus, ns: str, timeout: float = EXECUTOR_TIMEOUT_S):
        self.bus, self.ns, self.timeout = bus, ns, timeout
        self._waiting: dict[str, queue.Queue] = {}
        self._lock = threading.Lock()
        self._undeclare = bus.subscribe(f"opal/{ns}/actions/*/result", self._on_result)

    def _on_result(self, key: str, payload: bytes) -> None:
        try:
            result = decode_envelope(payload).message
        except DecodeError:
            return  # an executor's bad bytes: the wait ends by its timeout, which says so
        if not isinstance(result, ActionResult) or key.split("/")[-2] != result.session:
            return
        with self._lock:
            waiting = self._waiting.get(result.session)
        if waiting is not None:
            waiting.put(result)

    def executors(self) -> list[str]:
        """The live executors' instance names."""
        return [key.rsplit("/", 1)[-1] for key in self.bus.alive(f"opal/{self.ns}/alive/executor/*", timeout=1.0)]

    def perform(self, session: str, act: CommandAct, speaker: str = "") -> ActionResult | None:
        """The executor's result for the executed goal `act` (a failure naming the timeout if none
        came in time), or None when no executor is live."""
        if act.kind != "execute" or not self.executors():
            return None
        waiting: queue.Queue = queue.Queue()
        with self._lock:
            self._waiting[session] = waiting
        try:
            action = Action(session=session, action=act.action, args=dict(act.args), speaker=speaker)
            self.bus.publish(action.key(self.ns), encode(action))
            try:
                return waiting.get(timeout=self.timeout)
            except queue.Empty:
                return ActionResult(session=session, success=False,
                                    reason=f"no executor reported back within {self.timeout:g} s")
        finally:
            with self._lock:
                self._waiting.pop(session, None)

    def close(self) -> None:
        self._undeclare()
