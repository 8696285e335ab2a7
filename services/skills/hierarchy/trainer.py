"""The hierarchy skill's trainer hooks: an agent's attribute-net, description history and the
hierarchy's levels, pretrained and reset on a HierarchyReset, updated from each batch's logged
dialogs (services/skills/hierarchy/hierarchy_learning.py) at its TrainBarrier. Each agent's state is
checkpointed at every reset and barrier, and resumed at start; the turns of a batch not yet
served are in memory only (a barrier whose turns are missing asks the recorder for them)."""
from __future__ import annotations

import json
import logging
import os
import re
import time

import numpy as np

from schemas.codec import to_plain
from schemas.messages import HierarchyCandidates, HierarchyReset, ModelVersion, Outcome, SystemAct, TrainBarrier, Understanding
from services.skills.hierarchy.attribute_net import AttributeNetSettings
from services.skills.hierarchy.hierarchical_learned import Condition
from services.skills.hierarchy.attribute_updates import pretrain
from services.skills.hierarchy.hierarchy_checkpoint import load_agents, save_agent
from services.skills.hierarchy.hierarchy_learning import HierarchyAgent, LoggedDialog
from services.skills.hierarchy.hierarchy_model import hierarchy_model
from services.skills.objects.labels import labels_from_hierarchy
from services.worlds.context import policy_pool_cache

log = logging.getLogger(__name__)


def dialog_number(session: str, sessions: list[str]) -> int:
    """A batch's dialog order: experiments name sessions "...-d<n>"; others keep the barrier's order."""
    found = re.search(r"-d(\d+)$", session)
    return int(found.group(1)) if found else sessions.index(session)


