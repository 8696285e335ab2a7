"""`opal experiment hierarchical --bus`: chapter 6 through real service processes on Zenoh
loopback gives the in-process experiment's dialogs, and the log holds every turn."""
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
from tests.conftest import free_port

COMMON = ["--protocol", "current", "--seeds", "1", "--n-objects", "800", "--extractor", "handcrafted", "--quick",
          "--batches", "1", "1", "2",
          "--batch-size", "5", "--decision", "a3c", "--clarification", "q", "--al", "q"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("hierarchical-bus")
    env = {**os.environ, "OPAL_HOME": str(root / "home")}
    cache = ["--cache-dir", str(root / "cache")]
    bus = [sys.executable, "-m", "services.cli", "experiment", "hierarchical", "--bus", "--ns", f"hbus{os.getpid()}",
           "--endpoint", f"tcp/127.0.0.1:{free_port()}", "--run-dir", str(root / "run"), *cache, *COMMON,
           "--json", str(root / "bus.json")]
    done = subprocess.run(bus, capture_output=True, text=True, timeout=400, env=env)
    assert done.returncode == 0, done.stdout + done.stderr[-3000:]
    local = [sys.executable, "-m", "services.cli", "experiment", "hierarchical", *cache, *COMMON,
             "--json", str(root / "local.json")]
    done = subprocess.run(local, capture_output=True, text=True, timeout=400, env=env)
    assert done.returncode == 0, done.stdout + done.stderr[-3000:]
    return {"root": root, "bus": json.loads((root / "bus.json").read_text()),
            "local": json.loads((root / "local.json").read_text())}


def test_the_services_give_the_in_process_dialogs(runs):
    bus, local = runs["bus"]["batches"], runs["local"]["batches"]
    assert len(bus) == 4 * 2 and bus == local  # 4 conditions x 2 test batches: every target, length and outcome
    learned = [b for b in bus if b["decision"] == "a3c" and b["clarification"] == "q"]
    assert all(len(b["outcomes"]) == 5 for b in learned)
    assert runs["bus"]["rows"] == runs["local"]["rows"]
    assert runs["bus"]["bus"] is True and runs["local"]["bus"] is False


def test_the_log_holds_every_turn_and_each_batch_announces_a_model(runs):
    kinds, versions, finished = Counter(), set(), set()
    for record in iter_records([runs["root"] / "run"]):
        kinds[record.topic] += 1
        if record.topic in ("ModelVersion", "Outcome"):
            message = decode(record.data)
            if isinstance(message, ModelVersion):
                versions.add((message.name.split("-", 1)[1], message.version))
            else:
                finished.add(message.state.session)
    turns = kinds["SystemAct"]
    assert turns > 0 and kinds["HierarchyCandidates"] == kinds["AttributeGrounding"] == turns
    assert len(finished) == 2 * (1 + 1 + 2) * 5 + 2 * 2 * 5  # learned: every phase; static: testing only
    names = Counter(name for name, _ in versions)
    # learned: a reset at initialisation and at testing, and one version per batch; static: testing only
    assert names["a3c-q-q.hierarchy"] == 2 + 4 and names["static-static-static.hierarchy"] == 1 + 2
