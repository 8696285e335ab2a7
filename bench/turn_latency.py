"""Turn latency of the dialog chain, measured side by side in one run (a benchmark, not a test).

One turn = a UserTurn in, through nlu -> grounding -> selection -> policy, to the SystemAct
back, with 1,000 candidate objects. Measured three ways, turn by turn in alternation (the same
turn through each, so that the shared machine's load falls on all three alike):
  inmem   every service in one process on the in-memory bus,
  zenoh   every service its own OS process over Zenoh on loopback (recorder off; and a second
          deployment with the recorder on),
and, apart, ping: a bare Zenoh ping-pong between two processes (the transport's floor).
overhead_ratio = (zenoh p50 - inmem p50) / (4 x one-way ping), one-way = ping RTT / 2:
how the bus costs compare with four bare hops. Also the recorder's throughput into MCAP, beside
the MCAP writer's alone on the same messages (raw_mcap) and a bare Zenoh subscriber's that only
counts them (bare_subscriber: the floor of taking messages off the bus in Python).

Each phase runs in its own child process (no zenoh session is ever forked), so phases do
not disturb each other; the parent only collects their JSON.

  python bench/turn_latency.py [--turns 300] [--candidates 1000] [--json]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from schemas.messages import DialogState  # noqa: E402
from services.runtime.launch import free_port  # noqa: E402
from services.runtime.settings import Settings  # noqa: E402

AGENT = "inquisitive-bench"
DESCRIPTION = "the big red striped mug that rattles"


def percentiles(samples_ms: list[float]) -> dict:
    return {"p50_ms": float(np.percentile(samples_ms, 50)), "p99_ms": float(np.percentile(samples_ms, 99)),
            "n": len(samples_ms)}


def seed_models(settings: Settings) -> None:
    """A realistic bank: every attribute word of the world learned from 40 oracle labels."""
    from services.skills.objects.classifiers import ClassifierBank, fit_predicate
    from services.worlds.predicates import stem
    from services.models.names import classifiers_model
    from services.models.store import ModelStore
    from services.worlds.context import feature_contexts, world_and_features
    world, features = world_and_features(settings, progress=True)
    contexts = feature_contexts(settings)
    rng = np.random.default_rng(0)
    models = {}
    for attribute in world.attributes:
        objects = rng.choice(world.n_objects, 40, replace=False)
        y = np.array([world.has(int(o), attribute) for o in objects], dtype=int)
        models[stem(attribute)] = fit_predicate(stem(attribute), features[objects], y, contexts)
    ModelStore(settings.run_dir / "models").save(classifiers_model(AGENT), ClassifierBank(models, features.shape[1], contexts))


def measure_turns(clients: dict, settings: Settings, turns: int, candidates: int, warmup: int = 20
                  ) -> dict[str, list[float]]:
    """Each turn's latency through every client in turn: the same turn (its candidates drawn once)
    goes to each, one after the other, so all see the machine's load alike."""
    rng = np.random.default_rng(1)
    samples: dict[str, list[float]] = {name: [] for name in clients}
    for i in range(warmup + turns):
        objects = rng.choice(settings.n_objects, candidates + 8, replace=False).tolist()
        for name, client in clients.items():
            state = DialogState(session=f"bench{i}-{name}", agent=AGENT, round=1, training=True,
                                test_objects=objects[:candidates], train_objects=objects[candidates:])
            client.open(state.session)
            start = time.perf_counter()
            client.say(state, DESCRIPTION)
            client.wait_act(state.session, timeout=30)
            elapsed = (time.perf_counter() - start) * 1000
            client.close(state.session)
            if i >= warmup:
                samples[name].append(elapsed)
    return samples


