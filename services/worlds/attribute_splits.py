"""Chapter 6's data split (section 6.5.1) and chapter 7's sensitive-content filter (section 7.2).

Attributes are divided into four policy splits: pretrain, train, val, test. Images are
assigned in that order of precedence: an image with a positive test attribute goes to
test, else one with a positive val attribute to val, else one with a positive train
attribute to train, the rest to pretrain, so that the policy is tested on attributes whose
images it never saw. Each split is then divided 60/40 into classifier-training and
classifier-test pools. Every service derives the same pools from the same arguments.
"""
from __future__ import annotations

import numpy as np

POLICY_SPLITS = ("pretrain", "train", "val", "test")


def split_attributes(labels: np.ndarray, fractions: dict[str, float], rng: np.random.Generator
                     ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, np.ndarray]]]:
    """labels: (images, attributes) 0/1. fractions: the share of the attributes of each policy
    split (the rest go to pretrain). Returns the attributes of each split and each split's
    classifier-training / classifier-test image pools."""
    order = rng.permutation(labels.shape[1])
    attributes, start = {}, 0
    for name in ("test", "val", "train"):
        count = int(round(fractions.get(name, 0.0) * labels.shape[1]))
        attributes[name] = np.sort(order[start:start + count])
        start += count
    attributes["pretrain"] = np.sort(order[start:])
    return attributes, assign_images(labels, attributes, rng)


def assign_images(labels: np.ndarray, attributes: dict[str, np.ndarray], rng: np.random.Generator
                  ) -> dict[str, dict[str, np.ndarray]]:
    """Section 6.5.1's precedence (test, val, train, the rest pretrain), then 60/40 pools."""
    unassigned = np.ones(labels.shape[0], dtype=bool)
    images = {}
    for name in ("test", "val", "train"):
        chosen = unassigned & labels[:, attributes[name]].any(axis=1)
        images[name] = np.flatnonzero(chosen)
        unassigned &= ~chosen
    images["pretrain"] = np.flatnonzero(unassigned)
    pools = {}
    for name in POLICY_SPLITS:
        members = rng.permutation(images[name])
        cut = int(0.6 * len(members))
        pools[name] = {"classifier-train": np.sort(members[:cut]), "classifier-test": np.sort(members[cut:])}
    return pools


def silent_attributes(labels: np.ndarray, attributes: dict[str, np.ndarray],
                      pools: dict[str, dict[str, np.ndarray]]) -> list[tuple[str, int]]:
    """(split, attribute) for every new attribute of a policy split that holds for all or for
    none of the split's classifier-test images (its dialogs' candidates): clarifying it, or
    learning it, cannot tell those candidates apart."""
    silent = []
    for split in ("train", "val", "test"):
        candidates = pools[split]["classifier-test"]
        for attribute in attributes[split]:
            share = labels[candidates, attribute].mean() if len(candidates) else 0.0
            if share in (0.0, 1.0):
                silent.append((split, int(attribute)))
    return silent


def split_attributes_bounded(labels: np.ndarray, per_split: int, max_prevalence: float, rng: np.random.Generator,
                             attempts: int = 100
                             ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, np.ndarray]]]:
    """Section 6.5.1 on a small world: `per_split` new attributes for each of test, val and
    train, drawn among the attributes that hold for at most `max_prevalence` of the images (the
    others, and the undrawn, are pretrain's). With a handful of attributes that each hold for a
    third to three quarters of the objects (tabletop: size, weight, hardness, ...), a split
    would otherwise take most images, leave pretraining few, and have new attributes that hold
    for every candidate. Draws again (from the same rng) while any new attribute is silent in
    its split's classifier-test pool (`silent_attributes`)."""
    prevalence = labels.mean(axis=0)
    eligible = np.flatnonzero((prevalence > 0) & (prevalence <= max_prevalence))
    if len(eligible) < 3 * per_split:
        raise ValueError(f"{len(eligible)} attributes hold for at most {max_prevalence:.0%} of the images; "
                         f"{3 * per_split} are needed for {per_split} per policy split")
    for _ in range(attempts):
        order = rng.permutation(eligible)
        attributes = {name: np.sort(order[i * per_split:(i + 1) * per_split])
                      for i, name in enumerate(("test", "val", "train"))}
        drawn = np.concatenate(list(attributes.values()))
        attributes["pretrain"] = np.setdiff1d(np.arange(labels.shape[1]), drawn)
        pools = assign_images(labels, attributes, rng)
        if not silent_attributes(labels, attributes, pools):
            return {name: attributes[name] for name in POLICY_SPLITS}, pools
    raise ValueError(f"no split without a silent attribute in {attempts} draws")


def attribute_matrix(world) -> np.ndarray:
    """(objects, attributes) 0/1: which of the world's attributes each object has."""
    return np.array([[world.has(o, a) for a in world.attributes] for o in range(world.n_objects)], dtype=np.int8)


def remove_sensitive(pools: dict[str, dict[str, np.ndarray]], labels: np.ndarray,
                     sensitive: list[int]) -> dict[str, dict[str, np.ndarray]]:
    """Section 7.2: images with any attribute of the sensitive-content list leave every pool."""
    flagged = labels[:, sensitive].any(axis=1) if sensitive else np.zeros(len(labels), dtype=bool)
    return {split: {name: images[~flagged[images]] for name, images in sides.items()}
            for split, sides in pools.items()}


def policy_split(labels: np.ndarray, split_seed: int, fractions: tuple[float, float, float], sensitive: list[int],
                 per_split: int | None = None, max_prevalence: float = 1.0
                 ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, np.ndarray]]]:
    """The attributes and pools of section 6.5.1, without sensitive images: by fractions (test,
    val, train) of all attributes, or, with `per_split`, that many per policy split among
    those of prevalence <= max_prevalence (`split_attributes_bounded`)."""
    rng = np.random.default_rng(split_seed)
    if per_split is None:
        attributes, pools = split_attributes(labels, dict(zip(("test", "val", "train"), fractions)), rng)
    else:
        attributes, pools = split_attributes_bounded(labels, per_split, max_prevalence, rng)
    return attributes, remove_sensitive(pools, labels, sensitive)


def policy_pools(labels: np.ndarray, split_seed: int, fractions: tuple[float, float, float],
                 sensitive: list[int]) -> dict[str, dict[str, np.ndarray]]:
    """The pools of section 6.5.1 for fractions (test, val, train), without sensitive images."""
    return policy_split(labels, split_seed, fractions, sensitive)[1]


class PoolCache:
    """policy_pools of one world's labels, computed once per split."""

    def __init__(self, labels: np.ndarray):
        self.labels = labels
        self._pools: dict[tuple, dict[str, dict[str, np.ndarray]]] = {}

    def pools(self, split_seed: int, fractions, sensitive) -> dict[str, dict[str, np.ndarray]]:
        key = (split_seed, tuple(fractions), tuple(sensitive))
        if key not in self._pools:
            self._pools[key] = policy_pools(self.labels, split_seed, tuple(fractions), list(sensitive))
        return self._pools[key]
