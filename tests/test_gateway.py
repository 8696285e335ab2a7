"""The web gateway's checks on what a browser sends, and its HTTP rules (path traversal, length
and size limits, CSRF, no stack traces), on the in-memory bus with no services behind it."""
from __future__ import annotations

import logging
import re
import threading

import pytest
from starlette.testclient import TestClient

from schemas.codec import encode
from schemas.messages import BusError
from services.gateway.dialogs import WebDialogs
from services.gateway.sessions import MAX_SESSIONS, MAX_TEXT, SURVEY, BadInput, SessionStore, choice, clean_text, \
    image_choice, likert
from services.gateway.web import admin_figure, create_app, plot_admin
from services.runtime.bus import InMemoryBus
from services.runtime.service import Settings
from services.simulator.client import DialogClient


def test_text_is_trimmed_and_limited():
    assert clean_text("  bring   dave\n a coffee ") == "bring dave a coffee"
    assert len(clean_text("x" * MAX_TEXT)) == MAX_TEXT
    for bad in ("", "   ", None, "x" * (MAX_TEXT + 1)):
        with pytest.raises(BadInput):
            clean_text(bad)


def test_only_offered_answers_and_images_are_accepted():
    assert choice("yes", ["yes", "no"]) == "yes"
    with pytest.raises(BadInput):
        choice("maybe", ["yes", "no"])
    assert image_choice("12", [3, 12]) == 12 and image_choice("none", [3]) is None
    for bad in ("13", "-3", "../12", "12/../3", "", None, "1e3"):
        with pytest.raises(BadInput):
            image_choice(bad, [3, 12])


def test_the_survey_needs_every_answer_on_the_scale():
    full = {key: "2" for key, _ in SURVEY}
    assert likert(full) == {key: 2 for key, _ in SURVEY}
    for broken in ({**full, SURVEY[0][0]: "5"}, {**full, SURVEY[0][0]: "-1"}, {k: v for k, v in list(full.items())[1:]}):
        with pytest.raises(BadInput):
            likert(broken)


def test_sessions_have_unguessable_ids_and_the_oldest_finished_are_forgotten():
    store = SessionStore()
    first = store.new("commands", None)
    assert store.get(first.id) is first and store.get("nope") is None and store.get(None) is None
    assert len(first.id) >= 24 and first.id != first.csrf
    with pytest.raises(BadInput):
        first.check_csrf("forged")
    first.check_csrf(first.csrf)
    first.outcome = True
    for _ in range(MAX_SESSIONS):
        store.new("commands", None)
    assert store.get(first.id) is None and len(store.all()) == MAX_SESSIONS


def test_idle_sessions_are_forgotten_and_the_unfinished_returned_as_abandoned():
    store = SessionStore()
    idle, done, busy, fresh, viewed = (store.new("commands", None) for _ in range(5))
    done.survey = {"again": 3}
    for session in (idle, done, busy, fresh):
        session.answered = True
    for session in (idle, done, busy, viewed):  # viewed: a page nobody answered, not an abandoned dialog
        session.seen -= 100
    taken = threading.Event()
    release = threading.Event()

    def hold():  # a turn in progress: the session is not idle, however long the services take
        with busy.lock:
            taken.set()
            release.wait(10)
    worker = threading.Thread(target=hold)
    worker.start()
    taken.wait(10)
    try:
        assert store.expire(60) == [idle] and store.abandoned == 1
    finally:
        release.set()
        worker.join()
    assert store.get(idle.id) is None and store.get(done.id) is None  # memory freed, finished or not
    assert store.get(viewed.id) is None
    assert store.get(fresh.id) is fresh and store.get(busy.id) is busy  # and get() marks it seen again
    assert store.expire(60) == []


def test_admin_plots_have_integer_ticks_and_sensible_ranges_from_the_first_dialog():
    import matplotlib.pyplot as plt
    fig = admin_figure({"outcomes": [1.0], "labels": [("red", 3), ("soft", 1)]})
    success, labels = fig.axes
    assert success.get_xlim() == (0.5, 1.5) and success.get_ylim() == (-0.05, 1.05)
    assert [t for t in success.get_xticks() if 0.5 <= t <= 1.5] == [1.0]
    assert all(float(t).is_integer() for t in labels.get_xticks())
    assert [t.get_text() for t in labels.get_yticklabels()] == ["soft", "red"]  # the most labelled on top
    plt.close(fig)
    empty = admin_figure({"outcomes": [], "labels": []})
    assert [t.get_text() for t in empty.axes[0].texts] == ["no finished dialog yet"] and not empty.axes[0].lines
    plt.close(empty)


FIGURES = {"live": 0, "finished": 0, "abandoned": 0, "success": "-", "outcomes": [], "sessions": [], "labels": [],
           "models": []}


