"""`opal experiment oal-policy --bus`: chapter 5 over real service processes on Zenoh loopback.
The trainer learns the policy from the logged episodes and the policy service acts with the
weights it announced; both are checked against the log."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from replay.reader import iter_records
from schemas.codec import decode
from schemas.messages import Candidates, ModelVersion, Outcome, SystemAct
from services.skills.objects.episodes import episodes_from_messages
from services.skills.objects.oal import LEARNING_RATE, StaticPolicy, choice_of
from services.skills.objects.reinforce import ReinforcePolicy, action_features
from services.runtime.seeding import turn_rng
from tests.conftest import free_port, run_with_stalled_trainer

BATCH = 6


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("oal-bus")
    ns = f"oalbus{os.getpid()}"
    env = {**os.environ, "OPAL_HOME": str(root / "home")}
    command = [sys.executable, "-m", "services.cli", "experiment", "oal-policy", "--bus", "--protocol", "current", "--seeds", "1", "--ns", ns,
               "--endpoint", f"tcp/127.0.0.1:{free_port()}", "--run-dir", str(root / "run"),
               "--cache-dir", str(root / "cache"), "--n-objects", "240", "--extractor", "handcrafted",
               "--batches", "1", "1", "1", "--batch-size", str(BATCH), "--json", str(root / "results.json")]
    done = subprocess.run(command, capture_output=True, text=True, timeout=400, env=env)
    assert done.returncode == 0, done.stdout + done.stderr[-3000:]
    messages = [decode(r.data) for r in iter_records([root / "run"], ["Candidates", "SystemAct", "Outcome", "ModelVersion"])]
    return {"root": root, "results": json.loads((root / "results.json").read_text()), "messages": messages,
            "stdout": done.stdout}


def policy_file(root: Path, version: int) -> Path:
    (folder,) = (root / "run" / "models").glob("*.policy")
    return folder / str(version) / "model.npz"


def dialogs_of(messages) -> dict[str, list[tuple]]:
    """Each dialog's system acts in order (the act, what it asked, the guess), by its session
    without the run's prefix: the same dialog of two runs has the same key."""
    acts: dict[str, list] = {}
    for message in messages:
        if isinstance(message, SystemAct):
            query = message.query
            session = re.sub(r"^.*?-(learned|static)-", r"\1-", message.state.session)
            acts.setdefault(session, []).append(
                (message.state.turn, message.act, query and (query.kind, query.predicate, query.object_id), message.guess))
    return {session: sorted(turns) for session, turns in acts.items()}


def test_the_services_in_one_process_give_the_bus_dialogs(run, tmp_path):
    """Chapter 5's in-process turn is the skill's stages: the same experiment with every service in
    this process on the in-memory bus plays every dialog, turn for turn, as the Zenoh services did."""
    from services.runtime.deployment import in_process_deployment
    from services.runtime.settings import Settings
    from services.simulator.experiments.oal_policy import PROTOCOLS, run_experiment_on_bus
    from services.worlds.context import world_and_features
    import dataclasses
    settings = Settings(ns="oal-inproc", run_dir=tmp_path / "run", cache_dir=run["root"] / "cache", n_objects=240,
                        extractor="handcrafted", train_schedule="barrier", confidence="f1", skills="objects")
    config = dataclasses.replace(PROTOCOLS["current"], batch_size=BATCH, init_batches=1, train_batches=1,
                                 test_batches=1)
    world, _ = world_and_features(settings)
    heard = []
    with in_process_deployment(settings, ("nlu", "grounding", "selection", "policy", "trainer")) as running:
        running.bus.subscribe("opal/oal-inproc/dialog/*/system", lambda key, payload: heard.append(decode(payload)))
        rows = run_experiment_on_bus(running.client, world, config, [0], "inproc")
    over_bus, in_process = dialogs_of(run["messages"]), dialogs_of(heard)
    assert len(over_bus) == 4 * BATCH  # learned: three phases; static: the test batch
    assert in_process == over_bus
    assert rows == run["results"]["rows"]


def test_the_table_has_the_learned_and_static_rows(run):
    rows = {row["policy"]: row for row in run["results"]["rows"]}
    assert set(rows) == {"learned", "static"} and run["results"]["bus"] is True
    assert rows["learned"]["dialogs"] == rows["static"]["dialogs"] == BATCH
    assert rows["static"]["avg_dialog_length"] == pytest.approx(6.0)  # 5 questions, then the guess
    assert 1.0 <= rows["learned"]["avg_dialog_length"] <= 21.0 and "Table 5.1" in run["stdout"]


