"""Chapter 7's experiment in simulation (sections 7.1-7.3, Table 7.1): the static hierarchical
policy against a learned one, in chapter 7's simpler task, without and with answer noise.

A seed's job (`run_seed`) builds the world of that seed, pretrains the attribute-net and runs
chapter 6's phases (services/simulator/experiments/hierarchical.py: `run_condition`) for the
static and the learned condition, each without and with noise. `run_cli` runs the seeds, compares
the final test batches with Table 7.1 (95 % intervals over seeds, Welch's t-test learned vs
static) and writes the results JSON and the report.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from services.skills.hierarchy.hierarchical_learned import Condition
from services.skills.hierarchy.hierarchical_static import StaticHierarchySettings
from services.simulator.experiments.hierarchical import DialogSettings, HierarchicalDialog, HierarchicalExperiment


@dataclass(frozen=True)
class HumanStudyProtocol:
    """What `--setup human-study --protocol P` sets; the flags still override it."""

    batches: tuple[int, int, int]  # initialisation, training, testing
    learned: Condition  # the learned condition compared with the static one (pi_D, pi_C, pi_AL)
    random_candidates: bool  # K random test images with the target among them, not retrieval's top K
    max_turns: int  # the guess is forced at this turn (0-based), so a dialog has at most max_turns + 1
    static_length: int  # the static policy guesses at this turn


PROTOCOLS = {
    # 10 / 10 / 5 batches (l.1313, l.1416); Q for pi_D, A3C for pi_C and pi_AL (l.1294); 100 random
    # candidates with the target among them (l.1309). Table 7.1's static and learned dialogs are 20.0
    # turns long (l.1423-1424), the guess counted (Table 6.1's immediate guess is 1.0 turn long).
    "thesis": HumanStudyProtocol((10, 10, 5), Condition("q", "a3c", "a3c"), True, 19, 19),
    # before issue 16: chapter 6's batches, q everywhere, retrieval's top 100, a 10-question static policy
    "current": HumanStudyProtocol((4, 4, 5), Condition("q", "q", "q"), False, 20, 10),
}

# Table 7.1, simulation (l.1423-1424). The thesis' simulated users answer without noise (l.1435
# proposes noise as future work), so the no-noise rows are the ones compared; the noise rows
# have no thesis figure. Its AMT figures (static 0.06 / 19.16, learned 0.16 / 18.86) are human users.
THESIS_TABLE = {("static", "success"): 0.23, ("static", "dialog length"): 20.0,
                ("learned", "success"): 0.65, ("learned", "dialog length"): 20.0}
REWARDS = (25.0, -25.0, -1.0)  # correct, wrong, per question (l.1311)
POLICIES = ("static", "learned")


@dataclass(frozen=True)
class HumanStudySpec:
    """Everything a seed's job needs; picklable, so seeds can run in other processes."""

    world: str
    n_objects: int
    extractor: str
    cache_dir: str
    config: HierarchicalExperiment  # its seed is the job's
    learned: Condition
    flip_rate: float
    confusion_rate: float
    confusable: str  # "a:b,c:d"
    sensitive: tuple[str, ...] = ()


def experiment_config(protocol: HumanStudyProtocol, batches=None, batch_size: int | None = None,
                      active_images: int = 100, epochs: int = 30) -> HierarchicalExperiment:
    """Chapter 7's task (section 7.3): K = 100, a description of one attribute drawn from the
    target's, rewards +25 / -25 / -1; the protocol's batches, candidates and lengths."""
    correct, wrong, query = REWARDS
    dialog = DialogSettings(active_images=active_images, max_turns=protocol.max_turns, correct=correct, wrong=wrong,
                            query=query, one_attribute=True, random_candidates=protocol.random_candidates)
    init, train, test = batches or protocol.batches
    from services.skills.hierarchy.attribute_net import AttributeNetSettings
    return HierarchicalExperiment(batch_size=batch_size or 100, init_batches=init, train_batches=train,
                                  test_batches=test, dialog=dialog,
                                  static=StaticHierarchySettings(length=protocol.static_length),
                                  classifier=AttributeNetSettings(epochs=epochs))


def batch_summary(batch: list[HierarchicalDialog]) -> dict:
    return {"success": float(np.mean([d.success for d in batch])),
            "dialog length": float(np.mean([d.turns for d in batch])),
            "return": float(np.mean([d.reward for d in batch])),
            "clarifications": float(np.mean([d.clarifications for d in batch])),
            "label queries": float(np.mean([d.label_queries for d in batch])),
            "example queries": float(np.mean([d.example_queries for d in batch])),
            "target among candidates": float(np.mean([d.target_retrieved for d in batch]))}


