"""Cosine nearest neighbours over the joint embedding space's image and word vectors, with faiss (section 8.3.2).

Cosine similarity is the inner product of L2-normalised vectors: exact (IndexFlatIP) below HNSW_THRESHOLD vectors,
HNSW (IndexHNSWFlat) at and above it. An index is built once per model version, never updated (HNSW cannot remove
ids), and persisted with the model as plain arrays: `np.savez(path, **index.to_arrays())`, then
`VectorIndex.from_arrays(np.load(path))`; no pickle.

Threads: faiss searches on OpenMP threads. On this 2-core machine a single query is several times faster on one
thread and a batch faster on all of them, so pass `threads=1` to `search` for single queries. faiss's thread count
is process-wide; `search` restores it afterwards, so do not change it from several Python threads at once.
"""
from __future__ import annotations

from collections.abc import Mapping

import struct

import faiss
import numpy as np

# From bench/faiss_index.py (d = 64, 1000 Gaussian clusters, M = 32, efConstruction = 80, efSearch = 64, 2 cores):
# flat's single-query latency passes HNSW's between 7,000 and 8,000 vectors (flat / HNSW 0.9-1.0 at 7,000, 1.1-1.2
# at 8,000, 1.2-1.7 at 10,000, 10-17 at 100,000, 140 at 1,000,000), batch throughput about there too, while HNSW
# recall@10 stays >= 0.98 (0.99 below 100,000). Below it flat is exact, builds at once and costs < 0.1 ms a query.
HNSW_THRESHOLD = 8_000


