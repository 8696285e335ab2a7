"""services/learners: one registry of the policies' learners, which chapters 5 and 6 choose from."""
from __future__ import annotations

import pytest

from services.learners import LEARNERS, make_learner
from services.learners.actor_critic import ActorCritic, QActorCritic
from services.skills.hierarchy.hierarchical_learned import LEVEL_LEARNERS, LevelLearner
from services.simulator.experiments.oal_policy import VALUE_LEARNERS, LearnedPolicy


def test_each_chapters_learners_are_the_registrys():
    assert {name for name, _ in VALUE_LEARNERS.values()} | {name for name, _ in LEVEL_LEARNERS.values()} \
        <= set(LEARNERS)
    assert isinstance(LearnedPolicy(learner="a3c").learner, ActorCritic)
    assert LearnedPolicy(learner="a3c", learning_rate=0.2).learner.actor_rate == 0.2  # the actor takes the policy's rate
    assert isinstance(LevelLearner("a3c", 5, seed=1).learner, QActorCritic)


def test_an_unknown_learner_is_refused_by_name():
    with pytest.raises(ValueError, match="choose from linear-q, ktdq"):
        make_learner("sarsa", 3)
    with pytest.raises(ValueError, match="unknown learner 'sarsa'"):
        LearnedPolicy(learner="sarsa")
    with pytest.raises(ValueError, match="use one of q, a3c"):
        LevelLearner("sarsa", 5)
