"""Chapter 5's in-process experiment: the split, the MDP's episodes and the phases."""
from __future__ import annotations

import numpy as np
import pytest

from services.skills.objects.oal import StaticPolicy
from services.skills.objects.reinforce import FEATURE_NAMES
from services.runtime.settings import Settings
from services.search.neighbours import ObjectIndex
from services.simulator.experiments.oal_policy import (Knowledge, LearnedPolicy, PolicyExperiment, conditions_for,
                                                       credited, run_batch_asynchronously, run_dialog,
                                                       run_experiment, split_by_predicates)
from services.simulator.users import SimulatedUser
from services.worlds.context import feature_contexts, world_and_features


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    settings = Settings(n_objects=300, extractor="handcrafted", cache_dir=tmp_path_factory.mktemp("cache"))
    world, features = world_and_features(settings)
    return world, features, feature_contexts(settings)


def test_split_by_predicates_gives_disjoint_pools_on_both_sides(world):
    world, _, _ = world
    split = split_by_predicates(world, PolicyExperiment())
    pools = [set(p.tolist()) for side in split.values() for p in side.values()]
    assert all(pools) and sum(map(len, pools)) == world.n_objects == len(set().union(*pools))
    train_side = split["policy-train"]
    assert len(train_side["classifier-train"]) == int(0.6 * (len(train_side["classifier-train"]) +
                                                             len(train_side["classifier-test"])))


def test_a_static_dialog_asks_its_questions_then_guesses(world):
    world, features, contexts = world
    config = PolicyExperiment(max_turns=20)
    knowledge = Knowledge(features, contexts, ObjectIndex(features))
    knowledge.retrain(0)
    pools = split_by_predicates(world, config)["policy-train"]
    result = run_dialog(world, SimulatedUser(world), knowledge, StaticPolicy(3), pools, config,
                        np.random.default_rng(0))
    success, turns, episode, labels = result.success, result.turns, result.episode, result.labels
    assert turns == 4 and [s.reward for s in episode.steps[:3]] == [-1.0] * 3
    assert episode.steps[-1].chosen == 0 and episode.steps[-1].reward == (200.0 if success else -100.0)
    assert labels and all(isinstance(value, bool) for _, _, value in labels)
    assert all(step.action_features.shape[1] == len(FEATURE_NAMES) for step in episode.steps)


def test_the_last_turn_forces_a_guess(world):
    world, features, contexts = world
    config = PolicyExperiment(max_turns=2)
    knowledge = Knowledge(features, contexts, ObjectIndex(features))
    knowledge.retrain(0)
    never_guesses = StaticPolicy(queries=100)
    result = run_dialog(world, SimulatedUser(world), knowledge, never_guesses,
                        split_by_predicates(world, config)["policy-train"], config, np.random.default_rng(1))
    turns, episode = result.turns, result.episode
    assert turns == 3 and [s.chosen == 0 for s in episode.steps] == [False, False, True]


def test_ablation_masks_the_feature_group():
    policy = LearnedPolicy("guess")
    features = np.ones((3, len(FEATURE_NAMES)))
    masked = policy.masked(features)
    assert masked[:, FEATURE_NAMES.index("top_score")].sum() == 0 and masked[:, FEATURE_NAMES.index("C")].all()
    assert "-top_score" in conditions_for("all") and conditions_for(None) == ["learned", "-guess", "-query", "static"]


def test_phases_give_test_rows_per_condition(world):
    world, features, contexts = world
    config = PolicyExperiment(batch_size=5, init_batches=1, train_batches=1, test_batches=2)
    rows = run_experiment(world, features, contexts, config, ["learned", "static"], seeds=[0, 1])
    by_policy = {row["policy"]: row for row in rows}
    assert by_policy["static"]["dialogs"] == by_policy["learned"]["dialogs"] == 2 * 2 * 5
    assert by_policy["static"]["p_vs_static"] is None
    assert by_policy["static"]["avg_dialog_length"] == pytest.approx(config.static_queries + 1)
    assert 0.0 <= by_policy["learned"]["success_rate"] <= 1.0
    assert len(by_policy["learned"]["success_by_seed"]) == 2
    assert np.mean(by_policy["learned"]["success_by_seed"]) == pytest.approx(by_policy["learned"]["success_rate"])
    low, high = by_policy["static"]["success_ci95"]
    assert 0.0 <= low <= by_policy["static"]["success_rate"] <= high <= 1.0


@pytest.mark.parametrize("learner", ["q", "ktdq", "actor-critic", "a3c"])
def test_every_learner_runs_the_phases(world, learner):
    world, features, contexts = world
    config = PolicyExperiment(batch_size=4, init_batches=1, train_batches=1, test_batches=1)
    (row,) = run_experiment(world, features, contexts, config, ["learned"], seeds=[0], learner=learner)
    assert row["dialogs"] == 4 and 1 <= row["avg_dialog_length"] <= config.max_turns + 1
    policy = LearnedPolicy(learner=learner)
    assert policy.kind == learner
    with pytest.raises(ValueError, match="unknown learner"):
        LearnedPolicy(learner="sarsa")


