"""Sizes of the largest real model artifacts, to size the bounds of services/models/artifacts.py:
a 3,000-object world (the default), 500 labelled words, 300 attributes, every level learned.
Random features and word vectors of the real dimensions (sizes depend on shapes only).

    python -m bench.model_sizes
"""
from __future__ import annotations

import tempfile
import zipfile
from pathlib import Path

import numpy as np

from services.models.artifacts import MAX_ARTIFACT_BYTES, MAX_UNCOMPRESSED_BYTES
from services.skills.hierarchy.attribute_net import AttributeNet
from services.skills.objects.classifiers import ClassifierBank, PredicateModel
from services.skills.objects.embedding import EmbeddingSettings
from services.skills.objects.embedding_bank import EmbeddingBank
from services.skills.hierarchy.hierarchical_learned import Condition
from services.skills.hierarchy.hierarchical_static import StaticHierarchySettings
from services.skills.hierarchy.hierarchical_candidates import DescriptionHistory
from services.skills.hierarchy.hierarchy_model import HierarchyModel
from services.worlds.context import CNN_DIMS, HAPTIC_DIMS

OBJECTS, DIM, WORDS, ATTRIBUTES = 3000, CNN_DIMS + HAPTIC_DIMS, 500, 300


class RandomWords:
    """MiniLM's 384 dimensions, without loading it."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng

    def encode(self, texts):
        return self.rng.normal(size=(len(texts), 384)).astype(np.float32)


def sizes(model) -> tuple[int, int]:
    """(file bytes, uncompressed bytes) of the model's artifact."""
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "model.npz"
        model.save(path)
        with zipfile.ZipFile(path) as archive:
            return path.stat().st_size, sum(info.file_size for info in archive.infolist())


def main() -> None:
    rng = np.random.default_rng(0)
    features = rng.normal(size=(OBJECTS, DIM)).astype(np.float32)
    labels = {f"w{j}": {int(o): bool(rng.random() < 0.5) for o in rng.choice(OBJECTS, 40, replace=False)}
              for j in range(WORDS)}
    embedding = EmbeddingBank.train(labels, features, RandomWords(rng), settings=EmbeddingSettings(epochs=1))
    classifiers = ClassifierBank({w: PredicateModel(w, 20, 20, 0.5, rng.normal(size=DIM).astype(np.float32),
                                                    np.zeros(2), np.ones(2), np.arange(40)) for w in labels},
                                 DIM, {"visual": (0, CNN_DIMS), "haptic": (CNN_DIMS, DIM)})
    condition = Condition("q", "q", "q")
    hierarchy = HierarchyModel(AttributeNet(DIM, ATTRIBUTES), np.zeros(ATTRIBUTES), np.ones((OBJECTS, ATTRIBUTES), bool),
                               DescriptionHistory.empty(ATTRIBUTES), condition,
                               condition.policy(StaticHierarchySettings(), 0))
    print(f"{'model':<36} {'file MB':>8} {'uncompressed MB':>16}")
    for what, model in ((f"embedding bank, {WORDS} words", embedding), (f"classifier bank, {WORDS} predicates",
                                                                         classifiers),
                        (f"hierarchy, {ATTRIBUTES} attributes", hierarchy)):
        stored, uncompressed = sizes(model)
        print(f"{what:<36} {stored / 1e6:>8.2f} {uncompressed / 1e6:>16.2f}")
    print(f"{'bounds':<36} {MAX_ARTIFACT_BYTES / 1e6:>8.0f} {MAX_UNCOMPRESSED_BYTES / 1e6:>16.0f}")


if __name__ == "__main__":
    main()
