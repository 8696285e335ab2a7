"""services/skills/objects/classifiers.py: per-predicate SVMs, C(p), kappa(p, o), the guess scores, persistence."""
from __future__ import annotations

import numpy as np
import pytest

from services.skills.objects import classifiers
from services.skills.objects.classifiers import (MIN_PER_CLASS, ClassifierBank, PredicateModel, Usage, fit_labels,
                                            fit_predicate)


def blobs(n_per_class=20, dim=4, distance=10.0, seed=0):
    rng = np.random.default_rng(seed)
    centre = np.zeros(dim)
    centre[0] = distance / 2
    X = np.vstack([rng.normal(centre, 1.0, (n_per_class, dim)), rng.normal(-centre, 1.0, (n_per_class, dim))])
    y = np.array([1] * n_per_class + [0] * n_per_class)
    return X, y


def test_too_few_labels_per_class_gives_no_classifier():
    X, y = blobs()
    few = np.r_[np.flatnonzero(y == 1)[:MIN_PER_CLASS - 1], np.flatnonzero(y == 0)]
    model = fit_predicate("red", X[few], y[few])
    assert not model.has_classifier and model.kappa == 0.0
    assert (model.positives, model.negatives) == (MIN_PER_CLASS - 1, 20)
    assert not fit_predicate("red", X[:0], y[:0]).has_classifier


def test_minimum_labels_give_a_classifier():
    X, y = blobs()
    idx = np.r_[np.flatnonzero(y == 1)[:MIN_PER_CLASS], np.flatnonzero(y == 0)[:MIN_PER_CLASS]]
    assert fit_predicate("red", X[idx], y[idx]).has_classifier


def test_separable_data_gives_kappa_near_one():
    X, y = blobs()
    model = fit_predicate("red", X, y)
    assert model.has_classifier and model.weights.shape == (4,)
    assert model.kappa > 0.9
    bank = ClassifierBank({"red": model}, 4)
    assert np.array_equal(bank.predict("red", X), np.where(y == 1, 1, -1))


def test_random_labels_give_kappa_near_zero():
    kappas = []
    for seed in range(5):
        rng = np.random.default_rng(seed)
        X = rng.normal(size=(40, 4))
        y = rng.permutation(np.r_[np.ones(20), np.zeros(20)]).astype(int)
        kappas.append(fit_predicate("red", X, y, seed=seed).kappa)
    assert all(k >= 0.0 for k in kappas)
    assert np.mean(kappas) < 0.25


def test_negative_agreement_is_clipped_to_zero(monkeypatch):
    monkeypatch.setattr(classifiers, "cohen_kappa_score", lambda y, pred: -0.4)
    X, y = blobs()
    model = fit_predicate("red", X, y)
    assert model.has_classifier and model.kappa == 0.0


def hand_bank() -> ClassifierBank:
    return ClassifierBank({
        "red": single("red", 0.5, [1.0, 0.0], -0.5),
        "mug": single("mug", 0.25, [0.0, 1.0], 0.0),
        "new": PredicateModel("new", 1, 0),  # too few labels: no classifier
        "chance": single("chance", 0.0, [-3.0, -3.0], 0.0),
    }, dim=2)


def single(predicate, kappa, weights, bias) -> PredicateModel:
    """A classifier with one context, so m(p, o) is the clipped SVM margin."""
    return PredicateModel(predicate, 5, 5, kappa=kappa, weights=np.array(weights), biases=np.array([bias]),
                          context_kappa=np.array([1.0]))


OBJECTS = np.array([[1.0, 1.0], [1.0, -1.0], [0.0, 1.0], [0.0, -1.0]])


def test_predict_is_the_sign_of_the_margin():
    bank = hand_bank()
    assert bank.predict("red", OBJECTS).tolist() == [1, 1, -1, -1]
    assert bank.predict("mug", OBJECTS).tolist() == [1, -1, 1, -1]
    assert set(bank.predict("unheard", OBJECTS).tolist()) <= {-1, 1}


