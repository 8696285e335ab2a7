"""Chapter 5's thesis protocol (sections 5.5-5.6): its settings, reset points, in-dialog updates,
the batch-averaged REINFORCE gradient, Table 5.2's p_best/p_sec guess features, final-batch
reporting, and the policy_val split on which the learning rate and rewards are chosen."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from schemas.messages import DialogState, Grounding
from services.skills.objects.oal import StaticPolicy
from services.skills.objects.reinforce import FEATURE_NAMES, Episode, ReinforcePolicy, Rewards, Step
from services.runtime.settings import Settings
from services.skills.objects.features import GUESS_FEATURES, guess_features
from services.search.neighbours import ObjectIndex
from services.simulator.experiments import oal_policy
from services.simulator.experiments.oal_policy import (PROTOCOLS, THESIS_TABLE_5_2, Knowledge, PolicyExperiment,
                                                       conditions_for, reported, run_condition, run_dialog,
                                                       split_by_predicates)
from services.simulator.users import SimulatedUser
from services.worlds.context import feature_contexts, world_and_features

TINY = dict(batch_size=3, init_batches=1, train_batches=1, test_batches=2)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    settings = Settings(n_objects=300, extractor="handcrafted", cache_dir=tmp_path_factory.mktemp("cache"))
    world, features = world_and_features(settings)
    return world, features, feature_contexts(settings)


def test_the_protocols_pin_their_settings():
    thesis, current = PROTOCOLS["thesis"], PROTOCOLS["current"]
    assert [b for _, b in thesis.phases] == [10, 10, 10] and thesis.batch_size == 100  # l.871
    assert thesis.static_queries == 15 and thesis.max_turns >= 15  # Table 5.1: static 16 turns
    assert thesis.retrain_in_dialog and thesis.reset_before_training and thesis.report_final_batch
    assert thesis.average_gradient and thesis.rewards == Rewards(200.0, -100.0, -1.0)
    assert thesis.val_objects > 0 and thesis.phase_streams
    assert current == PolicyExperiment()  # today's defaults
    assert [b for _, b in current.phases] == [2, 4, 2] and current.static_queries == 5
    assert not (current.retrain_in_dialog or current.reset_before_training or current.average_gradient
                or current.report_final_batch or current.val_objects)


def test_the_thesis_static_policy_asks_15_questions_in_16_turns(world):
    world, features, contexts = world
    config = PROTOCOLS["thesis"]
    knowledge = Knowledge(features, contexts, ObjectIndex(features))
    knowledge.retrain(0)
    knowledge.hear(world.attributes[:3])  # earlier dialogs' predicates: more than 15 queries to choose from
    result = run_dialog(world, SimulatedUser(world), knowledge, StaticPolicy(config.static_queries),
                        split_by_predicates(world, config)["policy-train"], config, np.random.default_rng(0))
    assert result.turns == 16 and len(result.labels) >= 15


class CountingKnowledge(Knowledge):
    """Knowledge that remembers every instance: each one is a start without classifiers."""
    made: list = []

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        CountingKnowledge.made.append(self)


class RecordingPolicy(oal_policy.LearnedPolicy):
    """The learned policy, recording at each decision how many labels the acting knowledge has."""

    def __init__(self):
        super().__init__()
        self.labels_seen, self.updates = [], 0

    def choose(self, candidates, features, asked, rng):
        self.labels_seen.append((self.updates, sum(len(v) for v in CountingKnowledge.made[-1].labels.values())))
        return super().choose(candidates, features, asked, rng)

    def update(self, episodes):
        self.updates += 1
        super().update(episodes)


@pytest.mark.parametrize("protocol, starts", [("thesis", 3), ("current", 2)])
def test_reset_points_training_and_testing_start_without_classifiers(world, monkeypatch, protocol, starts):
    """Thesis: the agent starts initialisation, training (l.866) and testing (l.868) without
    classifiers; today's protocol keeps the initialisation's classifiers for training."""
    world, features, contexts = world
    monkeypatch.setattr(oal_policy, "Knowledge", CountingKnowledge)
    CountingKnowledge.made = []
    config = dataclasses.replace(PROTOCOLS[protocol], retrain_in_dialog=False, **TINY)
    policy = RecordingPolicy()
    run_condition(world, features, contexts, policy, config, split_by_predicates(world, config), 0)
    assert len(CountingKnowledge.made) == starts
    first_training_decision = next(labels for updates, labels in policy.labels_seen if updates == 1)
    assert (first_training_decision == 0) == (protocol == "thesis")
    first_test_decision = next(labels for updates, labels in policy.labels_seen if updates == 2)
    assert first_test_decision == 0


def test_the_in_dialog_update_refits_the_asked_classifier(world):
    """l.757: a query's answer updates the asked classifier before the next turn."""
    world, features, contexts = world
    for in_dialog in (False, True):
        config = dataclasses.replace(PROTOCOLS["thesis"], retrain_in_dialog=in_dialog)
        knowledge = Knowledge(features, contexts, ObjectIndex(features))
        knowledge.retrain(0)
        result = run_dialog(world, SimulatedUser(world), knowledge, StaticPolicy(6),
                            split_by_predicates(world, config)["policy-train"], config, np.random.default_rng(5))
        for predicate, obj, _ in result.labels:
            model = knowledge.bank.models[predicate]
            assert (obj in model.labeled.tolist()) == in_dialog
            assert (model.positives + model.negatives > 0) == in_dialog


