"""The chapter 3 models a service acts with: each agent's latest announced "<agent>.parser" or
"<agent>.command-policy" (fetched from the trainer when not on this host, its content hash
checked); after a restart, the latest version in the store."""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path


def command_policy_model(agent: str) -> str:
    return f"{agent}.command-policy"


class CommandModels:
    def __init__(self, service, store, suffix: str, load: Callable[[Path], object]):
        self.service = service
        self.store = store
        self.suffix = suffix
        self.load = load
        self.loaded: dict[str, object] = {}
        for name in store.names():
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

    def of(self, agent: str) -> tuple[object | None, dict[str, int]]:
        """The agent's model and its version (for model_versions), or None before any."""
        name = f"{agent}{self.suffix}"
        if name not in self.loaded:
            return None, {}
        return self.loaded[name], {name: self.service.models[name]}
