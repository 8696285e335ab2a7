"""Chapter 6's data split (section 6.5.1)."""
from __future__ import annotations

import numpy as np
import pytest

from services.worlds.attribute_splits import POLICY_SPLITS, split_attributes


def test_images_go_to_the_first_split_whose_attribute_they_have_and_pools_are_60_40():
    rng = np.random.default_rng(0)
    labels = (rng.random((500, 20)) < 0.08).astype(int)
    attributes, pools = split_attributes(labels, {"test": 0.2, "val": 0.2, "train": 0.3}, np.random.default_rng(1))
    assert sorted(np.concatenate([attributes[s] for s in POLICY_SPLITS]).tolist()) == list(range(20))
    assert [len(attributes[s]) for s in ("test", "val", "train")] == [4, 4, 6]
    images = {s: np.concatenate(list(pools[s].values())) for s in POLICY_SPLITS}
    assert sorted(np.concatenate(list(images.values())).tolist()) == list(range(500))  # each image once
    for image in range(500):
        has = {s for s in ("test", "val", "train") if labels[image, attributes[s]].any()}
        expected = next((s for s in ("test", "val", "train") if s in has), "pretrain")
        assert image in images[expected]
    assert not labels[np.ix_(images["pretrain"], attributes["test"])].any()  # test attributes stay unseen
    for split in POLICY_SPLITS:
        total = len(images[split])
        assert len(pools[split]["classifier-train"]) == int(0.6 * total)


def test_pretraining_on_the_tabletop_world_learns_its_visual_attributes(tmp_path):
    from services.skills.hierarchy.attribute_net import AttributeNetSettings
    from services.runtime.settings import Settings
    from services.skills.hierarchy.attribute_updates import pretrain
    from services.worlds.attribute_splits import attribute_matrix
    from services.worlds.context import world_and_features
    world, features = world_and_features(Settings(n_objects=1200, extractor="handcrafted", cache_dir=tmp_path))
    labels = attribute_matrix(world)
    assert labels.shape == (1200, len(world.attributes)) and (labels.sum(axis=1) == 8).all()  # 8 families
    # every object has 8 attributes: one attribute per policy split leaves images for pretraining
    _, pools = split_attributes(labels, {"test": 0.03, "val": 0.03, "train": 0.03}, np.random.default_rng(0))
    assert len(pools["pretrain"]["classifier-train"]) > 150
    result = pretrain(features, labels, pools, AttributeNetSettings(hidden=64, epochs=25, learning_rate=3e-3))
    assert result.losses[-1] < result.losses[0]
    f1 = dict(zip(world.attributes, result.test["f1"]))
    # colours are visible in handcrafted features; the mean is over every attribute, seen or not
    assert np.mean([f1[c] for c in world.families["colour"]]) > 0.5
    assert 0.0 < result.test["mean_f1"] <= 1.0 and result.validation["mean_f1"] > 0.2


@pytest.fixture(scope="module")
def pretrained_world(tmp_path_factory):
    from services.skills.hierarchy.attribute_net import AttributeNetSettings
    from services.runtime.settings import Settings
    from services.skills.hierarchy.attribute_updates import pretrain
    from services.worlds.attribute_splits import attribute_matrix
    from services.worlds.context import world_and_features
    world, features = world_and_features(Settings(n_objects=1200, extractor="handcrafted",
                                                  cache_dir=tmp_path_factory.mktemp("cache")))
    labels = attribute_matrix(world)
    _, pools = split_attributes(labels, {"test": 0.03, "val": 0.03, "train": 0.03}, np.random.default_rng(0))
    result = pretrain(features, labels, pools, AttributeNetSettings(hidden=64, epochs=25, learning_rate=3e-3))
    return world, features, labels, pools, result


def make_environment(pretrained_world, split: str, active_images: int = 50, **settings):
    import copy
    from services.simulator.experiments.hierarchical import DialogSettings, Environment
    from services.skills.hierarchy.attribute_updates import AttributeKnowledge
    world, features, labels, pools, result = pretrained_world
    return Environment(world, features, labels, pools[split], copy.deepcopy(result.net), result.validation["f1"],
                       AttributeKnowledge.from_pretraining(labels, pools),
                       DialogSettings(active_images=active_images, **settings))


