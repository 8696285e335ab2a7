"""The stages of the hierarchy skill:

nlu: UserTurn -> Understanding (W_d by string matching, section 6.4.2; or the pending query's answer)
grounding: -> AttributeGrounding (the active sets on the first turn, the belief and the guess)
selection: -> HierarchyCandidates (what each level may do this turn, section 6.4.9)
policy: -> SystemAct (pi_C, pi_AL and pi_D of the agent's model)
"""
from __future__ import annotations

import copy
import dataclasses
from collections import OrderedDict
from collections.abc import Callable

import numpy as np

from schemas.messages import (AttributeGrounding, HierarchyCandidates, HierarchyLabel, HierarchyQuery, ModelVersion,
                              SystemAct, Understanding, UserTurn)
from services.skills.hierarchy.attribute_belief import active_sets, description_attributes, log_belief
from services.skills.hierarchy.attribute_belief import guess as best_image
from services.skills.objects.answers import cannot_tell, parse_example, parse_yes_no
from services.skills.hierarchy.hierarchical_learned import LEARNERS, HierarchicalPolicy, choose_turn
from services.skills.hierarchy.hierarchical_static import Action, StaticHierarchySettings
from services.runtime.seeding import turn_rng
from services.skills.hierarchy.hierarchical_candidates import Neighbourhood, TurnCandidates, TurnInputs, turn_candidates
from services.skills.hierarchy.hierarchy_model import HierarchyModel, HierarchyModels
from services.models.store import ModelStore
from services.worlds.context import policy_pool_cache, world_and_features


def understand_attributes(turn: UserTurn, attributes: list[str], synonyms: dict[str, list[str]],
                          train_images: list[int]) -> Understanding:
    """Chapter 6: W_d of the description by string matching (section 6.4.2), or the answer to
    the pending clarification (confirmed / denied), label query or example query (labels).
    `train_images`: the ids of the dialog's active training images."""
    state = turn.state
    h = state.hierarchy
    pending = h.pending
    if pending is None:
        described = [attributes.index(a) for a in description_attributes(turn.text, synonyms)]
        return Understanding(state=dataclasses.replace(state, hierarchy=dataclasses.replace(
            h, described=described, description_text=turn.text)), intent="describe",
            predicates=[attributes[w] for w in described])
    answered = {"asked": [*h.asked, pending], "pending": None}
    if pending.kind == "example":
        choice = parse_example(turn.text, train_images)
        if choice is None:
            return Understanding(state=state, intent="unclear")
        found = [HierarchyLabel(choice, pending.attribute, True)] if choice != "none" else \
            [HierarchyLabel(image, pending.attribute, False) for image in train_images]
        answered["labels"] = [*h.labels, *found]
    elif not cannot_tell(turn.text):  # "can't tell" answers (not asked again) but confirms, denies, labels nothing
        value = parse_yes_no(turn.text)
        if value is None:
            return Understanding(state=state, intent="unclear")
        if pending.kind == "clarify":
            side = "confirmed" if value else "denied"
            answered[side] = [*getattr(h, side), pending.attribute]
        else:
            answered["labels"] = [*h.labels, HierarchyLabel(train_images[pending.image], pending.attribute, value)]
    return Understanding(state=dataclasses.replace(state, hierarchy=dataclasses.replace(h, **answered)),
                         intent="answer")


Probabilities = Callable[[list[int]], np.ndarray]  # images -> p_w(i), (images, attributes)


def ground_attributes(understanding: Understanding, model: HierarchyModel, features: np.ndarray,
                      pools: dict[str, dict[str, np.ndarray]], model_versions: dict[str, int],
                      probabilities: Probabilities | None = None) -> AttributeGrounding:
    """Chapter 6 (sections 6.4.2-6.4.3): on the first turn, retrieval's active test set and a
    random active training set; then the belief over the active test images and the guess.
    `probabilities`: the net's p_w(i) of images (default: computed now)."""
    state = understanding.state
    h = state.hierarchy
    if not h.test_images:
        test, positions = active_sets(model.net, features, pools[h.split], h.described, h.active_images,
                                      h.dialog_seed)
        h = dataclasses.replace(h, test_images=[int(i) for i in test], train_positions=[int(p) for p in positions])
    probabilities = probabilities or (lambda images: model.net.predict_proba(features[images]))
    log_b = log_belief(probabilities(h.test_images), h.described, h.confirmed, h.denied)
    return AttributeGrounding(state=dataclasses.replace(state, hierarchy=h), log_belief=log_b.tolist(),
                              guess=int(h.test_images[best_image(log_b)]), model_versions=model_versions)