def test_the_batch_averaged_gradient_does_not_grow_with_the_batch():
    rng = np.random.default_rng(0)
    episode = Episode([Step(rng.normal(size=(3, 4)), 1, -1.0), Step(rng.normal(size=(2, 4)), 0, 200.0)])
    other = Episode([Step(rng.normal(size=(3, 4)), 2, -100.0)])
    steps = {}
    for average in (False, True):
        for copies in (1, 5):
            policy = ReinforcePolicy(dim=4, learning_rate=0.1, average=average)
            policy.update([episode, other] * copies)
            steps[average, copies] = policy.theta
    assert np.any(steps[True, 1] != 0)
    assert steps[True, 5] == pytest.approx(steps[True, 1])  # the mean over episodes
    assert steps[False, 5] == pytest.approx(5 * steps[False, 1])  # the sum
    assert steps[False, 1] == pytest.approx(2 * steps[True, 1])  # sum = N x mean


def grounding(scores, guess_at, best, second, description=("red", "big")):
    state = DialogState(session="s", agent="a", round=0, training=True, test_objects=[10, 11, 12, 13],
                        train_objects=[1], description=list(description))
    return Grounding(state=state, intent="describe", scores=scores, guess=state.test_objects[guess_at],
                     predicates=[], votes=[0.0] * 4, best_decisions=best, second_decisions=second)


def test_the_p_best_and_p_sec_guess_features_on_a_constructed_case():
    """Table 5.2: p_best's and p_sec's decisions on the top object, their difference from the
    average decision, the same decision for the top two objects, and agreement on the top."""
    values = dict(zip(GUESS_FEATURES, guess_features(grounding(
        scores=[0.2, 0.9, -0.5, 0.4], guess_at=1, best=[-1.0, 1.0, -1.0, 1.0], second=[1.0, -1.0, -1.0, -1.0]))))
    # top object: position 1 (score 0.9); second: position 3 (score 0.4)
    assert values["best_decision_top"] == 1.0 and values["best_decision_top_minus_mean"] == pytest.approx(1.0)
    assert values["best_same_top_two"] == 1.0
    assert values["second_decision_top"] == -1.0 and values["second_decision_top_minus_mean"] == pytest.approx(-0.5)
    assert values["second_same_top_two"] == 1.0 and values["best_second_agree_top"] == 0.0
    values = dict(zip(GUESS_FEATURES, guess_features(grounding(
        scores=[0.9, 0.2, 0.8, 0.1], guess_at=0, best=[1.0, -1.0, -1.0, -1.0], second=[]))))
    assert values["best_same_top_two"] == 0.0 and values["best_decision_top_minus_mean"] == pytest.approx(1.5)
    assert [values[n] for n in ("second_decision_top", "second_decision_top_minus_mean", "second_same_top_two",
                                "best_second_agree_top")] == [0.0] * 4  # no second classifier


