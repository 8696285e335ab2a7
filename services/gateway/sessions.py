"""The web gateway's sessions and the checks on what a browser sends (no HTTP, no bus here).

A browser session is a dialog session. Its state lives here, server-side, keyed by a random
id in a cookie: the browser only sends answers, each checked against what its page offered
(the ids shown, yes / no, a Likert level) and cut to a length limit, with the session's CSRF
token. Nothing it sends is taken as dialog state. With a path, the store keeps every session in
SQLite (WAL) as well, so a restarted gateway resumes them.
"""
from __future__ import annotations

import hmac
import json
import logging
import secrets
import sqlite3
import threading
import time
import unicodedata
from dataclasses import dataclass, field
from pathlib import Path

from schemas.codec import DecodeError, decode, encode
from schemas.messages import DialogState, Outcome, SystemAct, UserTurn
from services.gateway.limits import MAX_SESSIONS, MAX_TEXT, UNANSWERED_TIMEOUT

log = logging.getLogger("gateway")
# bidirectional overrides and isolates: they reorder what a terminal shows ("Trojan source")
BIDI_CONTROLS = {chr(c) for c in (*range(0x202A, 0x202F), *range(0x2066, 0x206A), 0x200E, 0x200F, 0x061C)}
SURVEY = (  # chapter 7's exit survey, each on a Likert scale 0-4
    ("understood", "The system understood my description."),
    ("questions", "The system's questions were easy to answer."),
    ("sensible", "The system's questions made sense."),
    ("again", "I would use this system again."),
)
LIKERT = ("strongly disagree", "disagree", "neither", "agree", "strongly agree")
CANNOT_TELL = "can't tell"  # the answer to a yes/no question a picture cannot settle ("soft", "light")


class BadInput(ValueError):
    """A request the gateway refuses (shown as a 400 with this message)."""


class SessionsFull(RuntimeError):
    """As many sessions are open as the gateway takes (shown as a 503 "busy, try later" page)."""


def strip_controls(text: str) -> str:
    """Text without control characters (ESC, BEL, DEL, C1) and bidirectional overrides: what a
    person types reaches logs, terminals and exports, where such bytes would act, not show."""
    return "".join(" " if c.isspace() else "" if unicodedata.category(c) == "Cc" or c in BIDI_CONTROLS else c
                   for c in text)


def printable(text: str) -> str:
    """Text as a terminal or a log should show it: control characters escaped, never interpreted."""
    return "".join(c if c.isprintable() and c not in BIDI_CONTROLS else c.encode("unicode_escape").decode()
                   for c in text)


def clean_text(text: str | None, limit: int = MAX_TEXT) -> str:
    text = " ".join(strip_controls(text or "").split())
    if not text:
        raise BadInput("please type something")
    if len(text) > limit:
        raise BadInput(f"at most {limit} characters, please")
    return text


def choice(value: str | None, allowed: list[str]) -> str:
    if value not in allowed:
        raise BadInput("that answer is not one of the choices offered")
    return value


def image_choice(value: str | None, offered: list[int]) -> int | None:
    """An image id among `offered`, or None for "none of these"."""
    if value == "none":
        return None
    if value is None or not value.isdigit() or int(value) not in offered:
        raise BadInput("that image was not offered")
    return int(value)


def likert(form) -> dict[str, int]:
    answers = {}
    for key, _ in SURVEY:
        value = form.get(key)
        if value not in [str(n) for n in range(len(LIKERT))]:
            raise BadInput("please answer every survey question")
        answers[key] = int(value)
    return answers


