"""`opal demo`: the chapter 4 experiment (section 4.5, Table 4.1) over Zenoh, one seed or
several in turn on one deployment; with --in-process each seed runs on an in-memory bus with
every service in its own process (--jobs at once). Prints the Table 4.1 analogue and writes
results.json and a report (table.md, plots per round)."""
from __future__ import annotations

import dataclasses
import functools
import json
import math
import sys
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from services.progress import progress_bar
from services.runtime.deployment import (NoServices, deployment, edge_settings, health, in_process_deployment,
                                         refuse_learned_state)
from services.runtime.launch import running_supervisor
from services.runtime.settings import Settings
from services.simulator.experiments.oal_rounds import (Incomplete, RoundsConfig, protocol_config, run_experiment,
                                                       summarize, welch_last_round)
from services.simulator.experiments.reproduce import (Comparison, format_cell, mean_ci95, paired_p,
                                                      report_directory, run_seeds, welch_p, write_report)
from services.worlds.context import cache_features, world_and_features

AGENTS = ("baseline", "inquisitive")
THESIS = {"baseline": (0.175, 0.225, 0.175), "inquisitive": (0.35, 0.325, 0.325)}  # Table 4.1, rounds 1-3


def rounds_config(args) -> RoundsConfig:
    """The protocol's settings, with the flags given overriding them."""
    changes = {"rounds": args.rounds, "seed": args.seed, "batch_size": args.batch_size}
    if args.dialogs or args.quick:
        changes["dialogs_per_round"] = args.dialogs or 12
    if args.retrain:
        changes["retrain"] = args.retrain
    if args.unlabeled_only is not None:
        changes["unlabeled_only"] = args.unlabeled_only
    return protocol_config(args.protocol, **changes)


def seed_directory(run_dir: Path, seed: int) -> Path:
    """Where an in-process seed's services keep their models, labels and log."""
    return Path(run_dir) / "seeds" / str(seed)


def in_process_seed(settings: Settings, config: RoundsConfig, seed: int) -> dict:
    """One seed on an in-memory bus, every service in this process, in a run dir of its own."""
    settings = dataclasses.replace(settings, run_dir=seed_directory(settings.run_dir, seed))
    world, _ = world_and_features(settings, progress=False)
    with in_process_deployment(settings) as running:
        results = run_experiment(running.client, world, {kind: kind for kind in AGENTS},
                                 dataclasses.replace(config, seed=seed), run_id=f"s{seed}")
    return {"seed": seed, "rows": summarize(results, config.rounds)}


def over_seeds(per_seed: list[dict], rounds: int) -> tuple[list[Comparison], dict, dict]:
    """Table 4.1 (thesis beside ours, 95 % intervals over seeds), the curves per round, and the
    tests: the thesis names none for chapter 4; Welch's t-test over seeds, as for chapters 5-7,
    and the paired t-test (both agents get the same dialogs in a seed)."""
    def per_round(agent: str, r: int, metric: str) -> list[float]:
        return [row[metric] for seed in per_seed for row in seed["rows"]
                if row["agent"] == agent and row["round"] == r and row["dialogs"]]
    comparisons, tests = [], {}
    for r in range(1, rounds + 1):
        for agent in AGENTS:
            thesis = THESIS[agent][r - 1] if rounds == 3 else None
            comparisons.append(Comparison("4.1", f"round {r}", f"{agent} success rate", thesis,
                                          mean_ci95(per_round(agent, r, "success_rate"))))
            comparisons.append(Comparison("4.1", f"round {r}", f"{agent} dialog length", None,
                                          mean_ci95(per_round(agent, r, "mean_length"))))
        rates = [per_round(agent, r, "success_rate") for agent in AGENTS]
        tests[f"round {r}: inquisitive vs baseline success, Welch p over seeds"] = welch_p(rates[1], rates[0])
        if len(rates[0]) == len(rates[1]):
            tests[f"round {r}: inquisitive vs baseline success, paired p over seeds"] = paired_p(rates[1], rates[0])
    curves = {name: {agent: [[row[metric] for row in seed["rows"] if row["agent"] == agent] for seed in per_seed]
                     for agent in AGENTS}
              for name, metric in (("success", "success_rate"), ("dialog length", "mean_length"))}
    return comparisons, curves, tests


