"""Chapter 4's experiment (the demo), dialogs per second in process vs over the services, side by
side in one run (a benchmark, not a test).

  in-process  `opal demo --in-process`'s path: every service in this process on the in-memory bus
              (services/runtime/bus.py), the same stage functions and trainer, no serialisation
              over a transport and no recorder,
  bus         the same experiment through nlu, grounding, selection, policy, trainer and the
              recorder, each its own OS process over Zenoh on loopback.

Each runs the baseline and inquisitive agents side by side for --rounds rounds of --dialogs
dialogs, --concurrency dialogs of an agent at once (the demo's --batch-size), with a barrier
(retrain, then announce) after every batch. Features are cached and the services live before the
clock starts.

  python bench/demo_throughput.py [--rounds 2] [--dialogs 16] [--concurrency 1 8] [--json]
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.throughput_report import report  # noqa: E402
from services.runtime.deployment import deployment, in_process_deployment  # noqa: E402
from services.runtime.launch import free_port  # noqa: E402
from services.runtime.settings import Settings  # noqa: E402
from services.simulator.demo import AGENTS  # noqa: E402
from services.simulator.experiments.oal_rounds import RoundsConfig, run_experiment  # noqa: E402
from services.worlds.context import world_and_features  # noqa: E402


def dialogs_in_process(settings: Settings, world, config: RoundsConfig, run_id: str) -> float:
    """Seconds for the experiment with every service on one in-memory bus (a run dir of its own)."""
    settings = dataclasses.replace(settings, run_dir=settings.run_dir / run_id)
    with in_process_deployment(settings, ("nlu", "grounding", "selection", "policy", "trainer")) as running:
        started = time.perf_counter()
        run_experiment(running.client, world, {kind: f"{kind}-{run_id}" for kind in AGENTS}, config, run_id)
        return time.perf_counter() - started


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--dialogs", type=int, default=16, help="dialogs per round and agent")
    parser.add_argument("--concurrency", type=int, nargs="+", default=[1, 8], help="dialogs of an agent at once")
    parser.add_argument("--world", default="tabletop", choices=["tabletop", "emoji"])
    parser.add_argument("--extractor", default="efficientnet", choices=["efficientnet", "handcrafted"])
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["OPAL_HOME"] = str(Path(tmp) / "home")  # a supervisor registry of this run only
        settings = Settings(ns=f"demobench{os.getpid()}", endpoint=f"tcp/127.0.0.1:{free_port()}",
                            run_dir=Path(tmp) / "run", world=args.world, extractor=args.extractor,
                            train_schedule="barrier", skills="objects")
        world, _ = world_and_features(settings, progress=True)
        configs = {c: RoundsConfig(rounds=args.rounds, dialogs_per_round=args.dialogs, batch_size=c)
                   for c in args.concurrency}
        dialogs = len(AGENTS) * args.rounds * args.dialogs
        local = {c: dialogs_in_process(dataclasses.replace(settings, run_dir=Path(tmp) / "local"), world, config,
                                       f"local{c}") for c, config in configs.items()}
        bus_runs = []
        with deployment(settings) as running:
            for concurrency, config in configs.items():
                started = time.perf_counter()
                run_experiment(running.client, world, {kind: f"{kind}-c{concurrency}" for kind in AGENTS}, config,
                               f"c{concurrency}")
                bus_runs.append({"concurrency": concurrency, "dialogs": dialogs,
                                 "seconds": time.perf_counter() - started})
    result = {"in_process": [{"concurrency": c, "dialogs": dialogs, "seconds": s, "dialogs_per_s": dialogs / s}
                             for c, s in local.items()],
              "bus": [{**run, "dialogs_per_s": run["dialogs"] / run["seconds"],
                       "in_process_over_bus": run["seconds"] / local[run["concurrency"]]} for run in bus_runs],
              "world": args.world, "rounds": args.rounds, "dialogs_per_round": args.dialogs}
    if args.json:
        report(result, True)
        return 0
    for here, there in zip(result["in_process"], result["bus"]):
        print(f"{here['concurrency']} at once: in-process {here['dialogs_per_s']:.1f} dialogs/s, bus "
              f"{there['dialogs_per_s']:.1f} dialogs/s; in-process / bus = {there['in_process_over_bus']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
