"""Where the bus's overhead goes: the chain's turn with and without the stages' work, side by side
in one run (a benchmark, not a test).

bench/turn_latency.py compares one turn through nlu -> grounding -> selection -> policy in one
process (in-memory bus) and over Zenoh. This script splits the difference. A relay is a real
`Service` (its inbox, worker thread, strict decode and encode) that answers its stage's message
with the message the real stage answered for the same turn, recorded once: the bus and the codec
of the chain, without the stages' work. Measured turn by turn in alternation (the same turn
through each path, so the machine's load falls on all alike):

  inmem          the real services in one process, in-memory bus
  zenoh          the real services, one process each, over a deployment's Zenoh router
  zenoh_one_process  the real services over Zenoh, each its own session to a bare router, all in
                 this one process: the transport without the split into processes
  relay_inmem    four relays in one process, in-memory bus
  relay_zenoh    four relays, one process each, over a bare Zenoh router
  relay_zenoh_no_lists   the same, with the fixed per-dialog lists (1,000 candidate ids and the
                 training objects) left out of every message: what resending them costs

and, apart, a bare Zenoh ping-pong (bench/turn_latency.py's). From the p50s:
  transport  = relay_zenoh - relay_inmem: the bus's cost for four hops, beside 4 x one-way ping
  work_split = (zenoh - inmem) - transport: how much slower the stages' own work runs spread
               over four processes on this machine than in one (zenoh - zenoh_one_process shows
               the same from the other side)
  lists      = relay_zenoh - relay_zenoh_no_lists

  python bench/bus_overhead.py [--turns 200] [--candidates 1000] [--json]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.turn_latency import DESCRIPTION, child, measure_turns, percentiles, phase_ping, seed_models  # noqa: E402
from schemas.codec import decode  # noqa: E402
from schemas.messages import DialogState, UserTurn  # noqa: E402
from services.runtime.launch import free_port  # noqa: E402
from services.runtime.service import Service  # noqa: E402
from services.runtime.settings import Settings  # noqa: E402

CHAIN = ("nlu", "grounding", "selection", "policy")


def record_turn(settings: Settings, candidates: int) -> list[bytes]:
    """One turn through the real services in this process: the UserTurn and the four answers."""
    from services.runtime.deployment import in_process_deployment
    heard: list[bytes] = []
    state = DialogState(session="recorded", agent="inquisitive-bench", round=1, training=True,
                        test_objects=list(range(candidates)), train_objects=list(range(candidates, candidates + 8)))
    with in_process_deployment(settings, CHAIN) as running:
        running.bus.subscribe(f"opal/{settings.ns}/dialog/**", lambda key, payload: heard.append(payload))
        running.client.open(state.session)
        running.client.say(state, DESCRIPTION)
        running.client.wait_act(state.session, timeout=60)
    kinds = [type(decode(payload)).__name__ for payload in heard]
    wanted = ["UserTurn", "Understanding", "Grounding", "Candidates", "SystemAct"]
    return [heard[kinds.index(kind)] for kind in wanted]


def without_lists(message):
    """The message with its state's fixed per-dialog lists empty."""
    return dataclasses.replace(message, state=dataclasses.replace(message.state, test_objects=[], train_objects=[]))


class Relay(Service):
    """A stage's bus and codec without its work: each message in is decoded (strictly, as the stage
    would), and the recorded answer, renamed to the message's dialog, is encoded and published."""

    def __init__(self, bus, settings: Settings, incoming: type, answer, topic: str):
        super().__init__(bus, settings, instance=f"relay-{topic}")
        self.incoming, self.answer, self.topic = incoming, answer, topic

    def setup(self) -> None:
        self.on(f"dialog/*/{self.topic}", self.incoming, self._relay)

    def _relay(self, message, key: str) -> None:
        self.emit(dataclasses.replace(self.answer, state=dataclasses.replace(self.answer.state,
                                                                               session=message.state.session)))


