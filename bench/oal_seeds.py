"""The chapter 4 experiment over several seeds, in one process on the in-memory bus (an
experiment, not a test): per round and agent the mean success rate and its standard error
across seeds, and paired t-tests (scipy) of inquisitive against baseline per round.

  python bench/oal_seeds.py [--seeds 1-6] [--dialogs 80] [--extractor efficientnet] [--json]
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
from scipy import stats

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.progress import progress_bar  # noqa: E402
from services.runtime.bus import InMemoryBus  # noqa: E402
from services.runtime.launch import start_in_process  # noqa: E402
from services.runtime.service import Settings  # noqa: E402
from services.simulator.client import DialogClient  # noqa: E402
from services.simulator.experiments.oal_rounds import RoundsConfig, run_experiment, summarize  # noqa: E402
from services.worlds.context import world_and_features  # noqa: E402

AGENTS = ("baseline", "inquisitive")


def seed_range(text: str) -> list[int]:
    first, _, last = text.partition("-")
    return list(range(int(first), int(last or first) + 1))


def one_seed(seed: int, args) -> dict[tuple[str, int], float]:
    with tempfile.TemporaryDirectory(prefix="opal-seeds-") as tmp:
        settings = Settings(ns="seeds", run_dir=Path(tmp), cache_dir=args.cache_dir, extractor=args.extractor,
                            train_schedule="barrier")
        world, _ = world_and_features(settings, progress=False)
        bus = InMemoryBus()
        services = start_in_process(bus, settings)
        client = DialogClient(bus, "seeds")
        try:
            results = run_experiment(client, world, {a: a for a in AGENTS},
                                     RoundsConfig(rounds=args.rounds, dialogs_per_round=args.dialogs, seed=seed),
                                     run_id=f"s{seed}")
        finally:
            client.shutdown()
            for service in services:
                service.stop()
    return {(row["agent"], row["round"]): row["success_rate"] for row in summarize(results, args.rounds)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=seed_range, default=seed_range("1-6"), help="e.g. 1-6 (default)")
    parser.add_argument("--dialogs", type=int, default=80, help="dialogs per agent per round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--extractor", default="efficientnet", choices=["efficientnet", "handcrafted"])
    parser.add_argument("--cache-dir", type=Path, default=Path("runs/cache"))
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    world_and_features(Settings(cache_dir=args.cache_dir, extractor=args.extractor), progress=True)
    per_seed = [one_seed(seed, args) for seed in progress_bar(args.seeds, desc="seeds", file=sys.stderr)]
    rows = []
    for r in range(1, args.rounds + 1):
        rates = {agent: np.array([s[(agent, r)] for s in per_seed]) for agent in AGENTS}
        sem = {agent: float(stats.sem(v)) if len(v) > 1 else 0.0 for agent, v in rates.items()}
        p = float(stats.ttest_rel(rates["inquisitive"], rates["baseline"]).pvalue) if len(per_seed) > 1 else None
        rows.append({"round": r, **{f"{a}_mean": float(rates[a].mean()) for a in AGENTS},
                     **{f"{a}_sem": sem[a] for a in AGENTS}, "paired_p": p})
    if args.json:
        print(json.dumps({"seeds": args.seeds, "dialogs_per_round": args.dialogs, "rows": rows}))
        return
    print(f"seeds {args.seeds}, {args.dialogs} dialogs per agent per round, {args.extractor} features")
    print(f"{'round':>5s} {'baseline':>15s} {'inquisitive':>15s} {'paired p':>9s}")
    for row in rows:
        p = f"{row['paired_p']:.3f}" if row["paired_p"] is not None else "-"
        print(f"{row['round']:>5d} {row['baseline_mean']:>8.3f} ±{row['baseline_sem']:.3f} "
              f"{row['inquisitive_mean']:>8.3f} ±{row['inquisitive_sem']:.3f} {p:>9s}")


if __name__ == "__main__":
    main()
