"""The static hierarchical policy of chapter 6 (section 6.4.9) and the oracle clarification
used to initialise the learned one.

Three kinds of question, none repeated in a dialog: a clarification (does attribute w apply
to the target?), a label query (does w apply to this training image?) and an example query
(show a training image with w).
  clarification   the attribute of highest J(q) among those with F1 > 0, ties by F1;
  active learning with probability `label_probability` the label query on the
                  (image, attribute) whose p_w(i) is closest to 0.5, else an example query on
                  an attribute drawn uniformly;
  decision        clarify while the best J exceeds `min_gain`, the top belief is below
                  `confident` and fewer than `max_clarifications` were asked; then active
                  learning until the dialog is `length` turns long; then guess.
Pure functions over arrays.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.skills.hierarchy.attribute_belief import EPSILON, log_belief, logsumexp


@dataclass(frozen=True)
class StaticHierarchySettings:
    min_gain: float = 0.01  # nats
    confident: float = 0.5  # top belief
    max_clarifications: int = 5
    length: int = 10  # turns, then the guess
    label_probability: float = 0.5


@dataclass(frozen=True)
class Action:
    kind: str  # "clarify" | "label" | "example" | "guess"
    attribute: int | None = None
    image: int | None = None  # label queries: an index into the active training images


def best_clarification(gains: np.ndarray, f1: np.ndarray, asked: set[int]) -> int | None:
    """argmax J among attributes with F1 > 0 not asked yet; ties broken by the higher F1."""
    allowed = [w for w in np.flatnonzero(f1 > 0) if int(w) not in asked]
    if not allowed:
        return None
    return int(max(allowed, key=lambda w: (gains[w], f1[w])))


def active_learning_query(train_probabilities: np.ndarray, asked: set[tuple], rng: np.random.Generator,
                          label_probability: float) -> Action | None:
    """A label query on the most uncertain (image, attribute) not asked, or an example query."""
    attributes = train_probabilities.shape[1]
    examples = [w for w in range(attributes) if ("example", w) not in asked]
    if rng.random() < label_probability or not examples:
        distance = np.abs(train_probabilities - 0.5)
        for image, attribute in zip(*np.unravel_index(np.argsort(distance, axis=None), distance.shape)):
            if ("label", int(attribute), int(image)) not in asked:
                return Action("label", int(attribute), int(image))
    return Action("example", int(rng.choice(examples))) if examples else None


def static_decision(top_belief: float, best_gain: float | None, clarifications: int, turn: int,
                    settings: StaticHierarchySettings = StaticHierarchySettings()) -> str:
    """"clarify", "active" or "guess" (section 6.4.9's thresholds)."""
    if turn >= settings.length:
        return "guess"
    if (best_gain is not None and best_gain > settings.min_gain and top_belief < settings.confident
            and clarifications < settings.max_clarifications):
        return "clarify"
    return "active"


def oracle_clarification(test_probabilities: np.ndarray, target: int, described: list[int], confirmed: list[int],
                         denied: list[int], candidates: list[int], truth: np.ndarray,
                         log_b: np.ndarray | None = None) -> int | None:
    """The candidate attribute whose true answer for the target (`truth[w]`) raises the target's
    belief most (the policy-initialisation phase's clarifications), all candidates at once:
    log b'(target) = log b(target) + log q_w(target) - logsumexp_i(log b(i) + log q_w(i)),
    q_w = p_w if the answer is yes, 1 - p_w if no."""
    if not candidates:
        return None
    candidates = np.asarray(candidates)
    if log_b is None:  # the belief of those answers, if the caller has not got it
        log_b = log_belief(test_probabilities, described, confirmed, denied)
    p = np.clip(test_probabilities[:, candidates], EPSILON, 1.0 - EPSILON)
    log_q = np.where(truth[candidates].astype(bool), np.log(p), np.log1p(-p))
    after = log_b[target] + log_q[target] - logsumexp(log_b[:, None] + log_q, axis=0)
    return int(candidates[int(np.argmax(after))])
