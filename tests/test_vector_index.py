"""VectorIndex (section 8.3.2): exact flat, HNSW above a threshold, ids, k clipping, .npz round trip."""
from __future__ import annotations

import faiss
import numpy as np
import pytest

from services.search.vector_index import HNSW_THRESHOLD, VectorIndex


def clustered(n: int, d: int, clusters: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centres = rng.standard_normal((clusters, d))
    return (centres[rng.integers(clusters, size=n)] + rng.standard_normal((n, d))).astype(np.float32)


def brute_force(vectors: np.ndarray, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact cosine top-k positions and similarities, in float64 numpy."""
    unit = vectors / np.linalg.norm(vectors, axis=1, keepdims=True)
    similarities = (queries / np.linalg.norm(queries, axis=1, keepdims=True)) @ unit.T
    order = np.argsort(-similarities, axis=1)[:, :k]
    return np.take_along_axis(similarities, order, axis=1), order


def test_flat_is_exact_cosine_top_k():
    vectors, queries = clustered(500, 16, 10, 0), clustered(50, 16, 10, 1)
    index = VectorIndex(vectors)
    assert index.kind == "flat" and len(index) == 500
    similarities, ids = index.search(queries, 10)
    expected_similarities, expected_ids = brute_force(vectors, queries, 10)
    assert ids.shape == similarities.shape == (50, 10)
    np.testing.assert_array_equal(ids, expected_ids)
    np.testing.assert_allclose(similarities, expected_similarities, atol=1e-5)
    assert np.all(np.diff(similarities, axis=1) <= 0)


def test_hnsw_at_and_above_threshold_flat_below():
    vectors = clustered(200, 8, 5, 0)
    assert VectorIndex(vectors[:99], hnsw_threshold=100).kind == "flat"
    assert VectorIndex(vectors[:100], hnsw_threshold=100).kind == "hnsw"
    assert VectorIndex(vectors, hnsw_threshold=100).kind == "hnsw"
    assert VectorIndex(clustered(HNSW_THRESHOLD - 1, 8, 5, 0)).kind == "flat"
    assert VectorIndex(clustered(HNSW_THRESHOLD, 8, 5, 0)).kind == "hnsw"


def test_hnsw_recall_at_10_on_clustered_data():
    vectors, queries = clustered(2000, 32, 20, 0), clustered(200, 32, 20, 1)
    index = VectorIndex(vectors, hnsw_threshold=1000)
    assert index.kind == "hnsw"
    similarities, ids = index.search(queries, 10)
    _, expected = brute_force(vectors, queries, 10)
    recall = np.mean([len(np.intersect1d(found, exact)) / 10 for found, exact in zip(ids, expected)])
    assert recall >= 0.9
    assert np.all(np.diff(similarities, axis=1) <= 0)


@pytest.mark.parametrize("threshold", [10_000, 0])
def test_ids_are_mapped(threshold):
    vectors = clustered(300, 16, 10, 0)
    ids = np.random.default_rng(2).permutation(300) * 7 + 1000
    index = VectorIndex(vectors, ids=ids, hnsw_threshold=threshold)
    _, found = index.search(vectors, 1)
    np.testing.assert_array_equal(found[:, 0], ids)  # each vector is its own nearest neighbour
    assert found.dtype == np.int64


def test_ids_must_match_vectors():
    with pytest.raises(ValueError):
        VectorIndex(clustered(10, 4, 2, 0), ids=np.arange(9))


@pytest.mark.parametrize("threshold", [10_000, 0])
def test_k_larger_than_size_is_clipped_without_missing_ids(threshold):
    # at k = size faiss's HNSW leaves some results -1: those rows must come back complete and exact
    vectors, queries = clustered(300, 16, 10, 0), clustered(20, 16, 10, 1)
    ids = np.arange(300) + 50
    similarities, found = VectorIndex(vectors, ids=ids, hnsw_threshold=threshold).search(queries, 1000)
    assert found.shape == similarities.shape == (20, 300)
    expected_similarities, expected = brute_force(vectors, queries, 300)
    np.testing.assert_array_equal(found, ids[expected])
    np.testing.assert_allclose(similarities, expected_similarities, atol=1e-5)


def test_one_dimensional_query_is_one_row():
    vectors = clustered(100, 8, 5, 0)
    index = VectorIndex(vectors)
    similarities, ids = index.search(vectors[3], 5)
    assert ids.shape == similarities.shape == (1, 5) and ids[0, 0] == 3
    np.testing.assert_array_equal(ids, index.search(vectors[3:4], 5)[1])


def test_threads_apply_to_one_call_only():
    vectors = clustered(100, 8, 5, 0)
    index = VectorIndex(vectors, hnsw_threshold=0)
    before = faiss.omp_get_max_threads()
    np.testing.assert_array_equal(index.search(vectors, 5, threads=1)[1], index.search(vectors, 5)[1])
    assert faiss.omp_get_max_threads() == before


def test_inputs_are_not_normalised_in_place():
    vectors = clustered(50, 8, 5, 0)
    original = vectors.copy()
    VectorIndex(vectors).search(vectors, 3)
    np.testing.assert_array_equal(vectors, original)


@pytest.mark.parametrize("threshold", [10_000, 0])
def test_npz_round_trip_searches_identically(tmp_path, threshold):
    vectors, queries = clustered(1000, 16, 10, 0), clustered(100, 16, 10, 1)
    index = VectorIndex(vectors, ids=np.arange(1000) * 3, hnsw_threshold=threshold, ef_search=20)
    arrays = index.to_arrays()
    assert {name: array.dtype for name, array in arrays.items()} == {"index": np.uint8, "ids": np.int64}
    np.savez(tmp_path / "index.npz", **arrays)
    with np.load(tmp_path / "index.npz", allow_pickle=False) as stored:
        loaded = VectorIndex.from_arrays(stored)
    assert loaded.kind == index.kind and len(loaded) == len(index)
    for got, expected in zip(loaded.search(queries, 10), index.search(queries, 10)):
        np.testing.assert_array_equal(got, expected)
    if threshold == 0:
        assert loaded.index.hnsw.efSearch == 20  # search effort is part of the stored index


def test_serialized_indexes_whose_sizes_or_graph_disagree_are_refused():
    """Index bytes may come from the bus: faiss would allocate what they declare and follow their ids."""
    import struct

    from services.search import vector_index
    vectors = clustered(200, 8, 5, 0)
    flat = bytes(VectorIndex(vectors).to_arrays()["index"])
    hnsw = bytes(VectorIndex(vectors, hnsw_threshold=0).to_arrays()["index"])
    for blob in (flat, hnsw):
        vector_index.check_serialized(blob)
    inflated = bytearray(flat)
    struct.pack_into("<q", inflated, 8, 10**12)  # ntotal: a terabyte of vectors
    _, _, at = vector_index._header(hnsw, 0)
    for width in ("<f8", "<i4", "<i4", "<u8"):
        _, at = vector_index._vector(hnsw, at, width)
    stray = bytearray(hnsw)
    struct.pack_into("<i", stray, at + 8, 200 + 5)  # the first neighbour: a vector that does not exist
    for blob in (bytes(inflated), bytes(stray), flat + b"\0", flat[:-3], b"IxPQ" + flat[4:], b""):
        with pytest.raises(ValueError, match="index"):
            vector_index.check_serialized(blob)
        with pytest.raises(ValueError):
            VectorIndex.from_arrays({"index": np.frombuffer(blob, np.uint8), "ids": np.arange(200)})
