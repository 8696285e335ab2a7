"""Chapter 3's experiment, dialogs per second in-process vs over the services, side by side in
one run (a benchmark, not a test).

  in-process  `run_experiment`: every agent in this process (the same pure functions per turn),
  bus         `run_on_services`: the same dialogs through nlu, grounding, selection, policy and
              trainer, each its own OS process over Zenoh on loopback (recorder on), the parser
              and the KTD-Q policy learned by the trainer and announced at every barrier.

Both count every dialog they ran (the bus also counts its imitation dialogs, which in-process
runs once in `initial_agent`), over the wall time of the experiment alone: the services are live
before the clock starts. The bus path checks that it gave the in-process rows.

  python bench/commands_throughput.py [--batch-size 10] [--test-dialogs 20] [--concurrency 1 8] [--json]
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.throughput_report import report, throughput  # noqa: E402
from services.runtime.deployment import deployment  # noqa: E402
from services.runtime.launch import free_port  # noqa: E402
from services.runtime.settings import Settings  # noqa: E402
from services.simulator.experiments.commands import (CommandDomain, CommandExperiment, run_experiment,  # noqa: E402
                                                      run_on_services, summary_rows)
from services.models.store import ModelStore  # noqa: E402
from services.worlds.office import OfficeWorld  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, default=4)
    parser.add_argument("--batch-size", type=int, default=10)
    parser.add_argument("--test-dialogs", type=int, default=20)
    parser.add_argument("--imitation", type=int, default=20)
    parser.add_argument("--concurrency", type=int, nargs="+", default=[1, 8], help="bus: dialogs at once")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    config = CommandExperiment(batches=args.batches, batch_size=args.batch_size, test_dialogs=args.test_dialogs,
                               heldout_commands=20, imitation_dialogs=args.imitation)
    per_agent = config.batches * config.batch_size + 2 * config.test_dialogs
    world = OfficeWorld.load()
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["OPAL_HOME"] = str(Path(tmp) / "home")  # a supervisor registry of this run only
        settings = Settings(ns=f"cmdbench{os.getpid()}", endpoint=f"tcp/127.0.0.1:{free_port()}",
                            run_dir=Path(tmp) / "run", cache_dir=Path(tmp) / "cache", n_objects=240,
                            extractor="handcrafted", train_schedule="barrier")
        local = {}

        def in_process():  # alone, before the services start: nothing else competes for the CPU
            started = time.perf_counter()
            local["results"] = run_experiment(world, config)
            local["seconds"] = time.perf_counter() - started
        in_process_dialogs = len(config.agents) * per_agent + config.imitation_dialogs
        bus_runs = []
        in_process()
        with deployment(settings, skills="commands") as running:
            for concurrency in args.concurrency:
                started = time.perf_counter()
                results = run_on_services(running.client, ModelStore(settings.run_dir / "models"),
                                          CommandDomain(world), config, f"b{concurrency}", concurrency)
                bus_runs.append({"concurrency": concurrency, "seconds": time.perf_counter() - started,
                                 "dialogs": in_process_dialogs,
                                 "same_rows": summary_rows(results) == summary_rows(local["results"])})
    report(throughput(in_process_dialogs, local["seconds"], bus_runs), args.json,
           lambda run: f"; same rows: {run['same_rows']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