def test_a3c_workers_share_the_batch_and_update_the_shared_parameters_online(world):
    world, features, contexts = world
    config = PolicyExperiment(batch_size=10)
    policy = LearnedPolicy(learner="a3c")
    knowledge = Knowledge(features, contexts, ObjectIndex(features))
    knowledge.retrain(0)
    outcomes = run_batch_asynchronously(world, SimulatedUser(world), knowledge, policy,
                                        split_by_predicates(world, config)["policy-train"], config, (0, 0))
    assert len(outcomes) == 10 and policy.workers == 4
    # one actor-critic update per turn of every dialog, from all workers
    assert policy.learner.updates == sum(turns for _, turns in outcomes)
    assert np.any(policy.learner.theta != 0) and knowledge.dialogs == 10
    assert len(knowledge.heard) == len(set(knowledge.heard)) and set(knowledge.heard) <= set(knowledge.bank.models)


def test_retraining_in_the_dialog_applies_answers_at_once(world):
    world, features, contexts = world
    for in_dialog in (False, True):
        config = PolicyExperiment(retrain_in_dialog=in_dialog)
        knowledge = Knowledge(features, contexts, ObjectIndex(features))
        knowledge.retrain(0)
        labels = run_dialog(world, SimulatedUser(world), knowledge, StaticPolicy(3),
                            split_by_predicates(world, config)["policy-train"], config, np.random.default_rng(2)).labels
        stored = sum(len(v) for v in knowledge.labels.values())
        assert stored == (len({(p, o) for p, o, _ in labels}) if in_dialog else 0)


def test_query_credit_adds_the_f1_gain_of_the_asked_predicate(world):
    world, features, contexts = world
    config = PolicyExperiment()
    knowledge = Knowledge(features, contexts, ObjectIndex(features))
    knowledge.retrain(0)
    pools = split_by_predicates(world, config)["policy-train"]
    user, rng = SimulatedUser(world), np.random.default_rng(3)
    dialogs = [run_dialog(world, user, knowledge, StaticPolicy(5), pools, config, rng) for _ in range(12)]
    for dialog in dialogs:
        knowledge.learn(dialog.labels)
    knowledge.retrain(0)
    gains = [knowledge.bank.kappa(p) - before for d in dialogs for p, before in d.queried]
    assert any(g > 0 for g in gains)  # some predicates got a classifier from these labels
    for dialog in dialogs:
        episode = credited(dialog, knowledge.bank, 100.0)
        for step, original, (predicate, before) in zip(episode.steps, dialog.episode.steps, dialog.queried):
            assert step.reward == pytest.approx(-1.0 + 100.0 * (knowledge.bank.kappa(predicate) - before))
        assert episode.steps[-1].reward == dialog.episode.steps[-1].reward  # the guess keeps its reward
        assert credited(dialog, knowledge.bank, 0.0) is dialog.episode


def test_without_retraining_in_the_dialog_a_query_cannot_change_its_own_guess(world):
    """Why a return-maximising policy guesses early (docs/chapter5.md): the classifiers are
    refit between batches only, so every guess feature but the turn count is the same at every
    step of a dialog, and each query only costs. Refitting in the dialog changes them."""
    world, features, contexts = world
    turns_column = FEATURE_NAMES.index("turns")
    changed = {}
    for in_dialog in (False, True):
        config = PolicyExperiment(retrain_in_dialog=in_dialog)
        knowledge = Knowledge(features, contexts, ObjectIndex(features))
        knowledge.retrain(0)
        pools = split_by_predicates(world, config)["policy-train"]
        user, rng = SimulatedUser(world), np.random.default_rng(4)
        for _ in range(30):  # some dialogs' labels first, so some predicates have classifiers
            knowledge.learn(run_dialog(world, user, knowledge, StaticPolicy(5), pools, config, rng).labels)
        knowledge.retrain(0)
        differing = 0
        for _ in range(30):
            steps = run_dialog(world, user, knowledge, StaticPolicy(5), pools, config, rng).episode.steps
            guess_rows = np.array([np.delete(step.action_features[0], turns_column) for step in steps])
            differing += int(not np.allclose(guess_rows, guess_rows[0]))
        changed[in_dialog] = differing
    assert changed[False] == 0 and changed[True] > 0


@pytest.mark.parametrize("extra", [["--ablate", "guess"], ["--learner", "q"], ["--query-credit", "10"],
                                   ["--static-queries", "15"], ["--select"], ["--protocol", "thesis"]])
def test_the_bus_variant_refuses_what_runs_in_process_only(extra, capsys):
    from services.cli import main
    assert main(["experiment", "oal-policy", "--bus", "--protocol", "current", *extra]) == 2
    assert "run in-process" in capsys.readouterr().err


def test_an_unknown_ablation_is_refused(capsys):
    from services.cli import main
    assert main(["experiment", "oal-policy", "--ablate", "colour"]) == 2
    assert "unknown feature 'colour'" in capsys.readouterr().err
