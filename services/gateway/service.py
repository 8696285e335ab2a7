"""The gateway on the bus (`opal web`): an HTTP server whose browser sessions are dialog
sessions. It joins the bus as the `gateway` service (liveliness, health), publishes UserTurns,
renders SystemActs, reports outcomes and surveys, and keeps each session's latest state
server-side, in memory and in the run dir's web-sessions.sqlite (resumed after a restart). The
services behind it are started separately (`opal up`)."""
from __future__ import annotations

import ipaddress
import logging
import secrets
import sqlite3
import threading
import time
from dataclasses import dataclass, field

from schemas.codec import encode
from schemas.messages import SessionAbandoned
from services.gateway.dialogs import WebDialogs, web_skill
from services.gateway.limits import MAX_CONNECTIONS, MAX_SESSIONS
from services.gateway.server import http_server
from services.gateway.sessions import SessionStore, printable
from services.gateway.web import LOOPBACK_NAMES, create_app
from services.runtime.service import Service
from services.runtime.client import DialogClient


log = logging.getLogger("gateway")
# objects dialogs are decided by the chapter 4 agent their name's kind says (baseline / inquisitive)
DEFAULT_AGENTS = {"human-study": "web", "objects": "inquisitive-web", "commands": "web"}
SESSIONS_FILE = "web-sessions.sqlite"  # in the run dir
REDELIVER_S = 5.0  # how often kept outcomes are sent to the trainer again
WILDCARD_HOSTS = ("0.0.0.0", "::", "")


def is_loopback(host: str) -> bool:
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a name: it may resolve to anything


@dataclass
class WebSettings:
    host: str = "127.0.0.1"
    port: int = 8000
    setup: str = "human-study"  # | "objects" | "commands"
    view: str = "pages"  # | "chat"
    agent: str = ""  # "": the setup's default (DEFAULT_AGENTS)
    reply_timeout: float = 30.0  # then the page says the services are away and keeps the answer
    pretrain_epochs: int = 30
    user: str = ""  # commands: the person speaking ("me"), a person id; "" unknown
    admin_token: str = ""  # "": a random one, printed at start; beyond loopback, the admin pages are off
    session_timeout: float = 1800.0  # seconds without a request, then the session ends as abandoned
    max_sessions: int = MAX_SESSIONS  # open at once; one more gets the "busy" page
    max_connections: int = MAX_CONNECTIONS
    allow_hosts: list[str] = field(default_factory=list)  # Host names answered besides loopback and --host
    behind_https: bool = False  # a TLS proxy serves the pages: cookies are Secure

    def __post_init__(self):
        self.agent = self.agent or DEFAULT_AGENTS[self.setup]
        if not self.admin_token and self.loopback:
            self.admin_token = secrets.token_urlsafe(18)

    @property
    def loopback(self) -> bool:
        """The pages are served to this machine only."""
        return is_loopback(self.host)

    @property
    def allowed_hosts(self) -> frozenset[str]:
        bound = [] if self.host in WILDCARD_HOSTS else [self.host]
        return frozenset(h.lower() for h in (*LOOPBACK_NAMES, *bound, *self.allow_hosts))

    def warnings(self) -> list[str]:
        """What the operator must know about serving beyond this machine (printed at start)."""
        if self.loopback:
            return []
        names = ", ".join(sorted(self.allowed_hosts))
        return [f"serving on {self.host}:{self.port}, beyond this machine: anyone who reaches the port can open "
                f"the pages (only as {names}; more names with --allow-host NAME)",
                "the admin pages are on, with the given --admin-token" if self.admin_token else
                "the admin pages are off (start with --admin-token TOKEN to have them)"]


class GatewayError(RuntimeError):
    pass


class PrintableLog(logging.Filter):
    """Log lines with control characters escaped: a description, a session name or a service's
    error can carry ESC or BEL bytes that would act on the operator's terminal."""

    def filter(self, record: logging.LogRecord) -> bool:
        record.msg, record.args = printable(record.getMessage()), None
        return True


def escape_log_controls() -> None:
    """Every line the process logs (the root logger's handlers) goes through PrintableLog."""
    for handler in logging.getLogger().handlers:
        handler.addFilter(PrintableLog())


