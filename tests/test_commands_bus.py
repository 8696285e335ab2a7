"""`opal experiment commands --bus`: chapter 3 through real service processes on Zenoh loopback
gives the in-process experiment's dialogs; the log holds every turn; the trainer's durable
dialog log and its models answer every reset and barrier."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from collections import Counter

import pytest

from replay.reader import iter_records
from schemas.codec import decode
from schemas.messages import ModelVersion
from services.skills.commands.command_learning import CommandDialogLog
from tests.conftest import free_port, run_with_stalled_trainer

COMMON = ["--protocol", "current", "--seeds", "1", "--batches", "2", "--batch-size", "6", "--test-dialogs", "5", "--heldout", "12", "--imitation", "10",
          "--agents", "initial", "dialog", "full", "batchwise"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("commands-bus")
    env = {**os.environ, "OPAL_HOME": str(root / "home")}
    bus = [sys.executable, "-m", "services.cli", "experiment", "commands", "--bus", "--ns", f"cbus{os.getpid()}",
           "--endpoint", f"tcp/127.0.0.1:{free_port()}", "--run-dir", str(root / "run"), "--cache-dir",
           str(root / "cache"), "--n-objects", "800", "--extractor", "handcrafted", *COMMON,
           "--json", str(root / "bus.json")]
    done = subprocess.run(bus, capture_output=True, text=True, timeout=400, env=env)
    assert done.returncode == 0, done.stdout + done.stderr[-3000:]
    local = [sys.executable, "-m", "services.cli", "experiment", "commands", *COMMON, "--json", str(root / "local.json")]
    done = subprocess.run(local, capture_output=True, text=True, timeout=400, env=env)
    assert done.returncode == 0, done.stdout + done.stderr[-3000:]
    return {"root": root, "bus": json.loads((root / "bus.json").read_text()),
            "local": json.loads((root / "local.json").read_text())}


def test_the_services_give_the_in_process_dialogs(runs):
    bus, local = runs["bus"], runs["local"]
    assert bus["bus"] is True and local["bus"] is False
    assert bus["test_dialogs"] == local["test_dialogs"]  # every goal, utterance, act, length and outcome
    assert bus["rows"] == local["rows"]
    assert {k: bus["setup"][k] for k in local["setup"]} == local["setup"]
    assert sum(len(d["dialog"]) for dialogs in bus["test_dialogs"].values() for d in dialogs) > 15


def test_the_log_holds_every_turn_and_the_trainer_every_dialog(runs):
    run = runs["root"] / "run"
    kinds, announced, finished = Counter(), Counter(), set()
    for record in iter_records([run]):
        kinds[record.topic] += 1
        if record.topic in ("ModelVersion", "Outcome"):
            message = decode(record.data)
            if isinstance(message, ModelVersion):
                announced[message.name.split("-", 1)[1]] += 1
            else:
                finished.add(message.state.session)
    turns = kinds["SystemAct"]
    assert turns > 0 and kinds["CommandCandidates"] == kinds["CommandGrounding"] == turns
    assert kinds["UserTurn"] == kinds["Understanding"] == turns
    # reported: the imitation dialogs and every agent's training dialogs (tests are not learned from)
    assert len(finished) == 10 + 4 * 2 * 6
    log = CommandDialogLog(run / "commands")
    agents = {name.split("-", 1)[1]: name for name in log.agents()}
    assert set(agents) == {"imitation", "initial", "dialog", "full", "batchwise"}
    goals, policy_from, ready, outcomes = log.load(agents["batchwise"])
    assert len(outcomes) == 12 and len(goals) == 100 and policy_from == agents["imitation"] and ready
    assert log.load(agents["imitation"])[2]  # imitated at its barrier
    # each agent: a reset, and one version of each model per barrier
    assert announced["imitation.parser"] >= 2 and announced["batchwise.parser"] >= 3
    assert announced["batchwise.command-policy"] >= 3


def test_replay_train_rebuilds_the_parsers_from_the_log(runs, tmp_path):
    """Offline, from the MCAP log alone: the parser learned from the seed pairs and every logged
    dialog is the one the trainer announced for the agent that learned once, from them all
    (full; batchwise induced its later pairs with an already retrained parser)."""
    run = runs["root"] / "run"
    done = subprocess.run([sys.executable, "-m", "services.cli", "replay", "train", str(run), "--out",
                           str(tmp_path / "offline"), "--json"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    offline = json.loads(done.stdout)["models"]
    announced = {}
    for record in iter_records([run]):
        if record.topic == "ModelVersion":
            message = decode(record.data)
            announced[message.name] = message.content_hash  # the last announcement wins
    full = next(n for n in announced if n.endswith("-full.parser"))
    assert offline[full] == announced[full]
    assert any(n.endswith("-batchwise.command-policy") for n in offline)


def test_a_stalled_trainer_ends_the_experiment_in_one_line_with_results_marked_incomplete(tmp_path):
    """The trainer SIGSTOPped once the services are live: the imitation agent's reset or its dialogs'
    labels are never answered, so after --trainer-timeout the experiment gives up, writes
    results.json (no agent finished), exits 1 and leaves no process of its namespace."""
    from tests.test_cli import assert_clean, processes_of
    ns = f"cstall{os.getpid()}"
    env = {**os.environ, "OPAL_HOME": str(tmp_path / "home")}
    command = [sys.executable, "-m", "services.cli", "experiment", "commands", "--bus", "--ns", ns,
               "--endpoint", f"tcp/127.0.0.1:{free_port()}", "--run-dir", str(tmp_path / "run"), "--cache-dir",
               str(tmp_path / "cache"), "--n-objects", "240", "--extractor", "handcrafted", *COMMON,
               "--trainer-timeout", "3", "--json", str(tmp_path / "results.json")]
    returncode, out, stderr = run_with_stalled_trainer(command, env, ns)
    assert returncode == 1, stderr
    assert_clean(stderr)
    said = stderr.strip().splitlines()[-1]
    assert said.startswith("opal experiment commands: gave up (") and said.endswith("marked incomplete"), said
    results = json.loads((tmp_path / "results.json").read_text())
    assert results == json.loads((tmp_path / "run" / "results.json").read_text())
    assert results["complete"] is False and results["gave_up"] in said
    assert "within 3s" in results["gave_up"]  # the trainer timeout, not the turn timeout
    assert results["rows"] == [] and results["test_dialogs"] == {} and "INCOMPLETE: gave up" in out
    # at most the imitation batch started: its dialogs that ended, and those whose labels were not stored
    assert all(r["agent"] == "imitation" and r["dialogs"] == len(r["ended"]) for r in results["progress"])
    assert len(results["unstored_label_sessions"]) <= sum(r["dialogs"] for r in results["progress"])
    assert processes_of(ns) == []
