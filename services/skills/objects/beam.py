"""Candidate queries for a learned policy (chapter 5, section 5.4.3).

All label queries P x O_A (every predicate heard so far, every active training object) and
one example query per predicate are candidates; the policy chooses among a beam of them,
sampled without replacement with a piecewise-linear weight of the predicate's estimated F1:
  w(k) = w_min + (w_max - w_min) * k / k_max              for 0 <= k <= k_max
  w(k) = w_max - (w_max - w_min) * (k - k_max) / (1 - k_max)  for k_max < k <= 1
so predicates the classifier half-knows (k near k_max) are asked about most, and those it
knows well or not at all less.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.messages import CandidateQuery, Candidates, Grounding
from services.skills.objects.active_learning import QueryCandidate
from services.skills.objects.features import guess_features, query_features


@dataclass(frozen=True)
class BeamSettings:
    size: int = 10
    w_min: float = 0.1
    w_max: float = 1.0
    k_max: float = 0.4


def f1_weight(f1: np.ndarray, settings: BeamSettings = BeamSettings()) -> np.ndarray:
    k = np.clip(np.asarray(f1, dtype=float), 0.0, 1.0)
    rising = settings.w_min + (settings.w_max - settings.w_min) * k / settings.k_max
    falling = settings.w_max - (settings.w_max - settings.w_min) * (k - settings.k_max) / (1.0 - settings.k_max)
    return np.where(k <= settings.k_max, rising, falling)


def all_candidates(predicates: list[str], train_objects: list[int]) -> list[tuple[str, str, int | None]]:
    """(kind, predicate, object): label queries P x O_A and one example query per predicate."""
    return ([("label", p, o) for p in predicates for o in train_objects] +
            [("example", p, None) for p in predicates])


def sample_beam(predicates: list[str], train_objects: list[int], f1: dict[str, float],
                rng: np.random.Generator, settings: BeamSettings = BeamSettings(),
                asked: set[tuple[str, str, int | None]] = frozenset()) -> list[tuple[str, str, int | None]]:
    """`settings.size` candidates not asked yet, sampled without replacement by f1_weight."""
    pool = [c for c in all_candidates(predicates, train_objects) if c not in asked]
    if len(pool) <= settings.size:
        return pool
    weights = f1_weight(np.array([f1.get(p, 0.0) for _, p, _ in pool]), settings)
    chosen = rng.choice(len(pool), size=settings.size, replace=False, p=weights / weights.sum())
    return [pool[i] for i in sorted(chosen)]


def select_beam(grounding: Grounding, rng: np.random.Generator, settings: BeamSettings = BeamSettings()) -> Candidates:
    """Chapter 5's candidates: the guess and a beam of queries not asked yet in this dialog, each
    with its features (section 5.4.6) and its share of the beam's F1 weight."""
    state = grounding.state
    infos = {info.predicate: info for info in grounding.predicates}
    f1 = {p: info.kappa for p, info in infos.items()}
    asked = {(q.kind, q.predicate, q.object_id if q.kind == "label" else None) for q in state.asked}
    if state.pending is not None:
        asked.add((state.pending.kind, state.pending.predicate,
                   state.pending.object_id if state.pending.kind == "label" else None))
    beam = sample_beam(list(infos), state.train_objects, f1, rng, settings, asked)
    weights = f1_weight(np.array([f1[p] for _, p, _ in beam]), settings) if beam else np.zeros(0)
    queries = []
    for (kind, predicate, obj), weight in zip(beam, weights / weights.sum() if beam else weights):
        candidate = QueryCandidate(kind, predicate, float(weight), predicate in state.description, obj)
        queries.append(CandidateQuery(kind=kind, predicate=predicate, on_topic=candidate.on_topic, object_id=obj,
                                      probability=candidate.probability,
                                      features=query_features(candidate, infos[predicate], grounding)))
    return Candidates(state=state, guess=grounding.guess, scores=grounding.scores, queries=queries,
                      model_versions=grounding.model_versions, guess_features=guess_features(grounding))
