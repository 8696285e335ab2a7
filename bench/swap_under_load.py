"""Live swap under load (a benchmark, not a test): concurrent simulated dialogs run while
grounding and then policy are swapped with `opal swap`'s make-before-break handoff.

Counts, over every turn of every dialog:
  failed_turns      turns whose system act did not come back within the turn timeout,
  duplicated_turns  (session, turn, stage) seen more than once on the bus (handled twice).
Target: 0 and 0. Also prints which instance handled how many turns (from the envelope's
publisher, which the MCAP log keeps too).

  python bench/swap_under_load.py [--dialogs 50] [--json]
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from schemas.codec import decode_envelope  # noqa: E402
from services.runtime.client import DialogTimeout  # noqa: E402
from services.runtime.deployment import deployment  # noqa: E402
from services.runtime.launch import free_port  # noqa: E402
from services.runtime.settings import Settings  # noqa: E402
from services.runtime.swap import swap  # noqa: E402
from services.simulator.experiments.oal_rounds import RoundsConfig, plan_dialogs  # noqa: E402
from services.simulator.users import SimulatedUser  # noqa: E402


class TurnCounter:
    """Every grounding and system message seen on the bus, by (session, turn, stage) and publisher."""

    def __init__(self, bus, ns: str):
        self.lock = threading.Lock()
        self.seen: collections.Counter = collections.Counter()
        self.publishers: collections.Counter = collections.Counter()
        for stage in ("grounding", "system"):
            bus.subscribe(f"opal/{ns}/dialog/*/{stage}", self._on)

    def _on(self, key: str, payload: bytes) -> None:
        envelope = decode_envelope(payload)
        state = envelope.message.state
        with self.lock:
            self.seen[(state.session, state.turn, key.rsplit("/", 1)[1])] += 1
            self.publishers[envelope.source] += 1


def user_loop(client, user, plans, name: str, stop: threading.Event, stats: dict, lock: threading.Lock,
              turn_timeout: float) -> None:
    import dataclasses

    from schemas.messages import DialogState
    index = 0
    while not stop.is_set():
        plan = plans[index % len(plans)]
        session = f"{name}-{index}"
        index += 1
        state = DialogState(session=session, agent="inquisitive-swap", round=1, training=True,
                            test_objects=plan.test_objects, train_objects=plan.train_objects, seed=plan.seed)
        text = plan.description
        client.open(session)
        try:
            for _ in range(30):
                client.say(state, text)
                try:
                    act = client.wait_act(session, turn_timeout)
                except DialogTimeout:
                    with lock:
                        stats["failed_turns"] += 1
                    break
                with lock:
                    stats["turns"] += 1
                if act.act == "guess":
                    break
                text = (user.answer_label(act.query.predicate, act.query.object_id) if act.act == "label_query"
                        else user.answer_example(act.query.predicate, act.state.train_objects, plan_rng(index))
                        if act.act == "example_query" else plan.description)
                state = dataclasses.replace(act.state, turn=act.state.turn + 1)
            with lock:
                stats["dialogs"] += 1
        finally:
            client.close(session)


def plan_rng(index: int):
    import numpy as np
    return np.random.default_rng(index)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dialogs", type=int, default=50, help="concurrent dialogs (simulated users)")
    parser.add_argument("--services", default="grounding,policy", help="services to swap, in order")
    parser.add_argument("--turn-timeout", type=float, default=10.0)
    parser.add_argument("--cache-dir", type=Path, default=Path("runs/cache"))
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="opal-swap-") as tmp:
        os.environ["OPAL_HOME"] = str(Path(tmp) / "home")
        settings = Settings(ns=f"swap{os.getpid()}", endpoint=f"tcp/127.0.0.1:{free_port()}",
                            run_dir=Path(tmp) / "run", cache_dir=args.cache_dir, extractor="handcrafted")
        from services.worlds.context import world_and_features
        world, _ = world_and_features(settings, progress=not args.json)
        with deployment(settings, timeout=120) as running:  # stopping it also stops the swapped-out instances
            bus, client = running.bus, running.client
            counter = TurnCounter(bus, settings.ns)
            user = SimulatedUser(world)
            plans = plan_dialogs(world, RoundsConfig(rounds=1, dialogs_per_round=200))
            stats = {"dialogs": 0, "turns": 0, "failed_turns": 0}
            lock, stop = threading.Lock(), threading.Event()
            users = [threading.Thread(target=user_loop, args=(client, user, plans[i::args.dialogs], f"u{i}", stop,
                                                              stats, lock, args.turn_timeout))
                     for i in range(args.dialogs)]
            for thread in users:
                thread.start()
            time.sleep(1.0)  # under load before the first swap
            swaps = []
            for service in args.services.split(","):
                swaps.append(swap(bus, settings.ns, service))
                time.sleep(1.0)
            stop.set()
            for thread in users:
                thread.join(timeout=60)
            time.sleep(0.5)
            duplicated = sum(1 for count in counter.seen.values() if count > 1)
            summary = {"dialogs": stats["dialogs"], "turns": stats["turns"], "failed_turns": stats["failed_turns"],
                       "duplicated_turns": duplicated, "swaps": len(swaps),
                       "handled_by": dict(sorted(counter.publishers.items()))}
    if args.json:
        print(json.dumps(summary))
        return
    print(f"{args.dialogs} concurrent dialogs while swapping {args.services}:")
    print(f"  dialogs {summary['dialogs']}, turns {summary['turns']}, failed turns {summary['failed_turns']}, "
          f"duplicated turns {summary['duplicated_turns']}, swaps {summary['swaps']}")
    for source, count in summary["handled_by"].items():
        print(f"  {source:28s} {count} messages")
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
