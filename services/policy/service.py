"""policy on the bus: Candidates -> SystemAct.

Chapter 4 dialogs (no `state.policy`) are decided by the static agent the state names.
Chapter 5 dialogs name their policy: "static" (section 5.4.4), or a learned policy model
whose weights the trainer announces as a ModelVersion "<agent>.policy"; in the
initialisation phase the static policy acts while the learned one learns from its dialogs.
Chapter 6 dialogs (HierarchyCandidates) are decided by the hierarchy of the agent's model
"<agent>.hierarchy" (choose_turn), which says the row each learned level chose.
Chapter 3 dialogs (CommandCandidates) are decided by the static policy or the agent's KTD-Q
"<agent>.command-policy" (decide_command).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from schemas.messages import Candidates, CommandCandidates, HierarchyCandidates, ModelVersion, SystemAct
from services.policy.command_decide import decide_command
from services.policy.command_ktdq import CommandPolicy
from services.policy.hierarchical_learned import choose_turn
from services.policy.oal import decide_oal
from services.policy.reinforce import ReinforcePolicy
from services.policy.static import agent_for, decide
from services.runtime.seeding import turn_rng
from services.runtime.service import Service
from services.selection.hierarchical_candidates import TurnCandidates
from services.selection.service import as_action, as_query
from services.trainer.hierarchy_model import HierarchyModel, HierarchyModels
from services.trainer.model_store import AnnouncedModels, ModelStore
from services.worlds.context import office_world, world_and_features

HIERARCHY_ACTS = {"clarify": "clarification", "label": "label_query", "example": "example_query"}


HIERARCHY_QUESTIONS = {"clarify": "Does the property '{}' apply to the image you want?",
                       "label": "Does the property '{}' apply to this image?",
                       "example": "Which of these images has the property '{}'?"}


def decide_hierarchy(candidates: HierarchyCandidates, model: HierarchyModel, attributes: list[str]) -> SystemAct:
    """Chapter 6: pi_C, pi_AL and pi_D of the agent's model choose (learned levels explore in
    the initialisation and training phases, not in testing). The act's text names the
    attribute by its word (`attributes`: the world's), so that logs read as the dialog went."""
    state = candidates.state
    h = state.hierarchy
    policy = model.policy
    policy.imitate = state.phase == "initialisation"
    for level in policy.learners:
        level.training = state.phase != "testing"
        level.pending = None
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


class PolicyService(Service):
    name = "policy"

    def setup(self) -> None:
        self.store = ModelStore(self.settings.run_dir / "models")
        self.learned = AnnouncedModels(self, self.store, ".policy", ReinforcePolicy.load, warm_start=True)
        self.hierarchies = HierarchyModels(self, self.store)
        self.office = office_world(self.settings)
        self.command_policies = AnnouncedModels(self, self.store, ".command-policy", CommandPolicy.load,
                                                warm_start=True)
        self.on_models(self._on_model)
        self.on("dialog/*/command-candidates", CommandCandidates, self._on_command_candidates)
        self.on("dialog/*/candidates", Candidates, self._on_candidates)
        self.on("dialog/*/hierarchy", HierarchyCandidates, self._on_hierarchy)

    def _on_hierarchy(self, candidates: HierarchyCandidates, key: str) -> None:
        model, _ = self.hierarchies.of(candidates.state.agent)
        world, _ = world_and_features(self.settings)  # cached: loaded at the first chapter 6 dialog
        self.emit(decide_hierarchy(candidates, model, world.attributes))

    def _on_command_candidates(self, candidates: CommandCandidates, key: str) -> None:
        policy, versions = self.command_policies.get(candidates.state.agent)  # none yet: the static policy
        self.emit(decide_command(candidates, policy, self.office, versions))

    def _on_model(self, announced: ModelVersion) -> None:
        for models in (self.hierarchies, self.command_policies, self.learned):
            if models.take(announced):  # each kind takes only its own names
                return

    def _on_candidates(self, candidates: Candidates, key: str) -> None:
        state = candidates.state
        rng = turn_rng(state.seed, state.turn, "policy")
        if not state.policy:
            self.emit(decide(agent_for(state.agent), candidates, rng))
            return
        learned = None
        if state.policy != "static" and state.phase != "initialisation":
            learned = self.learned.loaded.get(state.policy) or ReinforcePolicy()  # not updated yet: uniform
        self.emit(decide_oal(candidates, learned, rng))
