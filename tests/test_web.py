"""`opal web` end to end: the services (`opal up`) and the gateway as real processes over Zenoh on
loopback, and a person played by headless Chromium (Debian's, driven by Playwright) who clicks
through human-study and object dialogs. Screenshots of each page go to $OPAL_TEST_ARTIFACTS
(default runs/test-artifacts/web)."""
from __future__ import annotations

import csv
import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
from collections import Counter
from pathlib import Path

import httpx
import pytest

from replay.reader import iter_records
from schemas.codec import decode
from services.runtime.launch import stop_supervisor
from tests.conftest import free_port, opal_up, wait_until

CHROMIUM = Path("/usr/bin/chromium")
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync"]
pytestmark = pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's chromium is not installed (make setup)")
ARTIFACTS = Path(os.environ.get("OPAL_TEST_ARTIFACTS", "runs/test-artifacts/web"))


ADMIN_TOKEN = "test-admin-token"
SESSION_TIMEOUT = 4  # seconds, the commands gateway's (its sessions are short)


@pytest.fixture(scope="module")
def web(tmp_path_factory):
    root = tmp_path_factory.mktemp("web")
    patch = pytest.MonkeyPatch()
    patch.setenv("OPAL_HOME", str(root / "home"))
    settings = opal_up(root, "web", n_objects=800)
    cli = [sys.executable, "-m", "services.cli"]
    gateways, urls, outputs = [], {}, {}
    for setup, extra in (("human-study", ["--pretrain-epochs", "2", "--reply-timeout", "8",
                                          "--admin-token", ADMIN_TOKEN]),
                         ("commands", ["--view", "chat", "--agent", "web-commands",
                                       "--session-timeout", str(SESSION_TIMEOUT)]),
                         ("objects", [])):  # the defaults: agent inquisitive-web, a random admin token
        port = free_port()
        outputs[setup] = root / f"{setup}.out"
        with open(outputs[setup], "w") as out:
            gateways.append(subprocess.Popen([*cli, "web", "--port", str(port), "--setup", setup, *extra,
                                              *settings.edge_argv()], stdout=out, stderr=subprocess.STDOUT))
        urls[setup] = f"http://127.0.0.1:{port}"

    def ready(url):
        try:
            return httpx.get(f"{url}/healthz", timeout=2).json()["ready"]
        except httpx.HTTPError:
            return False
    try:
        for url in urls.values():
            wait_until(lambda url=url: ready(url), timeout=240, interval=0.5, message=f"the gateway at {url}")
        yield {"url": urls["human-study"], "urls": urls, "settings": settings, "cli": cli, "outputs": outputs}
    finally:
        for gateway in gateways:
            gateway.terminate()
            gateway.wait(timeout=30)
        stop_supervisor(settings.ns)
        patch.undo()


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    for old in ARTIFACTS.glob("*.png"):  # this run's screenshots only
        old.unlink()
    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=FLAGS)
        yield chromium
        chromium.close()


def shoot(page, name: str, shots: set) -> None:
    """A screenshot of the page's first appearance, every image drawn."""
    if name not in shots:
        page.wait_for_load_state("networkidle")
        page.screenshot(path=ARTIFACTS / f"{name}.png", full_page=True)
        shots.add(name)


def image_ids(page, selector: str) -> list[int]:
    return [int(src.rsplit("/", 1)[1]) for src in page.locator(selector).evaluate_all("els => els.map(e => e.src)")]


def study_kind(question: str) -> str:
    return ("clarification" if "apply to your image" in question else "label" if "image below" in question
            else "example" if "Click an image" in question else "guess" if "looking for" in question
            else "survey")


