"""The service base: liveliness, health, a worker thread, error events, clean shutdown.

Zenoh callbacks only enqueue `(key, bytes)`; one worker thread per service decodes,
validates and handles messages in arrival order, so a model swap (a ModelVersion
message) always lands between two turns. Bad input is answered with a `BusError`
on `opal/<ns>/errors` and counted; the service never dies of it.
"""
from __future__ import annotations

import argparse
import logging
import math
import os
import queue
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import msgpack

from schemas.codec import Checked, DecodeError, check_envelope, decode_envelope, encode
from schemas.messages import BusError, Handoff, ModelVersion
from services.runtime.bus import Bus
from services.runtime.settings import Settings

log = logging.getLogger("opal")

Handler = Callable[[Any, str], None]
RAW = object()  # route marker: the handler gets the undecoded bytes (the recorder keeps even bad input)
CALL = object()  # inbox marker: work handed to the worker (`call_soon`)
REPEAT_QUIET_S = 5.0  # a handler failing alike on one key (a full disk fails every Label) is reported once per this


class Service:
    """Subclasses set `name`, register handlers with `on(...)` in `setup()`, and publish with `emit`."""

    name = "service"
    bus_identity: str | None = None  # who it is on the bus (credentials, ACL), when not its name
    handoff_timeout_s = 3.0  # a Handoff whose other instance is not live by then is dropped (a forgery)

    def __init__(self, bus: Bus, settings: Settings, instance: str | None = None, standby: bool = False):
        self.bus = bus
        self.settings = settings
        self.ns = settings.ns
        self.instance = instance or f"{socket.gethostname()}-{os.getpid()}"
        self.started = time.time()
        self.errors = 0
        self.quieted = 0  # repeats of a failure left unpublished (REPEAT_QUIET_S)
        self._failed_at: dict[tuple[str, str], float] = {}
        self.handled = 0
        self.payload = b""  # the wire bytes of the message being handled (a handler that keeps it keeps these)
        self.source = ""  # and who published it ("<service>/<instance>", "" unknown)
        self.checked: Checked | DecodeError | None = None  # a RAW route's message, as checked
        self.models: dict[str, int] = {}  # model name -> version in use (shown by `opal status`)
        self.skipped = 0  # messages left to the other instance during a live swap
        self.replayed = 0  # messages `opal replay play --into-live` marked as replayed: never answered
        # live swap: this instance handles owned messages published in [active_from, active_until)
        self.active_from_ns = math.inf if standby else -math.inf
        self.active_until_ns = math.inf
        # a Handoff not yet confirmed (its other instance seen live): (handoff, previous window, deadline);
        # messages it would make this instance skip wait in _deferred meanwhile
        self._pending_handoff: tuple[Handoff, tuple[float, float], float] | None = None
        self._deferred: list[tuple] = []
        self._handoff_lock = threading.Lock()
        self._next_handoff_check = 0.0
        self._routes: list[tuple[str, Any, Handler, bool]] = []
        self._queryables: list[tuple[str, Callable[[str, bytes], bytes]]] = []
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()  # C: a put costs a tenth of queue.Queue's
        self._stop = threading.Event()
        self._undeclare: list[Callable[[], None]] = []
        self._worker = threading.Thread(target=self._work, name=f"{self.name}-worker", daemon=True)

    # -- for subclasses -------------------------------------------------------
    def setup(self) -> None:
        """Load models/data and register routes; runs before the service is announced live."""

    def on(self, key_suffix: str, message_type: Any, handler: Handler, shared: bool = False) -> None:
        """Route `opal/<ns>/<key_suffix>` messages of `message_type` (None: any type; RAW: bytes) to handler.

        A shared route is handled by every instance (model updates); the others by the one
        instance that owns the message's publish time during a live swap."""
        self._routes.append((f"opal/{self.ns}/{key_suffix}", message_type, handler, shared))

    def serve(self, key_suffix: str, handler: Callable[[str, bytes], bytes]) -> None:
        """Answer queries on `opal/<ns>/<key_suffix>`: handler(query key, payload) -> reply bytes.
        It runs on the transport's thread: keep it short (no bus calls)."""
        self._queryables.append((f"opal/{self.ns}/{key_suffix}", handler))

    def on_models(self, handler: Callable[[ModelVersion], None]) -> None:
        self.on("models/**", ModelVersion, lambda msg, key: handler(msg), shared=True)

    def call_soon(self, key: str, work: Callable[[], None]) -> None:
        """Run `work` on the worker thread, in order with the messages (e.g. a model fetched in the
        background is swapped in between two turns); its failure is a BusError about `key`."""
        self._inbox.put((key, b"", CALL, work, True, time.time_ns()))

    def emit(self, message: Any) -> None:
        self.bus.publish(message.key(self.ns), encode(message, source=f"{self.name}/{self.instance}"), reliable=True)

    def owns(self, published_ns: float) -> bool:
        return self.active_from_ns <= published_ns < self.active_until_ns

    def health(self) -> dict:
        def stamp(value: float) -> int | None:
            return None if math.isinf(value) else int(value)
        return {"service": self.name, "instance": self.instance, "pid": os.getpid(),
                "host": socket.gethostname(), "uptime_s": round(time.time() - self.started, 3),
                "models": dict(self.models), "handled": self.handled, "errors": self.errors, "quieted": self.quieted,
                "skipped": self.skipped, "replayed": self.replayed, "inbox": self._inbox.qsize(), "standby": self.active_from_ns == math.inf,
                "handoff_pending": self._pending_handoff is not None,
                "active_from_ns": stamp(self.active_from_ns), "active_until_ns": stamp(self.active_until_ns)}

    # -- lifecycle ------------------------------------------------------------
    def start(self) -> None:
        self.setup()
        self._worker.start()
        for key_expr, message_type, handler, shared in self._routes:
            self._undeclare.append(self.bus.subscribe(
                key_expr, lambda key, payload, t=message_type, h=handler, s=shared: self._inbox.put(
                    (key, payload, t, h, s, time.time_ns()))))
        # applied at once, not queued: the handoff must be in force before its time comes
        self._undeclare.append(self.bus.subscribe(f"opal/{self.ns}/control/{self.name}", self._on_handoff))
        self._undeclare.append(self.bus.declare_queryable(
            f"opal/{self.ns}/health/{self.name}/{self.instance}", self._answer_health))
        for key, handler in self._queryables:
            self._undeclare.append(self.bus.declare_queryable(key, handler))
        # announced last: live means subscribed, warm and answering health
        self._undeclare.append(self.bus.declare_liveliness(f"opal/{self.ns}/alive/{self.name}/{self.instance}"))
        log.info("%s %s live in ns %s", self.name, self.instance, self.ns)

    def _on_handoff(self, key: str, payload: bytes) -> None:
        try:
            handoff = decode_envelope(payload).message
        except DecodeError:
            return  # counted and reported by no one: control keys carry only Handoffs
        if not isinstance(handoff, Handoff) or handoff.service != self.name or \
                self.instance not in (handoff.new_instance, handoff.old_instance):
            return
        with self._handoff_lock:
            previous = (self.active_from_ns, self.active_until_ns)
            if self._pending_handoff is not None:  # superseded: the earlier one's window is the one to restore
                previous = self._pending_handoff[1]
            self._pending_handoff = (handoff, previous, time.monotonic() + self.handoff_timeout_s)
            if handoff.new_instance == self.instance:
                self.active_from_ns = handoff.at_ns
            else:
                self.active_until_ns = handoff.at_ns
        log.info("%s %s: handoff at %d (%s -> %s)", self.name, self.instance, handoff.at_ns,
                 handoff.old_instance, handoff.new_instance)

    def _check_handoff(self) -> None:
        """On the worker: confirm a pending Handoff once the other instance it names is live, or drop
        it (one BusError, the previous window back, deferred messages handled) after the timeout."""
        with self._handoff_lock:
            pending = self._pending_handoff
        if pending is None:
            return
        handoff, previous, deadline = pending
        other = handoff.old_instance if handoff.new_instance == self.instance else handoff.new_instance
        live = bool(self.bus.alive(f"opal/{self.ns}/alive/{self.name}/{other}", timeout=1.0)) if other else False
        with self._handoff_lock:
            if self._pending_handoff is not pending:
                return  # a newer Handoff arrived meanwhile
            if not live and time.monotonic() < deadline:
                return
            self._pending_handoff = None
            deferred, self._deferred = self._deferred, []
            if live:
                self.skipped += len(deferred)
                return
            self.active_from_ns, self.active_until_ns = previous
        self.report_error(handoff.key(self.ns), f"dropped: Handoff {handoff.old_instance} -> {handoff.new_instance}: "
                                                f"{other} not live within {self.handoff_timeout_s:.0f}s")
        for item in deferred:
            self._handle(*item)

    def stop(self) -> None:
        for undeclare in reversed(self._undeclare):
            undeclare()
        self._undeclare.clear()
        deadline = time.monotonic() + 5.0  # finish what was already received
        while not self._inbox.empty() and time.monotonic() < deadline and self._worker.is_alive():
            time.sleep(0.01)
        self._stop.set()
        if self._worker.is_alive():
            self._worker.join(timeout=10)
        self.teardown()

    def teardown(self) -> None:
        """Release resources after the worker stopped (e.g. finish files)."""

    def idle(self) -> None:
        """Called by the worker about every 0.2 s when no message is waiting."""

    def _answer_health(self, key: str, payload: bytes) -> bytes:
        return msgpack.packb(self.health())

    def _work(self) -> None:
        while not self._stop.is_set():
            if self._pending_handoff is not None and time.monotonic() >= self._next_handoff_check:
                self._next_handoff_check = time.monotonic() + 0.1  # a liveliness query per 0.1 s at most
                self._guarded("handoff", self._check_handoff)
            try:
                item = self._inbox.get(timeout=0.2)
            except queue.Empty:
                self._guarded("idle", self.idle)
                continue
            self._handle(*item)

    def _handle(self, key: str, payload: bytes, message_type, handler: Handler, shared: bool, received_ns: int) -> None:
        if message_type is CALL:
            self._guarded(key, handler)
            return
        try:  # a RAW route's handler gets the bytes: they are checked, not built into a message
            envelope = check_envelope(payload) if message_type is RAW else decode_envelope(payload)
        except DecodeError as exc:
            envelope = exc
        published_ns = envelope.sent_ns if not isinstance(envelope, DecodeError) else received_ns
        if message_type is not RAW and not isinstance(envelope, DecodeError) and envelope.replayed:
            self.replayed += 1  # a recorded dialog played again: answering it would re-enter the pipeline
            return
        if not shared and not self.owns(published_ns):
            with self._handoff_lock:
                if self._pending_handoff is not None:  # handled after all if the Handoff is dropped
                    self._deferred.append((key, payload, message_type, handler, shared, received_ns))
                    return
            self.skipped += 1
            return
        if message_type is RAW:
            self.handled += 1
            self.checked = envelope  # what the check found (or the DecodeError), so the handler need not check again
            self._guarded(key, lambda: handler(payload, key))
            return
        if isinstance(envelope, DecodeError):
            self.report_error(key, f"rejected: {envelope}")
            return
        message = envelope.message
        if message_type is not None and not isinstance(message, message_type):
            self.report_error(key, f"rejected: type: expected {message_type.KIND} on {key}, got {type(message).KIND}")
            return
        self.handled += 1
        self.payload, self.source = payload, envelope.source
        self._guarded(key, lambda: handler(message, key))

    def _guarded(self, key: str, work: Callable[[], None]) -> None:
        try:
            work()
        except Exception as exc:  # a bug or bad data in one message must not stop the service
            log.exception("%s failed on %s", self.name, key)
            self.report_error(key, f"failed: {type(exc).__name__}: {exc}")

    def report_error(self, key: str, error: str, quiet: bool = False) -> None:
        """Publish a BusError about `key`; `quiet`: only count it (the caller knows it repeats one
        already reported)."""
        self.errors += 1
        if quiet:
            self.quieted += 1
            return
        if error.startswith("failed:"):  # rejected input is always reported: each message is the sender's to fix
            now = time.monotonic()
            if now - self._failed_at.get((key, error), -math.inf) < REPEAT_QUIET_S:
                self.quieted += 1
                return
            if len(self._failed_at) > 1024:  # per-session keys: don't grow without bound
                self._failed_at.clear()
            self._failed_at[(key, error)] = now
        log.warning("%s: %s: %s", self.name, key, error)
        try:
            self.emit(BusError(service=self.name, instance=self.instance, source_key=key,
                               error=error[:2000], count=self.errors))
        except Exception:
            log.exception("could not publish BusError")


