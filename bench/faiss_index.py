"""Flat vs HNSW cosine top-10 of services/search/vector_index.py, side by side in one run (a benchmark, not a test).

For each size N, N clustered vectors (Gaussian clusters around random centres: HNSW recall on iid Gaussian data says
little about embeddings) go into both a flat and an HNSW VectorIndex, which report
  build_s     building the index (normalising included),
  p50_ms      median latency of one top-10 query on one faiss thread (search(..., threads=1)),
  batch_qps   top-10 queries per second of one batch of --queries at faiss's default thread count,
  recall@10   the fraction of flat's exact top 10 that HNSW also returns (flat's is 1 by definition),
and the ratios flat / HNSW latency and HNSW / flat throughput. Queries are new points around the same centres.
HNSW_THRESHOLD in vector_index.py is chosen from this table.

  python bench/faiss_index.py [--sizes 10000 100000 1000000] [--dim 64] [--queries 1000] [--json]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import faiss
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.search.vector_index import VectorIndex  # noqa: E402

K = 10


def log(message: str) -> None:
    print(f"[faiss_index {time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def clustered(n: int, centres: np.ndarray, spread: float, rng: np.random.Generator) -> np.ndarray:
    return centres[rng.integers(len(centres), size=n)] + spread * rng.standard_normal((n, centres.shape[1]), np.float32)


def measure(index: VectorIndex, queries: np.ndarray, single: int) -> tuple[dict, np.ndarray]:
    """Single-query p50 on one thread, and the batch's throughput (repeated to >= 0.5 s) and top-10 ids."""
    for query in queries[:5]:  # warm-up
        index.search(query, K, threads=1)
    latencies = []
    for query in queries[:single]:
        started = time.perf_counter()
        index.search(query, K, threads=1)
        latencies.append(time.perf_counter() - started)
    runs, started = 0, time.perf_counter()
    while runs == 0 or time.perf_counter() - started < 0.5:
        _, found = index.search(queries, K)
        runs += 1
    batch_s = (time.perf_counter() - started) / runs
    return {"p50_ms": 1e3 * float(np.median(latencies)), "batch_qps": len(queries) / batch_s}, found


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    parser.add_argument("--dim", type=int, default=64, help="the joint embedding dimension")
    parser.add_argument("--queries", type=int, default=1000, help="the batch; also recall@10 is over these")
    parser.add_argument("--single", type=int, default=200, help="single queries for the p50 (the batch's first)")
    parser.add_argument("--clusters", type=int, default=1000)
    parser.add_argument("--spread", type=float, default=1.0, help="per-dimension std of a cluster (centres ~ N(0, 1))")
    parser.add_argument("--m", type=int, default=32)
    parser.add_argument("--ef-construction", type=int, default=80)
    parser.add_argument("--ef-search", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    centres = rng.standard_normal((args.clusters, args.dim), np.float32)
    queries = clustered(args.queries, centres, args.spread, rng)
    hnsw = {"m": args.m, "ef_construction": args.ef_construction, "ef_search": args.ef_search}
    rows = []
    for n in args.sizes:
        vectors = clustered(n, centres, args.spread, rng)
        row = {"n": n}
        for kind, threshold in [("flat", n + 1), ("hnsw", 0)]:
            log(f"N = {n}: building {kind}")
            started = time.perf_counter()
            index = VectorIndex(vectors, hnsw_threshold=threshold, **hnsw)
            row[kind] = {"build_s": time.perf_counter() - started}
            log(f"N = {n}: {kind} built in {row[kind]['build_s']:.1f} s, searching")
            stats, row[f"{kind}_found"] = measure(index, queries, args.single)
            row[kind].update(stats)
            del index
        exact, approximate = row.pop("flat_found"), row.pop("hnsw_found")
        row["flat"]["recall_at_10"] = 1.0
        hits = [len(np.intersect1d(e, a)) for e, a in zip(exact, approximate)]
        row["hnsw"]["recall_at_10"] = float(np.mean(hits)) / K
        row["flat_over_hnsw_latency"] = row["flat"]["p50_ms"] / row["hnsw"]["p50_ms"]
        row["hnsw_over_flat_throughput"] = row["hnsw"]["batch_qps"] / row["flat"]["batch_qps"]
        rows.append(row)
    result = {"dim": args.dim, "clusters": args.clusters, "spread": args.spread, "queries": args.queries,
              "single": args.single, "threads": faiss.omp_get_max_threads(), **hnsw, "rows": rows}
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"d = {args.dim}, {args.clusters} clusters (spread {args.spread:g}), top-{K}; HNSW M = {args.m}, "
          f"efConstruction = {args.ef_construction}, efSearch = {args.ef_search}")
    print(f"p50 over {args.single} single queries on 1 thread; batch of {args.queries} on {result['threads']} threads")
    print(f"{'N':>9s} {'index':5s} {'build_s':>8s} {'p50_ms':>8s} {'batch_qps':>10s} {'recall@10':>9s}")
    for row in rows:
        for kind in ["flat", "hnsw"]:
            stats = row[kind]
            print(f"{row['n']:>9d} {kind:5s} {stats['build_s']:>8.2f} {stats['p50_ms']:>8.3f} "
                  f"{stats['batch_qps']:>10.0f} {stats['recall_at_10']:>9.3f}")
        print(f"{'':>9s} flat / hnsw latency = {row['flat_over_hnsw_latency']:.2f}, "
              f"hnsw / flat throughput = {row['hnsw_over_flat_throughput']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