def test_the_trainer_learns_the_policy_from_the_logged_episodes(run):
    """Version 1 is REINFORCE on the initialisation batch's episodes, version 2 on the training batch's."""
    by_phase = {}
    for message in run["messages"]:
        if isinstance(message, (Candidates, SystemAct, Outcome)) and message.state.policy.endswith(".policy") \
                and message.state.training:
            by_phase.setdefault(message.state.phase, []).append(message)
    expected = ReinforcePolicy(learning_rate=LEARNING_RATE)
    for version, phase in ((1, "initialisation"), (2, "training")):
        episodes = episodes_from_messages(by_phase[phase])
        assert len(episodes) == BATCH
        expected.update(episodes)
        learned = ReinforcePolicy.load(policy_file(run["root"], version))
        assert np.allclose(learned.theta, expected.theta) and learned.theta.any()
    announced = [m for m in run["messages"] if isinstance(m, ModelVersion) and m.name.endswith(".policy")]
    assert [m.version for m in announced] == [1, 2] and all(m.metrics["episodes"] == BATCH for m in announced)


def test_the_policy_service_acts_with_the_announced_weights(run):
    """Every decision of the test phase is the learned policy's draw with the dialog's turn seed;
    of the initialisation phase, the static policy's."""
    final = ReinforcePolicy.load(policy_file(run["root"], 2))
    offered = {(m.state.session, m.state.turn): m for m in run["messages"] if isinstance(m, Candidates)}
    checked = {"testing": 0, "initialisation": 0}
    for act in (m for m in run["messages"] if isinstance(m, SystemAct) and m.state.phase in checked):
        candidates = offered[(act.state.session, act.state.turn)]
        if act.state.policy == "static" or candidates.state.pending is not None or len(act.state.asked) >= 20:
            continue
        rng = turn_rng(act.state.seed, act.state.turn, "policy")
        if act.state.phase == "testing":
            expected = final.act(action_features(candidates), rng)
        else:
            expected = StaticPolicy().choose(candidates, np.zeros(0), len(act.state.asked), rng)
        assert choice_of(candidates, act) == expected
        checked[act.state.phase] += 1
    assert checked["testing"] >= BATCH and checked["initialisation"] >= BATCH


def test_a_stalled_trainer_ends_the_experiment_with_what_finished_marked_incomplete(tmp_path):
    """The trainer SIGSTOPped once the services are live: no dialog's labels are committed, so after
    --trainer-timeout the experiment gives up, writes results.json with the batches whose dialogs
    ended, says so in one line, exits 1 and stops its deployment (the stopped trainer too)."""
    from tests.test_cli import assert_clean, processes_of
    ns = f"oalstall{os.getpid()}"
    env = {**os.environ, "OPAL_HOME": str(tmp_path / "home")}
    command = [sys.executable, "-m", "services.cli", "experiment", "oal-policy", "--bus", "--protocol", "current", "--seeds", "1", "--ns", ns,
               "--endpoint", f"tcp/127.0.0.1:{free_port()}", "--run-dir", str(tmp_path / "run"),
               "--cache-dir", str(tmp_path / "cache"), "--n-objects", "240", "--extractor", "handcrafted",
               "--batches", "1", "1", "1", "--batch-size", "4", "--trainer-timeout", "3",
               "--json", str(tmp_path / "results.json")]
    returncode, out, stderr = run_with_stalled_trainer(command, env, ns)
    assert returncode == 1, stderr
    assert_clean(stderr)
    said = stderr.strip().splitlines()[-1]
    assert said.startswith("opal experiment oal-policy: gave up (no trainer committed the labels of ") and \
        said.endswith(f"{tmp_path / 'results.json'} has the batches that finished, marked incomplete"), said
    results = json.loads((tmp_path / "results.json").read_text())
    assert results == json.loads((tmp_path / "run" / "results.json").read_text())
    assert results["complete"] is False and results["gave_up"] in said
    progress = results["progress"]
    assert progress and all(r["dialogs"] == len(r["ended"]) <= r["batch_size"] == 4 for r in progress)
    assert {(r["policy"], r["phase"]) for r in progress} <= {("learned", "initialisation"), ("static", "testing")}
    assert all(r.get("trained") is not True for r in progress)  # the trainer answered no barrier
    unstored = results["unstored_label_sessions"]
    assert unstored and sum(r["dialogs"] for r in progress) >= len(unstored)
    finished_static = sum(r["dialogs"] for r in progress if r["policy"] == "static" and r["dialogs"] == 4)
    assert [row["dialogs"] for row in results["rows"]] == ([finished_static] if finished_static else [])
    assert "INCOMPLETE: gave up" in out and results["config"]["batch_size"] == 4
    assert processes_of(ns) == []
