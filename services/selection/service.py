"""selection on the bus: Grounding -> Candidates (label and example queries with features):
those of chapter 4 (Eq. 4.1), or chapter 5's beam when the dialog names a policy; chapter 6:
AttributeGrounding -> HierarchyCandidates (turn_candidates, with the agent's model); chapter 3:
CommandGrounding -> CommandCandidates (the summary state and the full act of each summary act)."""
from __future__ import annotations

import numpy as np

from schemas.messages import (AttributeGrounding, CandidateQuery, Candidates, CommandGrounding, DialogState,
                              Grounding, HierarchyCandidates, HierarchyQuery, PredicateInfo)
from services.grounding.his_belief import GoalSpace
from services.policy.hierarchical_learned import LEARNERS
from services.policy.hierarchical_static import Action, StaticHierarchySettings
from services.runtime.seeding import turn_rng
from services.runtime.service import Service
from services.selection.active_learning import example_queries, label_queries
from services.selection.beam import select_beam
from services.selection.command_candidates import command_candidates
from services.selection.features import guess_features, query_features
from services.selection.hierarchical_candidates import Neighbourhood, TurnInputs, turn_candidates
from services.trainer.hierarchy_model import HierarchyModel, HierarchyModels
from services.trainer.labels import labels_from_dialog
from services.trainer.model_store import ModelStore
from services.worlds.context import office_world, policy_pool_cache, world_and_features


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


def as_query(action: Action | None) -> HierarchyQuery | None:
    return None if action is None else HierarchyQuery(action.kind, action.attribute,
                                                      -1 if action.image is None else action.image)


def as_action(query: HierarchyQuery | None) -> Action | None:
    return None if query is None else Action(query.kind, query.attribute, None if query.image < 0 else query.image)


def asked_of(queries: list[HierarchyQuery]) -> set[tuple]:
    return {(q.kind, q.attribute, q.image) if q.kind == "label" else (q.kind, q.attribute) for q in queries}


def select_hierarchy(grounding: AttributeGrounding, model: HierarchyModel, features: np.ndarray,
                     pools: dict[str, dict[str, np.ndarray]], neighbourhood: Neighbourhood) -> HierarchyCandidates:
    """Chapter 6: what the hierarchical policy may do this turn (section 6.4.9's J, the static
    and oracle choices, the learned levels' candidates and rows)."""
    state = grounding.state
    h = state.hierarchy
    train = pools[h.split]["classifier-train"][h.train_positions]
    p_test = model.net.predict_proba(features[h.test_images])
    inputs = TurnInputs(np.array(grounding.log_belief), p_test, model.net.predict_proba(features[train]), model.f1,
                        h.described, h.confirmed, h.denied, asked_of(h.asked), model.history.usage(),
                        model.history.success(), neighbourhood.density, neighbourhood.neighbours, model.known,
                        np.array(h.train_positions))
    imitate = state.phase == "initialisation"
    oracle = None
    if imitate and h.oracle_target in h.test_images:
        oracle = (h.test_images.index(h.oracle_target), np.array(h.oracle_truth))
    condition = model.condition
    offered = turn_candidates(inputs, StaticHierarchySettings(), condition.clarification != "none", imitate,
                              condition.clarification in LEARNERS, condition.al in LEARNERS,
                              turn_rng(h.dialog_seed, state.turn, "active-learning"), oracle)
    return HierarchyCandidates(
        state=state, guess=grounding.guess, summary=offered.summary.tolist(), gains=offered.gains.tolist(),
        f1=[float(v) for v in offered.f1], description_f1=offered.description_f1,
        static_clarification=offered.static_clarification, static_active=as_query(offered.static_active),
        static_active_margin=offered.static_active_margin, clarifications=offered.clarifications.tolist(),
        clarification_rows=offered.clarification_rows.tolist(), actions=[as_query(a) for a in offered.actions],
        action_rows=offered.action_rows.tolist(), action_margins=offered.action_margins,
        model_versions=grounding.model_versions)


class SelectionService(Service):
    name = "selection"

    def setup(self) -> None:
        self.store = ModelStore(self.settings.run_dir / "models")
        self.hierarchies = HierarchyModels(self, self.store)
        self.neighbourhoods: dict[tuple, Neighbourhood] = {}
        self.on("dialog/*/grounding", Grounding, self._on_grounding)
        self.on("dialog/*/attributes", AttributeGrounding, self._on_attributes)
        self.goal_space = GoalSpace(office_world(self.settings))
        self.on("dialog/*/command-grounding", CommandGrounding,
                lambda grounding, key: self.emit(command_candidates(grounding, self.goal_space)))
        self.on_models(self.hierarchies.take)

    def _on_attributes(self, grounding: AttributeGrounding, key: str) -> None:
        model, _ = self.hierarchies.of(grounding.state.agent)
        _, features = world_and_features(self.settings)
        h = grounding.state.hierarchy
        pools = policy_pool_cache(self.settings).pools(h.split_seed, h.split_fractions, h.sensitive)
        place = (h.split_seed, tuple(h.split_fractions), tuple(h.sensitive), h.split)
        if place not in self.neighbourhoods:
            self.neighbourhoods[place] = Neighbourhood(features, pools[h.split]["classifier-train"])
        self.emit(select_hierarchy(grounding, model, features, pools, self.neighbourhoods[place]))

    def _on_grounding(self, grounding: Grounding, key: str) -> None:
        state = grounding.state
        if state.policy:  # chapter 5: a beam of candidates for a static or learned policy
            self.emit(select_beam(grounding, turn_rng(state.seed, state.turn, "beam")))
        else:
            self.emit(select(grounding))
