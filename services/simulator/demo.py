"""`opal demo`: the chapter 4 experiment over Zenoh, the Table 4.1 analogue, results.json."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table
from tqdm import tqdm

from services.simulator.experiments.oal_rounds import RoundsConfig, run_experiment, summarize, welch_last_round

THESIS_ROUND3 = {"baseline": 0.175, "inquisitive": 0.325}  # Table 4.1


def run_demo(args) -> int:
    from services.cli import _bus, _settings, bring_up, status
    from services.runtime.launch import running_supervisor, stop_supervisor, wait_live
    from services.worlds.context import world_and_features

    stamp = time.strftime("%Y%m%d-%H%M%S")
    if args.ns == "default":
        args.ns = f"demo-{stamp}"
    if args.run_dir is None:
        args.run_dir = Path("runs") / stamp
    settings = _settings(args)
    config = RoundsConfig(rounds=args.rounds, dialogs_per_round=args.dialogs or (12 if args.quick else 40),
                          seed=args.seed)
    started = time.time()
    running = running_supervisor(settings.ns)
    if running:
        print(f"using the services already running in ns {settings.ns}", file=sys.stderr)
        settings.run_dir = Path(running["run_dir"])
    else:
        bring_up(settings, args.timeout)
    world, _ = world_and_features(settings)
    console = Console()
    try:
        with _bus(settings) as bus:
            wait_live(bus, settings.ns, timeout=args.timeout)
            from services.simulator.client import DialogClient
            client = DialogClient(bus, settings.ns)
            agents = {kind: f"{kind}-{stamp}" for kind in ("baseline", "inquisitive")}
            bars = {kind: tqdm(total=config.rounds * config.dialogs_per_round, desc=f"{kind:12s}", unit="dialog",
                               position=i, file=sys.stderr) for i, kind in enumerate(agents)}
            results = run_experiment(client, world, agents, config, run_id=stamp,
                                     on_dialog=lambda kind, r: bars[kind].update(1))
            for bar in bars.values():
                bar.close()
            client.shutdown()
        time.sleep(1.0)  # let the recorder take the last outcomes
        recorder = [row for row in status(settings) if row["service"] == "recorder"]
        log_file = recorder[0].get("log_file") if recorder else None
    finally:
        if not running:
            stop_supervisor(settings.ns)
    rows = summarize(results, config.rounds)
    p_value = welch_last_round(results, config.rounds, "baseline", "inquisitive")
    wall_s = time.time() - started
    messages = None
    if log_file and not running:
        from replay.reader import log_info
        messages = log_info([Path(log_file).parent])["messages"]

    table = Table(title=f"Opportunistic active learning, {settings.world} world ({settings.extractor} features) "
                        f"— success rate per round (Table 4.1 analogue)")
    table.add_column("agent")
    for r in range(1, config.rounds + 1):
        table.add_column(f"round {r}" + (" (test)" if r == config.rounds else ""), justify="right")
    table.add_column("questions/dialog", justify="right")
    table.add_column("thesis round 3", justify="right")
    for kind in ("baseline", "inquisitive"):
        mine = [row for row in rows if row["agent"] == kind]
        table.add_row(kind, *[f"{row['success_rate']:.3f} (n={row['dialogs']})" for row in mine],
                      f"{sum(r['mean_questions'] * r['dialogs'] for r in mine) / max(1, sum(r['dialogs'] for r in mine)):.2f}",
                      f"{THESIS_ROUND3[kind]:.3f}")
    console.print(table)
    console.print(f"Welch t-test, round {config.rounds}, inquisitive vs baseline: p = {p_value:.4f}")
    console.print(f"wall time {wall_s:.1f} s; log {log_file} ({messages} messages)")

    document = {"experiment": "oal-rounds", "rows": rows, "log": log_file, "p_value_last_round": p_value,
                "wall_time_s": wall_s, "messages": messages, "ns": settings.ns,
                "config": {"rounds": config.rounds, "dialogs_per_round": config.dialogs_per_round,
                           "test_size": config.test_size, "train_size": config.train_size, "seed": config.seed,
                           "world": settings.world, "n_objects": settings.n_objects, "extractor": settings.extractor}}
    settings.run_dir.mkdir(parents=True, exist_ok=True)
    targets = [settings.run_dir / "results.json"] + ([args.json] if args.json else [])
    for target in targets:
        Path(target).parent.mkdir(parents=True, exist_ok=True)
        Path(target).write_text(json.dumps(document, indent=2))
    console.print(f"results: {', '.join(map(str, targets))}")
    return 0