class Trainer:
    def __init__(self, service):
        self.service = service
        self.directory = service.settings.run_dir / "hierarchy"
        self.agents, problems = load_agents(self.directory)
        for problem in problems:
            log.warning("chapter 6 checkpoint not resumed: %s", problem)
        self.pretrained: dict[tuple, object] = {}
        self.turns: dict[str, dict[int, dict]] = {}  # session -> turn -> candidates / act
        self.outcomes: dict[str, Outcome] = {}
        self.served: dict[str, ModelVersion] = self._load_served()  # reset request or batch -> its announcement
        for agent in self.agents:
            name = hierarchy_model(agent)
            if service.store.latest(name) is not None:
                service.models[name] = service.store.latest(name)
        service.on("trainer/hierarchy-reset", HierarchyReset, lambda reset, key: self._on_reset(reset))
        service.on("dialog/*/hierarchy", HierarchyCandidates, lambda message, key: self._keep_turn(message))

    def _on_reset(self, reset: HierarchyReset) -> None:
        if reset.request in self.served:  # re-sent
            self.service.emit(self.served[reset.request])
            return
        cache = policy_pool_cache(self.service.settings)
        labels, pools = cache.labels, cache.pools(reset.split_seed, reset.split_fractions, reset.sensitive)
        key = (reset.split_seed, tuple(reset.split_fractions), tuple(reset.sensitive), reset.pretrain_epochs)
        if key not in self.pretrained:
            self.pretrained[key] = pretrain(self.service.features, labels, pools,
                                            AttributeNetSettings(epochs=reset.pretrain_epochs))
        previous = self.agents.get(reset.agent)
        keep = previous.policy if reset.phase == "testing" and previous is not None else None
        if keep is not None:
            keep.freeze()
        agent = HierarchyAgent.reset(self.pretrained[key], labels, pools, Condition(*reset.levels), reset.seed,
                                     reset.rewards, keep)
        self.agents[reset.agent] = agent
        self._announce(reset.agent, reset.request, reset.request, {})

    def _announce(self, agent: str, served: str, barrier: str, metrics: dict[str, float]) -> ModelVersion:
        """Save the agent's model and its checkpoint, then announce: a trainer restarted after this
        resumes the agent as announced, and answers the request or batch `served` again."""
        name = hierarchy_model(agent)
        model = self.agents[agent].model()
        version, path = self.service.store.save(name, model, pinned=True)  # served.json names it: announced again
        self.service.models[name] = version
        announced = ModelVersion(name=name, version=version, content_hash=model.content_hash(),
                                 path=str(path.resolve()), barrier=barrier, metrics=metrics)
        save_agent(self.directory, agent, self.agents[agent])
        self.served[served] = announced
        self._keep_served()
        self.service.emit(announced)
        return announced

    def _load_served(self) -> dict[str, ModelVersion]:
        path = self.directory / "served.json"
        if not path.is_file():
            return {}
        try:
            return {key: ModelVersion(**value) for key, value in json.loads(path.read_text()).items()}
        except (ValueError, TypeError) as exc:
            log.warning("chapter 6: %s not resumed: %s", path, exc)
            return {}

    def _keep_served(self) -> None:
        path = self.directory / "served.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps({key: to_plain(value) for key, value in self.served.items()}))
        os.replace(tmp, path)

    def _keep_turn(self, message: HierarchyCandidates | SystemAct) -> bool:
        """Keep a turn's candidates or act; whether this trainer had not heard it yet."""
        state = message.state
        slot = "candidates" if isinstance(message, HierarchyCandidates) else "act"
        turn = self.turns.setdefault(state.session, {}).setdefault(state.turn, {})
        missed = slot not in turn
        turn[slot] = message
        return missed

    def _logged(self, sessions: list[str]) -> bool:
        """Every dialog's outcome, and each of its turns' candidates and act (the guess included)."""
        for session in sessions:
            outcome = self.outcomes.get(session)
            turns = self.turns.get(session, {})
            if outcome is None or any(len(turns.get(t, {})) < 2 for t in range(outcome.state.turn + 1)):
                return False
        return True

    def update(self, barrier: TrainBarrier) -> ModelVersion:
        served = f"{barrier.agent}|{barrier.batch}"  # conditions side by side share batch names
        if served in self.served:
            self.service.emit(self.served[served])
            return self.served[served]
        agent = self.agents[barrier.agent]
        order = sorted(set(barrier.sessions), key=lambda s: dialog_number(s, barrier.sessions))
        dialogs = []
        for session in order:
            outcome = self.outcomes.pop(session)
            turns = self.turns.pop(session)
            logged = [(turns[t]["candidates"], turns[t]["act"]) for t in range(outcome.state.turn + 1)]
            dialogs.append(LoggedDialog(logged, outcome))
        transitions = agent.learn(dialogs, barrier.batch, self.service.features)
        return self._announce(barrier.agent, served, barrier.batch, {
            "dialogs": float(len(dialogs)), "transitions": float(transitions),
            "mean_f1": float(np.mean(agent.f1)), "success": float(np.mean([d.outcome.success for d in dialogs]))})

    def on_understanding(self, understanding: Understanding) -> None:
        """Chapter 6's answers stay in the dialog's state (HierarchyState.labels, confirmed,
        denied): they are learned from its outcome, not turn by turn."""

    def on_decision(self, message: SystemAct, payload: bytes) -> None:
        self._keep_turn(message)

    def on_outcome(self, outcome: Outcome, payload: bytes) -> None:
        state = outcome.state
        self.outcomes[state.session] = outcome
        # what people and simulated users taught, for good
        self.service.commit_outcome(outcome, labels_from_hierarchy(state, outcome.target,
                                                                   self.service.world.attributes))

    def serve_barrier(self, since: float, barrier: TrainBarrier) -> bool:
        """Nothing to learn from a partial batch: wait for every dialog's turns (asking the recorder
        for those missed); whether the barrier must wait."""
        if f"{barrier.agent}|{barrier.batch}" in self.served or self._logged(barrier.sessions):
            self.update(barrier)
            return False
        if time.monotonic() - since >= self.service.RECOVER_AFTER_S:
            self.service.ask_recorder([s for s in barrier.sessions if not self._logged([s])])
        return True

    def heard_again(self, message, payload: bytes, waiting: set[str]) -> int:
        """The recorder's copy of a missed turn or outcome of a dialog a barrier waits for."""
        session = message.state.session
        if session not in waiting:
            return 0
        if isinstance(message, Outcome) and session not in self.outcomes:
            self.outcomes[session] = message
            return 1
        if isinstance(message, (HierarchyCandidates, SystemAct)):
            return int(self._keep_turn(message))
        return 0

    def idle(self) -> None:
        """Barriers are served by the trainer's queue."""