def run_service(service_class: type[Service], argv: list[str] | None = None) -> None:
    """Entry point of a service process: parse settings, open Zenoh, serve until SIGTERM/SIGINT."""
    from services.runtime.zenoh_bus import ZenohBus

    parser = argparse.ArgumentParser(prog=f"opal run {service_class.name}",
                                     description=f"Run the {service_class.name} service in the foreground.")
    Settings.add_arguments(parser)
    parser.add_argument("--instance", default=None, help="instance id (default: <host>-<pid>)")
    parser.add_argument("--exit-with-parent", action="store_true",
                        help="stop when the parent process (the supervisor) goes away")
    parser.add_argument("--standby", action="store_true",
                        help="start warm but handle nothing until a Handoff names this instance (live swap)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=os.environ.get("OPAL_LOG", "INFO"),
                        format=f"%(asctime)s {service_class.name} %(levelname)s %(message)s")
    settings = Settings.from_args(args)
    from services.runtime.supervisor import RunDirUnusable, check_run_dir
    try:
        check_run_dir(settings.run_dir)
    except RunDirUnusable as exc:
        print(f"opal run {service_class.name}: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    stop = threading.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: stop.set())
    parent = os.getppid()
    bus = ZenohBus(settings.config, "client", settings.endpoint, identity=service_class.bus_identity or service_class.name)
    service = service_class(bus, settings, args.instance, standby=args.standby)
    try:
        service.start()
        while not stop.wait(0.5):
            if args.exit_with_parent and os.getppid() != parent:
                log.warning("parent %d went away: stopping", parent)
                break
    finally:
        service.stop()
        bus.close()
        log.info("%s %s stopped", service.name, service.instance)
