"""Q-learning and KTD-Q on a small MDP whose optimal Q is known."""
from __future__ import annotations

import numpy as np
import pytest

from services.learners.ktdq import KTDQ
from services.learners.q_learning import QLearning

GAMMA = 0.9
# s0 --a0--> end (+1);  s0 --a1--> s1 (0);  s1 --a0--> end (+2);  s1 --a1--> end (0)
OPTIMAL = {(0, 0): 1.0, (0, 1): GAMMA * 2.0, (1, 0): 2.0, (1, 1): 0.0}


def f(state: int, action: int) -> np.ndarray:
    one_hot = np.zeros(4)
    one_hot[2 * state + action] = 1.0
    return one_hot


def actions(state: int) -> np.ndarray:
    return np.array([f(state, 0), f(state, 1)])


def step(state: int, action: int) -> tuple[float, int | None]:
    if state == 0:
        return (1.0, None) if action == 0 else (0.0, 1)
    return (2.0, None) if action == 0 else (0.0, None)


def train(learner, episodes: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    for _ in range(episodes):
        state = 0
        while state is not None:
            action = int(rng.integers(2))  # exploring behaviour: off-policy learning of the greedy Q
            reward, following = step(state, action)
            learner.update(f(state, action), reward, None if following is None else actions(following))
            state = following
    return learner


@pytest.mark.parametrize("make", [lambda: QLearning(4, learning_rate=0.2, gamma=GAMMA),
                                  lambda: KTDQ(4, gamma=GAMMA, process_noise=0.0, observation_noise=0.1)])
def test_learns_the_optimal_q(make):
    learner = train(make(), 300)
    for (state, action), value in OPTIMAL.items():
        assert learner.values(actions(state))[action] == pytest.approx(value, abs=0.05)
    assert np.argmax(learner.values(actions(0))) == 1  # the greedy policy goes for the larger, later reward


def test_ktdq_sigma_points_and_weights():
    learner = KTDQ(3, kappa=1.0)
    learner.P = np.diag([1.0, 4.0, 9.0])
    points, weights = learner.sigma_points()
    assert points.shape == (7, 3) and weights.sum() == pytest.approx(1.0)
    assert weights[0] == pytest.approx(1.0 / 4.0) and weights[1:] == pytest.approx([1.0 / 8.0] * 6)
    mean = weights @ points
    covariance = (weights[:, None] * (points - mean)).T @ (points - mean)
    assert mean == pytest.approx(learner.theta) and covariance == pytest.approx(learner.P)  # the transform is exact


def test_ktdq_covariance_stays_symmetric_positive_definite_and_tracks_change():
    learner = KTDQ(4, gamma=GAMMA, process_noise=1e-2, observation_noise=0.1)
    train(learner, 200)
    assert np.allclose(learner.P, learner.P.T) and np.linalg.eigvalsh(learner.P).min() > 0
    # the reward of s0/a0 changes from 1 to 5: process noise keeps the filter able to follow
    for _ in range(200):
        learner.update(f(0, 0), 5.0, None)
    assert learner.values(actions(0))[0] == pytest.approx(5.0, abs=0.2)


def test_neural_q_learning_recovers_the_optimal_q():
    from services.learners.neural_q import NeuralQ
    learner = train(NeuralQ(4, hidden=100, learning_rate=0.05, gamma=GAMMA, seed=0), episodes=1500)
    for (state, action), q in OPTIMAL.items():
        assert learner.values(f(state, action)[None, :])[0] == pytest.approx(q, abs=0.15)
    rng = np.random.default_rng(0)
    assert learner.act(actions(0), rng, greedy=True) == 1 and learner.act(actions(1), rng, greedy=True) == 0


def test_neural_q_saves_a_state_dict(tmp_path):
    from services.learners.neural_q import NeuralQ
    learner = train(NeuralQ(4, seed=1), episodes=50)
    learner.save(tmp_path / "q.pt")
    other = NeuralQ(4, seed=2)
    other.load_weights(tmp_path / "q.pt")
    assert np.allclose(other.values(actions(0)), learner.values(actions(0)))


def test_neural_q_is_torchs_network_and_huber_sgd_step_computed_in_numpy():
    import torch
    from torch import nn
    from services.learners.neural_q import NeuralQ
    learner = NeuralQ(6, hidden=100, learning_rate=0.05, seed=3)
    torch.manual_seed(3)
    reference = nn.Sequential(nn.Linear(6, 100), nn.ReLU(), nn.Linear(100, 1))
    optimiser = torch.optim.SGD(reference.parameters(), lr=0.05)
    rows = np.random.default_rng(0).normal(size=(5, 6)).astype(np.float32)
    for row, y in zip(rows, (1.0, -2.0, 0.5, 3.0, -1.0)):
        expected = reference(torch.as_tensor(rows)).squeeze(-1).detach().numpy()
        assert learner.values(rows) == pytest.approx(expected, abs=1e-5)
        # (Q - y)^2 with the error clipped to [-1, 1] in the gradient: twice torch's Huber loss (delta 1)
        loss = 2 * nn.functional.huber_loss(reference(torch.as_tensor(row)).squeeze(), torch.tensor(y), delta=1.0)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        learner.fit(row, y)
    for ours, theirs in zip(learner.parameters(), reference.parameters(), strict=True):
        assert ours == pytest.approx(theirs.detach().numpy(), abs=1e-5)


def test_neural_q_steps_are_bounded_so_a_far_target_does_not_overflow():
    from services.learners.neural_q import NeuralQ
    learner = NeuralQ(3, hidden=100, learning_rate=0.05, gamma=1.0, seed=0)
    row = np.array([1.0, 2.0, -1.0], dtype=np.float32)
    before = float(learner.values(row))
    learner.fit(row, 1e30)  # a squared-loss step towards this overflows float32
    assert np.all([np.isfinite(p).all() for p in learner.parameters()])
    moved = float(learner.values(row)) - before
    assert 0 < moved < 10
    for _ in range(2000):  # bootstrapping on itself with gamma = 1: Q(s) <- 1 + Q(s) grows, but stays finite
        learner.update(row, 1.0, row[None, :])
    assert np.isfinite(learner.values(row)) and learner.values(row) > 100
    learner.bounds = (-2.0, 3.0)  # the returns seen: a bootstrapped target stays within them
    assert learner.target(1.0, row[None, :]) == 3.0 and learner.target(-5.0, None) == -5.0
    for _ in range(3000):
        learner.update(row, 1.0, row[None, :])
    assert learner.values(row) == pytest.approx(3.0, abs=0.1)