@pytest.fixture()
def served(tmp_path):
    bus = InMemoryBus()
    settings = Settings(ns="unit", run_dir=tmp_path / "run")
    dialogs = WebDialogs(DialogClient(bus, "unit"), settings, "commands", "web", world=None, reply_timeout=0.2)
    client = TestClient(create_app(dialogs, SessionStore(), "chat", admin=lambda: FIGURES, admin_token="s3cret"),
                        raise_server_exceptions=False, base_url="http://localhost:8000")
    yield client, bus
    bus.close()


@pytest.fixture()
def app(served):
    return served[0]


def test_admin_needs_its_token(served):
    app, _ = served
    for path in ("/admin", "/admin?token=wrong", "/admin/plot.png", "/admin/plot.png?token=s3cre"):
        response = app.get(path)
        assert response.status_code == 403 and "Traceback" not in response.text
    page = app.get("/admin?token=s3cret")  # then a cookie, and the token leaves the address bar
    assert page.status_code == 200 and "0 live, 0 finished, 0 abandoned" in page.text and str(page.url).endswith(
        "/admin")
    plot = app.get("/admin/plot.png")
    assert plot.status_code == 200 and plot.content.startswith(b"\x89PNG")


def test_a_service_error_on_the_dialog_is_shown_as_it_is_and_logged(served, caplog):
    app, bus = served

    def fail(key, payload):  # the policy of a deployment that cannot decide this dialog
        error = BusError(service="policy", instance="p-1", source_key=key,
                         error="failed: ValueError: unknown agent 'web'", count=1)
        bus.publish(error.key("unit"), encode(error))
    bus.subscribe("opal/unit/dialog/*/user", fail)
    page = app.get("/")
    with caplog.at_level(logging.WARNING, logger="gateway"):
        failed = app.post("/answer", data={"csrf": csrf_of(page), "text": "bring dave a coffee"})
    assert failed.status_code == 200 and "unknown agent &#39;web&#39;" in failed.text and "Try again" in failed.text
    assert "not answering" not in failed.text and "Traceback" not in failed.text
    assert any("unknown agent 'web'" in record.getMessage() for record in caplog.records)


def csrf_of(response) -> str:
    return re.search(r'name="csrf" value="([^"]+)"', response.text).group(1)


def test_http_rules(app):
    page = app.get("/")
    assert page.status_code == 200 and "What should the robot do?" in page.text
    cookie = page.headers.get("set-cookie") or "".join(r.headers.get("set-cookie", "") for r in page.history)
    assert "httponly" in cookie.lower() and "samesite=strict" in cookie.lower()
    assert page.headers["x-frame-options"] == "DENY" and "default-src 'self'" in page.headers["content-security-policy"]
    for path in ("/image/../../etc/passwd", "/image/..%2f..%2fetc%2fpasswd", "/image/7", "/image/-1", "/nowhere"):
        response = app.get(path)
        assert response.status_code == 404 and "Traceback" not in response.text
    csrf = csrf_of(page)
    assert app.post("/answer", data={"csrf": "forged", "text": "hi"}).status_code == 400
    assert app.post("/answer", data={"csrf": csrf, "text": "x" * (MAX_TEXT + 1)}).status_code == 400
    assert app.post("/answer", content=b"text=" + b"x" * 20_000,
                    headers={"content-type": "application/x-www-form-urlencoded"}).status_code == 413
    assert app.post("/survey", data={"csrf": csrf}).status_code == 400  # no survey before the dialog ends


def test_no_services_behind_the_gateway_keeps_the_answer_and_says_so(app):
    page = app.get("/")
    away = app.post("/answer", data={"csrf": csrf_of(page), "text": "bring dave a coffee"})
    assert away.status_code == 200 and "not answering right now" in away.text
    again = app.post("/retry", data={"csrf": csrf_of(page)})
    assert "not answering right now" in again.text and "bring dave a coffee" in again.text  # kept, in the chat


def test_a_double_submit_sends_the_turn_once(app):
    from concurrent.futures import ThreadPoolExecutor
    page = app.get("/")
    form = {"csrf": csrf_of(page), "text": "bring dave a coffee"}
    with ThreadPoolExecutor(2) as pool:
        statuses = sorted(pool.map(lambda _: app.post("/answer", data=form).status_code, range(2)))
    assert statuses == [200, 400]  # the second found the first's page: no answer expected there
    assert app.get("/").text.count("bring dave a coffee") == 1


def test_admin_plot_shows_a_predicate_as_typed_not_as_tex():
    png = plot_admin({"outcomes": [1.0], "labels": [("$\\frac{$", 2), ("red", 1)]})
    assert png.startswith(b"\x89PNG")
