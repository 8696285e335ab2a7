"""Actions out: when a command dialog executes, the chat hands the goal to a live executor
(examples/office_executor.py, a simulated office that fails on request) and says what it did; the
result is in the dialog's recorded Outcome. Real processes over Zenoh on loopback."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from replay.reader import iter_records
from schemas.codec import decode
from services.runtime.launch import stop_supervisor
from tests.conftest import opal_up, wait_until

EXECUTOR = Path(__file__).resolve().parents[1] / "examples" / "office_executor.py"


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    root = tmp_path_factory.mktemp("actions")
    patch = pytest.MonkeyPatch()
    patch.setenv("OPAL_HOME", str(root / "home"))
    settings = opal_up(root, "actions", n_objects=240)
    yield settings
    stop_supervisor(settings.ns)
    patch.undo()


def executor(settings, *options: str) -> subprocess.Popen:
    process = subprocess.Popen([sys.executable, str(EXECUTOR), "--ns", settings.ns, *options],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert "acting for ns" in process.stdout.readline(), process.stderr.read()
    time.sleep(0.5)  # its liveliness token reaches the router
    return process


def chat(settings, *lines: str, timeout: str = "30") -> str:
    done = subprocess.run([sys.executable, "-m", "services.cli", "chat", "--ns", settings.ns, "--domain", "commands",
                           "--user", "bob", "--executor-timeout", timeout], input="".join(f"{line}\n" for line in lines),
                          capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr
    return done.stdout


def recorded_outcomes(settings) -> list:
    return [decode(r.data) for r in iter_records([settings.run_dir], ["Outcome"])]


def test_an_executed_goal_is_acted_out_and_a_failure_reaches_the_person_and_the_log(deployment):
    acting = executor(deployment, "--fail", "kitchen", "--reason", "the kitchen door is locked")
    try:
        said = chat(deployment, "go to the kitchen", "yes", "bring me a coffee", "yes", "quit")
    finally:
        acting.terminate()
        acting.wait(timeout=30)
    assert "robot> Okay: I will go to the kitchen.\nrobot> I could not reach the kitchen: the kitchen door is locked." in said
    assert said.count("robot> Done.") == 1  # the coffee

    def acted() -> list | None:
        found = [o for o in recorded_outcomes(deployment) if o.action_result is not None]
        return found if len(found) >= 2 else None
    outcomes = wait_until(acted, timeout=30, message="both outcomes recorded with their action results")
    results = sorted((o.action_result.success, o.action_result.reason) for o in outcomes)
    assert results == [(False, "the kitchen door is locked"), (True, "")]
    assert all(o.action_result.executor and o.success for o in outcomes)  # the person said the goal was right


def test_without_an_executor_nothing_waits_and_a_silent_one_times_out(deployment):
    said = chat(deployment, "go to the lab", "yes", "quit")
    assert "robot> Okay: I will go to the lab.\nrobot> Did I get it right?" in said and "Done." not in said
    silent = executor(deployment, "--delay", "30")  # takes the action, answers far too late
    try:
        started = time.monotonic()
        said = chat(deployment, "go to the lab", "yes", "quit", timeout="1")
        assert "robot> I could not reach the lab: no executor reported back within 1 s." in said
        assert time.monotonic() - started < 60
    finally:
        silent.kill()
        silent.wait(timeout=30)
