"""The command dialogs' learned policy (section 3.5): KTD-Q (services/learners/ktdq.py) over the
summary features of Table 3.1, one block of weights per summary act:

  Q(s, a) = θ_a · f(s)        φ(s, a) = e_a ⊗ f(s)

Reward: +`success` for executing the user's goal, -`success` for a wrong one or a user who gives
up, -1 per turn. Before any dialog the policy imitates the static one: θ is the ridge
regression of the static policy's Monte-Carlo returns on φ(s, a_static), with every other act
at the same state `margin` lower, so that argmax_a Q picks the static act where the features
allow it. KTD-Q then refines θ from the transitions of logged dialogs.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from schemas.messages import CommandStep
from services.models.artifacts import FLOAT, check, content_hash, load_npz, require, save_npz
from services.skills.commands.command_summary import DIM, SUMMARY_ACTS
from services.learners.ktdq import KTDQ

SUCCESS_REWARD = 20.0
TURN_REWARD = -1.0


@dataclass
class Step:
    """One system turn of a logged dialog: the summary features, the act index, the reward."""

    state: np.ndarray
    act: int
    reward: float


def episode(steps: list[CommandStep], success: bool) -> list[Step]:
    """A logged dialog's rewards: -1 per turn, and +-`success` at its end (a wrong execution and
    a user who gave up both count as failure)."""
    found = [Step(np.array(s.features), s.act, TURN_REWARD) for s in steps]
    if found:
        found[-1].reward += SUCCESS_REWARD if success else -SUCCESS_REWARD
    return found


def rows(state: np.ndarray) -> np.ndarray:
    """φ(s, a) for every summary act a."""
    return np.kron(np.eye(len(SUMMARY_ACTS)), state)


def returns(episode: list[Step], gamma: float) -> np.ndarray:
    total, found = 0.0, []
    for step in reversed(episode):
        total = step.reward + gamma * total
        found.append(total)
    return np.array(found[::-1])


class CommandPolicy:
    def __init__(self, gamma: float = 0.95, epsilon: float = 0.1, prior_variance: float = 1.0,
                 process_noise: float = 1e-4, observation_noise: float = 4.0):
        self.learner = KTDQ(DIM * len(SUMMARY_ACTS), gamma=gamma, prior_variance=prior_variance,
                            process_noise=process_noise, observation_noise=observation_noise, epsilon=epsilon)

    def values(self, state: np.ndarray) -> np.ndarray:
        return self.learner.values(rows(state))

    def choose(self, state: np.ndarray, rng: np.random.Generator, explore: bool) -> str:
        if explore:
            return SUMMARY_ACTS[self.learner.act(rows(state), rng)]
        return SUMMARY_ACTS[int(np.argmax(self.values(state)))]

    def imitate(self, episodes: list[list[Step]], margin: float = 5.0, ridge: float = 1e-2) -> float:
        """θ from the static policy's dialogs; returns how often argmax Q agrees with it."""
        X, y = [], []
        for episode in episodes:
            for step, value in zip(episode, returns(episode, self.learner.gamma)):
                features = rows(step.state)
                for a in range(len(SUMMARY_ACTS)):
                    X.append(features[a])
                    y.append(value if a == step.act else value - margin)
        X, y = np.array(X), np.array(y)
        self.learner.theta = np.linalg.solve(X.T @ X + ridge * np.eye(X.shape[1]), X.T @ y)
        states = [(step.state, step.act) for episode in episodes for step in episode]
        return float(np.mean([np.argmax(self.values(s)) == a for s, a in states]))

    def learn(self, episodes: list[list[Step]]) -> float:
        """One KTD-Q pass over the transitions; returns the mean absolute innovation."""
        innovations = []
        for episode in episodes:
            for n, step in enumerate(episode):
                following = rows(episode[n + 1].state) if n + 1 < len(episode) else None
                innovations.append(self.learner.update(rows(step.state)[step.act], step.reward, following))
        return float(np.mean(np.abs(innovations))) if innovations else 0.0

    def arrays(self) -> dict[str, np.ndarray]:
        return {"theta": self.learner.theta, "P": self.learner.P}

    def content_hash(self) -> str:
        return content_hash(self.arrays())

    def save(self, path: Path | str) -> None:
        save_npz(Path(path), self.arrays())

    @staticmethod
    def validate(arrays: dict[str, np.ndarray]) -> None:
        """Refuse (ArtifactError) arrays that are no KTD-Q policy: theta over every summary act's
        features and a symmetric covariance P of the same size."""
        dim = DIM * len(SUMMARY_ACTS)
        require(arrays, "theta", FLOAT, (dim,))
        covariance = require(arrays, "P", FLOAT, (dim, dim))
        check(np.allclose(covariance, covariance.T), "P: not symmetric")

    @classmethod
    def load(cls, path: Path | str) -> CommandPolicy:
        arrays = load_npz(Path(path))
        cls.validate(arrays)
        policy = cls()
        policy.learner.theta, policy.learner.P = arrays["theta"], arrays["P"]
        return policy
