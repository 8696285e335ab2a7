"""Grounding as an API (`opal ground`): which objects a description fits, by an agent's current
classifiers, ranked with section 5.4.1's score, sum_p d(p, o) * C(p), and each predicate's margin
m(p, o) and backend, so a script sees why."""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

from schemas.messages import GroundReply, GroundRequest, PredicateScore, RankedObject
from services.skills.objects.classifiers import ClassifierBank
from services.skills.objects.embedding_bank import EmbeddingBank
from services.worlds.predicates import predicate_words


def backend_of(bank: ClassifierBank, predicate: str) -> str:
    """Which model grounds the predicate: a classifier learned from labels, the joint embedding
    (chapter 8; zero-shot for a word never labelled), or none (it does not count yet)."""
    model = bank.models.get(predicate)
    labelled = model is not None and model.has_classifier
    if bank.kappa(predicate) <= 0:
        return "none"
    if isinstance(bank, EmbeddingBank):
        return "embedding" if labelled else "embedding, zero-shot"
    return "classifier"


def refusal(request: GroundRequest | None, error: str, model_versions: dict[str, int] | None = None) -> GroundReply:
    """A reply that ranks nothing and says why (`request`: None when it could not be read)."""
    return GroundReply(agent=request.agent if request else "", description=request.description if request else "",
                       predicates=[], ranking=[], model_versions=model_versions or {}, error=error)


def rank_objects(request: GroundRequest, bank: ClassifierBank, features: np.ndarray,
                 name_of: Callable[[int], str], model_versions: dict[str, int]) -> GroundReply:
    """Every requested object (default: all), best first; ties keep the objects' order."""
    objects = request.objects or list(range(len(features)))
    outside = [o for o in objects if not 0 <= o < len(features)]
    words = predicate_words(request.description)
    if outside or not words:
        error = (f"object {outside[0]} is not in this world of {len(features)} objects" if outside else
                 f"no predicate in {request.description!r}: describe the object with words such as 'red mug'")
        return refusal(request, error, model_versions)
    predicates = list(words)
    X = features[objects]
    margins = np.stack([bank.decision_function(p, X) for p in predicates], axis=1)
    scores = bank.scores(predicates, X)
    order = np.argsort(-scores, kind="stable")
    return GroundReply(
        agent=request.agent, description=request.description, model_versions=model_versions,
        predicates=[PredicateScore(p, words[p], backend_of(bank, p), float(bank.kappa(p))) for p in predicates],
        ranking=[RankedObject(int(objects[i]), name_of(int(objects[i])), float(scores[i]),
                              [round(float(m), 6) for m in margins[i]]) for i in order])
