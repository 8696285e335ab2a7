"""trainer on the bus: answers -> durable labels -> retrained classifiers -> ModelVersion;
logged episodes -> an updated dialog policy (chapter 5) -> ModelVersion; chapter 6: the
attribute-net, the description history and the hierarchy's levels of an agent, pretrained
and reset on a HierarchyReset, updated from each batch's logged dialogs (hierarchy_learning);
chapter 3: an agent's parser and KTD-Q policy, reset on a CommandReset, learned at each
CommandBarrier from its logged command dialogs (command_learning).

Labels are stored (committed to SQLite) as they arrive. The classifiers of the predicates
that got new labels, or were heard for the first time, are refit on a schedule:
continuous (deployment: once `train_min_labels` new labels arrived, at most every
`train_interval_s`) or barrier (experiments: when a TrainBarrier says a batch of dialogs is
over; the simulator waits for the version that answers it). Model files are also served
on opal/<ns>/artifacts/<name>/<version>, for services on other hosts. Runs in its own
process, so it never blocks a dialog.

A trainer restarted mid-batch missed the turns published while it was down; a barrier whose
dialogs are not all in asks the recorder for them (services/recorder/sessions.py).
"""
from __future__ import annotations

import copy
import dataclasses
import json
import logging
import math
import os
import re
import threading
import time
from collections import OrderedDict

import numpy as np

from schemas.codec import DecodeError, decode, decode_envelope, encode, to_plain
from schemas.messages import (Candidates, CommandBarrier, CommandReset, Committed, HierarchyCandidates, HierarchyReset,
                              Label, ModelVersion, Outcome, SystemAct, TrainBarrier, Understanding, valid_model_name)
from services.grounding.attribute_net import AttributeNetSettings
from services.grounding.embedding_bank import EmbeddingBank, bank_loader
from services.grounding.text_encoder import TextEncoder
from services.grounding.classifiers import ClassifierBank, Contexts, PredicateModel, fit_labels
from services.grounding.knowledge_base import KnowledgeBase
from services.nlu.ccg.parser import SemanticParser
from services.nlu.command_parser import parser_model
from services.policy.command_ktdq import CommandPolicy
from services.policy.episodes import episodes_from_messages
from services.policy.hierarchical_learned import Condition
from services.policy.oal import LEARNING_RATE
from services.policy.reinforce import ReinforcePolicy
from services.recorder.sessions import QUERY, messages_of_reply
from services.runtime.service import Service
from services.trainer.attribute_updates import pretrain
from services.trainer.command_learning import CommandAgentModels, CommandDialogLog, learn_continuously
from services.trainer.hierarchy_checkpoint import load_agents, save_agent
from services.trainer.hierarchy_learning import HierarchyAgent, LoggedDialog
from services.trainer.hierarchy_model import hierarchy_model
from services.trainer.label_store import LabelStore, WriteRefused
from services.trainer.labels import labels_from_answer, labels_from_dialog, labels_from_hierarchy
from services.trainer.model_store import ModelStore, classifiers_model, command_policy_model
from services.worlds.context import feature_contexts, office_world, policy_pool_cache, world_and_features

log = logging.getLogger(__name__)


def train_bank(store: LabelStore, agent: str, features: np.ndarray, contexts: Contexts,
               previous: ClassifierBank | None, changed: set[str] | None, seed: int,
               confidence: str = "kappa") -> ClassifierBank:
    """Refit the predicates in `changed` (all when None); keep the others from `previous`."""
    models = {}
    for predicate in store.heard(agent):
        if previous is not None and changed is not None and predicate not in changed and predicate in previous:
            models[predicate] = previous.models[predicate]
            continue
        models[predicate] = fit_labels(predicate, store.labels(agent, predicate), features, contexts, seed, confidence)
    usage, dialogs = store.usage(agent)
    return ClassifierBank(models, features.shape[1], contexts, usage, dialogs)


