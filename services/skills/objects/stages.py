"""The stages of the objects skill:

nlu: UserTurn -> Understanding (the description's predicates, or the answer to the pending query)
grounding: -> Grounding (section 5.4.1's scores and guess; what selection needs of each predicate)
selection: -> Candidates (chapter 4's queries, Eq. 4.1; chapter 5's beam)
policy: -> SystemAct (the chapter 4 agent; chapter 5's static policy or the learned REINFORCE one)
"""
from __future__ import annotations

import dataclasses
from collections import OrderedDict

import numpy as np

from schemas.codec import DecodeError, decode_envelope, encode
from schemas.messages import (CandidateQuery, Candidates, DialogState, GroundRequest, Grounding, ModelVersion,
                              PredicateInfo, SystemAct, Understanding, UserTurn)
from services.skills.objects.ground_api import rank_objects, refusal
from services.skills.objects.classifiers import ClassifierBank, Usage
from services.skills.objects.embedding_bank import bank_loader
from services.worlds.text_encoder import TextEncoder
from services.skills.objects.answers import cannot_tell, parse_example, parse_yes_no
from services.worlds.predicates import predicate_words
from services.skills.objects.oal import decide_oal
from services.skills.objects.reinforce import ReinforcePolicy
from services.skills.objects.static import agent_for, decide
from services.runtime.seeding import turn_rng
from services.skills.objects.active_learning import example_queries, label_queries
from services.skills.objects.beam import select_beam
from services.skills.objects.features import guess_features, query_features
from services.search.neighbours import NEIGHBOURS, ObjectIndex, unlabeled_among
from services.skills.objects.labels import labels_from_dialog
from services.models.announced import AnnouncedModels
from services.models.names import agent_of
from services.models.store import ModelStore
from services.worlds.context import feature_contexts, world_and_features


def understand(turn: UserTurn) -> Understanding:
    """A description when nothing is pending, else an answer to the pending query."""
    state = turn.state
    pending = state.pending
    if pending is None:
        words = predicate_words(turn.text)
        if not words:
            return Understanding(state=state, intent="unclear")
        predicates = list(words)
        return Understanding(state=dataclasses.replace(state, description=predicates, words={**state.words, **words}),
                             intent="describe", predicates=predicates)
    if pending.kind == "label":
        # "can't tell" answers the query (it is not asked again) and gives no label
        value = parse_yes_no(turn.text)
        answer = pending if cannot_tell(turn.text) else None if value is None else dataclasses.replace(pending,
                                                                                                       label=value)
    else:
        choice = parse_example(turn.text, state.train_objects)
        answer = (None if choice is None else
                  dataclasses.replace(pending, none_of_these=True) if choice == "none" else
                  dataclasses.replace(pending, example=choice))
    if answer is None:
        return Understanding(state=state, intent="unclear")
    answered = dataclasses.replace(state, asked=[*state.asked, answer], pending=None)
    return Understanding(state=answered, intent="answer", answer=answer)


def _rounded(values) -> list[float]:
    return [round(float(v), 6) for v in values]


def ground(understanding: Understanding, bank: ClassifierBank, features: np.ndarray,
           model_versions: dict[str, int], index: ObjectIndex | None = None,
           known: dict[str, tuple] | None = None) -> Grounding:
    """Scores and guess of section 5.4.1, and what selection and a learned policy need to know
    of every heard predicate (section 5.4.6); the neighbourhood features need `index`.
    `known`: a dict kept over one dialog's turns, so a predicate whose model, usage and active
    training objects are unchanged since the last turn is not described again (most of them:
    a turn refits at most the asked predicate)."""
    state = understanding.state
    test = features[state.test_objects]
    scores = bank.scores(state.description, test)
    best = np.flatnonzero(scores == scores.max())
    guess = state.test_objects[int(turn_rng(state.seed, state.turn, "guess").choice(best))]
    trained = [p for p in state.description if bank.kappa(p) > 0]
    margins = {p: bank.decision_function(p, test) for p in trained}  # once: votes, agreement and p_best/p_sec
    decisions = {p: bank.decision_of(m) for p, m in margins.items()}
    votes = sum((decisions[p] for p in trained), np.zeros(len(test)))
    most_confident = sorted(trained, key=bank.kappa, reverse=True)[:2]
    top_two_agree = len(most_confident) == 2 and len({int(np.argmax(margins[p])) for p in most_confident}) == 1
    best_decisions, second_decisions = ([float(d) for d in decisions[p]] if p else []
                                        for p in (most_confident + [None, None])[:2])  # p_best, p_sec
    heard = bank.predicates + [p for p in state.description if p not in bank]
    train, train_key = features[state.train_objects], tuple(state.train_objects)
    neighbours = None
    infos = []
    for predicate in heard:
        model = bank.models.get(predicate)
        usage = bank.usage.get(predicate, Usage())
        depends = (model, usage, bank.dialogs, train_key)
        if known is not None and predicate in known and known[predicate][0] is model \
                and known[predicate][1:-1] == depends[1:]:
            infos.append(known[predicate][-1])
            continue
        if neighbours is None and index is not None:
            neighbours = index.neighbours(state.train_objects, NEIGHBOURS)
        infos.append(describe_predicate(predicate, model, usage, bank, train, state.train_objects, neighbours))
        if known is not None:
            known[predicate] = (*depends, infos[-1])
    density = index.density(state.train_objects) if index is not None else np.zeros(len(state.train_objects))
    return Grounding(state=state, intent=understanding.intent, scores=[float(s) for s in scores],
                     guess=guess, predicates=infos, model_versions=model_versions, votes=[float(v) for v in votes],
                     top_two_agree=bool(top_two_agree), train_density=_rounded(density),
                     best_decisions=best_decisions, second_decisions=second_decisions)


