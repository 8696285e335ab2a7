"""Static dialog agents of chapter 4 (section 4.5).

baseline:    asks only about predicates of the current description (on-topic queries).
inquisitive: may ask about any predicate heard in any earlier dialog (on- or off-topic) and
             asks `extra_training_questions` more questions in training rounds; in the test
             round it asks as many as the baseline.
Both choose a label query (sampled by Eq. 4.1) or an example query (uniform) with a fixed
probability, ask a fixed number of questions, then guess.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from schemas.messages import CandidateQuery, Candidates, Query, SystemAct

MAX_REQUESTS = 2  # after this many turns without a usable description, guess


@dataclass(frozen=True)
class StaticAgent:
    name: str
    questions: int = 3
    extra_training_questions: int = 0
    on_topic_only: bool = True
    label_probability: float = 0.5  # P(label query) when both kinds are possible

    def budget(self, training: bool) -> int:
        return self.questions + (self.extra_training_questions if training else 0)


AGENTS = {
    "baseline": StaticAgent("baseline"),
    "inquisitive": StaticAgent("inquisitive", extra_training_questions=2, on_topic_only=False),
}


def agent_for(name: str) -> StaticAgent:
    """Agents are named `<kind>` or `<kind>-<anything>` (e.g. one per experimental condition)."""
    kind = name.split("-", 1)[0]
    if kind not in AGENTS:
        raise ValueError(f"unknown agent {name!r}; agent kinds are {sorted(AGENTS)}")
    return AGENTS[kind]


def question_text(query: Query, words: dict[str, str]) -> str:
    """The question in the user's own word for the predicate (`words`: stem -> word typed);
    a predicate from an earlier dialog, with no word typed in this one, is named by its stem."""
    word = words.get(query.predicate, query.predicate)
    if query.kind == "label":
        return f"Would you use the word '{word}' to describe object {query.object_id}?"
    return f"Which of these objects would you describe as '{word}'? Give its number, or say 'none of these'."


def choose_query(agent: StaticAgent, queries: list[CandidateQuery], rng: np.random.Generator) -> CandidateQuery | None:
    allowed = [q for q in queries if q.on_topic or not agent.on_topic_only]
    by_kind = {kind: [q for q in allowed if q.kind == kind] for kind in ("label", "example")}
    kinds = [k for k in ("label", "example") if by_kind[k]]
    if not kinds:
        return None
    if len(kinds) == 2:
        kind = "label" if rng.random() < agent.label_probability else "example"
    else:
        kind = kinds[0]
    pool = by_kind[kind]
    weights = np.array([q.probability for q in pool], dtype=float)
    weights = weights / weights.sum() if weights.sum() > 0 else np.full(len(pool), 1.0 / len(pool))
    return pool[int(rng.choice(len(pool), p=weights))]


def decide(agent: StaticAgent, candidates: Candidates, rng: np.random.Generator) -> SystemAct:
    state = candidates.state
    versions = candidates.model_versions
    if state.pending is not None:  # the answer was not understood: ask again
        return SystemAct(state=state, act=f"{state.pending.kind}_query", query=state.pending,
                         text="Sorry, I did not understand. " + question_text(state.pending, state.words),
                         model_versions=versions)
    if not state.description and state.turn < MAX_REQUESTS:
        return SystemAct(state=state, act="request", text="Please describe the object you have in mind.",
                         model_versions=versions)
    chosen = None
    if len(state.asked) < agent.budget(state.training):
        chosen = choose_query(agent, candidates.queries, rng)
    if chosen is None:
        return SystemAct(state=state, act="guess", guess=candidates.guess,
                         text=f"I think you mean object {candidates.guess}.", model_versions=versions)
    query = Query(kind=chosen.kind, predicate=chosen.predicate, on_topic=chosen.on_topic, object_id=chosen.object_id)
    return SystemAct(state=dataclasses.replace(state, pending=query), act=f"{chosen.kind}_query", query=query,
                     text=question_text(query, state.words), model_versions=versions)
