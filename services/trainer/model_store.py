"""Versioned model artifacts on disk: <run_dir>/models/<name>/<version>/model.npz (no pickle)."""
from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Protocol, TypeVar

from schemas.messages import ModelVersion, artifact_key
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
        return self.root / name / str(version) / "model.npz"

    def save(self, name: str, model: Artifact) -> tuple[int, Path]:
        version = (self.latest(name) or 0) + 1
        path = self.path(name, version)
        path.parent.mkdir(parents=True, exist_ok=True)
        model.save(path)
        return version, path

    def fetch(self, announced: ModelVersion, bus, ns: str) -> Path:
        """The announced model's file: from this store (the trainer's, on the same run dir), else
        its bytes over the bus from the trainer's queryable, kept in this store."""
        local = self.path(announced.name, announced.version)
        if not local.is_file():
            replies = bus.query(artifact_key(ns, announced.name, announced.version), timeout=10.0)
            data = next((payload for _, payload in replies if payload), None)
            if data is None:
                raise FileNotFoundError(f"no trainer serves {announced.name} v{announced.version}")
            local.parent.mkdir(parents=True, exist_ok=True)
            tmp = local.with_suffix(".part")
            tmp.write_bytes(data)
            os.replace(tmp, local)
        return local

    def fetch_verified(self, announced: ModelVersion, bus, ns: str, load: Callable[[Path], A]) -> A:
        """fetch + load, refusing (and deleting) a file whose content hash is not the announced one."""
        model = load(self.fetch(announced, bus, ns))
        if model.content_hash() != announced.content_hash:
            self.path(announced.name, announced.version).unlink(missing_ok=True)
            raise ValueError(f"{announced.name} v{announced.version}: content hash mismatch; the model in use is kept")
        return model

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