def run_demo(args) -> int:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    results_dir = args.run_dir or Path("runs") / stamp
    config = rounds_config(args)
    seeds = list(range(args.seed, args.seed + args.seeds))  # the dialogs' seeds; the world is --seed's
    started, started_ns = time.time(), time.time_ns()
    log_file = messages = gave_up = None
    if args.in_process:
        settings, per_seed = in_process(args, results_dir, config, seeds)
    else:
        settings, per_seed, gave_up, log_file = over_the_bus(args, results_dir, config, seeds, stamp)
    if log_file:
        from replay.reader import log_info
        messages = log_info([Path(log_file).parent], since_ns=started_ns)["messages"]
    wall_s = time.time() - started
    comparisons, curves, tests = over_seeds(per_seed, config.rounds)
    # one seed: Welch's t-test over the last round's dialogs (no spread over seeds to test)
    p_value = per_seed[0].get("p_value_last_round", math.nan) if len(per_seed) == 1 else math.nan
    print_table(settings, config, args.protocol, per_seed, comparisons, tests, p_value, wall_s, log_file, messages,
                gave_up)
    document = {"experiment": "oal-rounds", "protocol": args.protocol, "complete": gave_up is None,
                "seeds": [seed["seed"] for seed in per_seed],
                "rows": [{"seed": seed["seed"], **row} for seed in per_seed for row in seed["rows"]],
                "comparison": [dataclasses.asdict(c) for c in comparisons], "tests": tests,
                "p_value_last_round": None if math.isnan(p_value) else p_value,
                "log": log_file, "wall_time_s": wall_s, "messages": messages,
                "ns": None if args.in_process else settings.ns, "in_process": bool(args.in_process),
                "config": {"rounds": config.rounds, "dialogs_per_round": config.dialogs_per_round,
                           "test_size": config.test_size, "train_size": config.train_size, "seed": config.seed,
                           "retrain": config.retrain, "unlabeled_only": config.unlabeled_only,
                           "batch_size": config.batch_size, "world": settings.world,
                           "n_objects": settings.n_objects, "extractor": settings.extractor}}
    if gave_up is not None:
        document["gave_up"] = str(gave_up)
        document["unstored_label_sessions"] = sorted(gave_up.unstored)  # ended, but no trainer stored their labels
    write_results(args, results_dir, document, comparisons, curves, tests, len(per_seed))
    if gave_up is not None:
        print(f"opal demo: gave up ({gave_up}); {results_dir / 'results.json'} has the dialogs that finished, "
              f"marked incomplete", file=sys.stderr)
        return 1
    return 0


def in_process(args, results_dir: Path, config: RoundsConfig, seeds: list[int]) -> tuple[Settings, list[dict]]:
    """Each seed on an in-memory bus with every service in its process, --jobs at once."""
    if args.attach:
        raise RuntimeError("--in-process starts its own services; leave out --attach")
    refuse_learned_state([seed_directory(results_dir, seed) for seed in seeds])
    settings = dataclasses.replace(edge_settings(args), ns="demo", run_dir=results_dir, train_schedule="barrier")
    world_and_features(settings)  # computed once here, read from the cache by every seed's process
    print(f"in process, {len(seeds)} seeds, {args.jobs} at once; models, labels, logs and results in "
          f"{results_dir}", file=sys.stderr)
    bar = progress_bar(total=len(seeds), desc="seeds", unit="seed", file=sys.stderr)
    per_seed = run_seeds(functools.partial(in_process_seed, settings, config), seeds, args.jobs, lambda: bar.update(1))
    bar.close()
    return settings, per_seed


def over_the_bus(args, results_dir: Path, config: RoundsConfig, seeds: list[int], stamp: str
                 ) -> tuple[Settings, list[dict], Incomplete | None, str | None]:
    """The seeds one after another over a deployment of its own (or, with --attach, that
    deployment's services, world and features; its run dir keeps the log): the settings, each
    seed's rows, why it gave up (None: it did not) and the recorder's log file."""
    if args.attach:
        running = running_supervisor(args.attach)
        if running is None:
            raise NoServices(args.attach)
        settings = Settings.from_argv(running["settings"])
        print(f"using the services running in ns {settings.ns} (run dir {settings.run_dir}; results in "
              f"{results_dir})", file=sys.stderr)
    else:  # a deployment of its own: nothing learned before leaks into the experiment
        ns = args.ns or f"demo-{stamp}"
        if running_supervisor(ns):
            raise RuntimeError(f"ns {ns} is already running; `--attach {ns}` runs the demo on its services, or "
                               f"leave out --ns for a fresh one")
        # experiments retrain after each batch and wait for it
        settings = dataclasses.replace(edge_settings(args), ns=ns, run_dir=results_dir, train_schedule="barrier")
        print(f"ns {settings.ns}; log, models, labels and results in {results_dir}", file=sys.stderr)
    with deployment(settings, skills="objects", timeout=args.timeout, trainer_timeout=args.trainer_timeout, warm=cache_features,
                    attach=bool(args.attach)) as running:
        world, _ = world_and_features(settings)
        per_seed, gave_up = seeds_on_bus(running.client, world, config, seeds, stamp)
        time.sleep(1.0)  # let the recorder take the last outcomes
        recorder = [row for row in health(running.bus, settings.ns) if row["service"] == "recorder"]
    return settings, per_seed, gave_up, recorder[0].get("log_file") if recorder else None


