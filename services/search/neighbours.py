"""Neighbourhood features of a label query's object (section 5.4.6), with faiss.

  density(o)            = average cosine distance from o to every object of the world
                        = 1 - x_o . mean_j x_j   for L2-normalised features x,
  unlabeled fraction(o) = fraction of o's k nearest neighbours (cosine) that have no label
                          for the predicate yet.
Cosine similarity is the inner product of L2-normalised vectors (faiss IndexFlatIP).
"""
from __future__ import annotations

import faiss
import numpy as np

NEIGHBOURS = 10  # k of the unlabeled-neighbours feature


class ObjectIndex:
    def __init__(self, features: np.ndarray, threads: int = 1):
        faiss.omp_set_num_threads(threads)  # single queries are faster on one thread here
        self.unit = np.ascontiguousarray(features, dtype=np.float32).copy()
        faiss.normalize_L2(self.unit)
        self.index = faiss.IndexFlatIP(self.unit.shape[1])
        self.index.add(self.unit)
        self.centroid = self.unit.mean(axis=0)
        self.found: dict[tuple[int, int], np.ndarray] = {}  # (object, k) -> its neighbours: the world never changes

    def density(self, object_ids: list[int]) -> np.ndarray:
        return 1.0 - self.unit[object_ids] @ self.centroid

    def neighbours(self, object_ids: list[int], k: int) -> np.ndarray:
        """(len(object_ids), k) nearest other objects, closest first."""
        missing = list(dict.fromkeys(o for o in object_ids if (o, k) not in self.found))
        if missing:
            _, found = self.index.search(self.unit[missing], k + 1)
            for o, row in zip(missing, found):
                self.found[o, k] = np.array([n for n in row if n != o][:k])
        return np.array([self.found[o, k] for o in object_ids]) if len(object_ids) else np.zeros((0, k), dtype=np.int64)


def unlabeled_among(neighbours: np.ndarray, labeled: np.ndarray) -> np.ndarray:
    """Per row of neighbour ids, the fraction not in `labeled` (by binary search: np.isin costs
    ten times more on a dialog's few objects)."""
    labeled = np.sort(np.asarray(labeled, dtype=np.int64))
    if not neighbours.size or not len(labeled):
        return np.ones(len(neighbours))
    at = np.searchsorted(labeled, neighbours).clip(max=len(labeled) - 1)
    return (labeled[at] != neighbours).mean(axis=1)
