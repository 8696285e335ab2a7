"""services/trainer: answers -> labels, the durable LabelStore, the versioned ModelStore, `train_bank`."""
from __future__ import annotations

import dataclasses
import sqlite3
import time

import numpy as np
import pytest

from schemas.messages import DialogState, Label, ModelVersion, Query
from services.skills.objects.classifiers import ClassifierBank, PredicateModel, Usage
from services.models.pause import WritePause, WriteRefused
from services.skills.objects.label_store import WAL_LIMIT_BYTES, LabelStore
from services.skills.objects.labels import labels_from_answer
from services.models.names import agent_of, classifiers_model
from services.models.store import KEEP_VERSIONS, ModelStore
from services.trainer.service import record_labels, train_bank

STATE = DialogState(session="s9", agent="baseline-a", round=1, training=True, test_objects=[1, 2],
                    train_objects=[10, 11, 12], turn=4)


def label(predicate="red", object_id=10, value=True, session="s1", turn=1, agent="a") -> Label:
    return Label(label_id=f"{session}/{turn}/{predicate}/{object_id}", agent=agent, predicate=predicate,
                 object_id=object_id, value=value, session=session, turn=turn)


# -- labels_from_answer -------------------------------------------------------

def test_label_answer_gives_one_label():
    answer = Query("label", "red", True, object_id=11, label=False)
    state = dataclasses.replace(STATE, asked=[Query("example", "tall", False, example=12), answer])
    # the id names the answer's position in the dialog (2nd answer), not the turn
    assert labels_from_answer(state, answer) == [Label("s9/2/red/11", "baseline-a", "red", 11, False, "s9", 2)]


def test_example_answer_gives_one_positive():
    labels = labels_from_answer(STATE, Query("example", "tall", False, example=12))
    assert [(l.predicate, l.object_id, l.value) for l in labels] == [("tall", 12, True)]


def test_none_of_these_gives_a_negative_for_every_training_object():
    labels = labels_from_answer(STATE, Query("example", "tall", False, none_of_these=True))
    assert [(l.object_id, l.value) for l in labels] == [(10, False), (11, False), (12, False)]
    assert len({l.label_id for l in labels}) == 3


@pytest.mark.parametrize("query", [Query("label", "red", True, object_id=11), Query("example", "tall", False)])
def test_unanswered_query_gives_no_labels(query):
    assert labels_from_answer(STATE, query) == []


# -- LabelStore ---------------------------------------------------------------

def test_label_store_uses_wal(tmp_path):
    store = LabelStore(tmp_path / "db" / "labels.sqlite")
    assert store.db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    store.close()
    other = sqlite3.connect(tmp_path / "db" / "labels.sqlite")  # WAL is a property of the file
    assert other.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    other.close()


def test_label_store_dedupes_by_label_id(tmp_path):
    store = LabelStore(tmp_path / "labels.sqlite")
    first = label()
    assert store.add([first, label(), label(object_id=11)]) == [first, label(object_id=11)]
    assert store.add([first]) == []
    assert store.count() == 2 and store.count("a") == 2 and store.count("b") == 0


def full_disk(store: LabelStore) -> None:
    """SQLite's own page limit: every write that needs a new page fails as on a full disk."""
    pages = store.db.execute("PRAGMA page_count").fetchone()[0]
    store.db.execute(f"PRAGMA max_page_count = {pages}")


def test_a_refused_write_stores_nothing_and_says_once_that_storing_paused_and_once_that_it_resumed(tmp_path, caplog):
    store = LabelStore(tmp_path / "labels.sqlite")
    store.add([label()])
    full_disk(store)
    many = [label(predicate=f"p{i}", object_id=i, session="s2") for i in range(2000)]
    with pytest.raises(WriteRefused) as first:
        store.add(many)
    with pytest.raises(WriteRefused) as second:
        store.add(many)
    assert first.value.first and not second.value.first and "full" in str(first.value)
    assert store.count() == 1 and store.heard("a") == ["red"] and store.pause.paused and store.pause.refused == 2
    store.db.execute("PRAGMA max_page_count = 1073741823")  # space freed
    store.pause.clock = lambda: time.monotonic() + WritePause.QUIET_S  # and no write refused since
    with caplog.at_level("WARNING", logger="services.skills.objects.label_store"):
        assert store.add(many) == many
        store.add([label(object_id=12)])
    assert store.count() == 2002 and store.pause.paused is None and store.pause.refused == 0
    assert "p1999" in store.heard("a")  # each new label's predicate heard in the same commit
    resumed = [r.getMessage() for r in caplog.records if "succeed again" in r.getMessage()]
    assert resumed == ["label store: writes succeed again (2 refused: database or disk is full)"]
    store.close()