def test_static_dialogs_follow_the_rules_and_clarifications_help(pretrained_world):
    from services.skills.hierarchy.hierarchical_static import StaticHierarchySettings
    from services.skills.hierarchy.hierarchical_learned import HierarchicalPolicy
    from services.simulator.experiments.hierarchical import run_dialog
    labels = pretrained_world[2]
    env = make_environment(pretrained_world, "test")
    success = {}
    for clarifications in (0, 5):
        policy = HierarchicalPolicy(StaticHierarchySettings(max_clarifications=clarifications, length=10))
        dialogs = [run_dialog(env, policy, f"t/{i}") for i in range(100)]
        for d in dialogs:
            assert d.turns == 11 and d.clarifications <= clarifications  # asks until the length, then guesses
            assert d.clarifications + d.label_queries + d.example_queries == d.turns - 1
            assert d.reward == pytest.approx((20.0 if d.success else -20.0) - (d.turns - 1))
            assert not d.success or d.target_retrieved
            assert all(labels[image, attribute] == value for image, attribute, value in d.labels)  # truthful user
        success[clarifications] = np.mean([d.success for d in dialogs])
    assert success[5] > success[0] + 0.05


def test_answers_update_the_classifier_and_some_extend_the_validation_set(pretrained_world):
    import copy
    from services.skills.hierarchy.attribute_updates import AttributeKnowledge, update_classifier
    world, features, labels, pools, result = pretrained_world
    net = copy.deepcopy(result.net)
    knowledge = AttributeKnowledge.from_pretraining(labels, pools, validation_fraction=0.5)
    before_validation = len(knowledge.validation)
    images = pools["train"]["classifier-train"][:60]
    attribute = int(np.argmax(labels[images].sum(axis=0)))
    answers = [(int(i), attribute, bool(labels[i, attribute])) for i in images]
    changed = knowledge.add(answers, np.random.default_rng(0))
    assert 0 < len(changed) < 60 and len(knowledge.validation) > before_validation  # about half each way
    assert knowledge.known[images, attribute].all() and not knowledge.known[images].sum(axis=1).max() > 1
    before = np.abs(net.predict_proba(features[changed])[:, attribute] - labels[changed, attribute]).mean()
    for _ in range(5):
        metrics = update_classifier(net, features, knowledge, changed)
    after = np.abs(net.predict_proba(features[changed])[:, attribute] - labels[changed, attribute]).mean()
    assert after < before and len(metrics["f1"]) == labels.shape[1]


REQUIRED_ROW = {"decision", "clarification", "al", "success_rate", "avg_dialog_length", "dialogs"}


