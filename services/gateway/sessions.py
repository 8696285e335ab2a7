"""The web gateway's sessions and the checks on what a browser sends (no HTTP, no bus here).

A browser session is a dialog session. Its state lives here, server-side, keyed by a random
id in a cookie: the browser only sends answers, each checked against what its page offered
(the ids shown, yes / no, a Likert level) and cut to a length limit, with the session's CSRF
token. Nothing it sends is taken as dialog state.
"""
from __future__ import annotations

import hmac
import secrets
import threading
import time
from dataclasses import dataclass, field

from schemas.messages import DialogState, SystemAct

MAX_TEXT = 300  # characters of a description, a command or a comment
MAX_SESSIONS = 1000  # the oldest finished sessions are forgotten beyond this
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


def clean_text(text: str | None, limit: int = MAX_TEXT) -> str:
    text = " ".join((text or "").split())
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
    started: float = field(default_factory=time.time)
    seen: float = field(default_factory=time.monotonic)  # the person's last request (for the session timeout)
    lock: threading.RLock = field(default_factory=threading.RLock, repr=False, compare=False)

    @property
    def finished(self) -> bool:
        return self.outcome is not None

    def check_csrf(self, token: str | None) -> None:
        if not token or not hmac.compare_digest(token, self.csrf):
            raise BadInput("this form has expired: reload the page")


class SessionStore:
    """Thread-safe: the HTTP server's threads and the bus's callbacks share it. The outcomes of
    finished dialogs outlive their sessions (the admin page's figures)."""

    def __init__(self):
        self.sessions: dict[str, WebSession] = {}
        self.lock = threading.RLock()
        self.outcomes: list[bool] = []  # each finished dialog's success, in the order they finished
        self.abandoned = 0

    def new(self, mode: str, state: DialogState, target: int = -1, consented: bool = True) -> WebSession:
        session = WebSession(secrets.token_urlsafe(18), secrets.token_urlsafe(18), mode, state, target,
                             consented=consented)
        with self.lock:
            self.sessions[session.id] = session
            if len(self.sessions) > MAX_SESSIONS:
                finished = sorted((s for s in self.sessions.values() if s.finished), key=lambda s: s.started)
                for old in finished[:len(self.sessions) - MAX_SESSIONS]:
                    del self.sessions[old.id]
        return session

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

    def expire(self, idle_s: float, now: float | None = None) -> list[WebSession]:
        """Forget the sessions nobody asked for in `idle_s` seconds; those whose survey was not
        sent are returned (abandoned). A session busy with a turn is not idle."""
        now = time.monotonic() if now is None else now
        left = []
        with self.lock:
            for session in list(self.sessions.values()):
                if now - session.seen < idle_s or not session.lock.acquire(blocking=False):
                    continue
                try:
                    del self.sessions[session.id]
                finally:
                    session.lock.release()
                if session.survey is None:
                    left.append(session)
            self.abandoned += len(left)
        return left

    def all(self) -> list[WebSession]:
        with self.lock:
            return list(self.sessions.values())
