"""What the trainer learns of a chapter 6 agent after each batch (section 6.5.2), from the
logged dialogs alone: the classifier from the answers (one epoch over the changed images,
thresholds and F1 again), the description history, and the learned levels from their
episodes, rebuilt from each turn's HierarchyCandidates and SystemAct. The same updates, in
the same order, as the in-process experiment's `run_phase`."""
from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from schemas.messages import HierarchyCandidates, Outcome, SystemAct
from services.skills.hierarchy.hierarchical_learned import Condition, HierarchicalPolicy, Step
from services.skills.hierarchy.hierarchical_static import StaticHierarchySettings
from services.runtime.seeding import turn_rng
from services.skills.hierarchy.hierarchical_candidates import DescriptionHistory
from services.skills.hierarchy.attribute_updates import AttributeKnowledge, Pretrained, update_classifier
from services.skills.hierarchy.hierarchy_model import HierarchyModel


@dataclass
class LoggedDialog:
    turns: list[tuple[HierarchyCandidates, SystemAct]]  # in turn order, the last one the guess
    outcome: Outcome


@dataclass
class HierarchyAgent:
    """The trainer's state of one agent: its classifier (with its optimiser), what it was
    taught, the description history and the levels."""

    net: object
    knowledge: AttributeKnowledge
    f1: np.ndarray
    history: DescriptionHistory
    condition: Condition
    policy: HierarchicalPolicy
    rewards: tuple[float, float, float]  # correct, wrong, per question

    @classmethod
    def reset(cls, pretrained: Pretrained, labels: np.ndarray, pools: dict, condition: Condition, seed: int,
              rewards, policy: HierarchicalPolicy | None = None) -> "HierarchyAgent":
        """A phase's start: the pretrained classifier and a new history; new levels unless given."""
        return cls(copy.deepcopy(pretrained.net), AttributeKnowledge.from_pretraining(labels, pools),
                   pretrained.validation["f1"], DescriptionHistory.empty(labels.shape[1]), condition,
                   policy or condition.policy(StaticHierarchySettings(), seed), tuple(rewards))

    def model(self) -> HierarchyModel:
        return HierarchyModel(self.net, self.f1, self.knowledge.known, self.history, self.condition, self.policy)

    def episode(self, dialog: LoggedDialog) -> tuple[dict[str, list[Step]], list[float]]:
        """Each level's carried-out steps and the dialog's reward per turn."""
        correct, wrong, query = self.rewards
        steps = {"clarification": [], "active": [], "decision": []}
        rewards = []
        for candidates, act in dialog.turns:
            turn = act.state.turn
            if act.act == "guess":
                rewards.append(correct if dialog.outcome.success else wrong)
            else:
                rewards.append(query)
            if "decision" in act.choices:
                steps["decision"].append(Step(turn, np.array(act.decision_rows), act.choices["decision"]))
            if act.act == "clarification" and "clarification" in act.choices:
                steps["clarification"].append(Step(turn, np.array(candidates.clarification_rows),
                                                   act.choices["clarification"]))
            if act.act in ("label_query", "example_query") and "active" in act.choices:
                steps["active"].append(Step(turn, np.array(candidates.action_rows), act.choices["active"]))
        return steps, rewards

    def learn(self, dialogs: list[LoggedDialog], batch: str, features: np.ndarray) -> int:
        """After the batch `batch` ("<seed>/<phase>/<number>"), dialogs in their order; returns
        the levels' transitions."""
        testing = any(d.outcome.state.phase == "testing" for d in dialogs)
        levels = {"clarification": self.policy.clarification, "active": self.policy.active,
                  "decision": self.policy.decision}
        answers = []
        for dialog in dialogs:
            steps, rewards = self.episode(dialog)
            for name, level in levels.items():
                if level is not None and steps[name] and not testing:
                    level.batch.append((steps[name], rewards))
            h = dialog.outcome.state.hierarchy
            answers += [(label.image, label.attribute, label.value) for label in h.labels]
        for dialog in dialogs:
            self.history.record(dialog.outcome.state.hierarchy.described, dialog.outcome.success)
        changed = self.knowledge.add(answers, turn_rng(*batch.split("/"), "validation"))
        self.f1 = update_classifier(self.net, features, self.knowledge, changed)["f1"]
        return self.policy.update()