def describe_predicate(predicate: str, model, usage: Usage, bank: ClassifierBank, train: np.ndarray,
                       train_objects: list[int], neighbours: np.ndarray | None) -> PredicateInfo:
    """What selection and the policy's query features need of one predicate (section 5.4.6)."""
    labels = model.positives + model.negatives if model else 0
    unlabeled = np.zeros(len(train)) if neighbours is None else \
        unlabeled_among(neighbours, model.labeled if model else np.zeros(0, dtype=int))
    margins = bank.decision_function(predicate, train)  # once: the margin and kappa(p, o) both need it
    labeled = np.isin(train_objects, model.labeled) if model else np.zeros(len(train), dtype=bool)
    return PredicateInfo(
        predicate=predicate, positives=model.positives if model else 0,
        negatives=model.negatives if model else 0, kappa=bank.kappa(predicate),
        has_classifier=bool(model and model.has_classifier),
        train_confidence=_rounded(bank.confidence_of(predicate, margins)),
        train_margin=_rounded(margins), train_unlabeled=_rounded(unlabeled),
        train_labeled=[bool(v) for v in labeled],
        dialog_fraction=usage.dialogs / bank.dialogs if bank.dialogs else 0.0,
        dialog_success=usage.successes / usage.dialogs if usage.dialogs else 0.0,
        new=usage.dialogs == 0 and labels == 0)


def unaskable_labels(state: DialogState, infos: dict[str, PredicateInfo]) -> set[tuple[str, int]]:
    """(predicate, object) pairs no label query may be about: those asked in this dialog; with
    `unlabeled_only` (chapter 4's thesis protocol) also every pair the agent already has a label
    for, from earlier dialogs (grounding's train_labeled) or from this dialog's answers."""
    pairs = {(q.predicate, q.object_id) for q in state.asked if q.kind == "label"}
    if state.unlabeled_only:
        pairs |= {(label.predicate, label.object_id) for label in labels_from_dialog(state)}
        pairs |= {(p, obj) for p, info in infos.items()
                  for obj, labeled in zip(state.train_objects, info.train_labeled) if labeled}
    return pairs


def select(grounding: Grounding) -> Candidates:
    state = grounding.state
    rng = turn_rng(state.seed, state.turn, "selection")
    infos = {info.predicate: info for info in grounding.predicates}
    predicates = list(infos)
    asked_labels = unaskable_labels(state, infos)
    asked_examples = {q.predicate for q in state.asked if q.kind == "example"}
    confidences = np.array([infos[p].train_confidence for p in predicates], dtype=float)
    found = label_queries(predicates, confidences, state.train_objects, asked_labels, state.description, rng)
    found += example_queries(predicates, [infos[p].has_classifier for p in predicates], asked_examples,
                             state.description)
    queries = [CandidateQuery(kind=c.kind, predicate=c.predicate, on_topic=c.on_topic, object_id=c.object_id,
                              probability=c.probability, features=query_features(c, infos[c.predicate], grounding))
               for c in found]
    return Candidates(state=state, guess=grounding.guess, scores=grounding.scores, queries=queries,
                      model_versions=grounding.model_versions, guess_features=guess_features(grounding))


class Understand:
    inputs = (("dialog/*/user", UserTurn),)

    def __init__(self, service):
        pass

    def __call__(self, turn: UserTurn) -> Understanding:
        return understand(turn)

    def take(self, announced: ModelVersion) -> bool:
        return False