def seeds_on_bus(client, world, config: RoundsConfig, seeds: list[int], stamp: str
                 ) -> tuple[list[dict], Incomplete | None]:
    """One seed after another; each seed's agents are new (models are scoped by name). Stops at the
    first seed that gave up (the services stopped answering), keeping what finished."""
    bars = {kind: progress_bar(total=len(seeds) * config.rounds * config.dialogs_per_round, desc=f"{kind:12s}",
                               unit="dialog", position=i, file=sys.stderr) for i, kind in enumerate(AGENTS)}
    per_seed, gave_up = [], None
    for seed in seeds:
        run_id = stamp if len(seeds) == 1 else f"{stamp}-s{seed}"
        agents = {kind: f"{kind}-{run_id}" for kind in AGENTS}
        try:
            results = run_experiment(client, world, agents, dataclasses.replace(config, seed=seed), run_id=run_id,
                                     on_dialog=lambda kind, r: bars[kind].update(1))
        except Incomplete as exc:  # keep and report what finished
            results, gave_up = exc.results, exc
        per_seed.append({"seed": seed, "rows": summarize(results, config.rounds),
                         "p_value_last_round": welch_last_round(results, config.rounds, *AGENTS)})
        if gave_up is not None:
            break
    for bar in bars.values():
        bar.close()
    return per_seed, gave_up


def write_results(args, results_dir: Path, document: dict, comparisons, curves, tests, seeds: int) -> None:
    """results.json (in the results dir, and --json) and the report."""
    results_dir.mkdir(parents=True, exist_ok=True)
    targets = [results_dir / "results.json"] + ([args.json] if args.json else [])
    for target in targets:
        Path(target).parent.mkdir(parents=True, exist_ok=True)
        Path(target).write_text(json.dumps(document, indent=2))
    report = write_report(report_directory(args, results_dir, "oal-rounds"),
                          f"Chapter 4, Table 4.1: opportunistic active learning ({args.protocol} protocol, "
                          f"{seeds} seeds)", comparisons, curves, test_lines(tests), xlabel="round")
    print(f"results: {', '.join(map(str, targets))}; report: {', '.join(map(str, report))}")


def test_lines(tests: dict[str, float | None]) -> list[str]:
    return [f"{name}: p = {p:.4f}" for name, p in tests.items() if p is not None]


def print_table(settings, config, protocol, per_seed, comparisons, tests, p_value, wall_s, log_file, messages,
                gave_up) -> None:
    console = Console(width=max(100, Console().width))
    table = Table(title=f"Opportunistic active learning, {settings.world} world, {settings.extractor} features, "
                        f"{protocol} protocol, {len(per_seed)} seeds (Table 4.1 analogue)")
    for column in ("agent", "round", "success rate [95 %]", "dialogs", "questions / dialog", "asked again", "thesis"):
        table.add_column(column, justify="left" if column == "agent" else "right")
    cells = {(c.row, c.metric): c for c in comparisons}
    for agent in AGENTS:
        for r in range(1, config.rounds + 1):
            rows = [row for seed in per_seed for row in seed["rows"] if row["agent"] == agent and row["round"] == r]
            success = cells[(f"round {r}", f"{agent} success rate")]
            dialogs = sum(row["dialogs"] for row in rows)
            questions = sum(row["mean_questions"] * row["dialogs"] for row in rows) / dialogs if dialogs else 0.0
            table.add_row(agent, f"{r}{' (test)' if r == config.rounds else ''}",
                          format_cell(success.ours), str(dialogs), f"{questions:.2f}",
                          str(sum(row["relabelling_queries"] for row in rows)),
                          "" if success.thesis is None else f"{success.thesis:.3f}")
    console.print(table)
    console.print(f"success rate: share of dialogs whose guess was the described object, among {config.test_size} "
                  f"candidates (chance {1 / config.test_size:.2f}), mean over seeds with its 95 % t interval; "
                  f"dialogs: per agent and round, all seeds; questions / dialog: label and example queries before "
                  f"the guess; asked again: label queries about a (predicate, object) pair already labelled; "
                  f"thesis: Table 4.1; round {config.rounds} (test): both agents ask as many questions. "
                  f"Classifiers refit {'after every dialog' if config.retrain == 'dialog' else 'between rounds'}.")
    for line in test_lines(tests):
        console.print(line)
    if not math.isnan(p_value):
        console.print(f"Welch t-test over the dialogs of round {config.rounds}, inquisitive vs baseline: "
                      f"p = {p_value:.4f} (the chance of a gap this large between the agents if they were equally "
                      f"good; below 0.05 is the usual bar)")
    console.print(f"wall time {wall_s:.1f} s" + (f"; {messages} messages logged in {log_file}" if log_file else ""))
    if gave_up is not None:
        finished = sum(row["dialogs"] for seed in per_seed for row in seed["rows"])
        console.print(f"INCOMPLETE: gave up ({gave_up}); the table has the {finished} dialogs that finished")
