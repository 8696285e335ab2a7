"""The dialog policies' learners (thesis section 2.7), one registry by name. Chapters 5 and 6 pick
theirs from it, with their own settings (services/simulator/experiments/oal_policy.py,
services/skills/hierarchy/hierarchical_learned.py); REINFORCE over chapter 5's features lives
with them, in services/skills/objects/reinforce.py."""
from __future__ import annotations

from services.learners.actor_critic import ActorCritic, QActorCritic
from services.learners.ktdq import KTDQ
from services.learners.neural_q import NeuralQ
from services.learners.q_learning import QLearning

LEARNERS = {
    "linear-q": QLearning,  # Q-learning, linear in phi(s, a) (section 2.7.4)
    "ktdq": KTDQ,  # KTD-Q, Kalman temporal differences (section 2.7.6)
    "linear-actor-critic": ActorCritic,  # softmax actor, linear critic (section 2.7.5)
    "neural-q": NeuralQ,  # Q-learning with a small network (section 2.7.4; chapter 6)
    "neural-actor-critic": QActorCritic,  # actor-critic with a Q network as critic (section 2.7.5; chapter 6's A3C)
}


def make_learner(name: str, dim: int, **settings):
    """The learner `name` over dim-dimensional features."""
    if name not in LEARNERS:
        raise ValueError(f"unknown learner {name!r}; choose from {', '.join(LEARNERS)}")
    return LEARNERS[name](dim, **settings)
