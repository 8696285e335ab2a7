"""Q-learning with a neural network (section 2.7.4; chapter 6's learner, section 6.4.5).

  Q(s, a) = w2^T ReLU(W1 f(s, a) + b1) + b2          one hidden layer (100 units)
  y       = r + gamma * max_b Q(s', b)                (r at a terminal transition)
  minimise (y - Q(s, a))^2 by one SGD step per transition, y held fixed (semi-gradient)
Actions epsilon-greedily (epsilon = 0.1 in training, 0 - greedy - in testing). A transition
is (f(s, a), r, F(s')) with F(s') the rows of the actions available in s' (None if terminal),
as for the linear learners.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn


class NeuralQ:
    def __init__(self, dim: int, hidden: int = 100, learning_rate: float = 0.01, gamma: float = 1.0,
                 epsilon: float = 0.1, seed: int = 0):
        torch.manual_seed(seed)
        self.network = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, 1))
        self.optimiser = torch.optim.SGD(self.network.parameters(), lr=learning_rate)
        self.gamma = gamma
        self.epsilon = epsilon

    @torch.no_grad()
    def values(self, features: np.ndarray) -> np.ndarray:
        return self.network(torch.as_tensor(np.asarray(features, dtype=np.float32))).squeeze(-1).numpy()

    def act(self, features: np.ndarray, rng: np.random.Generator, greedy: bool = False) -> int:
        if not greedy and rng.random() < self.epsilon:
            return int(rng.integers(len(features)))
        return int(np.argmax(self.values(features)))

    def target(self, reward: float, next_features: np.ndarray | None) -> float:
        if next_features is None or len(next_features) == 0:
            return reward
        return reward + self.gamma * float(self.values(next_features).max())

    def update(self, features: np.ndarray, reward: float, next_features: np.ndarray | None) -> float:
        """One transition; returns the TD error y - Q(s, a) before the step."""
        return self.fit(features, self.target(reward, next_features))

    def fit(self, features: np.ndarray, y: float) -> float:
        """One SGD step of Q(s, a) (features: its row) towards y; returns y - Q(s, a) before it."""
        q = self.network(torch.as_tensor(np.asarray(features, dtype=np.float32))).squeeze()
        loss = (q - y) ** 2
        self.optimiser.zero_grad()
        loss.backward()
        self.optimiser.step()
        return y - float(q.detach())

    # -- persistence: a torch state dict, loaded with weights_only=True --------
    def save(self, path: Path) -> None:
        torch.save(self.network.state_dict(), path)

    def load_weights(self, path: Path) -> None:
        self.network.load_state_dict(torch.load(path, weights_only=True))