def run_seed(spec: HumanStudySpec, seed: int) -> dict:
    """One seed: its world, pretraining, then each policy without and with noise. Returns, per
    run "<policy>" / "<policy>, noise", every phase's batch summaries, the final test batch's
    successes and lengths per dialog, and the run's wall time."""
    from services.runtime.settings import Settings
    from services.simulator.experiments.hierarchical import attribute_indices, parse_pairs, run_condition
    from services.simulator.noisy_answers import AnswerNoise
    from services.skills.hierarchy.attribute_updates import pretrain
    from services.worlds.attribute_splits import attribute_matrix, policy_pools
    from services.worlds.context import world_and_features

    world, features = world_and_features(Settings(world=spec.world, n_objects=spec.n_objects, seed=seed,
                                                  extractor=spec.extractor, cache_dir=Path(spec.cache_dir)))
    labels = attribute_matrix(world)
    config = replace(spec.config, seed=seed)
    pools = policy_pools(labels, seed, config.split_fractions,
                         attribute_indices(",".join(spec.sensitive), world.attributes))
    if any(len(images) < 2 for sides in pools.values() for images in sides.values()):
        raise SystemExit("error: a policy split has fewer than 2 images left (too small a world, or too many "
                         "sensitive attributes)")
    pretrained = pretrain(features, labels, pools, config.classifier)
    noisy = AnswerNoise(spec.flip_rate, spec.confusion_rate, parse_pairs(spec.confusable, world.attributes))
    runs = {}
    for noise in (False, True):
        for name, condition in (("static", Condition()), ("learned", spec.learned)):
            started, cpu = time.monotonic(), time.process_time()
            phases = run_condition(world, features, labels, pools, pretrained,
                                   replace(config, noise=noisy if noise else AnswerNoise()), condition)
            final = phases["testing"][-1]
            runs[run_name(name, noise)] = {
                "condition": [condition.decision, condition.clarification, condition.al],
                "phases": {phase: [batch_summary(batch) for batch in batches] for phase, batches in phases.items()},
                "final_successes": [int(d.success) for d in final], "final_lengths": [d.turns for d in final],
                "dialogs": sum(len(batch) for batches in phases.values() for batch in batches),
                "wall_time_s": time.monotonic() - started, "cpu_time_s": time.process_time() - cpu}
    return {"seed": seed, "runs": runs, "attribute_net": {"val_mean_f1": pretrained.validation["mean_f1"],
                                                          "test_mean_f1": pretrained.test["mean_f1"]}}


def run_name(policy: str, noise: bool) -> str:
    return f"{policy}, noise" if noise else policy


RUNS = tuple(run_name(policy, noise) for noise in (False, True) for policy in POLICIES)
METRICS = ("success", "dialog length")


def compare(results: list[dict]) -> tuple[list, dict, list[str]]:
    """Table 7.1's cells (the final test batch; mean and 95 % interval over seeds), Welch's
    t-test learned vs static without and with noise (over the seeds' final batches, and over
    their dialogs pooled, as the thesis tests one batch's dialogs), and the tests' lines."""
    from services.simulator.experiments.reproduce import Comparison, mean_ci95, welch_p
    finals = {run: [seed["runs"][run]["phases"]["testing"][-1] for seed in results] for run in RUNS}
    comparison = [Comparison("7.1", run, metric, None if ", noise" in run else THESIS_TABLE[(run, metric)],
                             mean_ci95([final[metric] for final in finals[run]]))
                  for run in RUNS for metric in METRICS]
    tests, lines = {}, []
    for noise in (False, True):
        static, learned = run_name("static", noise), run_name("learned", noise)
        dialogs = {run: {"success": [s for seed in results for s in seed["runs"][run]["final_successes"]],
                         "dialog length": [t for seed in results for t in seed["runs"][run]["final_lengths"]]}
                   for run in (static, learned)}
        cell = tests[("noise" if noise else "no noise")] = {}
        for metric in METRICS:
            cell[metric] = {"seeds": welch_p([f[metric] for f in finals[learned]], [f[metric] for f in finals[static]]),
                            "dialogs": welch_p(dialogs[learned][metric], dialogs[static][metric])}
            lines.append(f"Welch's t-test, learned vs static, {metric}, {'with' if noise else 'without'} noise: "
                         f"p = {_p_text(cell[metric]['seeds'])} over {len(results)} seeds' final batches, "
                         f"p = {_p_text(cell[metric]['dialogs'])} over their {len(dialogs[learned][metric])} "
                         f"dialogs each")
    return comparison, tests, lines


def _p_text(p: float | None) -> str:
    return "undefined" if p is None else f"{p:.3g}"


