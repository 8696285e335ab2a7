"""What every chapter's reproduction shares (the options are in protocol_options.py): seeds run side by
side in processes, intervals and the thesis' tests, and the report (thesis | ours, with plots).

An experiment's results JSON carries `protocol` and `comparison`, a list of `Comparison` cells;
bench/reproduce.py joins a thesis-protocol run and a current-protocol run on (table, row, metric).
"""
from __future__ import annotations

import math
import multiprocessing
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import stats


def report_directory(args, run_dir, experiment: str) -> Path:
    return Path(args.report) if args.report else Path(run_dir) / "reports" / f"{experiment}-{args.protocol}"


def _one_thread(job: Callable, item):
    import torch
    torch.set_num_threads(1)  # the jobs already fill the cores
    return job(item)


def run_seeds(job: Callable, items: Sequence, jobs: int = 1, progress: Callable[[], None] = lambda: None) -> list:
    """job(item) for each item (a seed, or a (condition, seed) pair), in order; with jobs > 1 in
    that many spawned processes (job and items must pickle: a module-level function and plain data).
    progress() ticks as each item finishes."""
    if jobs <= 1 or len(items) <= 1:
        results = []
        for item in items:
            results.append(job(item))
            progress()
        return results
    results: list = [None] * len(items)
    with ProcessPoolExecutor(min(jobs, len(items)), mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(_one_thread, job, item): n for n, item in enumerate(items)}
        for future in as_completed(futures):
            results[futures[future]] = future.result()
            progress()
    return results


def mean_ci95(values: Sequence[float]) -> dict:
    """The mean over seeds (or dialogs) with Student's t 95 % interval; one value has no interval."""
    values = [float(v) for v in values]
    mean = float(np.mean(values)) if values else math.nan
    if len(values) < 2:
        return {"mean": mean, "ci95": [mean, mean] if values else [math.nan, math.nan], "n": len(values),
                "values": values}
    if min(values) == max(values):
        return {"mean": values[0], "ci95": [values[0], values[0]], "n": len(values), "values": values}
    low, high = stats.t.interval(0.95, len(values) - 1, loc=mean, scale=stats.sem(values))
    return {"mean": mean, "ci95": [float(low), float(high)], "n": len(values), "values": values}


def _p(result) -> float | None:
    p = float(result.pvalue)
    return None if math.isnan(p) else p


def welch_p(a: Sequence[float], b: Sequence[float]) -> float | None:
    """Welch's two-sided t-test (chapters 5-7); None when it is undefined (fewer than 2 each, both constant)."""
    if len(a) < 2 or len(b) < 2 or (np.var(a) == 0 and np.var(b) == 0):
        return None
    return _p(stats.ttest_ind(a, b, equal_var=False))


def paired_p(a: Sequence[float], b: Sequence[float]) -> float | None:
    """The paired t-test (chapter 3: the same test dialogs for both agents); None when undefined."""
    if len(a) != len(b):
        raise ValueError(f"paired samples differ in length: {len(a)} vs {len(b)}")
    if len(a) < 2 or np.var(np.subtract(a, b)) == 0:
        return None
    return _p(stats.ttest_rel(a, b))


@dataclass(frozen=True)
class Comparison:
    """One cell of the reproduction table: the thesis' figure beside ours (mean_ci95 over seeds)."""
    table: str  # the thesis' table, e.g. "5.1"
    row: str  # its row, e.g. "learned" or "Q/A3C/A3C"
    metric: str  # e.g. "success" or "dialog length"
    thesis: float | None  # None: the thesis gives no figure for this cell
    ours: dict


def format_cell(ours: dict | None, digits: int = 3) -> str:
    if not ours or ours.get("n", 0) == 0:
        return "—"
    low, high = ours["ci95"]
    spread = "" if ours["n"] < 2 else f" [{low:.{digits}f}, {high:.{digits}f}]"
    return f"{ours['mean']:.{digits}f}{spread} (n={ours['n']})"


def format_thesis(value: float | None) -> str:
    return "—" if value is None else f"{value:g}"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(cell).replace("|", "/") for cell in row) + " |" for row in rows]
    return "\n".join(lines)


def comparison_markdown(comparisons: Sequence[Comparison]) -> str:
    """thesis | ours, a row per cell, in the order given."""
    return markdown_table(("table", "row", "metric", "thesis", "ours (mean [95 % CI], seeds)"),
                          [(c.table, c.row, c.metric, format_thesis(c.thesis), format_cell(c.ours))
                           for c in comparisons])


def plot_curve(per_condition: dict[str, list[list[float]]], ylabel: str, title: str, path: Path,
               xlabel: str = "batch") -> Path:
    """One line per condition: the mean over seeds of each batch's value, with its 95 % band."""
    import textwrap

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    figure, axes = plt.subplots(figsize=(6.4, 4))
    for condition, seeds in per_condition.items():
        batches = min(len(s) for s in seeds) if seeds else 0
        if not batches:
            continue
        values = np.array([s[:batches] for s in seeds], dtype=float)
        x = np.arange(1, batches + 1)
        mean = values.mean(axis=0)
        axes.plot(x, mean, marker="o", markersize=3, label=f"{condition} (n={len(seeds)})")
        if len(seeds) > 1:
            half = stats.t.ppf(0.975, len(seeds) - 1) * values.std(axis=0, ddof=1) / math.sqrt(len(seeds))
            axes.fill_between(x, mean - half, mean + half, alpha=0.2)
    axes.set(xlabel=xlabel, ylabel=ylabel)
    axes.set_title(textwrap.fill(title, 60), fontsize=10)  # long titles wrap instead of running off the figure
    axes.xaxis.set_major_locator(MaxNLocator(integer=True))
    axes.legend(fontsize=7)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def write_report(directory, title: str, comparisons: Sequence[Comparison],
                 curves: dict[str, dict[str, list[list[float]]]], tests: Sequence[str] = (),
                 xlabel: str = "batch") -> list[Path]:
    """table.md (thesis beside ours, then the tests' lines) and a PNG per curve
    (curves: metric -> condition -> per seed, the value of each batch). Returns the paths written."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    table = directory / "table.md"
    body = f"# {title}\n\n{comparison_markdown(comparisons)}\n"
    if tests:
        body += "\n" + "\n".join(f"- {line}" for line in tests) + "\n"
    table.write_text(body)
    written = [table]
    for metric, per_condition in curves.items():
        name = "".join(c if c.isalnum() else "_" for c in metric.lower()).strip("_")
        written.append(plot_curve(per_condition, metric, f"{title}: {metric} per {xlabel}", directory / f"{name}.png",
                                  xlabel))
    return written