def test_confidence_is_kappa_times_clipped_margin():
    bank = hand_bank()
    X = np.array([[0.6, 0.0], [1.0, 0.0], [-3.0, 0.0], [2.0, 9.0]])  # red margins 0.1, 0.5, -3.5, 1.5
    assert bank.confidence("red", X) == pytest.approx([0.05, 0.25, 0.5, 0.5])
    assert bank.confidence("new", X).tolist() == [0.0] * 4
    assert bank.confidence("unheard", X).tolist() == [0.0] * 4


def test_fitted_confidence_is_bounded_and_lower_near_the_boundary():
    X, y = blobs(distance=6.0)
    bank = ClassifierBank({"red": fit_predicate("red", X, y)}, 4)
    kappa = bank.kappa("red")
    confidence = bank.confidence("red", X)
    assert np.all(confidence >= 0) and np.all(confidence <= kappa + 1e-12)
    vote = bank.decision_function("red", X)
    assert np.all(np.abs(vote) <= 1.0)
    assert confidence == pytest.approx(kappa * np.abs(vote))
    far, near = np.zeros((1, 4)), np.zeros((1, 4))
    far[0, 0] = 3.0  # a blob centre
    near[0, 0] = -bank.models["red"].biases[0] / bank.models["red"].weights[0]  # on the boundary along axis 0
    assert bank.confidence("red", near)[0] < 0.05 < bank.confidence("red", far)[0]


def test_scores_sum_decisions_weighted_by_kappa():
    bank = hand_bank()
    scores = bank.scores(["red", "mug", "new", "chance", "unheard"], OBJECTS)
    # red: 0.5 * [1, 1, -1, -1]; mug: 0.25 * [1, -1, 1, -1]; the rest have C(p) = 0
    assert scores == pytest.approx([0.75, 0.25, -0.25, -0.75])
    assert int(np.argmax(scores)) == 0
    assert bank.scores(["new", "chance", "unheard"], OBJECTS).tolist() == [0.0] * 4
    assert int(np.argmax(bank.scores(["mug"], OBJECTS[1:]))) == 1  # object [0, 1]


def test_save_load_round_trip_without_pickle(tmp_path):
    X, y = blobs()
    bank = ClassifierBank({"red": fit_predicate("red", X, y), "new": PredicateModel("new", 1, 0)}, 4)
    path = tmp_path / "model.npz"
    bank.save(path)
    assert [p.name for p in tmp_path.iterdir()] == ["model.npz"]  # no temporary file left
    with np.load(path, allow_pickle=False) as data:
        assert sorted(data["predicates"].tolist()) == ["new", "red"]
    loaded = ClassifierBank.load(path)
    assert loaded.dim == 4 and sorted(loaded.predicates) == ["new", "red"]
    red, original = loaded.models["red"], bank.models["red"]
    assert (red.positives, red.negatives, red.kappa) == (original.positives, original.negatives, original.kappa)
    assert np.array_equal(red.weights, original.weights) and np.array_equal(red.biases, original.biases)
    assert np.array_equal(red.context_kappa, original.context_kappa)
    assert not loaded.models["new"].has_classifier
    assert np.array_equal(loaded.predict("red", X), bank.predict("red", X))
    assert loaded.content_hash() == bank.content_hash()


def test_fit_labels_remembers_the_labelled_objects_and_usage_survives_a_round_trip(tmp_path):
    X, y = blobs()
    labels = {int(o): bool(y[o]) for o in (0, 3, 5, 21, 22, 30)}
    model = fit_labels("red", labels, X)
    assert model.has_classifier and model.labeled.tolist() == [0, 3, 5, 21, 22, 30]
    bank = ClassifierBank({"red": model, "new": PredicateModel("new", 0, 0)}, 4,
                          usage={"red": Usage(dialogs=4, successes=3)}, dialogs=10)
    bank.save(tmp_path / "model.npz")
    loaded = ClassifierBank.load(tmp_path / "model.npz")
    assert loaded.models["red"].labeled.tolist() == [0, 3, 5, 21, 22, 30] and not len(loaded.models["new"].labeled)
    assert loaded.usage == {"red": Usage(4, 3)} and loaded.dialogs == 10
    assert loaded.content_hash() == bank.content_hash()
    bank.usage["red"] = Usage(5, 3)
    assert bank.content_hash() != loaded.content_hash()


