"""`opal web` end to end: the services (`opal up`) and the gateway as real processes over Zenoh on
loopback, and a person played by headless Chromium (Debian's, driven by Playwright) who clicks
through a human-study dialog. Screenshots of each page go to $OPAL_TEST_ARTIFACTS (default
runs/test-artifacts/web)."""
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


@pytest.fixture(scope="module")
def web(tmp_path_factory):
    root = tmp_path_factory.mktemp("web")
    patch = pytest.MonkeyPatch()
    patch.setenv("OPAL_HOME", str(root / "home"))
    settings = opal_up(root, "web", n_objects=800)
    cli = [sys.executable, "-m", "services.cli"]
    gateways, urls = [], {}
    for setup, extra in (("human-study", ["--pretrain-epochs", "2", "--reply-timeout", "8"]),
                         ("commands", ["--view", "chat", "--agent", "web-commands"]),
                         ("objects", ["--agent", "inquisitive-web"])):
        port = free_port()
        gateways.append(subprocess.Popen([*cli, "web", "--port", str(port), "--setup", setup, *extra,
                                          *settings.edge_argv()], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        urls[setup] = f"http://127.0.0.1:{port}"

    def ready(url):
        try:
            return httpx.get(f"{url}/healthz", timeout=2).json()["ready"]
        except httpx.HTTPError:
            return False
    try:
        for url in urls.values():
            wait_until(lambda url=url: ready(url), timeout=240, interval=0.5, message=f"the gateway at {url}")
        yield {"url": urls["human-study"], "urls": urls, "settings": settings, "cli": cli}
    finally:
        for gateway in gateways:
            gateway.terminate()
            gateway.wait(timeout=30)
        stop_supervisor(settings.ns)
        patch.undo()


def click_through(page, seen: Counter, shots: set) -> str:
    """One human-study dialog in the browser, from the description to the completion code."""
    assert "Describe this image" in page.inner_text("#question")
    assert page.locator("img").count() == 1  # the target
    if "describe" not in shots:
        page.screenshot(path=ARTIFACTS / "1-describe.png")
        shots.add("describe")
    page.fill("input[name=text]", "small")
    page.click("text=Send")
    for _ in range(30):
        question = page.inner_text("#question")
        kind = ("clarification" if "product you want" in question else "label" if "image below" in question
                else "example" if "Click the image" in question else "guess" if "looking for" in question
                else "survey")
        if kind not in shots:
            page.wait_for_load_state("networkidle")  # every image of the grid drawn
            page.screenshot(path=ARTIFACTS / f"{len(shots) + 1}-{kind}.png")
            shots.add(kind)
        seen[kind] += 1
        if kind == "survey":
            break
        if kind == "clarification":
            assert page.locator(".grid img").count() >= 1  # example images of the property
            page.click("text=No" if seen[kind] % 2 else "text=Yes")
        elif kind == "label":
            page.click("text=Yes")
        elif kind == "example":
            assert page.locator(".pick .grid button").count() > 1  # the active training set
            page.locator(".pick .grid button").first.click()
        else:
            page.click("text=Yes")
    for question in ("understood", "questions", "sensible", "again"):
        page.check(f"input[name={question}][value='3']")
    page.fill("input[name=comment]", "clear questions")
    page.click("text=Finish")
    return page.inner_text("#code")


def test_people_complete_human_study_dialogs_in_a_browser(web):
    """Dialogs until the person has answered a clarification, a label query and an example query
    (the static policy draws its active-learning queries, so one dialog may lack a kind)."""
    from playwright.sync_api import sync_playwright
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    for old in ARTIFACTS.glob("*.png"):  # this run's screenshots only
        old.unlink()
    seen, shots, codes = Counter(), set(), []
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=FLAGS)
        page = browser.new_page()
        page.goto(web["url"])
        while len(codes) < 4 and not (seen["clarification"] and seen["label"] and seen["example"]):
            if codes:
                page.click("text=Another dialog")
            codes.append(click_through(page, seen, shots))
        page.screenshot(path=ARTIFACTS / "8-done.png")
        assert seen["clarification"] and seen["label"] and seen["example"] and seen["guess"] == len(codes), seen
        admin = browser.new_page()
        admin.goto(f"{web['url']}/admin")
        assert f"{len(codes)} finished" in admin.inner_text("body")
        admin.screenshot(path=ARTIFACTS / "9-admin.png")
        browser.close()
    assert all(re.fullmatch(r"[0-9A-F]{8}", code) for code in codes) and len(set(codes)) == len(codes)
    run = web["settings"].run_dir

    def logged():
        topics = Counter(r.topic for r in iter_records([run]))
        return topics if topics["SurveyResponse"] == len(codes) and topics["Label"] else None
    topics = wait_until(logged, timeout=30, message="the surveys and the labels in the log")
    surveys = [decode(r.data) for r in iter_records([run]) if r.topic == "SurveyResponse"]
    assert [s.completion_code for s in surveys] == codes
    assert all(s.answers == {k: 3 for k in s.answers} and s.success for s in surveys)
    # the descriptions and every answer went over the bus; each guess's answer is its outcome
    questions = seen["clarification"] + seen["label"] + seen["example"]
    assert topics["UserTurn"] == topics["SystemAct"] == len(codes) + questions
    assert topics["Outcome"] == len(codes)
    with sqlite3.connect(run / "labels.sqlite") as db:
        stored = db.execute("SELECT COUNT(*) FROM labels WHERE agent = 'web'").fetchone()[0]
    assert stored >= seen["clarification"] + seen["label"] + 1  # an example answer gives a positive
    out = run.parent / "study"
    done = subprocess.run([*web["cli"], "study", "export", str(run), "--out", str(out)], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    with open(out / "answers.csv") as f:
        answers = list(csv.DictReader(f))
    assert [a["answer"] for a in answers if a["act"] == "description"] == ["small"] * len(codes)
    assert Counter(a["act"] for a in answers if a["act"] != "description") == {
        "clarification": seen["clarification"], "label_query": seen["label"], "example_query": seen["example"]}
    with open(out / "surveys.csv") as f:
        assert [row["completion_code"] for row in csv.DictReader(f)] == codes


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


def test_command_dialogs_in_the_chat_view_and_object_dialogs(web):
    with httpx.Client(base_url=web["urls"]["commands"], follow_redirects=True, timeout=60) as client:
        first = client.get("/")
        assert "What should the robot do?" in first.text
        asked = answer_any(client, first, "bring robert a coffee")
        assert any("bring coffee to Robert Brown" in q for q in asked) and "A few questions" in asked[-1]
        assert 'class="chat"' in client.get("/").text  # the transcript
    with httpx.Client(base_url=web["urls"]["objects"], follow_redirects=True, timeout=60) as client:
        first = client.get("/")
        assert "Describe the highlighted object" in first.text and first.text.count("<img") == 4
        asked = answer_any(client, first, "the red one")
        assert any("Is this the object?" in q for q in asked) and "A few questions" in asked[-1]
    def reported():
        agents = {decode(r.data).state.agent for r in iter_records([web["settings"].run_dir]) if r.topic == "Outcome"}
        return {"web-commands", "inquisitive-web"} <= agents
    wait_until(reported, timeout=30, message="both outcomes in the log")


def test_the_page_says_so_while_the_services_are_away_and_the_dialog_resumes(web):
    status = subprocess.run([*web["cli"], "status", "--ns", web["settings"].ns, "--endpoint", web["settings"].endpoint,
                             "--json"], capture_output=True, text=True, timeout=60)
    nlu = next(s["pid"] for s in json.loads(status.stdout)["services"] if s["service"] == "nlu")
    with httpx.Client(base_url=web["url"], follow_redirects=True, timeout=60) as client:
        page = client.get("/")
        csrf = re.search(r'name="csrf" value="([^"]+)"', page.text).group(1)
        os.kill(nlu, signal.SIGSTOP)  # nlu hangs: no answer comes back
        try:
            away = client.post("/answer", data={"csrf": csrf, "text": "small"})
        finally:
            os.kill(nlu, signal.SIGCONT)
        assert away.status_code == 200 and "not answering right now" in away.text and "Try again" in away.text
        back = client.post("/retry", data={"csrf": csrf})
        assert "Does the property" in back.text or "Click the image" in back.text


def test_bad_requests_get_short_4xx_answers(web):
    url = web["url"]
    with httpx.Client(base_url=url, follow_redirects=True) as client:
        first = client.get("/")
        assert first.status_code == 200 and "csrf" in first.text
        for path in ("/image/../../etc/passwd", "/image/%2e%2e/secret", "/image/999999", "/image/1"):
            response = client.get(path)
            assert 400 <= response.status_code < 500 and "Traceback" not in response.text
        forged = client.post("/answer", data={"csrf": "forged", "text": "small"})
        assert forged.status_code == 400 and "expired" in forged.text
        csrf = re.search(r'name="csrf" value="([^"]+)"', first.text).group(1)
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
