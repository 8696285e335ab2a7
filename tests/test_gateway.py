"""The web gateway's checks on what a browser sends, and its HTTP rules (path traversal, length
and size limits, CSRF, no stack traces), on the in-memory bus with no services behind it."""
from __future__ import annotations

import logging
import re
import sqlite3
import threading
import time

import pytest
from starlette.testclient import TestClient

from schemas.codec import decode, encode
from schemas.messages import BusError, CommandAct, Committed, Outcome, SystemAct
from services.gateway.dialogs import WebDialogs
from services.gateway.service import PrintableLog, WebSettings
from services.gateway.sessions import MAX_SESSIONS, MAX_TEXT, SURVEY, BadInput, SessionStore, choice, clean_text, \
    image_choice, likert, printable
from services.gateway.web import admin_figure, create_app, host_name, plot_admin
from services.skills.commands import command_dialog_state as command_state
from services.runtime.bus import InMemoryBus
from services.runtime.settings import Settings
from services.runtime.client import DialogClient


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
    store = SessionStore()
    client = TestClient(create_app(dialogs, store, "chat", admin=lambda: FIGURES, admin_token="s3cret"),
                        raise_server_exceptions=False, base_url="http://localhost:8000")
    client.store, client.dialogs = store, dialogs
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


def test_new_sessions_beyond_the_cap_get_the_busy_page_and_finished_ones_make_room(tmp_path):
    bus = InMemoryBus()
    dialogs = WebDialogs(DialogClient(bus, "unit"), Settings(ns="unit", run_dir=tmp_path), "commands", "web",
                         world=None, reply_timeout=0.2)
    store = SessionStore(cap=3)
    app = create_app(dialogs, store, "chat")
    visitors = [TestClient(app, raise_server_exceptions=False, base_url="http://localhost") for _ in range(4)]
    assert [v.get("/").status_code for v in visitors[:3]] == [200, 200, 200]
    busy = visitors[3].get("/")
    assert busy.status_code == 503 and "busy" in busy.text and busy.headers["retry-after"]
    assert "Traceback" not in busy.text and len(store.all()) == 3  # no growth
    assert visitors[0].get("/").status_code == 200  # the sessions already open carry on
    store.all()[0].outcome = True  # a finished dialog makes room for one more
    assert visitors[3].get("/").status_code == 200 and len(store.all()) == 3
    bus.close()


def test_bodies_are_limited_when_chunked_too(app):
    page = app.get("/")

    def chunks():  # no Content-Length: the body arrives chunked
        for _ in range(64):
            yield b"x" * 16_384
    chunked = app.post("/answer", content=chunks(), headers={"content-type": "application/x-www-form-urlencoded"})
    assert chunked.status_code == 413 and "too large" in chunked.text
    assert chunked.headers["connection"] == "close"
    bogus = app.post("/answer", content=b"csrf=x", headers={"content-length": "-5",
                                                           "content-type": "application/x-www-form-urlencoded"})
    assert bogus.status_code in (400, 413)
    small = app.post("/answer", content=iter([f"csrf={csrf_of(page)}&".encode(), b"text=bring+dave+a+coffee"]),
                     headers={"content-type": "application/x-www-form-urlencoded"})
    assert small.status_code == 200 and "bring dave a coffee" in small.text  # a small chunked form still works


def test_only_the_allowed_host_names_are_answered(app):
    assert host_name("LocalHost:8000") == "localhost" and host_name("[::1]:8000") == "::1"
    assert host_name("::1") == "::1" and host_name("example.org") == "example.org"
    for host in ("localhost:8000", "127.0.0.1:8000", "[::1]:8000"):
        assert app.get("/healthz", headers={"host": host}).status_code == 200
    for host in ("evil.example", "evil.example:8000", "localhost.evil.example", ""):
        refused = app.get("/", headers={"host": host})
        assert refused.status_code == 400 and "does not answer to that address" in refused.text
        assert refused.headers["x-frame-options"] == "DENY"


def test_web_settings_beyond_loopback_warn_and_need_an_explicit_admin_token():
    local = WebSettings()
    assert local.loopback and local.admin_token and not local.warnings()
    assert local.allowed_hosts == {"127.0.0.1", "localhost", "::1"}
    public = WebSettings(host="0.0.0.0", allow_hosts=["Study.Example.org"])
    assert not public.loopback and public.admin_token == ""  # the admin pages are off
    assert public.allowed_hosts == {"127.0.0.1", "localhost", "::1", "study.example.org"}  # not "0.0.0.0"
    first, admin = public.warnings()
    assert "beyond this machine" in first and "study.example.org" in first and "admin pages are off" in admin
    named = WebSettings(host="192.0.2.7", admin_token="given-token-xyz")
    assert "192.0.2.7" in named.allowed_hosts and "admin pages are on" in named.warnings()[1]
    assert WebSettings(host="::1").loopback and WebSettings(host="127.0.0.2").loopback


