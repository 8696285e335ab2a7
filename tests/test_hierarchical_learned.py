"""services/skills/hierarchy/hierarchical_learned.py: one level of the hierarchy learns as a semi-MDP."""
from __future__ import annotations

import numpy as np
import pytest

from services.skills.hierarchy.hierarchical_learned import DECISION_DIM, REWARD_SCALE, LevelLearner, decision_rows
from services.skills.hierarchy.hierarchical_features import belief_summary


def test_a_level_learns_from_its_carried_out_turns_with_the_rewards_until_its_next_one():
    level = LevelLearner("q", dim=2)
    seen = []
    level.learner.update = lambda features, reward, following: seen.append((features[0], reward, following))
    rng = np.random.default_rng(0)
    for turn in range(5):
        level.choose(np.array([[turn, 1.0], [turn + 0.5, 1.0]]), turn, rng, imitate=0)
        if turn in (0, 2, 3):
            level.executed()  # turns 1 and 4: another level's query was carried out
    level.end_dialog([-1.0, -1.0, -1.0, -1.0, -1.0, 20.0])
    assert level.update() == 3 and level.batch == []
    assert [features for features, _, _ in seen] == [0, 2, 3]
    assert [reward for _, reward, _ in seen] == pytest.approx([-2 * REWARD_SCALE, -REWARD_SCALE, 18 * REWARD_SCALE])
    assert seen[0][2][0, 0] == 2 and seen[2][2] is None  # the next state: the level's next turn's rows


def test_a_frozen_level_records_nothing_and_a3c_learns_from_the_semi_mdp_transitions():
    frozen = LevelLearner("a3c", dim=2, training=False)
    frozen.learner.theta = np.array([0.1, 0.0])
    rows = np.array([[0.0, 1.0], [1.0, 0.0]])  # pi = (0.48, 0.52): tested, a frozen A3C level takes row 1 every time
    assert {frozen.choose(rows, 0, np.random.default_rng(seed)) for seed in range(20)} == {1}
    frozen.executed()
    frozen.end_dialog([20.0])
    assert frozen.update() == 0
    level = LevelLearner("a3c", dim=2)
    calls = []
    level.learner.update = lambda *args: calls.append(args)
    for turn in range(3):
        level.choose(np.eye(2) * (turn + 1), turn, np.random.default_rng(turn), imitate=turn % 2)
        if turn != 1:
            level.executed()  # turn 1: another level's query was carried out
    level.end_dialog([-1.0, -1.0, 20.0])
    level.update()
    assert [(rows[0, 0], chosen) for rows, chosen, _, _ in calls] == [(1, 0), (3, 0)]
    assert [reward for _, _, reward, _ in calls] == pytest.approx([-2 * REWARD_SCALE, 20 * REWARD_SCALE])
    assert calls[0][3][0, 0] == 3 and calls[1][3] is None  # V(s'): at the level's next carried-out turn
    with pytest.raises(ValueError, match="unknown learner"):
        LevelLearner("sarsa", dim=2)


def test_decision_rows_put_the_state_in_each_offered_decisions_block():
    belief = belief_summary(np.array([0.6, 0.3, 0.1]))
    rows, names = decision_rows(belief, 0.2, None, 0.5, 0.4, 0.45, turn=4, max_turns=20)
    assert names == ["guess", "clarify", "active"] and rows.shape == (3, DECISION_DIM)
    block = DECISION_DIM // 3
    assert np.allclose(rows[0, :block], rows[1, block:2 * block]) and not rows[0, block:].any()
    rows, names = decision_rows(belief, None, None, None, 0.4, 0.45, turn=4, max_turns=20)
    assert names == ["guess", "active"] and rows[1, 2 * block:].any()


def test_the_hierarchy_model_round_trips_through_its_npz_artifact(tmp_path):
    from services.skills.hierarchy.attribute_net import AttributeNet, AttributeNetSettings
    from services.skills.hierarchy.hierarchical_learned import Condition
    from services.skills.hierarchy.hierarchical_static import StaticHierarchySettings
    from services.skills.hierarchy.hierarchical_candidates import DescriptionHistory
    from services.skills.hierarchy.hierarchy_model import HierarchyModel
    condition = Condition("q", "a3c", "static")
    policy = condition.policy(StaticHierarchySettings(), seed=3)
    policy.clarification.learner.theta += 1.5
    history = DescriptionHistory.empty(5)
    history.record([1, 2], True)
    model = HierarchyModel(AttributeNet(8, 5, AttributeNetSettings(hidden=16)), np.arange(5) / 5,
                           np.eye(10, 5, dtype=bool), history, condition, policy)
    model.save(tmp_path / "model.npz")
    loaded = HierarchyModel.load(tmp_path / "model.npz")
    assert loaded.content_hash() == model.content_hash() and loaded.condition == condition
    x = np.random.default_rng(0).random((3, 8))
    assert np.array_equal(loaded.net.predict_proba(x), model.net.predict_proba(x))
    assert loaded.policy.active is None and loaded.policy.clarification.learner.theta[0] == 1.5
    rows = np.random.default_rng(1).random((4, loaded.policy.decision.dim))
    assert np.array_equal(loaded.policy.decision.learner.values(rows), policy.decision.learner.values(rows))
    assert loaded.history.success()[1] == 1.0 and loaded.known.sum() == 5


@pytest.mark.parametrize("kind", ["q", "a3c"])
def test_a_levels_critic_bounds_its_targets_by_the_returns_of_the_batches_seen(kind):
    level = LevelLearner(kind, dim=2)
    for turns, rewards in (([0, 1], [-1.0, -1.0, 20.0]), ([0], [-20.0])):
        for turn in turns:
            level.choose(np.eye(2), turn, np.random.default_rng(turn))
            level.executed()
        level.end_dialog(rewards)
    level.update()
    network = level.learner if kind == "q" else level.learner.critic
    # returns from each step on: 18 and 19 (first dialog), -20 (second), scaled
    assert network.bounds == pytest.approx((-20 * REWARD_SCALE, 19 * REWARD_SCALE))
    level.choose(np.eye(2), 0, np.random.default_rng(0))
    level.executed()
    level.end_dialog([30.0])
    level.update()
    assert network.bounds == pytest.approx((-20 * REWARD_SCALE, 30 * REWARD_SCALE))
