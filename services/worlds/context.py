"""The world and its features as every service of a deployment sees them."""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from services.worlds.features import load_features
from services.worlds.tabletop import TabletopWorld

WORLDS = {"tabletop": TabletopWorld}


@functools.cache
def _load(world: str, n_objects: int, seed: int, extractor: str, cache_dir: str, progress: bool):
    if world not in WORLDS:
        raise ValueError(f"unknown world {world!r}; choose from {sorted(WORLDS)}")
    instance = WORLDS[world](n_objects=n_objects, seed=seed)
    features = load_features(instance, extractor=extractor, cache_dir=cache_dir, progress=progress)
    # z-scored over all objects (unsupervised), so linear SVMs see comparable feature scales
    features = (features - features.mean(axis=0)) / (features.std(axis=0) + 1e-6)
    return instance, features.astype(np.float32)


def world_and_features(settings, progress: bool = False) -> tuple[TabletopWorld, np.ndarray]:
    return _load(settings.world, settings.n_objects, settings.seed, settings.extractor,
                 str(Path(settings.cache_dir).resolve()), progress)
