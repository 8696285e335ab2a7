"""REINFORCE with a linear softmax policy (section 2.7.3; chapter 5's learned OAL policy).

An action a in state s (guess, or one of the candidate queries) has features f(s, a);
  pi(a | s) = softmax_a theta^T f(s, a)                                  (policy)
  G_t = sum_{k >= t} gamma^(k - t) r_k                                    (return)
  grad log pi(a_t | s_t) = f(s_t, a_t) - sum_b pi(b | s_t) f(s_t, b)      (softmax score)
  theta <- theta + alpha * sum_{episodes, t} (G_t - b) * grad log pi(a_t | s_t)   (update; b = mean return of the batch)
With `average`, the batch's gradient is averaged over its N episodes, the Monte Carlo estimate
of grad J(theta) (section 5.4.5: theta <- theta + alpha * grad J), so the step size does not
grow with the batch: theta <- theta + alpha / N * sum_{episodes, t} (G_t - b) * grad log pi.
Episodes logged with another policy (the thesis' initialisation from static-policy dialogs)
are used as they are, without importance weights, as in the thesis.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from schemas.messages import Candidates
from services.models.artifacts import FLOAT, TEXT, check, content_hash, load_npz, require, save_npz
from services.skills.objects.features import GUESS_FEATURES, QUERY_FEATURES

# f(s, a) = [is_guess, guess features (guess only), is_label, is_example, query features (queries only)]
FEATURE_NAMES = ("guess", *GUESS_FEATURES, "label_query", "example_query", *QUERY_FEATURES)
DIM = len(FEATURE_NAMES)


@dataclass(frozen=True)
class Rewards:
    """Section 5.4.2 defaults: a correct guess +200, a wrong one -100, each query -1."""

    correct: float = 200.0
    wrong: float = -100.0
    query: float = -1.0


@dataclass
class Step:
    action_features: np.ndarray  # (actions, DIM); row 0 is the guess
    chosen: int
    reward: float


@dataclass
class Episode:
    steps: list[Step] = field(default_factory=list)


def action_features(candidates: Candidates) -> np.ndarray:
    """f(s, a) for the guess (row 0) and every candidate query."""
    if candidates.guess_features and len(candidates.guess_features) != len(GUESS_FEATURES):
        raise ValueError(f"{len(candidates.guess_features)} guess features, expected {len(GUESS_FEATURES)} "
                         f"(a log of another opal version?)")
    guess = np.zeros(DIM)
    guess[0] = 1.0
    guess[1:1 + len(GUESS_FEATURES)] = candidates.guess_features or 0.0
    rows = [guess]
    offset = 1 + len(GUESS_FEATURES)
    for query in candidates.queries:
        if len(query.features) != len(QUERY_FEATURES):
            raise ValueError(f"a query with {len(query.features)} features, expected {len(QUERY_FEATURES)} "
                             f"(a log of another opal version?)")
        row = np.zeros(DIM)
        row[offset] = float(query.kind == "label")
        row[offset + 1] = float(query.kind == "example")
        row[offset + 2:] = query.features
        rows.append(row)
    return np.array(rows)


def _softmax(logits: np.ndarray) -> np.ndarray:
    shifted = np.exp(logits - logits.max())
    return shifted / shifted.sum()


class ReinforcePolicy:
    def __init__(self, dim: int = DIM, learning_rate: float = 1e-3, gamma: float = 1.0, reward_scale: float = 0.01,
                 average: bool = False):
        self.theta = np.zeros(dim)
        self.learning_rate = learning_rate
        self.gamma = gamma
        self.reward_scale = reward_scale  # returns of +-200 would swamp a linear policy's logits
        self.average = average  # the batch's mean gradient over episodes, not their sum

    def probabilities(self, features: np.ndarray) -> np.ndarray:
        return _softmax(features @ self.theta)

    def act(self, features: np.ndarray, rng: np.random.Generator) -> int:
        return int(rng.choice(len(features), p=self.probabilities(features)))

    def score(self, features: np.ndarray, chosen: int) -> np.ndarray:
        """grad_theta log pi(chosen | s)."""
        return features[chosen] - self.probabilities(features) @ features

    def returns(self, episode: Episode) -> np.ndarray:
        total, out = 0.0, []
        for step in reversed(episode.steps):
            total = step.reward * self.reward_scale + self.gamma * total
            out.append(total)
        return np.array(out[::-1])

    def update(self, episodes: list[Episode]) -> float:
        """One REINFORCE step over a batch of episodes; returns the batch's mean return."""
        returns = [self.returns(e) for e in episodes if e.steps]
        if not returns:
            return 0.0
        baseline = float(np.mean(np.concatenate(returns)))
        gradient = np.zeros_like(self.theta)
        for episode, episode_returns in zip((e for e in episodes if e.steps), returns):
            for step, ret in zip(episode.steps, episode_returns):
                gradient += (ret - baseline) * self.score(step.action_features, step.chosen)
        if self.average:
            gradient /= len(returns)
        self.theta += self.learning_rate * gradient
        return float(np.mean([r[0] for r in returns])) / self.reward_scale

    # -- persistence: .npz, no pickle ----------------------------------------
    def arrays(self) -> dict[str, np.ndarray]:
        return {"theta": self.theta, "features": np.array(FEATURE_NAMES, dtype=str),
                "hyper": np.array([self.learning_rate, self.gamma, self.reward_scale])}

    def content_hash(self) -> str:
        return content_hash(self.arrays())

    def save(self, path: Path) -> None:
        save_npz(path, self.arrays())

    @staticmethod
    def validate(arrays: dict[str, np.ndarray]) -> None:
        """Refuse (ArtifactError) arrays that are no policy of this code: theta over FEATURE_NAMES,
        a positive learning rate and reward scale, gamma in [0, 1]."""
        features = require(arrays, "features", TEXT, (None,))
        check(tuple(features.tolist()) == FEATURE_NAMES,
              f"policy features {features.tolist()[:8]} are not {FEATURE_NAMES[:8]} (another opal version?)")
        require(arrays, "theta", FLOAT, (DIM,))
        learning_rate, gamma, reward_scale = require(arrays, "hyper", FLOAT, (3,)).tolist()
        check(learning_rate > 0 and reward_scale > 0 and 0 <= gamma <= 1, "hyper: out of range")

    @classmethod
    def load(cls, path: Path) -> "ReinforcePolicy":
        arrays = load_npz(path)
        cls.validate(arrays)
        learning_rate, gamma, reward_scale = arrays["hyper"].tolist()
        policy = cls(DIM, learning_rate, gamma, reward_scale)
        policy.theta = arrays["theta"].copy()
        return policy
