"""Every chapter's table, thesis | ours (thesis protocol) | ours (current protocol): runs each
chapter's experiment under both protocols (each its own process, its results JSON and report
directory under --out), then joins their `comparison` cells on (table, row, metric).

  python bench/reproduce.py [--chapters 3,4,5,6,7] [--seeds 5] [--jobs 2] [--out runs/reproduce]
                            [--protocols thesis,current] [--quick] [--rerun] [--json]

A run whose results JSON is already in --out (complete) is not run again unless --rerun, so an
interrupted reproduction resumes where it stopped; a chapter run again starts from an empty run
directory (an unfinished run's models and labels are removed). --quick passes each experiment's --quick
(for a look, not for figures). Writes <out>/reproduce.md; --json prints the joined table.
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.simulator.experiments.reproduce import format_cell, format_thesis, markdown_table  # noqa: E402

# Each chapter's experiment, as `opal` arguments; --protocol, --seeds, --jobs, --json and --report are added.
CHAPTERS = {
    "3": ["experiment", "commands"],
    "4": ["demo", "--in-process"],  # each seed on an in-memory bus, --jobs at once
    "5": ["experiment", "oal-policy"],
    "6": ["experiment", "hierarchical"],
    "7": ["experiment", "hierarchical", "--setup", "human-study"],
}


def run_one(chapter: str, protocol: str, args) -> tuple[Path, float | None]:
    """The chapter's experiment under the protocol; its results JSON and the wall time (None: reused)."""
    out = args.out / f"chapter{chapter}-{protocol}"
    results = out / "results.json"
    if results.exists() and not args.rerun and json.loads(results.read_text()).get("complete", True):
        return results, None
    command = [sys.executable, "-m", "services.cli", *CHAPTERS[chapter], "--protocol", protocol,
               "--seeds", str(args.seeds), "--jobs", str(args.jobs), "--json", str(results),
               "--report", str(out / "report"), "--run-dir", str(out / "run"), *(["--quick"] if args.quick else [])]
    print(f"chapter {chapter}, {protocol} protocol: {' '.join(command[2:])}", file=sys.stderr, flush=True)
    started = time.monotonic()
    if (out / "run").exists():  # an unfinished run's models and labels: the rerun starts from nothing
        shutil.rmtree(out / "run")
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "log.txt", "w") as log:
        code = subprocess.run(command, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT).returncode
    wall = time.monotonic() - started
    if code != 0 or not results.exists():
        raise SystemExit(f"chapter {chapter} ({protocol}) failed with exit code {code} after {wall:.0f} s; "
                         f"see {out / 'log.txt'}")
    print(f"chapter {chapter}, {protocol} protocol: done in {wall:.0f} s", file=sys.stderr, flush=True)
    return results, wall


def joined(documents: dict[tuple[str, str], dict], protocols: list[str]) -> list[dict]:
    """One row per (table, row, metric) over the chapters, in table order, with the thesis' figure
    and ours under each protocol (row["ours"][protocol]; None where a protocol has no such cell)."""
    rows: dict[tuple, dict] = {}
    for (chapter, protocol), document in documents.items():
        for cell in document.get("comparison", []):
            key = (cell["table"], cell["row"], cell["metric"])
            row = rows.setdefault(key, {"chapter": chapter, "table": cell["table"], "row": cell["row"],
                                        "metric": cell["metric"], "thesis": cell["thesis"], "ours": {}})
            row["ours"][protocol] = cell["ours"]
            if row["thesis"] is None:
                row["thesis"] = cell["thesis"]
    for row in rows.values():
        for protocol in protocols:
            row["ours"].setdefault(protocol, None)
    return sorted(rows.values(), key=lambda r: (r["chapter"], [int(p) if p.isdigit() else p
                                                               for p in r["table"].split(".")]))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--chapters", default="3,4,5,6,7")
    parser.add_argument("--protocols", default="thesis,current")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "reproduce")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--rerun", action="store_true")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    chapters = [c.strip() for c in args.chapters.split(",") if c.strip()]
    protocols = [p.strip() for p in args.protocols.split(",") if p.strip()]
    unknown = [c for c in chapters if c not in CHAPTERS]
    if unknown:
        parser.error(f"unknown chapter(s) {', '.join(unknown)}; choose from {', '.join(CHAPTERS)}")
    documents, walls = {}, {}
    for chapter in chapters:
        for protocol in protocols:
            path, wall = run_one(chapter, protocol, args)
            documents[(chapter, protocol)] = json.loads(path.read_text())
            walls[f"chapter{chapter}-{protocol}"] = wall
    rows = joined(documents, protocols)
    header = ["table", "row", "metric", "thesis", *[f"ours ({p} protocol)" for p in protocols]]
    table = markdown_table(header, [(r["table"], r["row"], r["metric"], format_thesis(r["thesis"]),
                                     *[format_cell(r["ours"][p]) for p in protocols]) for r in rows])
    reports = "\n".join(f"- chapter {c}, {p}: {args.out / f'chapter{c}-{p}' / 'report'}"
                        for c, p in documents)
    (args.out / "reproduce.md").write_text(f"# Reproduction: thesis | ours\n\n{table}\n\nReports and plots:\n{reports}\n")
    print(f"wrote {args.out / 'reproduce.md'}", file=sys.stderr)
    if args.json:  # stdout holds the JSON alone
        print(json.dumps({"seeds": args.seeds, "quick": args.quick, "rows": rows, "wall_time_s": walls}, indent=2))
    else:
        print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
