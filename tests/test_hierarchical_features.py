"""services/skills/hierarchy/hierarchical_features.py: the features of sections 6.4.6-6.4.8."""
from __future__ import annotations

import numpy as np
import pytest

from services.skills.hierarchy.hierarchical_features import (AL_FEATURES, CLARIFICATION_FEATURES, DECISION_FEATURES,
                                                      al_feature_rows, belief_summary, clarification_features,
                                                      decision_features, reduced_al_queries)
from services.search.information_gain import information_gain


def test_belief_summary_of_one_belief_and_of_several():
    b = np.array([0.5, 0.3, 0.2])
    summary = belief_summary(b)
    assert summary == pytest.approx([-(b * np.log(b)).sum(), 0.5, 0.3, 0.2, 0.5 - 1 / 3])
    several = belief_summary(np.column_stack([b, b[::-1]]))
    assert several.shape == (5, 2) and several[:, 1] == pytest.approx(summary)


def test_clarification_features_hold_the_belief_after_each_answer_and_the_gain():
    rng = np.random.default_rng(0)
    belief = rng.dirichlet(np.ones(6))
    p = rng.uniform(0.1, 0.9, (6, 3))
    f1 = np.array([0.2, 0.5, 0.0])
    rows = clarification_features(belief, p, f1)
    assert rows.shape == (3, len(CLARIFICATION_FEATURES))
    names = list(CLARIFICATION_FEATURES)
    yes = belief * p[:, 1] / (belief * p[:, 1]).sum()
    assert rows[1, names.index("yes_top")] == pytest.approx(yes.max())
    assert rows[:, names.index("gain")] == pytest.approx(information_gain(belief, p))
    assert rows[:, names.index("f1")] == pytest.approx(f1) and np.allclose(rows[:, 0], rows[0, 0])


def test_the_reduced_al_space_has_an_example_and_the_most_uncertain_label_query_per_attribute():
    p = np.array([[0.5, 0.9], [0.45, 0.1], [0.9, 0.6]])
    is_label, attributes, images = reduced_al_queries(p, asked=set())
    assert list(zip(is_label, attributes, images)) == [(False, 0, -1), (False, 1, -1), (True, 0, 0), (True, 1, 2)]
    is_label, attributes, images = reduced_al_queries(p, asked={("example", 1), ("label", 0, 0), ("label", 1, 2)})
    assert list(zip(is_label, attributes, images)) == [(False, 0, -1), (True, 0, 1), (True, 1, 0)]
    everything = {("example", 0)} | {("label", 0, i) for i in range(3)}
    assert list(zip(*reduced_al_queries(p[:, :1], everything))) == []


def test_al_and_decision_features():
    f1, usage, success = np.array([0.4, 0.0]), np.array([0.25, 0.0]), np.array([0.5, 0.0])
    rows = al_feature_rows(np.array([True, False]), np.array([0, 1]), f1, usage, success, described={1},
                           uncertainty=np.array([0.3, 0.4]), density=np.array([0.3, 0.3]),
                           unlabeled=np.array([0.9, 0.9]))
    assert rows.shape == (2, len(AL_FEATURES))
    assert rows[0] == pytest.approx([1, 0, 0.4, 0.25, 0.5, 1, 0.3, 0.3, 0.9])
    assert rows[1] == pytest.approx([0, 1, 0, 0, 0, 0, 0, 0, 0])  # an example query on the described attribute
    decision = decision_features(belief_summary(np.array([0.7, 0.3])), 0.2, 0.1, 0.5, 0.4, 0.45, turn=5, max_turns=20)
    assert len(decision) == len(DECISION_FEATURES) and decision[-1] == 0.25 and decision[1] == 0.7
