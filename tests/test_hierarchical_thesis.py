"""Chapter 6's thesis protocol (`opal experiment hierarchical --protocol thesis`): the split of
section 6.5.1 with several new attributes per policy split, calibration on policy_pretrain,
20-turn dialogs, rewards chosen on policy_val, and the Table 6.1 comparison over seeds."""
from __future__ import annotations

import json

import numpy as np
import pytest

from services.worlds.attribute_splits import POLICY_SPLITS, silent_attributes, split_attributes_bounded


@pytest.fixture(scope="module")
def tabletop_labels():
    from services.worlds.attribute_splits import attribute_matrix
    from services.worlds.tabletop import TabletopWorld
    return attribute_matrix(TabletopWorld(n_objects=3000, seed=0))


def test_the_thesis_split_gives_each_policy_split_several_new_attributes_none_silent(tabletop_labels):
    from services.simulator.experiments.hierarchical import THESIS_CHAPTER6
    from dataclasses import replace
    labels = tabletop_labels
    prevalence = labels.mean(axis=0)
    for seed in range(5):
        attributes, pools = replace(THESIS_CHAPTER6, seed=seed).split(labels, [])
        assert [len(attributes[s]) for s in ("train", "val", "test")] == [3, 3, 3]
        assert sorted(np.concatenate([attributes[s] for s in POLICY_SPLITS]).tolist()) == list(range(labels.shape[1]))
        for split in ("train", "val", "test"):
            assert (prevalence[attributes[split]] <= 0.1).all()
            candidates = pools[split]["classifier-test"]
            for attribute in attributes[split]:  # it tells some of the split's candidates from others
                assert 0 < labels[candidates, attribute].sum() < len(candidates)
            assert 150 <= len(candidates) <= 350  # train and test dialogs have comparable candidate sets
        assert len(pools["pretrain"]["classifier-train"]) > 500
        policy_attributes = np.concatenate([attributes[s] for s in ("train", "val", "test")])
        pretrain_images = np.concatenate(list(pools["pretrain"].values()))
        assert not labels[np.ix_(pretrain_images, policy_attributes)].any()  # every policy attribute is new


def test_the_current_split_has_one_attribute_per_policy_split_and_it_is_silent(tabletop_labels):
    from services.worlds.attribute_splits import policy_split
    attributes, pools = policy_split(tabletop_labels, 0, (0.03, 0.03, 0.03), [])
    assert [len(attributes[s]) for s in ("train", "val", "test")] == [1, 1, 1]
    assert len(silent_attributes(tabletop_labels, attributes, pools)) == 3  # why the thesis protocol draws otherwise


def test_silent_attributes_are_those_holding_for_all_or_none_of_a_splits_candidates():
    labels = np.array([[1, 0, 1], [1, 0, 0], [1, 1, 1], [0, 1, 0]])
    pools = {split: {"classifier-train": np.array([], dtype=int), "classifier-test": np.array([0, 1, 2])}
             for split in POLICY_SPLITS}
    attributes = {"train": np.array([0]), "val": np.array([1]), "test": np.array([2]), "pretrain": np.array([])}
    assert silent_attributes(labels, attributes, pools) == [("train", 0)]  # all three candidates have it
    pools["val"]["classifier-test"] = np.array([0, 1])
    assert silent_attributes(labels, attributes, pools) == [("train", 0), ("val", 1)]  # none has it


def test_the_bounded_split_draws_again_until_no_new_attribute_is_silent():
    # attribute 0 holds for every image with attribute 1: drawn with it into the test split, it is silent there
    rng = np.random.default_rng(0)
    labels = (rng.random((400, 12)) < 0.08).astype(int)
    labels[:, 0] = labels[:, 1] | labels[:, 0]
    for seed in range(10):
        attributes, pools = split_attributes_bounded(labels, 2, 0.2, np.random.default_rng(seed))
        assert not silent_attributes(labels, attributes, pools)
    with pytest.raises(ValueError, match="at most 1%"):
        split_attributes_bounded(labels, 2, 0.01, np.random.default_rng(0))


def parse(*argv):
    from services.cli import build_parser
    return build_parser().parse_args(["experiment", "hierarchical", *argv])


