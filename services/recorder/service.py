"""recorder on the bus: everything under opal/<ns>/** into MCAP files in <run_dir>; recent dialogs'
messages kept in memory too, for a restarted service asking what it missed (services/recorder/sessions.py)."""
from __future__ import annotations

import json
import logging
import queue

from services.recorder.backup import BACKUP_PREFIX, RecorderBackup
from services.recorder.mcap_log import RETRY_S, McapLog
from services.recorder.sessions import QUERY, RecentSessions, session_of_query
from services.runtime.service import RAW, Service


log = logging.getLogger(__name__)


class RecorderService(Service):
    name = "recorder"

    def setup(self) -> None:
        self.log = McapLog(self.settings.run_dir, max_bytes=int(self.settings.log_max_mb * 1024 * 1024),
                           max_duration_s=self.settings.log_max_s,
                           min_free_bytes=int(self.settings.min_free_mb * 1024 * 1024),
                           metadata={"ns": self.ns, "settings": json.dumps(self.settings.to_argv())})
        self._keep_sessions()
        self.on("**", RAW, self._record)

    def _keep_sessions(self) -> None:
        self.sessions = RecentSessions()
        self.serve(f"{QUERY}/*", lambda key, payload: self.sessions.reply(session_of_query(key)))

    failing = False  # a write failed and recording is paused

    def _record(self, payload: bytes, key: str) -> None:
        self.sessions.add(key, payload)
        try:
            topic = self.log.write(key, payload, checked=self.checked)
            self.log.tick()
        except OSError as exc:
            self._failed(key, exc)
            return
        if topic is not None and self.failing:
            self.failing = False
            log.warning("recording resumed in %s (%d messages dropped while paused)", self.log.current,
                        self.log.dropped)

    def idle(self) -> None:
        try:
            self.log.tick()
        except OSError as exc:
            self._failed("", exc)

    def _failed(self, key: str, exc: OSError) -> None:
        """One error per failure, not one per message: the error is itself a message the recorder
        records, so reporting every failed write would feed a storm of errors."""
        if not self.failing:
            self.failing = True
            self.report_error(key, f"recording paused: {exc}; retrying every {RETRY_S:g} s in a new file")

    def health(self) -> dict:
        return {**super().health(), "log_file": str(self.log.current.resolve()) if self.log.current else None,
                "recorded": self.log.messages, "paused": self.failing, "dropped": self.log.dropped}

    def teardown(self) -> None:
        self.log.close()


class RecorderBackupService(RecorderService):
    """Covers the recorder's restarts (services/recorder/backup.py): writes only while no recorder
    is live, and until a new one has settled."""

    name = "recorder-backup"
    bus_identity = "recorder"  # the same rights on the bus: it hears all, publishes only errors

    def setup(self) -> None:
        self.log = McapLog(self.settings.run_dir, prefix=BACKUP_PREFIX,
                           max_bytes=int(self.settings.log_max_mb * 1024 * 1024),
                           max_duration_s=self.settings.log_max_s,
                           min_free_bytes=int(self.settings.min_free_mb * 1024 * 1024),
                           metadata={"ns": self.ns, "role": "backup", "settings": json.dumps(self.settings.to_argv())})
        self.backup = RecorderBackup(self.log)
        self._liveliness: queue.SimpleQueue = queue.SimpleQueue()  # filled on the transport's thread
        self._undeclare.append(self.bus.subscribe_liveliness(
            f"opal/{self.ns}/alive/recorder/*", lambda key, alive: self._liveliness.put((key, alive))))
        self._keep_sessions()  # answers too: a recorder restarting has forgotten them
        self.on("**", RAW, self._record)

    def _recorders_changed(self) -> None:
        while not self._liveliness.empty():
            key, alive = self._liveliness.get()
            self.backup.recorder(key.rsplit("/", 1)[-1], alive)
            log.info("recorder %s %s", key.rsplit("/", 1)[-1], "live" if alive else "gone")

    def _record(self, payload: bytes, key: str) -> None:
        self._recorders_changed()
        self.sessions.add(key, payload)
        self._guard_writes(key, lambda: self.backup.receive(key, payload))

    def idle(self) -> None:
        self._recorders_changed()
        self._guard_writes("", self.backup.tick)

    def _guard_writes(self, key: str, work) -> None:
        covering = self.backup.covering
        try:
            work()
        except OSError as exc:
            self._failed(key, exc)
            return
        if self.backup.covering and not covering:
            log.warning("no recorder live: the backup records in %s", self.log.current)
        if self.failing and self.log.current is not None:
            self.failing = False
            log.warning("backup recording resumed in %s", self.log.current)

    def health(self) -> dict:
        return {**super().health(), "covering": self.backup.covering, "gaps_covered": self.backup.covered}
