"""The gateway's HTTP side (Starlette): pages, answers, images, the survey and the admin page.

Every POST carries the session's CSRF token; the session id is a random value in an HttpOnly,
SameSite=Strict cookie; answers are checked against what the page offered; images are served
only by integer id and only those the session's page shows (anything else, `../` included,
is a 404); errors show a short message, never a stack trace.
"""
from __future__ import annotations

import io
import logging
from functools import lru_cache

import numpy as np
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException
from starlette.middleware import Middleware
from starlette.middleware.base import BaseHTTPMiddleware
from starlette.requests import Request
from starlette.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from starlette.routing import Route

from services.gateway.dialogs import WebDialogs
from services.gateway.sessions import LIKERT, MAX_TEXT, SURVEY, BadInput, SessionStore, WebSession, choice, \
    clean_text, image_choice, likert
from services.gateway.templates import render

log = logging.getLogger("gateway")
COOKIE = "opal_session"
MAX_BODY = 16_384  # bytes of a form


class SecurityHeaders(BaseHTTPMiddleware):
    async def dispatch(self, request: Request, call_next):
        if int(request.headers.get("content-length") or 0) > MAX_BODY:
            return HTMLResponse(render("not-ready", message="That request is too large."), status_code=413)
        response = await call_next(request)
        response.headers["Content-Security-Policy"] = "default-src 'self'; style-src 'self' 'unsafe-inline'"
        response.headers["X-Frame-Options"] = "DENY"
        response.headers["X-Content-Type-Options"] = "nosniff"
        response.headers["Referrer-Policy"] = "no-referrer"
        return response


def create_app(dialogs: WebDialogs, store: SessionStore, view: str = "pages", admin=None) -> Starlette:
    """`admin()` returns the admin page's figures (see GatewayService.admin_figures)."""

    def session_of(request: Request) -> WebSession | None:
        return store.get(request.cookies.get(COOKIE))

    def page_response(session: WebSession, error: str | None = None, status: int = 200) -> HTMLResponse:
        html = render("page", page=dialogs.page(session), csrf=session.csrf, error=error, max_text=MAX_TEXT,
                      survey=SURVEY, likert=LIKERT, chat=view == "chat" or dialogs.setup == "commands",
                      transcript=session.transcript, title=dialogs.setup)
        return HTMLResponse(html, status_code=status)

    def home(session: WebSession) -> RedirectResponse:
        response = RedirectResponse("/", status_code=303)
        response.set_cookie(COOKIE, session.id, httponly=True, samesite="strict")
        return response

    async def index(request: Request) -> Response:
        if not dialogs.ready:
            return HTMLResponse(render("not-ready", message="The system is getting ready. Please reload in a "
                                       "minute."), status_code=503)
        session = session_of(request)
        if session is None:
            return home(await run_in_threadpool(dialogs.start, store))
        return page_response(session)

    async def posted(request: Request) -> tuple[WebSession, dict]:
        session = session_of(request)
        if session is None:
            raise BadInput("your session has expired: reload the page")
        form = await request.form()
        session.check_csrf(form.get("csrf"))
        return session, form

    def respond(session: WebSession, form) -> None:
        """One answer, checked against the page it answers; a session's answers go one at a time
        (a double click cannot send a turn twice)."""
        with session.lock:
            page = dialogs.page(session)
            kind = page["kind"]
            if kind in ("describe", "reply"):
                dialogs.say(session, clean_text(form.get("text")))
            elif kind == "yes-no":
                dialogs.say(session, choice(form.get("answer"), ["yes", "no"]))
            elif kind == "pick":
                dialogs.say(session, dialogs.answer_text(page, image_choice(form.get("answer"), page["images"])))
            elif kind in ("guess", "confirm-action"):
                dialogs.finish(session, choice(form.get("answer"), ["yes", "no"]) == "yes")
            else:
                raise BadInput("this page takes no answer")

    async def answer(request: Request) -> Response:
        session, form = await posted(request)
        await run_in_threadpool(respond, session, form)
        return home(session)

    async def retry(request: Request) -> Response:
        session, _ = await posted(request)

        def again() -> None:
            with session.lock:
                dialogs.retry(session)
        await run_in_threadpool(again)
        return home(session)

    async def survey(request: Request) -> Response:
        session, form = await posted(request)
        comment = form.get("comment") or ""

        def fill() -> None:
            with session.lock:
                if dialogs.page(session)["kind"] != "survey":
                    raise BadInput("there is no survey to fill in now")
                dialogs.survey(session, likert(form), clean_text(comment) if comment.strip() else "")
        await run_in_threadpool(fill)
        return home(session)

    async def new(request: Request) -> Response:
        await posted(request)
        return home(await run_in_threadpool(dialogs.start, store))

    @lru_cache(maxsize=4096)
    def png(image: int) -> bytes:
        from PIL import Image
        pixels = np.asarray(dialogs.world.render(image))
        buffer = io.BytesIO()
        Image.fromarray(pixels.astype(np.uint8)).save(buffer, format="PNG")
        return buffer.getvalue()

    async def image(request: Request) -> Response:
        session = session_of(request)
        image_id = request.path_params["image_id"]
        if session is None or image_id not in dialogs.visible_images(session):
            raise HTTPException(404)
        return Response(await run_in_threadpool(png, image_id), media_type="image/png",
                        headers={"Cache-Control": "private, max-age=3600"})

    async def admin_page(request: Request) -> Response:
        return HTMLResponse(render("admin", title="admin", **admin()))

    async def admin_plot(request: Request) -> Response:
        return Response(await run_in_threadpool(plot_admin, admin()), media_type="image/png")

    async def healthz(request: Request) -> Response:
        return JSONResponse({"ready": dialogs.ready, "setup": dialogs.setup,
                             "sessions": len(store.all())})

    async def bad_input(request: Request, exc: BadInput) -> Response:
        session = session_of(request)
        if session is None:
            return HTMLResponse(render("not-ready", message=str(exc)), status_code=400)
        return page_response(session, error=str(exc), status=400)

    async def http_error(request: Request, exc: HTTPException) -> Response:
        return HTMLResponse(render("not-ready", message="Not found." if exc.status_code == 404 else "Not allowed."),
                            status_code=exc.status_code)

    async def server_error(request: Request, exc: Exception) -> Response:
        log.exception("gateway error on %s", request.url.path)
        return HTMLResponse(render("not-ready", message="Something went wrong on our side. Please reload."),
                            status_code=500)

    routes = [Route("/", index), Route("/answer", answer, methods=["POST"]), Route("/retry", retry, methods=["POST"]),
              Route("/survey", survey, methods=["POST"]), Route("/new", new, methods=["POST"]),
              Route("/image/{image_id:int}", image), Route("/admin", admin_page), Route("/admin/plot.png", admin_plot),
              Route("/healthz", healthz)]
    return Starlette(routes=routes, middleware=[Middleware(SecurityHeaders)],
                     exception_handlers={BadInput: bad_input, HTTPException: http_error, Exception: server_error})


def plot_admin(figures: dict) -> bytes:
    """Success rate over finished dialogs, and labels per predicate (matplotlib, PNG)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3))
    outcomes = figures["outcomes"]
    if outcomes:
        left.plot(np.arange(1, len(outcomes) + 1), np.cumsum(outcomes) / np.arange(1, len(outcomes) + 1))
    left.set(title="success rate", xlabel="finished dialogs", ylim=(0, 1))
    top = figures["labels"][:15]
    right.barh([p for p, _ in top], [n for _, n in top])
    right.set(title="labels by predicate")
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    return buffer.getvalue()
