"""The Zenoh transport of the `Bus` (with `config.py`, the only code that imports zenoh)."""
from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable

import zenoh

from services.runtime.bus import Bus, LivelinessHandler, QueryHandler, SampleHandler
from services.runtime.config import zenoh_config
from services.runtime.supervisor import endpoint_in_use


class BusUnreachable(ConnectionError):
    pass


def _listening(endpoint: str) -> bool:
    try:
        return endpoint_in_use(endpoint)
    except (ValueError, OSError):
        return False


def open_session(make_config: Callable[[], zenoh.Config], connect_timeout: float) -> zenoh.Session:
    """Clients retry until the router is up (it may still be starting, or restarting); the config is
    made again for each try, so credentials written meanwhile (a deployment starting) are found."""
    deadline = time.monotonic() + connect_timeout
    while True:
        config = make_config()
        try:
            return zenoh.open(config)
        except zenoh.ZError:
            if time.monotonic() >= deadline:
                # zenoh's own message names its Rust source file: say where we looked instead
                endpoints = json.loads(config.get_json("connect/endpoints"))
                where = ", ".join(endpoints) if isinstance(endpoints, list) else json.dumps(endpoints)
                refused = [e for e in endpoints if isinstance(e, str) and _listening(e)] if isinstance(endpoints, list) else []
                hint = (" (something listens there but refused this client: a deployment's router admits only "
                        "its own identities, with the credentials in its run dir or certificates)") if refused else ""
                raise BusUnreachable(f"no zenoh router answers at {where}{hint}") from None
            time.sleep(0.2)


class ZenohBus(Bus):
    def __init__(self, config_path: str | None = None, role: str = "client", endpoint: str | None = None,
                 connect_timeout: float = 30.0, identity: str | None = None):
        self.session = open_session(lambda: zenoh_config(config_path, role, endpoint, identity), connect_timeout)
        self._publishers: dict[tuple[str, bool], zenoh.Publisher] = {}
        self._lock = threading.Lock()
        self._undeclare: list[Callable[[], None]] = []
        self._closed = False

    def _publisher(self, key: str, reliable: bool) -> zenoh.Publisher:
        with self._lock:
            publisher = self._publishers.get((key, reliable))
            if publisher is None:
                congestion = zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP
                publisher = self.session.declare_publisher(key, congestion_control=congestion)
                if len(self._publishers) > 1024:  # per-session keys: don't grow without bound
                    for old in self._publishers.values():
                        old.undeclare()
                    self._publishers.clear()
                self._publishers[(key, reliable)] = publisher
            return publisher

    def publish(self, key: str, payload: bytes, reliable: bool = True) -> None:
        # a put on the session, not a declared publisher: most keys name one dialog's stage, used
        # for a few turns, and declaring a publisher per key cost more than the put itself
        congestion = zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP
        self.session.put(key, payload, congestion_control=congestion)

    def has_subscribers(self, key: str) -> bool:
        return self._publisher(key, True).matching_status.matching

    def _track(self, entity) -> Callable[[], None]:
        done = threading.Event()

        def undeclare():
            if not done.is_set() and not self._closed:
                done.set()
                entity.undeclare()
        self._undeclare.append(undeclare)
        return undeclare

    def subscribe(self, key_expr: str, handler: SampleHandler) -> Callable[[], None]:
        subscriber = self.session.declare_subscriber(
            key_expr, lambda sample: handler(str(sample.key_expr), sample.payload.to_bytes()))
        return self._track(subscriber)

    def declare_queryable(self, key: str, handler: QueryHandler) -> Callable[[], None]:
        def on_query(query: zenoh.Query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            asked = str(query.key_expr)
            reply_key = asked if "*" not in asked else key  # a reply names one concrete key
            query.reply(reply_key, handler(asked, payload))
        return self._track(self.session.declare_queryable(key, on_query))

    def query(self, key_expr: str, payload: bytes = b"", timeout: float = 2.0) -> list[tuple[str, bytes]]:
        replies = self.session.get(key_expr, payload=payload or None, timeout=timeout)
        return [(str(r.ok.key_expr), r.ok.payload.to_bytes()) for r in replies if r.ok is not None]

    def declare_liveliness(self, key: str) -> Callable[[], None]:
        return self._track(self.session.liveliness().declare_token(key))

    def alive(self, key_expr: str, timeout: float = 2.0) -> list[str]:
        replies = self.session.liveliness().get(key_expr, timeout=timeout)
        return sorted(str(r.ok.key_expr) for r in replies if r.ok is not None)

    def subscribe_liveliness(self, key_expr: str, handler: LivelinessHandler) -> Callable[[], None]:
        subscriber = self.session.liveliness().declare_subscriber(
            key_expr, lambda s: handler(str(s.key_expr), s.kind == zenoh.SampleKind.PUT), history=True)
        return self._track(subscriber)

    def close(self) -> None:
        if self._closed:
            return
        for undeclare in reversed(self._undeclare):
            undeclare()
        with self._lock:
            for publisher in self._publishers.values():
                publisher.undeclare()
            self._publishers.clear()
        self._closed = True
        self.session.close()