def test_a_nearly_full_disk_letting_small_writes_through_is_one_pause():
    now = [100.0]
    pause = WritePause("label store", "re-sent", clock=lambda: now[0])
    full = OSError(28, "No space left on device")
    refused = pause.refuse(full)
    assert refused.first and str(refused) == "label store paused: [Errno 28] No space left on device; re-sent"
    for _ in range(3):  # small writes fit between refused ones: still the same pause
        now[0] += 1.0
        pause.succeeded()
        assert not pause.refuse(full).first
    now[0] += WritePause.QUIET_S
    pause.succeeded()  # writes succeed again for good
    assert pause.paused is None and pause.refuse(full).first


def test_the_write_ahead_log_stays_small(tmp_path):
    """SQLite's default let the WAL grow to 4 MB (1000 pages) and stay that big after each
    checkpoint: most of a 5 MB disk. One commit per dialog, as the trainer makes them."""
    store = LabelStore(tmp_path / "labels.sqlite")
    store.db.execute("PRAGMA synchronous = OFF")  # what is measured is the WAL's size, not fsync's time
    wal = tmp_path / "labels.sqlite-wal"
    largest = 0
    for dialog in range(400):
        store.add([label(predicate=f"p{dialog % 40}", object_id=o, session=f"s{dialog}") for o in range(6)])
        store.finish(f"s{dialog}", "a", [f"p{dialog % 40}"], True)
        largest = max(largest, wal.stat().st_size)
    assert store.count() == 2400
    assert largest < 2 * WAL_LIMIT_BYTES, largest
    store.close()


def test_later_label_overrides_and_replay_does_not_undo_it(tmp_path):
    store = LabelStore(tmp_path / "labels.sqlite")
    store.add([label(value=True, turn=1), label(object_id=11, value=False, turn=1)])
    store.add([label(value=False, turn=3)])
    assert store.labels("a", "red") == {10: False, 11: False}
    store.add([label(value=True, turn=1)])  # the earlier answer replayed: a duplicate id, ignored
    assert store.labels("a", "red") == {10: False, 11: False}
    assert store.labels("b", "red") == {} and store.labels("a", "mug") == {}


def test_heard_bookkeeping(tmp_path):
    store = LabelStore(tmp_path / "labels.sqlite")
    assert store.hear("a", ["red", "mug", "red"]) == ["red", "mug"]
    assert store.hear("a", ["mug", "tall"]) == ["tall"]
    assert store.hear("b", ["red"]) == ["red"]
    assert store.heard("a") == ["mug", "red", "tall"]
    assert store.heard("nobody") == []
    store.add([label(agent="c")])
    assert sorted(store.agents()) == ["a", "b", "c"]


def test_label_store_counts_how_finished_dialogs_used_each_predicate(tmp_path):
    store = LabelStore(tmp_path / "labels.sqlite")
    store.finish("s1", "a", ["red", "mug", "red"], success=True)
    store.finish("s2", "a", ["red"], success=False)
    store.finish("s2", "a", ["red"], success=False)  # a re-sent outcome counts once
    store.finish("s3", "b", ["mug"], success=True)
    store.finish("s4")  # no description (an older caller)
    usage, dialogs = store.usage("a")
    assert usage == {"red": Usage(2, 1), "mug": Usage(1, 1)} and dialogs == 2
    assert store.usage("b") == ({"mug": Usage(1, 1)}, 1) and store.finished(["s1", "s2", "s3", "s4"])


def test_label_store_persists_across_reopen(tmp_path):
    path = tmp_path / "labels.sqlite"
    store = LabelStore(path)
    store.hear("a", ["red"])
    store.add([label(), label(object_id=11, value=False)])
    store.close()
    reopened = LabelStore(path)
    assert reopened.heard("a") == ["red"]
    assert reopened.labels("a", "red") == {10: True, 11: False}
    assert reopened.add([label()]) == []  # still known after the restart
    reopened.close()


# -- ModelStore ---------------------------------------------------------------

def small_bank(bias: float) -> ClassifierBank:
    return ClassifierBank({"red": PredicateModel("red", 3, 3, 0.5, np.array([1.0, -1.0], dtype=np.float32),
                                                 np.array([bias]), np.array([1.0])),
                           "new": PredicateModel("new", 1, 0)}, dim=2)


