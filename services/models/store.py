"""Versioned model artifacts on disk: <run_dir>/models/<name>/<version>/model.npz (no pickle).

A version the trainer wrote is a folder with its model.npz; one fetched over the bus (a trainer
on another host, or a forger) carries a `fetched` file beside it too, so the trainer numbers its
next version only from versions it wrote itself. Fetched bytes arrive in models/.incoming/,
and enter the store only once they load, pass their model class's checks and match the
announced hash. A version found corrupt (on disk at start, or when announced) is moved to
models/.quarantine/<name>.<version>.<time> and the previous valid one is used.

Only the newest KEEP_VERSIONS versions of a model the trainer wrote (and, apart, of those fetched)
stay on disk: a retrain every 2 s used to leave ~50 KB per version forever. A version saved
`pinned` (one a barrier's announcement names, which a restarted trainer announces again from
its durable records) is never removed.
"""
from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Protocol, TypeVar

from schemas.messages import MAX_MODEL_VERSION, ModelVersion, artifact_key, valid_model_name
from services.models.artifacts import MAX_ARTIFACT_BYTES, ArtifactError
from services.models.pause import WritePause

KEEP_VERSIONS = 5  # of each model: a corrupt latest falls back to an older one; one being fetched stays
ANNOUNCEMENT_TIMEOUT_S = 5.0  # an artifact query without a reply by then is given up (off the worker thread)


class Artifact(Protocol):
    def save(self, path: Path) -> None: ...

    def content_hash(self) -> str: ...


A = TypeVar("A", bound=Artifact)


