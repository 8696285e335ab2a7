"""services/grounding/service.py ground(): scores, the guess, and the per-predicate facts that
selection and a learned policy use (section 5.4.6)."""
from __future__ import annotations

import numpy as np
import pytest

from schemas.messages import DialogState, Understanding
from services.skills.objects.classifiers import ClassifierBank, PredicateModel, Usage, fit_labels
from services.skills.objects.stages import ground
from services.search.neighbours import NEIGHBOURS, ObjectIndex


@pytest.fixture(scope="module")
def world():
    """Objects on a line in 2-d: "red" is x > 0, "big" is y > 0."""
    rng = np.random.default_rng(0)
    features = rng.normal(size=(60, 2))
    red = {o: bool(features[o, 0] > 0) for o in range(0, 40, 2)}
    big = {o: bool(features[o, 1] > 0) for o in range(0, 40, 3)}
    bank = ClassifierBank({"red": fit_labels("red", red, features), "big": fit_labels("big", big, features),
                           "new": PredicateModel("new", 0, 0)}, 2, usage={"red": Usage(4, 1)}, dialogs=8)
    return features, bank


def grounding_of(world, description, index=True, train_objects=(50, 51, 52)):
    features, bank = world
    state = DialogState(session="s", agent="a", round=0, training=True, test_objects=[40, 41, 42, 43],
                        train_objects=list(train_objects), description=description)
    understanding = Understanding(state=state, intent="describe", predicates=description)
    return ground(understanding, bank, features, {}, ObjectIndex(features) if index else None)


def test_votes_count_decisions_unweighted(world):
    features, bank = world
    grounding = grounding_of(world, ["red", "big", "unheard"])
    test = features[[40, 41, 42, 43]]
    assert grounding.votes == pytest.approx(bank.predict("red", test) + bank.predict("big", test))
    assert grounding.scores == pytest.approx(bank.scores(["red", "big"], test))
    agree = np.argmax(bank.decision_function("red", test)) == np.argmax(bank.decision_function("big", test))
    assert grounding.top_two_agree == bool(agree)
    assert not grounding_of(world, ["red"]).top_two_agree  # one classifier cannot agree with another


def test_predicate_facts_margin_usage_and_novelty(world):
    features, bank = world
    infos = {info.predicate: info for info in grounding_of(world, ["red", "blue"]).predicates}
    train = features[[50, 51, 52]]
    assert infos["red"].train_margin == pytest.approx(bank.decision_function("red", train), abs=1e-6)
    assert (infos["red"].dialog_fraction, infos["red"].dialog_success) == (0.5, 0.25)
    assert not infos["red"].new and not infos["big"].new
    assert infos["blue"].new and infos["blue"].train_margin == [0.0] * 3  # heard only now, no classifier
    assert infos["new"].new  # a predicate heard before without labels or dialogs is still new


def test_which_training_objects_each_predicate_has_a_label_for(world):
    """What chapter 4's thesis protocol keeps label queries off (red labels even objects, big every third)."""
    infos = {info.predicate: info for info in grounding_of(world, ["blue"], train_objects=(0, 1, 3)).predicates}
    assert infos["red"].train_labeled == [True, False, False]
    assert infos["big"].train_labeled == [True, False, True]
    assert infos["blue"].train_labeled == infos["new"].train_labeled == [False] * 3


def test_neighbourhood_features_from_the_index(world):
    features, bank = world
    grounding = grounding_of(world, ["red"])
    index = ObjectIndex(features)
    assert grounding.train_density == pytest.approx(index.density([50, 51, 52]), abs=1e-6)
    labeled = bank.models["red"].labeled
    infos = {info.predicate: info for info in grounding.predicates}
    expected = [np.mean([n not in set(labeled.tolist()) for n in row])
                for row in index.neighbours([50, 51, 52], NEIGHBOURS)]
    assert infos["red"].train_unlabeled == pytest.approx(expected)
    assert infos["new"].train_unlabeled == [1.0] * 3
    without = grounding_of(world, ["red"], index=False)
    assert without.train_density == [0.0] * 3 and without.predicates[0].train_unlabeled == [0.0] * 3
