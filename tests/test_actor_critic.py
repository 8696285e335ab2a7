"""Actor-critic and A3C on the two-state MDP of tests/test_value_learners.py."""
from __future__ import annotations

import numpy as np
import pytest

from services.learners.actor_critic import ActorCritic, a3c

GAMMA = 0.9


class Chain:
    """s0: a0 -> end (+1), a1 -> s1; s1: a0 -> end (+2), a1 -> end (0). Best: a1 then a0."""

    def __init__(self):
        self.state = 0

    @staticmethod
    def observe(state: int):
        phi = np.eye(2)[state]
        action_features = np.zeros((2, 4))
        action_features[0, 2 * state] = action_features[1, 2 * state + 1] = 1.0
        return phi, action_features

    def reset(self):
        self.state = 0
        return self.observe(0)

    def step(self, action: int):
        if self.state == 0 and action == 1:
            self.state = 1
            return 0.0, self.observe(1)
        return (1.0 if self.state == 0 else (2.0 if action == 0 else 0.0)), None


def test_actor_critic_learns_the_better_path():
    learner = ActorCritic(action_dim=4, state_dim=2, gamma=GAMMA)
    environment, rng = Chain(), np.random.default_rng(0)
    for _ in range(2000):
        state = environment.reset()
        while state is not None:
            chosen = learner.act(state[1], rng)
            reward, following = environment.step(chosen)
            learner.update(state[0], state[1], chosen, reward, None if following is None else following[0])
            state = following
    assert learner.probabilities(Chain.observe(0)[1])[1] > 0.9
    assert learner.probabilities(Chain.observe(1)[1])[0] > 0.9
    assert learner.value(np.eye(2)[1]) == pytest.approx(2.0, abs=0.3)  # V(s1) under a near-greedy policy


def test_a3c_workers_share_one_set_of_parameters():
    shared = ActorCritic(action_dim=4, state_dim=2, gamma=GAMMA)
    a3c(shared, lambda worker: Chain(), workers=4, episodes_per_worker=500)
    assert shared.updates >= 4 * 500  # every worker's transitions went into the same parameters
    assert shared.probabilities(Chain.observe(0)[1])[1] > 0.9


def test_a3c_with_a_critic_network_learns_the_better_path_and_its_value():
    from services.learners.actor_critic import QActorCritic
    learner = QActorCritic(4, actor_rate=0.1, critic_rate=0.05, gamma=GAMMA, hidden=100)
    assert [p.shape for p in learner.critic.parameters()][:2] == [(100, 4), (100,)]  # like the Q network
    environment, rng = Chain(), np.random.default_rng(0)
    for _ in range(1500):
        state = environment.reset()
        while state is not None:
            chosen = learner.act(state[1], rng)
            reward, following = environment.step(chosen)
            learner.update(state[1], chosen, reward, None if following is None else following[1])
            state = following
    assert learner.probabilities(Chain.observe(0)[1])[1] > 0.9
    assert learner.probabilities(Chain.observe(1)[1])[0] > 0.9
    returns = 2.0 * learner.probabilities(Chain.observe(1)[1])[0]  # the return from s1 under the actor
    assert learner.value(Chain.observe(1)[1]) == pytest.approx(returns, abs=0.15)
    assert learner.value(Chain.observe(0)[1]) == pytest.approx(GAMMA * 2.0, abs=0.3)  # V(s0) under a near-greedy pi


def test_a3c_on_a_bandit_prefers_the_better_arm_and_its_critic_approaches_the_return():
    from services.learners.actor_critic import QActorCritic
    learner = QActorCritic(2, actor_rate=0.05, critic_rate=0.05, gamma=1.0)
    arms, rng = np.eye(2), np.random.default_rng(1)
    before = learner.probabilities(arms)[1]
    for _ in range(800):
        chosen = learner.act(arms, rng)
        learner.update(arms, chosen, float(rng.normal(1.0 if chosen == 1 else -1.0, 0.5)), None)
    assert before == pytest.approx(0.5) and learner.probabilities(arms)[1] > 0.95
    expected = learner.probabilities(arms) @ np.array([-1.0, 1.0])
    assert learner.value(arms) == pytest.approx(expected, abs=0.2)


def test_the_sign_of_the_advantage_r_plus_v_next_minus_v_moves_the_actor():
    from services.learners.actor_critic import QActorCritic
    arms = np.eye(3)
    for sign in (1.0, -1.0):
        learner = QActorCritic(3, actor_rate=0.5, seed=2)
        value = learner.value(arms)
        assert learner.update(arms, 0, value + sign, None) == pytest.approx(sign)  # A = r - V(s) at the end
        assert np.sign(learner.probabilities(arms)[0] - 1 / 3) == sign
        learner = QActorCritic(3, actor_rate=0.5, seed=2)
        following = learner.value(arms[1:])  # V(s'): over the actions available next
        assert learner.update(arms, 2, -following + value + sign, arms[1:]) == pytest.approx(sign)
        assert np.sign(learner.probabilities(arms)[2] - 1 / 3) == sign


def test_a3c_samples_pi_in_training_and_takes_its_most_likely_action_when_greedy():
    from services.learners.actor_critic import QActorCritic
    learner = QActorCritic(3, seed=0)
    learner.theta = np.array([0.0, 0.4, 0.2])  # pi = (0.26, 0.39, 0.32)
    rows, rng = np.eye(3), np.random.default_rng(0)
    sampled = {learner.act(rows, rng) for _ in range(200)}
    assert sampled == {0, 1, 2}
    assert {learner.act(rows, rng, greedy=True) for _ in range(20)} == {1}