def test_admin_pages_are_off_without_a_token_and_cookies_are_secure_behind_https(tmp_path):
    bus = InMemoryBus()
    dialogs = WebDialogs(DialogClient(bus, "unit"), Settings(ns="unit", run_dir=tmp_path), "commands", "web",
                         world=None, reply_timeout=0.2)
    app = TestClient(create_app(dialogs, SessionStore(), admin=lambda: FIGURES, admin_token="",
                                allowed_hosts=("study.example.org",), secure_cookies=True),
                     raise_server_exceptions=False, base_url="https://study.example.org")
    for path in ("/admin", "/admin?token=", "/admin/plot.png"):
        assert app.get(path).status_code == 403
    assert "admin page is off" in app.get("/admin").text
    first = app.get("/", follow_redirects=False)
    cookie = first.headers["set-cookie"].lower()
    assert first.status_code == 303 and "secure" in cookie and "httponly" in cookie and "samesite=strict" in cookie
    bus.close()


def test_control_characters_never_reach_a_terminal_or_a_log(caplog):
    assert clean_text("red\x1b[31m\x07 mug\u202e\x7f\x9b") == "red[31m mug"
    assert clean_text("bring\tdave\na coffee") == "bring dave a coffee"  # whitespace stays a space
    assert clean_text("=HYPERLINK(\"x\") 🙂") == "=HYPERLINK(\"x\") 🙂"  # printable text is kept as typed
    with pytest.raises(BadInput):
        clean_text("\x1b\x07")
    assert printable("a\x1b[2Jb\x07\u202e") == "a\\x1b[2Jb\\x07\\u202e"
    record = logging.LogRecord("gateway", logging.WARNING, __file__, 1, "session %s: %s", ("web-1", "\x1b]0;owned\x07"),
                               None)
    assert PrintableLog().filter(record) and record.getMessage() == "session web-1: \\x1b]0;owned\\x07"


class FakeServices:
    """A policy that executes every command at once, and a trainer that acknowledges outcomes
    (from another thread, as over a real bus) unless stopped."""

    def __init__(self, bus):
        self.bus, self.trainer_stopped, self.outcomes = bus, True, []
        bus.subscribe("opal/unit/dialog/*/user", self.act)
        bus.subscribe("opal/unit/dialog/*/outcome", self.outcome)

    def act(self, key, payload):
        turn = decode(payload)
        act = SystemAct(state=turn.state, act="execute", text="I will bring the coffee to Dave.",
                        command=CommandAct(kind="execute", action="bring", args={"patient": "coffee"}))
        self.bus.publish(act.key("unit"), encode(act))

    def outcome(self, key, payload):
        outcome = decode(payload)
        self.outcomes.append(outcome)
        if not self.trainer_stopped:
            committed = Committed(session=outcome.state.session, labels=0)
            threading.Timer(0.01, self.bus.publish, (committed.key("unit"), encode(committed))).start()


def test_the_guess_page_keeps_the_answer_while_the_trainer_is_away_and_delivers_it_later(served):
    app, bus = served
    services = FakeServices(bus)
    page = app.get("/")
    confirm = app.post("/answer", data={"csrf": csrf_of(page), "text": "bring dave a coffee"})
    assert "Did I get it right?" in confirm.text
    kept = app.post("/answer", data={"csrf": csrf_of(page), "answer": "yes"})  # no trainer answers
    assert kept.status_code == 200 and "Your answer is kept" in kept.text and "fill in the survey" in kept.text
    assert services.outcomes and all(o.success for o in services.outcomes)  # sent, not stored yet
    (session,) = app.store.all()
    assert session.unreported is not None and session.outcome is True
    services.trainer_stopped = False
    dialogs = app.dialogs
    assert dialogs.deliver(session, timeout=5.0) and session.unreported is None
    assert "Your answer is kept" not in app.get("/").text
    assert dialogs.deliver(session, timeout=5.0)  # nothing left to send


