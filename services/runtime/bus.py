"""The `Bus` interface services are written against, and its in-memory transport.

Handlers given to `subscribe`, `declare_queryable` and `subscribe_liveliness`
run on the transport's thread and must not block: services only enqueue there
(see `services.runtime.service`). The Zenoh transport lives in `zenoh_bus.py`.
"""
from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from collections.abc import Callable

SampleHandler = Callable[[str, bytes], None]
QueryHandler = Callable[[str, bytes], bytes]  # (the query's key expression, payload) -> reply
LivelinessHandler = Callable[[str, bool], None]


def key_matches(expr: str, key: str) -> bool:
    """Zenoh key-expression matching for concrete keys: `*` is one chunk, `**` any number; neither
    matches a verbatim chunk (one starting with `@`), which only the same chunk matches."""
    return _match(expr.split("/"), key.split("/"))


def keys_intersect(a: str, b: str) -> bool:
    """Whether two key expressions may name a common key (enough for a query against a queryable)."""
    return key_matches(a, b) or key_matches(b, a)


def _match(pattern: list[str], chunks: list[str]) -> bool:
    if not pattern:
        return not chunks
    head, rest = pattern[0], pattern[1:]
    if head == "**":
        verbatim = next((i for i, chunk in enumerate(chunks) if chunk.startswith("@")), len(chunks))
        return any(_match(rest, chunks[i:]) for i in range(verbatim + 1))
    if not chunks:
        return False
    return ((head == "*" and not chunks[0].startswith("@")) or head == chunks[0]) and _match(rest, chunks[1:])


class Bus(ABC):
    @abstractmethod
    def publish(self, key: str, payload: bytes, reliable: bool = True) -> None:
        """reliable=True blocks under congestion rather than dropping (dialog and label keys)."""

    @abstractmethod
    def subscribe(self, key_expr: str, handler: SampleHandler) -> Callable[[], None]:
        """Returns a function that undeclares the subscription."""

    @abstractmethod
    def declare_queryable(self, key: str, handler: QueryHandler) -> Callable[[], None]: ...

    @abstractmethod
    def query(self, key_expr: str, payload: bytes = b"", timeout: float = 2.0) -> list[tuple[str, bytes]]: ...

    @abstractmethod
    def declare_liveliness(self, key: str) -> Callable[[], None]: ...

    @abstractmethod
    def alive(self, key_expr: str, timeout: float = 2.0) -> list[str]:
        """Keys of the liveliness tokens currently declared under key_expr."""

    @abstractmethod
    def subscribe_liveliness(self, key_expr: str, handler: LivelinessHandler) -> Callable[[], None]:
        """handler(key, alive) for tokens present now (history) and every later change."""

    @abstractmethod
    def has_subscribers(self, key: str) -> bool:
        """Whether a subscriber of the bus takes messages published on key now."""

    @abstractmethod
    def close(self) -> None: ...

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class InMemoryBus(Bus):
    """All services in one process; the baseline the Zenoh path is measured against."""

    def __init__(self):
        self._lock = threading.Lock()
        self._subscribers: dict[int, tuple[str, SampleHandler]] = {}
        self._queryables: dict[int, tuple[str, QueryHandler]] = {}
        self._tokens: dict[int, str] = {}
        self._liveliness_subscribers: dict[int, tuple[str, LivelinessHandler]] = {}
        self._next_id = 0

    def _add(self, table: dict, entry) -> Callable[[], None]:
        with self._lock:
            self._next_id += 1
            ident = self._next_id
            table[ident] = entry
        return lambda: self._remove(table, ident)

    def _remove(self, table: dict, ident: int) -> None:
        with self._lock:
            table.pop(ident, None)

    def publish(self, key: str, payload: bytes, reliable: bool = True) -> None:
        with self._lock:
            handlers = [h for expr, h in self._subscribers.values() if key_matches(expr, key)]
        for handler in handlers:
            handler(key, bytes(payload))

    def subscribe(self, key_expr: str, handler: SampleHandler) -> Callable[[], None]:
        return self._add(self._subscribers, (key_expr, handler))

    def has_subscribers(self, key: str) -> bool:
        with self._lock:
            return any(key_matches(expr, key) for expr, _ in self._subscribers.values())

    def declare_queryable(self, key: str, handler: QueryHandler) -> Callable[[], None]:
        return self._add(self._queryables, (key, handler))

    def query(self, key_expr: str, payload: bytes = b"", timeout: float = 2.0) -> list[tuple[str, bytes]]:
        with self._lock:
            targets = [(k, h) for k, h in self._queryables.values() if keys_intersect(key_expr, k)]
        return [(key_expr if "*" not in key_expr else k, h(key_expr, payload)) for k, h in targets]

    def declare_liveliness(self, key: str) -> Callable[[], None]:
        remove = self._add(self._tokens, key)
        self._notify(key, True)

        def undeclare():
            remove()
            self._notify(key, False)
        return undeclare

    def _notify(self, key: str, alive: bool) -> None:
        with self._lock:
            handlers = [h for expr, h in self._liveliness_subscribers.values() if key_matches(expr, key)]
        for handler in handlers:
            handler(key, alive)

    def alive(self, key_expr: str, timeout: float = 2.0) -> list[str]:
        with self._lock:
            return sorted(k for k in self._tokens.values() if key_matches(key_expr, k))

    def subscribe_liveliness(self, key_expr: str, handler: LivelinessHandler) -> Callable[[], None]:
        undeclare = self._add(self._liveliness_subscribers, (key_expr, handler))
        for key in self.alive(key_expr):
            handler(key, True)
        return undeclare

    def close(self) -> None:
        with self._lock:
            for table in (self._subscribers, self._queryables, self._tokens, self._liveliness_subscribers):
                table.clear()
