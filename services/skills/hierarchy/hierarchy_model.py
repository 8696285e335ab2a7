"""A chapter 6 agent's model, one artifact "<agent>.hierarchy" (npz, no pickle): the
attribute-net (weights, thresholds), its validation F1, which labels it was taught, the
description history, and the learned levels' weights. Grounding uses the net, selection
the net, F1, history and labels, policy the levels; the trainer announces a new version
after each batch."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.models.artifacts import (BOOL, FLOAT, INT, TEXT, check, content_hash, load_npz, module_arrays, module_state,
                                require, require_module, save_npz)
from services.skills.hierarchy.attribute_net import AttributeNet, AttributeNetSettings
from services.skills.hierarchy.hierarchical_learned import LEARNERS, Condition, HierarchicalPolicy
from services.skills.hierarchy.hierarchical_static import StaticHierarchySettings
from services.skills.hierarchy.hierarchical_candidates import DescriptionHistory
from services.models.announced import AnnouncedModels

LEVELS = ("clarification", "active", "decision")


def hierarchy_model(agent: str) -> str:
    return f"{agent}.hierarchy"


@dataclass
class HierarchyModel:
    net: AttributeNet
    f1: np.ndarray
    known: np.ndarray  # (images, attributes) bool: the labels the net was taught
    history: DescriptionHistory
    condition: Condition
    policy: HierarchicalPolicy

    def arrays(self) -> dict[str, np.ndarray]:
        arrays = module_arrays(self.net.network, "net")
        arrays.update({"net_thresholds": self.net.thresholds, "f1": np.asarray(self.f1), "known": self.known,
                       "history_used": self.history.used, "history_succeeded": self.history.succeeded,
                       "history_dialogs": np.array(self.history.dialogs),
                       "condition": np.array([self.condition.decision, self.condition.clarification,
                                              self.condition.al])})
        for name in LEVELS:
            level = getattr(self.policy, name)
            if level is not None:
                arrays.update({f"level.{name}.{i}": p for i, p in enumerate(level.parameters())})
        return arrays

    def content_hash(self) -> str:
        return content_hash(self.arrays())

    def save(self, path: Path) -> None:
        save_npz(path, self.arrays())

    @staticmethod
    def validate(arrays: dict[str, np.ndarray]) -> None:
        """Refuse (ArtifactError) arrays that are no hierarchy model: the net's parameters of one
        consistent shape, one threshold, F1 and history entry per attribute, a condition this code
        knows, and exactly the parameters of its learned levels."""
        first = require(arrays, "net.psi.0.weight", FLOAT, (None, None))
        attributes = require(arrays, "net.psi.2.weight", FLOAT, (None, first.shape[0])).shape[0]
        require_module(arrays, "net", AttributeNet(first.shape[1], attributes,
                                                   AttributeNetSettings(hidden=first.shape[0])).network)
        for name in ("net_thresholds", "f1", "history_used", "history_succeeded"):
            values = require(arrays, name, FLOAT, (attributes,))
            check(name.startswith("history") or ((values >= 0) & (values <= 1)).all(), f"{name}: outside [0, 1]")
        used, succeeded = arrays["history_used"], arrays["history_succeeded"]
        dialogs = int(require(arrays, "history_dialogs", INT, ()))
        check(((0 <= succeeded) & (succeeded <= used) & (used <= dialogs)).all(), "history: counts disagree")
        require(arrays, "known", BOOL, (None, attributes))
        decision, clarification, al = require(arrays, "condition", TEXT, (3,)).tolist()
        levels = ("static", *LEARNERS)
        check(decision in levels and clarification in (*levels, "none") and al in levels,
              f"condition {(decision, clarification, al)} is not one this code knows")
        policy = Condition(decision, clarification, al).policy(StaticHierarchySettings(), seed=0)
        expected = {f"level.{name}.{i}": p.shape for name in LEVELS if getattr(policy, name) is not None
                    for i, p in enumerate(getattr(policy, name).parameters())}
        given = {name for name in arrays if name.startswith("level.")}
        check(given == set(expected), f"levels: parameters {sorted(given)[:8]} are not {sorted(expected)[:8]}")
        for name, shape in expected.items():
            require(arrays, name, FLOAT, shape)

    @classmethod
    def load(cls, path: Path) -> "HierarchyModel":
        arrays = load_npz(path)
        cls.validate(arrays)
        state = module_state(arrays, "net")
        net = AttributeNet(state["psi.0.weight"].shape[1], state["psi.2.weight"].shape[0],
                           AttributeNetSettings(hidden=state["psi.0.weight"].shape[0]))
        net.network.load_state_dict(state)
        net.thresholds = arrays["net_thresholds"].copy()
        condition = Condition(*arrays["condition"].tolist())
        policy = condition.policy(StaticHierarchySettings(), seed=0)
        for name in LEVELS:
            level = getattr(policy, name)
            if level is not None:
                level.set_parameters([arrays[f"level.{name}.{i}"] for i in range(len(level.parameters()))])
        history = DescriptionHistory(arrays["history_used"].copy(), arrays["history_succeeded"].copy(),
                                     int(arrays["history_dialogs"]))
        return cls(net, arrays["f1"].copy(), arrays["known"].copy(), history, condition, policy)


class HierarchyModels(AnnouncedModels):
    """The "<agent>.hierarchy" models a service acts with (`of` raises LookupError before the
    agent's reset was announced)."""

    def __init__(self, service, store):
        super().__init__(service, store, ".hierarchy", HierarchyModel.load)