def test_the_protocols_pin_their_settings():
    from services.simulator.experiments.hierarchical import THESIS_CONDITIONS, protocol_config, row_name
    thesis = protocol_config(parse(), human=False)  # the thesis protocol is the default
    assert (thesis.attributes_per_split, thesis.max_prevalence, thesis.calibration) == (3, 0.1, "pretrain")
    assert (thesis.batch_size, thesis.init_batches, thesis.train_batches, thesis.test_batches) == (100, 4, 4, 5)
    assert thesis.dialog.max_turns + 1 == 20 and thesis.static.length + 1 == 20  # 20 turns with the guess
    assert thesis.dialog.active_images == 1000 and len(thesis.reward_grid) == 3
    assert [row_name(c) for c in THESIS_CONDITIONS] == ["Q/A3C/A3C", "Q/Q/Q", "static", "Static/none/Static"]
    current = protocol_config(parse("--protocol", "current"), human=False)  # today's settings
    assert (current.split_fractions, current.attributes_per_split, current.calibration) == ((0.03,) * 3, None, "val")
    assert (current.dialog.max_turns, current.static.length, current.reward_grid) == (20, 10, ())
    assert (current.dialog.correct, current.dialog.wrong, current.dialog.query) == (20.0, -20.0, -1.0)
    assert (current.batch_size, current.init_batches, current.test_batches, current.dialog.active_images) == \
        (100, 4, 5, 1000)
    overridden = protocol_config(parse("--batches", "1", "2", "3", "--active-images", "50", "--rewards",
                                       "10,-10,-1"), human=False)
    assert (overridden.init_batches, overridden.train_batches, overridden.test_batches) == (1, 2, 3)
    assert overridden.dialog.active_images == 50 and overridden.reward_grid == ((10.0, -10.0, -1.0),)
    assert overridden.calibration == "pretrain"  # the rest stays the thesis'


@pytest.fixture(scope="module")
def thesis_world(tmp_path_factory):
    from dataclasses import replace
    from services.skills.hierarchy.attribute_net import AttributeNetSettings
    from services.runtime.settings import Settings
    from services.simulator.experiments.hierarchical import THESIS_CHAPTER6
    from services.skills.hierarchy.attribute_updates import pretrain
    from services.worlds.attribute_splits import attribute_matrix
    from services.worlds.context import world_and_features
    world, features = world_and_features(Settings(n_objects=1200, extractor="handcrafted",
                                                  cache_dir=tmp_path_factory.mktemp("cache")))
    labels = attribute_matrix(world)
    config = replace(THESIS_CHAPTER6, batch_size=6, init_batches=1, train_batches=1, test_batches=2,
                     classifier=AttributeNetSettings(hidden=64, epochs=15, learning_rate=3e-3),
                     dialog=replace(THESIS_CHAPTER6.dialog, active_images=60))
    attributes, pools = config.split(labels, [])
    pretrained = pretrain(features, labels, pools, config.classifier, calibration=config.calibration)
    return world, features, labels, attributes, pools, pretrained, config


def test_thresholds_and_f1_come_from_policy_pretrains_classifier_test_images(thesis_world):
    from services.skills.hierarchy.attribute_net import attribute_metrics
    from services.skills.hierarchy.attribute_updates import AttributeKnowledge
    world, features, labels, attributes, pools, pretrained, config = thesis_world
    calibration = pools["pretrain"]["classifier-test"]
    assert pretrained.calibration == "pretrain"
    again = attribute_metrics(pretrained.net.predict(features[calibration]), labels[calibration])
    assert np.array_equal(again["f1"], pretrained.validation["f1"])
    new = np.concatenate([attributes[s] for s in ("train", "val", "test")])
    assert (pretrained.validation["f1"][new] == 0).all()  # no positive of a new attribute to calibrate on
    knowledge = AttributeKnowledge.from_pretraining(labels, pools, validation_fraction=1.0, calibration="pretrain")
    assert knowledge.validation == set(calibration.tolist())
    assert not knowledge.known[pools["val"]["classifier-test"]].any()  # policy_val's images are dialogs', not labels
    answered = int(pools["train"]["classifier-train"][0])
    knowledge.add([(answered, int(attributes["train"][0]), True)], np.random.default_rng(0))
    assert answered in knowledge.validation  # expanded with a fraction (here all) of the answered images (l.1054)


def test_the_static_policy_asks_until_the_twentieth_turn_and_guesses(thesis_world):
    from services.skills.hierarchy.hierarchical_learned import HierarchicalPolicy
    from services.simulator.experiments.hierarchical import environment, run_dialog
    world, features, labels, attributes, pools, pretrained, config = thesis_world
    env = environment(world, features, labels, pools, pretrained, config, "test")
    for i in range(8):
        dialog = run_dialog(env, HierarchicalPolicy(config.static), f"t/{i}")
        assert dialog.turns == 20 and dialog.clarifications + dialog.label_queries + dialog.example_queries == 19