class ModelStore:
    FETCHED = "fetched"  # marker beside the model.npz of a version fetched over the bus
    PINNED = "pinned"  # marker beside the model.npz of a version never pruned
    INCOMING = ".incoming"
    QUARANTINE = ".quarantine"

    def __init__(self, root: Path):
        self.root = Path(root)
        self.pause = WritePause("model saves", "what was to be refit stays pending for the next version")

    def versions(self, name: str) -> list[int]:
        """Every version of `name` in the store (only folders named by a version in bounds count)."""
        folder = self.root / name
        if not valid_model_name(name) or not folder.is_dir():
            return []
        found = (int(p.name) for p in folder.iterdir() if p.name.isdigit() and len(p.name) <= 10)
        return sorted(v for v in found if 1 <= v <= MAX_MODEL_VERSION and self.path(name, v).exists())

    def own_versions(self, name: str) -> list[int]:
        """The versions written here (by the trainer), not fetched from the bus."""
        return [v for v in self.versions(name) if not self.fetched(name, v)]

    def fetched(self, name: str, version: int) -> bool:
        return (self.path(name, version).parent / self.FETCHED).exists()

    def latest(self, name: str) -> int | None:
        versions = self.versions(name)
        return versions[-1] if versions else None

    def path(self, name: str, version: int) -> Path:
        if not valid_model_name(name):  # a name from the bus must not lead outside the store
            raise ValueError(f"model name {name[:80]!r} is not a name")
        return self.root / name / str(int(version)) / "model.npz"

    def save(self, name: str, model: Artifact, pinned: bool = False) -> tuple[int, Path]:
        """The trainer's next version: after the last it wrote itself, never after a fetched one
        (a forged announcement must not move the trainer's numbering). Older versions beyond
        KEEP_VERSIONS are removed, unless `pinned` (this one is never removed)."""
        own = self.own_versions(name)
        version = (own[-1] if own else 0) + 1
        if version > MAX_MODEL_VERSION:
            raise ValueError(f"{name}: no version left after {own[-1]} (bound {MAX_MODEL_VERSION})")
        path = self.path(name, version)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            model.save(path)
        except OSError as exc:  # a full disk: no torn version left behind to be found at start
            shutil.rmtree(path.parent, ignore_errors=True)
            raise self.pause.refuse(exc) from None
        self.pause.succeeded()
        (path.parent / self.FETCHED).unlink(missing_ok=True)  # a fetched (forged) one of that number is replaced
        if pinned:
            (path.parent / self.PINNED).touch()
        self.prune(name)
        return version, path

    def pinned(self, name: str, version: int) -> bool:
        return (self.path(name, version).parent / self.PINNED).exists()

    def prune(self, name: str, keep: int = KEEP_VERSIONS) -> list[int]:
        """Remove all but the newest `keep` versions of `name` the trainer wrote, and apart all but
        the newest `keep` fetched ones (forged versions never push out the trainer's); pinned
        versions stay. Returns the versions removed."""
        written = self.own_versions(name)
        fetched = [v for v in self.versions(name) if self.fetched(name, v)]
        removed = [v for v in written[:-keep] + fetched[:-keep] if not self.pinned(name, v)]
        for version in removed:
            shutil.rmtree(self.path(name, version).parent, ignore_errors=True)
        return removed

    def quarantine(self, name: str, version: int, why: str) -> Path:
        """Move a version out of the store (kept for a look, never loaded again)."""
        folder = self.path(name, version).parent
        target = self.root / self.QUARANTINE / f"{name}.{version}.{time.time_ns()}"
        target.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.replace(folder, target)
            (target / "why.txt").write_text(why + "\n")
        except FileNotFoundError:  # another service of this run dir moved it first
            pass
        return target

    def load_latest(self, name: str, load: Callable[[Path], A], refused: Callable[[str], None],
                    own: bool = False) -> tuple[int, A] | None:
        """The newest version that loads (warm start): each corrupt one is quarantined and said
        once to `refused`. Versions the trainer wrote here come first (`own`: only those): a
        fetched version above them on the trainer's own host can only be forged."""
        written = self.own_versions(name)
        for version in reversed(written if own or written else self.versions(name)):
            try:
                return version, load(self.path(name, version))
            except Exception as exc:  # junk on disk: never the latest again
                why = f"{name} v{version} on disk: {refusal(exc)}"
                self.quarantine(name, version, why)
                refused(f"refused: {why}; the previous valid version is used")
        return None

    def fetch_verified(self, announced: ModelVersion, bus, ns: str, load: Callable[[Path], A],
                       timeout: float = ANNOUNCEMENT_TIMEOUT_S) -> A:
        """The announced model: from this store (the trainer's, on the same run dir), else its bytes
        over the bus from the trainer's queryable (within `timeout`). Fetched bytes enter the store
        only once they load, pass their checks and match the announced content hash."""
        name, version = announced.name, announced.version
        kept = "the model in use is kept"
        local = self.path(name, version)
        if local.is_file():
            try:
                model = load(local)
            except Exception as exc:
                self.quarantine(name, version, f"{name} v{version} on disk: {refusal(exc)}")
                raise ArtifactError(f"{name} v{version} on disk: {refusal(exc)}; {kept}") from None
            if model.content_hash() != announced.content_hash:  # the file stays: it may be the trainer's
                raise ArtifactError(f"{name} v{version}: content hash mismatch; {kept}")
            return model
        replies = bus.query(artifact_key(ns, name, version), timeout=timeout)
        answers = [payload for _, payload in replies if payload]
        if not answers:
            raise TimeoutError(f"no reply with {name} v{version} within {timeout:g}s; {kept}")
        problems = []
        for data in answers:  # a forger may answer beside the trainer: the first that checks out
            if len(data) > MAX_ARTIFACT_BYTES:
                problems.append(f"{len(data)} bytes exceed the {MAX_ARTIFACT_BYTES}-byte bound")
                continue
            incoming = self.root / self.INCOMING / f"{name}.{version}.{os.getpid()}.{time.time_ns()}.npz"
            incoming.parent.mkdir(parents=True, exist_ok=True)
            try:
                incoming.write_bytes(data)
                model = load(incoming)
                if model.content_hash() != announced.content_hash:
                    raise ArtifactError("content hash mismatch")
                local.parent.mkdir(parents=True, exist_ok=True)
                (local.parent / self.FETCHED).touch()
                os.replace(incoming, local)
                self.prune(name)
                return model
            except Exception as exc:
                problems.append(refusal(exc))
            finally:
                incoming.unlink(missing_ok=True)
        raise ArtifactError(f"{name} v{version}: {'; '.join(problems)}; {kept}")

    def load(self, name: str, version: int, load: Callable[[Path], A]) -> A:
        """A version's model, read by its class' `load`."""
        return load(self.path(name, version))

    def names(self) -> list[str]:
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir() if p.is_dir() and valid_model_name(p.name))


def refusal(exc: Exception) -> str:
    return str(exc) if isinstance(exc, ArtifactError) else f"{type(exc).__name__}: {exc}"
