"""Q-learning with linear function approximation (section 2.7.4).

  Q(s, a) = theta^T f(s, a)
  delta   = r + gamma * max_b Q(s', b) - Q(s, a)        (r - Q(s, a) at a terminal transition)
  theta  <- theta + alpha * delta * f(s, a)             (semi-gradient update)
Actions are chosen epsilon-greedily. A transition is (f(s, a), r, F(s')) with F(s') the
feature rows of the actions available in s' (None when s' is terminal).
"""
from __future__ import annotations

import numpy as np


class LinearQ:
    """Q(s, a) = theta^T f(s, a), acting epsilon-greedily (shared with KTD-Q)."""

    def __init__(self, dim: int, gamma: float, epsilon: float):
        self.theta = np.zeros(dim)
        self.gamma = gamma
        self.epsilon = epsilon

    def values(self, features: np.ndarray) -> np.ndarray:
        return features @ self.theta

    def act(self, features: np.ndarray, rng: np.random.Generator) -> int:
        if rng.random() < self.epsilon:
            return int(rng.integers(len(features)))
        return int(np.argmax(self.values(features)))


class QLearning(LinearQ):
    def __init__(self, dim: int, learning_rate: float = 0.1, gamma: float = 0.95, epsilon: float = 0.1):
        super().__init__(dim, gamma, epsilon)
        self.learning_rate = learning_rate

    def target(self, reward: float, next_features: np.ndarray | None) -> float:
        if next_features is None or len(next_features) == 0:
            return reward
        return reward + self.gamma * float(self.values(next_features).max())

    def update(self, features: np.ndarray, reward: float, next_features: np.ndarray | None) -> float:
        """One transition; returns the TD error delta."""
        delta = self.target(reward, next_features) - float(features @ self.theta)
        self.theta += self.learning_rate * delta * features
        return delta
