"""Record, or check, the result rows of every experiment and the demo for fixed seeds.

A refactor that should not change behaviour (issue 17) is checked by recording the rows before
it and comparing after:

    python bench/golden_rows.py --write          # record tests/data/golden_rows.json
    python bench/golden_rows.py                  # rerun and compare; exit 1 on any difference
    python bench/golden_rows.py --only demo-bus  # one case

Rows are a machine's: another CPU's floating point (the same code, a new machine) differs in the
eighth decimal, and chapter 5's decisions follow it. Record before the change on the machine that
checks after it.

Each case runs one opal command with --json (small presets, seed 0, the handcrafted extractor so
no model download is needed) and keeps its results minus what varies from run to run (wall
times, report paths).
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "data" / "golden_rows.json"
COMMON = ["--seed", "0", "--extractor", "handcrafted"]
ONE_SEED = ["--seeds", "1"]
CASES = {
    "oal-policy": ["experiment", "oal-policy", "--quick", *ONE_SEED],
    "oal-policy-current": ["experiment", "oal-policy", "--quick", "--protocol", "current", *ONE_SEED],
    "oal-policy-bus": ["experiment", "oal-policy", "--quick", "--bus", "--protocol", "current", *ONE_SEED],
    "hierarchical": ["experiment", "hierarchical", "--quick", *ONE_SEED],
    "hierarchical-bus": ["experiment", "hierarchical", "--quick", "--bus", "--protocol", "current", *ONE_SEED],
    "hierarchical-chapter7": ["experiment", "hierarchical", "--quick", "--setup", "human-study", *ONE_SEED],
    "embedding-clarify": ["experiment", "embedding-clarify", "--quick"],
    "commands": ["experiment", "commands", "--quick", *ONE_SEED],
    "commands-bus": ["experiment", "commands", "--quick", "--bus", "--protocol", "current", *ONE_SEED],
    "demo-in-process": ["demo", "--quick", "--in-process", *ONE_SEED],
    "demo-bus": ["demo", "--quick", *ONE_SEED],
}
ONE_PROCESS = {"embedding-clarify"}  # takes no deployment, run dir or namespace
# what differs between two runs of the same seed: times, paths, and the order in which conditions
# running side by side on the bus report their batches
VOLATILE = {"wall_time_s", "cpu_time_s", "wall_s", "cpu_s", "elapsed_s", "dialogs_per_s", "report", "run_dir", "log",
            "ns"}  # the namespace is this script's choice (its pid), not the experiment's
UNORDERED = {"progress"}


def stable(value):
    if isinstance(value, dict):
        return {k: sorted(stable(v), key=lambda item: json.dumps(item, sort_keys=True)) if k in UNORDERED
                else stable(v) for k, v in value.items() if k not in VOLATILE}
    if isinstance(value, list):
        return [stable(v) for v in value]
    if isinstance(value, float):
        return round(value, 9)
    return value


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def run_case(name: str, argv: list[str], workdir: Path) -> dict:
    out = workdir / f"{name}.json"
    # `-m` from ROOT: this checkout's code, whichever checkout the venv was installed from
    # every case but the one-process ones runs in a deployment (or run dir) of its own
    deployment = [] if name in ONE_PROCESS else ["--run-dir", str(workdir / name), "--ns", f"golden{os.getpid()}-{name}",
                                                 "--endpoint", f"tcp/127.0.0.1:{free_port()}"]
    command = [sys.executable, "-m", "services.cli", *argv, *COMMON, "--json", str(out), *deployment]
    # its own namespace and OPAL_HOME: two checks at once (two checkouts) never meet
    env = {**os.environ, "OPAL_HOME": str(workdir / "home")}
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, env=env)
    if done.returncode != 0:
        raise SystemExit(f"{name}: `{' '.join(command)}` failed ({done.returncode}):\n{done.stderr[-3000:]}")
    return stable(json.loads(out.read_text()))


def differences(expected, actual, path="$"):
    if type(expected) is not type(actual):
        return [f"{path}: {expected!r:.80} -> {actual!r:.80}"]
    if isinstance(expected, dict):
        found = []
        for key in sorted(expected.keys() | actual.keys()):
            if key not in actual or key not in expected:
                found.append(f"{path}.{key}: {'missing' if key not in actual else 'new'}")
            else:
                found += differences(expected[key], actual[key], f"{path}.{key}")
        return found
    if isinstance(expected, list):
        if len(expected) != len(actual):
            return [f"{path}: {len(expected)} items -> {len(actual)}"]
        return [d for i, (e, a) in enumerate(zip(expected, actual)) for d in differences(e, a, f"{path}[{i}]")]
    return [] if expected == actual else [f"{path}: {expected!r:.80} -> {actual!r:.80}"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--write", action="store_true", help=f"record the rows into {GOLDEN.relative_to(ROOT)}")
    parser.add_argument("--only", action="append", choices=sorted(CASES), help="run only this case (repeatable)")
    args = parser.parse_args()
    names = args.only or list(CASES)
    golden = json.loads(GOLDEN.read_text()) if GOLDEN.exists() else {}
    failed = False
    with tempfile.TemporaryDirectory(prefix="opal-golden-") as tmp:
        for name in tqdm(names, desc="cases", unit="case"):
            rows = run_case(name, CASES[name], Path(tmp))
            if args.write:
                golden[name] = rows
                continue
            if name not in golden:
                tqdm.write(f"{name}: no recorded rows (run with --write first)")
                failed = True
                continue
            found = differences(stable(golden[name]), rows)  # a key made volatile since the recording too
            tqdm.write(f"{name}: {'identical' if not found else f'{len(found)} differences'}")
            for line in found[:20]:
                tqdm.write(f"  {line}")
            failed |= bool(found)
    if args.write:
        GOLDEN.write_text(json.dumps(golden, indent=1, sort_keys=True) + "\n")
        print(f"recorded {len(names)} cases into {GOLDEN.relative_to(ROOT)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
