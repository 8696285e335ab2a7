"""trainer on the bus: answers -> durable labels -> retrained classifiers -> ModelVersion.

Labels are stored as they arrive; the classifiers of the predicates that got new labels
(or were heard for the first time) are retrained when the dialog ends (its Outcome), and
the new bank is announced. Runs in its own process, so it never blocks a dialog.
"""
from __future__ import annotations

import numpy as np

from schemas.messages import Label, ModelVersion, Outcome, Understanding
from services.grounding.classifiers import ClassifierBank, Contexts, fit_predicate
from services.runtime.service import Service
from services.trainer.label_store import LabelStore
from services.trainer.labels import labels_from_answer
from services.trainer.model_store import ModelStore, classifiers_model
from services.worlds.context import feature_contexts, world_and_features


def train_bank(store: LabelStore, agent: str, features: np.ndarray, contexts: Contexts,
               previous: ClassifierBank | None, changed: set[str] | None, seed: int) -> ClassifierBank:
    """Refit the predicates in `changed` (all when None); keep the others from `previous`."""
    models = {}
    for predicate in store.heard(agent):
        if previous is not None and changed is not None and predicate not in changed and predicate in previous:
            models[predicate] = previous.models[predicate]
            continue
        labels = store.labels(agent, predicate)
        objects = np.array(sorted(labels), dtype=int)
        y = np.array([labels[o] for o in objects], dtype=int)
        models[predicate] = fit_predicate(predicate, features[objects], y, contexts, seed)
    return ClassifierBank(models, features.shape[1], contexts)


class TrainerService(Service):
    name = "trainer"

    def setup(self) -> None:
        _, self.features = world_and_features(self.settings)
        self.contexts = feature_contexts(self.settings)
        self.labels = LabelStore(self.settings.run_dir / "labels.sqlite")
        self.store = ModelStore(self.settings.run_dir / "models")
        self.banks: dict[str, ClassifierBank] = {}
        self.changed: dict[str, set[str]] = {}  # agent -> predicates to refit
        for agent in self.labels.agents():  # resume after a restart
            name = classifiers_model(agent)
            version = self.store.latest(name)
            if version is not None:
                self.banks[agent] = self.store.load(name, version)
                self.models[name] = version
            # labels may have been stored after the last saved version: refit everything once
            self.changed[agent] = set(self.labels.heard(agent))
        self.on("dialog/*/nlu", Understanding, self._on_understanding)
        self.on("dialog/*/outcome", Outcome, self._on_outcome)
        self.on("labels", Label, self._on_label)

    def _on_understanding(self, understanding: Understanding, key: str) -> None:
        agent = understanding.state.agent
        if understanding.intent == "describe":
            self.changed.setdefault(agent, set()).update(self.labels.hear(agent, understanding.predicates))
        elif understanding.intent == "answer" and understanding.answer is not None:
            for label in self.labels.add(labels_from_answer(understanding.state, understanding.answer)):
                self.changed.setdefault(agent, set()).add(label.predicate)
                self.labels.hear(agent, [label.predicate])
                self.emit(label)

    def _on_label(self, label: Label, key: str) -> None:
        """Labels from elsewhere (another trainer, a replay, a tool) join the store too."""
        if self.labels.add([label]):
            self.labels.hear(label.agent, [label.predicate])
            self.changed.setdefault(label.agent, set()).add(label.predicate)

    def _on_outcome(self, outcome: Outcome, key: str) -> None:
        self.retrain(outcome.state.agent)

    def retrain(self, agent: str) -> ModelVersion | None:
        changed = self.changed.pop(agent, set())
        if not changed:
            return None
        bank = train_bank(self.labels, agent, self.features, self.contexts, self.banks.get(agent), changed,
                          self.settings.seed)
        name = classifiers_model(agent)
        version, path = self.store.save(name, bank)
        self.banks[agent] = bank
        self.models[name] = version
        with_classifier = [m for m in bank.models.values() if m.has_classifier]
        metrics = {"predicates": float(len(bank.models)), "classifiers": float(len(with_classifier)),
                   "labels": float(self.labels.count(agent)),
                   "mean_kappa": float(np.mean([m.kappa for m in with_classifier])) if with_classifier else 0.0}
        announced = ModelVersion(name=name, version=version, content_hash=bank.content_hash(),
                                 path=str(path.resolve()), metrics=metrics)
        self.emit(announced)
        return announced

    def teardown(self) -> None:
        self.labels.close()
