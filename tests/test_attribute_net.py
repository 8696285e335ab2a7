"""services/skills/hierarchy/attribute_net.py: the multilabel attribute classifier of section 6.4.1."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from sklearn.metrics import f1_score

from services.skills.hierarchy.attribute_net import (AttributeNet, AttributeNetSettings, attribute_loss, attribute_metrics,
                                              best_thresholds)


def multilabel(n=600, dim=12, attributes=5, seed=0):
    """Attribute w is present when feature w is above a per-attribute cut (some rare)."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, dim))
    cuts = np.linspace(-0.5, 1.2, attributes)
    Y = (X[:, :attributes] > cuts).astype(int)
    return X, Y


def test_it_learns_a_multilabel_problem_and_the_thresholds_are_chosen_on_validation():
    X, Y = multilabel()
    net = AttributeNet(12, 5, AttributeNetSettings(hidden=32, epochs=40, learning_rate=3e-3))
    losses = net.fit(X[:400], Y[:400])
    assert losses[-1] < losses[0] / 2
    validation = net.calibrate(X[400:500], Y[400:500])
    test = attribute_metrics(net.predict(X[500:]), Y[500:])
    assert validation["mean_f1"] > 0.8 and test["mean_f1"] > 0.75
    assert net.thresholds.shape == (5,) and np.all((0 < net.thresholds) & (net.thresholds < 1))


def test_best_thresholds_maximise_each_attributes_f1_and_skip_attributes_without_positives():
    rng = np.random.default_rng(1)
    p = rng.random((50, 3))
    y = (p + rng.normal(0, 0.3, p.shape) > 0.6).astype(int)
    y[:, 2] = 0
    thresholds = best_thresholds(p, y)
    for w in range(2):
        grid = np.unique(p[:, w])
        best = max(f1_score(y[:, w], p[:, w] >= t) for t in grid)
        assert f1_score(y[:, w], p[:, w] >= thresholds[w]) == pytest.approx(best)
    assert thresholds[2] == 0.5


def test_mean_attribute_f1_is_not_inflated_by_a_constant_predictor():
    """Why designs are compared by mean per-attribute F1: predicting every attribute for every
    image scores well on micro F1 when one attribute is common, but not per attribute."""
    y = np.zeros((100, 4), dtype=int)
    y[:, 0] = 1  # a common attribute
    y[:5, 1:] = 1  # rare ones
    constant = np.ones_like(y)
    assert f1_score(y, constant, average="micro") > 0.4
    assert attribute_metrics(constant, y)["mean_f1"] < 0.35


def test_the_loss_ignores_unknown_labels_and_the_positive_head_sees_only_positives():
    logits = torch.tensor([[2.0, -1.0]], requires_grad=True)
    positive_logits = torch.tensor([[0.5, 3.0]], requires_grad=True)
    labels = torch.tensor([[1.0, 0.0]])
    known = torch.tensor([[True, False]])
    loss = attribute_loss(logits, positive_logits, labels, known, positive_weight=0.9)
    loss.backward()
    assert logits.grad[0, 1] == 0 and positive_logits.grad[0, 1] == 0  # unknown label: no gradient
    expected = 0.1 * torch.nn.functional.softplus(torch.tensor(-2.0)) + 0.9 * torch.nn.functional.softplus(
        torch.tensor(-0.5))
    assert float(loss.detach()) == pytest.approx(float(expected))
    negative = attribute_loss(logits.detach(), positive_logits.detach(), torch.tensor([[0.0, 0.0]]),
                              torch.tensor([[True, True]]), 0.9)
    # no positives: only the BCE term, weighted 1 - lambda
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits.detach(), torch.zeros(1, 2))
    assert float(negative) == pytest.approx(0.1 * float(bce))


def test_partial_fit_moves_the_changed_images_towards_their_new_labels():
    X, Y = multilabel(n=300)
    net = AttributeNet(12, 5, AttributeNetSettings(hidden=32, epochs=20, learning_rate=3e-3))
    net.fit(X, Y)
    changed = np.flatnonzero(Y[:, 4] == 0)[:40]
    flipped = Y[changed].copy()
    flipped[:, 4] = 1  # the users say attribute 4 applies to these
    known = np.zeros_like(flipped, dtype=bool)
    known[:, 4] = True
    before = net.predict_proba(X[changed])[:, 4].mean()
    for _ in range(5):
        net.partial_fit(X[changed], flipped, known)
    assert net.predict_proba(X[changed])[:, 4].mean() > before + 0.1


def test_save_and_load_a_state_dict_without_pickle(tmp_path):
    X, Y = multilabel(n=200)
    net = AttributeNet(12, 5, AttributeNetSettings(hidden=16, epochs=3))
    net.fit(X, Y)
    net.calibrate(X[:100], Y[:100])
    net.save(tmp_path / "model.pt")
    loaded = AttributeNet.load(tmp_path / "model.pt")
    assert np.allclose(loaded.predict_proba(X), net.predict_proba(X))
    assert np.array_equal(loaded.thresholds, net.thresholds) and [p.name for p in tmp_path.iterdir()] == ["model.pt"]
    torch.save({"psi.0.weight": object()}, tmp_path / "evil.pt")  # not plain tensors
    with pytest.raises(Exception):
        AttributeNet.load(tmp_path / "evil.pt")


def test_metrics_count_only_known_labels():
    y = np.array([[1, 0], [0, 1], [1, 1]])
    d = np.array([[1, 1], [0, 1], [0, 1]])
    known = np.array([[True, False], [True, True], [False, True]])
    metrics = attribute_metrics(d, y, known)
    assert metrics["f1"] == pytest.approx([1.0, 1.0])  # the wrong decisions are on unknown labels
    assert attribute_metrics(d, y)["f1"] == pytest.approx([2 / 3, 0.8])