def test_ground_gives_the_decisions_of_the_two_most_confident_description_classifiers(world):
    world, features, contexts = world
    knowledge = Knowledge(features, contexts, ObjectIndex(features))
    user, rng = SimulatedUser(world), np.random.default_rng(1)
    for obj in range(150):  # labels for two predicates: both get classifiers
        for predicate in ("red", "big"):
            knowledge.labels.setdefault(predicate, {})[obj] = user.applies(predicate, obj)
    knowledge.heard = ["red", "big"]
    knowledge.retrain(0)
    bank = knowledge.bank
    assert bank.kappa("red") > 0 and bank.kappa("big") > 0 and bank.kappa("red") != bank.kappa("big")
    state = DialogState(session="s", agent="a", round=0, training=True, test_objects=[200, 201, 202, 203],
                        train_objects=[250, 251], description=["red", "big", "unheard"])
    candidates = oal_policy.candidates_now(knowledge, state, PROTOCOLS["thesis"], rng)
    best, second = sorted(["red", "big"], key=bank.kappa, reverse=True)
    test = features[state.test_objects]
    values = dict(zip(GUESS_FEATURES, candidates.guess_features))
    top = state.test_objects.index(candidates.guess)
    assert values["best_decision_top"] == bank.predict(best, test)[top]
    assert values["second_decision_top"] == bank.predict(second, test)[top]
    assert values["second_decision_top_minus_mean"] == pytest.approx(bank.predict(second, test)[top] -
                                                                      bank.predict(second, test).mean())


def test_ablate_all_covers_every_feature_and_table_5_2_names_ours():
    conditions = conditions_for("all")
    assert {f"-{name}" for name in FEATURE_NAMES} <= set(conditions)
    assert set(THESIS_TABLE_5_2) <= set(FEATURE_NAMES)


def test_the_final_test_batch_is_reported_under_the_thesis_protocol():
    outcomes = [(True, 2)] * 3 + [(False, 5)] * 3  # two batches of 3
    phases = {"learned": [{"testing": outcomes}]}
    thesis = dataclasses.replace(PROTOCOLS["thesis"], batch_size=3)
    current = dataclasses.replace(PROTOCOLS["current"], batch_size=3)
    assert reported(phases, thesis) == {"learned": [[(False, 5)] * 3]}
    assert reported(phases, current) == {"learned": [outcomes]}


def test_the_policy_val_split_is_disjoint_and_the_current_split_unchanged(world):
    world, _, _ = world
    thesis = split_by_predicates(world, PROTOCOLS["thesis"])
    assert set(thesis) == {"policy-train", "policy-val", "policy-test"}
    pools = [set(p.tolist()) for side in thesis.values() for p in side.values()]
    assert all(pools) and sum(map(len, pools)) == world.n_objects == len(set().union(*pools))
    val = np.concatenate(list(thesis["policy-val"].values()))
    assert len(val) <= PROTOCOLS["thesis"].val_objects * world.n_objects
    current = split_by_predicates(world, PROTOCOLS["current"])
    assert set(current) == {"policy-train", "policy-test"}
    # without a val side the test side is the same objects as before
    assert set(np.concatenate(list(current["policy-test"].values()))) == \
        set(np.concatenate(list(thesis["policy-test"].values())))