@dataclass
class WebSession:
    id: str
    csrf: str
    mode: str  # "human-study" | "objects" | "commands"
    state: DialogState
    target: int = -1  # human-study and objects: the image / object the person is after
    act: SystemAct | None = None  # the last system act
    pending: str | None = None  # a sent turn not answered yet (re-sent when the services are back)
    transcript: list[tuple[str, str]] = field(default_factory=list)  # (speaker, text)
    outcome: bool | None = None
    survey: dict[str, int] | None = None
    completion_code: str = ""
    consented: bool = True  # human-study: False until the person agreed on the instructions page
    failure: str | None = None  # a service's error on the pending turn, shown as it is
    unreported: Outcome | None = None  # the guess's answer, kept until the trainer has stored it
    answered: bool = False  # the person has sent an answer (until then the session is a page view)
    started: float = field(default_factory=time.time)
    seen: float = field(default_factory=time.monotonic)  # the person's last request (for the session timeout)
    lock: threading.RLock = field(default_factory=threading.RLock, repr=False, compare=False)

    @property
    def finished(self) -> bool:
        return self.outcome is not None

    def check_csrf(self, token: str | None) -> None:
        if not token or not hmac.compare_digest(token, self.csrf):
            raise BadInput("this form has expired: reload the page")


def session_record(session: WebSession) -> bytes:
    """A session as its SQLite row keeps it: messages as the bus encodes them (decoding checks
    them again), the rest as JSON."""
    def message(value) -> str | None:
        return None if value is None else encode(value).hex()
    return json.dumps({
        "csrf": session.csrf, "mode": session.mode, "target": session.target, "pending": session.pending,
        "state": message(None if session.state is None else UserTurn(state=session.state, text="")),
        "act": message(session.act), "unreported": message(session.unreported), "transcript": session.transcript,
        "outcome": session.outcome, "survey": session.survey, "completion_code": session.completion_code,
        "consented": session.consented, "failure": session.failure, "answered": session.answered,
        "started": session.started, "seen_wall": time.time() - (time.monotonic() - session.seen),
    }).encode()


def session_from_record(session_id: str, data: bytes) -> WebSession:
    """The session a row kept (DecodeError, KeyError or ValueError for a row that is not one)."""
    row = json.loads(data)

    def message(value, kind):
        if value is None:
            return None
        decoded = decode(bytes.fromhex(value))
        if not isinstance(decoded, kind):
            raise DecodeError("type", f"expected {kind.__name__}, got {type(decoded).__name__}")
        return decoded
    turn = message(row["state"], UserTurn)
    return WebSession(
        session_id, row["csrf"], row["mode"], None if turn is None else turn.state, int(row["target"]),
        act=message(row["act"], SystemAct), pending=row["pending"],
        transcript=[(str(speaker), str(text)) for speaker, text in row["transcript"]], outcome=row["outcome"],
        survey=row["survey"], completion_code=row["completion_code"], consented=bool(row["consented"]),
        failure=row["failure"], unreported=message(row["unreported"], Outcome), answered=bool(row["answered"]),
        started=float(row["started"]), seen=time.monotonic() - max(0.0, time.time() - float(row["seen_wall"])))


