"""Features of the two kinds of action (section 5.4.6), for policies that learn.

Guess-success features: the lowest, highest, second-highest and mean C(p) over the
description's predicates; the highest score among the active test objects and its
differences to the second and to the mean score; the normalised number of turns so far.
Query features: the selection probability, the on-topic flag, C(p), kappa(p, o) of the
asked object, the predicate's label counts and whether it has a classifier.
"""
from __future__ import annotations

import math

import numpy as np

from schemas.messages import Grounding, PredicateInfo
from services.selection.active_learning import QueryCandidate

MAX_TURNS = 20  # turns are normalised by this
GUESS_FEATURES = ("lowest_C", "highest_C", "second_C", "mean_C", "top_score", "top_minus_second",
                  "top_minus_mean", "turns")
QUERY_FEATURES = ("probability", "on_topic", "C", "confidence", "log_positives", "log_negatives", "has_classifier")


def guess_features(grounding: Grounding) -> list[float]:
    kappas = {info.predicate: info.kappa for info in grounding.predicates}
    described = sorted((kappas.get(p, 0.0) for p in grounding.state.description), reverse=True) or [0.0]
    scores = sorted(grounding.scores, reverse=True) or [0.0]
    second_c = described[1] if len(described) > 1 else 0.0
    second_score = scores[1] if len(scores) > 1 else scores[0]
    return [described[-1], described[0], second_c, float(np.mean(described)), scores[0],
            scores[0] - second_score, scores[0] - float(np.mean(scores)),
            min(1.0, grounding.state.turn / MAX_TURNS)]


def query_features(candidate: QueryCandidate, info: PredicateInfo, train_objects: list[int]) -> list[float]:
    confidence = 0.0
    if candidate.object_id is not None:
        confidence = info.train_confidence[train_objects.index(candidate.object_id)]
    return [candidate.probability, float(candidate.on_topic), info.kappa, confidence,
            math.log1p(info.positives), math.log1p(info.negatives), float(info.has_classifier)]
