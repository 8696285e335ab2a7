"""services/skills/hierarchy/stages.py: the net's p_w(i) of a dialog's images are computed once per
dialog and model version, not at every turn of every stage (issue 17)."""
from __future__ import annotations

from collections import OrderedDict
from types import SimpleNamespace

import numpy as np

from services.skills.hierarchy.stages import ModelStage


class CountingNet:
    def __init__(self):
        self.calls = 0

    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        self.calls += 1
        return X[:, :2] / 10.0


def stage() -> SimpleNamespace:
    return SimpleNamespace(cached=OrderedDict(), CACHED=ModelStage.CACHED)


def test_a_dialogs_probabilities_are_computed_once_per_model_version():
    features = np.arange(40, dtype=float).reshape(10, 4)
    model = SimpleNamespace(net=CountingNet())
    grounding = stage()
    of = ModelStage.probabilities(grounding, model, {"a.hierarchy": 1}, features)
    first = of([1, 2, 3])
    for _ in range(5):  # the dialog's later turns
        assert np.array_equal(of([1, 2, 3]), first)
    assert model.net.calls == 1 and np.array_equal(first, features[[1, 2, 3], :2] / 10.0)
    of([4, 5])  # another dialog's images
    newer = ModelStage.probabilities(grounding, model, {"a.hierarchy": 2}, features)
    newer([1, 2, 3])  # a new model version: computed again
    assert model.net.calls == 3


def test_the_cache_keeps_only_the_newest_entries():
    features = np.ones((ModelStage.CACHED + 5, 3))
    model = SimpleNamespace(net=CountingNet())
    selection = stage()
    of = ModelStage.probabilities(selection, model, {}, features)
    for image in range(ModelStage.CACHED + 5):
        of([image])
    assert len(selection.cached) == ModelStage.CACHED
    of([0])  # evicted long ago
    assert model.net.calls == ModelStage.CACHED + 6


def test_a_messages_policy_is_a_copy_with_the_dialogs_phase_and_the_shared_networks():
    """decide_hierarchy chooses with `this_turns_policy`: the service's shared model keeps its flags
    and no choice of one dialog's turn is left on it for another's."""
    from services.skills.hierarchy.hierarchical_learned import HierarchicalPolicy, LevelLearner
    from services.skills.hierarchy.hierarchical_static import StaticHierarchySettings
    from services.skills.hierarchy.stages import this_turns_policy
    shared = HierarchicalPolicy(StaticHierarchySettings(), clarification=LevelLearner("q", 4, seed=1),
                                decision=LevelLearner("a3c", 6, seed=2))
    shared.freeze()
    testing, initialising = this_turns_policy(shared, "testing"), this_turns_policy(shared, "initialisation")
    rows = np.ones((3, 4))
    initialising.clarification.choose(rows, 0, np.random.default_rng(0))
    assert initialising.clarification.pending is not None and shared.clarification.pending is None
    assert initialising.imitate and initialising.clarification.training and not testing.clarification.training
    assert not shared.imitate and not shared.clarification.training and shared.active is testing.active is None
    assert testing.decision.learner is shared.decision.learner  # the same network, not a fresh one