class Ground:
    """Each agent's classifier bank ("<agent>.classifiers"), swapped in when the trainer announces one.
    What it described of each predicate is kept per dialog (`ground`'s `known`, as the in-process
    dialog keeps it), so a later turn describes only the predicates whose model changed."""

    inputs = (("dialog/*/nlu", Understanding),)
    DIALOGS_KEPT = 64  # dialogs whose predicate descriptions are kept (far more than run at once)

    def __init__(self, service):
        self.known: OrderedDict[str, dict] = OrderedDict()
        self.world, self.features = world_and_features(service.settings)
        self.contexts = feature_contexts(service.settings)
        self.index = ObjectIndex(self.features)
        # MiniLM loads at its first use; a bank must fit this world's features
        load_bank = bank_loader(TextEncoder(service.settings.cache_dir), self.features.shape)
        self.classifiers = AnnouncedModels(service, ModelStore(service.settings.run_dir / "models"), ".classifiers",
                                           load_bank, warm_start=True)
        service.serve("ground", self.answer_ground)  # `opal ground`: grounding as an API

    @property
    def banks(self) -> dict[str, ClassifierBank]:
        """Each agent's classifier bank in use."""
        return {agent_of(name): bank for name, bank in self.classifiers.loaded.items()}

    def __call__(self, understanding: Understanding) -> Grounding:
        bank, versions = self.classifiers.get(understanding.state.agent)
        session = understanding.state.session
        known = self.known.setdefault(session, {})
        self.known.move_to_end(session)
        while len(self.known) > self.DIALOGS_KEPT:
            self.known.popitem(last=False)
        return ground(understanding, bank or self.empty_bank(), self.features, versions, self.index, known)

    def answer_ground(self, key: str, payload: bytes) -> bytes:
        """A GroundRequest's GroundReply: the objects ranked by the agent's bank in use. On the
        transport's thread: it reads the banks, never swaps them."""
        try:
            request = decode_envelope(payload).message
            if not isinstance(request, GroundRequest):
                raise DecodeError("$", f"expected a GroundRequest, got {type(request).KIND}")
        except DecodeError as exc:
            return encode(refusal(None, f"rejected: {exc}"))
        bank, versions = self.classifiers.get(request.agent)
        if bank is None:
            agents = ", ".join(sorted(self.banks)) or "none yet"
            return encode(refusal(request, f"agent {request.agent!r} has no classifiers yet "
                                           f"(agents with classifiers: {agents})"))
        return encode(rank_objects(request, bank, self.features, self.world.name_of, versions))

    def empty_bank(self) -> ClassifierBank:
        """An agent the trainer has not trained yet: grounds nothing, whichever the backend."""
        return ClassifierBank({}, self.features.shape[1], self.contexts)

    def take(self, announced: ModelVersion) -> bool:
        return self.classifiers.take(announced)


class Select:
    inputs = (("dialog/*/grounding", Grounding),)

    def __init__(self, service):
        pass

    def __call__(self, grounding: Grounding) -> Candidates:
        state = grounding.state
        if state.policy:  # chapter 5: a beam of candidates for a static or learned policy
            return select_beam(grounding, turn_rng(state.seed, state.turn, "beam"))
        return select(grounding)

    def take(self, announced: ModelVersion) -> bool:
        return False


class Decide:
    """Chapter 4: the agent the state names. Chapter 5: the static policy (section 5.4.4), or the
    learned policy model "<agent>.policy" the trainer announces; in the initialisation phase the
    static policy acts while the learned one learns from its dialogs."""

    inputs = (("dialog/*/candidates", Candidates),)

    def __init__(self, service):
        self.learned = AnnouncedModels(service, ModelStore(service.settings.run_dir / "models"), ".policy",
                                       ReinforcePolicy.load, warm_start=True)

    def __call__(self, candidates: Candidates) -> SystemAct:
        state = candidates.state
        rng = turn_rng(state.seed, state.turn, "policy")
        if not state.policy:
            return decide(agent_for(state.agent), candidates, rng)
        learned = None
        if state.policy != "static" and state.phase != "initialisation":
            learned = self.learned.loaded.get(state.policy) or ReinforcePolicy()  # not updated yet: uniform
        return decide_oal(candidates, learned, rng)

    def take(self, announced: ModelVersion) -> bool:
        return self.learned.take(announced)


STAGES = {"nlu": Understand, "grounding": Ground, "selection": Select, "policy": Decide}
