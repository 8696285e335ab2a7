"""A chapter 6 agent's whole training state on disk, so a restarted trainer continues where it
stopped: <run_dir>/hierarchy/<agent>.hierarchy.npz (no pickle; strings as JSON in 0-d arrays).

Beyond what the announced model holds (services/skills/hierarchy/hierarchy_model.py), it keeps what the
next batches' updates depend on: the attribute-net's optimiser state (RMSProp's averages and its
decayed rate) and its shuffling generator, the labels the users taught and which images are
validation ones, the levels' learners and whether they still train, and the rewards. Written at
each reset and barrier, before the version answering it is announced.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from schemas.messages import valid_model_name
from services.models.artifacts import load_npz, module_arrays, module_state, save_npz
from services.skills.hierarchy.attribute_net import AttributeNet, AttributeNetSettings
from services.skills.hierarchy.hierarchical_learned import Condition
from services.skills.hierarchy.hierarchical_static import StaticHierarchySettings
from services.skills.hierarchy.hierarchical_candidates import DescriptionHistory
from services.skills.hierarchy.attribute_updates import AttributeKnowledge
from services.skills.hierarchy.hierarchy_learning import HierarchyAgent
from services.skills.hierarchy.hierarchy_model import LEVELS, hierarchy_model

SUFFIX = ".npz"


def checkpoint_path(folder: Path, agent: str) -> Path:
    name = hierarchy_model(agent)
    if not valid_model_name(name):  # an agent name from the bus must not lead outside the folder
        raise ValueError(f"agent {agent[:80]!r} is not a name")
    return Path(folder) / f"{name}{SUFFIX}"


def _text(value) -> np.ndarray:
    return np.array(json.dumps(value))


def agent_arrays(agent: HierarchyAgent) -> dict[str, np.ndarray]:
    net = agent.net
    arrays = module_arrays(net.network, "net")
    arrays["net_thresholds"] = np.asarray(net.thresholds)
    arrays["net_generator"] = net._generator.get_state().numpy()
    optimiser = None
    if net._optimiser is not None:
        state = net._optimiser.state_dict()
        optimiser = state["param_groups"]
        for index, values in state["state"].items():
            for key, value in values.items():
                arrays[f"optimiser.{index}.{key}"] = np.asarray(value.detach().numpy() if hasattr(value, "numpy")
                                                                else value)
    knowledge = agent.knowledge
    arrays.update({"knowledge_labels": knowledge.labels, "knowledge_known": knowledge.known,
                   "knowledge_validation": np.array(sorted(knowledge.validation), dtype=np.int64),
                   "f1": np.asarray(agent.f1), "history_used": agent.history.used,
                   "history_succeeded": agent.history.succeeded})
    levels = {}
    for name in LEVELS:
        level = getattr(agent.policy, name)
        if level is not None:
            if level.batch or level.dialog:
                raise ValueError(f"the {name} level holds episodes not yet learned from: checkpoint after update")
            levels[name] = {"kind": level.kind, "dim": level.dim, "seed": level.seed, "training": level.training}
            arrays.update({f"level.{name}.{i}": p for i, p in enumerate(level.parameters())})
    arrays["meta"] = _text({
        "net": {"dim": net.network.psi[0].in_features, "attributes": net.network.psi[2].out_features,
                "settings": dataclasses.asdict(net.settings)},
        "optimiser": optimiser, "validation_fraction": knowledge.validation_fraction,
        "history_dialogs": agent.history.dialogs,
        "condition": [agent.condition.decision, agent.condition.clarification, agent.condition.al],
        "clarify": agent.policy.clarify, "imitate": agent.policy.imitate, "levels": levels,
        "rewards": list(agent.rewards)})
    return arrays


def agent_from_arrays(arrays: dict[str, np.ndarray]) -> HierarchyAgent:
    import torch
    meta = json.loads(str(arrays["meta"]))
    net = AttributeNet(meta["net"]["dim"], meta["net"]["attributes"], AttributeNetSettings(**meta["net"]["settings"]))
    net.network.load_state_dict(module_state(arrays, "net"))
    net.thresholds = arrays["net_thresholds"].copy()
    net._generator.set_state(torch.as_tensor(arrays["net_generator"]))
    if meta["optimiser"] is not None:
        net._optimiser = torch.optim.RMSprop(net.network.parameters(), lr=net.settings.learning_rate)
        state: dict[int, dict] = {}
        for name, value in arrays.items():
            if name.startswith("optimiser."):
                _, index, key = name.split(".", 2)
                state.setdefault(int(index), {})[key] = torch.as_tensor(value.copy())
        net._optimiser.load_state_dict({"state": state, "param_groups": meta["optimiser"]})
    knowledge = AttributeKnowledge(arrays["knowledge_labels"].copy(), arrays["knowledge_known"].copy(),
                                   set(arrays["knowledge_validation"].tolist()), meta["validation_fraction"])
    history = DescriptionHistory(arrays["history_used"].copy(), arrays["history_succeeded"].copy(),
                                 meta["history_dialogs"])
    condition = Condition(*meta["condition"])
    policy = condition.policy(StaticHierarchySettings(), seed=0)
    policy.clarify, policy.imitate = meta["clarify"], meta["imitate"]
    for name in LEVELS:
        level = getattr(policy, name)
        if level is None:
            continue
        saved = meta["levels"][name]
        if (saved["kind"], saved["dim"]) != (level.kind, level.dim):
            raise ValueError(f"the {name} level is a {saved['kind']} of {saved['dim']} features, not its condition's")
        level.seed, level.training = saved["seed"], saved["training"]
        level.set_parameters([arrays[f"level.{name}.{i}"] for i in range(len(level.parameters()))])
    return HierarchyAgent(net, knowledge, arrays["f1"].copy(), history, condition, policy, tuple(meta["rewards"]))


def save_agent(folder: Path, agent_name: str, agent: HierarchyAgent) -> Path:
    path = checkpoint_path(folder, agent_name)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_npz(path, agent_arrays(agent))
    return path


def load_agents(folder: Path) -> tuple[dict[str, HierarchyAgent], list[str]]:
    """Every agent checkpointed in folder, and the problems of those that could not be read."""
    agents, problems = {}, []
    for path in sorted(Path(folder).glob(f"*.hierarchy{SUFFIX}")) if Path(folder).is_dir() else []:
        name = path.name.removesuffix(f".hierarchy{SUFFIX}")
        try:
            agents[name] = agent_from_arrays(load_npz(path))
        except Exception as exc:  # a torn or foreign file: that agent starts over at its next reset
            problems.append(f"{path}: {type(exc).__name__}: {exc}")
    return agents, problems
