"""Actor-critic and A3C (section 2.7.5).

Actor:  pi(a | s) = softmax_a theta^T f(s, a)          (as in REINFORCE)
Critic: V(s) = w^T phi(s)
  delta  = r + gamma * V(s') - V(s)                    (r - V(s) at a terminal transition)
  w     <- w + beta * delta * phi(s)                    (critic: TD(0))
  theta <- theta + alpha * delta * grad log pi(a | s)   (actor: the TD error as advantage)
A3C: several workers, each with its own environment, update the same shared parameters
asynchronously (here: threads, each update under a lock so no update is torn).

Chapter 6's A3C (section 6.4.5) is `QActorCritic`: the same actor with a critic network.
"""
from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np

from services.learners.neural_q import NeuralQ


def _softmax(logits: np.ndarray) -> np.ndarray:
    shifted = np.exp(logits - logits.max())
    return shifted / shifted.sum()


class _SoftmaxActor:
    """pi(a | s) = softmax_a theta^T f(s, a); a critic's weights w; updates counted under a lock."""

    def __init__(self, action_dim: int, critic_dim: int, actor_rate: float, critic_rate: float, gamma: float):
        self.theta = np.zeros(action_dim)
        self.w = np.zeros(critic_dim)
        self.actor_rate = actor_rate
        self.critic_rate = critic_rate
        self.gamma = gamma
        self.lock = threading.Lock()
        self.updates = 0

    def probabilities(self, action_features: np.ndarray) -> np.ndarray:
        return _softmax(action_features @ self.theta)

    def act(self, action_features: np.ndarray, rng: np.random.Generator) -> int:
        return int(rng.choice(len(action_features), p=self.probabilities(action_features)))


class ActorCritic(_SoftmaxActor):
    def __init__(self, action_dim: int, state_dim: int, actor_rate: float = 0.05, critic_rate: float = 0.1,
                 gamma: float = 0.95):
        super().__init__(action_dim, state_dim, actor_rate, critic_rate, gamma)

    def value(self, state_features: np.ndarray | None) -> float:
        return 0.0 if state_features is None else float(state_features @ self.w)

    def update(self, state_features: np.ndarray, action_features: np.ndarray, chosen: int, reward: float,
               next_state_features: np.ndarray | None) -> float:
        """One transition (next_state_features None when terminal); returns delta."""
        with self.lock:
            delta = reward + self.gamma * self.value(next_state_features) - self.value(state_features)
            score = action_features[chosen] - self.probabilities(action_features) @ action_features
            self.w += self.critic_rate * delta * state_features
            self.theta += self.actor_rate * delta * score
            self.updates += 1
        return delta


# An environment for A3C: reset() -> state; step(action) -> (reward, next state or None);
# a state is (state features phi(s), action features F(s)).
State = tuple[np.ndarray, np.ndarray]


def a3c(shared: ActorCritic, make_environment: Callable[[int], object], workers: int = 4,
        episodes_per_worker: int = 100, seed: int = 0) -> ActorCritic:
    """Train `shared` with `workers` threads, each on its own environment and random stream."""
    def work(worker: int) -> None:
        rng = np.random.default_rng((seed, worker))
        environment = make_environment(worker)
        for _ in range(episodes_per_worker):
            state = environment.reset()
            while state is not None:
                phi, action_features = state
                chosen = shared.act(action_features, rng)
                reward, following = environment.step(chosen)
                shared.update(phi, action_features, chosen, reward, None if following is None else following[0])
                state = following
    threads = [threading.Thread(target=work, args=(i,)) for i in range(workers)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return shared


class QActorCritic:
    """Chapter 6's A3C (section 6.4.5, l.1096-1106) over one row phi(s, a) per available action:
      actor    pi(a | s) = softmax_a theta^T phi(s, a)                                   (l.1098)
      critic   Q(s, a): a network like the Q-learner's, one hidden layer of 100 (l.1096)
               V(s) = sum_a pi(a | s) Q(s, a)                                            (l.1106)
      A(s, a) = r + gamma * V(s') - V(s)                  (r - V(s) at the end)          (l.1104)
      theta  <- theta + alpha * A(s, a) * grad log pi(a | s),  alpha = 0.01       (l.1102, 1108)
      critic: one SGD step of Q(s, a) towards r + gamma * V(s'), within the critic's `bounds` (NeuralQ)
              ("updated similar to Q-learning",
              l.1100; V(s') rather than max Q(s', .), so that Q and V are those of the actor's policy).
    Transitions are (F(s), a, r, F(s')), F the rows of the actions available (None at the end)."""

    def __init__(self, dim: int, actor_rate: float = 0.01, critic_rate: float = 0.01, gamma: float = 1.0,
                 hidden: int = 100, seed: int = 0):
        self.theta = np.zeros(dim)
        self.critic = NeuralQ(dim, hidden=hidden, learning_rate=critic_rate, gamma=gamma, seed=seed)
        self.actor_rate = actor_rate
        self.gamma = gamma

    def probabilities(self, rows: np.ndarray) -> np.ndarray:
        return _softmax(rows @ self.theta)

    def act(self, rows: np.ndarray, rng: np.random.Generator, greedy: bool = False) -> int:
        """A sample of pi(. | s) in training; its most likely action when greedy (validation and testing, l.1094)."""
        if greedy:
            return int(np.argmax(rows @ self.theta))
        return int(rng.choice(len(rows), p=self.probabilities(rows)))

    def value(self, rows: np.ndarray | None) -> float:
        """V(s) = sum_a pi(a | s) Q(s, a); 0 after the end."""
        if rows is None or len(rows) == 0:
            return 0.0
        return float(self.probabilities(rows) @ self.critic.values(rows))

    def update(self, rows: np.ndarray, chosen: int, reward: float, next_rows: np.ndarray | None) -> float:
        """One transition; returns the advantage A(s, a)."""
        following = self.value(next_rows)
        pi = self.probabilities(rows)
        advantage = reward + self.gamma * following - float(pi @ self.critic.values(rows))  # V(s) = sum pi Q
        self.theta += self.actor_rate * advantage * (rows[chosen] - pi @ rows)  # grad log pi(a | s)
        target = reward if next_rows is None else self.critic.bounded(reward + self.gamma * following)
        self.critic.fit(rows[chosen], target)
        return advantage