TOPICS = ("user", "nlu", "grounding", "candidates")  # what each stage of CHAIN hears


def relay_of(bus, settings: Settings, recorded: list[bytes], strip: bool, stage: str) -> Relay:
    """The started relay of one stage of CHAIN, answering with the recorded next message."""
    index = CHAIN.index(stage)
    incoming, answer = [decode(payload) for payload in recorded[index:index + 2]]
    if strip:
        incoming, answer = without_lists(incoming), without_lists(answer)
    relay = type(f"{stage.title()}Relay", (Relay,), {"name": stage})(bus, settings, type(incoming), answer,
                                                                      TOPICS[index])
    relay.start()
    return relay


def phase_relay(args) -> None:
    """A child process: one stage's relay over Zenoh, until SIGTERM."""
    from services.runtime.zenoh_bus import ZenohBus
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    recorded = msgpack.unpackb((args.run_dir / "recorded.msgpack").read_bytes())
    with ZenohBus(endpoint=args.endpoint) as bus:
        relay = relay_of(bus, Settings(ns=args.ns, run_dir=args.run_dir), recorded, args.strip, args.stage)
        stop.wait()
        relay.stop()


class NoLists:
    """A client whose dialogs carry no fixed per-dialog lists."""

    def __init__(self, client):
        self.client = client

    def __getattr__(self, name):
        return getattr(self.client, name)

    def say(self, state: DialogState, text: str) -> None:
        self.client.say(without_lists(UserTurn(state=state, text=text)).state, text)


def wait_ready(client, timeout: float = 60.0) -> None:
    """Until a turn goes through (every relay process subscribed)."""
    deadline = time.monotonic() + timeout
    for attempt in range(10_000):
        session = f"ready{attempt}"
        client.open(session)
        try:
            client.say(DialogState(session=session, agent="inquisitive-bench", round=1, training=True,
                                   test_objects=[0], train_objects=[1]), DESCRIPTION)
            client.wait_act(session, timeout=1.0)
            return
        except TimeoutError:
            if time.monotonic() > deadline:
                raise
        finally:
            client.close(session)


