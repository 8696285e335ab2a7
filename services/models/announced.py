"""The models a service acts with, as the trainer announces them on the bus."""
from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from schemas.messages import ModelVersion
from services.models.store import ANNOUNCEMENT_TIMEOUT_S, ModelStore, refusal


class AnnouncedModels:
    """The models of one kind (names ending in `suffix`) a service acts with: each agent's latest
    announced version. An announcement is fetched and checked off the worker thread (a silent or
    slow announcer cannot stall dialogs); the checked model is then swapped in on the worker
    (`Service.call_soon`), so a swap still lands between two turns. A version not newer than the
    one in use is ignored; one refused, or not fetched within ANNOUNCEMENT_TIMEOUT_S, is one
    BusError and the one in use stays. With `warm_start`, the latest valid version in the store
    is in use from the start (after a restart)."""

    def __init__(self, service, store: ModelStore, suffix: str, load: Callable[[Path], object],
                 warm_start: bool = False, timeout: float = ANNOUNCEMENT_TIMEOUT_S):
        self.service = service
        self.store = store
        self.suffix = suffix
        self.load = load
        self.timeout = timeout
        self.loaded: dict[str, object] = {}
        self.fetching: dict[str, ModelVersion] = {}  # name -> the announcement being fetched
        self.waiting: dict[str, ModelVersion] = {}  # name -> the newest announcement after it
        self._fetcher = ThreadPoolExecutor(max_workers=2, thread_name_prefix=f"{service.name}-fetch")
        for name in store.names() if warm_start else ():
            if name.endswith(suffix):
                found = store.load_latest(name, load, lambda error, n=name: service.report_error(
                    f"models/{n}", error))
                if found is not None:
                    service.models[name], self.loaded[name] = found

    def take(self, announced: ModelVersion) -> bool:
        """Fetch an announced newer version; whether the announcement was one of these models."""
        name = announced.name
        if not name.endswith(self.suffix):
            return False
        if announced.version <= self.service.models.get(name, 0):
            return True
        if name in self.fetching:  # one fetch per model at a time; the newest waits for it
            if name not in self.waiting or announced.version > self.waiting[name].version:
                self.waiting[name] = announced
            return True
        self._fetch(announced)
        return True

    def _fetch(self, announced: ModelVersion) -> None:
        self.fetching[announced.name] = announced
        service = self.service

        def fetch() -> None:  # on a fetcher thread
            try:
                result = self.store.fetch_verified(announced, service.bus, service.ns, self.load, self.timeout)
            except Exception as exc:
                result = exc
            service.call_soon(f"models/{announced.name}", lambda: self._fetched(announced, result))
        self._fetcher.submit(fetch)

    def _fetched(self, announced: ModelVersion, result) -> None:
        """On the worker: swap the checked model in, or report why not; then the next waiting."""
        name = announced.name
        del self.fetching[name]
        if isinstance(result, Exception):
            self.service.report_error(f"models/{name}", f"refused: {refusal(result)}")
        elif announced.version > self.service.models.get(name, 0):
            self.loaded[name] = result
            self.service.models[name] = announced.version
        following = self.waiting.pop(name, None)
        if following is not None and following.version > self.service.models.get(name, 0):
            self._fetch(following)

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
