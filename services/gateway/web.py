"""The gateway's HTTP side (Starlette): pages, answers, images, the survey and the admin page.

Every POST carries the session's CSRF token; the session id is a random value in an HttpOnly,
SameSite=Strict cookie (Secure behind HTTPS); answers are checked against what the page offered;
images are served only by integer id and only those the session's page shows (anything else,
`../` included, is a 404); errors show a short message, never a stack trace. /admin and its plot
need the admin token (`?token=`, then an HttpOnly cookie), compared in constant time. Before any
of that, `Guard` answers only the Host names allowed, and reads a request's body (chunked or not)
only up to MAX_BODY bytes and BODY_TIMEOUT seconds.
"""
from __future__ import annotations

import asyncio
import hmac
import io
import logging
from functools import lru_cache

import numpy as np
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException
from starlette.datastructures import Headers
from starlette.middleware import Middleware
from starlette.requests import Request
from starlette.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from starlette.routing import Route

from services.gateway.dialogs import WebDialogs
from services.gateway.limits import BODY_TIMEOUT, MAX_BODY
from services.gateway.sessions import CANNOT_TELL, LIKERT, MAX_TEXT, SURVEY, BadInput, SessionsFull, SessionStore, \
    WebSession, choice, clean_text, image_choice, likert
from services.gateway.templates import SCRIPT, render

log = logging.getLogger("gateway")
COOKIE = "opal_session"
ADMIN_COOKIE = "opal_admin"
START_PAGE = "To the start page"  # the link of a page that is no step of the dialog (reloading it would not help)


LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1")
SECURITY_HEADERS = [(b"content-security-policy", b"default-src 'self'; style-src 'self' 'unsafe-inline'"),
                    (b"x-frame-options", b"DENY"), (b"x-content-type-options", b"nosniff"),
                    (b"referrer-policy", b"no-referrer")]


def host_name(header: str) -> str:
    """The name of a Host header, without its port ("[::1]:8000" -> "::1"), lower case."""
    header = header.strip().lower()
    if header.startswith("["):
        return header[1:header.find("]")] if "]" in header else ""
    return header.rsplit(":", 1)[0] if header.count(":") == 1 else header


class TooLarge(Exception):
    pass


class Guard:
    """ASGI middleware in front of every route: a Host outside `allowed_hosts` gets a 400 (a
    page served under any name helps DNS rebinding); the body is read here, whole, before the
    app sees it, and refused with a 413 beyond MAX_BODY bytes whether it came with a
    Content-Length or chunked, or with a 408 when it takes longer than BODY_TIMEOUT; both close
    the connection. Every response gets the security headers."""

    def __init__(self, app, allowed_hosts: frozenset[str] = frozenset(LOOPBACK_NAMES)):
        self.app, self.allowed_hosts = app, frozenset(h.lower() for h in allowed_hosts)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = Headers(scope=scope)
        if host_name(headers.get("host", "")) not in self.allowed_hosts:
            return await self.refuse(send, 400, "This server does not answer to that address.")
        declared = headers.get("content-length", "0")
        if not declared.isdigit() or int(declared) > MAX_BODY:
            return await self.refuse(send, 413, "That request is too large.")
        try:
            async with asyncio.timeout(BODY_TIMEOUT):
                body = await self.read_body(receive)
        except TooLarge:
            return await self.refuse(send, 413, "That request is too large.")
        except TimeoutError:
            return await self.refuse(send, 408, "That request took too long to arrive.")
        if body is None:  # the client left
            return
        sent = False

        async def replay():
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()  # after the body: only the disconnect is left

        async def secured(message):
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", []), *SECURITY_HEADERS]}
            await send(message)
        await self.app(scope, replay, secured)

    @staticmethod
    async def read_body(receive) -> bytes | None:
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return None
            chunks.append(message.get("body", b""))
            size += len(chunks[-1])
            if size > MAX_BODY:
                raise TooLarge
            if not message.get("more_body", False):
                return b"".join(chunks)

    @staticmethod
    async def refuse(send, status: int, message: str) -> None:
        headers = {"connection": "close", **{k.decode(): v.decode() for k, v in SECURITY_HEADERS}}
        await HTMLResponse(render("not-ready", message=message), status_code=status, headers=headers)(
            {"type": "http"}, None, send)


def create_app(dialogs: WebDialogs, store: SessionStore, view: str = "pages", admin=None,
               admin_token: str = "", allowed_hosts=LOOPBACK_NAMES, secure_cookies: bool = False) -> Starlette:
    """`admin()` returns the admin page's figures (see GatewayService.admin_figures); the admin
    pages answer only requests that carry `admin_token` (none: the admin pages are off).
    `secure_cookies`: the pages are served over HTTPS (by a proxy in front), so the cookies
    travel only there."""
    site = Site(dialogs, store, view, admin, admin_token, secure_cookies)
    return Starlette(routes=site.routes(), middleware=[Middleware(Guard, allowed_hosts=frozenset(allowed_hosts))],
                     exception_handlers=site.exception_handlers())


