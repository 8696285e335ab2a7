"""The world and its features as every service of a deployment sees them.

Features are split into contexts, like the sensorimotor contexts of the thesis' robot:
a visual context (the CNN's pooled features reduced by PCA to `CNN_DIMS` whitened
components, which linear SVMs learn from with few labels; or the handcrafted colour,
texture and shape features) and the haptic context (the last columns, as many as the
world's haptic vectors have: HAPTIC_DIMS = 16 in the tabletop world).  A world without a
haptic channel (empty haptic vectors, like the emoji world) has the visual context only.
Both reductions are unsupervised, over all objects of the world.
"""
from __future__ import annotations

import functools
import sys
from pathlib import Path

import numpy as np
from sklearn.decomposition import PCA

from services.worlds.attribute_splits import PoolCache, attribute_matrix
from services.worlds.datasets import IMaterialistWorld, VisualGenomeWorld
from services.worlds.emoji import EmojiWorld
from services.worlds.features import cache_path, load_features, save_atomic
from services.worlds.folder import ImageFolderWorld
from services.worlds.office import OfficeWorld
from services.worlds.specs import parse_world
from services.worlds.tabletop import TabletopWorld

WORLDS = {"tabletop": TabletopWorld, "emoji": EmojiWorld}
DATA_WORLDS = {"images": lambda folder, n_objects, seed: ImageFolderWorld(folder, n_objects, seed),
               "visual-genome": lambda folder, n_objects, seed: VisualGenomeWorld(folder, seed),
               "imaterialist": lambda folder, n_objects, seed: IMaterialistWorld(folder, seed=seed)}
HAPTIC_DIMS = 16  # the tabletop world's; each world's own width is haptic_dims(world)
CNN_DIMS = 64


def _zscore(block: np.ndarray) -> np.ndarray:
    return (block - block.mean(axis=0)) / (block.std(axis=0) + 1e-6)


_LOADED: dict[tuple, tuple] = {}


def _load(world: str, n_objects: int, seed: int, extractor: str, cache_dir: str, progress: bool):
    """One load per process and world, whether or not it showed progress (progress is not part of the key:
    `opal demo` shows it while caching, then asks again without)."""
    key = (world, n_objects, seed, extractor, cache_dir)
    if key not in _LOADED:
        _LOADED[key] = _compute(*key, progress)
    return _LOADED[key]


def make_world(spec: str, n_objects: int, seed: int):
    """The world `--world` names (services/worlds/specs.py); ValueError (a DatasetError for data
    worlds) naming what is wrong."""
    kind, folder = parse_world(spec)
    if folder is None:
        return WORLDS[kind](n_objects=n_objects, seed=seed)
    return DATA_WORLDS[kind](Path(folder).expanduser(), n_objects, seed)


def _compute(world: str, n_objects: int, seed: int, extractor: str, cache_dir: str, progress: bool):
    instance = make_world(world, n_objects, seed)
    if hasattr(instance, "features"):  # a dataset's own precomputed features: no extractor runs
        features = instance.features.astype(np.float32)
        return instance, _zscore(features).astype(np.float32), {"visual": (0, features.shape[1])}
    raw = load_features(instance, extractor=extractor, cache_dir=cache_dir, progress=progress).astype(np.float64)
    n_haptic = haptic_dims(instance)
    # Not raw[:, -n_haptic:]: with n_haptic == 0 that would be every column.
    split = raw.shape[1] - n_haptic
    visual, haptic = raw[:, :split], raw[:, split:]
    if extractor == "efficientnet" or (":" in extractor and visual.shape[1] > CNN_DIMS):  # a CNN's, or yours
        components = min(CNN_DIMS, *visual.shape)
        # cached beside the features: the full SVD takes 5-20 s on 2 cores, in every service of a deployment
        reduced = cache_path(instance, extractor, cache_dir).with_suffix(f".pca{components}.npy")
        if reduced.exists():
            visual = np.load(reduced, allow_pickle=False)
        else:
            visual = PCA(components, whiten=True, svd_solver="full", random_state=0).fit_transform(visual)
            save_atomic(reduced, visual)
    else:
        visual = _zscore(visual)
    features = np.concatenate([visual, _zscore(haptic)], axis=1).astype(np.float32)
    contexts = {"visual": (0, visual.shape[1])}
    if n_haptic:
        contexts["haptic"] = (visual.shape[1], features.shape[1])
    return instance, features, contexts


def haptic_dims(world) -> int:
    """Width of the world's haptic vectors (0: the world has no haptic channel)."""
    return int(world.haptic(0).shape[0])


def world_and_features(settings, progress: bool = False) -> tuple[TabletopWorld | EmojiWorld, np.ndarray]:
    world, features, _ = _load(settings.world, settings.n_objects, settings.seed, settings.extractor,
                               str(Path(settings.cache_dir).resolve()), progress)
    return world, features


def cache_features(settings) -> None:
    """Compute the world's features into the cache, saying so, before a deployment starts: its
    services then read them from the cache instead of each computing them while warming up."""
    size = f"{settings.n_objects} objects" if ":" not in settings.world else f"at most {settings.n_objects} objects"
    print(f"world {settings.world}: {size}, seed {settings.seed}, "
          f"{settings.extractor} features (cached in {settings.cache_dir})", file=sys.stderr)
    world_and_features(settings, progress=True)


@functools.cache
def _pool_cache(world: str, n_objects: int, seed: int, extractor: str, cache_dir: str) -> PoolCache:
    return PoolCache(attribute_matrix(_load(world, n_objects, seed, extractor, cache_dir, False)[0]))


def policy_pool_cache(settings) -> PoolCache:
    """Chapter 6's policy pools of the settings' world (one labels matrix per process)."""
    return _pool_cache(settings.world, settings.n_objects, settings.seed, settings.extractor,
                       str(Path(settings.cache_dir).resolve()))


def feature_contexts(settings) -> dict[str, tuple[int, int]]:
    """context name -> column range of the feature matrix."""
    return _load(settings.world, settings.n_objects, settings.seed, settings.extractor,
                 str(Path(settings.cache_dir).resolve()), False)[2]


@functools.cache
def _office(path: str | None) -> OfficeWorld:
    return OfficeWorld.load(path)


def office_world(settings) -> OfficeWorld:
    """Chapter 3's building (--office, else Figure 3.1's), one per process."""
    return _office(str(settings.office) if settings.office else None)
