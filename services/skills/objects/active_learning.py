"""Opportunistic active-learning queries (chapter 4, section 4.3).

Label query (Eq. 4.1): for each predicate p, the training object the classifier is least
sure of, o_min(p) = argmin_{o in active training set} kappa(p, o); the predicate is then
sampled with probability  P(p) proportional to 1 - kappa(p, o_min(p)).
Example query: a predicate chosen uniformly among those with too little data for a
classifier. A query is on-topic when its predicate is in the current description.
Pure functions over arrays, in the style of baal's heuristics.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class QueryCandidate:
    kind: str  # "label" | "example"
    predicate: str
    probability: float
    on_topic: bool
    object_id: int | None = None


def least_confident(confidence: np.ndarray, rng: np.random.Generator) -> int:
    """o_min: index of the lowest kappa(p, o); ties broken at random (all-zero for new predicates)."""
    lowest = np.flatnonzero(confidence == confidence.min())
    return int(rng.choice(lowest))


def label_query_distribution(confidences: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """confidences: (predicates, training objects) of kappa(p, o), +inf where not askable.

    Returns o_min index per predicate and P(p) (Eq. 4.1); predicates with nothing askable get 0.
    """
    o_min = np.array([least_confident(row, rng) for row in confidences], dtype=int)
    lowest = confidences[np.arange(len(confidences)), o_min]
    weights = np.where(np.isfinite(lowest), 1.0 - np.clip(lowest, 0.0, 1.0), 0.0)
    if weights.sum() == 0:  # every classifier perfectly confident: fall back to uniform over askable
        weights = np.isfinite(lowest).astype(float)
    total = weights.sum()
    return o_min, (weights / total if total > 0 else weights)


def label_queries(predicates: list[str], confidences: np.ndarray, train_objects: list[int],
                  asked: set[tuple[str, int]], description: list[str],
                  rng: np.random.Generator) -> list[QueryCandidate]:
    if not predicates or not train_objects:
        return []
    masked = np.array(confidences, dtype=float).reshape(len(predicates), len(train_objects))
    for i, predicate in enumerate(predicates):
        for j, obj in enumerate(train_objects):
            if (predicate, obj) in asked:
                masked[i, j] = np.inf
    o_min, probability = label_query_distribution(masked, rng)
    return [QueryCandidate("label", p, float(probability[i]), p in description, train_objects[o_min[i]])
            for i, p in enumerate(predicates) if probability[i] > 0]


def example_queries(predicates: list[str], has_classifier: list[bool], already_asked: set[str],
                    description: list[str]) -> list[QueryCandidate]:
    """Uniform over predicates without enough data (no classifier yet) not asked in this dialog."""
    lacking = [p for p, has in zip(predicates, has_classifier) if not has and p not in already_asked]
    return [QueryCandidate("example", p, 1.0 / len(lacking), p in description) for p in lacking]
