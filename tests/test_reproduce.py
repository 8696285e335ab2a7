"""The reproduction's shared pieces: intervals, the thesis' tests, seeds in processes, the report."""
import argparse
import json
from dataclasses import asdict

import numpy as np
import pytest
from scipy import stats

from services.simulator.experiments.protocol_options import add_protocol_arguments
from services.simulator.experiments.reproduce import (Comparison, mean_ci95, paired_p,
                                                      run_seeds, welch_p, write_report)


def square_plus_seed(seed: int) -> int:  # module level: it must pickle into a spawned process
    return seed * seed + 1


def test_mean_ci95_is_students_t_interval_over_seeds():
    values = [0.30, 0.42, 0.35, 0.39, 0.33]
    cell = mean_ci95(values)
    half = stats.t.ppf(0.975, 4) * np.std(values, ddof=1) / np.sqrt(5)
    assert cell["mean"] == pytest.approx(np.mean(values))
    assert cell["ci95"] == pytest.approx([np.mean(values) - half, np.mean(values) + half])
    assert cell["n"] == 5 and cell["values"] == values
    assert mean_ci95([0.5])["ci95"] == [0.5, 0.5]
    assert mean_ci95([0.2, 0.2, 0.2])["ci95"] == [0.2, 0.2]


def test_tests_match_scipy_and_are_none_when_undefined():
    a, b = [1, 0, 1, 1, 0, 1], [0, 0, 1, 0, 0, 0]
    assert welch_p(a, b) == pytest.approx(stats.ttest_ind(a, b, equal_var=False).pvalue)
    assert paired_p(a, b) == pytest.approx(stats.ttest_rel(a, b).pvalue)
    assert welch_p([1, 1], [1, 1]) is None and welch_p([1], [0, 1]) is None
    assert paired_p([1, 0], [1, 0]) is None
    with pytest.raises(ValueError, match="differ in length"):
        paired_p([1, 0], [1])


def test_run_seeds_keeps_order_in_processes_and_ticks_progress():
    ticks = []
    assert run_seeds(square_plus_seed, [3, 0, 2], jobs=2, progress=lambda: ticks.append(1)) == [10, 1, 5]
    assert len(ticks) == 3
    assert run_seeds(square_plus_seed, [4], jobs=1) == [17]


def test_protocol_arguments_default_to_the_thesis_and_five_seeds():
    parser = argparse.ArgumentParser()
    add_protocol_arguments(parser)
    args = parser.parse_args([])
    assert (args.protocol, args.seeds, args.jobs, args.report) == ("thesis", 5, 1, None)
    assert parser.parse_args(["--protocol", "current", "--seeds", "2"]).protocol == "current"
    with pytest.raises(SystemExit):
        parser.parse_args(["--protocol", "mine"])


def test_report_has_the_thesis_beside_ours_and_a_plot_per_curve(tmp_path):
    cells = [Comparison("5.1", "learned", "success", 0.44, mean_ci95([0.4, 0.5, 0.45])),
             Comparison("5.1", "static", "success", None, mean_ci95([0.3]))]
    curves = {"success": {"learned": [[0.1, 0.3, 0.4], [0.2, 0.3, 0.5]], "static": [[0.3, 0.3, 0.3]]},
              "dialog length": {"learned": [[16, 12, 10], [16, 13, 11]]}}
    written = write_report(tmp_path / "report", "Chapter 5", cells, curves, ["Welch p learned vs static: 0.01"])
    table = (tmp_path / "report" / "table.md").read_text()
    assert "| 5.1 | learned | success | 0.44 | 0.450 [" in table and "(n=3)" in table
    assert "| 5.1 | static | success | — | 0.300 (n=1) |" in table
    assert "- Welch p learned vs static: 0.01" in table
    pngs = sorted(p.name for p in written if p.suffix == ".png")
    assert pngs == ["dialog_length.png", "success.png"]
    assert all((tmp_path / "report" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for name in pngs)
    assert json.loads(json.dumps(asdict(cells[0])))["ours"]["n"] == 3


def test_bench_reproduce_joins_both_protocols_and_resumes_from_complete_results(tmp_path):
    """Results already in --out are not run again; their cells are joined on (table, row, metric)."""
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    cells = {"thesis": [Comparison("5.1", "learned", "success", 0.44, mean_ci95([0.5, 0.4])),
                        Comparison("5.1", "static", "success", 0.29, mean_ci95([0.3, 0.35]))],
             "current": [Comparison("5.1", "learned", "success", 0.44, mean_ci95([0.2, 0.25]))]}
    for protocol, comparison in cells.items():
        (tmp_path / f"chapter5-{protocol}").mkdir()
        (tmp_path / f"chapter5-{protocol}" / "results.json").write_text(json.dumps(
            {"complete": True, "protocol": protocol, "comparison": [asdict(c) for c in comparison]}))
    done = subprocess.run([sys.executable, str(repo / "bench" / "reproduce.py"), "--chapters", "5",
                           "--out", str(tmp_path), "--json"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    rows = json.loads(done.stdout)["rows"]
    assert [(r["row"], r["thesis"]) for r in rows] == [("learned", 0.44), ("static", 0.29)]
    assert rows[0]["ours"]["thesis"]["mean"] == pytest.approx(0.45)
    assert rows[0]["ours"]["current"]["mean"] == pytest.approx(0.225)
    assert rows[1]["ours"]["current"] is None  # the current protocol has no static cell here
    table = (tmp_path / "reproduce.md").read_text()
    assert "| 5.1 | learned | success | 0.44 | 0.450 [" in table and "| — |" in table
    assert json.loads(done.stdout)["wall_time_s"] == {"chapter5-thesis": None, "chapter5-current": None}
