"""Models from the bus trust nothing: bounded decompression, each model class's checks, a corrupt
or refused version skipped with one BusError, the trainer's own numbering, fetches off the worker."""
from __future__ import annotations

import io
import os
import pickle
import threading
import zipfile

import numpy as np
import pytest

import services.models.artifacts as artifacts
from schemas.codec import decode, encode
from schemas.messages import MAX_MODEL_VERSION, BusError, ModelVersion
from services.models.artifacts import ArtifactError, load_npz, save_npz
from services.skills.objects.classifiers import ClassifierBank, PredicateModel
from services.skills.objects.embedding import EmbeddingSettings
from services.skills.objects.embedding_bank import EmbeddingBank
from services.skills.hierarchy.attribute_net import AttributeNet
from services.skills.commands.ccg.parser import SemanticParser
from services.skills.commands.command_ktdq import CommandPolicy
from services.skills.hierarchy.hierarchical_learned import Condition
from services.skills.hierarchy.hierarchical_static import StaticHierarchySettings
from services.skills.objects.reinforce import ReinforcePolicy
from services.runtime.bus import InMemoryBus
from services.runtime.service import Service
from services.runtime.settings import Settings
from services.skills.hierarchy.hierarchical_candidates import DescriptionHistory
from services.skills.hierarchy.hierarchy_model import HierarchyModel
from services.models.announced import AnnouncedModels
from services.models.store import ModelStore
from tests.conftest import wait_until


def npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=False)
    return buffer.getvalue()


def write_zip(path, members: dict[str, bytes], compression=zipfile.ZIP_DEFLATED) -> None:
    with zipfile.ZipFile(path, "w", compression) as archive:
        for name, data in members.items():
            archive.writestr(name, data)


# -- bounded reading --------------------------------------------------------------------

def test_npz_round_trip_keeps_dtypes_shapes_and_fortran_order(tmp_path):
    arrays = {"a": np.arange(12, dtype=np.float32).reshape(3, 4), "b": np.asfortranarray(np.eye(3)),
              "s": np.array(["x", "yz"]), "flag": np.array(True), "empty": np.zeros((0, 384), np.float32)}
    save_npz(tmp_path / "m.npz", arrays)
    loaded = load_npz(tmp_path / "m.npz")
    assert set(loaded) == set(arrays)
    for name, array in arrays.items():
        assert loaded[name].dtype == array.dtype and np.array_equal(loaded[name], array)
    loaded["a"][0, 0] = 7  # writable, like np.load's
    np.savez_compressed(tmp_path / "c.npz", **arrays)  # compressed members read the same
    assert all(np.array_equal(load_npz(tmp_path / "c.npz")[n], a) for n, a in arrays.items())


def test_a_zip_bomb_is_refused_before_it_is_decompressed(tmp_path, monkeypatch):
    monkeypatch.setattr(artifacts, "MAX_UNCOMPRESSED_BYTES", 2**20)
    bomb = tmp_path / "bomb.npz"
    write_zip(bomb, {"x.npy": npy_bytes(np.zeros(4 * 2**20, np.uint8))})  # 4 MB of zeros in ~4 KB
    assert bomb.stat().st_size < 64 * 2**10
    with pytest.raises(ArtifactError, match="exceed"):
        load_npz(bomb)
    # members under the bound one by one, over it together
    write_zip(bomb, {f"x{i}.npy": npy_bytes(np.zeros(400 * 2**10, np.uint8)) for i in range(3)})
    with pytest.raises(ArtifactError, match="exceed"):
        load_npz(bomb)