def test_a_model_file_without_labelled_objects_or_usage_still_loads(tmp_path):
    X, y = blobs()
    arrays = ClassifierBank({"red": fit_predicate("red", X, y)}, 4).arrays()
    older = {k: v for k, v in arrays.items() if k not in ("labeled", "labeled_counts", "usage", "dialogs")}
    np.savez(tmp_path / "old.npz", **older)
    loaded = ClassifierBank.load(tmp_path / "old.npz")
    assert loaded.models["red"].has_classifier and loaded.usage == {} and loaded.dialogs == 0


def test_content_hash_changes_with_weights_and_bias():
    bank = hand_bank()
    before = bank.content_hash()
    assert hand_bank().content_hash() == before
    bank.models["red"].weights = np.array([1.0, 0.001])
    assert bank.content_hash() != before
    other = hand_bank()
    other.models["mug"].biases = np.array([0.1])
    assert other.content_hash() != before


def test_contexts_are_weighted_by_their_kappa():
    """An informative context and a noise context: the vote follows the informative one."""
    X, y = blobs(dim=2)
    noise = np.random.default_rng(3).normal(size=(len(X), 3))
    contexts = {"visual": (0, 2), "haptic": (2, 5)}
    model = fit_predicate("red", np.hstack([X, noise]), y, contexts)
    informative, noisy = model.context_kappa
    assert informative > 0.9 and noisy < informative
    bank = ClassifierBank({"red": model}, 5, contexts)
    assert bank.context_margins("red", np.hstack([X, noise])).shape == (len(X), 2)
    assert np.array_equal(bank.predict("red", np.hstack([X, noise])), np.where(y == 1, 1, -1))
    loaded_path_free = ClassifierBank(dict(bank.models), 5, contexts)
    assert loaded_path_free.content_hash() == bank.content_hash()


def test_chapter_5_confidence_is_f1_of_cross_validated_decisions():
    X, y = blobs()
    assert fit_predicate("red", X, y, confidence="f1").kappa > 0.9
    rng = np.random.default_rng(4)
    noise = rng.normal(size=(40, 4))
    labels = rng.permutation(np.r_[np.ones(20), np.zeros(20)]).astype(int)
    kappa, f1 = (fit_predicate("red", noise, labels, confidence=c).kappa for c in ("kappa", "f1"))
    assert kappa < 0.3 and 0.0 <= f1 <= 1.0  # F1 is not chance-corrected: near 0.5 for random labels
    with pytest.raises(ValueError, match="unknown confidence"):
        fit_predicate("red", X, y, confidence="accuracy")


def test_the_direct_libsvm_fit_and_folds_are_sklearns():
    """linear_svm and stratified_folds skip sklearn's per-call checks; they must give its results."""
    from sklearn.model_selection import StratifiedKFold
    from sklearn.svm import SVC

    from services.skills.objects.classifiers import linear_svm, stratified_folds
    rng = np.random.default_rng(3)
    for trial in range(6):
        n = int(rng.integers(6, 60))
        X, y = rng.normal(size=(n, 5)), (rng.random(n) < 0.3).astype(int)
        y[:2], y[2:4] = trial % 2, 1 - trial % 2  # both classes, either first
        svm = SVC(kernel="linear", C=1.0, class_weight="balanced").fit(X, y)
        w, b = linear_svm(X, y)
        assert w == pytest.approx(svm.coef_[0]) and b == pytest.approx(svm.intercept_[0])
        splits = min(3, int(y.sum()), int(len(y) - y.sum()))
        theirs = StratifiedKFold(n_splits=splits, shuffle=True, random_state=trial).split(X, y)
        for (fit_on, held), (their_fit, their_held) in zip(stratified_folds(y, splits, trial), theirs, strict=True):
            assert fit_on.tolist() == their_fit.tolist() and held.tolist() == their_held.tolist()