def record_labels(store: LabelStore, agent: str, previous: ClassifierBank | None, dim: int,
                  contexts: Contexts) -> ClassifierBank:
    """Every label and heard predicate so far, with `previous`'s classifiers unchanged (none for a
    predicate it has none for): chapter 4's thesis protocol refits the classifiers between rounds
    (l.663), while what the agent heard and was told grows with each dialog."""
    models = {}
    for predicate in store.heard(agent):
        labels = store.labels(agent, predicate)
        objects = np.array(sorted(labels), dtype=np.int64)
        positives = sum(labels.values())
        kept = previous.models.get(predicate) if previous is not None else None
        frozen = kept if kept is not None and kept.has_classifier else PredicateModel(predicate, 0, 0)
        models[predicate] = dataclasses.replace(frozen, positives=positives, negatives=len(labels) - positives,
                                                labeled=objects)
    usage, dialogs = store.usage(agent)
    return ClassifierBank(models, dim, contexts, usage, dialogs)


def dialog_number(session: str, sessions: list[str]) -> int:
    """A batch's dialog order: experiments name sessions "...-d<n>"; others keep the barrier's order."""
    found = re.search(r"-d(\d+)$", session)
    return int(found.group(1)) if found else sessions.index(session)


class TrainerService(Service):
    name = "trainer"
    BARRIER_WAIT_S = 10.0  # a barrier whose outcomes have not all arrived by then is served anyway
    RECOVER_AFTER_S = 2.0  # a barrier's dialogs incomplete this long: ask the recorder what this trainer missed
    RECOVER_EVERY_S = 10.0  # again this often while they stay incomplete (the recorder may be restarting too)
    OPEN_DIALOGS = 10_000  # policy-learning dialogs whose decisions are held until their outcome

    def setup(self) -> None:
        self.world, self.features = world_and_features(self.settings)
        self.contexts = feature_contexts(self.settings)
        self.labels = LabelStore(self.settings.run_dir / "labels.sqlite")
        self.store = ModelStore(self.settings.run_dir / "models")
        self.banks: dict[str, ClassifierBank] = {}
        self.announced: dict[str, ModelVersion] = {}  # model name -> latest announcement
        self.changed: dict[str, set[str]] = {}  # agent -> predicates to refit
        self.new_labels: dict[str, int] = {}  # agent -> labels since its last retrain
        self.last_trained: dict[str, float] = {}
        self.barriers: list[tuple[float, TrainBarrier]] = []  # waiting for their dialogs' outcomes
        self.asked_recorder: dict[str, float] = {}  # session -> when the recorder was last asked for it
        self.recovered_batches: set[str] = set()  # policy barriers whose missed decisions were asked for
        self.recovered = 0  # missed dialog messages the recorder gave back
        self.policies: dict[str, ReinforcePolicy] = {}  # learned dialog policies, by model name
        self.decisions: OrderedDict[str, dict] = OrderedDict()  # open policy-learning dialogs' messages
        self.last_turns: OrderedDict[str, int] = OrderedDict()  # finished ones: the turn of their guess
        self.encoder = TextEncoder(self.settings.cache_dir)  # MiniLM loads at its first use
        load_bank = bank_loader(self.encoder, self.features.shape)
        for agent in self.labels.agents():  # resume after a restart
            name = classifiers_model(agent)
            found = self._load_latest(name, load_bank)
            if found is not None:
                self.models[name], self.banks[agent] = found
            # labels may have been stored after the last saved version: refit everything once
            self.changed[agent] = set(self.labels.heard(agent))
        self.on("dialog/*/nlu", Understanding, self._on_understanding)
        self.on("dialog/*/outcome", Outcome, self._on_outcome)
        self.on("labels", Label, self._on_label)
        self.on("trainer/barrier", TrainBarrier, lambda barrier, key: self._on_barrier(barrier))
        self.on("dialog/*/candidates", Candidates, self._on_decision)
        self.on("dialog/*/system", SystemAct, self._on_decision)
        self.serve("artifacts/**", self._serve_artifact)
        # chapter 6: each agent's state is checkpointed at every reset and barrier, and resumed here;
        # the turns of a batch not yet served are in memory only
        self.hierarchy_dir = self.settings.run_dir / "hierarchy"
        self.hierarchy_agents, problems = load_agents(self.hierarchy_dir)
        for problem in problems:
            log.warning("chapter 6 checkpoint not resumed: %s", problem)
        self.pretrained: dict[tuple, object] = {}
        self.hierarchy_turns: dict[str, dict[int, dict]] = {}  # session -> turn -> candidates / act
        self.hierarchy_outcomes: dict[str, Outcome] = {}
        self.hierarchy_served: dict[str, ModelVersion] = self._served_hierarchy()  # reset request or batch -> its announcement
        for agent in self.hierarchy_agents:
            name = hierarchy_model(agent)
            if self.store.latest(name) is not None:
                self.models[name] = self.store.latest(name)
        self.on("trainer/hierarchy-reset", HierarchyReset, lambda reset, key: self._on_hierarchy_reset(reset))
        self.on("dialog/*/hierarchy", HierarchyCandidates, self._on_hierarchy_turn)
        # chapter 3: every command dialog is in a durable log; the models resume from the store
        self.office = office_world(self.settings)
        self.office_kb = KnowledgeBase(self.office)
        self.command_log = CommandDialogLog(self.settings.run_dir / "commands")
        self.command_agents: dict[str, CommandAgentModels] = {}
        self.command_barriers: list[tuple[float, CommandBarrier]] = []
        self.command_served: dict[str, list[ModelVersion]] = {}  # reset request or batch -> its announcements
        for agent in self.command_log.agents():
            self._resume_command_agent(agent)
        self.on("trainer/command-reset", CommandReset, lambda reset, key: self._on_command_reset(reset))
        self.on("trainer/command-barrier", CommandBarrier, lambda barrier, key: self._on_command_barrier(barrier))

    def _load_latest(self, name: str, load):
        """(version, model) of the newest version this trainer wrote that loads, or None; a
        corrupt one is quarantined with one BusError (never a crash loop)."""
        return self.store.load_latest(name, load, lambda error: self.report_error(f"models/{name}", error), own=True)

    # -- labels ---------------------------------------------------------------
    def _learn(self, labels: list[Label], publish: bool) -> None:
        """Store labels (committed before anything else happens); remember what to refit."""
        for label in self.labels.add(labels):  # heard in the same commit
            self.changed.setdefault(label.agent, set()).add(label.predicate)
            self.new_labels[label.agent] = self.new_labels.get(label.agent, 0) + 1
            if publish:
                self.emit(label)

    def _guarded(self, key: str, work) -> None:
        """A write the disk refuses (a full disk: the label store's, a model save) pauses it with one
        BusError, not one per dialog (each fails on its own key); a dialog whose labels are not
        stored stays unacknowledged (no Committed), so the edge re-sends it, and the store logs one
        line once a write succeeds again."""
        def storing() -> None:
            try:
                work()
            except WriteRefused as refused:
                self.report_error(key, str(refused), quiet=not refused.first)
        super()._guarded(key, storing)

    def _on_understanding(self, understanding: Understanding, key: str) -> None:
        agent = understanding.state.agent
        if understanding.intent == "describe":
            self.changed.setdefault(agent, set()).update(self.labels.hear(agent, understanding.predicates))
        elif understanding.intent == "answer" and understanding.answer is not None:
            self._learn(labels_from_answer(understanding.state, understanding.answer), publish=True)
        self._maybe_retrain(agent)

    def _on_label(self, label: Label, key: str) -> None:
        """Labels from elsewhere (another trainer, a replay, a tool) join the store too."""
        self._learn([label], publish=False)
        self._maybe_retrain(label.agent)

    # -- a learned dialog policy's episodes (chapter 5) ---------------------------
    @staticmethod
    def _learns_policy(state) -> bool:
        """Dialogs whose episodes update a learned policy: it acts, or learns from the static one."""
        return state.policy not in ("", "static") and state.training

    # -- chapter 6's hierarchy ------------------------------------------------------
    def _on_hierarchy_reset(self, reset: HierarchyReset) -> None:
        if reset.request in self.hierarchy_served:  # re-sent
            self.emit(self.hierarchy_served[reset.request])
            return
        cache = policy_pool_cache(self.settings)
        labels, pools = cache.labels, cache.pools(reset.split_seed, reset.split_fractions, reset.sensitive)
        key = (reset.split_seed, tuple(reset.split_fractions), tuple(reset.sensitive), reset.pretrain_epochs)
        if key not in self.pretrained:
            self.pretrained[key] = pretrain(self.features, labels, pools,
                                            AttributeNetSettings(epochs=reset.pretrain_epochs))
        previous = self.hierarchy_agents.get(reset.agent)
        keep = previous.policy if reset.phase == "testing" and previous is not None else None
        if keep is not None:
            keep.freeze()
        agent = HierarchyAgent.reset(self.pretrained[key], labels, pools, Condition(*reset.levels), reset.seed,
                                     reset.rewards, keep)
        self.hierarchy_agents[reset.agent] = agent
        self._announce_hierarchy(reset.agent, reset.request, reset.request, {})

    def _announce_hierarchy(self, agent: str, served: str, barrier: str, metrics: dict[str, float]) -> ModelVersion:
        """Save the agent's model and its checkpoint, then announce: a trainer restarted after this
        resumes the agent as announced, and answers the request or batch `served` again."""
        name = hierarchy_model(agent)
        model = self.hierarchy_agents[agent].model()
        version, path = self.store.save(name, model, pinned=True)  # served.json names it: announced again
        self.models[name] = version
        announced = ModelVersion(name=name, version=version, content_hash=model.content_hash(),
                                 path=str(path.resolve()), barrier=barrier, metrics=metrics)
        save_agent(self.hierarchy_dir, agent, self.hierarchy_agents[agent])
        self.hierarchy_served[served] = announced
        self._keep_served_hierarchy()
        self.emit(announced)
        return announced

    def _served_hierarchy(self) -> dict[str, ModelVersion]:
        path = self.hierarchy_dir / "served.json"
        if not path.is_file():
            return {}
        try:
            return {key: ModelVersion(**value) for key, value in json.loads(path.read_text()).items()}
        except (ValueError, TypeError) as exc:
            log.warning("chapter 6: %s not resumed: %s", path, exc)
            return {}

    def _keep_served_hierarchy(self) -> None:
        path = self.hierarchy_dir / "served.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps({key: to_plain(value) for key, value in self.hierarchy_served.items()}))
        os.replace(tmp, path)

    def _on_hierarchy_turn(self, message: HierarchyCandidates | SystemAct, key: str = "") -> bool:
        """Keep a turn's candidates or act; whether this trainer had not heard it yet."""
        state = message.state
        slot = "candidates" if isinstance(message, HierarchyCandidates) else "act"
        turn = self.hierarchy_turns.setdefault(state.session, {}).setdefault(state.turn, {})
        missed = slot not in turn
        turn[slot] = message
        return missed

    def _hierarchy_logged(self, sessions: list[str]) -> bool:
        """Every dialog's outcome, and each of its turns' candidates and act (the guess included)."""
        for session in sessions:
            outcome = self.hierarchy_outcomes.get(session)
            turns = self.hierarchy_turns.get(session, {})
            if outcome is None or any(len(turns.get(t, {})) < 2 for t in range(outcome.state.turn + 1)):
                return False
        return True

    def update_hierarchy(self, barrier: TrainBarrier) -> ModelVersion:
        served = f"{barrier.agent}|{barrier.batch}"  # conditions side by side share batch names
        if served in self.hierarchy_served:
            self.emit(self.hierarchy_served[served])
            return self.hierarchy_served[served]
        agent = self.hierarchy_agents[barrier.agent]
        order = sorted(set(barrier.sessions), key=lambda s: dialog_number(s, barrier.sessions))
        dialogs = []
        for session in order:
            outcome = self.hierarchy_outcomes.pop(session)
            turns = self.hierarchy_turns.pop(session)
            logged = [(turns[t]["candidates"], turns[t]["act"]) for t in range(outcome.state.turn + 1)]
            dialogs.append(LoggedDialog(logged, outcome))
        transitions = agent.learn(dialogs, barrier.batch, self.features)
        return self._announce_hierarchy(barrier.agent, served, barrier.batch, {
            "dialogs": float(len(dialogs)), "transitions": float(transitions),
            "mean_f1": float(np.mean(agent.f1)), "success": float(np.mean([d.outcome.success for d in dialogs]))})

    def _on_decision(self, message: Candidates | SystemAct, key: str) -> None:
        """Held in memory until the dialog's Outcome, then committed with it in one transaction
        (a commit per turn would fall behind the dialogs); a trainer restarted mid-dialog lacks
        some decisions, and the episode is then left out."""
        state = message.state
        if state.hierarchy is not None:
            self._on_hierarchy_turn(message)
            return
        if not self._learns_policy(state):
            return
        if state.session in self.last_turns:  # it came after the dialog's outcome
            self.labels.keep_decisions(state.session, [(state.turn, message.KIND, encode(message))])
        else:
            turns = self.decisions.setdefault(state.session, {})
            turns[(state.turn, message.KIND)] = encode(message)
            self.decisions.move_to_end(state.session)
            while len(self.decisions) > self.OPEN_DIALOGS:  # dialogs whose outcome never came
                self.decisions.popitem(last=False)

    def _decided(self, sessions: list[str]) -> bool:
        """Whether the guess of each of these dialogs has been kept too: a SystemAct may come in
        after the Outcome (they are published by different services)."""
        return all(self.labels.has_decision(s, self.last_turns[s], "SystemAct") for s in set(sessions)
                   if s in self.last_turns)

    def update_policy(self, barrier: TrainBarrier) -> ModelVersion:
        """REINFORCE on the barrier's logged episodes (services/policy/reinforce.py); announce it.
        A barrier already served (re-sent, or after a restart) announces its version again."""
        name = barrier.policy
        served = self.labels.policy_update(barrier.batch)
        if served is not None:
            policy = ReinforcePolicy.load(self.store.path(name, served))
            announced = ModelVersion(name=name, version=served, content_hash=policy.content_hash(),
                                     path=str(self.store.path(name, served).resolve()), barrier=barrier.batch)
            self.emit(announced)
            return announced
        if name not in self.policies:
            found = self._load_latest(name, ReinforcePolicy.load)
            self.policies[name] = found[1] if found else ReinforcePolicy(learning_rate=LEARNING_RATE)
        messages = [decode(payload) for payload in self.labels.decisions(barrier.sessions)]
        episodes = episodes_from_messages(messages)
        policy = self.policies[name]
        mean_return = policy.update(episodes)
        version, path = self.store.save(name, policy, pinned=True)  # a re-sent barrier loads it again
        self.labels.record_policy_update(barrier.batch, version)
        self.models[name] = version
        announced = ModelVersion(name=name, version=version, content_hash=policy.content_hash(),
                                 path=str(path.resolve()), barrier=barrier.batch,
                                 metrics={"episodes": float(len(episodes)), "dialogs": float(len(set(barrier.sessions))),
                                          "mean_return": mean_return})
        self.emit(announced)
        return announced

    # -- chapter 3's command dialogs -------------------------------------------------
    def _resume_command_agent(self, agent: str) -> None:
        goals, _, ready, outcomes = self.command_log.load(agent)
        models = CommandAgentModels.fresh(self.office, goals)
        models.policy_ready = ready
        parser, policy = parser_model(agent), command_policy_model(agent)
        if (found := self._load_latest(parser, lambda path: SemanticParser.load(self.office, path))) is not None:
            self.models[parser], models.parser = found
        if (found := self._load_latest(policy, CommandPolicy.load)) is not None:
            self.models[policy], models.policy = found
        models.dialogs = {o.state.session: o for o in outcomes}
        self.command_agents[agent] = models

    def _command_agent(self, agent: str) -> CommandAgentModels:
        """An agent never reset (e.g. a person chatting) starts from the seed over every goal."""
        if agent not in self.command_agents:
            every = list(range(len(self.office.goals())))
            self.command_log.reset(agent, every, "", False)
            self.command_agents[agent] = CommandAgentModels.fresh(self.office, every)
        return self.command_agents[agent]

    def _on_command_reset(self, reset: CommandReset) -> None:
        if reset.request not in self.command_served:
            models = CommandAgentModels.fresh(self.office, reset.goals)
            if reset.policy_from:
                source = self._command_agent(reset.policy_from)
                models.policy, models.policy_ready = copy.deepcopy(source.policy), source.policy_ready
            self.command_log.reset(reset.agent, reset.goals, reset.policy_from, models.policy_ready)
            self.command_agents[reset.agent] = models
            self.command_served[reset.request] = self._announce_command_models(
                reset.agent, reset.request, {"seed_pairs": float(len(models.seed_pairs))})
        for announced in self.command_served[reset.request]:  # a re-sent request is answered again
            self.emit(announced)

    def _announce_command_models(self, agent: str, barrier: str | None, metrics: dict[str, float],
                                 policy: bool = True) -> list[ModelVersion]:
        models = self.command_agents[agent]
        announced = []
        chosen = [(parser_model(agent), models.parser)]
        if policy:
            chosen.append((command_policy_model(agent), models.policy))
        for name, model in chosen:
            version, path = self.store.save(name, model)
            self.models[name] = version
            announced.append(ModelVersion(name=name, version=version, content_hash=model.content_hash(),
                                          path=str(path.resolve()), barrier=barrier, metrics=metrics))
        return announced

    def _on_command_outcome(self, outcome: Outcome) -> None:
        state = outcome.state
        models = self._command_agent(state.agent)
        new = state.session not in models.dialogs  # an outcome is re-sent until it is acknowledged
        if new:
            self.command_log.add(state.agent, outcome)
            models.dialogs[state.session] = outcome
        self.emit(Committed(session=state.session, labels=0))  # only after the log's fsync
        if new and self.settings.train_schedule == "continuous":  # deployment: learn from each dialog as it ends
            was_ready = models.policy_ready
            metrics, policy_ready = learn_continuously(models, state.session, self.office_kb)
            if policy_ready and not was_ready:
                self.command_log.mark_ready(state.agent)
            for announced in self._announce_command_models(state.agent, None, metrics, policy=policy_ready):
                self.emit(announced)
        self._serve_command_barriers()

    def _on_command_barrier(self, barrier: CommandBarrier) -> None:
        self.command_barriers.append((time.monotonic(), barrier))
        self._serve_command_barriers()

    def _serve_command_barriers(self) -> None:
        waiting = []
        for since, barrier in self.command_barriers:
            if barrier.batch not in self.command_served:
                models = self._command_agent(barrier.agent)
                if not set(barrier.sessions) <= set(models.dialogs) and time.monotonic() - since <= self.BARRIER_WAIT_S:
                    waiting.append((since, barrier))
                    continue
                metrics = {"dialogs": float(len(models.dialogs))}
                if barrier.parser:
                    metrics |= {f"parser_{k}": v for k, v in models.learn_parser(self.office_kb).items()}
                if barrier.policy:
                    metrics |= {f"policy_{k}": v for k, v in models.learn_policy(barrier.sessions, barrier.policy).items()}
                    if barrier.policy == "imitate":
                        self.command_log.mark_ready(barrier.agent)
                self.command_served[barrier.batch] = self._announce_command_models(barrier.agent, barrier.batch, metrics)
            for announced in self.command_served[barrier.batch]:
                self.emit(announced)
        self.command_barriers = waiting

    def _on_outcome(self, outcome: Outcome, key: str) -> None:
        state = outcome.state
        if state.commands is not None:
            self._on_command_outcome(outcome)
            return
        if state.hierarchy is not None:
            self.hierarchy_outcomes[state.session] = outcome
        if self._learns_policy(state):
            kept = dict(self.decisions.get(state.session, {}))
            kept[(1 << 30, outcome.KIND)] = encode(outcome)  # after every turn
            self.labels.keep_decisions(state.session, [(turn, kind, payload) for (turn, kind), payload in kept.items()])
            self.decisions.pop(state.session, None)  # only once kept: a refused write keeps them for the re-sent outcome
            self.last_turns[state.session] = state.turn
            while len(self.last_turns) > self.OPEN_DIALOGS:
                self.last_turns.popitem(last=False)
        # the outcome carries every answer of the dialog: nothing is lost if an answer's
        # Understanding was missed (labels deduplicate by id)
        self.labels.hear(state.agent, state.description)
        labels = (labels_from_hierarchy(state, outcome.target, self.world.attributes) if state.hierarchy is not None
                  else labels_from_dialog(state))  # chapter 6: what people and simulated users taught, for good
        self._learn(labels, publish=True)
        self.labels.finish(state.session, state.agent, state.description, outcome.success)
        self.emit(Committed(session=state.session, labels=len(labels)))  # only after the commit
        self._serve_barriers()
        self._maybe_retrain(state.agent)

    # -- schedules --------------------------------------------------------------
    def _maybe_retrain(self, agent: str) -> None:
        """Continuous schedule: enough new labels, and not too soon after the last retrain."""
        if self.settings.train_schedule != "continuous":
            return
        due = time.monotonic() - self.last_trained.get(agent, 0.0) >= self.settings.train_interval_s
        if due and self.new_labels.get(agent, 0) >= self.settings.train_min_labels:
            self.retrain(agent)

    def _on_barrier(self, barrier: TrainBarrier) -> None:
        self.barriers.append((time.monotonic(), barrier))
        self._serve_barriers()

    def _serve_barriers(self) -> None:
        waiting = []
        for since, barrier in self.barriers:
            try:
                if self._serve_barrier(since, barrier):
                    waiting.append((since, barrier))
            except Exception as exc:  # dropped, reported once: never retried on every idle tick
                self.report_error("trainer/barrier", f"barrier {barrier.batch} failed: {type(exc).__name__}: {exc}")
        self.barriers = waiting

    def _serve_barrier(self, since: float, barrier: TrainBarrier) -> bool:
        """Serve one barrier if its dialogs are in; whether it must wait."""
        if barrier.policy.endswith(".hierarchy"):  # chapter 6: nothing to learn from a partial batch
            if f"{barrier.agent}|{barrier.batch}" in self.hierarchy_served or self._hierarchy_logged(barrier.sessions):
                self.update_hierarchy(barrier)
                return False
            if time.monotonic() - since >= self.RECOVER_AFTER_S:
                self._ask_recorder([s for s in barrier.sessions if not self._hierarchy_logged([s])])
            return True
        complete = self.labels.finished(barrier.sessions) and (not barrier.policy or self._decided(barrier.sessions))
        if complete or time.monotonic() - since > self.BARRIER_WAIT_S:
            if barrier.policy and barrier.batch not in self.recovered_batches and \
                    self.labels.policy_update(barrier.batch) is None:
                gaps = self._without_episode(barrier.sessions)
                if gaps:  # decisions made while this trainer was down: ask once, then learn
                    self._ask_recorder(gaps, then=lambda: self.recovered_batches.add(barrier.batch), force=True)
                    return True
            if barrier.policy:
                self.update_policy(barrier)
            self.retrain(barrier.agent, barrier=barrier.batch, refit=barrier.refit)
            return False
        return True

    # -- what a restart missed -------------------------------------------------------
    def _without_episode(self, sessions: list[str]) -> list[str]:
        """Policy-learning dialogs whose kept decisions make no whole episode (some were missed)."""
        by_session: dict[str, list] = {}
        for payload in self.labels.decisions(sessions):
            message = decode(payload)
            by_session.setdefault(message.state.session, []).append(message)
        return sorted(s for s in set(sessions) if not episodes_from_messages(by_session.get(s, [])))

    def _ask_recorder(self, sessions: list[str], then=None, force: bool = False) -> None:
        """Ask the recorder (and its backup) for these dialogs' messages off the worker, at most once
        per RECOVER_EVERY_S each (unless `force`); what comes back is handled on the worker as if
        heard (`_heard_again`), then `then()` runs."""
        now = time.monotonic()
        due = sorted(s for s in set(sessions)
                     if force or now - self.asked_recorder.get(s, -math.inf) >= self.RECOVER_EVERY_S)
        if not due:
            return
        self.asked_recorder.update(dict.fromkeys(due, now))
        log.info("asking the recorder for %d dialogs' messages this trainer missed", len(due))

        def ask() -> None:
            found: dict[bytes, str] = {}  # payload -> key: the recorder and its backup both answer
            try:
                for session in due:
                    for _, reply in self.bus.query(f"opal/{self.ns}/{QUERY}/{session}", timeout=2.0):
                        found.update((payload, key) for key, payload in messages_of_reply(reply) if payload not in found)
            except Exception as exc:  # the bus closing: `then` still runs, a barrier never waits on this forever
                log.warning("could not ask the recorder: %s", exc)
            self.call_soon("trainer/recover", lambda: self._heard_again(found, then))
        threading.Thread(target=ask, name="trainer-recover", daemon=True).start()

    def _heard_again(self, found: dict[bytes, str], then=None) -> None:
        """The recorder's copies of missed messages: chapter 6 turns and outcomes of dialogs a barrier
        waits for, chapter 5 decisions of finished dialogs (kept like those heard after the outcome)."""
        waiting = {s for _, barrier in self.barriers for s in barrier.sessions}
        kept = 0
        for payload in found:
            try:
                envelope = decode_envelope(payload)
            except DecodeError:
                continue
            message, state = envelope.message, getattr(envelope.message, "state", None)
            if envelope.replayed or state is None:
                continue
            if state.hierarchy is not None and state.session in waiting:
                if isinstance(message, Outcome) and state.session not in self.hierarchy_outcomes:
                    self.hierarchy_outcomes[state.session] = message
                    kept += 1
                elif isinstance(message, (HierarchyCandidates, SystemAct)):
                    kept += self._on_hierarchy_turn(message)
            elif isinstance(message, (Candidates, SystemAct)) and self._learns_policy(state) \
                    and self.labels.finished([state.session]) \
                    and not self.labels.has_decision(state.session, state.turn, message.KIND):
                self.labels.keep_decisions(state.session, [(state.turn, message.KIND, payload)])
                kept += 1
        self.recovered += kept
        log.info("the recorder had %d messages of %d dialogs; %d of them this trainer had missed",
                 len(found), len({k.split("/")[3] for k in found.values()}), kept)
        if then is not None:
            then()
        self._serve_barriers()

    def health(self) -> dict:
        return {**super().health(), "recovered": self.recovered}

    def idle(self) -> None:
        self._serve_barriers()
        self._serve_command_barriers()
        for agent in list(self.new_labels):
            self._maybe_retrain(agent)

    # -- training and publishing ---------------------------------------------
    def retrain(self, agent: str, barrier: str | None = None, refit: bool = True) -> ModelVersion | None:
        """Refit what changed and announce it; at a barrier, announce even if nothing changed.
        Without `refit` (classifier banks), announce the labels so far on the classifiers as they
        are; what changed stays to be refit."""
        name = classifiers_model(agent)
        # what to refit stays pending until its version is saved: a failed save (a full disk) retries it
        changed = set(self.changed.get(agent, ()))
        self.last_trained[agent] = time.monotonic()
        if not changed and name in self.announced:
            self.new_labels[agent] = 0
            if barrier is None:
                return None
            announced = dataclasses.replace(self.announced[name], barrier=barrier)
            self.emit(announced)
            return announced
        if self.settings.grounding_backend == "embedding":  # chapter 8: one joint space for every word
            usage, dialogs = self.labels.usage(agent)
            bank = EmbeddingBank.train({p: self.labels.labels(agent, p) for p in self.labels.heard(agent)},
                                       self.features, self.encoder, self.settings.seed, self.settings.confidence,
                                       usage, dialogs)
        elif not refit:
            bank = record_labels(self.labels, agent, self.banks.get(agent), self.features.shape[1], self.contexts)
            changed = set()
        else:
            bank = train_bank(self.labels, agent, self.features, self.contexts, self.banks.get(agent), changed,
                              self.settings.seed, self.settings.confidence)
        version, path = self.store.save(name, bank)
        self.changed[agent] = self.changed.get(agent, set()) - changed
        self.new_labels[agent] = 0
        self.banks[agent] = bank
        self.models[name] = version
        with_classifier = [m for m in bank.models.values() if m.has_classifier]
        metrics = {"predicates": float(len(bank.models)), "classifiers": float(len(with_classifier)),
                   "labels": float(self.labels.count(agent)),
                   "mean_kappa": float(np.mean([m.kappa for m in with_classifier])) if with_classifier else 0.0}
        announced = ModelVersion(name=name, version=version, content_hash=bank.content_hash(),
                                 path=str(path.resolve()), metrics=metrics, barrier=barrier)
        self.announced[name] = announced
        self.emit(announced)
        return announced

    def _serve_artifact(self, key: str, payload: bytes) -> bytes:
        """opal/<ns>/artifacts/<name>/<version> -> the model file's bytes (b"" if unknown)."""
        parts = key.split("/")
        if len(parts) != 5 or not parts[4].isdigit() or not valid_model_name(parts[3]):
            return b""
        name, version = parts[3], int(parts[4])
        path = self.store.path(name, version)
        own = path.is_file() and not self.store.fetched(name, version)  # never pass on what others announced
        return path.read_bytes() if own and path.resolve().is_relative_to(self.store.root.resolve()) else b""

    def teardown(self) -> None:
        self.labels.close()