def test_the_rewards_are_chosen_on_policy_val_and_the_choice_is_tested_on_policy_test(thesis_world):
    from dataclasses import replace
    from services.skills.hierarchy.hierarchical_learned import Condition
    from services.simulator.experiments.hierarchical import reward_label, run_condition_choosing_rewards
    world, features, labels, attributes, pools, pretrained, config = thesis_world
    grid = ((20.0, -20.0, -1.0), (30.0, -5.0, -0.1))
    results, choice = run_condition_choosing_rewards(world, features, labels, pools, pretrained,
                                                     replace(config, reward_grid=grid), Condition("q", "q", "q"))
    tried = choice["validation_success"]
    assert set(tried) == {reward_label(r) for r in grid}
    assert reward_label(choice["rewards"]) == max(tried, key=tried.get)
    validation = [d for batch in results["validation"] for d in batch]
    assert np.mean([d.success for d in validation]) == tried[reward_label(choice["rewards"])]
    assert {d.target for d in validation} <= set(pools["val"]["classifier-test"].tolist())
    testing = [d for batch in results["testing"] for d in batch]
    assert len(results["testing"]) == config.test_batches
    assert {d.target for d in testing} <= set(pools["test"]["classifier-test"].tolist())
    correct, wrong, query = choice["rewards"]
    for d in testing:  # tested with the chosen rewards
        assert d.reward == pytest.approx((correct if d.success else wrong) + query * (d.turns - 1))
    _, none = run_condition_choosing_rewards(world, features, labels, pools, pretrained,
                                             replace(config, reward_grid=grid), Condition())
    assert none is None  # the static policy has nothing to choose


def test_the_thesis_protocol_compares_table_6_1s_cells_over_seeds_and_reports(tmp_path):
    from services.cli import main
    out, report = tmp_path / "results.json", tmp_path / "report"
    assert main(["experiment", "hierarchical", "--quick", "--n-objects", "800", "--extractor", "handcrafted",
                 "--cache-dir", str(tmp_path / "cache"), "--batches", "1", "1", "1", "--batch-size", "3",
                 "--seeds", "2", "--rewards", "20,-20,-0.5", "--json", str(out),
                 "--report", str(report)]) == 0
    result = json.loads(out.read_text())
    assert result["protocol"] == "thesis" and result["seeds"] == [0, 1]
    cells = {(c["row"], c["metric"]): c for c in result["comparison"]}
    assert {row for row, _ in cells} == {"Q/A3C/A3C", "Q/Q/Q", "static", "Static/none/Static"}
    assert (cells[("Q/A3C/A3C", "success")]["thesis"], cells[("Q/A3C/A3C", "dialog length")]["thesis"]) == (0.33, 9.4)
    assert (cells[("Q/Q/Q", "success")]["thesis"], cells[("static", "success")]["thesis"]) == (0.12, 0.17)
    assert cells[("static", "dialog length")]["ours"]["values"] == [20.0, 20.0]
    assert all(c["table"] == "6.1" and c["ours"]["n"] == 2 for c in cells.values())
    finals = [r for r in result["rows"] if (r["decision"], r["clarification"], r["al"]) == ("q", "q", "q")]
    assert cells[("Q/Q/Q", "success")]["ours"]["values"] == [r["success_rate"] for r in finals]
    assert len(result["tests"]) == 3 and all("Welch p" in t for t in result["tests"])
    learned = [r for r in result["runs"] if r["decision"] == "q"]
    assert len(learned) == 4 and all(r["reward_choice"]["rewards"] == [20, -20, -0.5] for r in learned)
    assert result["splits"]["0"]["test"]["candidates"] == min(100, result["splits"]["0"]["test"]["classifier_test"])
    assert result["attribute_net"]["0"]["calibration"] == "pretrain"
    assert (report / "table.md").read_text().count("| 6.1 |") == 8
    for name in ("success.png", "dialog_length.png"):
        assert (report / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_thesis_protocol_runs_in_process_only():
    from services.cli import main
    with pytest.raises(SystemExit, match="runs in-process"):
        main(["experiment", "hierarchical", "--bus", "--quick"])


def test_a_counterfactual_guess_teaches_q_learnings_decision_what_guessing_would_have_earned(thesis_world):
    from dataclasses import replace
    from services.skills.hierarchy.hierarchical_learned import Condition, LevelLearner, Step
    from services.simulator.experiments.hierarchical import environment, run_dialog
    rows = np.eye(3)
    values = {}
    for guess_reward in (None, -20.0):
        level = LevelLearner("q", 3, seed=0)
        level.dialog = [Step(0, rows, 1, guess_reward)]  # asked, then the forced guess failed
        level.end_dialog([-1.0, -20.0])
        before = level.learner.values(rows)
        level.update()
        values[guess_reward] = level.learner.values(rows) - before
    assert values[-20.0][0] < values[None][0] - 0.01  # the guess row learned towards -20 (scaled) as well
    world, features, labels, attributes, pools, pretrained, config = thesis_world
    config = replace(config, dialog=replace(config.dialog, counterfactual_guess=True))
    env = environment(world, features, labels, pools, pretrained, config, "train")
    policy = Condition("q", "static", "static").policy(config.static, 0)
    policy.imitate = True  # the static decisions: it asks until the forced guess
    dialog = run_dialog(env, policy, "t/0")
    (steps, _), = policy.decision.batch
    assert len(steps) == dialog.turns - 1 and all(s.chosen != 0 for s in steps)
    assert all(s.guess_reward in (config.dialog.correct, config.dialog.wrong) for s in steps)