def as_query(action: Action | None) -> HierarchyQuery | None:
    return None if action is None else HierarchyQuery(action.kind, action.attribute,
                                                      -1 if action.image is None else action.image)


def as_action(query: HierarchyQuery | None) -> Action | None:
    return None if query is None else Action(query.kind, query.attribute, None if query.image < 0 else query.image)


def asked_of(queries: list[HierarchyQuery]) -> set[tuple]:
    return {(q.kind, q.attribute, q.image) if q.kind == "label" else (q.kind, q.attribute) for q in queries}


def select_hierarchy(grounding: AttributeGrounding, model: HierarchyModel, features: np.ndarray,
                     pools: dict[str, dict[str, np.ndarray]], neighbourhood: Neighbourhood,
                     probabilities: Probabilities | None = None) -> HierarchyCandidates:
    """Chapter 6: what the hierarchical policy may do this turn (section 6.4.9's J, the static
    and oracle choices, the learned levels' candidates and rows). `probabilities`: as for
    `ground_attributes`."""
    state = grounding.state
    h = state.hierarchy
    train = [int(i) for i in pools[h.split]["classifier-train"][h.train_positions]]
    probabilities = probabilities or (lambda images: model.net.predict_proba(features[images]))
    p_test = probabilities(h.test_images)
    inputs = TurnInputs(np.array(grounding.log_belief), p_test, probabilities(train), model.f1,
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


HIERARCHY_ACTS = {"clarify": "clarification", "label": "label_query", "example": "example_query"}


HIERARCHY_QUESTIONS = {"clarify": "Does the property '{}' apply to the image you want?",
                       "label": "Does the property '{}' apply to this image?",
                       "example": "Which of these images has the property '{}'?"}


def this_turns_policy(shared: HierarchicalPolicy, phase: str) -> HierarchicalPolicy:
    """The agent's policy for one message: its levels' networks, with this dialog's phase (learned
    levels explore in the initialisation and training phases, not in testing) and a choice of its
    own. The model the service shares between dialogs is left as it was."""
    policy = copy.copy(shared)
    policy.imitate = phase == "initialisation"
    for name in ("clarification", "active", "decision"):
        level = getattr(shared, name)
        if level is not None:  # a shallow copy: the same network, read only while choosing
            level = copy.copy(level)
            level.training, level.pending = phase != "testing", None
        setattr(policy, name, level)
    return policy


def decide_hierarchy(candidates: HierarchyCandidates, model: HierarchyModel, attributes: list[str]) -> SystemAct:
    """Chapter 6: pi_C, pi_AL and pi_D of the agent's model choose (learned levels explore in
    the initialisation and training phases, not in testing). The act's text names the
    attribute by its word (`attributes`: the world's), so that logs read as the dialog went."""
    state = candidates.state
    h = state.hierarchy
    policy = this_turns_policy(model.policy, state.phase)
    offered = TurnCandidates(
        np.array(candidates.summary), np.array(candidates.gains), candidates.static_clarification,
        as_action(candidates.static_active), candidates.static_active_margin,
        np.array(candidates.clarifications, dtype=int), np.array(candidates.clarification_rows),
        [as_action(q) for q in candidates.actions], np.array(candidates.action_rows), list(candidates.action_margins),
        np.array(candidates.f1), candidates.description_f1)
    clarifications = sum(q.kind == "clarify" for q in h.asked)
    _, action = choose_turn(policy, offered, clarifications, state.turn, h.max_turns, h.dialog_seed)
    choices = {name: level.pending.chosen for name, level in
               (("clarification", policy.clarification), ("active", policy.active), ("decision", policy.decision))
               if level is not None and level.pending is not None}
    decision_rows = policy.decision.pending.rows.tolist() if "decision" in choices else []
    if action is None:
        return SystemAct(state=state, act="guess", text=f"Is it image {candidates.guess}?", guess=candidates.guess,
                         model_versions=candidates.model_versions, choices=choices, decision_rows=decision_rows)
    asked = dataclasses.replace(h, pending=as_query(action))
    return SystemAct(state=dataclasses.replace(state, hierarchy=asked), act=HIERARCHY_ACTS[action.kind],
                     text=HIERARCHY_QUESTIONS[action.kind].format(attributes[action.attribute]),
                     model_versions=candidates.model_versions,
                     choices=choices, decision_rows=decision_rows)


def pools_of(settings, h) -> dict[str, dict[str, np.ndarray]]:
    """The policy split's pools of the dialog (computed at the first chapter 6 dialog, then cached)."""
    return policy_pool_cache(settings).pools(h.split_seed, h.split_fractions, h.sensitive)


class Understand:
    inputs = (("dialog/*/user", UserTurn),)

    def __init__(self, service):
        self.settings = service.settings

    def __call__(self, turn: UserTurn) -> Understanding:
        world, _ = world_and_features(self.settings)  # cached: loaded at the first chapter 6 dialog
        h = turn.state.hierarchy
        train_pool = pools_of(self.settings, h)[h.split]["classifier-train"]
        return understand_attributes(turn, world.attributes, world.synonyms,
                                     [int(i) for i in train_pool[h.train_positions]])

    def take(self, announced: ModelVersion) -> bool:
        return False


class ModelStage:
    """A stage that acts with the agent's "<agent>.hierarchy" model. The net's p_w(i) of a
    dialog's active images stay the same until a new model version: each is computed once per
    dialog and model (the in-process dialog computes them once too), not at every turn."""

    CACHED = 64  # (model, images) entries: a dialog's active test and training sets, ~350 KB each

    def __init__(self, service):
        self.settings = service.settings
        self.hierarchies = HierarchyModels(service, ModelStore(service.settings.run_dir / "models"))
        self.cached: OrderedDict[tuple, np.ndarray] = OrderedDict()

    def take(self, announced: ModelVersion) -> bool:
        return self.hierarchies.take(announced)

    def probabilities(self, model: HierarchyModel, versions: dict[str, int], features: np.ndarray) -> Probabilities:
        def of(images: list[int]) -> np.ndarray:
            key = (id(model), tuple(sorted(versions.items())), tuple(images))
            if key not in self.cached:
                self.cached[key] = model.net.predict_proba(features[images])
                while len(self.cached) > self.CACHED:
                    self.cached.popitem(last=False)
            self.cached.move_to_end(key)
            return self.cached[key]
        return of


class Ground(ModelStage):
    inputs = (("dialog/*/nlu", Understanding),)

    def __call__(self, understanding: Understanding) -> AttributeGrounding:
        model, versions = self.hierarchies.of(understanding.state.agent)
        _, features = world_and_features(self.settings)
        return ground_attributes(understanding, model, features, pools_of(self.settings, understanding.state.hierarchy),
                                 versions, self.probabilities(model, versions, features))


class Select(ModelStage):
    inputs = (("dialog/*/attributes", AttributeGrounding),)

    def __init__(self, service):
        super().__init__(service)
        self.neighbourhoods: dict[tuple, Neighbourhood] = {}

    def __call__(self, grounding: AttributeGrounding) -> HierarchyCandidates:
        model, versions = self.hierarchies.of(grounding.state.agent)
        _, features = world_and_features(self.settings)
        h = grounding.state.hierarchy
        pools = pools_of(self.settings, h)
        place = (h.split_seed, tuple(h.split_fractions), tuple(h.sensitive), h.split)
        if place not in self.neighbourhoods:
            self.neighbourhoods[place] = Neighbourhood(features, pools[h.split]["classifier-train"])
        return select_hierarchy(grounding, model, features, pools, self.neighbourhoods[place],
                                self.probabilities(model, versions, features))


class Decide(ModelStage):
    inputs = (("dialog/*/hierarchy", HierarchyCandidates),)

    def __call__(self, candidates: HierarchyCandidates) -> SystemAct:
        model, _ = self.hierarchies.of(candidates.state.agent)
        world, _ = world_and_features(self.settings)
        return decide_hierarchy(candidates, model, world.attributes)


STAGES = {"nlu": Understand, "grounding": Ground, "selection": Select, "policy": Decide}
