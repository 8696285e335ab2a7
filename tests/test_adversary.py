"""bench/adversary.py end to end on its cheapest scenario: a ModelVersion whose name climbs out of
the model store (../), announced to a real grounding process over Zenoh."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_traversal_scenario_writes_nothing_outside_the_run_dir_and_reports_it(tmp_path):
    done = subprocess.run([sys.executable, str(REPO / "bench" / "adversary.py"), "--quick", "--json",
                           "--only", "traversal", "--n-objects", "200", "--cache-dir", str(tmp_path / "cache")],
                          cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    summary = json.loads(done.stdout)  # --json: one JSON object, nothing else on stdout
    figures = summary["scenarios"]["traversal"]
    assert "error" not in figures, figures
    assert figures["name"].startswith("../")
    for who in ("outsider", "trainer"):  # each refused at the bus (no session, or delivered to no one) or by grounding
        row = figures[who]
        assert "refused" in row or (row["n_files_outside_run_dir"] == 0
                                    and (row["bus_errors"] > 0 or row["delivered"] == 0)), row
    assert figures["ok"] is True
    assert "processes_left_by_scenario" not in figures  # the scenario stopped its own deployment