def click_through(page, seen: Counter, shots: set) -> dict:
    """One human-study dialog in the browser, from the consent page to the completion code.
    Answers "can't tell" to the first clarification and the first label query."""
    assert "Before you start" in page.inner_text("#question") and "Can't tell" in page.inner_text("body")
    shoot(page, "study-0-consent", shots)
    page.click("button[value=agree]")
    assert "Describe this image" in page.inner_text("#question")
    (target,) = image_ids(page, "img")  # the target, alone
    shoot(page, "study-1-describe", shots)
    page.fill("input[name=text]", "small")
    # the page itself says at once that the system is working (the script), here kept from leaving
    page.evaluate("document.addEventListener('submit', event => event.preventDefault())")
    page.click("button[type=submit]")
    assert page.locator("#thinking").is_visible() and page.evaluate("document.body.classList.contains('busy')")
    shoot(page, "study-2-thinking", shots)
    with page.expect_navigation():
        page.evaluate("document.querySelector('form.answers').submit()")
    dialog = {"target": target, "guess": None}
    for _ in range(30):
        page.wait_for_selector("#question")
        kind = study_kind(page.inner_text("#question"))
        seen[kind] += 1
        if kind == "survey":
            break
        # the target stays in view on every question page
        assert image_ids(page, ".yours img") == [target]
        if kind != "guess":
            assert re.fullmatch(r"Question \d+ of at most 20", page.inner_text("#progress"))
        shoot(page, f"study-3-{kind}", shots)
        if kind in ("clarification", "label"):
            assert page.locator(".main .grid img").count() >= 1  # example images of the property / the image
            if not seen[f"{kind}-can't-tell"]:
                seen[f"{kind}-can't-tell"] += 1
                page.click('button[value="can\'t tell"]')
            else:
                page.click("button[value=no]" if kind == "clarification" and seen[kind] % 2 else "button[value=yes]")
        elif kind == "example":
            assert page.locator(".pick .grid button").count() > 1  # the active training set
            none = page.locator("button.none")
            assert none.is_visible() and none.evaluate("b => getComputedStyle(b).borderStyle") != "none"
            page.locator(".pick .grid button").first.click()
        else:
            (dialog["guess"],) = image_ids(page, ".main .grid img")
            page.click("button[value=yes]")
    result = page.inner_text("#result")
    if dialog["guess"] == target:
        assert "found your image" in result
        shoot(page, "study-4-survey-right", shots)
    else:  # and the target is shown beside the guess
        assert "not your image" in result and image_ids(page, ".main .grid img") == [target, dialog["guess"]]
        shoot(page, "study-4-survey-wrong", shots)
    for question in ("understood", "questions", "sensible", "again"):
        page.check(f"input[name={question}][value='3']")
    page.fill("input[name=comment]", "clear questions")
    page.click("form[action='/survey'] button")
    dialog["code"] = page.inner_text("#code")
    return dialog