class Site:
    """The routes and error pages of one app, and what they share: the dialogs, the session store
    and the settings create_app was given."""

    def __init__(self, dialogs: WebDialogs, store: SessionStore, view: str, admin, admin_token: str,
                 secure_cookies: bool):
        self.dialogs, self.store, self.view, self.admin = dialogs, store, view, admin
        self.admin_token, self.secure_cookies = admin_token, secure_cookies
        self.png = lru_cache(maxsize=4096)(self.render_png)  # one cache per app, as its world is

    def routes(self) -> list[Route]:
        return [Route("/", self.index), Route("/opal.js", self.script),
                Route("/answer", self.answer, methods=["POST"]), Route("/retry", self.retry, methods=["POST"]),
                Route("/survey", self.survey, methods=["POST"]), Route("/new", self.new, methods=["POST"]),
                Route("/image/{image_id:int}", self.image), Route("/admin", self.admin_page),
                Route("/admin/plot.png", self.admin_plot), Route("/healthz", self.healthz)]

    def exception_handlers(self) -> dict:
        return {BadInput: self.bad_input, SessionsFull: self.busy, HTTPException: self.http_error,
                Exception: self.server_error}

    def session_of(self, request: Request) -> WebSession | None:
        return self.store.get(request.cookies.get(COOKIE))

    def page_response(self, session: WebSession, error: str | None = None, status: int = 200) -> HTMLResponse:
        dialogs = self.dialogs
        html = render("page", page=dialogs.page(session), csrf=session.csrf, error=error, max_text=MAX_TEXT,
                      survey=SURVEY, likert=LIKERT, chat=self.view == "chat" or dialogs.skill.chat,
                      transcript=session.transcript, title=dialogs.setup, noun=dialogs.skill.noun,
                      unreported=session.unreported)
        return HTMLResponse(html, status_code=status)

    def home(self, session: WebSession) -> RedirectResponse:
        response = RedirectResponse("/", status_code=303)
        response.set_cookie(COOKIE, session.id, httponly=True, samesite="strict", secure=self.secure_cookies)
        return response

    async def script(self, request: Request) -> Response:
        return Response(SCRIPT, media_type="text/javascript", headers={"Cache-Control": "no-cache"})

    async def index(self, request: Request) -> Response:
        if not self.dialogs.ready:
            return HTMLResponse(render("not-ready", message="The system is getting ready. Please reload in a "
                                       "minute."), status_code=503)
        session = self.session_of(request)
        if session is None:
            return self.home(await run_in_threadpool(self.dialogs.start, self.store))
        return self.page_response(session)

    async def posted(self, request: Request) -> tuple[WebSession, dict]:
        session = self.session_of(request)
        if session is None:
            raise BadInput("your session has expired: reload the page")
        form = await request.form()
        session.check_csrf(form.get("csrf"))
        return session, form

    def respond(self, session: WebSession, form) -> None:
        """One answer, checked against the page it answers; a session's answers go one at a time
        (a double click cannot send a turn twice). The answer is written to the store before the
        gateway waits for the services, so a gateway killed meanwhile resumes with it."""
        dialogs, store = self.dialogs, self.store

        def keep(changed: WebSession) -> None:
            changed.answered = True
            store.save(changed)

        def ended(changed: WebSession) -> None:  # counted for the admin page as soon as it is kept
            store.finished(changed)
            keep(changed)

        with session.lock:
            page = dialogs.page(session)
            kind = page["kind"]
            if kind == "consent":
                dialogs.record(session, page, choice(form.get("answer"), ["agree"]))  # the study's record of consent
                session.consented = True
            elif kind in ("describe", "reply"):
                text = clean_text(form.get("text"))
                dialogs.answer(session, page, text, text, keep)
            elif kind == "yes-no":
                value = choice(form.get("answer"), ["yes", "no"] + ([CANNOT_TELL] if page.get("can_tell") else []))
                dialogs.answer(session, page, value, dialogs.answer_text(page, value), keep)
            elif kind == "pick":
                picked = image_choice(form.get("answer"), page["images"])
                dialogs.answer(session, page, "none of these" if picked is None else str(picked),
                               dialogs.answer_text(page, picked), keep)
            elif kind in ("guess", "confirm-action"):
                value = choice(form.get("answer"), ["yes", "no"])
                dialogs.record(session, page, value)
                dialogs.finish(session, value == "yes", ended)
            else:
                raise BadInput("this page takes no answer")
            keep(session)

    async def answer(self, request: Request) -> Response:
        session, form = await self.posted(request)
        await run_in_threadpool(self.respond, session, form)
        return self.home(session)

    async def retry(self, request: Request) -> Response:
        session, _ = await self.posted(request)

        def again() -> None:
            with session.lock:
                self.dialogs.retry(session)
                self.store.save(session)
        await run_in_threadpool(again)
        return self.home(session)

    async def survey(self, request: Request) -> Response:
        session, form = await self.posted(request)
        comment = form.get("comment") or ""

        def fill() -> None:
            with session.lock:
                if self.dialogs.page(session)["kind"] != "survey":
                    raise BadInput("there is no survey to fill in now")
                self.dialogs.survey(session, likert(form), clean_text(comment) if comment.strip() else "")
                self.store.save(session)
        await run_in_threadpool(fill)
        return self.home(session)

    async def new(self, request: Request) -> Response:
        await self.posted(request)
        return self.home(await run_in_threadpool(self.dialogs.start, self.store))

    def render_png(self, image: int) -> bytes:
        from PIL import Image
        pixels = np.asarray(self.dialogs.world.render(image))
        buffer = io.BytesIO()
        Image.fromarray(pixels.astype(np.uint8)).save(buffer, format="PNG")
        return buffer.getvalue()

    async def image(self, request: Request) -> Response:
        session = self.session_of(request)
        image_id = request.path_params["image_id"]
        if session is None or image_id not in self.dialogs.visible_images(session):
            raise HTTPException(404)
        return Response(await run_in_threadpool(self.png, image_id), media_type="image/png",
                        headers={"Cache-Control": "private, max-age=3600"})

    def authorised(self, request: Request) -> bool:
        given = request.query_params.get("token") or request.cookies.get(ADMIN_COOKIE) or ""
        return bool(self.admin_token) and hmac.compare_digest(given.encode(), self.admin_token.encode())

    async def admin_page(self, request: Request) -> Response:
        if not self.admin_token:
            return HTMLResponse(render("not-ready", message="The admin page is off: this gateway serves beyond this "
                                       "machine, and was started without --admin-token."), status_code=403)
        if not self.authorised(request):
            return HTMLResponse(render("not-ready", message="The admin page needs its token: open the admin "
                                       "address that opal web printed when it started (/admin?token=…).",
                                       link=START_PAGE), status_code=403)
        if "token" in request.query_params:  # into a cookie, out of the address bar and the history
            response = RedirectResponse("/admin", status_code=303)
            response.set_cookie(ADMIN_COOKIE, self.admin_token, httponly=True, samesite="strict", path="/admin",
                                secure=self.secure_cookies)
            return response
        return HTMLResponse(render("admin", title="admin", **self.admin()))

    async def admin_plot(self, request: Request) -> Response:
        if not self.authorised(request):
            raise HTTPException(403)
        return Response(await run_in_threadpool(plot_admin, self.admin()), media_type="image/png")

    async def healthz(self, request: Request) -> Response:
        return JSONResponse({"ready": self.dialogs.ready, "setup": self.dialogs.setup,
                             "sessions": len(self.store.all())})

    async def bad_input(self, request: Request, exc: BadInput) -> Response:
        session = self.session_of(request)
        if session is None:
            return HTMLResponse(render("not-ready", message=str(exc)), status_code=400)
        return self.page_response(session, error=str(exc), status=400)

    async def busy(self, request: Request, exc: SessionsFull) -> Response:
        log.warning("new session refused: %s", exc)
        return HTMLResponse(render("not-ready", message="The study is busy right now: every place is taken. Please "
                                   "try again in a few minutes."), status_code=503, headers={"Retry-After": "120"})

    async def http_error(self, request: Request, exc: HTTPException) -> Response:
        return HTMLResponse(render("not-ready", message="Not found." if exc.status_code == 404 else "Not allowed.",
                                   link=START_PAGE), status_code=exc.status_code)

    async def server_error(self, request: Request, exc: Exception) -> Response:
        log.exception("gateway error on %s", request.url.path)
        return HTMLResponse(render("not-ready", message="Something went wrong on our side. Please reload."),
                            status_code=500)


