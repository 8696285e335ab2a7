"""The gateway on the bus (`opal web`): an HTTP server whose browser sessions are dialog
sessions. It joins the bus as the `gateway` service (liveliness, health), publishes UserTurns,
renders SystemActs, reports outcomes and surveys, and keeps each session's latest state
server-side. The services behind it are started separately (`opal up`)."""
from __future__ import annotations

import logging
import secrets
import sqlite3
import threading
import time
from dataclasses import dataclass

import uvicorn

from schemas.codec import encode
from schemas.messages import SessionAbandoned
from services.gateway.dialogs import WebDialogs
from services.gateway.sessions import SessionStore
from services.gateway.web import create_app
from services.runtime.service import Service
from services.simulator.client import DialogClient


log = logging.getLogger("gateway")
# objects dialogs are decided by the chapter 4 agent their name's kind says (baseline / inquisitive)
DEFAULT_AGENTS = {"human-study": "web", "objects": "inquisitive-web", "commands": "web"}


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
    admin_token: str = ""  # "": a random one, printed at start
    session_timeout: float = 1800.0  # seconds without a request, then the session ends as abandoned

    def __post_init__(self):
        self.agent = self.agent or DEFAULT_AGENTS[self.setup]
        self.admin_token = self.admin_token or secrets.token_urlsafe(18)


class GatewayError(RuntimeError):
    pass


class GatewayService(Service):
    name = "gateway"

    def __init__(self, bus, settings, web: WebSettings, instance: str | None = None):
        super().__init__(bus, settings, instance)
        self.web = web

    def setup(self) -> None:
        if self.web.setup == "commands":
            from services.worlds.context import office_world
            world = office_world(self.settings)
        else:
            from services.worlds.context import world_and_features
            world, _ = world_and_features(self.settings)
        self.client = DialogClient(self.bus, self.ns)
        self.store = SessionStore()
        try:
            self.dialogs = WebDialogs(self.client, self.settings, self.web.setup, self.web.agent, world,
                                      self.web.reply_timeout, self.web.pretrain_epochs, self.web.user)
        except ValueError as exc:  # an objects agent that is no chapter 4 agent kind
            raise GatewayError(f"--setup {self.web.setup}: {exc}") from None
        self.swept = time.monotonic()
        self.on_models(lambda announced: self.models.__setitem__(announced.name, announced.version))
        app = create_app(self.dialogs, self.store, self.web.view, self.admin_figures, self.web.admin_token)
        self.server = uvicorn.Server(uvicorn.Config(app, host=self.web.host, port=self.web.port, log_level="warning",
                                                    access_log=False))
        self.threads = [threading.Thread(target=self.server.run, name="http", daemon=True),
                        threading.Thread(target=self._prepare, name="prepare", daemon=True)]
        for thread in self.threads:
            thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started and self.threads[0].is_alive() and time.monotonic() < deadline:
            time.sleep(0.05)
        if not self.server.started:
            raise GatewayError(f"cannot serve HTTP on {self.web.host}:{self.web.port} (is the port in use?)")

    def _prepare(self) -> None:
        self._guarded("prepare", self.dialogs.prepare)

    def idle(self) -> None:
        """About once a second: sessions idle for the session timeout end as abandoned (logged
        as a SessionAbandoned) and their memory is freed."""
        now = time.monotonic()
        if now - self.swept < 1.0:
            return
        self.swept = now
        for session in self.store.expire(self.web.session_timeout, now):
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
                              "status": "finished" if s.finished else "waiting" if s.pending else "live"}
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
            self.server.should_exit = True
            self.threads[0].join(timeout=10)
            self.client.shutdown()