def test_a_header_that_lies_is_caught_while_reading(tmp_path):
    data = npy_bytes(np.zeros(1000, np.float64))
    short_header = npy_bytes(np.zeros(10, np.float64))[:-80] + np.zeros(1000).tobytes()
    for members, problem in (({"x.npy": short_header}, "more bytes"),  # declares 10 values, holds 1000
                             ({"x.npy": data[:-8]}, "truncated"),
                             ({"x.txt": data}, "not an array"),
                             ({"x.npy": b"\x93NUMPY\x09\x00junk"}, "not read|not an .npy")):
        path = tmp_path / "lie.npz"
        write_zip(path, members)
        with pytest.raises(ArtifactError, match=problem):
            load_npz(path)
    # the zip's own size fields say 100 bytes: only those are read, and the member is refused
    path = tmp_path / "zipsize.npz"
    write_zip(path, {"x.npy": data}, zipfile.ZIP_STORED)
    raw = bytearray(path.read_bytes())
    size = len(data).to_bytes(4, "little")
    for at in (i for i in range(len(raw) - 3) if raw[i:i + 4] == size):
        raw[at:at + 4] = (100).to_bytes(4, "little")
    path.write_bytes(bytes(raw))
    with pytest.raises(ArtifactError, match="truncated|CRC|not an .npy"):
        load_npz(path)


def test_pickles_non_finite_values_junk_and_oversized_files_are_refused(tmp_path, monkeypatch):
    path = tmp_path / "m.npz"
    np.savez(path, x=np.array([{"a": 1}], dtype=object))  # a pickle inside an npz
    with pytest.raises(ArtifactError, match="object arrays"):
        load_npz(path)
    np.savez(path, x=np.array([1.0, np.nan]))
    with pytest.raises(ArtifactError, match="not finite"):
        load_npz(path)
    for junk in (b"", b"PK\x03\x04 junk", os.urandom(5000)):
        path.write_bytes(junk)
        with pytest.raises(ArtifactError, match="not a readable"):
            load_npz(path)
    monkeypatch.setattr(artifacts, "MAX_ARTIFACT_BYTES", 100)
    save_npz(path, {"x": np.zeros(100)})
    with pytest.raises(ArtifactError, match="exceed"):
        load_npz(path)


# -- each model class's checks ------------------------------------------------------------

def bank() -> ClassifierBank:
    models = {"red": PredicateModel("red", 3, 2, 0.5, np.array([1.0, -1.0, 0.5], np.float32), np.array([0.1, 0.2]),
                                    np.array([0.6, 0.4]), np.array([1, 2, 3, 4, 5])),
              "new": PredicateModel("new", 1, 0, labeled=np.array([6]))}
    return ClassifierBank(models, 3, {"visual": (0, 2), "haptic": (2, 3)})


class Words:
    def encode(self, texts):
        return np.random.default_rng(len(texts)).normal(size=(len(texts), 384)).astype(np.float32)


def embedding_bank() -> EmbeddingBank:
    features = np.random.default_rng(0).normal(size=(20, 3)).astype(np.float32)
    labels = {"red": {i: i < 10 for i in range(0, 20, 2)}, "blue": {1: True}}
    return EmbeddingBank.train(labels, features, Words(), settings=EmbeddingSettings(epochs=1))


def hierarchy() -> HierarchyModel:
    condition = Condition("q", "static", "a3c")
    return HierarchyModel(AttributeNet(3, 4), np.full(4, 0.5), np.ones((5, 4), bool), DescriptionHistory.empty(4),
                          condition, condition.policy(StaticHierarchySettings(), 0))


def parser() -> SemanticParser:
    model = SemanticParser.__new__(SemanticParser)
    model.weights = {"a": 1.0, "b": -0.5}
    return model


def changed(arrays, name, value):
    return {**arrays, name: value}


VALID = {"classifiers": (bank, lambda a: ClassifierBank.validate(a, (10, 3))),
         "embedding": (embedding_bank, lambda a: EmbeddingBank.validate(a, (20, 3))),
         "hierarchy": (hierarchy, HierarchyModel.validate),
         "policy": (ReinforcePolicy, ReinforcePolicy.validate),
         "command-policy": (CommandPolicy, CommandPolicy.validate),
         "parser": (parser, SemanticParser.validate)}

