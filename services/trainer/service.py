"""trainer on the bus: answers -> durable labels -> retrained classifiers -> ModelVersion; and
each skill's learning (services/skills/<kind>/trainer.py): chapter 5's dialog policy from logged
episodes, chapter 6's hierarchy from each batch's logged dialogs, chapter 3's parser and KTD-Q
policy from the logged command dialogs.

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

import dataclasses
import logging
import math
import threading
import time

import numpy as np

from schemas.codec import DecodeError, decode_envelope
from schemas.messages import (Candidates, Committed, DialogState, Label, ModelVersion, Outcome, SystemAct, TrainBarrier,
                              Understanding, valid_model_name)
from services.skills.objects.classifiers import ClassifierBank, Contexts, PredicateModel, fit_labels
from services.skills.objects.embedding_bank import EmbeddingBank, bank_loader
from services.worlds.text_encoder import TextEncoder
from services.recorder.sessions import QUERY, messages_of_reply
from services.runtime.service import Service
from services.skills import barrier_kind, kind_of, refuse_unserved, skill_module
from services.models.pause import WriteRefused
from services.skills.objects.label_store import LabelStore
from services.skills.objects.labels import labels_from_answer
from services.models.names import classifiers_model
from services.models.store import ModelStore
from services.worlds.context import feature_contexts, world_and_features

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


class TrainerService(Service):
    name = "trainer"
    BARRIER_WAIT_S = 10.0  # a barrier whose outcomes have not all arrived by then is served anyway
    RECOVER_AFTER_S = 2.0  # a barrier's dialogs incomplete this long: ask the recorder what this trainer missed
    RECOVER_EVERY_S = 10.0  # again this often while they stay incomplete (the recorder may be restarting too)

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
        self.recovered = 0  # missed dialog messages the recorder gave back
        self.encoder = TextEncoder(self.settings.cache_dir)  # MiniLM loads at its first use
        load_bank = bank_loader(self.encoder, self.features.shape)
        for agent in self.labels.agents():  # resume after a restart
            name = classifiers_model(agent)
            found = self.load_latest(name, load_bank)
            if found is not None:
                self.models[name], self.banks[agent] = found
            # labels may have been stored after the last saved version: refit everything once
            self.changed[agent] = set(self.labels.heard(agent))
        self.on("dialog/*/nlu", Understanding, self._on_understanding)
        self.on("dialog/*/outcome", Outcome, lambda outcome, key: self.learner(kind_of(outcome.state)).on_outcome(outcome, self.payload))
        self.on("labels", Label, self._on_label)
        self.on("trainer/barrier", TrainBarrier, lambda barrier, key: self._on_barrier(barrier))
        self.on("dialog/*/candidates", Candidates, self._on_decision)
        self.on("dialog/*/system", SystemAct, self._on_decision)
        self.serve("artifacts/**", self._serve_artifact)
        # each skill's hooks: they resume their agents and register their own routes (resets, barriers)
        self.learners = {kind: skill_module(kind, "trainer").Trainer(self) for kind in self.settings.served}

    def listening(self, state: DialogState):
        """The hooks of a dialog the trainer only listens to (its answers, its decisions), or None:
        a dialog of a kind this deployment does not serve is its stage's to refuse, once."""
        return self.learners.get(kind_of(state))

    def learner(self, kind: str):
        """The trainer hooks of a dialog kind this deployment serves."""
        refuse_unserved(kind, self.settings.served)
        return self.learners[kind]

    def load_latest(self, name: str, load):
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

    def hear_or_learn(self, understanding: Understanding) -> None:
        """A description's predicates are heard (zero-shot, until labelled); an answer's labels are
        learned at once."""
        agent = understanding.state.agent
        if understanding.intent == "describe":
            self.changed.setdefault(agent, set()).update(self.labels.hear(agent, understanding.predicates))
        elif understanding.intent == "answer" and understanding.answer is not None:
            self._learn(labels_from_answer(understanding.state, understanding.answer), publish=True)
        self._maybe_retrain(agent)

    def _on_label(self, label: Label, key: str) -> None:
        """Labels from elsewhere (another trainer, a replay, a tool) join the store too; this
        trainer's own, back from the bus, are in it already."""
        if self.source == f"{self.name}/{self.instance}":
            return
        self._learn([label], publish=False)
        self._maybe_retrain(label.agent)

    def _on_understanding(self, understanding: Understanding, key: str) -> None:
        hooks = self.listening(understanding.state)
        if hooks is not None:
            hooks.on_understanding(understanding)

    def _on_decision(self, message: Candidates | SystemAct, key: str) -> None:
        hooks = self.listening(message.state)
        if hooks is not None:
            hooks.on_decision(message, self.payload)

    def commit_outcome(self, outcome: Outcome, labels: list[Label]) -> None:
        """A finished dialog's labels, committed; then Committed, and what the dialog completes."""
        state = outcome.state
        # the outcome carries every answer of the dialog: nothing is lost if an answer's
        # Understanding was missed (labels deduplicate by id)
        self.labels.hear(state.agent, state.description)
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
        return self.learner(barrier_kind(barrier)).serve_barrier(since, barrier)

    # -- what a restart missed -------------------------------------------------------
    def ask_recorder(self, sessions: list[str], then=None, force: bool = False) -> None:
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
        """The recorder's copies of missed messages, each kept by its skill if it was missed."""
        waiting = {s for _, barrier in self.barriers for s in barrier.sessions}
        kept = 0
        for payload in found:
            try:
                envelope = decode_envelope(payload)
            except DecodeError:
                continue
            message, state = envelope.message, getattr(envelope.message, "state", None)
            if envelope.replayed or state is None or kind_of(state) not in self.learners:
                continue
            kept += self.learner(kind_of(state)).heard_again(message, payload, waiting)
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
        for learner in self.learners.values():
            learner.idle()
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
