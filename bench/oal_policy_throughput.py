"""Chapter 5's experiment, dialogs per second in-process vs over the services, side by side in
one run (a benchmark, not a test).

  in-process  `run_experiment`: the learned (REINFORCE) and static conditions in this process,
  bus         `run_experiment_on_bus`: the same phases through nlu, grounding, selection, policy
              and trainer, each its own OS process over Zenoh on loopback (recorder on), the
              policy's weights and the classifiers retrained and announced at every barrier.

  services    the same dialogs as the bus's through the same services, all in this process on the
              in-memory bus (the skill's in-process turn): like for like with the bus, per concurrency.

All count every dialog they ran (the bus skips the static policy's initialisation and
training phases, which learn nothing) over the wall time of the phases alone: features are
cached and the services live before the clock starts.

  python bench/oal_policy_throughput.py [--batch-size 20] [--batches 1 1 1] [--concurrency 1 8] [--keep DIR] [--json]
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

from bench.throughput_report import report, throughput  # noqa: E402
from services.runtime.deployment import deployment, in_process_deployment  # noqa: E402
from services.runtime.launch import free_port  # noqa: E402
from services.runtime.settings import Settings  # noqa: E402
from services.simulator.experiments.oal_policy import (PolicyExperiment, run_experiment,  # noqa: E402
                                                       run_experiment_on_bus)
from services.worlds.context import feature_contexts, world_and_features  # noqa: E402


SERVICES = ("nlu", "grounding", "selection", "policy", "trainer")


def services_in_one_process(settings: Settings, world, config: PolicyExperiment, concurrency: int) -> float:
    """Seconds for the bus's dialogs through the services in this process on the in-memory bus."""
    local = dataclasses.replace(settings, ns=f"{settings.ns}i{concurrency}",
                                run_dir=settings.run_dir.with_name(f"in-process-{concurrency}"))
    with in_process_deployment(local, SERVICES) as running:
        started = time.perf_counter()
        run_experiment_on_bus(running.client, world, config, [0], f"i{concurrency}", concurrency)
        return time.perf_counter() - started


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=20)
    parser.add_argument("--batches", type=int, nargs=3, default=[1, 1, 1], metavar=("INIT", "TRAIN", "TEST"))
    parser.add_argument("--concurrency", type=int, nargs="+", default=[1, 8], help="bus: dialogs at once")
    parser.add_argument("--world", default="tabletop", choices=["tabletop", "emoji"])
    parser.add_argument("--extractor", default="efficientnet", choices=["efficientnet", "handcrafted"])
    parser.add_argument("--n-objects", type=int, default=3000)
    parser.add_argument("--keep", default=None, help="keep the run dir (models, labels, logs) here")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    config = PolicyExperiment(batch_size=args.batch_size, init_batches=args.batches[0],
                              train_batches=args.batches[1], test_batches=args.batches[2])
    with tempfile.TemporaryDirectory() as tmp:
        tmp = args.keep or tmp
        os.environ["OPAL_HOME"] = str(Path(tmp) / "home")  # a supervisor registry of this run only
        settings = Settings(ns=f"oalbench{os.getpid()}", endpoint=f"tcp/127.0.0.1:{free_port()}",
                            run_dir=Path(tmp) / "run", world=args.world, extractor=args.extractor,
                            n_objects=args.n_objects, train_schedule="barrier", confidence="f1", skills="objects")
        world, features = world_and_features(settings, progress=True)
        contexts = feature_contexts(settings)
        in_process_s = {}

        def in_process():  # alone, before the services start: nothing else competes for the CPU
            started = time.perf_counter()
            run_experiment(world, features, contexts, config, ["learned", "static"], [0])
            in_process_s["phases"] = time.perf_counter() - started
        in_process_dialogs = 2 * sum(args.batches) * args.batch_size
        bus_runs = []
        in_process()
        one_process_s = {c: services_in_one_process(settings, world, config, c) for c in args.concurrency}
        with deployment(settings, skills="objects") as running:
            for concurrency in args.concurrency:
                started = time.perf_counter()
                run_experiment_on_bus(running.client, world, config, [0], f"c{concurrency}", concurrency)
                seconds = time.perf_counter() - started
                bus_runs.append({"concurrency": concurrency, "seconds": seconds,
                                 "dialogs": (sum(args.batches) + args.batches[2]) * args.batch_size,
                                 "services_in_one_process_s": one_process_s[concurrency],
                                 "services_in_one_process_over_bus": seconds / one_process_s[concurrency]})
    result = {**throughput(in_process_dialogs, in_process_s["phases"], bus_runs), "world": args.world,
              "batch_size": args.batch_size, "batches": args.batches}
    report(result, args.json, lambda run: f"; the services in one process / bus = "
                                          f"{run['services_in_one_process_over_bus']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