def test_model_store_versions(tmp_path):
    store = ModelStore(tmp_path / "models")
    name = classifiers_model("baseline-a")
    assert agent_of(name) == "baseline-a"
    assert store.latest(name) is None and store.versions(name) == [] and store.names() == []
    first, second = small_bank(0.0), small_bank(0.25)
    assert store.save(name, first)[0] == 1
    version, path = store.save(name, second)
    assert version == 2 and path.exists()
    assert store.versions(name) == [1, 2] and store.latest(name) == 2 and store.names() == [name]
    assert store.load(name, 1, ClassifierBank.load).content_hash() == first.content_hash()
    assert store.load(name, 2, ClassifierBank.load).content_hash() == second.content_hash() != first.content_hash()


def test_the_model_store_keeps_the_newest_versions_and_every_pinned_one(tmp_path):
    """A retrain every 2 s left a version on disk each time, for good; a pinned version (a
    barrier's announcement names it and is re-sent after a restart) must stay loadable."""
    store = ModelStore(tmp_path / "models")
    name, bank = classifiers_model("a"), small_bank(0.0)
    assert store.save(name, bank, pinned=True)[0] == 1
    for _ in range(KEEP_VERSIONS + 4):
        store.save(name, bank)
    newest = list(range(6, 6 + KEEP_VERSIONS))
    assert store.versions(name) == [1, *newest] and store.latest(name) == newest[-1]
    assert store.load(name, 1, ClassifierBank.load).content_hash() == bank.content_hash()
    assert not (tmp_path / "models" / name / "2").exists()  # the whole folder, not just model.npz
    store.path(name, newest[-1]).write_bytes(b"torn")  # a corrupt latest: the one before is still there
    found = store.load_latest(name, ClassifierBank.load, lambda error: None)
    assert found is not None and found[0] == newest[-2]


class TornOnAFullDisk:
    """A model whose save writes part of its file, then finds the disk full."""

    def save(self, path):
        path.write_bytes(b"PK\x03\x04 half a zip")
        raise OSError(28, "No space left on device")


def test_a_save_on_a_full_disk_leaves_no_torn_version_and_pauses_once(tmp_path, caplog):
    store = ModelStore(tmp_path / "models")
    name, bank = classifiers_model("a"), small_bank(0.0)
    store.save(name, bank)
    with pytest.raises(WriteRefused) as first:
        store.save(name, TornOnAFullDisk())
    with pytest.raises(WriteRefused) as second:
        store.save(name, TornOnAFullDisk())
    assert first.value.first and not second.value.first and "No space left" in str(first.value)
    assert store.versions(name) == [1] and not (tmp_path / "models" / name / "2").exists()
    store.pause.clock = lambda: time.monotonic() + WritePause.QUIET_S  # space back, no save refused since
    with caplog.at_level("WARNING", logger="services.skills.objects.label_store"):
        assert store.save(name, bank)[0] == 2  # numbered after the last saved one
    assert store.pause.paused is None and [r.getMessage() for r in caplog.records] == [
        "model saves: writes succeed again (2 refused: [Errno 28] No space left on device)"]


def test_fetched_versions_are_pruned_apart_and_never_push_out_the_trainers(tmp_path):
    trainer, here = ModelStore(tmp_path / "trainer"), ModelStore(tmp_path / "models")
    name, bank = classifiers_model("a"), small_bank(0.0)
    _, path = trainer.save(name, bank)
    for version in range(1, 3):
        here.save(name, bank)  # the trainer's own versions 1 and 2 on this host
    for version in range(100, 100 + KEEP_VERSIONS + 2):  # a forger's, above them
        here.fetch_verified(announcement(name, version, bank), ServingBus(path.read_bytes()), "t", ClassifierBank.load)
    assert here.own_versions(name) == [1, 2]
    assert [v for v in here.versions(name) if here.fetched(name, v)] == list(range(102, 102 + KEEP_VERSIONS))


class ServingBus:
    """A bus whose artifact queryable answers with fixed bytes (the trainer on another host, or a forger)."""

    def __init__(self, data: bytes):
        self.data = data

    def query(self, key, timeout):
        return [(key, self.data)]


def announcement(name: str, version: int, bank: ClassifierBank) -> ModelVersion:
    return ModelVersion(name=name, version=version, content_hash=bank.content_hash(), path="/elsewhere/model.npz")