def test_the_hierarchical_command_runs_the_static_testing_phase_and_plots(tmp_path):
    import json
    from services.cli import main
    out, plots = tmp_path / "results.json", tmp_path / "plots"
    common = ["experiment", "hierarchical", "--protocol", "current", "--seeds", "1", "--quick", "--n-objects", "800",
              "--extractor", "handcrafted", "--cache-dir", str(tmp_path / "cache"), "--json", str(out)]
    assert main([*common, "--batches", "1", "1", "2", "--plots", str(plots)]) == 0
    result = json.loads(out.read_text())
    rows = result["rows"]
    assert [(r["decision"], r["clarification"], r["al"]) for r in rows] == \
        [("static", "static", "static"), ("static", "none", "static")]
    assert all(REQUIRED_ROW <= set(r) and r["dialogs"] == 20 for r in rows)  # --quick: batches of 20
    assert [(b["clarification"], b["batch"]) for b in result["batches"]] == \
        [("static", 1), ("static", 2), ("none", 1), ("none", 2)]
    assert rows[1]["clarifications"] == 0 and rows[0]["clarifications"] > 0
    assert rows[0]["success_rate"] == result["batches"][1]["success_rate"]  # the final test batch
    assert sum(r["not_worse_than_best"] for r in rows) >= 1
    for name in ("hierarchical_success.png", "hierarchical_acts.png"):
        assert (plots / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main([*common, "--batches", "1", "1", "1", "--decision", "a3c", "--clarification", "q"]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [(r["decision"], r["clarification"], r["al"]) for r in rows] == \
        [("a3c", "q", "static"), ("a3c", "none", "static"), ("static", "static", "static"),
         ("static", "none", "static")]


def test_the_grid_runs_all_27_combinations_in_parallel_processes(tmp_path):
    import json
    from services.cli import main
    out = tmp_path / "grid.json"
    assert main(["experiment", "hierarchical", "--protocol", "current", "--seeds", "1", "--quick", "--n-objects",
                 "800", "--extractor", "handcrafted", "--cache-dir", str(tmp_path / "cache"), "--batches", "1", "1",
                 "1", "--batch-size", "4", "--grid", "--jobs", "2", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert len({(r["decision"], r["clarification"], r["al"]) for r in rows}) == 27
    assert all(r["dialogs"] == 4 for r in rows)
    best = max(r["success_rate"] for r in rows)
    assert all(r["not_worse_than_best"] for r in rows if r["success_rate"] == best)


def learned_policy(kind: str):
    from services.skills.hierarchy.hierarchical_static import StaticHierarchySettings
    from services.skills.hierarchy.hierarchical_learned import Condition
    return Condition(kind, kind, kind).policy(StaticHierarchySettings(), seed=0)


@pytest.mark.parametrize("kind", ["q", "a3c"])
def test_the_learned_policies_imitate_then_learn_then_are_frozen(pretrained_world, kind):
    from services.skills.hierarchy.hierarchical_learned import HierarchicalPolicy
    from services.simulator.experiments.hierarchical import HierarchicalExperiment, run_dialog, run_phase
    env = make_environment(pretrained_world, "train")
    policy = learned_policy(kind)
    policy.imitate = True
    imitated = run_dialog(env, policy, "t/3")
    static = run_dialog(env, HierarchicalPolicy(policy.static, imitate=True), "t/3")
    assert (imitated.target, imitated.turns, imitated.clarifications, imitated.label_queries, imitated.success) == \
        (static.target, static.turns, static.clarifications, static.label_queries, static.success)  # static acted
    steps = {name: sum(len(episode) for episode, _ in level.batch) for name, level in
             (("C", policy.clarification), ("AL", policy.active), ("D", policy.decision))}
    forced = imitated.turns == env.settings.max_turns + 1
    assert steps == {"C": imitated.clarifications, "AL": imitated.label_queries + imitated.example_queries,
                     "D": imitated.turns - forced}  # each level learns from the turns its choice was carried out
    policy.imitate = False
    before = [level.parameters() for level in policy.learners]
    batches = run_phase(env, policy, HierarchicalExperiment(batch_size=8), 2, "training")
    assert len(batches) == 2 and all(len(b) == 8 for b in batches)
    for level, parameters in zip(policy.learners, before):
        assert any(not np.allclose(a, b) for a, b in zip(parameters, level.parameters()))
    policy.freeze()
    frozen = [level.parameters() for level in policy.learners]
    tested = run_phase(make_environment(pretrained_world, "test"), policy, HierarchicalExperiment(batch_size=8), 1,
                       "testing")
    static = run_phase(make_environment(pretrained_world, "test"), HierarchicalPolicy(policy.static),
                       HierarchicalExperiment(batch_size=8), 1, "testing")
    assert [d.target for d in tested[0]] == [d.target for d in static[0]]  # each condition meets the same users
    for level, parameters in zip(policy.learners, frozen):
        assert all(np.allclose(a, b) for a, b in zip(parameters, level.parameters()))


def test_oracle_clarifications_raise_success_over_the_static_ones(pretrained_world):
    from services.skills.hierarchy.hierarchical_static import StaticHierarchySettings
    from services.skills.hierarchy.hierarchical_learned import HierarchicalPolicy
    from services.simulator.experiments.hierarchical import run_dialog
    env = make_environment(pretrained_world, "test")
    success = {}
    for oracle in (False, True):
        policy = HierarchicalPolicy(StaticHierarchySettings(), imitate=oracle)
        success[oracle] = np.mean([run_dialog(env, policy, f"t/{i}").success for i in range(60)])
    assert success[True] > success[False]


def test_noisy_answers_reach_the_labels_and_chapter_7_describes_one_attribute(pretrained_world):
    from services.skills.hierarchy.hierarchical_static import StaticHierarchySettings
    from services.skills.hierarchy.hierarchical_learned import HierarchicalPolicy
    from services.simulator.experiments.hierarchical import run_dialog
    from services.simulator.noisy_answers import AnswerNoise
    labels = pretrained_world[2]
    env = make_environment(pretrained_world, "test", one_attribute=True)
    env.noise = AnswerNoise(flip_rate=1.0)
    policy = HierarchicalPolicy(StaticHierarchySettings(label_probability=1.0))  # label queries only
    dialogs = [run_dialog(env, policy, f"t/{i}") for i in range(10)]
    assert all(len(d.described) == 1 for d in dialogs)
    answers = [answer for d in dialogs for answer in d.labels]
    assert answers and all(labels[image, attribute] != value for image, attribute, value in answers)


def test_welch_marks_the_conditions_not_significantly_worse_than_the_best():
    from services.skills.hierarchy.hierarchical_learned import Condition
    from services.simulator.experiments.hierarchical import HierarchicalDialog, not_worse_than_best

    def batch(successes):
        return [HierarchicalDialog(bool(s), 3, 0.0, True, 0, 0, 0, [], [], 0) for s in successes]
    best, close, worse = Condition("q"), Condition("a3c"), Condition()
    p = not_worse_than_best({best: batch([1] * 60 + [0] * 40), close: batch([1] * 55 + [0] * 45),
                             worse: batch([1] * 20 + [0] * 80)})
    assert p[best] == 1.0 and p[close] > 0.05 and p[worse] < 1e-6