class VectorIndex:
    """Top-k cosine neighbours of a fixed set of vectors, each known by an int64 id."""

    def __init__(self, vectors: np.ndarray, ids: np.ndarray | None = None, hnsw_threshold: int = HNSW_THRESHOLD,
                 m: int = 32, ef_construction: int = 80, ef_search: int = 64):
        unit = _unit(vectors)
        n, d = unit.shape
        self.ids = np.arange(n, dtype=np.int64) if ids is None else np.array(ids, dtype=np.int64)
        if self.ids.shape != (n,):
            raise ValueError(f"ids of shape {self.ids.shape} for {n} vectors")
        if n >= hnsw_threshold:
            self.index = faiss.IndexHNSWFlat(d, m, faiss.METRIC_INNER_PRODUCT)
            self.index.hnsw.efConstruction = ef_construction
            self.index.hnsw.efSearch = ef_search
        else:
            self.index = faiss.IndexFlatIP(d)
        self.index.add(unit)

    @property
    def kind(self) -> str:
        return "hnsw" if isinstance(self.index, faiss.IndexHNSW) else "flat"

    def __len__(self) -> int:
        return self.index.ntotal

    def search(self, queries: np.ndarray, k: int, threads: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(similarities, ids), each (n, min(k, len(self))), most similar first; a 1-d query is one row.

        threads: faiss threads for this call (1 for single queries); None keeps faiss's current setting.
        """
        unit = _unit(queries)
        k = min(k, len(self))
        if k == 0:  # faiss refuses k = 0
            return np.zeros((len(unit), 0), np.float32), np.zeros((len(unit), 0), np.int64)
        previous = faiss.omp_get_max_threads()
        faiss.omp_set_num_threads(threads or previous)
        try:
            similarities, found = self.index.search(unit, k)
            missing = (found < 0).any(axis=1)
            if missing.any():  # HNSW does not reach every vector when k nears its size: those rows exactly
                exact = faiss.downcast_index(self.index.storage)
                similarities[missing], found[missing] = exact.search(unit[missing], k)
        finally:
            faiss.omp_set_num_threads(previous)
        return similarities, self.ids[found]

    def vectors_of(self, ids) -> np.ndarray:
        """The stored unit vectors of these ids (e.g. to ask which words lie near given images)."""
        position = {int(i): p for p, i in enumerate(self.ids)}
        return np.stack([self.index.reconstruct(position[int(i)]) for i in ids])

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The whole index as plain numpy arrays (uint8 faiss bytes, int64 ids), for np.savez without pickle."""
        return {"index": faiss.serialize_index(self.index), "ids": self.ids}

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> VectorIndex:
        """The index `to_arrays` gave (a dict or an np.load of its .npz); searches exactly as it did.
        The bytes are checked first (`check_serialized`): they may come from the bus."""
        self = cls.__new__(cls)
        blob = np.ascontiguousarray(arrays["index"], dtype=np.uint8)
        check_serialized(blob.tobytes())
        self.index = faiss.deserialize_index(blob)
        self.ids = np.array(arrays["ids"], dtype=np.int64)
        if self.ids.shape != (len(self),):
            raise ValueError(f"ids of shape {self.ids.shape} for an index of {len(self)} vectors")
        return self


def check_serialized(blob: bytes) -> None:
    """Raise ValueError unless `blob` is a flat or HNSW index as faiss serialises them whose sizes
    and graph agree: faiss trusts the sizes it reads (allocating them) and the graph's ids."""
    try:
        ntotal, end = _checked_index(blob, 0)
    except struct.error:
        raise ValueError("index: truncated") from None
    if end != len(blob):
        raise ValueError(f"index: {len(blob) - end} bytes after its end")


def _header(blob: bytes, at: int) -> tuple[int, int, int]:
    """(d, ntotal, end of the header) of the index at `at` (fourcc, d, ntotal, 2 dummies, is_trained, metric)."""
    d, ntotal = struct.unpack_from("<iq", blob, at + 4)
    metric = struct.unpack_from("<i", blob, at + 33)[0]
    if d <= 0 or ntotal < 0:
        raise ValueError(f"index: d {d}, ntotal {ntotal}")
    return d, ntotal, at + 37 + (4 if metric > 1 else 0)  # metrics beyond L2 and IP carry an argument


def _vector(blob: bytes, at: int, dtype: str) -> tuple[np.ndarray, int]:
    (size,) = struct.unpack_from("<Q", blob, at)
    width = np.dtype(dtype).itemsize
    if size * width > len(blob) - at - 8:
        raise ValueError(f"index: a vector of {size} items in {len(blob) - at - 8} bytes")
    return np.frombuffer(blob, dtype=dtype, count=size, offset=at + 8), at + 8 + size * width


def _checked_index(blob: bytes, at: int) -> tuple[int, int]:
    """(ntotal, end) of the flat (IxFI) or HNSW (IHNf) index at `at`."""
    fourcc = blob[at:at + 4]
    d, ntotal, at = _header(blob, at)
    if fourcc == b"IxFI":
        codes, end = _vector(blob, at, "<f4")
        if len(codes) != d * ntotal:
            raise ValueError(f"index: {len(codes)} values for {ntotal} vectors of {d}")
        return ntotal, end
    if fourcc != b"IHNf":
        raise ValueError(f"index: kind {fourcc!r} is not one this code builds")
    _, at = _vector(blob, at, "<f8")  # assign_probas
    cumulative, at = _vector(blob, at, "<i4")  # neighbours before each level
    levels, at = _vector(blob, at, "<i4")
    offsets, at = _vector(blob, at, "<u8")
    neighbours, at = _vector(blob, at, "<i4")
    entry, max_level = struct.unpack_from("<ii", blob, at)
    if len(levels) != ntotal or len(offsets) != ntotal + 1 or not len(cumulative) or \
            ((levels < 1) | (levels >= len(cumulative))).any() or offsets[0] != 0 or \
            (np.diff(offsets.astype(np.int64)) != cumulative[levels]).any() or offsets[-1] != len(neighbours) or \
            ((neighbours < -1) | (neighbours >= ntotal)).any() or not -1 <= entry < max(ntotal, 1) or \
            (ntotal and max_level != levels.max() - 1):
        raise ValueError("index: an HNSW graph whose sizes or ids disagree")
    stored, end = _checked_index(blob, at + 5 * 4)  # entry point, max level, efConstruction, efSearch, upper beam
    if stored != ntotal:
        raise ValueError(f"index: a graph of {ntotal} over {stored} vectors")
    return ntotal, end


def _unit(vectors: np.ndarray) -> np.ndarray:
    """A 2-d float32 copy with rows of unit L2 norm, so inner products are cosines (the caller's array is kept)."""
    unit = np.atleast_2d(np.array(vectors, dtype=np.float32, order="C"))
    faiss.normalize_L2(unit)
    return unit
