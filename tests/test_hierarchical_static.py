"""services/skills/hierarchy/hierarchical_static.py: chapter 6's static hierarchical policy and oracle."""
from __future__ import annotations

import numpy as np

from services.skills.hierarchy.attribute_belief import log_belief
from services.skills.hierarchy.hierarchical_static import (Action, StaticHierarchySettings, active_learning_query,
                                                 best_clarification, oracle_clarification, static_decision)


def test_the_clarification_is_the_best_gain_among_attributes_with_f1_ties_by_f1():
    gains = np.array([0.9, 0.5, 0.5, 0.7])
    f1 = np.array([0.0, 0.3, 0.6, 0.2])
    assert best_clarification(gains, f1, asked=set()) == 3  # attribute 0 has no usable classifier
    assert best_clarification(gains, f1, asked={3}) == 2  # a tie in J, broken by F1
    assert best_clarification(gains, f1, asked={1, 2, 3}) is None


def test_active_learning_asks_about_the_most_uncertain_pair_or_an_example():
    p = np.array([[0.9, 0.45], [0.52, 0.1]])
    always_label = active_learning_query(p, set(), np.random.default_rng(0), label_probability=1.0)
    assert always_label == Action("label", attribute=0, image=1)  # |0.52 - 0.5| is the smallest
    assert active_learning_query(p, {("label", 0, 1)}, np.random.default_rng(0), 1.0) == Action("label", 1, 0)
    examples = {active_learning_query(p, {("example", 1)}, np.random.default_rng(s), 0.0) for s in range(10)}
    assert examples == {Action("example", 0)}  # never an example query already asked


def test_the_decision_clarifies_while_it_pays_then_asks_then_guesses():
    settings = StaticHierarchySettings(min_gain=0.05, confident=0.6, max_clarifications=2, length=6)
    unsure, sure = 0.4, 0.8  # the top belief
    assert static_decision(unsure, 0.3, clarifications=0, turn=0, settings=settings) == "clarify"
    assert static_decision(unsure, 0.01, 0, 1, settings) == "active"  # J below the minimum
    assert static_decision(sure, 0.3, 0, 1, settings) == "active"  # confident enough
    assert static_decision(unsure, 0.3, 2, 2, settings) == "active"  # enough clarifications
    assert static_decision(unsure, 0.3, 0, 6, settings) == "guess"
    assert static_decision(unsure, None, 0, 3, settings) == "active"


def test_the_oracle_picks_the_clarification_that_raises_the_target_most():
    p = np.array([[0.9, 0.5, 0.2], [0.9, 0.5, 0.8], [0.1, 0.5, 0.8]])
    truth = np.array([1, 1, 0])  # the target (image 0) has attributes 0 and 1, not 2
    chosen = oracle_clarification(p, target=0, described=[], confirmed=[], denied=[], candidates=[0, 1, 2],
                                  truth=truth)
    raised = {w: log_belief(p, [], [w] if truth[w] else [], [] if truth[w] else [w])[0] for w in range(3)}
    assert chosen == max(raised, key=raised.get) == 2  # "no" to 2 keeps image 0 and mostly rules out 1 and 2
