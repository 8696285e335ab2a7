"""Dialogs per second in one process against over the services, as the throughput benchmarks
report them: the rates, the in-process / bus ratio per concurrency, as a table or JSON."""
from __future__ import annotations

import json
from collections.abc import Callable


def throughput(in_process_dialogs: int, in_process_s: float, bus_runs: list[dict]) -> dict:
    """`bus_runs`: {"concurrency", "dialogs", "seconds", ...} per run over the services."""
    rate = in_process_dialogs / in_process_s
    return {"in_process": {"dialogs": in_process_dialogs, "seconds": in_process_s, "dialogs_per_s": rate},
            "bus": [{**run, "dialogs_per_s": run["dialogs"] / run["seconds"],
                     "in_process_over_bus": rate / (run["dialogs"] / run["seconds"])} for run in bus_runs]}


def report(result: dict, as_json: bool, suffix: Callable[[dict], str] = lambda run: "") -> None:
    if as_json:
        print(json.dumps(result, indent=2))
        return
    local = result["in_process"]
    print(f"in-process: {local['dialogs']} dialogs in {local['seconds']:.1f} s = {local['dialogs_per_s']:.1f} dialogs/s")
    for run in result["bus"]:
        print(f"bus, {run['concurrency']} at once: {run['dialogs']} dialogs in {run['seconds']:.1f} s = "
              f"{run['dialogs_per_s']:.1f} dialogs/s; in-process / bus = {run['in_process_over_bus']:.2f}"
              + suffix(run))