def admin_figure(figures: dict):
    """Success rate over finished dialogs, and labels per predicate (a matplotlib Figure):
    integer ticks and fixed ranges, and a note instead of an empty axis before the first dialog."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator
    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3))
    outcomes = figures["outcomes"]
    n = np.arange(1, len(outcomes) + 1)
    if outcomes:
        left.plot(n, np.cumsum(outcomes) / n, marker="o")
    else:
        left.text(0.5, 0.5, "no finished dialog yet", ha="center", va="center", transform=left.transAxes)
    left.set(title="success rate so far", xlabel="finished dialogs", ylim=(-0.05, 1.05),
             xlim=(0.5, max(len(n), 1) + 0.5))
    left.xaxis.set_major_locator(MaxNLocator(integer=True, min_n_ticks=1))
    top = figures["labels"][:15]
    if top:
        positions = np.arange(len(top))
        right.barh(positions, [c for _, c in top][::-1])  # the most labelled on top
        right.set_yticks(positions, [p for p, _ in top][::-1])
        for label in right.get_yticklabels():
            label.set_parse_math(False)  # a predicate is what a person typed ("$\frac{$"), not TeX
        right.set_xlim(0, max(c for _, c in top) * 1.1)
    else:
        right.text(0.5, 0.5, "no labels yet", ha="center", va="center", transform=right.transAxes)
        right.set_yticks([])
    right.xaxis.set_major_locator(MaxNLocator(integer=True, min_n_ticks=1))
    right.set(title="labels by predicate", xlabel="labels")
    fig.tight_layout()
    return fig


def plot_admin(figures: dict) -> bytes:
    """The admin figure as a PNG."""
    import matplotlib.pyplot as plt
    fig = admin_figure(figures)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    return buffer.getvalue()