def curves(results: list[dict]) -> dict[str, dict[str, list[list[float]]]]:
    """The report's plots: success and dialog length per test batch for each run, and the learned
    policy's per batch of initialisation and training (its learning curve)."""
    plots = {metric: {run: [[b[metric] for b in seed["runs"][run]["phases"]["testing"]] for seed in results]
                      for run in RUNS} for metric in METRICS}
    for metric in ("success", "return"):
        plots[f"learning: {metric} per initialisation and training batch"] = {
            run: [[b[metric] for phase in ("initialisation", "training") for b in seed["runs"][run]["phases"][phase]]
                  for seed in results] for run in RUNS if run.startswith("learned")}
    return plots


def run_cli(args) -> int:
    """`opal experiment hierarchical --setup human-study` in-process: the protocol's Table 7.1 over
    --seeds seeds (--jobs processes), the results JSON and the report."""
    import sys
    from dataclasses import asdict
    from functools import partial

    from rich.console import Console
    from rich.table import Table

    from services.progress import progress_bar
    from services.runtime.settings import Settings
    from services.simulator.experiments.partial import write_results
    from services.simulator.experiments.reproduce import format_cell, report_directory, run_seeds, write_report

    protocol = PROTOCOLS[args.protocol]
    settings = Settings.from_args(args)
    requested = Condition(args.decision or "static", args.clarification or "static", args.al or "static")
    config = experiment_config(protocol, args.batches, args.batch_size or (20 if args.quick else 100),
                               epochs=10 if args.quick else 30)
    spec = HumanStudySpec(settings.world, settings.n_objects, settings.extractor, str(Path(settings.cache_dir).resolve()),
                          config, requested if requested.learned else protocol.learned, args.flip_rate,
                          args.confusion_rate, args.confusable, tuple(filter(None, args.sensitive.split(","))))
    seeds = list(range(args.seed, args.seed + args.seeds))
    print(f"chapter 7, {args.protocol} protocol: {len(seeds)} seed(s), batches {config.init_batches}/"
          f"{config.train_batches}/{config.test_batches} of {config.batch_size}, learned D {spec.learned.decision} / "
          f"C {spec.learned.clarification} / AL {spec.learned.al}, "
          f"{'random candidates with the target' if config.dialog.random_candidates else 'retrieval top K'}",
          file=sys.stderr)
    started = time.monotonic()
    with progress_bar(total=len(seeds), desc="seeds", unit="seed", file=sys.stderr) as bar:
        results = run_seeds(partial(run_seed, spec), seeds, args.jobs, lambda: bar.update(1))
    wall_s = time.monotonic() - started
    comparison, tests, lines = compare(results)

    table = Table(title=f"Table 7.1 analogue, {args.protocol} protocol ({settings.world}, seeds {seeds[0]}-"
                        f"{seeds[-1]}): the final test batch, mean [95 % CI] over seeds")
    for column in ("policy", "metric", "thesis", "ours"):
        table.add_column(column, justify="left" if column in ("policy", "metric") else "right")
    for cell in comparison:
        table.add_row(cell.row, cell.metric, "—" if cell.thesis is None else f"{cell.thesis:g}", format_cell(cell.ours))
    Console(width=130).print(table)
    for line in lines:
        print(line)
    report = report_directory(args, settings.run_dir, "human-study")
    for path in write_report(report, f"Table 7.1 ({args.protocol} protocol)", comparison, curves(results), lines):
        print(f"wrote {path}", file=sys.stderr)
    dialogs = sum(run["dialogs"] for seed in results for run in seed["runs"].values())
    print(f"in-process: {dialogs} dialogs in {wall_s:.0f} s", file=sys.stderr)
    document = {"experiment": "hierarchical", "setup": "human-study", "protocol": args.protocol, "complete": True,
                "world": settings.world, "seeds": seeds, "bus": False, "wall_time_s": wall_s,
                "settings": {"batches": [config.init_batches, config.train_batches, config.test_batches],
                             "batch_size": config.batch_size, "learned": asdict(spec.learned),
                             "random_candidates": config.dialog.random_candidates,
                             "active_images": config.dialog.active_images, "max_turns": config.dialog.max_turns,
                             "static_length": config.static.length, "rewards": list(REWARDS),
                             "noise": {"flip_rate": spec.flip_rate, "confusion_rate": spec.confusion_rate,
                                       "confusable": spec.confusable}},
                "comparison": [asdict(cell) for cell in comparison], "tests": tests, "per_seed": results,
                "sensitive": list(spec.sensitive)}
    return write_results("hierarchical", document, settings.run_dir, False, args.json, None)
