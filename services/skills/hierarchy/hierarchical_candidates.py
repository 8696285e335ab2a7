"""What selection offers chapter 6's hierarchical policy at one turn (sections 6.4.6-6.4.9):
J(w) for every attribute, the static policy's clarification (the oracle's in the
initialisation phase) and active-learning query, and, for learned levels, the candidate
clarifications and the reduced active-learning space with their feature rows. A pure
function of the turn's arrays: the in-process experiment and the selection service both
call it, so they offer the same candidates.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.skills.hierarchy.hierarchical_learned import with_bias
from services.skills.hierarchy.hierarchical_static import (Action, StaticHierarchySettings, active_learning_query,
                                                 best_clarification, oracle_clarification)
from services.skills.hierarchy.hierarchical_features import (al_feature_rows, belief_summary, clarification_features,
                                                      reduced_al_queries)
from services.search.information_gain import Answers
from services.search.neighbours import NEIGHBOURS, ObjectIndex


@dataclass
class DescriptionHistory:
    """Section 6.4.7's usage and success fractions: how many dialogs of earlier batches had a
    description that used each attribute, and how many of those dialogs succeeded."""

    used: np.ndarray
    succeeded: np.ndarray
    dialogs: int = 0

    @classmethod
    def empty(cls, attributes: int) -> "DescriptionHistory":
        return cls(np.zeros(attributes), np.zeros(attributes))

    def record(self, described: list[int], success: bool) -> None:
        self.dialogs += 1
        self.used[described] += 1
        self.succeeded[described] += success

    def usage(self) -> np.ndarray:
        return self.used / max(self.dialogs, 1)

    def success(self) -> np.ndarray:
        return self.succeeded / np.maximum(self.used, 1)


class Neighbourhood:
    """Density and the 10 nearest neighbours (faiss, cosine) of each image of a training pool."""

    def __init__(self, features: np.ndarray, pool: np.ndarray):
        index = ObjectIndex(features[pool])
        everyone = list(range(len(pool)))
        self.density = index.density(everyone)
        self.neighbours = pool[index.neighbours(everyone, min(NEIGHBOURS, len(pool) - 1))]


@dataclass
class TurnInputs:
    """The turn as selection sees it. p_test / p_train: p_w(i) of the active test and training
    images; train_positions: the training images' places in the split's training pool, whose
    density and neighbours (ids) are given; known: which labels the classifier was taught."""

    log_b: np.ndarray
    p_test: np.ndarray
    p_train: np.ndarray
    f1: np.ndarray
    described: list[int]
    confirmed: list[int]
    denied: list[int]
    asked: set[tuple]  # ("clarify", w) | ("label", w, image position) | ("example", w)
    usage: np.ndarray
    success: np.ndarray
    density: np.ndarray  # of the training pool
    neighbours: np.ndarray  # (training pool, k) image ids
    known: np.ndarray  # (images, attributes) bool
    train_positions: np.ndarray


@dataclass
class TurnCandidates:
    summary: np.ndarray  # belief_summary of the current belief
    gains: np.ndarray  # J(w), every attribute
    static_clarification: int | None  # the static policy's (the oracle's when imitating)
    static_active: Action | None
    static_active_margin: float | None  # |p_w(i) - 0.5| of a label query
    clarifications: np.ndarray  # learned pi_C: the attributes not yet clarified ...
    clarification_rows: np.ndarray  # ... and their rows phi(s, a)
    actions: list[Action]  # learned pi_AL: the reduced active-learning space ...
    action_rows: np.ndarray  # ... and their rows
    action_margins: list[float | None]
    f1: np.ndarray
    description_f1: float


def turn_candidates(turn: TurnInputs, static: StaticHierarchySettings, clarify: bool, imitate: bool,
                    learned_clarification: bool, learned_active: bool, rng: np.random.Generator,
                    oracle: tuple[int, np.ndarray] | None = None) -> TurnCandidates:
    """oracle: the target's place in the active test set and its true labels (imitating only)."""
    belief = np.exp(turn.log_b)
    attributes = turn.p_test.shape[1]
    answers = Answers.of(belief, turn.p_test)
    gains = answers.gains()
    clarified = {w for kind, w, *_ in turn.asked if kind == "clarify"}
    static_clarification, candidates, rows = None, np.zeros(0, dtype=int), np.zeros((0, 0))
    if clarify:
        static_clarification = best_clarification(gains, turn.f1, clarified)
        if imitate and static_clarification is not None and oracle is not None:
            unasked = [w for w in range(attributes) if w not in clarified]
            static_clarification = oracle_clarification(turn.p_test, oracle[0], turn.described, turn.confirmed,
                                                        turn.denied, unasked, oracle[1], turn.log_b)
        if learned_clarification:
            candidates = np.array([w for w in range(attributes) if w not in clarified], dtype=int)
            rows = with_bias(clarification_features(belief, turn.p_test, turn.f1, answers)[candidates])
    def margin(action: Action | None) -> float | None:
        if action is None or action.kind != "label":
            return None
        return float(abs(turn.p_train[action.image, action.attribute] - 0.5))

    static_active = None
    if not learned_active or imitate:
        static_active = active_learning_query(turn.p_train, turn.asked, rng, static.label_probability)
    actions, action_rows = [], np.zeros((0, 0))
    if learned_active:
        is_label, chosen_attributes, images = reduced_al_queries(turn.p_train, turn.asked)
        actions = [Action("label", int(w), int(i)) if label else Action("example", int(w))
                   for label, w, i in zip(is_label, chosen_attributes, images)]
        if actions:
            shown = np.maximum(images, 0)  # example queries: any image, the features ignore it
            places = turn.train_positions[shown]
            unlabeled = 1.0 - turn.known[turn.neighbours[places], chosen_attributes[:, None]].mean(axis=1)
            action_rows = with_bias(al_feature_rows(is_label, chosen_attributes, turn.f1, turn.usage, turn.success,
                                                    set(turn.described),
                                                    np.abs(turn.p_train[shown, chosen_attributes] - 0.5),
                                                    turn.density[places], unlabeled))
    return TurnCandidates(belief_summary(belief, answers.entropy_now), gains, static_clarification, static_active,
                          margin(static_active), candidates, rows, actions, action_rows, [margin(a) for a in actions], turn.f1,
                          float(np.mean(turn.f1[turn.described])) if turn.described else 0.0)
