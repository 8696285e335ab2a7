"""Controlled experiment: `opal replay play --max-speed` into counting subscriber processes, N runs.

A router on a free loopback port (no authentication), `--counters` subscriber processes of
`opal/<ns>/**` that each do `--work` per message (nothing, a full decode, or a sleep), and
`--runs` replays of LOG. Each run's counts are taken once nothing more arrived for 1 s (or
`--settle` s after the replay exits), and each counter says which planned messages it missed, by
kind. One JSON line per run, then a summary line.

  python bench/replay_loss.py LOG [--runs 20] [--counters 2] [--work none|decode|sleepMS] [--settle S]
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

COUNTER = r"""
import hashlib, sys, threading, time
from schemas.codec import DecodeError, decode
from services.runtime.zenoh_bus import ZenohBus
endpoint, work = sys.argv[1], sys.argv[2]
lock, got = threading.Lock(), []

def on(key, payload):
    if work == "decode":
        try:
            decode(payload)
        except DecodeError:
            pass
    elif work.startswith("sleep"):
        time.sleep(float(work[5:]) / 1000)
    with lock:
        got.append(hashlib.blake2b(key.encode() + b"|" + payload, digest_size=8).hexdigest())

with ZenohBus(None, "client", endpoint, connect_timeout=10) as bus:
    undeclare = None
    print("ready", flush=True)
    for line in sys.stdin:
        command, *rest = line.split()
        if command == "sub":
            with lock:
                got.clear()
            undeclare = bus.subscribe(rest[0], on)
        elif command == "unsub":
            undeclare()
        elif command == "quiet":  # once nothing arrived for 1 s
            seen = -1
            while True:
                with lock:
                    n = len(got)
                if n == seen:
                    break
                seen = n
                time.sleep(1.0)
        with lock:
            print(" ".join(got) or "-", flush=True)
"""


def digest(key: str, payload: bytes) -> str:
    return hashlib.blake2b(key.encode() + b"|" + payload, digest_size=8).hexdigest()


def kind_of(key: str) -> str:
    parts = key.split("/")
    return parts[-1] if parts[2] == "dialog" else parts[2]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("log", help="an MCAP log (or a directory of them)")
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--counters", type=int, default=1, help="subscriber processes (default 1)")
    parser.add_argument("--work", default="none", help="per message in each counter: none, decode, sleepMS")
    parser.add_argument("--settle", type=float, default=None,
                        help="count S s after the replay exits (default: once nothing arrives for 1 s)")
    args = parser.parse_args()
    from replay.play import merged_records, schedule
    from services.runtime.launch import free_port
    ns = f"loss{os.getpid()}"
    plan = [(key, payload) for _, key, payload in schedule(merged_records([args.log]), ns, float("inf"))]
    position = {digest(key, payload): i for i, (key, payload) in enumerate(plan)}
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, OPAL_CREDENTIALS="none")
    router = subprocess.Popen([sys.executable, "-m", "services.runtime.router", "--endpoint", endpoint], cwd=REPO,
                              stdout=subprocess.PIPE, text=True, env=env)
    counters = []
    losses = []
    try:
        assert router.stdout.readline().strip() == "router listening"
        for _ in range(args.counters):
            counter = subprocess.Popen([sys.executable, "-c", COUNTER, endpoint, args.work], cwd=REPO, env=env,
                                       stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            assert counter.stdout.readline().strip() == "ready"
            counters.append(counter)

        def ask(counter, line: str) -> set[str]:
            counter.stdin.write(line + "\n")
            counter.stdin.flush()
            return set(counter.stdout.readline().split()) - {"-"}
        for run in range(args.runs):
            for counter in counters:
                ask(counter, f"sub opal/{ns}/**")
            time.sleep(0.5)
            started = time.monotonic()
            played = subprocess.run([sys.executable, "-m", "services.cli", "replay", "play", args.log, "--max-speed",
                                     "--ns", ns, "--endpoint", endpoint], cwd=REPO, env=env, capture_output=True,
                                    text=True, timeout=600)
            play_s = time.monotonic() - started
            if args.settle is not None:
                time.sleep(args.settle)
            per_counter = []
            for counter in counters:
                got = ask(counter, "now" if args.settle is not None else "quiet")
                missing = sorted(i for d, i in position.items() if d not in got)
                losses.append(len(missing))
                per_counter.append({"received": len(got), "missing": len(missing),
                                    "missing_kinds": dict(Counter(kind_of(plan[i][0]) for i in missing)),
                                    "missing_positions": [missing[0], missing[-1]] if missing else None})
                ask(counter, "unsub")
            reported = [line for line in played.stdout.splitlines() if line.startswith(("not delivered", "not confirmed"))]
            print(json.dumps({"run": run, "rc": played.returncode, "play_s": round(play_s, 2), "counters": per_counter,
                              "reported": reported}), flush=True)
    finally:
        for counter in counters:
            counter.stdin.close()
            counter.terminate()
        router.terminate()
        router.wait(timeout=10)
    print(json.dumps({"planned": len(plan), "runs": args.runs, "counters": args.counters, "work": args.work,
                      "settle": args.settle, "counts_short": sum(1 for n in losses if n), "counts": len(losses),
                      "lost_total": sum(losses)}))


if __name__ == "__main__":
    main()
