"""Versioned model artifacts on disk: <run_dir>/models/<name>/<version>/model.npz (no pickle)."""
from __future__ import annotations

from pathlib import Path

from services.grounding.classifiers import ClassifierBank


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

    def save(self, name: str, bank: ClassifierBank) -> tuple[int, Path]:
        version = (self.latest(name) or 0) + 1
        path = self.path(name, version)
        path.parent.mkdir(parents=True, exist_ok=True)
        bank.save(path)
        return version, path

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