class GatewayService(Service):
    name = "gateway"

    def __init__(self, bus, settings, web: WebSettings, instance: str | None = None):
        super().__init__(bus, settings, instance)
        self.web = web

    def setup(self) -> None:
        world = web_skill(self.web.setup).load_world(self.settings)  # the building, or the objects' world
        self.client = DialogClient(self.bus, self.ns)
        path = self.settings.run_dir / SESSIONS_FILE
        try:
            self.store = SessionStore(path, f"{self.web.setup}/{self.web.agent}", self.web.max_sessions)
        except (OSError, sqlite3.Error) as exc:
            raise GatewayError(f"cannot keep the web sessions in {path}: {exc}") from None
        try:
            self.dialogs = WebDialogs(self.client, self.settings, self.web.setup, self.web.agent, world,
                                      self.web.reply_timeout, self.web.pretrain_epochs, self.web.user)
        except ValueError as exc:  # an objects agent that is no chapter 4 agent kind
            raise GatewayError(f"--setup {self.web.setup}: {exc}") from None
        self.swept = time.monotonic()
        self.on_models(lambda announced: self.models.__setitem__(announced.name, announced.version))
        app = create_app(self.dialogs, self.store, self.web.view, self.admin_figures, self.web.admin_token,
                         self.web.allowed_hosts, self.web.behind_https)
        self.server = http_server(app, self.web.host, self.web.port, self.web.max_connections)
        self.stopping = threading.Event()
        self.threads = [threading.Thread(target=self.server.run, name="http", daemon=True),
                        threading.Thread(target=self._prepare, name="prepare", daemon=True),
                        threading.Thread(target=self._redeliver, name="outcomes", daemon=True)]
        for thread in self.threads:
            thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started and self.threads[0].is_alive() and time.monotonic() < deadline:
            time.sleep(0.05)
        if not self.server.started:
            raise GatewayError(f"cannot serve HTTP on {self.web.host}:{self.web.port} (is the port in use?)")

    def _prepare(self) -> None:
        self._guarded("prepare", self.dialogs.prepare)

    def _redeliver(self) -> None:
        """Outcomes the trainer has not stored yet (it was slow or stopped, or the gateway
        restarted) are sent again every REDELIVER_S, each waiting briefly with its session's
        lock (the person's next click waits at most that long)."""
        while not self.stopping.wait(REDELIVER_S):
            for session in self.store.unreported():
                if not session.lock.acquire(timeout=1.0):  # the person's own request is delivering it
                    continue
                try:
                    if self._guarded_delivery(session):
                        log.info("session %s: the kept outcome is stored now", session.state.session)
                        self.store.save(session)
                finally:
                    session.lock.release()

    def _guarded_delivery(self, session) -> bool:
        try:
            return self.dialogs.deliver(session, timeout=2.0)
        except Exception:  # a bug here must not end the retries of the other sessions
            log.exception("redelivering the outcome of %s", session.state.session)
            return False

    def idle(self) -> None:
        """About once a second: sessions idle for the session timeout end as abandoned (logged
        as a SessionAbandoned) and their memory is freed."""
        now = time.monotonic()
        if now - self.swept < 1.0:
            return
        self.swept = now
        for session in self.store.expire(self.web.session_timeout, now):  # only the answered come back
            ended = SessionAbandoned(session=session.state.session, agent=self.web.agent, turns=session.state.turn,
                                     idle_s=round(now - session.seen, 1), finished=session.finished)
            self.bus.publish(ended.key(self.ns), encode(ended))
            log.info("session %s abandoned after %.0f s idle", ended.session, ended.idle_s)

    def admin_figures(self) -> dict:
        sessions = sorted(self.store.all(), key=lambda s: s.started)
        outcomes = list(self.store.outcomes)
        return {"live": sum(not s.finished for s in sessions), "finished": len(outcomes),
                "abandoned": self.store.abandoned,
                "success": f"{sum(outcomes) / len(outcomes):.2f}" if outcomes else "-",
                "outcomes": [float(o) for o in outcomes],
                "sessions": [{"session": s.state.session, "turns": s.state.turn,
                              "status": "outcome kept, not stored yet" if s.unreported else "finished" if s.finished
                              else "waiting" if s.pending else "live"}
                             for s in sessions[-50:]],
                "labels": self.label_counts(), "models": sorted(self.models.items())}

    def label_counts(self) -> list[tuple[str, int]]:
        """Labels the trainer stored for this agent, by predicate (the label store, read-only)."""
        path = self.settings.run_dir / "labels.sqlite"
        if not path.exists():
            return []
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as db:
            rows = db.execute("SELECT predicate, COUNT(*) FROM labels WHERE agent = ? GROUP BY predicate "
                              "ORDER BY COUNT(*) DESC", (self.web.agent,)).fetchall()
        return [(p, int(n)) for p, n in rows]

    def health(self) -> dict:
        return {**super().health(), "setup": self.web.setup, "ready": self.dialogs.ready,
                "sessions": len(self.store.all())}

    def teardown(self) -> None:
        if hasattr(self, "server"):  # setup got that far
            self.stopping.set()
            self.server.should_exit = True
            self.threads[0].join(timeout=10)
            self.client.shutdown()
        if hasattr(self, "store"):
            self.store.close()
