"""Chapter 7's experiment (services/simulator/experiments/human_study.py): its protocols, candidates
and the Table 7.1 comparison."""
from __future__ import annotations

import numpy as np
import pytest

from services.skills.hierarchy.hierarchical_learned import Condition
from services.simulator.experiments.human_study import PROTOCOLS, RUNS, compare, experiment_config


def test_the_thesis_protocol_pins_chapter_7s_settings_and_current_keeps_todays():
    thesis = experiment_config(PROTOCOLS["thesis"])
    assert (thesis.init_batches, thesis.train_batches, thesis.test_batches, thesis.batch_size) == (10, 10, 5, 100)
    assert PROTOCOLS["thesis"].learned == Condition("q", "a3c", "a3c")  # l.1294
    assert thesis.dialog.random_candidates and thesis.dialog.active_images == 100 and thesis.dialog.one_attribute
    assert (thesis.dialog.correct, thesis.dialog.wrong, thesis.dialog.query) == (25.0, -25.0, -1.0)
    # Table 7.1's 20.0 turns, the guess counted: the 20th turn is the guess, for the static policy always
    assert thesis.dialog.max_turns + 1 == 20 and thesis.static.length + 1 == 20
    current = experiment_config(PROTOCOLS["current"])
    assert (current.init_batches, current.train_batches, current.test_batches) == (4, 4, 5)
    assert PROTOCOLS["current"].learned == Condition("q", "q", "q") and not current.dialog.random_candidates
    assert (current.dialog.max_turns, current.static.length, current.dialog.active_images) == (20, 10, 100)
    overridden = experiment_config(PROTOCOLS["thesis"], batches=(1, 2, 3), batch_size=7)
    assert (overridden.init_batches, overridden.train_batches, overridden.test_batches, overridden.batch_size) == \
        (1, 2, 3, 7)


@pytest.fixture(scope="module")
def small_world(tmp_path_factory):
    from services.skills.hierarchy.attribute_net import AttributeNetSettings
    from services.runtime.settings import Settings
    from services.skills.hierarchy.attribute_updates import pretrain
    from services.worlds.attribute_splits import attribute_matrix, policy_pools
    from services.worlds.context import world_and_features
    world, features = world_and_features(Settings(n_objects=800, extractor="handcrafted",
                                                  cache_dir=tmp_path_factory.mktemp("cache")))
    labels = attribute_matrix(world)
    pools = policy_pools(labels, 0, (0.03, 0.03, 0.03), [])
    return world, features, labels, pools, pretrain(features, labels, pools, AttributeNetSettings(hidden=32, epochs=5))


def environment(small_world, protocol: str):
    import copy
    from services.simulator.experiments.hierarchical import Environment
    from services.skills.hierarchy.attribute_updates import AttributeKnowledge
    world, features, labels, pools, pretrained = small_world
    return Environment(world, features, labels, pools["test"], copy.deepcopy(pretrained.net),
                       pretrained.validation["f1"], AttributeKnowledge.from_pretraining(labels, pools),
                       experiment_config(PROTOCOLS[protocol]).dialog)


def test_under_the_thesis_protocol_the_target_is_always_a_candidate_and_the_candidates_are_random(small_world):
    from services.skills.hierarchy.attribute_belief import active_sets
    from services.skills.hierarchy.hierarchical_learned import HierarchicalPolicy
    from services.simulator.experiments.hierarchical import run_dialog
    world, features, labels, pools, pretrained = small_world
    config = experiment_config(PROTOCOLS["thesis"])
    env = environment(small_world, "thesis")
    dialogs = [run_dialog(env, HierarchicalPolicy(config.static), f"h/{i}") for i in range(12)]
    assert all(d.target_retrieved for d in dialogs) and all(len(d.described) == 1 for d in dialogs)
    assert {d.turns for d in dialogs} == {20}  # the static policy asks 19 questions, then guesses
    current = environment(small_world, "current")
    assert not all(run_dialog(current, HierarchicalPolicy(config.static), f"h/{i}").target_retrieved
                   for i in range(40))  # retrieval's top 100 misses some targets
    # random, not retrieval's: K = 50 candidates for an attribute the net decides for >= 50 of the pool's images
    pool = pools["test"]
    decided = pretrained.net.predict(features[pool["classifier-test"]])
    counts = decided.sum(axis=0)
    attribute = int(np.argmin(np.where(counts >= 50, counts, len(decided) + 1)))
    ranked, _ = active_sets(pretrained.net, features, pool, [attribute], 50, "r/0")
    shares = [pretrained.net.predict(features[active_sets(pretrained.net, features, pool, [attribute], 50, f"r/{i}",
                                                          target=int(ranked[-1]))[0]])[:, attribute].mean()
              for i in range(10)]
    assert pretrained.net.predict(features[ranked])[:, attribute].mean() == 1.0  # retrieval: all decided positive
    assert counts[attribute] / len(decided) < 0.9  # random: about the pool's share
    assert np.mean(shares) == pytest.approx(counts[attribute] / len(decided), abs=0.1)

