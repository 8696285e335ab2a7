"""Chapter 8's clarification candidates from the joint space (section 8.3.2), pure functions
over arrays.

A word is a candidate clarification if it lies closer than a threshold to at least one
candidate image. Two thresholds (our reading of section 8.3.2):
  max-in-context  the largest distance from a word of the description to its closest
                  candidate image: words at least as close to some candidate as the
                  description's own words are;
  average         the mean distance between images and their own words in the
                  pretraining data (`average_positive_distance`).
Each candidate is scored by J(q), the expected drop in the belief's entropy
(information_gain.py, with p(w, i) as the probability of "yes").
"""
from __future__ import annotations

import numpy as np

from services.search.information_gain import information_gain

THRESHOLDS = ("max-in-context", "average")


def average_positive_distance(distances: np.ndarray, labels: np.ndarray) -> float:
    """Mean d(i, w) over the pairs with labels[i, w] = 1."""
    return float(distances[labels == 1].mean())


def context_threshold(distances: np.ndarray, described: list[int]) -> float:
    """distances: (candidate images, words). max over w in W_d of min over candidates of d(i, w)."""
    return float(distances[:, described].min(axis=0).max()) if described else 0.0


def candidate_words(distances: np.ndarray, threshold: float, excluded: set[int] = frozenset()) -> np.ndarray:
    """Words closer than `threshold` to at least one candidate image (rows), not excluded."""
    close = (distances < threshold).any(axis=0)
    if excluded:
        close[list(excluded)] = False
    return np.flatnonzero(close)


def scored_candidates(belief: np.ndarray, probabilities: np.ndarray, distances: np.ndarray, threshold: float,
                      excluded: set[int] = frozenset()) -> tuple[np.ndarray, np.ndarray]:
    """The candidate words and their J(q). probabilities, distances: (candidate images, words)."""
    words = candidate_words(distances, threshold, excluded)
    return words, information_gain(belief, probabilities[:, words])