def phase_paths(args, settings: Settings) -> dict:
    from services.runtime.bus import InMemoryBus
    from services.runtime.client import DialogClient
    from services.runtime.deployment import deployment
    from services.runtime.launch import start_in_process
    from services.runtime.zenoh_bus import ZenohBus
    recorded = record_turn(settings, args.candidates)
    (args.run_dir / "recorded.msgpack").write_bytes(msgpack.packb(recorded))
    inmem_bus, relay_bus = InMemoryBus(), InMemoryBus()
    in_process = start_in_process(inmem_bus, settings, CHAIN) + [relay_of(relay_bus, settings, recorded, False, stage)
                                                                   for stage in CHAIN]
    inmem, relay_inmem = DialogClient(inmem_bus, settings.ns), DialogClient(relay_bus, settings.ns)
    relay_endpoint = f"tcp/127.0.0.1:{free_port()}"
    children = [subprocess.Popen([sys.executable, "-m", "services.runtime.router", "--endpoint", relay_endpoint])]
    for strip, ns in ((False, f"{settings.ns}l"), (True, f"{settings.ns}n")):
        children += [subprocess.Popen([sys.executable, __file__, "--phase", "relay", "--stage", stage, "--ns", ns,
                                       "--endpoint", relay_endpoint, "--run-dir", str(args.run_dir),
                                       *(["--strip"] if strip else [])]) for stage in CHAIN]
    try:
        with deployment(settings, CHAIN, timeout=120, fresh=False, skills="objects") as real, \
                ZenohBus(endpoint=relay_endpoint) as zenoh_relay_bus:
            one_process_ns = dataclasses.replace(settings, ns=f"{settings.ns}o")
            sessions = [ZenohBus(endpoint=relay_endpoint) for _ in CHAIN]  # closed with the process
            in_process += [service for bus, stage in zip(sessions, CHAIN)
                           for service in start_in_process(bus, one_process_ns, (stage,))]
            one_process = DialogClient(zenoh_relay_bus, one_process_ns.ns)
            relay_zenoh = DialogClient(zenoh_relay_bus, f"{settings.ns}l")
            relay_no_lists = NoLists(DialogClient(zenoh_relay_bus, f"{settings.ns}n"))
            for client in (one_process, relay_zenoh, relay_no_lists):
                wait_ready(client)
            samples = measure_turns({"inmem": inmem, "zenoh": real.client, "zenoh_one_process": one_process,
                                     "relay_inmem": relay_inmem,
                                     "relay_zenoh": relay_zenoh, "relay_zenoh_no_lists": relay_no_lists},
                                    settings, args.turns, args.candidates)
            return {name: percentiles(values) for name, values in samples.items()}
    finally:
        for process in children:
            process.terminate()
            process.wait(timeout=10)
        for client in (inmem, relay_inmem):
            client.shutdown()
        for service in in_process:
            service.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--turns", type=int, default=200)
    parser.add_argument("--candidates", type=int, default=1000)
    parser.add_argument("--cache-dir", type=Path, default=Path("runs/cache"))
    parser.add_argument("--json", action="store_true", help="print only the summary JSON")
    for hidden in ("--phase", "--stage", "--ns", "--endpoint"):
        parser.add_argument(hidden, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--run-dir", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--strip", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--extractor", default="handcrafted", help=argparse.SUPPRESS)  # the chain's bank is handcrafted
    args = parser.parse_args()
    if args.phase == "relay":
        return phase_relay(args)
    if args.phase:
        os.environ.setdefault("OPAL_HOME", str(args.run_dir / "home"))
        settings = Settings(ns=f"bench{os.getpid()}", endpoint=f"tcp/127.0.0.1:{free_port()}",
                            run_dir=args.run_dir, cache_dir=args.cache_dir, extractor=args.extractor)
        phases = {"paths": phase_paths, "ping": phase_ping}
        print(json.dumps(phases[args.phase](args, settings)))
        return
    with tempfile.TemporaryDirectory(prefix="opal-bench-") as tmp:
        args.run_dir = Path(tmp)
        seed_models(Settings(run_dir=args.run_dir, cache_dir=args.cache_dir, extractor="handcrafted"))
        results = {**child("paths", args, script=__file__), "ping": child("ping", args, script=__file__)}
    p50 = {name: result["p50_ms"] for name, result in results.items()}
    transport = p50["relay_zenoh"] - p50["relay_inmem"]
    summary = {**{f"{name}_p50_ms": value for name, value in p50.items()},
               "four_one_way_ms": 2 * p50["ping"], "transport_ms": transport,
               "transport_over_four_one_way": transport / (2 * p50["ping"]),
               "overhead_ms": p50["zenoh"] - p50["inmem"],
               "work_split_ms": p50["zenoh"] - p50["inmem"] - transport,
               "process_split_ms": p50["zenoh"] - p50["zenoh_one_process"],
               "lists_ms": p50["relay_zenoh"] - p50["relay_zenoh_no_lists"],
               "candidates": args.candidates, "turns": args.turns}
    if not args.json:
        print(f"one turn, {args.candidates} candidate objects, {args.turns} turns each, p50 ms")
        for name, value in p50.items():
            print(f"  {name:22s} {value:8.3f}")
        print(f"  zenoh - inmem (the bus's whole overhead):       {summary['overhead_ms']:.3f}")
        print(f"  relay_zenoh - relay_inmem (transport, 4 hops):  {transport:.3f}  "
              f"(4 x one-way ping {summary['four_one_way_ms']:.3f})")
        print(f"  the rest: the stages' work, slower over 4 processes: {summary['work_split_ms']:.3f}")
        print(f"  zenoh - zenoh_one_process (the split into processes): {summary['process_split_ms']:.3f}")
        print(f"  resending the fixed per-dialog lists:           {summary['lists_ms']:.3f}")
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
