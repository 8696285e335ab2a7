"""`opal demo`: the chapter 4 experiment over Zenoh, the Table 4.1 analogue, results.json."""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from services.progress import progress_bar
from services.runtime.service import Settings
from services.simulator.experiments.oal_rounds import (Incomplete, RoundsConfig, run_experiment, summarize,
                                                       welch_last_round)

THESIS_ROUND3 = {"baseline": 0.175, "inquisitive": 0.325}  # Table 4.1


def run_demo(args) -> int:
    from services.cli import NoServices, _bus, _settings, bring_up, status
    from services.runtime.launch import running_supervisor, stop_supervisor, wait_live
    from services.worlds.context import world_and_features

    stamp = time.strftime("%Y%m%d-%H%M%S")
    results_dir = args.run_dir or Path("runs") / stamp
    if args.attach:  # asked for: that deployment's services, world and features; its run dir keeps the log
        running = running_supervisor(args.attach)
        if running is None:
            raise NoServices(args.attach)
        settings = Settings.from_argv(running["settings"])
        print(f"using the services running in ns {settings.ns} (run dir {settings.run_dir}; results in "
              f"{results_dir})", file=sys.stderr)
    else:  # a deployment of its own: nothing learned before leaks into the experiment
        args.ns = args.ns or f"demo-{stamp}"
        if running_supervisor(args.ns):
            raise RuntimeError(f"ns {args.ns} is already running; `--attach {args.ns}` runs the demo on its "
                               f"services, or leave out --ns for a fresh one")
        args.run_dir = results_dir
        args.train_schedule = "barrier"  # experiments retrain after each batch and wait for it
        settings = _settings(args)
        print(f"ns {settings.ns}; log, models, labels and results in {results_dir}", file=sys.stderr)
    config = RoundsConfig(rounds=args.rounds, dialogs_per_round=args.dialogs or (12 if args.quick else 80),
                          seed=args.seed, batch_size=args.batch_size)
    started, started_ns = time.time(), time.time_ns()
    gave_up: Incomplete | None = None
    if not args.attach:
        bring_up(settings, args.timeout)
    try:
        world, _ = world_and_features(settings)
        console = Console(width=max(100, Console().width))
        with _bus(settings) as bus:
            wait_live(bus, settings.ns, timeout=args.timeout)
            from services.simulator.client import DialogClient
            client = DialogClient(bus, settings.ns, trainer_timeout=args.trainer_timeout)
            agents = {kind: f"{kind}-{stamp}" for kind in ("baseline", "inquisitive")}
            bars = {kind: progress_bar(total=config.rounds * config.dialogs_per_round, desc=f"{kind:12s}",
                                       unit="dialog", position=i, file=sys.stderr) for i, kind in enumerate(agents)}
            try:
                results = run_experiment(client, world, agents, config, run_id=stamp,
                                         on_dialog=lambda kind, r: bars[kind].update(1))
            except Incomplete as exc:  # the services stopped answering: keep and report what finished
                results, gave_up = exc.results, exc
            for bar in bars.values():
                bar.close()
            client.shutdown()
        time.sleep(1.0)  # let the recorder take the last outcomes
        recorder = [row for row in status(settings) if row["service"] == "recorder"]
        log_file = recorder[0].get("log_file") if recorder else None
    finally:
        if not args.attach:
            print(f"stopping ns {settings.ns}", file=sys.stderr, flush=True)
            stop_supervisor(settings.ns)
    rows = summarize(results, config.rounds)
    p_value = welch_last_round(results, config.rounds, "baseline", "inquisitive")
    wall_s = time.time() - started
    from replay.reader import log_info
    messages = log_info([Path(log_file).parent], since_ns=started_ns)["messages"] if log_file else None

    table = Table(title=f"Opportunistic active learning, {settings.world} world, {settings.extractor} features "
                        f"(Table 4.1 analogue)")
    for column in ("agent", "round", "success rate", "dialogs", "questions / dialog", "thesis"):
        table.add_column(column, justify="left" if column == "agent" else "right")
    for row in rows:
        last = row["round"] == config.rounds
        table.add_row(row["agent"], f"{row['round']}{' (test)' if last else ''}", f"{row['success_rate']:.3f}",
                      str(row["dialogs"]), f"{row['mean_questions']:.2f}",
                      f"{THESIS_ROUND3[row['agent']]:.3f}" if last and config.rounds == 3 else "")
    console.print(table)
    console.print(f"success rate: share of dialogs whose guess was the described object, among {config.test_size} "
                  f"candidates (chance {1 / config.test_size:.2f}); dialogs: per agent and round; questions / "
                  f"dialog: label and example queries before the guess; thesis: Table 4.1's round-3 success; "
                  f"round {config.rounds} (test) does not train.")
    console.print(f"Welch t-test, round {config.rounds}, inquisitive vs baseline: p = {p_value:.4f} (the chance of a "
                  f"gap this large between the agents if they were equally good; below 0.05 is the usual bar)")
    console.print(f"wall time {wall_s:.1f} s; {messages} messages logged in {log_file}")

    if gave_up is not None:
        console.print(f"INCOMPLETE: gave up ({gave_up}); the table has the {sum(map(len, results.values()))} dialogs "
                      f"that finished")
    document = {"experiment": "oal-rounds", "complete": gave_up is None, "rows": rows, "log": log_file,
                "p_value_last_round": None if math.isnan(p_value) else p_value,
                "wall_time_s": wall_s, "messages": messages, "ns": settings.ns,
                "config": {"rounds": config.rounds, "dialogs_per_round": config.dialogs_per_round,
                           "test_size": config.test_size, "train_size": config.train_size, "seed": config.seed,
                           "world": settings.world, "n_objects": settings.n_objects, "extractor": settings.extractor}}
    if gave_up is not None:
        document["gave_up"] = str(gave_up)
        document["unstored_label_sessions"] = sorted(gave_up.unstored)  # ended, but no trainer stored their labels
    results_dir.mkdir(parents=True, exist_ok=True)
    targets = [results_dir / "results.json"] + ([args.json] if args.json else [])
    for target in targets:
        Path(target).parent.mkdir(parents=True, exist_ok=True)
        Path(target).write_text(json.dumps(document, indent=2))
    console.print(f"results: {', '.join(map(str, targets))}")
    if gave_up is not None:
        print(f"opal demo: gave up ({gave_up}); {results_dir / 'results.json'} has the dialogs that finished, "
              f"marked incomplete", file=sys.stderr)
        return 1
    return 0