class SessionStore:
    """Thread-safe: the HTTP server's threads and the bus's callbacks share it. The outcomes of
    finished dialogs outlive their sessions (the admin page's figures).

    With `path` (an SQLite file in the run dir), every session is also written there after each
    change (`save`) and read back at start: a gateway that restarts, or was killed, resumes its
    sessions where they were. `scope` tells the gateways sharing a run dir apart (setup/agent).
    At most `cap` sessions are open: beyond it the oldest finished ones are forgotten, and when
    none is finished a new one is refused (SessionsFull), so a flood of requests cannot grow the
    memory or the file."""

    def __init__(self, path: Path | None = None, scope: str = "", cap: int = MAX_SESSIONS):
        self.sessions: dict[str, WebSession] = {}
        self.lock = threading.RLock()
        self.outcomes: list[bool] = []  # each finished dialog's success, in the order they finished
        self.abandoned = 0
        self.scope, self.cap = scope, cap
        self.db = None if path is None else self._open(Path(path))

    def _open(self, path: Path) -> sqlite3.Connection:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.touch(mode=0o600)  # it holds the cookies' values (SQLite gives its -wal file the same mode)
        db = sqlite3.connect(path, check_same_thread=False, isolation_level=None)  # used under self.lock
        db.execute("PRAGMA journal_mode=WAL")
        db.execute("PRAGMA synchronous=NORMAL")  # WAL: a killed gateway loses no committed row
        db.execute("CREATE TABLE IF NOT EXISTS sessions (id TEXT PRIMARY KEY, scope TEXT NOT NULL, data BLOB NOT NULL)")
        db.execute("CREATE TABLE IF NOT EXISTS ended (scope TEXT NOT NULL, at REAL NOT NULL, success INTEGER)")
        for session_id, data in db.execute("SELECT id, data FROM sessions WHERE scope = ?", (self.scope,)):
            try:
                self.sessions[session_id] = session_from_record(session_id, data)
            except (DecodeError, KeyError, TypeError, ValueError) as exc:  # kept on disk, for a person to look at
                log.warning("web session %s in %s cannot be resumed (%s); left in the file", session_id[:6], path, exc)
        for at, success in db.execute("SELECT at, success FROM ended WHERE scope = ? ORDER BY at", (self.scope,)):
            if success is None:
                self.abandoned += 1
            else:
                self.outcomes.append(bool(success))
        if self.sessions:
            log.info("resumed %d web session%s from %s", len(self.sessions), "s" * (len(self.sessions) != 1), path)
        return db

    def new(self, mode: str, state: DialogState, target: int = -1, consented: bool = True) -> WebSession:
        session = WebSession(secrets.token_urlsafe(18), secrets.token_urlsafe(18), mode, state, target,
                             consented=consented)
        with self.lock:
            if len(self.sessions) >= self.cap:
                finished = sorted((s for s in self.sessions.values() if s.finished), key=lambda s: s.started)
                for old in finished[:len(self.sessions) - self.cap + 1]:
                    self._forget(old)
            if len(self.sessions) >= self.cap:
                raise SessionsFull(f"{len(self.sessions)} sessions are open, the most this gateway takes")
            self.sessions[session.id] = session
            self.save(session)
        return session

    def save(self, session: WebSession) -> None:
        """Write the session (after a change) to the file, if the store has one, and if the session
        is still open (an expired one stays gone)."""
        if self.db is None:
            return
        with self.lock:
            if self.sessions.get(session.id) is session:
                self.db.execute("INSERT OR REPLACE INTO sessions (id, scope, data) VALUES (?, ?, ?)",
                                (session.id, self.scope, session_record(session)))

    def _forget(self, session: WebSession) -> None:
        del self.sessions[session.id]
        if self.db is not None:
            self.db.execute("DELETE FROM sessions WHERE id = ?", (session.id,))

    def get(self, session_id: str | None) -> WebSession | None:
        """The session, marked as seen now (a request of its person)."""
        with self.lock:
            session = self.sessions.get(session_id or "")
            if session is not None:
                session.seen = time.monotonic()
            return session

    def finished(self, session: WebSession) -> None:
        with self.lock:
            self.outcomes.append(bool(session.outcome))
            if self.db is not None:
                self.db.execute("INSERT INTO ended (scope, at, success) VALUES (?, ?, ?)",
                                (self.scope, time.time(), int(bool(session.outcome))))

    def expire(self, idle_s: float, now: float | None = None) -> list[WebSession]:
        """Forget the sessions nobody asked for in `idle_s` seconds (those never answered, in
        UNANSWERED_TIMEOUT if that is shorter); those answered whose survey was not sent are
        returned (abandoned). A session busy with a turn is not idle."""
        now = time.monotonic() if now is None else now
        left = []
        with self.lock:
            for session in list(self.sessions.values()):
                limit = idle_s if session.answered else min(idle_s, UNANSWERED_TIMEOUT)
                if now - session.seen < limit or not session.lock.acquire(blocking=False):
                    continue
                try:
                    self._forget(session)
                finally:
                    session.lock.release()
                if session.survey is None and session.answered:
                    left.append(session)
                    if self.db is not None:
                        self.db.execute("INSERT INTO ended (scope, at, success) VALUES (?, ?, NULL)",
                                        (self.scope, time.time()))
            self.abandoned += len(left)
        return left

    def unreported(self) -> list[WebSession]:
        """The sessions whose guess's answer the trainer has not stored yet."""
        with self.lock:
            return [s for s in self.sessions.values() if s.unreported is not None]

    def all(self) -> list[WebSession]:
        with self.lock:
            return list(self.sessions.values())

    def close(self) -> None:
        with self.lock:
            if self.db is not None:
                self.db.close()
                self.db = None