CORRUPT = {
    "classifiers": [lambda a: changed(a, "weights", a["weights"][:1]),  # rows disagree with the predicates
                    lambda a: changed(a, "predicates", np.array(["red", "red"])),
                    lambda a: changed(a, "kappa", np.array([2.0, 0.0])),
                    lambda a: changed(a, "positives", np.array([-1, 0])),
                    lambda a: changed(a, "context_ranges", np.array([[0, 2], [2, 9]])),
                    lambda a: changed(a, "dim", np.array(4)),  # not this world's features
                    lambda a: changed(a, "labeled", np.array([1, 2, 3, 4, 99, 6])),  # no object 99
                    lambda a: changed(a, "labeled_counts", np.array([1, 1])),
                    lambda a: changed(a, "weights", a["weights"].astype(np.int64)),
                    lambda a: {k: v for k, v in a.items() if k != "biases"}],
    "embedding": [lambda a: changed(a, "vectors", a["vectors"][:, :10]),
                  lambda a: changed(a, "thresholds", np.array([0.5, 1.5])),
                  lambda a: changed(a, "embedding.f.weight", np.zeros((64, 4), np.float32)),
                  lambda a: {k: v for k, v in a.items() if k != "embedding.g.bias"},
                  lambda a: changed(a, "image_index.index", np.zeros(4, np.float32)),
                  lambda a: changed(a, "word_index.index", np.zeros(64, np.uint8))],  # no faiss index
    "hierarchy": [lambda a: changed(a, "net_thresholds", np.full(3, 0.5)),
                  lambda a: changed(a, "known", np.ones((5, 3), bool)),
                  lambda a: changed(a, "condition", np.array(["q", "static", "evil"])),
                  lambda a: {k: v for k, v in a.items() if k != "level.decision.0"},
                  lambda a: changed(a, "history_succeeded", np.ones(4)),  # more successes than uses
                  lambda a: changed(a, "net.psi.0.bias", np.zeros(7, np.float32))],
    "policy": [lambda a: changed(a, "theta", a["theta"][:-1]),
               lambda a: changed(a, "features", a["features"][::-1]),
               lambda a: changed(a, "hyper", np.array([-1.0, 1.0, 0.01]))],
    "command-policy": [lambda a: changed(a, "P", a["P"][:-1]),
                       lambda a: changed(a, "P", a["P"] + np.triu(np.ones_like(a["P"]), 1)),
                       lambda a: changed(a, "theta", a["theta"].astype(np.float32)[:3])],
    "parser": [lambda a: changed(a, "values", np.zeros(3)),
               lambda a: changed(a, "names", np.array(["a", "a"]))],
}


@pytest.mark.parametrize("kind", sorted(VALID))
def test_each_model_class_accepts_its_own_arrays_and_refuses_corrupt_ones(kind):
    make, validate = VALID[kind]
    arrays = make().arrays()
    validate(arrays)
    for corrupt in CORRUPT[kind]:
        with pytest.raises(ArtifactError):
            validate(corrupt(dict(arrays)))


# -- the store ----------------------------------------------------------------------------