def phase_chain(args, settings: Settings) -> dict:
    """The three paths side by side, turn by turn: every service in this process on the in-memory
    bus; each its own process over Zenoh, recorder off; and a second deployment with the recorder."""
    import dataclasses

    from services.runtime.bus import InMemoryBus
    from services.runtime.client import DialogClient
    from services.runtime.deployment import deployment
    from services.runtime.launch import start_in_process
    chain = ("nlu", "grounding", "selection", "policy")
    bus = InMemoryBus()
    services = start_in_process(bus, settings, chain)
    inmem = DialogClient(bus, settings.ns)
    recording = dataclasses.replace(settings, ns=f"{settings.ns}r", endpoint=f"tcp/127.0.0.1:{free_port()}",
                                    run_dir=settings.run_dir / "recording")  # a supervisor per run dir
    shutil.copytree(settings.run_dir / "models", recording.run_dir / "models")
    try:
        # not fresh: the agent's classifiers are seeded in the run dir on purpose (seed_models)
        with deployment(settings, chain, timeout=120, fresh=False, skills="objects") as off, \
                deployment(recording, (*chain, "recorder"), timeout=120, fresh=False, skills="objects") as on:
            samples = measure_turns({"inmem": inmem, "zenoh": off.client, "zenoh_recorder": on.client}, settings,
                                    args.turns, args.candidates)
            result = {name: percentiles(values) for name, values in samples.items()}
            result["recorder_msgs_per_s"] = recorder_throughput(on.bus, recording)
            return result
    finally:
        inmem.shutdown()
        for service in services:
            service.stop()


def throughput_payloads(count: int) -> list[bytes]:
    """The messages the recorder's throughput is measured on: Labels, as the trainer publishes them."""
    from schemas.codec import encode
    from schemas.messages import Label
    return [encode(Label(label_id=f"t{i}", agent="throughput", predicate="red", object_id=i % 1000,
                         value=bool(i % 2), session="throughput", turn=i)) for i in range(count)]


def recorder_throughput(bus, settings: Settings, count: int = 20000) -> float:
    """Publish `count` Labels as fast as BLOCK congestion allows; time until the recorder has them all."""
    import msgpack

    from services.runtime.deployment import edge_bus
    from services.runtime.launch import live_services

    (instance,) = live_services(bus, settings.ns)["recorder"]

    def recorded() -> int:
        replies = bus.query(f"opal/{settings.ns}/health/recorder/{instance}", timeout=5)
        return msgpack.unpackb(replies[0][1])["recorded"]
    before = recorded()
    payloads = throughput_payloads(count)
    key = f"opal/{settings.ns}/bench/throughput"
    with edge_bus(settings, identity="bench") as probe:  # the ACL's identity for probe messages (bench/**)
        start = time.perf_counter()
        for payload in payloads:
            probe.publish(key, payload)
        deadline = time.monotonic() + 120
        while (done := recorded()) < before + count:
            if time.monotonic() > deadline:
                raise RuntimeError(f"the recorder has {done - before} of {count} messages after 120 s")
            time.sleep(0.01)
        return count / (time.perf_counter() - start)


