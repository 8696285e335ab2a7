"""Versioned model artifacts on disk: <run_dir>/models/<name>/<version>/model.npz (no pickle)."""
from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Protocol, TypeVar

from schemas.messages import ModelVersion, artifact_key, valid_model_name
from services.grounding.classifiers import ClassifierBank


class Artifact(Protocol):
    def save(self, path: Path) -> None: ...

    def content_hash(self) -> str: ...


A = TypeVar("A", bound=Artifact)


class ModelStore:
    def __init__(self, root: Path):
        self.root = Path(root)

    def versions(self, name: str) -> list[int]:
        folder = self.root / name
        if not folder.is_dir():
            return []
        return sorted(int(p.name) for p in folder.iterdir() if p.name.isdigit() and (p / "model.npz").exists())

    def latest(self, name: str) -> int | None:
        versions = self.versions(name)
        return versions[-1] if versions else None

    def path(self, name: str, version: int) -> Path:
        if not valid_model_name(name):  # a name from the bus must not lead outside the store
            raise ValueError(f"model name {name[:80]!r} is not a name")
        return self.root / name / str(int(version)) / "model.npz"

    def save(self, name: str, model: Artifact) -> tuple[int, Path]:
        version = (self.latest(name) or 0) + 1
        path = self.path(name, version)
        path.parent.mkdir(parents=True, exist_ok=True)
        model.save(path)
        return version, path

    def fetch_verified(self, announced: ModelVersion, bus, ns: str, load: Callable[[Path], A]) -> A:
        """The announced model: from this store (the trainer's, on the same run dir), else its bytes
        over the bus from the trainer's queryable. Fetched bytes enter the store only once they
        load and match the announced content hash, so a refused artifact never becomes its latest."""
        local = self.path(announced.name, announced.version)
        if local.is_file():
            model = load(local)
        else:
            replies = bus.query(artifact_key(ns, announced.name, announced.version), timeout=10.0)
            data = next((payload for _, payload in replies if payload), None)
            if data is None:
                raise FileNotFoundError(f"no trainer serves {announced.name} v{announced.version}")
            local.parent.mkdir(parents=True, exist_ok=True)
            incoming = local.with_name("incoming.npz")
            incoming.write_bytes(data)
            try:
                model = load(incoming)
                self._check(announced, model)
                os.replace(incoming, local)
            finally:
                incoming.unlink(missing_ok=True)
            return model
        self._check(announced, model)
        return model

    @staticmethod
    def _check(announced: ModelVersion, model: Artifact) -> None:
        if model.content_hash() != announced.content_hash:
            raise ValueError(f"{announced.name} v{announced.version}: content hash mismatch; the model in use is kept")

    def load(self, name: str, version: int) -> ClassifierBank:
        return ClassifierBank.load(self.path(name, version))

    def names(self) -> list[str]:
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir() if p.is_dir() and not p.name.startswith("."))


def classifiers_model(agent: str) -> str:
    """Models are scoped by agent, so agents learning side by side never share labels."""
    return f"{agent}.classifiers"


def agent_of(model_name: str) -> str:
    return model_name.removesuffix(".classifiers")


def policy_model(agent: str) -> str:
    """A learned dialog policy (chapter 5), named by the agent that learns it."""
    return f"{agent}.policy"


def command_policy_model(agent: str) -> str:
    """Chapter 3's KTD-Q command-dialog policy of an agent."""
    return f"{agent}.command-policy"


class AnnouncedModels:
    """The models of one kind (names ending in `suffix`) a service acts with: each agent's latest
    announced version, fetched from the trainer when not on this host, its content hash checked.
    With `warm_start`, the latest version in the store is in use from the start (after a restart)."""

    def __init__(self, service, store: ModelStore, suffix: str, load: Callable[[Path], object],
                 warm_start: bool = False):
        self.service = service
        self.store = store
        self.suffix = suffix
        self.load = load
        self.loaded: dict[str, object] = {}
        for name in store.names() if warm_start else ():
            version = store.latest(name) if name.endswith(suffix) else None
            if version is not None:
                self.loaded[name] = load(store.path(name, version))
                service.models[name] = version

    def take(self, announced) -> bool:
        """Load an announced newer version; whether the announcement was one of these models."""
        if not announced.name.endswith(self.suffix):
            return False
        service = self.service
        if announced.version > service.models.get(announced.name, 0):
            self.loaded[announced.name] = self.store.fetch_verified(announced, service.bus, service.ns, self.load)
            service.models[announced.name] = announced.version
        return True

    def get(self, agent: str) -> tuple[object | None, dict[str, int]]:
        """The agent's model and its version (for the messages' model_versions), or None before any."""
        name = f"{agent}{self.suffix}"
        if name not in self.loaded:
            return None, {}
        return self.loaded[name], {name: self.service.models[name]}

    def of(self, agent: str) -> tuple[object, dict[str, int]]:
        """As `get`, for a model the dialog cannot do without."""
        model, versions = self.get(agent)
        if model is None:
            raise LookupError(f"no model {agent}{self.suffix} announced yet")
        return model, versions

