"""grounding on the bus: Understanding -> Grounding, with per-agent classifier banks
swapped atomically when the trainer announces a new ModelVersion; chapter 6 dialogs ->
AttributeGrounding with the agent's attribute-net ("<agent>.hierarchy"); chapter 3 dialogs ->
CommandGrounding (the beam grounded in the knowledge base, the HIS belief updated)."""
from __future__ import annotations

import dataclasses

import numpy as np

from schemas.messages import AttributeGrounding, Grounding, PredicateInfo, Understanding
from services.grounding.attribute_belief import guess as best_image
from services.grounding.attribute_belief import active_sets, log_belief
from services.grounding.classifiers import ClassifierBank, Usage
from services.grounding.command_grounding import ground_command
from services.grounding.embedding_bank import bank_loader
from services.grounding.his_belief import GoalSpace
from services.grounding.knowledge_base import KnowledgeBase
from services.grounding.text_encoder import TextEncoder
from services.runtime.seeding import turn_rng
from services.runtime.service import Service
from services.selection.neighbours import NEIGHBOURS, ObjectIndex, unlabeled_among
from services.trainer.hierarchy_model import HierarchyModel, HierarchyModels
from services.trainer.model_store import AnnouncedModels, ModelStore, agent_of
from services.worlds.context import feature_contexts, office_world, policy_pool_cache, world_and_features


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


def ground_attributes(understanding: Understanding, model: HierarchyModel, features: np.ndarray,
                      pools: dict[str, dict[str, np.ndarray]], model_versions: dict[str, int]) -> AttributeGrounding:
    """Chapter 6 (sections 6.4.2-6.4.3): on the first turn, retrieval's active test set and a
    random active training set; then the belief over the active test images and the guess."""
    state = understanding.state
    h = state.hierarchy
    if not h.test_images:
        test, positions = active_sets(model.net, features, pools[h.split], h.described, h.active_images,
                                      h.dialog_seed)
        h = dataclasses.replace(h, test_images=[int(i) for i in test], train_positions=[int(p) for p in positions])
    log_b = log_belief(model.net.predict_proba(features[h.test_images]), h.described, h.confirmed, h.denied)
    return AttributeGrounding(state=dataclasses.replace(state, hierarchy=h), log_belief=log_b.tolist(),
                              guess=int(h.test_images[best_image(log_b)]), model_versions=model_versions)


class GroundingService(Service):
    name = "grounding"

    def setup(self) -> None:
        _, self.features = world_and_features(self.settings)
        self.contexts = feature_contexts(self.settings)
        self.index = ObjectIndex(self.features)
        self.store = ModelStore(self.settings.run_dir / "models")
        self.hierarchies = HierarchyModels(self, self.store)
        # MiniLM loads at its first use; a bank must fit this world's features
        load_bank = bank_loader(TextEncoder(self.settings.cache_dir), self.features.shape)
        self.classifiers = AnnouncedModels(self, self.store, ".classifiers", load_bank, warm_start=True)
        office = office_world(self.settings)
        self.office_kb, self.goal_space = KnowledgeBase(office), GoalSpace(office)
        self.on_models(lambda announced: self.hierarchies.take(announced) or self.classifiers.take(announced))  # by name
        self.on("dialog/*/nlu", Understanding, self._on_understanding)

    @property
    def banks(self) -> dict[str, ClassifierBank]:
        """Each agent's classifier bank in use."""
        return {agent_of(name): bank for name, bank in self.classifiers.loaded.items()}

    def _on_understanding(self, understanding: Understanding, key: str) -> None:
        agent = understanding.state.agent
        if understanding.state.commands is not None:
            self.emit(ground_command(understanding, self.office_kb, self.goal_space))
            return
        if understanding.state.hierarchy is not None:
            model, versions = self.hierarchies.of(agent)
            h = understanding.state.hierarchy
            pools = policy_pool_cache(self.settings).pools(h.split_seed, h.split_fractions, h.sensitive)
            self.emit(ground_attributes(understanding, model, self.features, pools, versions))
            return
        bank, versions = self.classifiers.get(agent)
        self.emit(ground(understanding, bank or self.empty_bank(), self.features, versions, self.index))

    def empty_bank(self) -> ClassifierBank:
        """An agent the trainer has not trained yet: grounds nothing, whichever the backend."""
        return ClassifierBank({}, self.features.shape[1], self.contexts)
