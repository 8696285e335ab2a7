"""Grounding as an API: `opal ground` ranks objects for a description with an agent's current
classifiers, over the bus (the grounding service's `ground` queryable) and offline (the latest
models on disk), with each predicate's margin and backend."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from schemas.codec import decode, encode
from schemas.messages import GroundRequest
from services.models.names import classifiers_model
from services.models.store import ModelStore
from services.runtime.launch import stop_supervisor
from services.runtime.settings import Settings
from services.skills.objects.classifiers import ClassifierBank, fit_predicate
from services.skills.objects.ground_api import rank_objects
from services.worlds.context import feature_contexts, world_and_features
from services.worlds.predicates import stem
from tests.conftest import opal_up
from tests.test_folder_world import photo_folder

AGENT = "inquisitive-photos"


def trained_bank(settings: Settings, words=("red", "mug")) -> ClassifierBank:
    """Classifiers of the photo world's words, from every photo's true label."""
    world, features = world_and_features(settings)
    models = {}
    for word in words:
        y = np.array([world.has(o, stem(word)) for o in range(world.n_objects)], dtype=int)
        models[stem(word)] = fit_predicate(stem(word), features, y, feature_contexts(settings))
    return ClassifierBank(models, features.shape[1], feature_contexts(settings))


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    root = tmp_path_factory.mktemp("ground")
    folder = photo_folder(root / "photos")
    settings = Settings(world=f"images:{folder}", extractor="handcrafted", cache_dir=root / "cache",
                        run_dir=root / "run")
    return root, folder, settings


def test_a_description_ranks_the_objects_it_fits_first(photos):
    _, _, settings = photos
    world, features = world_and_features(settings)
    bank = trained_bank(settings)
    reply = rank_objects(GroundRequest("the heavy red mug", AGENT), bank, features, world.name_of, {"x": 1})
    assert reply.error == "" and reply.ranking[0].name == "red_mug.png"
    assert [(p.word, p.backend) for p in reply.predicates] == [("heavy", "none"), ("red", "classifier"),
                                                               ("mug", "classifier")]
    assert all(len(r.margins) == 3 and r.margins[0] == 0.0 for r in reply.ranking)  # "heavy": no classifier
    assert sorted(r.object_id for r in reply.ranking) == list(range(12))
    scores = [r.score for r in reply.ranking]
    assert scores == sorted(scores, reverse=True)
    some = rank_objects(GroundRequest("red mug", AGENT, [0, 8, 3]), bank, features, world.name_of, {})
    assert sorted(r.object_id for r in some.ranking) == [0, 3, 8] and some.ranking[0].object_id == 8
    assert "no predicate" in rank_objects(GroundRequest("the", AGENT), bank, features, world.name_of, {}).error
    assert "not in this world of 12" in rank_objects(GroundRequest("red", AGENT, [12]), bank, features,
                                                     world.name_of, {}).error


def opal(*argv: str, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *argv], capture_output=True, text=True,
                          timeout=120, env=env)


def test_opal_ground_asks_the_running_deployment_and_offline_gives_the_same(photos, monkeypatch):
    root, folder, _ = photos
    monkeypatch.setenv("OPAL_HOME", str(root / "home"))
    models = ModelStore(root / "run" / "models")
    seeded = Settings(world=f"images:{folder}", extractor="handcrafted", cache_dir=root / "cache")
    models.save(classifiers_model(AGENT), trained_bank(seeded))  # the deployment warm-starts from it
    settings = opal_up(root, "ground", n_objects=100, world=f"images:{folder}")
    try:
        online = opal("ground", "the red mug", "--ns", settings.ns, "--agent", AGENT, "--json")
        assert online.returncode == 0, online.stderr
        reply = json.loads(online.stdout)
        assert reply["ranking"][0]["name"] == "red_mug.png" and len(reply["ranking"]) == 12
        assert reply["model_versions"] == {f"{AGENT}.classifiers": 1}
        offline = opal("ground", "the red mug", "--ns", settings.ns, "--agent", AGENT, "--json", "--offline")
        assert offline.returncode == 0, offline.stderr
        assert json.loads(offline.stdout)["ranking"] == reply["ranking"]
        table = opal("ground", "red mug", "--ns", settings.ns, "--agent", AGENT, "--objects", "0,8", "--top", "1")
        assert table.returncode == 0 and "red_mug.png" in table.stdout and "... 1 more" in table.stdout
        nobody = opal("ground", "red mug", "--ns", settings.ns, "--agent", "nobody")
        assert nobody.returncode == 2 and "'nobody' has no classifiers yet" in nobody.stderr and AGENT in nobody.stderr
        from services.runtime.deployment import edge_bus
        with edge_bus(settings, identity="simulator") as bus:  # bad bytes get a reply that says so, not a crash
            (_, garbage), = bus.query(f"opal/{settings.ns}/ground", b"\x93not a request", timeout=10)
            assert decode(garbage).error.startswith("rejected")
            (_, again), = bus.query(f"opal/{settings.ns}/ground", encode(GroundRequest("red", AGENT)), timeout=10)
            assert decode(again).ranking
    finally:
        stop_supervisor(settings.ns)