def phase_raw_mcap(args, settings: Settings, count: int = 20000) -> dict:
    """The MCAP writer alone on the same messages, with the recorder's chunk size and compression:
    what recording could cost at best."""
    from mcap.writer import CompressionType, Writer

    from services.recorder.mcap_log import CHUNK_SIZE
    payloads = throughput_payloads(count)
    with open(settings.run_dir / "raw.mcap", "wb") as stream:
        start = time.perf_counter()
        writer = Writer(stream, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        writer.start(profile="opal", library="bench")
        channel = writer.register_channel("Label", "msgpack", writer.register_schema("Label", "jsonschema", b"{}"))
        for sequence, payload in enumerate(payloads):
            now = time.time_ns()
            writer.add_message(channel, log_time=now, data=payload, publish_time=now, sequence=sequence)
        writer.finish()
        elapsed = time.perf_counter() - start
    return {"raw_mcap_msgs_per_s": count / elapsed}


def phase_bare_subscriber(args, settings: Settings, count: int = 20000) -> dict:
    """The recorder's messages into a bare Zenoh subscriber in its own process that only counts them,
    timed as the recorder is (from the first put to the last arrival): what taking messages off the
    bus costs in Python, before anything is done with them."""
    from services.runtime.zenoh_bus import ZenohBus
    router = subprocess.Popen([sys.executable, "-m", "services.runtime.router", "--endpoint", settings.endpoint])
    counter = subprocess.Popen([sys.executable, __file__, "--phase", "count", "--endpoint", settings.endpoint,
                                "--ns", settings.ns, "--turns", str(count)], stdout=subprocess.PIPE, text=True)
    try:
        with ZenohBus(endpoint=settings.endpoint) as bus:
            payloads = throughput_payloads(count)
            while not bus.has_subscribers(f"opal/{settings.ns}/bench/throughput"):
                time.sleep(0.05)
            start = time.time()  # the same machine's clock as the counter's
            for payload in payloads:
                bus.publish(f"opal/{settings.ns}/bench/throughput", payload)
            out, _ = counter.communicate(timeout=120)
            return {"bare_subscriber_msgs_per_s": count / (json.loads(out)["last"] - start)}
    finally:
        counter.kill()
        router.terminate()
        router.wait(timeout=10)


def phase_count(args) -> None:
    """A child: counts `--turns` messages; prints when the last one came."""
    import threading

    from services.runtime.zenoh_bus import ZenohBus
    done, heard = threading.Event(), [0]

    def on_message(key: str, payload: bytes) -> None:
        heard[0] += 1
        if heard[0] == args.turns:
            done.set()
    with ZenohBus(endpoint=args.endpoint) as bus:
        bus.subscribe(f"opal/{args.ns}/bench/throughput", on_message)
        if not done.wait(120):
            raise SystemExit(f"{heard[0]} of {args.turns} messages after 120 s")
        print(json.dumps({"last": time.time()}))


def phase_ping(args, settings: Settings) -> dict:
    import queue

    from services.runtime.zenoh_bus import ZenohBus
    router = subprocess.Popen([sys.executable, "-m", "services.runtime.router", "--endpoint", settings.endpoint])
    pong = subprocess.Popen([sys.executable, __file__, "--phase", "pong", "--endpoint", settings.endpoint,
                             "--ns", settings.ns])
    try:
        with ZenohBus(endpoint=settings.endpoint) as bus:
            replies: queue.Queue = queue.Queue()
            bus.subscribe(f"opal/{settings.ns}/pong", lambda key, payload: replies.put(payload))
            payload = b"x" * 512
            deadline = time.time() + 60
            while time.time() < deadline:  # until the pong process is subscribed
                bus.publish(f"opal/{settings.ns}/ping", payload)
                try:
                    replies.get(timeout=0.2)
                    break
                except queue.Empty:
                    continue
            samples = []
            for i in range(100 + args.turns * 3):
                start = time.perf_counter()
                bus.publish(f"opal/{settings.ns}/ping", payload)
                replies.get(timeout=10)
                if i >= 100:
                    samples.append((time.perf_counter() - start) * 1000)
            return percentiles(samples)
    finally:
        for process in (pong, router):
            process.terminate()
            process.wait(timeout=10)


def phase_pong(args) -> None:
    import queue
    import signal

    from services.runtime.zenoh_bus import ZenohBus
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    with ZenohBus(endpoint=args.endpoint) as bus:
        inbox: queue.Queue = queue.Queue()
        bus.subscribe(f"opal/{args.ns}/ping", lambda key, payload: inbox.put(payload))
        while True:
            bus.publish(f"opal/{args.ns}/pong", inbox.get())


def child(phase: str, args, extra: list[str] = (), script: str = __file__) -> dict:
    """A phase of `script` in a child process; its JSON result."""
    command = [sys.executable, script, "--phase", phase, "--turns", str(args.turns), "--candidates",
               str(args.candidates), "--run-dir", str(args.run_dir), "--cache-dir", str(args.cache_dir),
               "--extractor", args.extractor, *extra]
    output = subprocess.run(command, capture_output=True, text=True, timeout=1800)
    if output.returncode != 0:
        raise RuntimeError(f"phase {phase} failed:\n{output.stderr[-3000:]}")
    return json.loads(output.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--turns", type=int, default=300)
    parser.add_argument("--candidates", type=int, default=1000)
    parser.add_argument("--extractor", default="handcrafted", choices=["handcrafted", "efficientnet"])
    parser.add_argument("--cache-dir", type=Path, default=Path("runs/cache"))
    parser.add_argument("--json", action="store_true", help="print only the summary JSON")
    parser.add_argument("--phase", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--run-dir", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--ns", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.phase in ("pong", "count"):
        return phase_pong(args) if args.phase == "pong" else phase_count(args)
    if args.phase:
        os.environ.setdefault("OPAL_HOME", str(args.run_dir / "home"))
        settings = Settings(ns=f"bench{os.getpid()}", endpoint=f"tcp/127.0.0.1:{free_port()}",
                            run_dir=args.run_dir, cache_dir=args.cache_dir, extractor=args.extractor)
        phases = {"chain": phase_chain, "ping": phase_ping, "raw_mcap": phase_raw_mcap,
                  "bare_subscriber": phase_bare_subscriber}
        print(json.dumps(phases[args.phase](args, settings)))
        return

    with tempfile.TemporaryDirectory(prefix="opal-bench-") as tmp:
        args.run_dir = Path(tmp)
        seed_models(Settings(run_dir=args.run_dir, cache_dir=args.cache_dir, extractor=args.extractor))
        results = {**child("chain", args), "ping": child("ping", args), "raw_mcap": child("raw_mcap", args),
                   "bare_subscriber": child("bare_subscriber", args)}
    one_way = results["ping"]["p50_ms"] / 2
    summary = {"inmem_p50_ms": results["inmem"]["p50_ms"], "inmem_p99_ms": results["inmem"]["p99_ms"],
               "zenoh_p50_ms": results["zenoh"]["p50_ms"], "zenoh_p99_ms": results["zenoh"]["p99_ms"],
               "zenoh_recorder_p50_ms": results["zenoh_recorder"]["p50_ms"],
               "zenoh_recorder_p99_ms": results["zenoh_recorder"]["p99_ms"],
               "ping_rtt_p50_ms": results["ping"]["p50_ms"], "ping_rtt_p99_ms": results["ping"]["p99_ms"],
               "overhead_ratio": (results["zenoh"]["p50_ms"] - results["inmem"]["p50_ms"]) / (4 * one_way),
               "recorder_on_off_ratio": results["zenoh_recorder"]["p50_ms"] / results["zenoh"]["p50_ms"],
               "recorder_msgs_per_s": results["recorder_msgs_per_s"],
               "raw_mcap_msgs_per_s": results["raw_mcap"]["raw_mcap_msgs_per_s"],
               "recorder_over_raw_mcap": results["recorder_msgs_per_s"]
               / results["raw_mcap"]["raw_mcap_msgs_per_s"],
               "bare_subscriber_msgs_per_s": results["bare_subscriber"]["bare_subscriber_msgs_per_s"],
               "candidates": args.candidates, "turns": args.turns}
    if args.json:
        print(json.dumps(summary))
        return
    print(f"one turn, {args.candidates} candidate objects, {args.turns} turns each (p50 / p99 ms)")
    for name, key in (("in-memory bus", "inmem"), ("zenoh, recorder off", "zenoh"),
                      ("zenoh, recorder on", "zenoh_recorder"), ("bare zenoh ping RTT", "ping")):
        print(f"  {name:22s} {results[key]['p50_ms']:8.3f} / {results[key]['p99_ms']:8.3f}")
    print(f"  overhead ratio (zenoh - inmem) / (4 x one-way ping): {summary['overhead_ratio']:.2f}")
    print(f"  recorder on / off, p50: {summary['recorder_on_off_ratio']:.2f}")
    print(f"  recorder throughput: {summary['recorder_msgs_per_s']:.0f} messages/s into MCAP; the MCAP writer "
          f"alone on the same messages {summary['raw_mcap_msgs_per_s']:.0f}/s "
          f"(recorder / raw = {summary['recorder_over_raw_mcap']:.2f}); a bare Zenoh subscriber that only counts "
          f"them takes {summary['bare_subscriber_msgs_per_s']:.0f}/s")
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