def test_corrupt_latest_versions_on_disk_are_quarantined_and_the_previous_is_loaded(tmp_path):
    store = ModelStore(tmp_path / "models")
    name = "a.classifiers"
    store.save(name, bank())
    good = store.path(name, 1).read_bytes()
    corrupt = [good[: len(good) // 2], b"junk bytes",  # truncated, junk
               pickle.dumps({"weights": 1})]
    for data in corrupt:
        store.path(name, store.save(name, bank())[0]).write_bytes(data)
    pickled = store.path(name, store.save(name, bank())[0])
    np.savez(pickled, predicates=np.array([object()], dtype=object))  # a pickle inside an npz
    assert store.latest(name) == 5
    refused = []
    version, model = store.load_latest(name, ClassifierBank.load, refused.append)
    assert version == 1 and model.content_hash() == bank().content_hash()
    assert len(refused) == 4 and all(r.startswith("refused:") for r in refused)
    assert store.versions(name) == [1], "junk never stays the latest"
    assert len(list((tmp_path / "models" / ".quarantine").iterdir())) == 4
    assert store.names() == [name]
    assert store.save(name, bank())[0] == 2


def test_the_trainer_numbers_from_its_own_versions_never_a_fetched_or_out_of_bounds_one(tmp_path):
    store = ModelStore(tmp_path / "models")
    name = "a.classifiers"
    store.save(name, bank())
    forged = store.path(name, 10**6)
    forged.parent.mkdir(parents=True)
    save_npz(forged, bank().arrays())
    (forged.parent / ModelStore.FETCHED).touch()
    for folder in (str(MAX_MODEL_VERSION + 1), str(2**63 - 1), "0", "-3"):
        (tmp_path / "models" / name / folder).mkdir()
        save_npz(tmp_path / "models" / name / folder / "model.npz", bank().arrays())
    assert store.versions(name) == [1, 10**6] and store.own_versions(name) == [1]
    assert store.save(name, bank())[0] == 2
    # a fetched version is never preferred over the trainer's own where both exist
    assert store.load_latest(name, ClassifierBank.load, pytest.fail)[0] == 2
    # and no version beyond the bound is ever written
    last = store.path(name, MAX_MODEL_VERSION)
    last.parent.mkdir()
    save_npz(last, bank().arrays())
    with pytest.raises(ValueError, match="no version left"):
        store.save(name, bank())


class ServingBus:
    def __init__(self, *replies: bytes):
        self.replies = replies

    def query(self, key, timeout):
        return [(key, data) for data in self.replies]


def announced(version: int, model=None) -> ModelVersion:
    model = model or bank()
    return ModelVersion(name="a.classifiers", version=version, content_hash=model.content_hash(), path="/elsewhere")


def test_fetched_bytes_are_bounded_staged_and_the_first_valid_reply_wins(tmp_path, monkeypatch):
    source, here = ModelStore(tmp_path / "trainer"), ModelStore(tmp_path / "here")
    data = source.path("a.classifiers", source.save("a.classifiers", bank())[0]).read_bytes()
    model = here.fetch_verified(announced(3), ServingBus(b"junk", data), "t", ClassifierBank.load)
    assert model.content_hash() == bank().content_hash() and here.versions("a.classifiers") == [3]
    assert here.fetched("a.classifiers", 3) and here.own_versions("a.classifiers") == []
    assert list((tmp_path / "here" / ".incoming").iterdir()) == []
    monkeypatch.setattr("services.models.store.MAX_ARTIFACT_BYTES", len(data) - 1)
    with pytest.raises(ArtifactError, match="exceed"):
        here.fetch_verified(announced(4), ServingBus(data), "t", ClassifierBank.load)
    with pytest.raises(TimeoutError, match="no reply"):
        here.fetch_verified(announced(5), ServingBus(), "t", ClassifierBank.load)
    assert here.versions("a.classifiers") == [3] and not (tmp_path / "here" / "a.classifiers" / "4").exists()


# -- fetched off the worker thread -------------------------------------------------------------

class Receiver(Service):
    """A service holding ".classifiers" models, which also handles dialog turns (counted)."""

    name = "receiver"

    def setup(self) -> None:
        self.turns = 0
        self.classifiers = AnnouncedModels(self, ModelStore(self.settings.run_dir / "models"), ".classifiers",
                                           ClassifierBank.load, warm_start=True, timeout=1.0)
        self.on_models(self.classifiers.take)
        self.on("dialog/*/user", None, lambda message, key: setattr(self, "turns", self.turns + 1))


def test_a_silent_announcer_does_not_stall_turns_and_the_swap_lands_on_the_worker(tmp_path):
    bus = InMemoryBus()
    release, data = threading.Event(), {}
    source = ModelStore(tmp_path / "trainer")
    data["a.classifiers"] = source.path("a.classifiers", source.save("a.classifiers", bank())[0]).read_bytes()

    def artifact(key, payload):  # answers only once released (the in-memory bus has no timeout)
        release.wait(10)
        return data[key.split("/")[3]]
    bus.declare_queryable("opal/t/artifacts/**", artifact)
    errors = []
    bus.subscribe("opal/t/errors", lambda key, payload: errors.append(decode(payload)))
    receiver = Receiver(bus, Settings(ns="t", run_dir=tmp_path / "here"))
    receiver.start()
    swapped_on = []
    receiver.classifiers._fetched = (lambda original: lambda *args: (swapped_on.append(threading.current_thread()),
                                                                   original(*args)))(receiver.classifiers._fetched)
    try:
        bus.publish("opal/t/models/a.classifiers", encode(announced(7)))
        bus.publish("opal/t/models/a.classifiers", encode(announced(8)))  # waits for the one being fetched
        from schemas.messages import Label
        for i in range(20):
            bus.publish(f"opal/t/dialog/s{i}/user", encode(Label(label_id=str(i), agent="a", predicate="p",
                                                                 object_id=1, value=True, session="s", turn=0)))
        wait_until(lambda: receiver.turns == 20, 5, message="turns handled while the fetch waits")
        assert receiver.models == {}
        release.set()
        wait_until(lambda: receiver.models.get("a.classifiers") == 8, 5, message="v8 in use")
        assert swapped_on and all(t is receiver._worker for t in swapped_on)
        assert receiver.classifiers.get("a")[1] == {"a.classifiers": 8} and errors == []
        # a version not newer than the one in use is ignored; a refused one is one BusError
        bus.publish("opal/t/models/a.classifiers", encode(announced(8, ClassifierBank({}, 3))))
        data["a.classifiers"] = b"junk"
        bus.publish("opal/t/models/a.classifiers", encode(announced(9)))
        wait_until(lambda: errors, 5, message="a BusError for v9")
        assert len(errors) == 1 and isinstance(errors[0], BusError) and "refused" in errors[0].error
        assert receiver.models["a.classifiers"] == 8
    finally:
        release.set()
        receiver.stop()


def test_a_forged_version_in_the_shared_store_moves_neither_the_trainers_numbering_nor_a_restart(tmp_path):
    """Trainer and grounding on one run dir; a forger announces v10^6 and serves it with a matching
    hash (only the ACL keeps forgers off the bus): grounding takes it, but the trainer numbers on
    from its own v1, never serves the forged bytes, and a restarted grounding starts on v2."""
    from schemas.messages import TrainBarrier
    from services.grounding.service import GroundingService
    from services.trainer.service import TrainerService
    from tests.test_trainer_schedules import answered_dialog, collect, publish, settings
    bus = InMemoryBus()
    config = settings(tmp_path, "run", train_schedule="barrier")
    trainer, grounding = TrainerService(bus, config), GroundingService(bus, config)
    trainer.start()
    grounding.start()
    versions = collect(bus, "opal/t/models/**")
    name = "baseline.classifiers"
    try:
        publish(bus, answered_dialog("s1"))
        publish(bus, TrainBarrier(agent="baseline", batch="b1", sessions=["s1"]))
        wait_until(lambda: grounding.models.get(name) == 1, message="grounding on v1")
        forged = ClassifierBank({}, grounding.stages["objects"].features.shape[1])
        forger = ModelStore(tmp_path / "forger")
        data = forger.path(name, forger.save(name, forged)[0]).read_bytes()
        bus.declare_queryable(f"opal/t/artifacts/{name}/{10**6}", lambda key, payload: data)
        publish(bus, ModelVersion(name=name, version=10**6, content_hash=forged.content_hash(), path="/x"))
        wait_until(lambda: grounding.models.get(name) == 10**6, message="the forged version taken")
        assert trainer.store.fetched(name, 10**6)
        assert trainer._serve_artifact(f"opal/t/artifacts/{name}/{10**6}", b"") == b""
        publish(bus, answered_dialog("s2"))
        publish(bus, TrainBarrier(agent="baseline", batch="b2", sessions=["s2"]))
        wait_until(lambda: [v for v in versions if v.barrier == "b2"], message="the version of b2")
        assert [v.version for v in versions if v.barrier == "b2"] == [2]
        grounding.stop()
        grounding = GroundingService(bus, config)
        grounding.start()
        assert grounding.models[name] == 2
    finally:
        grounding.stop()
        trainer.stop()


def test_opal_parse_skips_a_corrupt_parser_with_one_line(tmp_path):
    import subprocess
    import sys
    junk = tmp_path / "run" / "models" / "commands.parser" / "1" / "model.npz"
    junk.parent.mkdir(parents=True)
    junk.write_bytes(b"PK\x03\x04 not a parser")
    out = subprocess.run([sys.executable, "-m", "services.cli", "parse", "bring robert a coffee",
                          "--run-dir", str(tmp_path / "run")], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("parser: seed-initialised")
    (line,) = out.stderr.strip().splitlines()
    assert line.startswith("opal parse: refused: commands.parser v1 on disk") and "Traceback" not in out.stderr
    assert not junk.exists()