def test_model_store_keeps_fetched_bytes_only_once_they_load_and_match_the_announcement(tmp_path):
    trainer, here = ModelStore(tmp_path / "trainer"), ModelStore(tmp_path / "here")
    name, bank = classifiers_model("a"), small_bank(0.0)
    _, path = trainer.save(name, bank)
    model = here.fetch_verified(announcement(name, 1, bank), ServingBus(path.read_bytes()), "t", ClassifierBank.load)
    assert model.content_hash() == bank.content_hash() and here.latest(name) == 1
    # junk bytes and a forged hash are refused and leave nothing in the store: v1 stays the latest
    for data, announced in ((b"PK\x03\x04 not a zip", announcement(name, 2, bank)),
                            (path.read_bytes(), dataclasses.replace(announcement(name, 3, bank), content_hash="0" * 64))):
        with pytest.raises(Exception):
            here.fetch_verified(announced, ServingBus(data), "t", ClassifierBank.load)
        assert here.latest(name) == 1 and list((tmp_path / "here" / name).rglob("*.npz")) == [here.path(name, 1)]


def test_model_store_refuses_names_that_are_not_one_folder(tmp_path):
    store = ModelStore(tmp_path / "models")
    for name in ("../../x.classifiers", "a/b", "..", ""):
        with pytest.raises(ValueError):
            store.path(name, 1)


# -- train_bank ---------------------------------------------------------------

