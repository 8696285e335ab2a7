"""Density and unlabeled-neighbour features (section 5.4.6) on clustered data."""
from __future__ import annotations

import numpy as np
import pytest

from services.search.neighbours import ObjectIndex, unlabeled_among


def clusters():
    rng = np.random.default_rng(0)
    centres = np.eye(8)[:3] * 10
    X = np.vstack([rng.normal(c, 0.5, (20, 8)) for c in centres] + [rng.normal(np.ones(8) * -10, 0.5, (2, 8))])
    return X  # objects 0-19, 20-39, 40-59: three clusters; 60, 61: two outliers together


def test_density_is_the_mean_cosine_distance_to_every_object():
    X = clusters()
    index = ObjectIndex(X)
    unit = X / np.linalg.norm(X, axis=1, keepdims=True)
    expected = 1 - (unit @ unit.T).mean(axis=1)
    assert index.density([0, 25, 60]) == pytest.approx(expected[[0, 25, 60]], abs=1e-5)
    assert index.density([60])[0] > index.density([0])[0]  # an outlier is far from the rest


def test_neighbours_stay_in_the_cluster_and_exclude_the_object():
    index = ObjectIndex(clusters())
    neighbours = index.neighbours([0, 45], k=5)
    assert neighbours.shape == (2, 5)
    assert 0 not in neighbours[0] and all(n < 20 for n in neighbours[0])
    assert all(40 <= n < 60 for n in neighbours[1])


def test_unlabeled_fraction_counts_neighbours_without_a_label():
    index = ObjectIndex(clusters())
    assert unlabeled_among(index.neighbours([0], 10), labeled=[])[0] == 1.0
    assert unlabeled_among(index.neighbours([0], 10), labeled=list(range(1, 20)))[0] == 0.0
    assert unlabeled_among(index.neighbours([60], 1), labeled=[61])[0] == 0.0
