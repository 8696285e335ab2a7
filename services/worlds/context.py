"""The world and its features as every service of a deployment sees them.

Features are split into contexts, like the sensorimotor contexts of the thesis' robot:
a visual context (the CNN's pooled features reduced by PCA to `CNN_DIMS` whitened
components, which linear SVMs learn from with few labels; or the handcrafted colour,
texture and shape features) and the haptic context (the last HAPTIC_DIMS columns).
Both reductions are unsupervised, over all objects of the world.
"""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
from sklearn.decomposition import PCA

from services.worlds.features import load_features
from services.worlds.tabletop import TabletopWorld

WORLDS = {"tabletop": TabletopWorld}
HAPTIC_DIMS = 16
CNN_DIMS = 64


def _zscore(block: np.ndarray) -> np.ndarray:
    return (block - block.mean(axis=0)) / (block.std(axis=0) + 1e-6)


@functools.cache
def _load(world: str, n_objects: int, seed: int, extractor: str, cache_dir: str, progress: bool):
    if world not in WORLDS:
        raise ValueError(f"unknown world {world!r}; choose from {sorted(WORLDS)}")
    instance = WORLDS[world](n_objects=n_objects, seed=seed)
    raw = load_features(instance, extractor=extractor, cache_dir=cache_dir, progress=progress).astype(np.float64)
    visual, haptic = raw[:, :-HAPTIC_DIMS], raw[:, -HAPTIC_DIMS:]
    if extractor == "efficientnet":
        components = min(CNN_DIMS, *visual.shape)
        visual = PCA(components, whiten=True, svd_solver="full", random_state=0).fit_transform(visual)
    else:
        visual = _zscore(visual)
    features = np.concatenate([visual, _zscore(haptic)], axis=1).astype(np.float32)
    contexts = {"visual": (0, visual.shape[1]), "haptic": (visual.shape[1], features.shape[1])}
    return instance, features, contexts


def world_and_features(settings, progress: bool = False) -> tuple[TabletopWorld, np.ndarray]:
    world, features, _ = _load(settings.world, settings.n_objects, settings.seed, settings.extractor,
                               str(Path(settings.cache_dir).resolve()), progress)
    return world, features


def feature_contexts(settings) -> dict[str, tuple[int, int]]:
    """context name -> column range of the feature matrix."""
    return _load(settings.world, settings.n_objects, settings.seed, settings.extractor,
                 str(Path(settings.cache_dir).resolve()), False)[2]