def test_people_complete_human_study_dialogs_in_a_browser(web, browser):
    """Dialogs until the person has answered a clarification, a label query and an example query
    (the static policy draws its active-learning queries, so one dialog may lack a kind)."""
    seen, shots, dialogs = Counter(), set(), []
    # whoever started the gateway is told that the study's pages wait for the pretraining, and when it is done
    printed = wait_until(lambda: "opal web: ready (agent web pretrained in" in web["outputs"]["human-study"].read_text()
                         and web["outputs"]["human-study"].read_text(), timeout=10, message="the gateway's ready line")
    assert printed.index("pretraining agent web for the study") < printed.index("opal web: ready")
    page = browser.new_page()
    page.goto(web["url"])
    while len(dialogs) < 4 and not (seen["clarification"] and seen["label"] and seen["example"]):
        if dialogs:
            page.click("form[action='/new'] button")
        dialogs.append(click_through(page, seen, shots))
    shoot(page, "study-5-done", shots)
    assert seen["clarification"] and seen["label"] and seen["example"] and seen["guess"] == len(dialogs), seen
    codes = [d["code"] for d in dialogs]
    admin = browser.new_page()
    admin.goto(f"{web['url']}/admin")
    assert "needs its token" in admin.inner_text("body")
    admin.goto(f"{web['url']}/admin?token={ADMIN_TOKEN}")
    assert f"{len(codes)} finished" in admin.inner_text("body") and admin.url.endswith("/admin")
    shoot(admin, "study-6-admin", shots)
    assert all(re.fullmatch(r"[0-9A-F]{8}", code) for code in codes) and len(set(codes)) == len(codes)
    run = web["settings"].run_dir

    def logged():
        topics = Counter(r.topic for r in iter_records([run]))
        return topics if topics["SurveyResponse"] == len(codes) and topics["Label"] else None
    topics = wait_until(logged, timeout=30, message="the surveys and the labels in the log")
    surveys = [decode(r.data) for r in iter_records([run]) if r.topic == "SurveyResponse"]
    assert [s.completion_code for s in surveys] == codes
    # success is whether the guess was the target, whatever the person clicked (always "yes" here)
    right = {d["code"]: d["guess"] == d["target"] for d in dialogs}
    assert all(s.answers == {k: 3 for k in s.answers} and s.success == right[s.completion_code] for s in surveys)
    admin.reload()
    assert f"success rate {sum(right.values()) / len(right):.2f}" in admin.inner_text("body")
    # the descriptions and every answer went over the bus; each guess's answer is its outcome
    questions = seen["clarification"] + seen["label"] + seen["example"]
    assert topics["UserTurn"] == topics["SystemAct"] == len(codes) + questions
    questions_logged = [decode(r.data).text for r in iter_records([run]) if r.topic == "SystemAct"
                        and decode(r.data).act != "guess"]
    assert questions_logged and all(re.search(r"'[a-z][a-z ]*'", text) and not re.search(r"\d", text)
                                                for text in questions_logged)  # words, not "clarify 36"
    # and each answer, consent included, as the page showed it
    assert topics["Outcome"] == len(codes) and topics["StudyAnswer"] == len(codes) * 3 + questions
    out = run.parent / "study"
    done = subprocess.run([*web["cli"], "study", "export", str(run), "--out", str(out)], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    with open(out / "sessions.csv") as f:
        ours = {row["session"] for row in csv.DictReader(f) if row["agent"] == "web"}
    with open(out / "answers.csv") as f:
        study = [a for a in csv.DictReader(f) if a["session"] in ours]
    assert [a["answer"] for a in study if a["act"] == "description"] == ["small"] * len(codes)
    assert [a["answer"] for a in study if a["act"] == "consent"] == ["agree"] * len(codes)
    study = [a for a in study if a["act"] != "consent"]
    assert Counter(a["act"] for a in study if a["act"] != "description") == {
        "clarification": seen["clarification"], "label_query": seen["label"], "example_query": seen["example"],
        "guess": len(codes)}
    targets = {s.session: dialogs[codes.index(s.completion_code)]["target"] for s in surveys}
    for a in study:
        assert int(a["images"].split()[0]) == targets[a["session"]]  # the target, first
        if a["act"] in ("clarification", "label_query", "example_query"):  # the word, not "clarify 36"
            assert re.fullmatch(r"[a-z][a-z ]*", a["property"]) and f"'{a['property']}'" in a["question"]
    cannot = [a for a in study if a["answer"] == "can't tell"]
    assert len(cannot) == seen["clarification-can't-tell"] + seen["label-can't-tell"] >= 1
    with sqlite3.connect(run / "labels.sqlite") as db:
        stored = db.execute("SELECT COUNT(*) FROM labels WHERE agent = 'web'").fetchone()[0]
        for a in cannot:  # never a label: not of the target (clarification), not of the image (label query)
            image = int(a["images"].split()[0 if a["act"] == "clarification" else 1])
            assert not db.execute("SELECT COUNT(*) FROM labels WHERE session = ? AND predicate = ? AND object_id = ?",
                                  (a["session"], a["property"], image)).fetchone()[0], a
    assert stored >= seen["clarification"] + seen["label"] - len(cannot) + 1  # an example answer gives a positive
    with open(out / "surveys.csv") as f:
        assert [row["completion_code"] for row in csv.DictReader(f)] == codes


def test_object_dialogs_in_a_browser_with_the_defaults(web, browser):
    """`opal web --setup objects` with its default agent: each question shows the object it asks
    about, in the person's own word, with the target in view; the survey page says whether the
    guess was right."""
    page, shots = browser.new_page(), set()
    page.goto(web["urls"]["objects"])
    assert "Describe the highlighted object" in page.inner_text("#question")
    shown = image_ids(page, ".main .grid img")
    (target,) = image_ids(page, ".grid .target img")
    assert len(shown) == 4 and target in shown
    shoot(page, "objects-1-describe", shots)
    page.fill("input[name=text]", "the striped one")
    page.click("button[type=submit]")
    guess, cannot = None, False
    for _ in range(12):
        question = page.inner_text("#question")
        if "A few questions" in question:
            break
        assert "services" not in question and "went wrong" not in question, question
        assert image_ids(page, ".yours img") == [target]
        if "Would you use the word" in question:
            assert "'striped' to describe the object below" in question
            assert len(image_ids(page, ".main .grid img")) == 1 and "Question " in page.inner_text("#progress")
            shoot(page, "objects-2-label", shots)
            page.click("button[value=no]" if cannot else 'button[value="can\'t tell"]')
            cannot = True
        elif "Click an object" in question:
            assert page.locator("button.none").is_visible() and "'striped'" in question
            shoot(page, "objects-3-example", shots)
            page.click("button.none")
        else:
            assert "Is this the object you described?" in question
            (guess,) = image_ids(page, ".main .grid img")
            assert page.locator(".main .grid .target").count() == 0  # no red ring that gives the answer away
            shoot(page, "objects-4-guess", shots)
            page.click("button[value=yes]")
    assert guess is not None
    assert ("found your object" if guess == target else "not your object") in page.inner_text("#result")
    shoot(page, "objects-5-survey", shots)
    printed = web["outputs"]["objects"].read_text()
    token = re.search(r"admin page: http://\S+/admin\?token=(\S+)", printed).group(1)
    assert httpx.get(f"{web['urls']['objects']}/admin").status_code == 403
    assert "1 finished" in httpx.get(f"{web['urls']['objects']}/admin?token={token}", follow_redirects=True).text


def answer_any(client: httpx.Client, response: httpx.Response, say: str, limit: int = 30) -> list[str]:
    """Answer whatever each page asks (text, yes, the first image) until the survey; the questions."""
    asked = []
    for _ in range(limit):
        csrf = re.search(r'name="csrf" value="([^"]+)"', response.text).group(1)
        question = re.search(r'id="question">([^<]*)', response.text).group(1)
        asked.append(question)
        if "A few questions" in question:
            break
        if 'name="text"' in response.text:
            response = client.post("/answer", data={"csrf": csrf, "text": say})
        elif 'class="pick"' in response.text:
            response = client.post("/answer", data={"csrf": csrf, "answer": "none"})
        else:
            response = client.post("/answer", data={"csrf": csrf, "answer": "yes"})
        assert response.status_code == 200, response.text[-500:]
    return asked


def test_command_dialogs_in_the_chat_view(web):
    with httpx.Client(base_url=web["urls"]["commands"], follow_redirects=True, timeout=60) as client:
        first = client.get("/")
        assert "What should the robot do?" in first.text
        asked = answer_any(client, first, "bring robert a coffee")
        assert any("bring the coffee to Robert Brown" in q for q in asked) and "A few questions" in asked[-1]
        assert 'class="chat"' in client.get("/").text  # the transcript

    def reported():
        agents = {decode(r.data).state.agent for r in iter_records([web["settings"].run_dir]) if r.topic == "Outcome"}
        return "web-commands" in agents
    wait_until(reported, timeout=30, message="the outcome in the log")


def test_idle_sessions_end_as_abandoned_are_logged_and_freed(web):
    url = web["urls"]["commands"]
    with httpx.Client(base_url=url, follow_redirects=True, timeout=60) as client:
        first = client.get("/")
        csrf = re.search(r'name="csrf" value="([^"]+)"', first.text).group(1)
        assert client.post("/answer", data={"csrf": csrf, "text": "go to"}).status_code == 200

        def abandoned():
            ended = [decode(r.data) for r in iter_records([web["settings"].run_dir]) if r.topic == "SessionAbandoned"]
            return [e for e in ended if e.agent == "web-commands" and not e.finished and e.turns >= 1]
        (ended,) = wait_until(abandoned, timeout=60, message="the abandoned session in the log")
        assert ended.idle_s >= SESSION_TIMEOUT
        wait_until(lambda: httpx.get(f"{url}/healthz").json()["sessions"] == 0, timeout=30,
                   message="the idle sessions' memory freed")
        late = client.post("/answer", data={"csrf": csrf, "text": "go to the kitchen"})
        assert late.status_code == 400 and "expired" in late.text


def test_an_objects_agent_that_is_no_chapter_4_agent_is_a_clear_error(web):
    done = subprocess.run([*web["cli"], "web", "--port", str(free_port()), "--setup", "objects", "--agent", "web",
                           *web["settings"].edge_argv()], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "unknown agent 'web'" in done.stderr and "Traceback" not in done.stderr


def test_the_page_says_so_while_the_services_are_away_and_the_dialog_resumes(web, browser):
    status = subprocess.run([*web["cli"], "status", "--ns", web["settings"].ns, "--endpoint", web["settings"].endpoint,
                             "--json"], capture_output=True, text=True, timeout=60)
    nlu = next(s["pid"] for s in json.loads(status.stdout)["services"] if s["service"] == "nlu")
    page = browser.new_page()
    page.goto(web["url"])
    page.click("button[value=agree]")
    page.fill("input[name=text]", "small")
    os.kill(nlu, signal.SIGSTOP)  # nlu hangs: no answer comes back (for less than zenoh's 10 s lease)
    try:
        page.click("button[type=submit]", timeout=60_000)
    finally:
        os.kill(nlu, signal.SIGCONT)
    assert "not answering right now" in page.inner_text("#question")
    page.screenshot(path=ARTIFACTS / "study-7-services-away.png")
    for _ in range(5):  # as a person would, until the services are back (nlu may have to reconnect)
        page.click("form[action='/retry'] button")
        if "not answering" not in page.inner_text("#question"):
            break
    assert study_kind(page.inner_text("#question")) in ("clarification", "label", "example", "guess")


def test_bad_requests_get_short_4xx_answers(web):
    url = web["url"]
    with httpx.Client(base_url=url, follow_redirects=True) as client:
        first = client.get("/")
        assert first.status_code == 200 and "csrf" in first.text
        for path in ("/image/../../etc/passwd", "/image/%2e%2e/secret", "/image/999999", "/image/1"):
            response = client.get(path)
            assert 400 <= response.status_code < 500 and "Traceback" not in response.text
            assert '<a href="/">To the start page</a>' in response.text  # not "Reload": that would not help
        forged = client.post("/answer", data={"csrf": "forged", "text": "small"})
        assert forged.status_code == 400 and "expired" in forged.text
        csrf = re.search(r'name="csrf" value="([^"]+)"', first.text).group(1)
        assert client.post("/answer", data={"csrf": csrf, "answer": "maybe"}).status_code == 400  # only "agree"
        client.post("/answer", data={"csrf": csrf, "answer": "agree"})
        long = client.post("/answer", data={"csrf": csrf, "text": "x" * 5000})
        assert long.status_code == 400 and "at most" in long.text
        huge = client.post("/answer", content=b"a=" + b"x" * 100_000,
                           headers={"content-type": "application/x-www-form-urlencoded"})
        assert huge.status_code == 413
    assert httpx.post(f"{url}/answer", data={"csrf": "x"}).status_code == 400  # no session cookie
    assert httpx.get(f"{url}/healthz").json()["ready"] is True  # the gateway is still up afterwards


def test_a_port_in_use_is_a_clear_error(web):
    port = web["url"].rsplit(":", 1)[1]
    done = subprocess.run([*web["cli"], "web", "--port", port, "--setup", "commands", *web["settings"].edge_argv()],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and f"cannot serve HTTP on 127.0.0.1:{port}" in done.stderr


def test_ctrl_c_stops_the_gateway_with_one_line(web):
    port = free_port()
    gateway = subprocess.Popen([*web["cli"], "web", "--port", str(port), "--setup", "commands", "--agent", "web-stop",
                                *web["settings"].edge_argv()], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert "opal web: http://" in gateway.stdout.readline()
        assert "pretraining" not in gateway.stdout.readline()  # the admin line; only human-study pretrains
        gateway.send_signal(signal.SIGINT)
        out, err = gateway.communicate(timeout=60)
    finally:
        if gateway.poll() is None:
            gateway.kill()
    assert gateway.returncode == 0 and err.strip().endswith("opal web: stopped") and "Traceback" not in err, err


@pytest.fixture(scope="module")
def spare(web):
    """A commands gateway of the tests' own, beside the fixture's: they kill and restart it."""
    port, gateways = free_port(), []
    url = f"http://127.0.0.1:{port}"
    output = web["settings"].run_dir.parent / "spare.out"

    def start(*extra: str) -> subprocess.Popen:
        for old in gateways:
            if old.poll() is None:
                old.kill()  # as a crash would: no clean shutdown
                old.wait(timeout=30)
        with open(output, "a") as out:
            gateways.append(subprocess.Popen([*web["cli"], "web", "--port", str(port), "--setup", "commands",
                                              "--agent", "web-spare", "--reply-timeout", "4", *extra,
                                              *web["settings"].edge_argv()], stdout=out, stderr=subprocess.STDOUT))

        def ready():
            try:
                return httpx.get(f"{url}/healthz", timeout=2).json()["ready"]
            except httpx.HTTPError:
                return False
        wait_until(ready, timeout=120, interval=0.3, message=f"the spare gateway at {url}")
        return gateways[-1]
    yield {"url": url, "start": start, "output": output}
    for gateway in gateways:
        if gateway.poll() is None:
            gateway.terminate()
            gateway.wait(timeout=30)


def chat_lines(page) -> list[str]:
    return page.locator(".chat p").all_inner_texts()


def test_a_participant_continues_after_the_gateway_restarts_and_a_full_gateway_says_busy(web, spare, browser):
    spare["start"]()
    context = browser.new_context()
    page = context.new_page()
    page.goto(spare["url"])
    page.fill("input[name=text]", "bring robert a coffee")
    page.click("button[type=submit]")
    question, said = page.inner_text("#question"), chat_lines(page)
    assert "Did I get it right?" in question and said[0] == "you: bring robert a coffee" and len(said) == 2, said
    spare["start"]("--max-sessions", "1")  # killed (SIGKILL) and started again, now for one session at most
    page.reload()
    assert page.inner_text("#question") == question and chat_lines(page) == said  # where the person was
    busy = browser.new_context().new_page()
    answer = busy.goto(spare["url"])
    assert answer.status == 503 and "busy" in busy.inner_text("body")
    busy.screenshot(path=ARTIFACTS / "web-busy.png")
    assert httpx.get(f"{spare['url']}/healthz").json()["sessions"] == 1  # the refused visitor left nothing
    page.click("button[value=yes]")  # the dialog goes on from there
    assert "A few questions" in page.inner_text("#question") and chat_lines(page) == [*said, "you: yes"]
    context.close()


def test_the_guess_answer_is_kept_while_the_trainer_is_stopped_and_stored_when_it_is_back(web, spare, browser):
    spare["start"]()
    status = subprocess.run([*web["cli"], "status", "--ns", web["settings"].ns, "--endpoint",
                             web["settings"].endpoint, "--json"], capture_output=True, text=True, timeout=60)
    trainer = next(s["pid"] for s in json.loads(status.stdout)["services"] if s["service"] == "trainer")
    page = browser.new_page()
    page.goto(spare["url"])
    page.fill("input[name=text]", "bring robert a coffee")
    page.click("button[type=submit]")
    for _ in range(10):
        if "Did I get it right" in page.inner_text("#question"):
            break
        page.click("button[value=yes]")
    assert "Did I get it right" in page.inner_text("#question")
    os.kill(trainer, signal.SIGSTOP)
    try:
        page.click("button[value=yes]", timeout=60_000)
        assert "Your answer is kept" in page.inner_text("#kept") and "A few questions" in page.inner_text("#question")
        page.screenshot(path=ARTIFACTS / "web-answer-kept.png", full_page=True)
    finally:
        os.kill(trainer, signal.SIGCONT)

    def stored():
        page.reload()
        return page.locator("#kept").count() == 0
    wait_until(stored, timeout=60, interval=1.0, message="the kept outcome stored by the trainer")
    run = web["settings"].run_dir

    def committed():
        records = [decode(r.data) for r in iter_records([run]) if r.topic in ("Outcome", "Committed")]
        ours = {o.state.session for o in records if type(o).__name__ == "Outcome" and o.state.agent == "web-spare"}
        return ours & {c.session for c in records if type(c).__name__ == "Committed"}
    wait_until(committed, timeout=30, message="the outcome and the trainer's Committed in the log")


def test_serving_beyond_loopback_warns_turns_the_admin_pages_off_and_answers_only_allowed_hosts(web, spare):
    before = spare["output"].read_text() if spare["output"].exists() else ""
    spare["start"]("--host", "0.0.0.0", "--allow-host", "study.example.org")
    def warned():
        printed = spare["output"].read_text()[len(before):]
        return printed if "admin pages are off" in printed else None
    printed = wait_until(warned, timeout=10, message="the start-up warnings")
    assert "warning: serving on 0.0.0.0" in printed and "study.example.org" in printed
    assert "admin?token=" not in printed  # no token is made up for a public address
    url = spare["url"]
    admin = httpx.get(f"{url}/admin?token=anything")
    assert admin.status_code == 403 and "admin page is off" in admin.text
    assert httpx.get(f"{url}/healthz", headers={"host": "study.example.org:80"}).status_code == 200
    rebound = httpx.get(f"{url}/", headers={"host": "attacker.example"})
    assert rebound.status_code == 400 and "does not answer to that address" in rebound.text
