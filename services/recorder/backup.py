"""The recorder's backup: what it keeps and when it writes (no bus here).

It hears everything the recorder hears and keeps the last `window_s` of it in memory. While no
recorder is live (killed, restarting) it writes to MCAP files of its own (prefix
`opal-backup`): first the window, which holds what the recorder received but had not yet
flushed when it died, then everything until a recorder has been live for `settle_s`, long
enough for that recorder to have flushed what it received since it came up. The overlaps are
written twice, on purpose; readers drop a backup's copy of a message the recorder also wrote
(`replay.reader.deduplicated`), so a recorder restart loses nothing and duplicates nothing.
"""
from __future__ import annotations

import time
from collections import deque

from services.recorder.mcap_log import McapLog

BACKUP_PREFIX = "opal-backup"


class RecorderBackup:
    WINDOW_S = 10.0  # the recorder's unflushed chunk (<= 1 s) and its inbox, with room to spare
    WINDOW_BYTES = 64 * 1024 * 1024
    SETTLE_S = 3.0  # a new recorder has flushed (every 1 s) what it received since it went live
    START_AFTER_S = 0.5  # no recorder for this long: write (the window covers the wait)

    def __init__(self, log: McapLog):
        self.log = log
        self.recorders: set[str] = set()  # live recorder instances
        self.changed_at = time.monotonic()  # when `recorders` last became empty or non-empty
        self.covering = False  # writing: no recorder, or one not yet settled
        self.covered = 0  # gaps covered so far
        self._recent: deque[tuple[float, int, str, bytes]] = deque()  # (monotonic, log time ns, key, payload)
        self._recent_bytes = 0

    def recorder(self, instance: str, alive: bool, now: float | None = None) -> None:
        """A recorder's liveliness changed."""
        was = bool(self.recorders)
        (self.recorders.add if alive else self.recorders.discard)(instance)
        if was != bool(self.recorders):
            self.changed_at = time.monotonic() if now is None else now

    def receive(self, key: str, payload: bytes, log_time_ns: int | None = None, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        log_time_ns = time.time_ns() if log_time_ns is None else log_time_ns
        self.tick(now)
        if self.covering:
            self.log.write(key, payload, log_time_ns)
            return
        self._recent.append((now, log_time_ns, key, payload))
        self._recent_bytes += len(payload)
        while self._recent and (now - self._recent[0][0] > self.WINDOW_S or self._recent_bytes > self.WINDOW_BYTES):
            self._recent_bytes -= len(self._recent.popleft()[3])

    def tick(self, now: float | None = None) -> None:
        """Start writing when no recorder is live, stop once a new one has settled."""
        now = time.monotonic() if now is None else now
        if not self.covering and not self.recorders and now - self.changed_at >= self.START_AFTER_S:
            self.covering = True
            self.covered += 1
            while self._recent:
                _, log_time_ns, key, payload = self._recent.popleft()
                self.log.write(key, payload, log_time_ns)
            self._recent_bytes = 0
        elif self.covering and self.recorders and now - self.changed_at >= self.SETTLE_S:
            self.covering = False
            self.log.close()  # finished; the next gap gets a new file
        if self.covering:
            self.log.tick()
