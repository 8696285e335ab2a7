"""Durable label store: SQLite in WAL mode, each label committed before it is acknowledged,
deduplicated by label id, so no answer a user gave is lost even if the trainer is killed.

A write the disk refuses (full, read-only) stores nothing of it (its transaction is rolled back)
and raises `WriteRefused`, whose `first` says whether it starts a pause: the caller reports that
one, leaves the dialog unacknowledged (its edge re-sends it), and the store logs one line when a
write succeeds again."""
from __future__ import annotations

import contextlib
import logging
import sqlite3
from pathlib import Path

from schemas.messages import Label
from services.models.pause import WritePause
from services.skills.objects.classifiers import Usage

log = logging.getLogger(__name__)

# the write-ahead log is checkpointed every this many pages and cut back to this size: SQLite's
# defaults (1000 pages, never cut) left a 4 MB WAL taking most of a 5 MB disk's freed space
WAL_CHECKPOINT_PAGES = 100
WAL_LIMIT_BYTES = 512 * 1024


class LabelStore:
    def __init__(self, path: Path):
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self.db = sqlite3.connect(str(path), check_same_thread=False)
        self.pause = WritePause("label store", "dialogs stay unacknowledged (their edges re-send them) "
                                               "until a write succeeds")
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute("PRAGMA synchronous=FULL")
        self.db.execute(f"PRAGMA wal_autocheckpoint={WAL_CHECKPOINT_PAGES}")
        self.db.execute(f"PRAGMA journal_size_limit={WAL_LIMIT_BYTES}")
        self.db.execute("""CREATE TABLE IF NOT EXISTS labels (
            label_id TEXT PRIMARY KEY, agent TEXT NOT NULL, predicate TEXT NOT NULL,
            object_id INTEGER NOT NULL, value INTEGER NOT NULL, session TEXT NOT NULL, turn INTEGER NOT NULL)""")
        self.db.execute("CREATE INDEX IF NOT EXISTS by_predicate ON labels (agent, predicate)")
        self.db.execute("CREATE TABLE IF NOT EXISTS heard (agent TEXT, predicate TEXT, PRIMARY KEY (agent, predicate))")
        self.db.execute("CREATE TABLE IF NOT EXISTS dialogs (session TEXT PRIMARY KEY)")  # outcomes committed
        # which predicates each finished dialog's description had, and whether its guess was right
        self.db.execute("""CREATE TABLE IF NOT EXISTS described (
            agent TEXT, session TEXT, predicate TEXT, success INTEGER, PRIMARY KEY (session, predicate))""")
        # the encoded Candidates, SystemAct and Outcome of dialogs a learned policy learns from
        self.db.execute("""CREATE TABLE IF NOT EXISTS decisions (
            session TEXT, turn INTEGER, kind TEXT, payload BLOB, PRIMARY KEY (session, turn, kind))""")
        # barrier batch -> the policy version it produced, so a re-sent barrier never updates twice
        self.db.execute("CREATE TABLE IF NOT EXISTS policy_updates (batch TEXT PRIMARY KEY, version INTEGER)")
        self.db.commit()

    @contextlib.contextmanager
    def _writing(self):
        """One transaction: committed, or rolled back and refused as a whole (WriteRefused)."""
        try:
            with self.db:
                yield
        except sqlite3.OperationalError as exc:  # full, read-only, I/O error, locked: stored nothing
            raise self.pause.refuse(exc) from None
        self.pause.succeeded()

    def add(self, labels: list[Label]) -> list[Label]:
        """Store labels, their predicates heard in the same commit; returns the ones that were new
        (already-stored ids are ignored)."""
        new = []
        with self._writing():
            for label in labels:
                cursor = self.db.execute(
                    "INSERT OR IGNORE INTO labels VALUES (?, ?, ?, ?, ?, ?, ?)",
                    (label.label_id, label.agent, label.predicate, label.object_id, int(label.value),
                     label.session, label.turn))
                if cursor.rowcount:
                    new.append(label)
                    self.db.execute("INSERT OR IGNORE INTO heard VALUES (?, ?)", (label.agent, label.predicate))
        return new

    def hear(self, agent: str, predicates: list[str]) -> list[str]:
        """Remember predicates an agent heard; returns the ones heard for the first time."""
        new = []
        with self._writing():
            for predicate in predicates:
                if self.db.execute("INSERT OR IGNORE INTO heard VALUES (?, ?)", (agent, predicate)).rowcount:
                    new.append(predicate)
        return new

    def heard(self, agent: str) -> list[str]:
        return [r[0] for r in self.db.execute("SELECT predicate FROM heard WHERE agent = ? ORDER BY predicate", (agent,))]

    def labels(self, agent: str, predicate: str) -> dict[int, bool]:
        """object id -> label; a later answer about the same object overrides an earlier one."""
        # rowid grows with every insert: arrival order
        rows = self.db.execute("SELECT object_id, value FROM labels WHERE agent = ? AND predicate = ? ORDER BY rowid",
                               (agent, predicate))
        return {obj: bool(value) for obj, value in rows}

    def finish(self, session: str, agent: str = "", description: list[str] = (), success: bool = False) -> None:
        """Mark a dialog's outcome committed, with what its description used (the usage features)."""
        with self._writing():
            self.db.execute("INSERT OR IGNORE INTO dialogs VALUES (?)", (session,))
            self.db.executemany("INSERT OR IGNORE INTO described VALUES (?, ?, ?, ?)",
                                [(agent, session, p, int(success)) for p in set(description)])

    def usage(self, agent: str) -> tuple[dict[str, Usage], int]:
        """predicate -> Usage over the agent's finished dialogs, and how many dialogs those are."""
        rows = self.db.execute("SELECT predicate, COUNT(*), SUM(success) FROM described WHERE agent = ? "
                               "GROUP BY predicate", (agent,))
        usage = {predicate: Usage(int(n), int(successes)) for predicate, n, successes in rows}
        dialogs = self.db.execute("SELECT COUNT(DISTINCT session) FROM described WHERE agent = ?", (agent,)).fetchone()[0]
        return usage, int(dialogs)

    def finished(self, sessions: list[str]) -> bool:
        """Whether every one of these dialogs' outcomes has been committed (survives restarts)."""
        unique = set(sessions)
        marks = ",".join("?" * len(unique))
        found = self.db.execute(f"SELECT COUNT(*) FROM dialogs WHERE session IN ({marks})", tuple(unique)).fetchone()[0] \
            if unique else 0
        return found == len(unique)

    def keep_decisions(self, session: str, messages: list[tuple[int, str, bytes]]) -> None:
        """Keep a policy-learning dialog's (turn, kind, encoded message)s in one commit (a
        re-sent one replaces its copy)."""
        with self._writing():
            self.db.executemany("INSERT OR REPLACE INTO decisions VALUES (?, ?, ?, ?)",
                                [(session, turn, kind, payload) for turn, kind, payload in messages])

    def has_decision(self, session: str, turn: int, kind: str) -> bool:
        return self.db.execute("SELECT 1 FROM decisions WHERE session = ? AND turn = ? AND kind = ?",
                               (session, turn, kind)).fetchone() is not None

    def decisions(self, sessions: list[str]) -> list[bytes]:
        """The kept messages of these dialogs, by session and turn."""
        unique = sorted(set(sessions))
        marks = ",".join("?" * len(unique))
        rows = self.db.execute(f"SELECT payload FROM decisions WHERE session IN ({marks}) ORDER BY session, turn, kind",
                               tuple(unique)) if unique else []
        return [bytes(row[0]) for row in rows]

    def policy_update(self, batch: str) -> int | None:
        row = self.db.execute("SELECT version FROM policy_updates WHERE batch = ?", (batch,)).fetchone()
        return None if row is None else int(row[0])

    def record_policy_update(self, batch: str, version: int) -> None:
        with self._writing():
            self.db.execute("INSERT OR REPLACE INTO policy_updates VALUES (?, ?)", (batch, version))

    def count(self, agent: str | None = None) -> int:
        if agent is None:
            return self.db.execute("SELECT COUNT(*) FROM labels").fetchone()[0]
        return self.db.execute("SELECT COUNT(*) FROM labels WHERE agent = ?", (agent,)).fetchone()[0]

    def agents(self) -> list[str]:
        return [r[0] for r in self.db.execute("SELECT DISTINCT agent FROM heard UNION SELECT DISTINCT agent FROM labels")]

    def close(self) -> None:
        self.db.close()
