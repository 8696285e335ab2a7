"""What the recorder keeps of recent dialogs, to tell a restarted service what it missed (no bus here).

A trainer killed mid-batch comes back without the turns published while it was down (chapter 6
learns from every turn's candidates and act, chapter 5 from every decision), and those are never
sent again. The recorder heard them. It keeps each recent session's `dialog/<session>/*` messages
in memory, in arrival order, bounded by a count of sessions and of bytes (the oldest session goes
first), and answers `recorder/sessions/<session>` with them.
"""
from __future__ import annotations

import threading
from collections import OrderedDict

import msgpack

QUERY = "recorder/sessions"  # + "/<session>", relative to opal/<ns>/


class RecentSessions:
    def __init__(self, max_sessions: int = 5000, max_bytes: int = 64 * 1024 * 1024):
        self.max_sessions = max_sessions
        self.max_bytes = max_bytes
        self._sessions: OrderedDict[str, list[tuple[str, bytes]]] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()  # added to on the recorder's worker, read on the transport's thread

    def add(self, key: str, payload: bytes) -> None:
        """Keep a message if its key is `opal/<ns>/dialog/<session>/<stage>`."""
        parts = key.split("/")
        if len(parts) != 5 or parts[2] != "dialog":
            return
        with self._lock:
            self._sessions.setdefault(parts[3], []).append((key, bytes(payload)))
            self._sessions.move_to_end(parts[3])
            self._bytes += len(payload)
            while self._sessions and (len(self._sessions) > self.max_sessions or self._bytes > self.max_bytes):
                _, dropped = self._sessions.popitem(last=False)
                self._bytes -= sum(len(p) for _, p in dropped)

    def reply(self, session: str) -> bytes:
        """The session's messages as msgpack [[key, payload], ...] (empty if not kept)."""
        with self._lock:
            messages = list(self._sessions.get(session, ()))
        return msgpack.packb([[k, p] for k, p in messages], use_bin_type=True)


def session_of_query(key: str) -> str:
    """opal/<ns>/recorder/sessions/<session> -> <session>."""
    return key.rsplit("/", 1)[-1]


def messages_of_reply(reply: bytes) -> list[tuple[str, bytes]]:
    """A reply's (key, payload) pairs; [] for bytes that are not a reply."""
    try:
        pairs = msgpack.unpackb(reply, raw=False)
    except (ValueError, msgpack.UnpackException):
        return []
    if not isinstance(pairs, list):
        return []
    return [(x[0], x[1]) for x in pairs
            if isinstance(x, list) and len(x) == 2 and isinstance(x[0], str) and isinstance(x[1], bytes)]
