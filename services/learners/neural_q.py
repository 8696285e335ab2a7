"""Q-learning with a neural network (section 2.7.4; chapter 6's learner, section 6.4.5).

  Q(s, a) = w2^T ReLU(W1 f(s, a) + b1) + b2          one hidden layer (100 units)
  y       = r + gamma * max_b Q(s', b)                (r at a terminal transition)
  minimise (y - Q(s, a))^2 by one SGD step per transition, y held fixed (semi-gradient), the
  error clipped to [-1, 1] in the gradient (DQN's Huber loss, Mnih et al. 2015), and with
  `bounds` (the range of the returns seen) y clipped to it: with gamma = 1 a bootstrapped target
  can otherwise run away until float32 overflows (it did in chapter 6's 5-seed runs). No return
  lies outside that range, so the clip leaves a correct Q's targets unchanged.
Actions epsilon-greedily (epsilon = 0.1 in training, 0 - greedy - in testing). A transition
is (f(s, a), r, F(s')) with F(s') the rows of the actions available in s' (None if terminal),
as for the linear learners.

The network is torch's nn.Linear - ReLU - nn.Linear, initialised by torch from the seed, but
computed in numpy (float32, the gradient written out): a turn's forward pass and a transition's
step are a few small products, for which torch's per-call overhead took ~10 x as long.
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
        first, second = nn.Linear(dim, hidden), nn.Linear(hidden, 1)  # torch's initialisation
        self.w1, self.b1, self.w2, self.b2 = (p.detach().numpy().copy() for p in
                                              (first.weight, first.bias, second.weight, second.bias))
        self.learning_rate = np.float32(learning_rate)
        self.gamma = gamma
        self.epsilon = epsilon
        self.bounds: tuple[float, float] | None = None

    def values(self, features: np.ndarray) -> np.ndarray:
        """Q of each row of `features` (or of one row)."""
        hidden = np.maximum(np.asarray(features, dtype=np.float32) @ self.w1.T + self.b1, 0.0)
        return hidden @ self.w2[0] + self.b2[0]

    def act(self, features: np.ndarray, rng: np.random.Generator, greedy: bool = False) -> int:
        if not greedy and rng.random() < self.epsilon:
            return int(rng.integers(len(features)))
        return int(np.argmax(self.values(features)))

    def target(self, reward: float, next_features: np.ndarray | None) -> float:
        if next_features is None or len(next_features) == 0:
            return reward
        return self.bounded(reward + self.gamma * float(self.values(next_features).max()))

    def bounded(self, y: float) -> float:
        """A bootstrapped target, within `bounds` when they are set."""
        return y if self.bounds is None else min(max(y, self.bounds[0]), self.bounds[1])

    def update(self, features: np.ndarray, reward: float, next_features: np.ndarray | None) -> float:
        """One transition; returns the TD error y - Q(s, a) before the step."""
        return self.fit(features, self.target(reward, next_features))

    def fit(self, features: np.ndarray, y: float) -> float:
        """One SGD step of Q(s, a) (features: its row) towards y; returns y - Q(s, a) before it.
        The gradient of (Q - y)^2, the error clipped to [-1, 1], by backpropagation through the one hidden layer."""
        x = np.asarray(features, dtype=np.float32)
        pre = self.w1 @ x + self.b1
        hidden = np.maximum(pre, 0.0)
        q = float(hidden @ self.w2[0] + self.b2[0])
        d_q = np.float32(2.0 * np.clip(q - y, -1.0, 1.0))
        d_pre = d_q * self.w2[0] * (pre > 0)  # before w2 changes
        step = self.learning_rate
        self.w2 -= step * d_q * hidden[None, :]
        self.b2 -= step * d_q
        self.w1 -= step * np.outer(d_pre, x)
        self.b1 -= step * d_pre
        return y - q

    # -- parameters: torch's layout (W1, b1, W2, b2); files: a torch state dict, loaded with weights_only=True
    def parameters(self) -> list[np.ndarray]:
        return [self.w1, self.b1, self.w2, self.b2]

    def set_parameters(self, values: list[np.ndarray]) -> None:
        for parameter, value in zip(self.parameters(), values, strict=True):
            parameter[...] = value

    def save(self, path: Path) -> None:
        names = ("0.weight", "0.bias", "2.weight", "2.bias")  # nn.Sequential(Linear, ReLU, Linear)
        torch.save({name: torch.as_tensor(p) for name, p in zip(names, self.parameters())}, path)

    def load_weights(self, path: Path) -> None:
        state = torch.load(path, weights_only=True)
        self.set_parameters([state[name].numpy() for name in ("0.weight", "0.bias", "2.weight", "2.bias")])