def test_sessions_survive_in_sqlite_and_each_gateway_resumes_only_its_own(tmp_path, caplog):
    path = tmp_path / "run" / "web-sessions.sqlite"
    store = SessionStore(path, "commands/web")
    state = command_state("web-abc", "web", "web-abc", False, explore=False, beam_size=10, speaker="")
    session = store.new("commands", state)
    session.answered, session.pending, session.outcome = True, "bring dave a coffee", True
    session.transcript.append(("you", "bring dave a coffee"))
    session.act = SystemAct(state=state, act="confirm", text="Bring the coffee to Dave?",
                            command=CommandAct(kind="confirm", action="bring"))
    session.unreported = Outcome(state=state, target=-1, guess=-1, success=True)
    store.save(session)
    store.finished(session)
    other = SessionStore(path, "objects/inquisitive-web")
    other.new("objects", state)
    store.close()
    other.close()
    again = SessionStore(path, "commands/web")
    (resumed,) = again.all()
    assert (resumed.id, resumed.csrf, resumed.state, resumed.act, resumed.pending, resumed.transcript) == (
        session.id, session.csrf, session.state, session.act, session.pending, session.transcript)
    assert resumed.unreported == session.unreported and resumed.outcome is True and resumed.answered
    assert again.outcomes == [True]
    assert again.get(session.id) is resumed and time.monotonic() - resumed.seen < 5
    assert path.stat().st_mode & 0o077 == 0  # the cookies' values: the owner's only
    with sqlite3.connect(path) as db:
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        db.execute("UPDATE sessions SET data = ? WHERE scope = 'objects/inquisitive-web'", (b"{not json",))
    resumed.seen -= 100
    assert again.expire(60) == [resumed] and again.abandoned == 1
    again.close()
    with caplog.at_level(logging.WARNING, logger="gateway"):
        broken = SessionStore(path, "objects/inquisitive-web")
    assert broken.all() == [] and any("cannot be resumed" in r.getMessage() for r in caplog.records)
    assert SessionStore(path, "commands/web").all() == [] and SessionStore(path, "commands/web").abandoned == 1


@pytest.fixture()
def http(app):
    """The app behind the gateway's real HTTP server (a 2 s head timeout, 4 connections)."""
    from services.gateway.server import http_server
    from services.runtime.launch import free_port
    port = free_port()
    server = http_server(app.app, "127.0.0.1", port, max_connections=4, header_timeout=2.0)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.02)
    yield port
    server.should_exit = True
    thread.join(timeout=10)


def closed_by_server(sock, within: float) -> bytes | None:
    """What the server sent before closing `sock` within `within` seconds (None: still open)."""
    sock.settimeout(within)
    received = b""
    try:
        while chunk := sock.recv(4096):
            received += chunk
    except TimeoutError:
        return None
    except ConnectionResetError:
        pass
    return received


def test_idle_and_slow_header_connections_are_closed_and_connections_are_capped(http):
    import socket
    idle = socket.create_connection(("127.0.0.1", http))
    slow = socket.create_connection(("127.0.0.1", http))
    slow.sendall(b"GET /healthz HTTP/1.1\r\nHost: localhost\r\n")  # and never the end of the headers
    assert closed_by_server(idle, 5) == b"" and closed_by_server(slow, 5) == b""
    held = [socket.create_connection(("127.0.0.1", http)) for _ in range(4)]
    try:
        extra = socket.create_connection(("127.0.0.1", http))
        refused = closed_by_server(extra, 5)
        assert refused is not None and refused.startswith(b"HTTP/1.1 503") and b"busy" in refused
        held[0].sendall(b"GET /healthz HTTP/1.1\r\nHost: localhost\r\n\r\n")  # those within the cap are served
        held[0].settimeout(5)
        assert held[0].recv(4096).startswith(b"HTTP/1.1 200")
    finally:
        for sock in held:
            sock.close()
    import httpx
    with httpx.Client(base_url=f"http://localhost:{http}") as client:  # keep-alive requests go on working
        assert [client.get("/healthz").status_code for _ in range(3)] == [200, 200, 200]


def test_a_large_chunked_body_gets_a_413_over_http(http):
    import socket
    sock = socket.create_connection(("127.0.0.1", http))
    sock.sendall(b"POST /answer HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/x-www-form-urlencoded\r\n"
                 b"Transfer-Encoding: chunked\r\n\r\n")
    sent = 0
    try:
        while sent < 1_000_000:
            sock.sendall(b"4000\r\n" + b"x" * 0x4000 + b"\r\n")
            sent += 0x4000
    except OSError:  # the server answered and closed: the rest is never read
        pass
    answer = closed_by_server(sock, 10)
    assert answer is not None and answer.startswith(b"HTTP/1.1 413") and b"too large" in answer


def test_an_answer_is_in_the_file_before_the_gateway_waits_for_the_services(tmp_path):
    bus = InMemoryBus()
    path = tmp_path / "web-sessions.sqlite"
    dialogs = WebDialogs(DialogClient(bus, "unit"), Settings(ns="unit", run_dir=tmp_path), "commands", "web",
                         world=None, reply_timeout=0.2)
    app = TestClient(create_app(dialogs, SessionStore(path, "commands/web"), "chat"), base_url="http://localhost")
    on_file = []

    def read_file(key, payload):  # as a gateway restarted while this turn is waiting would read it
        other = SessionStore(path, "commands/web")
        on_file.extend((s.pending, s.transcript, s.answered) for s in other.all())
        other.close()
    bus.subscribe("opal/unit/dialog/*/user", read_file)
    page = app.get("/")
    app.post("/answer", data={"csrf": csrf_of(page), "text": "bring dave a coffee"})
    assert on_file == [("bring dave a coffee", [("you", "bring dave a coffee")], True)]
    bus.close()