def features(n=30, dim=3, seed=0) -> np.ndarray:
    """Objects 0..n/2-1 lie around +3 on axis 0, the rest around -3."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, dim))
    X[: n // 2, 0] += 3
    X[n // 2:, 0] -= 3
    return X


CONTEXTS = {"visual": (0, 2), "haptic": (2, 3)}


def test_train_bank_refits_only_changed_predicates(tmp_path):
    store = LabelStore(tmp_path / "labels.sqlite")
    store.hear("a", ["red", "mug"])
    store.add([label("red", o, o < 15) for o in (0, 1, 2, 20, 21, 22)])
    store.add([label("mug", o, o < 15) for o in (3, 4, 16, 17)])
    X = features()
    previous = train_bank(store, "a", X, CONTEXTS, None, None, seed=0)
    assert previous.models["red"].has_classifier and previous.models["mug"].has_classifier
    assert previous.dim == 3

    store.add([label("red", o, o < 15, turn=2) for o in (5, 25)])
    store.hear("a", ["tall"])  # new, not in `previous`: fitted even though not listed as changed
    bank = train_bank(store, "a", X, CONTEXTS, previous, {"red"}, seed=0)
    assert bank.models["mug"] is previous.models["mug"]
    assert bank.models["red"] is not previous.models["red"]
    assert (bank.models["red"].positives, bank.models["red"].negatives) == (4, 4)
    assert not bank.models["tall"].has_classifier and bank.models["tall"].positives == 0

    refit_all = train_bank(store, "a", X, CONTEXTS, previous, None, seed=0)
    assert refit_all.models["mug"] is not previous.models["mug"]
    assert refit_all.models["mug"].positives == previous.models["mug"].positives


def test_record_labels_keeps_the_classifiers_and_takes_the_new_labels_and_predicates(tmp_path):
    """Chapter 4's thesis protocol between refits: what the agent heard and was told grows, the
    classifiers stay those of the last refit."""
    store = LabelStore(tmp_path / "labels.sqlite")
    store.hear("a", ["red"])
    store.add([label("red", o, o < 15) for o in (0, 1, 2, 20, 21, 22)])
    previous = train_bank(store, "a", features(), CONTEXTS, None, None, seed=0)
    store.add([label("red", o, o < 15, turn=2) for o in (5, 25)])
    store.hear("a", ["tall"])
    store.add([label("tall", o, True, turn=3) for o in (3, 4)] + [label("tall", o, False, turn=3) for o in (16, 17)])
    recorded = record_labels(store, "a", previous, 3, CONTEXTS)
    red, kept = recorded.models["red"], previous.models["red"]
    assert red.weights is kept.weights and (red.kappa, red.biases is kept.biases) == (kept.kappa, True)
    assert (red.positives, red.negatives, red.labeled.tolist()) == (4, 4, [0, 1, 2, 5, 20, 21, 22, 25])
    tall = recorded.models["tall"]  # enough labels for a classifier, none until the next refit
    assert not tall.has_classifier and (tall.positives, tall.negatives, tall.labeled.tolist()) == (2, 2, [3, 4, 16, 17])
    assert train_bank(store, "a", features(), CONTEXTS, recorded, {"red", "tall"}, seed=0).models["tall"].has_classifier


def test_an_answer_seen_in_its_understanding_and_in_the_outcome_is_one_label():
    from services.skills.objects.labels import labels_from_dialog
    first = Query("label", "red", True, object_id=11, label=True)
    second = Query("example", "tall", False, none_of_these=True)
    after_first = dataclasses.replace(STATE, asked=[first], turn=1)
    at_the_end = dataclasses.replace(STATE, asked=[first, second], turn=5)
    live = labels_from_answer(after_first, first) + labels_from_answer(at_the_end, second)
    assert sorted(l.label_id for l in labels_from_dialog(at_the_end)) == sorted(l.label_id for l in live)
    assert len({l.label_id for l in live}) == 1 + len(STATE.train_objects)


def small_hierarchy_agent(seed: int = 1):
    """A chapter 6 agent on random features: a small pretrained attribute-net and learned levels."""
    from services.skills.hierarchy.attribute_net import AttributeNet, AttributeNetSettings
    from services.skills.hierarchy.hierarchical_learned import Condition
    from services.skills.hierarchy.attribute_updates import Pretrained
    from services.skills.hierarchy.hierarchy_learning import HierarchyAgent
    rng = np.random.default_rng(0)
    features = rng.normal(size=(60, 6)).astype(np.float32)
    labels = (rng.random((60, 4)) < 0.4).astype(np.int8)
    pools = {"pretrain": {"classifier-train": np.arange(0, 30)}, "val": {"classifier-test": np.arange(30, 40)}}
    net = AttributeNet(6, 4, AttributeNetSettings(hidden=8, epochs=2, batch_size=8))
    net.fit(features[:30], labels[:30])
    validation = net.calibrate(features[30:40], labels[30:40])
    agent = HierarchyAgent.reset(Pretrained(net, validation, {}, []), labels, pools, Condition("q", "q", "a3c"),
                                 seed, [20.0, -20.0, -1.0])
    return agent, features


def learn_one_batch(agent, features, number: int) -> None:
    """What a barrier does to the agent: answers taught to the net, episodes to the levels."""
    from services.skills.hierarchy.hierarchical_learned import Step
    from services.skills.hierarchy.attribute_updates import update_classifier
    rng = np.random.default_rng(number)
    answers = [(int(i), int(rng.integers(4)), bool(rng.random() < 0.5)) for i in rng.integers(40, 60, size=6)]
    changed = agent.knowledge.add(answers, rng)
    agent.f1 = update_classifier(agent.net, features, agent.knowledge, changed)["f1"]
    for level in agent.policy.learners:
        rows = rng.normal(size=(3, level.dim))
        level.batch.append(([Step(0, rows, 1), Step(1, rows, 2)], [-1.0, 20.0]))
    agent.history.record([0, 2], True)
    agent.policy.update()


def test_a_checkpointed_chapter_6_agent_continues_as_if_never_stopped(tmp_path):
    from services.skills.hierarchy.hierarchy_checkpoint import agent_arrays, load_agents, save_agent
    agent, features = small_hierarchy_agent()
    learn_one_batch(agent, features, 1)
    save_agent(tmp_path, "h", agent)
    (zipfile,) = tmp_path.iterdir()
    with np.load(zipfile, allow_pickle=False) as data:  # no pickle anywhere in it
        assert "optimiser.0.square_avg" in data.files and "net_generator" in data.files
    resumed, problems = load_agents(tmp_path)
    assert problems == [] and list(resumed) == ["h"]
    before = {name: array.copy() for name, array in agent_arrays(agent).items()}  # the net's share its tensors
    learn_one_batch(agent, features, 2)
    learn_one_batch(resumed["h"], features, 2)
    after, after_resumed = agent_arrays(agent), agent_arrays(resumed["h"])
    assert after.keys() == after_resumed.keys()
    for name in after:  # the same next batch gives the same net, optimiser, shuffles, levels and history
        np.testing.assert_array_equal(after[name], after_resumed[name], err_msg=name)
    assert not np.array_equal(before["net.psi.0.weight"], after["net.psi.0.weight"])  # the batch did change it
    assert not np.array_equal(before["level.decision.0"], after["level.decision.0"])


def test_a_torn_checkpoint_is_reported_not_loaded(tmp_path):
    from services.skills.hierarchy.hierarchy_checkpoint import checkpoint_path, load_agents
    checkpoint_path(tmp_path, "h").write_bytes(b"PK\x03\x04 torn")
    agents, problems = load_agents(tmp_path)
    assert agents == {} and len(problems) == 1 and "h.hierarchy.npz" in problems[0]
    with pytest.raises(ValueError):
        checkpoint_path(tmp_path, "../elsewhere")