def seed_result(seed: int, static: float, learned: float) -> dict:
    def run(success: float, length: float) -> dict:
        final = {"success": success, "dialog length": length}
        return {"phases": {"initialisation": [{"success": 0.1, "return": -30.0}],
                           "training": [{"success": 0.2, "return": -25.0}],
                           "testing": [{"success": 0.0, "dialog length": 20.0}, final]},
                "final_successes": [1] * int(10 * success) + [0] * (10 - int(10 * success)),
                "final_lengths": [length] * 10}
    return {"seed": seed, "runs": {"static": run(static, 20.0), "learned": run(learned, 15.0 + seed),
                                   "static, noise": run(static, 20.0), "learned, noise": run(learned, 18.0)}}


def test_table_7_1_compares_the_final_test_batch_over_seeds_with_welch_learned_vs_static():
    from services.simulator.experiments.human_study import curves
    results = [seed_result(s, static, learned) for s, (static, learned) in enumerate([(0.2, 0.6), (0.3, 0.7),
                                                                                      (0.2, 0.5)])]
    comparison, tests, lines = compare(results)
    cells = {(c.row, c.metric): c for c in comparison}
    assert set(cells) == {(run, metric) for run in RUNS for metric in ("success", "dialog length")}
    assert all(c.table == "7.1" for c in comparison)
    assert (cells["static", "success"].thesis, cells["learned", "success"].thesis) == (0.23, 0.65)
    assert cells["learned", "dialog length"].thesis == 20.0 and cells["learned, noise", "success"].thesis is None
    assert cells["learned", "success"].ours["mean"] == pytest.approx(0.6) and cells["learned", "success"].ours["n"] == 3
    low, high = cells["learned", "dialog length"].ours["ci95"]
    assert low < 16.0 < high and high - low > 1.0  # lengths 15, 16, 17 over the seeds
    assert tests["no noise"]["success"]["seeds"] < 0.05 and tests["no noise"]["success"]["dialogs"] < 0.05
    assert tests["no noise"]["dialog length"]["dialogs"] < 1e-6 and len(lines) == 4
    plots = curves(results)
    assert plots["success"]["learned"] == [[0.0, 0.6], [0.0, 0.7], [0.0, 0.5]]
    assert plots["learning: success per initialisation and training batch"]["learned"][0] == [0.1, 0.2]


def test_the_human_study_command_writes_the_comparison_and_the_report(tmp_path):
    import json
    from services.cli import main
    out, report = tmp_path / "human.json", tmp_path / "report"
    common = ["experiment", "hierarchical", "--setup", "human-study", "--quick", "--n-objects", "800",
              "--extractor", "handcrafted", "--cache-dir", str(tmp_path / "cache")]
    assert main([*common, "--batches", "1", "1", "2", "--batch-size", "4", "--seeds", "1", "--sensitive", "red",
                 "--json", str(out), "--report", str(report)]) == 0
    result = json.loads(out.read_text())
    assert result["protocol"] == "thesis" and result["sensitive"] == ["red"]
    assert result["settings"]["batches"] == [1, 1, 2] and result["settings"]["learned"] == \
        {"decision": "q", "clarification": "a3c", "al": "a3c"}
    assert [(c["row"], c["metric"]) for c in result["comparison"]][:2] == [("static", "success"),
                                                                            ("static", "dialog length")]
    runs = result["per_seed"][0]["runs"]
    assert all(b["target among candidates"] == 1.0 for run in runs.values() for b in run["phases"]["testing"])
    assert [len(runs["learned"]["phases"][p]) for p in ("initialisation", "training", "testing")] == [1, 1, 2]
    assert list(runs["static"]["phases"]) == ["testing"] and runs["static"]["phases"]["testing"][-1]["dialog length"] == 20
    assert all(-44 <= b["return"] <= 25 for run in runs.values() for b in run["phases"]["testing"])  # +25/-25/-1
    assert (report / "table.md").read_text().count("| 7.1 |") == 8
    assert (report / "success.png").read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(SystemExit, match="in-process only"):
        main([*common, "--bus"])
