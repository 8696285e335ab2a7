"""One chapter 6 experiment, wall time in-process vs over the services, side by side in one
run (a benchmark, not a test).

One learned condition (default: q for every level) goes through section 6.5.2's phases,
4 initialisation + 4 training + 5 test batches of 100 dialogs with K = 1000 by default:
  in-process  `run_condition` in this process (pretraining included);
  bus         `run_condition_on_bus`: nlu, grounding, selection, policy, trainer and recorder,
              each its own OS process over Zenoh on loopback; the trainer pretrains, and learns
              after every batch from the logged dialogs;
  services    the same, with the services all in this process on the in-memory bus (the skill's
              in-process turn): like for like with the bus.
Both start with features cached and, for the bus, the services live. The two must give
the same test batches; the script says whether they did.

  python bench/hierarchical_wall_time.py [--batch-size 100] [--batches 4 4 5] [--active-images 1000]
      [--levels q q q] [--concurrency 8] [--json]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from services.skills.hierarchy.attribute_net import AttributeNetSettings  # noqa: E402
from services.skills.hierarchy.hierarchical_learned import Condition  # noqa: E402
from services.runtime.deployment import deployment, in_process_deployment  # noqa: E402
from services.runtime.launch import free_port  # noqa: E402
from services.runtime.settings import Settings  # noqa: E402
from services.simulator.experiments.hierarchical import (DialogSettings, HierarchicalExperiment,  # noqa: E402
                                                         run_condition, run_condition_on_bus)
from services.skills.hierarchy.attribute_updates import pretrain  # noqa: E402
from services.worlds.attribute_splits import attribute_matrix, policy_pools  # noqa: E402
from services.worlds.context import world_and_features  # noqa: E402


def outcomes(batches) -> list[list[tuple[int, int, bool]]]:
    return [[(d.target, d.turns, d.success) for d in batch] for batch in batches]


SERVICES = ("nlu", "grounding", "selection", "policy", "trainer", "recorder")


def services_in_one_process(settings: Settings, run) -> tuple[list, float]:
    """`run(client)`'s result and seconds with the services in this process on the in-memory bus."""
    local = dataclasses.replace(settings, ns=f"{settings.ns}i", run_dir=settings.run_dir.with_name("in-process"))
    with in_process_deployment(local, SERVICES) as running:
        started = time.perf_counter()
        return run(running.client), time.perf_counter() - started


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=100)
    parser.add_argument("--batches", type=int, nargs=3, default=[4, 4, 5], metavar=("INIT", "TRAIN", "TEST"))
    parser.add_argument("--active-images", type=int, default=1000)
    parser.add_argument("--levels", nargs=3, default=["q", "q", "q"], metavar=("DECISION", "CLARIFICATION", "AL"))
    parser.add_argument("--concurrency", type=int, default=8, help="bus: dialogs of a batch at once")
    parser.add_argument("--world", default="tabletop", choices=["tabletop", "emoji"])
    parser.add_argument("--extractor", default="efficientnet", choices=["efficientnet", "handcrafted"])
    parser.add_argument("--n-objects", type=int, default=3000)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    config = HierarchicalExperiment(batch_size=args.batch_size, init_batches=args.batches[0],
                                    train_batches=args.batches[1], test_batches=args.batches[2],
                                    dialog=DialogSettings(active_images=args.active_images),
                                    classifier=AttributeNetSettings(epochs=30))
    condition = Condition(*args.levels)
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["OPAL_HOME"] = str(Path(tmp) / "home")  # a supervisor registry of this run only
        settings = Settings(ns=f"hbench{os.getpid()}", endpoint=f"tcp/127.0.0.1:{free_port()}",
                            run_dir=Path(tmp) / "run", world=args.world, extractor=args.extractor,
                            n_objects=args.n_objects, train_schedule="barrier", skills="hierarchy")
        world, features = world_and_features(settings, progress=True)
        labels = attribute_matrix(world)
        pools = policy_pools(labels, config.seed, config.split_fractions, [])
        measured = {}

        def in_process():  # alone, before the services start: nothing else competes for the CPU
            started = time.perf_counter()
            pretrained = pretrain(features, labels, pools, config.classifier)
            measured["local"] = run_condition(world, features, labels, pools, pretrained, config, condition)["testing"]
            measured["in_process_s"] = time.perf_counter() - started
        in_process()

        def on_services(client):
            return run_condition_on_bus(client, world, labels, pools, config, condition, "bench", [],
                                        args.concurrency)["testing"]
        one_process, one_process_s = services_in_one_process(settings, on_services)
        with deployment(settings) as running:
            started = time.perf_counter()
            remote = on_services(running.client)
            bus_s = time.perf_counter() - started
    local, in_process_s = measured["local"], measured["in_process_s"]
    dialogs = config.dialogs(condition)
    result = {"condition": args.levels, "dialogs": dialogs, "in_process_s": in_process_s, "bus_s": bus_s,
              "bus_over_in_process": bus_s / in_process_s, "services_in_one_process_s": one_process_s,
              "bus_over_services_in_one_process": bus_s / one_process_s,
              "same_test_batches": outcomes(local) == outcomes(remote) == outcomes(one_process),
              "test_success": {"in_process": float(np.mean([d.success for d in local[-1]])),
                               "bus": float(np.mean([d.success for d in remote[-1]]))},
              "batch_size": args.batch_size, "batches": args.batches, "active_images": args.active_images,
              "concurrency": args.concurrency, "cpus": os.cpu_count()}
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"one chapter 6 experiment ({dialogs} dialogs, levels {' '.join(args.levels)}, K = {args.active_images}, "
          f"{os.cpu_count()} CPUs):")
    print(f"  in-process: {in_process_s:.1f} s")
    print(f"  the services in one process ({args.concurrency} dialogs at once): {one_process_s:.1f} s")
    print(f"  bus ({args.concurrency} dialogs at once): {bus_s:.1f} s = {result['bus_over_in_process']:.2f} x in-process, "
          f"{result['bus_over_services_in_one_process']:.2f} x the services in one process")
    print(f"  same test batches: {result['same_test_batches']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
