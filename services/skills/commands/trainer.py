"""The commands skill's trainer hooks: an agent's parser and KTD-Q policy, reset on a
CommandReset, learned at each CommandBarrier from its logged command dialogs (or, deployed, from
each dialog as it ends; services/skills/commands/command_learning.py). Every command dialog is in a
durable log; the models resume from the store."""
from __future__ import annotations

import copy
import time

from schemas.messages import CommandBarrier, CommandReset, Committed, ModelVersion, Outcome, SystemAct, Understanding
from services.skills.commands.knowledge_base import KnowledgeBase
from services.skills.commands.ccg.parser import SemanticParser
from services.skills.commands.command_parser import parser_model
from services.skills.commands.command_ktdq import CommandPolicy
from services.skills.commands.command_learning import CommandAgentModels, CommandDialogLog, learn_continuously
from services.models.names import command_policy_model
from services.worlds.context import office_world


class Trainer:
    def __init__(self, service):
        self.service = service
        self.office = office_world(service.settings)
        self.office_kb = KnowledgeBase(self.office)
        self.log = CommandDialogLog(service.settings.run_dir / "commands")
        self.agents: dict[str, CommandAgentModels] = {}
        self.barriers: list[tuple[float, CommandBarrier]] = []
        self.served: dict[str, list[ModelVersion]] = {}  # reset request or batch -> its announcements
        for agent in self.log.agents():
            self._resume(agent)
        service.on("trainer/command-reset", CommandReset, lambda reset, key: self._on_reset(reset))
        service.on("trainer/command-barrier", CommandBarrier, lambda barrier, key: self._on_barrier(barrier))

    def _resume(self, agent: str) -> None:
        goals, _, ready, outcomes = self.log.load(agent)
        models = CommandAgentModels.fresh(self.office, goals)
        models.policy_ready = ready
        parser, policy = parser_model(agent), command_policy_model(agent)
        service = self.service
        if (found := service.load_latest(parser, lambda path: SemanticParser.load(self.office, path))) is not None:
            service.models[parser], models.parser = found
        if (found := service.load_latest(policy, CommandPolicy.load)) is not None:
            service.models[policy], models.policy = found
        models.dialogs = {o.state.session: o for o in outcomes}
        self.agents[agent] = models

    def _agent(self, agent: str) -> CommandAgentModels:
        """An agent never reset (e.g. a person chatting) starts from the seed over every goal."""
        if agent not in self.agents:
            every = list(range(len(self.office.goals())))
            self.log.reset(agent, every, "", False)
            self.agents[agent] = CommandAgentModels.fresh(self.office, every)
        return self.agents[agent]

    def _on_reset(self, reset: CommandReset) -> None:
        if reset.request not in self.served:
            models = CommandAgentModels.fresh(self.office, reset.goals)
            if reset.policy_from:
                source = self._agent(reset.policy_from)
                models.policy, models.policy_ready = copy.deepcopy(source.policy), source.policy_ready
            self.log.reset(reset.agent, reset.goals, reset.policy_from, models.policy_ready)
            self.agents[reset.agent] = models
            self.served[reset.request] = self._announce(reset.agent, reset.request,
                                                        {"seed_pairs": float(len(models.seed_pairs))})
        for announced in self.served[reset.request]:  # a re-sent request is answered again
            self.service.emit(announced)

    def _announce(self, agent: str, barrier: str | None, metrics: dict[str, float],
                  policy: bool = True) -> list[ModelVersion]:
        models = self.agents[agent]
        announced = []
        chosen = [(parser_model(agent), models.parser)]
        if policy:
            chosen.append((command_policy_model(agent), models.policy))
        for name, model in chosen:
            version, path = self.service.store.save(name, model)
            self.service.models[name] = version
            announced.append(ModelVersion(name=name, version=version, content_hash=model.content_hash(),
                                          path=str(path.resolve()), barrier=barrier, metrics=metrics))
        return announced

    def on_outcome(self, outcome: Outcome, payload: bytes) -> None:
        state = outcome.state
        models = self._agent(state.agent)
        new = state.session not in models.dialogs  # an outcome is re-sent until it is acknowledged
        if new:
            self.log.add(state.agent, outcome)
            models.dialogs[state.session] = outcome
        self.service.emit(Committed(session=state.session, labels=0))  # only after the log's fsync
        if new and self.service.settings.train_schedule == "continuous":  # deployed: learn from each dialog
            was_ready = models.policy_ready
            metrics, policy_ready = learn_continuously(models, state.session, self.office_kb)
            if policy_ready and not was_ready:
                self.log.mark_ready(state.agent)
            for announced in self._announce(state.agent, None, metrics, policy=policy_ready):
                self.service.emit(announced)
        self._serve_barriers()

    def on_understanding(self, understanding: Understanding) -> None:
        """Chapter 3 learns its parser from whole dialogs: the outcome holds every turn."""

    def on_decision(self, message: SystemAct, payload: bytes) -> None:
        """The policy learns from the logged outcomes, which hold every turn."""

    def heard_again(self, message, payload: bytes, waiting: set[str]) -> int:
        return 0  # the durable log holds every dialog the trainer acknowledged

    def _on_barrier(self, barrier: CommandBarrier) -> None:
        self.barriers.append((time.monotonic(), barrier))
        self._serve_barriers()

    def _serve_barriers(self) -> None:
        waiting = []
        for since, barrier in self.barriers:
            if barrier.batch not in self.served:
                models = self._agent(barrier.agent)
                if not set(barrier.sessions) <= set(models.dialogs) and \
                        time.monotonic() - since <= self.service.BARRIER_WAIT_S:
                    waiting.append((since, barrier))
                    continue
                metrics = {"dialogs": float(len(models.dialogs))}
                if barrier.parser:
                    metrics |= {f"parser_{k}": v for k, v in models.learn_parser(self.office_kb).items()}
                if barrier.policy:
                    metrics |= {f"policy_{k}": v for k, v in models.learn_policy(barrier.sessions, barrier.policy).items()}
                    if barrier.policy == "imitate":
                        self.log.mark_ready(barrier.agent)
                self.served[barrier.batch] = self._announce(barrier.agent, barrier.batch, metrics)
            for announced in self.served[barrier.batch]:
                self.service.emit(announced)
        self.barriers = waiting

    def idle(self) -> None:
        self._serve_barriers()
