"""Chapter 5's acting: the static policy of section 5.4.4 and a learned policy's choice, over
the candidates of `services/skills/objects/beam.py` (action 0 is the guess, action i > 0 the
i-th candidate query). Shared by the in-process experiment and the policy service."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from schemas.messages import Candidates, Query, SystemAct
from services.skills.objects.reinforce import ReinforcePolicy, action_features
from services.skills.objects.static import question_text

LEARNING_RATE = 0.02  # REINFORCE's step size for the learned OAL policy, in-process and on the bus


@dataclass(frozen=True)
class DialogLimits:
    max_turns: int = 20  # after this many queries the guess is forced (section 5.4.2)
    static_queries: int = 5  # the static policy's fixed number of questions (section 5.4.4)


class StaticPolicy:
    """Section 5.4.4: a label and an example query sampled from the beam, one of them asked at
    random, a fixed number of times; then the guess."""

    def __init__(self, queries: int = DialogLimits.static_queries):
        self.queries = queries

    def choose(self, candidates: Candidates, features: np.ndarray, asked: int, rng: np.random.Generator) -> int:
        if asked >= self.queries or not candidates.queries:
            return 0
        by_kind = [[i + 1 for i, q in enumerate(candidates.queries) if q.kind == kind] for kind in ("label", "example")]
        options = [int(rng.choice(pool)) for pool in by_kind if pool]
        return int(rng.choice(options))


def act_for(candidates: Candidates, choice: int) -> SystemAct:
    """The SystemAct of action `choice` (0: guess)."""
    state, versions = candidates.state, candidates.model_versions
    if choice == 0:
        return SystemAct(state=state, act="guess", guess=candidates.guess,
                         text=f"I think you mean object {candidates.guess}.", model_versions=versions)
    chosen = candidates.queries[choice - 1]
    query = Query(kind=chosen.kind, predicate=chosen.predicate, on_topic=chosen.on_topic, object_id=chosen.object_id)
    return SystemAct(state=dataclasses.replace(state, pending=query), act=f"{chosen.kind}_query", query=query,
                     text=question_text(query, state.words), model_versions=versions)


def choice_of(candidates: Candidates, act: SystemAct) -> int | None:
    """The action index a SystemAct took among the candidates (None if it is not among them)."""
    if act.act == "guess":
        return 0
    if act.query is None:
        return None
    for i, q in enumerate(candidates.queries):
        if (q.kind, q.predicate, q.object_id) == (act.query.kind, act.query.predicate, act.query.object_id):
            return i + 1
    return None


def decide_oal(candidates: Candidates, learned: ReinforcePolicy | None, rng: np.random.Generator,
               limits: DialogLimits = DialogLimits()) -> SystemAct:
    """The static policy (when `learned` is None) or the learned one; the guess forced at the limit."""
    state = candidates.state
    if state.pending is not None:  # the answer was not understood: ask again
        return SystemAct(state=state, act=f"{state.pending.kind}_query", query=state.pending,
                         text="Sorry, I did not understand. " + question_text(state.pending, state.words),
                         model_versions=candidates.model_versions)
    asked = len(state.asked)
    if asked >= limits.max_turns:
        return act_for(candidates, 0)
    if learned is None:
        return act_for(candidates, StaticPolicy(limits.static_queries).choose(candidates, np.zeros(0), asked, rng))
    return act_for(candidates, learned.act(action_features(candidates), rng))