def test_choosing_on_policy_val_never_draws_a_policy_test_dialog(world, monkeypatch, tmp_path, capsys):
    """--select runs the grid with policy-test emptied: any policy-test dialog would fail."""
    world_, _, _ = world
    real_split = split_by_predicates

    def without_test(world, config):
        split = real_split(world, config)
        return {**split, "policy-test": {pool: np.zeros(0, dtype=int) for pool in split["policy-test"]}}
    monkeypatch.setattr(oal_policy, "split_by_predicates", without_test)
    monkeypatch.setattr(oal_policy, "SELECT_LEARNING_RATES", (0.5, 2.0))
    monkeypatch.setattr(oal_policy, "SELECT_REWARDS", ((200, -100, -1),))
    from services.cli import main
    results = tmp_path / "select.json"
    assert main(["experiment", "oal-policy", "--select", "--seeds", "1", "--n-objects", "300",
                 "--extractor", "handcrafted", "--cache-dir", str(tmp_path / "cache"), "--batch-size", "2",
                 "--batches", "1", "1", "1", "--run-dir", str(tmp_path / "run"), "--json", str(results)]) == 0
    selection = json.loads(results.read_text())["selection"]
    assert [row["learning_rate"] for row in selection] == [0.5, 2.0]
    assert sum(row["chosen"] for row in selection) == 1
    chosen = next(row for row in selection if row["chosen"])
    assert chosen["val_success"]["mean"] == max(row["val_success"]["mean"] for row in selection)


def test_the_command_writes_table_5_1_cells_over_seeds_and_the_report(tmp_path, capsys):
    from services.cli import main
    results = tmp_path / "oal.json"
    assert main(["experiment", "oal-policy", "--seeds", "2", "--conditions", "learned,static", "--n-objects", "300",
                 "--extractor", "handcrafted", "--cache-dir", str(tmp_path / "cache"), "--batch-size", "2",
                 "--batches", "1", "1", "2", "--run-dir", str(tmp_path / "run"), "--json", str(results)]) == 0
    document = json.loads(results.read_text())
    assert document["protocol"] == "thesis"
    cells = {(c["table"], c["row"], c["metric"]): c for c in document["comparison"]}
    assert cells[("5.1", "learned", "success")]["thesis"] == 0.44
    assert cells[("5.1", "static", "success")]["thesis"] == 0.29
    static_length = cells[("5.1", "static", "dialog length")]["ours"]
    assert static_length["n"] == 2 and static_length["values"] == [16.0, 16.0]  # 15 queries, then the guess
    report = tmp_path / "run" / "reports" / "oal-policy-thesis"
    assert "| 5.1 | learned | success | 0.44 |" in (report / "table.md").read_text()
    assert (report / "success.png").exists() and (report / "dialog_length.png").exists()
    assert f"report: {report / 'table.md'}" in capsys.readouterr().out


@pytest.mark.parametrize("flags, message", [(["--rewards", "200,-100"], "expected correct,wrong,per-question"),
                                            (["--grid-rewards", "200,-100,-1;5"], "expected correct,wrong,per-question"),
                                            (["--grid-rates", "0.1,x"], "expected comma-separated numbers")])
def test_malformed_rewards_and_rates_are_refused_by_the_parser(flags, message, capsys):
    from services.cli import build_parser
    with pytest.raises(SystemExit) as exit_:
        build_parser().parse_args(["experiment", "oal-policy", *flags])
    assert exit_.value.code == 2 and message in capsys.readouterr().err
    parsed = build_parser().parse_args(["experiment", "oal-policy", "--rewards", "200,-100,-1",
                                        "--grid-rewards", "1,2,3;4,5,6", "--grid-rates", "0.1,1"])
    assert (parsed.rewards, parsed.grid_rewards, parsed.grid_rates) == ((200, -100, -1), ((1, 2, 3), (4, 5, 6)),
                                                                      (0.1, 1))
