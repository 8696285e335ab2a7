"""Features of the two kinds of action (section 5.4.6), for policies that learn.

Guess-success features: the lowest, highest, second-highest and mean C(p) over the
description's predicates; the highest score sum_p d(p, o) C(p) among the active test objects
and its differences to the second and to the mean score; the same for the unweighted vote
sum_p d(p, o); whether the two most confident description classifiers pick the same top
object; the normalised number of turns so far. Table 5.2's features of p_best and p_sec (the
description's classifiers with the highest and second-highest C(p)): each one's decision on
the top-scoring object, its difference from the average of its decisions over the active test
objects, and whether it decides the same for the two top-scoring objects; and whether p_best
and p_sec agree on the top object (section 5.4.6's last guess feature). 0 when the
description has no such classifier.
Query features: the selection probability; the on-topic flag; whether the predicate is new;
its C(p); the fraction of earlier dialogs that used it and their success rate; its label
counts and whether it has a classifier. Label queries also: kappa(p, o) and the margin
|m(p, o)| of the object from the classifier's hyperplane (its decision function, not its
0/1 prediction), the object's density (mean cosine distance to the world) and the fraction
of its 10 nearest neighbours unlabeled for p (0 for example queries).
"""
from __future__ import annotations

import math

import numpy as np

from schemas.messages import Grounding, PredicateInfo
from services.skills.objects.active_learning import QueryCandidate

MAX_TURNS = 20  # turns are normalised by this
GUESS_FEATURES = ("lowest_C", "highest_C", "second_C", "mean_C", "top_score", "top_minus_second",
                  "top_minus_mean", "top_votes", "votes_top_minus_second", "votes_top_minus_mean", "top_two_agree",
                  "turns", "best_decision_top", "best_decision_top_minus_mean", "best_same_top_two",
                  "second_decision_top", "second_decision_top_minus_mean", "second_same_top_two",
                  "best_second_agree_top")
QUERY_FEATURES = ("probability", "on_topic", "new", "C", "dialog_fraction", "dialog_success", "log_positives",
                  "log_negatives", "has_classifier", "confidence", "margin", "density", "unlabeled_neighbours")


def _top_gaps(values: list[float]) -> list[float]:
    """The highest value, its difference to the second and to the mean."""
    ordered = sorted(values, reverse=True) or [0.0]
    second = ordered[1] if len(ordered) > 1 else ordered[0]
    return [ordered[0], ordered[0] - second, ordered[0] - float(np.mean(ordered))]


def top_two_objects(grounding: Grounding) -> tuple[int, int]:
    """Positions among the active test objects of the guess (the top score) and the next-highest score."""
    top = grounding.state.test_objects.index(grounding.guess)
    others = [i for i in range(len(grounding.scores)) if i != top]
    return top, max(others, key=lambda i: grounding.scores[i]) if others else top


def _decision_features(decisions: list[float], top: int, second: int) -> list[float]:
    """d(p, top object), its difference from the mean of d(p, .), and d(p, top) == d(p, second)."""
    if not decisions:
        return [0.0, 0.0, 0.0]
    return [decisions[top], decisions[top] - float(np.mean(decisions)), float(decisions[top] == decisions[second])]


def guess_features(grounding: Grounding) -> list[float]:
    kappas = {info.predicate: info.kappa for info in grounding.predicates}
    described = sorted((kappas.get(p, 0.0) for p in grounding.state.description), reverse=True) or [0.0]
    second_c = described[1] if len(described) > 1 else 0.0
    top, second = top_two_objects(grounding)
    best, other = grounding.best_decisions, grounding.second_decisions
    agree_on_top = float(bool(best) and bool(other) and best[top] == other[top])
    return [described[-1], described[0], second_c, float(np.mean(described)), *_top_gaps(grounding.scores),
            *_top_gaps(grounding.votes), float(grounding.top_two_agree),
            min(1.0, grounding.state.turn / MAX_TURNS), *_decision_features(best, top, second),
            *_decision_features(other, top, second), agree_on_top]


def query_features(candidate: QueryCandidate, info: PredicateInfo, grounding: Grounding) -> list[float]:
    confidence = margin = density = unlabeled = 0.0
    if candidate.object_id is not None:
        at = grounding.state.train_objects.index(candidate.object_id)
        confidence = info.train_confidence[at]
        margin = abs(info.train_margin[at]) if info.train_margin else 0.0
        density = grounding.train_density[at] if grounding.train_density else 0.0
        unlabeled = info.train_unlabeled[at] if info.train_unlabeled else 0.0
    return [candidate.probability, float(candidate.on_topic), float(info.new), info.kappa, info.dialog_fraction,
            info.dialog_success, math.log1p(info.positives), math.log1p(info.negatives), float(info.has_classifier),
            confidence, margin, density, unlabeled]
