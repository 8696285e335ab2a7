"""selection on the bus: Grounding -> Candidates (label and example queries with features)."""
from __future__ import annotations

import math

import numpy as np

from schemas.messages import CandidateQuery, Candidates, Grounding
from services.runtime.seeding import turn_rng
from services.runtime.service import Service
from services.selection.active_learning import QueryCandidate, example_queries, label_queries


def query_features(candidate: QueryCandidate, info, train_objects: list[int]) -> list[float]:
    """Per-query features (chapter 5 learns from these): selection probability, confidence, data size."""
    confidence = 0.0
    if candidate.object_id is not None:
        confidence = info.train_confidence[train_objects.index(candidate.object_id)]
    return [candidate.probability, float(candidate.on_topic), info.kappa, confidence,
            math.log1p(info.positives), math.log1p(info.negatives), float(info.has_classifier)]


def select(grounding: Grounding) -> Candidates:
    state = grounding.state
    rng = turn_rng(state.seed, state.turn, "selection")
    infos = {info.predicate: info for info in grounding.predicates}
    predicates = list(infos)
    asked_labels = {(q.predicate, q.object_id) for q in state.asked if q.kind == "label"}
    asked_examples = {q.predicate for q in state.asked if q.kind == "example"}
    confidences = np.array([infos[p].train_confidence for p in predicates], dtype=float)
    found = label_queries(predicates, confidences, state.train_objects, asked_labels, state.description, rng)
    found += example_queries(predicates, [infos[p].has_classifier for p in predicates], asked_examples,
                             state.description)
    queries = [CandidateQuery(kind=c.kind, predicate=c.predicate, on_topic=c.on_topic, object_id=c.object_id,
                              probability=c.probability, features=query_features(c, infos[c.predicate], state.train_objects))
               for c in found]
    return Candidates(state=state, guess=grounding.guess, scores=grounding.scores, queries=queries,
                      model_versions=grounding.model_versions)


class SelectionService(Service):
    name = "selection"

    def setup(self) -> None:
        self.on("dialog/*/grounding", Grounding, lambda grounding, key: self.emit(select(grounding)))
