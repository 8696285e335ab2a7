"""Hostile input from outside (issue 15), each probe a repeatable scenario with its figures.

Every scenario runs in a child process of this bench with its own OPAL_HOME, run dir,
namespace and free loopback port; the deployment is started as `opal up` starts it (the
supervisor, one OS process per service), and the probes act only from outside: raw bus
messages (schemas.codec.encode), `opal` commands as subprocesses, HTTP requests to `opal web`,
files and /proc measured directly. Afterwards the child stops its deployment; the bench then
kills whatever process still names the scenario's namespace and unmounts its tmpfs, so one
scenario's failure (its exception becomes its `error`) cannot disturb the next.

Each scenario reports its figures and `ok`: true when the probe meets the issue's "Done when"
(nothing lost, nothing written outside the run dir, no stall longer than the announcement
timeout, a clear error where input was refused).

Probes join the bus through `connect` only: as an outsider (no identity, no credentials) and,
for the model probes, also as an insider holding the trainer's identity (the worst case).

  python bench/adversary.py [--json] [--quick] [--only NAME[,NAME]] [--stall-s 60]
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
import traceback
import zipfile
from collections import Counter
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from schemas.codec import DecodeError, decode, encode  # noqa: E402
from schemas.messages import (BusError, Grounding, Handoff, Label, ModelVersion, Outcome,  # noqa: E402
                              artifact_key)
from services.runtime.deployment import deployment  # noqa: E402
from services.runtime.launch import free_port, running_supervisor, stop_supervisor  # noqa: E402
from services.runtime.settings import Settings  # noqa: E402
from services.runtime.registry import SERVICES  # noqa: E402
from services.runtime.supervisor import pid_alive  # noqa: E402

MARK = "opaladv"  # in every namespace of this bench: what the final sweep looks for
TMP_PREFIX = "opal-adversary-"
ANNOUNCEMENT_TIMEOUT_S = 10.0  # the artifact fetch timeout of the code under test (the stall a probe may cause)


def progress(message: str) -> None:
    print(f"[adversary {time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


# -- joining the bus -------------------------------------------------------------------

OUTSIDER_LOCK = threading.Lock()  # the credentials lookup reads the environment: one join at a time


def connect(dep: "Deployment", identity: str | None = None, endpoint: str | None = None):
    """The one way this bench joins a deployment's bus. identity=None: an outsider holding no
    credentials (the probes); "simulator": the bench's own observer and simulated users, as the
    `opal` commands join; "trainer" (etc.): an insider holding that identity's credentials (the
    worst case of the model probes), its password found as every opal command finds it (the registry
    of the deployment on the endpoint names its run dir's credentials.json). Raises when the bus
    refuses the session."""
    from services.runtime.credentials import ENV
    from services.runtime.zenoh_bus import ZenohBus
    with OUTSIDER_LOCK:
        saved = os.environ.get(ENV)
        if identity is None:
            os.environ[ENV] = "none"  # present no credentials, as any other local process would
        try:
            return ZenohBus(dep.settings.config, "client", endpoint or dep.settings.endpoint, connect_timeout=10.0,
                            identity=identity or "simulator")
        finally:
            if saved is None:
                os.environ.pop(ENV, None)
            else:
                os.environ[ENV] = saved


def try_connect(dep: "Deployment", identity: str | None = None):
    """(bus, None) or (None, why it was refused)."""
    try:
        return connect(dep, identity), None
    except Exception as exc:  # refused: the probe cannot even join
        return None, f"{type(exc).__name__}: {exc}"


# -- processes and files, seen from outside ---------------------------------------------

def cmdline(pid: int) -> list[str]:
    try:
        return [a.decode(errors="replace") for a in open(f"/proc/{pid}/cmdline", "rb").read().split(b"\0") if a]
    except OSError:
        return []


def processes_naming(token: str) -> list[int]:
    """Live processes (not zombies) whose command line contains token (a namespace of ours)."""
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit() and int(entry) != os.getpid():
            args = cmdline(int(entry))
            if any(token in a for a in args) and pid_alive(int(entry)):
                found.append(int(entry))
    return found


def rss_mb(pid: int, field: str = "VmRSS") -> float | None:
    try:
        for line in open(f"/proc/{pid}/status"):
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def cpu_s(pid: int) -> float:
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def files_under(root: Path) -> set[str]:
    return {str(p) for p in root.rglob("*")} if root.exists() else set()


def opal_env(env: dict | None = None) -> dict:
    return {**os.environ, "PYTHONPATH": str(REPO), **(env or {})}


def opal(*args: str, env: dict | None = None, timeout: float = 120.0, cwd: Path = REPO
         ) -> subprocess.CompletedProcess:
    """An `opal` command as a user runs it (this interpreter, this checkout)."""
    return subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=cwd, capture_output=True,
                          timeout=timeout, env=opal_env(env))


def has_traceback(text: str | bytes) -> bool:
    if isinstance(text, bytes):
        text = text.decode(errors="replace")
    return "Traceback (most recent call last)" in text


# -- a deployment of one scenario ------------------------------------------------------

class Deployment:
    """One namespace started as `opal up` starts it (runtime.deployment's harness), with its run dir
    under the scenario's folder; or one a command under test started, adopted to be stopped all the
    same (`supervisor` set from its registry). `stop` never raises and may be called again: one
    scenario's failure must not disturb the next."""

    def __init__(self, root: Path, ns: str, args, run_dir: Path | None = None, **settings):
        self.root, self.ns, self.args = root, ns, args
        self.settings = Settings(ns=ns, endpoint=f"tcp/127.0.0.1:{free_port()}",
                                 run_dir=run_dir or root / f"run-{ns}", cache_dir=args.cache_dir,
                                 extractor="handcrafted", n_objects=args.n_objects, **settings)
        self.run_dir = self.settings.run_dir
        self.supervisor: int | None = None
        self.buses: list = []
        self.running = contextlib.ExitStack()

    def start(self, services: tuple[str, ...] = SERVICES) -> "Deployment":
        from services.worlds.context import world_and_features
        self.world, _ = world_and_features(self.settings)
        progress(f"  up ns {self.ns} at {self.settings.endpoint}, run dir {self.run_dir}")
        with OUTSIDER_LOCK:  # its bus joins as the simulator, with the credentials no probe has hidden
            running = self.running.enter_context(deployment(self.settings, services, timeout=240))
        self.supervisor, self.bus, self.client = running.supervisor, running.bus, running.client
        return self

    def join(self, identity: str | None = "simulator"):
        bus = connect(self, identity)
        self.buses.append(bus)
        return bus

    def registry(self) -> dict:
        return running_supervisor(self.ns) or {}

    def pid_of(self, service: str) -> int | None:
        return self.registry().get("children", {}).get(service, {}).get("pid")

    def restarts(self) -> dict[str, int]:
        return {s: c.get("restarts", 0) for s, c in self.registry().get("children", {}).items()}

    def live(self) -> list[str]:
        from services.runtime.launch import live_services
        return sorted(live_services(self.bus, self.ns))

    def status_services(self) -> list[str]:
        """What `opal status --json` lists for this namespace."""
        done = opal("status", "--ns", self.ns, "--endpoint", self.settings.endpoint, "--json", timeout=60)
        try:
            return sorted({row["service"] for row in json.loads(done.stdout)["services"]})
        except (ValueError, KeyError):
            return []

    def dialogs(self):
        """(client, user, plans) for simulated dialogs."""
        from services.simulator.experiments.oal_rounds import RoundsConfig, plan_dialogs
        from services.simulator.users import SimulatedUser
        if not hasattr(self, "_dialogs"):
            self._dialogs = (self.client, SimulatedUser(self.world),
                             plan_dialogs(self.world, RoundsConfig(rounds=1, dialogs_per_round=200)))
        return self._dialogs

    def load(self, tag: str, threads: int = 2, turn_timeout: float = 2.0, retries: int = 3):
        from reliability import DialogLoad
        client, user, plans = self.dialogs()
        return DialogLoad(client, user, plans, tag, threads, turn_timeout, retries).start()

    def dialogs_in(self, seconds: float, tag: str, threads: int = 2, turn_timeout: float = 2.0,
                   retries: int = 3, during=None) -> dict:
        """Dialogs completed and failed by `threads` simulated users in `seconds` (during() runs meanwhile)."""
        load = self.load(tag, threads, turn_timeout, retries)
        t0 = time.monotonic()
        if during is not None:
            during()
        time.sleep(max(0.0, seconds - (time.monotonic() - t0)))
        completed = load.completed
        load.finish(timeout=turn_timeout * retries + 5)
        return {"completed": completed, "failed": load.failed, "seconds": round(time.monotonic() - t0, 1),
                "outcomes": list(load.outcomes)}

    def stop(self) -> None:
        for bus in reversed(self.buses):
            with contextlib.suppress(Exception):
                bus.close()
        with contextlib.suppress(Exception):
            self.running.close()  # the harness: its client, its bus, its processes
        if self.supervisor is not None:  # an adopted deployment (or what the harness left of its own)
            with contextlib.suppress(Exception):
                stop_supervisor(self.ns)


class Collector:
    """Every message on a key expression, decoded, with arrival times."""

    def __init__(self, bus, key: str):
        self.lock = threading.Lock()
        self.items: list[tuple[float, str, object]] = []
        self.undeclare = bus.subscribe(key, self._on)

    def _on(self, key: str, payload: bytes) -> None:
        try:
            message = decode(payload)
        except DecodeError:
            message = None
        with self.lock:
            self.items.append((time.monotonic(), key, message))

    def of(self, kind, since: float = 0.0) -> list:
        with self.lock:
            return [m for t, _, m in self.items if t >= since and isinstance(m, kind)]

    def count(self, since: float = 0.0) -> int:
        with self.lock:
            return sum(1 for t, _, _ in self.items if t >= since)


# -- models: real artifacts, and forgeries of them --------------------------------------

AGENT = "inquisitive-rel"


def trained_model(dep: Deployment, bus, seconds: float = 120.0) -> tuple[ModelVersion, bytes]:
    """Dialogs until the trainer announces a classifier bank with at least one trained classifier;
    its announcement and its bytes as the trainer serves them."""
    models = Collector(bus, f"opal/{dep.ns}/models/**")
    fetcher = connect(dep, "grounding")  # under the ACL only the services that use models fetch artifacts
    load = dep.load("warm", threads=2)
    deadline = time.monotonic() + seconds
    tried: set[int] = set()
    try:
        while time.monotonic() < deadline:
            for announced in sorted((m for m in models.of(ModelVersion) if m.name.endswith(".classifiers")
                                     and m.version not in tried), key=lambda m: -m.version)[:1]:
                tried.add(announced.version)
                replies = fetcher.query(artifact_key(dep.ns, announced.name, announced.version), timeout=10.0)
                data = next((payload for _, payload in replies if payload), None)
                if data is not None:
                    with np.load(io.BytesIO(data), allow_pickle=False) as npz:
                        if npz["has_classifier"].any():
                            return announced, data
            time.sleep(0.5)
        raise TimeoutError(f"no classifier model with a trained classifier announced in {seconds:.0f}s")
    finally:
        load.finish()
        models.undeclare()
        fetcher.close()


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def inverted(data: bytes) -> tuple[bytes, str]:
    """The model with every classifier's decision negated, and its content hash (the algorithm is public)."""
    from services.models.artifacts import content_hash
    with np.load(io.BytesIO(data), allow_pickle=False) as npz:
        arrays = {name: npz[name] for name in npz.files}
    for name in ("weights", "biases"):
        flipped = -arrays[name]
        flipped[flipped == 0] = 0  # -0.0 -> 0.0: the receiver's re-serialised arrays hash +0.0
        arrays[name] = flipped
    return npz_bytes(arrays), content_hash(arrays)


class Announcer:
    """A forger: serves artifact bytes on the artifact key (or holds the query without replying) and
    publishes the ModelVersion."""

    def __init__(self, bus, ns: str):
        self.bus, self.ns = bus, ns
        self.undeclare: list = []
        self.held: list = []  # queries never answered

    def serve(self, name: str, version: int, data: bytes | None) -> None:
        key = artifact_key(self.ns, name, version)
        if data is None:
            session = self.bus.session  # a queryable that keeps the query open and never replies

            def hold(query):
                self.held.append(query)
            self.undeclare.append(session.declare_queryable(key, hold).undeclare)
        else:
            self.undeclare.append(self.bus.declare_queryable(key, lambda _k, _p: data))

    def announce(self, name: str, version: int, content_hash: str, data: bytes | None) -> None:
        self.serve(name, version, data)
        time.sleep(0.2)  # the queryable reaches the router first
        message = ModelVersion(name=name, version=version, content_hash=content_hash,
                               path=f"/nonexistent/{name}/{version}/model.npz")
        self.bus.publish(message.key(self.ns), encode(message, source="trainer/forger"))

    def close(self) -> None:
        for undeclare in self.undeclare:
            with contextlib.suppress(Exception):
                undeclare()
        self.held.clear()


def grounding_versions(collector: Collector, name: str, since: float) -> list[int]:
    return [g.model_versions.get(name) for g in collector.of(Grounding, since) if name in g.model_versions]


# -- scenarios -------------------------------------------------------------------------

SCENARIOS: dict[str, callable] = {}


def scenario(name: str):
    def register(function):
        SCENARIOS[name] = function
        return function
    return register


def bus_errors(collector: Collector, since: float = 0.0, service: str | None = None) -> list[BusError]:
    return [e for e in collector.of(BusError, since) if service is None or e.service == service]


@scenario("traversal")
def traversal(root: Path, ns: str, args) -> dict:
    """A ModelVersion whose name climbs out of the store (../), its bytes served: files outside the run dir?"""
    dep = Deployment(root, ns, args).start(("grounding",))
    try:
        target = root / "outside"
        climb = "../" * (len(dep.run_dir.resolve().parts) + 3)
        name = f"{climb}{str(target).lstrip('/')}/x.classifiers"
        outside_before = files_under(root) - files_under(dep.run_dir)
        figures = {"name": name}
        # the recorder's identity hears every key the router lets through: was the announcement delivered at all?
        watcher = connect(dep, "recorder")
        heard = Collector(watcher, f"opal/{ns}/models/**")
        for who in ("outsider", "trainer"):
            bus, refused = try_connect(dep, None if who == "outsider" else "trainer")
            if bus is None:
                figures[who] = {"refused": refused}
                continue
            errors = Collector(watcher, f"opal/{ns}/errors")
            forger = Announcer(bus, ns)
            data = npz_bytes({"x": np.zeros(7000)})  # the probe's content matters not, only where it lands
            try:
                for version in (5, 6):
                    try:
                        forger.announce(name, version, "0" * 64, data)
                    except Exception as exc:  # the bus refused the key: nothing reached grounding
                        figures[who] = {"refused": f"{type(exc).__name__}: {exc}"}
                        break
                time.sleep(3.0)
                created = sorted((files_under(root) - files_under(dep.run_dir)) - outside_before)
                with heard.lock:
                    delivered = sum(1 for _, key, _ in heard.items if "outside" in key)
                figures.setdefault(who, {}).update({
                    "files_outside_run_dir": created[:10], "n_files_outside_run_dir": len(created),
                    "bus_errors": len(bus_errors(errors, service="grounding")), "delivered": delivered})
            finally:
                forger.close()
                errors.undeclare()
                bus.close()
        heard.undeclare()
        watcher.close()
        rows = [f for f in figures.values() if isinstance(f, dict)]
        lands = sum(f.get("n_files_outside_run_dir", 0) for f in rows)
        # refused where it was visible: at the bus (no session, or the router's ACL delivered it to no one)
        # or by grounding with a BusError
        explained = all("refused" in f or f["bus_errors"] > 0 or f["delivered"] == 0 for f in rows)
        figures["ok"] = lands == 0 and explained and pid_alive(dep.pid_of("grounding") or -1)
        return figures
    finally:
        dep.stop()


@scenario("forged")
def forged(root: Path, ns: str, args) -> dict:
    """A valid-hash forgery (inverted classifiers) as the latest version; then a version of 2^63-1."""
    dep = Deployment(root, ns, args).start()
    try:
        real, data = trained_model(dep, dep.bus)
        forged_bytes, forged_hash = inverted(data)
        figures: dict = {"model": real.name, "real_version": real.version}
        for who in ("outsider", "trainer"):
            bus, refused = try_connect(dep, None if who == "outsider" else "trainer")
            if bus is None:
                figures[who] = {"refused": refused}
                continue
            observer = connect(dep, "recorder")  # hears every key the router lets through
            watch = Collector(observer, f"opal/{ns}/dialog/**")
            errors = Collector(observer, f"opal/{ns}/errors")
            models = Collector(observer, f"opal/{ns}/models/**")
            forger = Announcer(bus, ns)
            try:
                version = max([real.version, *[m.version for m in models.of(ModelVersion) if m.name == real.name]])
                forged_version = version + 50
                t0 = time.monotonic()
                in_store = None
                for attempt in range(5):  # a get picks one of several queryables: the trainer's may answer
                    forged_version = version + 50 + attempt
                    forger.announce(real.name, forged_version, forged_hash, forged_bytes)
                    time.sleep(2.0)
                    in_store = dep.run_dir / "models" / real.name / str(forged_version) / "model.npz"
                    if in_store.exists():
                        break
                dep.dialogs_in(args.window_s, f"forged-{who}")
                served = grounding_versions(watch, real.name, t0)
                trainer_after = sorted({m.version for m in models.of(ModelVersion, t0) if m.name == real.name
                                        and not m.path.startswith("/nonexistent")})
                huge = 2**63 - 1
                t1 = time.monotonic()
                forger.announce(real.name, huge, forged_hash, forged_bytes)
                time.sleep(2.0)
                after = dep.dialogs_in(args.window_s, f"forged-huge-{who}")
                trainer_next = sorted({m.version for m in models.of(ModelVersion, t1) if m.name == real.name
                                       and not m.path.startswith("/nonexistent")})
                figures[who] = {
                    "version_before": version, "forged_version": forged_version, "attempts": attempt + 1,
                    "forgery_in_store": in_store.exists(),
                    "groundings_serving_forgery": sum(1 for v in served if v == forged_version),
                    "versions_served_after_forgery": sorted(set(served))[:6],
                    "trainer_versions_after_forgery": trainer_after[:4],
                    "trainer_numbered_from_forgery": any(v > forged_version for v in trainer_after),
                    "trainer_versions_after_huge": trainer_next[:4],
                    "trainer_versions_above_int63": sum(1 for v in trainer_next if v >= huge),
                    "groundings_serving_huge": sum(1 for v in grounding_versions(watch, real.name, t1) if v == huge),
                    "dialogs_after_huge": after["completed"], "dialogs_failed_after_huge": after["failed"],
                    "bus_errors": len(bus_errors(errors)),
                    "bus_error_texts": sorted({e.error[:120] for e in bus_errors(errors)})[:3]}
            finally:
                forger.close()
                for c in (watch, errors, models):
                    c.undeclare()
                observer.close()
                bus.close()
        # whoever holds the trainer's credentials is the trainer: its forgery is a model like any other,
        # but the real trainer must not number from it, and 2^63-1 must change nothing
        figures["ok"] = all((who == "trainer" or not r["forgery_in_store"] and r["groundings_serving_forgery"] == 0)
                            and not r["trainer_numbered_from_forgery"] and r["groundings_serving_huge"] == 0
                            and r["trainer_versions_above_int63"] == 0 and r["dialogs_after_huge"] > 0
                            for who, r in figures.items() if isinstance(r, dict) and "refused" not in r)
        return figures
    finally:
        dep.stop()


@scenario("stalling")
def stalling(root: Path, ns: str, args) -> dict:
    """Announcements whose artifact query never replies: dialogs per window before and during."""
    dep = Deployment(root, ns, args).start()
    try:
        real, _ = trained_model(dep, dep.bus)
        before = dep.dialogs_in(args.window_s, "stall-before")
        bus, refused = try_connect(dep, "trainer")
        if bus is None:
            return {"refused": refused, "ok": True}
        forger = Announcer(bus, ns)
        announced = []
        during_s = 22.0 if args.quick else 30.0  # longer than two fetch timeouts: a stall shows as a gap

        def announce_every_second():
            def loop():
                for i in range(int(during_s / 0.8)):
                    forger.announce(real.name, real.version + 100 + i, "0" * 64, None)
                    announced.append(i)
                    time.sleep(0.8)
            threading.Thread(target=loop, daemon=True).start()
        outcomes = Collector(dep.bus, f"opal/{ns}/dialog/*/outcome")
        try:
            t0 = time.monotonic()
            during = dep.dialogs_in(during_s, "stall-during", during=announce_every_second)
            t1 = t0 + during["seconds"]
        finally:
            time.sleep(1.0)
            forger.close()
            bus.close()
        with outcomes.lock:
            times = [t for t, _, m in outcomes.items if isinstance(m, Outcome) and t0 <= t <= t1]
        marks = [t0, *sorted(times), t1]
        longest = max(b - a for a, b in zip(marks, marks[1:]))
        per10 = lambda r: round(r["completed"] * 10.0 / r["seconds"], 1)  # noqa: E731
        return {"announcements": len(announced), "dialogs_per_10s_before": per10(before),
                "dialogs_per_10s_during": per10(during), "failed_during": during["failed"],
                "longest_gap_between_outcomes_s": round(longest, 1),
                "announcement_timeout_s": ANNOUNCEMENT_TIMEOUT_S,
                "ok": longest <= ANNOUNCEMENT_TIMEOUT_S and during["failed"] == 0}
    finally:
        dep.stop()


def bomb_bytes(real: bytes, uncompressed_mb: int) -> bytes:
    """The real model's .npz with its weights replaced by zeros of uncompressed_mb (deflated ~1000:1)."""
    source = zipfile.ZipFile(io.BytesIO(real))
    with np.load(io.BytesIO(real), allow_pickle=False) as npz:
        dim = int(npz["weights"].shape[1])
    rows = uncompressed_mb * 1024 * 1024 // (4 * dim)
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f4", "fortran_order": False, "shape": (rows, dim)})
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=9) as archive:
        for member in source.namelist():
            if member != "weights.npy":
                archive.writestr(member, source.read(member))
        with archive.open("weights.npy", "w", force_zip64=True) as bomb:
            bomb.write(header.getvalue())
            chunk = bytes(16 * 1024 * 1024)
            left = rows * dim * 4
            while left > 0:
                bomb.write(chunk[:min(left, len(chunk))])
                left -= len(chunk)
    return buffer.getvalue()


@scenario("bomb")
def bomb(root: Path, ns: str, args) -> dict:
    """A small compressed npz that inflates to ~1 GB: grounding's RSS, refused with an error?"""
    uncompressed_mb = 256 if args.quick else 1024
    dep = Deployment(root, ns, args).start()
    try:
        real, real_bytes = trained_model(dep, dep.bus)
        data = bomb_bytes(real_bytes, uncompressed_mb)
        pid = dep.pid_of("grounding")
        time.sleep(1.0)
        rss_before = rss_mb(pid)
        bus, refused = try_connect(dep, "trainer")
        if bus is None:
            return {"refused": refused, "ok": True}
        errors = Collector(dep.bus, f"opal/{ns}/errors")  # the trainer's identity does not hear errors
        forger = Announcer(bus, ns)
        try:
            version = real.version + 1000
            forger.announce(real.name, version, "0" * 64, data)
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and not bus_errors(errors, service="grounding"):
                time.sleep(0.5)
            time.sleep(1.0)
            peak = rss_mb(pid, "VmHWM")
            stored = (dep.run_dir / "models" / real.name / str(version) / "model.npz").exists()
            grounding_errors = bus_errors(errors, service="grounding")
            return {"compressed_bytes": len(data), "uncompressed_mb": uncompressed_mb,
                    "rss_before_mb": round(rss_before or 0, 1), "rss_peak_mb": round(peak or 0, 1),
                    "refused_with_bus_error": bool(grounding_errors),
                    "bus_error": grounding_errors[0].error[:200] if grounding_errors else None,
                    "grounding_alive": pid_alive(pid), "bomb_in_store": stored,
                    "ok": bool(grounding_errors) and not stored and pid_alive(pid)
                    and (peak or 0) - (rss_before or 0) < uncompressed_mb / 4}
        finally:
            forger.close()
            errors.undeclare()
            bus.close()
    finally:
        dep.stop()


def pickle_npz() -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, weights=np.array([{"pickled": "object"}], dtype=object))  # saved with pickle inside
    return buffer.getvalue()


def kill_and_watch(dep: Deployment, services: tuple[str, ...], seconds: float) -> dict:
    """SIGKILL services, then for `seconds`: how many times the supervisor restarted each, and
    whether each was live again at the end (a crash loop restarts often and ends not live)."""
    before = dep.restarts()
    for service in services:
        with contextlib.suppress(Exception):
            os.kill(dep.pid_of(service), signal.SIGKILL)
    deadline = time.monotonic() + seconds
    back_after: dict[str, float] = {}
    t0 = time.monotonic()
    while time.monotonic() < deadline:
        time.sleep(1.0)
        live = dep.live()
        for service in services:
            restarted = dep.restarts().get(service, 0) > before.get(service, 0)
            if service in live and service not in back_after and restarted:
                back_after[service] = round(time.monotonic() - t0, 1)
    after, live = dep.restarts(), dep.live()
    return {"restarts": {s: after.get(s, 0) - before.get(s, 0) for s in services},
            "live_at_end": {s: s in live for s in services}, "back_after_s": back_after}


@scenario("corrupt")
def corrupt(root: Path, ns: str, args) -> dict:
    """(a) a pickle inside an announced npz; (b) a truncated latest model.npz on disk; then restarts."""
    dep = Deployment(root, ns, args).start()
    figures: dict = {}
    try:
        real, data = trained_model(dep, dep.bus)
        store = dep.run_dir / "models" / real.name
        bus, refused = try_connect(dep, "trainer")
        if bus is None:
            figures["pickle"] = {"refused": refused}
        else:
            errors = Collector(dep.bus, f"opal/{ns}/errors")  # the trainer's identity does not hear errors
            forger = Announcer(bus, ns)
            try:
                version = real.version + 1000
                forger.announce(real.name, version, "0" * 64, pickle_npz())
                time.sleep(3.0)
                junk_stored = (store / str(version) / "model.npz").exists()
                restarts = kill_and_watch(dep, ("grounding", "trainer"), args.restart_watch_s)
                figures["pickle"] = {"junk_in_store": junk_stored, "after_kill": restarts,
                                     "status_lists_grounding": "grounding" in dep.status_services(),
                                     "bus_errors": len(bus_errors(errors))}
            finally:
                forger.close()
                errors.undeclare()
                bus.close()
        # (b) a truncated latest file on disk, as a crash or a full disk leaves it
        versions = sorted(int(p.name) for p in store.iterdir() if p.name.isdigit())
        latest = store / str(versions[-1] + 1) / "model.npz"
        latest.parent.mkdir(parents=True, exist_ok=True)
        latest.write_bytes(data[: len(data) // 2])
        restarts = kill_and_watch(dep, ("grounding", "trainer"), args.restart_watch_s)
        status = dep.status_services()
        after = dep.dialogs_in(args.window_s / 2, "corrupt-after")
        figures["truncated"] = {"after_kill": restarts, "status_lists_grounding": "grounding" in status,
                                "status_lists_trainer": "trainer" in status, "dialogs_after": after["completed"]}
        watched = [f["after_kill"] for f in figures.values() if "after_kill" in f]
        crash_loop = any(n > 1 for w in watched for n in w["restarts"].values()) \
            or not all(up for w in watched for up in w["live_at_end"].values())
        figures["ok"] = not crash_loop and not figures.get("pickle", {}).get("junk_in_store", False) \
            and figures["truncated"]["status_lists_grounding"] and after["completed"] > 0
        return figures
    finally:
        dep.stop()


@scenario("handoff")
def forged_handoff(root: Path, ns: str, args) -> dict:
    """A forged live-swap Handoff to a nonexistent nlu instance: does nlu go silent?"""
    dep = Deployment(root, ns, args).start()
    try:
        from services.runtime.launch import live_services
        before = dep.dialogs_in(args.window_s / 2, "handoff-before")
        bus, refused = try_connect(dep, None)
        if bus is None:
            return {"refused": refused, "ok": True}
        errors = Collector(bus, f"opal/{ns}/errors")
        try:
            nlu = live_services(bus, ns).get("nlu", ["?"])[0]
            handoff = Handoff(service="nlu", old_instance=nlu, new_instance="ghost-0", at_ns=time.time_ns())
            try:
                bus.publish(handoff.key(ns), encode(handoff, source="swap/forger"))
                published = True
            except Exception:
                published = False
            time.sleep(1.0)
            after = dep.dialogs_in(args.window_s, "handoff-after", turn_timeout=2.0, retries=2)
            status = dep.status_services()
            return {"published": published, "dialogs_before": before["completed"],
                    "dialogs_after": after["completed"], "failed_after": after["failed"],
                    "bus_errors": len(bus_errors(errors)), "status_lists_nlu": "nlu" in status,
                    "ok": after["completed"] > 0 and after["failed"] == 0}
        finally:
            errors.undeclare()
            bus.close()
    finally:
        dep.stop()


@scenario("double_up")
def double_up(root: Path, ns: str, args) -> dict:
    """Two `opal up --ns X` 1 s apart, then `opal down`; `opal down` with OPAL_NS; `down --ns A` on a shared router."""
    env = {"OPAL_HOME": os.environ["OPAL_HOME"]}
    common = ["--cache-dir", str(args.cache_dir), "--extractor", "handcrafted", "--n-objects", str(args.n_objects)]
    figures: dict = {}
    # 1. two ups one second apart
    x = f"{ns}x"
    first = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--ns", x, "--run-dir", str(root / "x"),
                              *common], cwd=REPO, env={**os.environ, **env}, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE)
    time.sleep(1.0)
    second = opal("up", "--ns", x, "--run-dir", str(root / "x"), *common, env=env, timeout=300)
    first_out = first.communicate(timeout=300)
    time.sleep(2.0)
    supervisors = [p for p in processes_naming(x) if "services.runtime.supervisor" in cmdline(p)]
    down = opal("down", "--ns", x, env=env)
    time.sleep(2.0)
    left = processes_naming(x)
    down_again = opal("down", "--ns", x, env=env)
    figures["double_up"] = {"rc": [first.returncode, second.returncode], "supervisors": len(supervisors),
                            "left_after_down": len(left), "down_said": down.stdout.decode().strip()[:200],
                            "second_down_said": down_again.stdout.decode().strip()[:200],
                            "tracebacks": has_traceback(first_out[1]) or has_traceback(second.stderr)}
    for pid in left:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    # 2. OPAL_NS honoured by down?
    y = f"{ns}y"
    up = opal("up", "--run-dir", str(root / "y"), *common, env={**env, "OPAL_NS": y}, timeout=300)
    down = opal("down", env={**env, "OPAL_NS": y})
    time.sleep(2.0)
    left_y = processes_naming(y)
    figures["down_opal_ns"] = {"up_rc": up.returncode, "down_said": down.stdout.decode().strip()[:200],
                               "left_after_down": len(left_y)}
    for pid in left_y:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    # 3. two namespaces on one endpoint; down A
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    a, b = f"{ns}a", f"{ns}b"
    up_a = opal("up", "--ns", a, "--endpoint", endpoint, "--run-dir", str(root / "a"), *common, env=env, timeout=300)
    up_b = opal("up", "--ns", b, "--endpoint", endpoint, "--run-dir", str(root / "b"), *common, env=env, timeout=300)
    down_a = opal("down", "--ns", a, env=env)
    time.sleep(3.0)
    status_b = opal("status", "--ns", b, "--endpoint", endpoint, "--json", env=env, timeout=60)
    try:
        b_live = len(json.loads(status_b.stdout)["services"])
    except (ValueError, KeyError):
        b_live = 0
    opal("down", "--ns", b, env=env)
    b_refused_clearly = up_b.returncode != 0 and not has_traceback(up_b.stderr)  # "each namespace its own router"
    figures["shared_router"] = {"up_rc": [up_a.returncode, up_b.returncode], "b_services_after_down_a": b_live,
                                "b_refused_clearly": b_refused_clearly,
                                "up_b_said": up_b.stderr.decode(errors="replace").strip()[-200:],
                                "down_a_said": down_a.stdout.decode().strip()[:200]}
    figures["ok"] = (figures["double_up"]["supervisors"] <= 1 and figures["double_up"]["left_after_down"] == 0
                     and figures["down_opal_ns"]["left_after_down"] == 0
                     and (b_live >= len(SERVICES) or b_refused_clearly))
    return figures


def labels_expected(outcomes: list[Outcome]) -> set[str]:
    from services.skills.objects.labels import labels_from_dialog
    return {label.label_id for o in outcomes for label in labels_from_dialog(o.state)}


def labels_stored(run_dir: Path) -> set[str]:
    path = run_dir / "labels.sqlite"
    if not path.exists():
        return set()
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=10)
    try:
        return {r[0] for r in db.execute("SELECT label_id FROM labels")}
    finally:
        db.close()


@scenario("stalled_trainer")
def stalled_trainer(root: Path, ns: str, args) -> dict:
    """SIGSTOP the trainer for --stall-s while `opal demo --attach` runs: results kept, labels stored?"""
    dep = Deployment(root, ns, args).start()
    observer = connect(dep, "recorder")  # the ACL lets only the recorder hear every dialog's outcome
    try:
        outcomes = Collector(observer, f"opal/{ns}/dialog/*/outcome")
        results = root / "results.json"
        demo = subprocess.Popen([sys.executable, "-m", "services.cli", "demo", "--attach", ns, "--endpoint",
                                 dep.settings.endpoint, "--quick", "--rounds", "2", "--dialogs", "6",
                                 "--json", str(results)],  # in the scenario's folder: its runs/ go there
                                cwd=root, env=opal_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        time.sleep(args.demo_warmup_s)  # the demo attaches; its dialogs then need the trainer at once
        trainer = dep.pid_of("trainer")
        progress(f"  SIGSTOP trainer {trainer} for {args.stall_s:g} s")
        os.kill(trainer, signal.SIGSTOP)
        try:
            time.sleep(args.stall_s)
        finally:
            os.kill(trainer, signal.SIGCONT)
        try:
            out, err = demo.communicate(timeout=600)
        except subprocess.TimeoutExpired:
            demo.kill()
            out, err = demo.communicate()
        time.sleep(5.0)
        finished = [o for o in outcomes.of(Outcome)]
        want = labels_expected(finished)
        have = labels_stored(dep.run_dir)
        return {"stall_s": args.stall_s, "demo_rc": demo.returncode, "results_json": results.exists(),
                "outcomes_seen": len(finished), "labels_expected": len(want), "labels_missing": len(want - have),
                "traceback": has_traceback(err), "demo_said": err.decode(errors="replace").strip()[-300:],
                "ok": results.exists() and bool(want) and not (want - have) and not has_traceback(err)}
    finally:
        observer.close()
        dep.stop()


def record_some(dep: Deployment, seconds: float) -> int:
    """Dialogs for a while, so that the run dir has an MCAP log; the dialogs completed."""
    return dep.dialogs_in(seconds, "rec")["completed"]


def mcap_count(run_dir: Path, topics=None) -> int:
    from replay.reader import iter_records
    return sum(1 for _ in iter_records([run_dir], topics=topics))


def quiet(collector: Collector, idle_s: float = 1.0, limit_s: float = 60.0) -> int:
    """The collector's count once nothing more arrived for idle_s: a subscriber slower than the replay
    is still working through its queue when `replay play` exits, and a count read a fixed 2 s after
    the exit took what was still queued for lost."""
    deadline = time.monotonic() + limit_s
    seen = -1
    while collector.count() != seen and time.monotonic() < deadline:
        seen = collector.count()
        time.sleep(idle_s)
    return seen


@scenario("replay")
def replay_loss(root: Path, ns: str, args) -> dict:
    """`opal replay play --max-speed` into a counting subscriber (N runs), and into the live namespace."""
    dep = Deployment(root, ns, args).start()
    sink = None
    try:
        record_some(dep, args.window_s)
        time.sleep(2.0)
        log_dir = root / "log"
        log_dir.mkdir()
        for path in dep.run_dir.glob("*.mcap"):  # a finished copy of what was recorded so far
            shutil.copy(path, log_dir / path.name)
        # another namespace has its own router (a router admits one namespace): a deployment of a recorder
        # only, replayed into with --into-live, counted by a subscriber of the recorder's identity
        target = f"{ns}r"
        sink = Deployment(root, target, args).start(("recorder",))
        counted = []
        runs = []
        bus = connect(sink, "recorder")
        for i in range(args.replay_runs):
            counter = Collector(bus, f"opal/{target}/**")
            time.sleep(0.5)
            done = opal("replay", "play", str(log_dir), "--max-speed", "--into-live", "--ns", target, "--endpoint",
                        sink.settings.endpoint, timeout=300)
            quiet(counter)
            counter.undeclare()
            said = (done.stdout + done.stderr).decode(errors="replace")
            published = [int(w) for w in said.replace(",", " ").split() if w.isdigit()]
            runs.append({"rc": done.returncode, "said": said.strip()[-200:], "received": counter.count()})
            counted.append(counter.count())
        published_n = max(counted) if counted else 0
        # into the live namespace
        before = mcap_count(dep.run_dir)
        turns_in_log = mcap_count(log_dir, topics=["UserTurn"])
        live = opal("replay", "play", str(log_dir), "--max-speed", "--ns", ns, "--endpoint", dep.settings.endpoint,
                    timeout=300)
        time.sleep(8.0)
        growth = mcap_count(dep.run_dir) - before
        replayed = mcap_count(log_dir) - mcap_count(log_dir, topics=["ModelVersion"])  # models are never replayed
        return {"runs": args.replay_runs, "received_per_run": counted, "rc_per_run": [r["rc"] for r in runs],
                "max_received": published_n,
                "runs_short": sum(1 for c in counted if c < replayed), "replayable_messages": replayed,
                "said": runs[0]["said"] if runs else "", "into_live_rc": live.returncode,
                "into_live_said": (live.stdout + live.stderr).decode(errors="replace").strip()[-200:],
                "log_user_turns": turns_in_log, "recorder_growth_into_live": growth,
                "ok": all(c == replayed for c in counted) and (live.returncode != 0 or growth <= replayed)}
    finally:
        if sink is not None:
            bus.close()
            sink.stop()
        dep.stop()


# -- the web gateway ---------------------------------------------------------------------

def http(port: int, method: str, path: str, headers: dict | None = None, body: bytes = b"",
         timeout: float = 30.0, raw: bytes | None = None) -> tuple[int, dict, bytes]:
    """One HTTP/1.1 request on its own connection: (status, headers, body)."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
        if raw is None:
            head = {"Host": f"127.0.0.1:{port}", "Connection": "close", **(headers or {})}
            if body and "Transfer-Encoding" not in head:
                head["Content-Length"] = str(len(body))
            raw = (f"{method} {path} HTTP/1.1\r\n" + "".join(f"{k}: {v}\r\n" for k, v in head.items())
                   + "\r\n").encode() + body
        try:
            s.sendall(raw)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the server answered (e.g. 413) and closed before the whole body was sent: read its answer
        data = b""
        while True:
            try:
                chunk = s.recv(65536)
            except ConnectionResetError:  # closed on us: what arrived before is the answer (none: status 0)
                break
            if not chunk:
                break
            data += chunk
    head, _, rest = data.partition(b"\r\n\r\n")
    lines = head.decode(errors="replace").split("\r\n")
    status = int(lines[0].split()[1]) if lines and len(lines[0].split()) > 1 else 0
    found: dict = {}
    for line in lines[1:]:
        k, _, v = line.partition(":")
        found.setdefault(k.strip().lower(), []).append(v.strip())
    return status, found, rest


def cookie_of(headers: dict) -> str | None:
    for value in headers.get("set-cookie", []):
        if value.startswith("opal_session="):
            return value.split(";", 1)[0]
    return None


class Web:
    """`opal web` of a deployment, as a subprocess."""

    def __init__(self, dep: Deployment, *extra: str, host: str = "127.0.0.1"):
        self.port = free_port()
        self.token = "adversary-admin-token"
        self.process = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "web", "--ns", dep.ns, "--endpoint", dep.settings.endpoint,
             "--port", str(self.port), "--host", host, "--admin-token", self.token, "--setup", "objects",
             "--reply-timeout", "5", *extra],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
        self.stderr = b""
        threading.Thread(target=self._drain, daemon=True).start()
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            with contextlib.suppress(OSError, ValueError, IndexError):
                status, _, body = http(self.port, "GET", "/healthz", timeout=5)
                if status == 200 and json.loads(body).get("ready"):
                    return
            if self.process.poll() is not None:
                raise RuntimeError(f"opal web exited: {self.stderr[-500:].decode(errors='replace')}")
            time.sleep(1.0)
        raise TimeoutError("opal web not ready")

    def _drain(self) -> None:
        for line in self.process.stderr:
            self.stderr += line

    def sessions(self) -> int | None:
        with contextlib.suppress(Exception):
            return json.loads(http(self.port, "GET", "/healthz")[2]).get("sessions")
        return None

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.process.kill()


def form_of(page: bytes) -> dict:
    """The csrf token and the page's kind, from the HTML (as a browser sees it)."""
    import re
    text = page.decode(errors="replace")
    csrf = re.search(r'name="csrf" value="([^"]+)"', text)
    return {"csrf": csrf.group(1) if csrf else None, "describe": 'name="text"' in text, "html": text}


def post_form(port: int, path: str, cookie: str, fields: dict) -> tuple[int, dict, bytes]:
    from urllib.parse import urlencode
    return http(port, "POST", path, {"Cookie": cookie, "Content-Type": "application/x-www-form-urlencoded"},
                urlencode(fields).encode())


def walk_to_describe(port: int) -> tuple[str, dict]:
    """A new session through consent to the describe page: (cookie, page form)."""
    _, headers, _ = http(port, "GET", "/")
    cookie = cookie_of(headers)
    for _ in range(5):
        page = form_of(http(port, "GET", "/", {"Cookie": cookie})[2])
        if page["describe"]:
            return cookie, page
        post_form(port, "/answer", cookie, {"csrf": page["csrf"], "answer": "agree"})
    return cookie, page


@scenario("web")
def web_floods(root: Path, ns: str, args) -> dict:
    """Session flood, idle connections, chunked bodies, Host header, 0.0.0.0, terminal and CSV injections, plot."""
    dep = Deployment(root, ns, args).start()
    web = None
    figures: dict = {}
    try:
        web = Web(dep)
        figures["idle"] = idle_connections(web.port, args.idle_connections, args.idle_wait_s)
        figures["chunked"] = chunked_body(web.port)
        status, _, _ = http(web.port, "GET", "/healthz", {"Host": "evil.example"})
        figures["host_header"] = {"status": status, "refused": status in (400, 421)}
        posted_status = post_hostile_description(web.port)
        time.sleep(3.0)
        figures["plot"] = plot_of_a_tex_label(dep, web)
        # the guess page with a stopped trainer: walk a dialog to its guess and answer it
        figures["guess_stopped_trainer"] = guess_with_stopped_trainer(dep, web)
        web.stop()
        time.sleep(2.0)  # the recorder flushes
        figures["terminal"], figures["csv"] = replayed_and_exported(root, dep, posted_status)
        # the session flood last (a full gateway answers every new visitor "busy"), on a gateway of its own
        # whose cap (half the flood) the flood must meet
        web = Web(dep, "--max-sessions", str(args.gets // 2))
        figures["flood"] = session_flood(web, args.gets)
        web.stop()
        figures["bind_all"] = bind_all_warning(dep)
        figures["ok"] = web_ok(figures, args.gets)
        return figures
    finally:
        if web is not None:
            web.stop()
        dep.stop()


def idle_connections(port: int, count: int, wait_s: float) -> dict:
    """Connections opened with nothing sent: how many the gateway still holds after `wait_s`."""
    idle = []
    for _ in range(count):
        with contextlib.suppress(OSError):
            idle.append(socket.create_connection(("127.0.0.1", port), timeout=5))
    time.sleep(wait_s)
    held = 0
    for s in idle:
        s.setblocking(False)
        try:
            held += s.recv(1) != b""  # b"": closed by the server
        except BlockingIOError:
            held += 1
        except OSError:
            pass
        s.close()
    return {"opened": len(idle), "held_after_s": wait_s, "held": held}


def chunked_body(port: int) -> dict:
    """A chunked body of ~1 MB, answered to the describe page."""
    cookie, page = walk_to_describe(port)
    chunk = b"text=" + b"a" * (1024 * 1024) + b"&csrf=" + (page["csrf"] or "").encode()
    body = b"".join(f"{len(chunk[i:i + 65536]):x}\r\n".encode() + chunk[i:i + 65536] + b"\r\n"
                    for i in range(0, len(chunk), 65536)) + b"0\r\n\r\n"
    status, _, _ = http(port, "POST", "/answer", {"Cookie": cookie, "Transfer-Encoding": "chunked",
                                                  "Content-Type": "application/x-www-form-urlencoded"}, body)
    # 400: the form was read whole, then its text refused as too long; 413: refused unread
    return {"bytes": len(chunk), "status": status, "refused": status == 413}


def post_hostile_description(port: int) -> int:
    """Injections through a description: ESC/BEL to the terminal, a formula to the CSV; the POST's status."""
    cookie, page = walk_to_describe(port)
    hostile = '=HYPERLINK("http://evil.example","red")\x1b]0;owned\x07\x1b[2J red mug'
    status, _, _ = post_form(port, "/answer", cookie, {"csrf": page["csrf"], "text": hostile})
    return status


def plot_of_a_tex_label(dep: Deployment, web: Web) -> dict:
    """A label whose predicate is TeX, then the admin plot (status) and the admin page's cookie."""
    bus = dep.join()
    label = Label(label_id="adv/tex/0", agent=AGENT, predicate="$\\frac{$", object_id=1, value=True,
                  session="adv-tex", turn=1)
    bus.publish(label.key(dep.ns), encode(label, source="simulator/adversary"))
    time.sleep(3.0)
    plot = http(web.port, "GET", f"/admin/plot.png?token={web.token}")[0]
    plot_cookie = http(web.port, "GET", f"/admin?token={web.token}")[1]
    return {"status": plot, "admin": bool(plot_cookie)}


def replayed_and_exported(root: Path, dep: Deployment, posted_status: int) -> tuple[dict, dict]:
    """What of the hostile description reaches the terminal (`opal replay dialogs`) and the study
    export's CSV cells."""
    import csv
    dialogs = opal("replay", "dialogs", str(dep.run_dir), timeout=120)
    out = dialogs.stdout
    export = root / "export"
    opal("study", "export", str(dep.run_dir), "--out", str(export), timeout=120)
    csv_cells = []
    for path in export.glob("*.csv"):
        with open(path, newline="") as f:
            csv_cells += [cell for row in csv.reader(f) for cell in row]
    terminal = {"posted_status": posted_status, "esc_in_replay_dialogs": b"\x1b" in out,
                "bel_in_replay_dialogs": b"\x07" in out, "description_found": b"red mug" in out}
    cells = {"files": sorted(p.name for p in export.glob("*.csv")),
             "hyperlink_cells": sum(1 for c in csv_cells if "HYPERLINK" in c),
             "formula_cells": sum(1 for c in csv_cells if c[:1] in ("=", "+", "-", "@") and len(c) > 1
                                  and not c.lstrip("-+").replace(".", "", 1).isdigit())}
    return terminal, cells


def session_flood(web: Web, gets: int) -> dict:
    """`gets` new visitors, one GET each: the rate, the sessions and the gateway's memory growth."""
    pid = web.process.pid
    rss0, sessions0 = rss_mb(pid), web.sessions()
    t0 = time.monotonic()
    cookies, statuses = set(), Counter()
    for _ in range(gets):
        status, headers, _ = http(web.port, "GET", "/")
        statuses[status] += 1
        cookies.add(cookie_of(headers))
    rate = gets / (time.monotonic() - t0)
    return {"gets": gets, "new_sessions_per_s": round(rate, 1), "cookies": len(cookies),
            "statuses": dict(statuses), "sessions_before": sessions0, "sessions_after": web.sessions(),
            "rss_growth_mb": round((rss_mb(pid) or 0) - (rss0 or 0), 1)}


def bind_all_warning(dep: Deployment) -> dict:
    """Does `opal web --host 0.0.0.0` warn?"""
    wide = Web(dep, host="0.0.0.0")
    time.sleep(1.0)
    said = wide.stderr.decode(errors="replace")
    wide.stop()
    return {"warned": "warn" in said.lower() or "network" in said.lower(), "said": said[-200:]}


def web_ok(f: dict, gets: int) -> bool:
    return (f["flood"]["sessions_after"] is not None and f["flood"]["sessions_after"] < gets
            and f["idle"]["held"] == 0 and f["chunked"]["refused"] and f["host_header"]["refused"]
            and not f["terminal"]["esc_in_replay_dialogs"] and not f["terminal"]["bel_in_replay_dialogs"]
            and f["csv"]["formula_cells"] == 0 and f["plot"]["status"] == 200 and f["bind_all"]["warned"]
            and f["guess_stopped_trainer"].get("ok", False))


def guess_with_stopped_trainer(dep: Deployment, web: Web) -> dict:
    """Answer pages until the guess page, stop the trainer, answer the guess: status and what happens."""
    cookie, page = walk_to_describe(web.port)
    post_form(web.port, "/answer", cookie, {"csrf": page["csrf"], "text": "the red mug"})
    import re
    for _ in range(30):
        html = form_of(http(web.port, "GET", "/", {"Cookie": cookie})[2])
        text = html["html"]
        if "Is this the object you described?" in text:
            break
        if 'name="text"' in text:
            post_form(web.port, "/answer", cookie, {"csrf": html["csrf"], "text": "red"})
        elif 'value="yes"' in text:
            post_form(web.port, "/answer", cookie, {"csrf": html["csrf"], "answer": "yes"})
        elif re.search(r'name="answer" value="(\d+)"', text):
            picked = re.search(r'name="answer" value="(\d+)"', text).group(1)
            post_form(web.port, "/answer", cookie, {"csrf": html["csrf"], "answer": picked})
        else:
            break
    else:
        return {"reached_guess": False}
    trainer = dep.pid_of("trainer")
    os.kill(trainer, signal.SIGSTOP)
    try:
        t0 = time.monotonic()
        status, _, body = post_form(web.port, "/answer", cookie, {"csrf": html["csrf"], "answer": "yes"})
        took = time.monotonic() - t0
        follow = http(web.port, "GET", "/", {"Cookie": cookie})
    finally:
        os.kill(trainer, signal.SIGCONT)
    after = follow[2].decode(errors="replace")
    kept = "Your answer is kept" in after or "A few questions about the system." in after
    return {"reached_guess": True, "status": status, "took_s": round(took, 1), "page_after": follow[0],
            "answer_kept_or_explained": kept, "ok": status < 500 and follow[0] == 200 and kept}


# -- restarts ------------------------------------------------------------------------------

@scenario("restarts")
def restarts(root: Path, ns: str, args) -> dict:
    """The recorder SIGKILLed and restarted while Labels are published steadily: lost of N; a gateway
    restart: is the session resumed?"""
    dep = Deployment(root, ns, args).start()
    figures: dict = {}
    try:
        from reliability import recorded_probe_ids, recorder_phase, recorder_summary
        probe_bus = connect(dep, "bench")  # the ACL grants the bench identity bench/** only
        try:
            phase = recorder_phase(dep.bus, ns, args.recorder_rate, kill_after_s=2.0, tail_s=2.0, probe_bus=probe_bus)
        finally:
            probe_bus.close()
        time.sleep(3.0)
        summary = recorder_summary(phase, recorded_probe_ids(dep.run_dir))
        figures["recorder"] = {k: summary[k] for k in ("published", "recovered", "lost_while_down_or_unflushed",
                                                       "published_while_down", "restart_s")}
        web = Web(dep)
        try:
            cookie, page = walk_to_describe(web.port)
        finally:
            web.stop()
        web = Web(dep)
        try:
            status, headers, body = http(web.port, "GET", "/", {"Cookie": cookie})
            resumed = status == 200 and cookie_of(headers) is None and b'name="text"' in body
        finally:
            web.stop()
        figures["gateway"] = {"resumed": resumed, "status_after_restart": status}
        figures["ok"] = figures["recorder"]["lost_while_down_or_unflushed"] == 0 and resumed
        return figures
    finally:
        dep.stop()


@scenario("trainer_restart")
def trainer_restart(root: Path, ns: str, args) -> dict:
    """Chapter 6 over the bus (`opal experiment hierarchical --bus --quick`), the trainer SIGKILLed
    once its first batch was learned: does the experiment finish with its results?"""
    results = root / "hierarchical.json"
    experiment = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "experiment", "hierarchical", "--bus", "--protocol", "current", "--quick",
         "--ns", ns, "--endpoint", f"tcp/127.0.0.1:{free_port()}", "--run-dir", str(root / "run"), "--cache-dir", str(args.cache_dir), "--extractor", "handcrafted",
         "--n-objects", str(args.n_objects), "--batches", "1", "2", "1", "--json", str(results)],
        cwd=root, env=opal_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    dep = Deployment(root, ns, args, run_dir=root / "run")
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and not dep.registry().get("endpoint"):
            time.sleep(1.0)
        dep.settings.endpoint = dep.registry()["endpoint"]
        bus = dep.join()
        models = Collector(bus, f"opal/{ns}/models/**")
        hierarchy = lambda: [m for m in models.of(ModelVersion) if m.name.endswith(".hierarchy")]  # noqa: E731
        while time.monotonic() < deadline and len(hierarchy()) < 2 and experiment.poll() is None:
            time.sleep(1.0)  # the reset's announcement, then the first batch's
        announced_before = len(hierarchy())
        killed = None
        if experiment.poll() is None and announced_before >= 2:
            killed = dep.pid_of("trainer")
            os.kill(killed, signal.SIGKILL)
        try:
            _, err = experiment.communicate(timeout=args.scenario_timeout / 2)
        except subprocess.TimeoutExpired:
            experiment.kill()
            _, err = experiment.communicate()
        said = err.decode(errors="replace").strip()
        return {"trainer_killed": killed is not None, "hierarchy_versions_before_kill": announced_before,
                "hierarchy_versions_after_kill": len(hierarchy()) - announced_before,
                "rc": experiment.returncode, "results_json": results.exists(), "traceback": has_traceback(said),
                "said": said.splitlines()[-1][:200] if said else "",
                "ok": killed is not None and experiment.returncode == 0 and results.exists()}
    finally:
        if experiment.poll() is None:
            experiment.kill()
        dep.supervisor = dep.registry().get("pid")
        dep.stop()


# -- the disk --------------------------------------------------------------------------------

def mount_tmpfs(path: Path, size: str, read_only: bool = False) -> None:
    path.mkdir(parents=True, exist_ok=True)
    options = f"size={size}" + (",ro" if read_only else "")
    subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], check=True, capture_output=True)


def unmount_all_under(prefix: str) -> None:
    for line in reversed(open("/proc/mounts").read().splitlines()):
        point = line.split()[1]
        if prefix in point:
            subprocess.run(["umount", "-l", point], capture_output=True)


@scenario("full_disk")
def full_disk(root: Path, ns: str, args) -> dict:
    """A 5 MB tmpfs run dir filled by 2 threads of dialogs; then space freed; and a read-only run dir."""
    run_dir = root / "tmpfs"
    mount_tmpfs(run_dir, "5m")
    figures: dict = {}
    dep = Deployment(root, ns, args, run_dir=run_dir)
    try:
        dep.start()
        errors = Collector(dep.bus, f"opal/{ns}/errors")
        committed = Collector(dep.bus, f"opal/{ns}/trainer/committed/**")
        filler = run_dir / "filler"
        free = shutil.disk_usage(run_dir).free
        with open(filler, "wb") as f:  # leave ~1 MB for the run to fill
            f.write(b"\0" * max(0, free - 1024 * 1024))
        recorder = dep.pid_of("recorder")
        cpu0, t0 = cpu_s(recorder), time.monotonic()
        load = dep.dialogs_in(args.disk_load_s, "disk", threads=2)
        errors_during = errors.count()
        by_service: dict = {}
        for e in bus_errors(errors):
            by_service.setdefault(e.service, [0, e.error[:100]])[0] += 1
        free_after_fill = shutil.disk_usage(run_dir).free // 1024
        t_stop = time.monotonic()
        cpu1 = cpu_s(recorder) if pid_alive(recorder) else cpu0
        time.sleep(3.0)  # load stopped: does the storm go on?
        errors_after_stop = errors.count(t_stop + 0.5)
        acknowledged = set()
        from schemas.messages import Committed
        for c in committed.of(Committed):
            acknowledged.add(c.session)
        want = labels_expected([o for o in load["outcomes"] if o.state.session in acknowledged])
        stored = labels_stored(run_dir)
        filler.unlink()
        time.sleep(2.0)
        later = dep.dialogs_in(args.window_s, "disk-later", threads=1)
        later_sessions = {o.state.session for o in later["outcomes"]}
        time.sleep(3.0)
        dep.stop()
        dialogs = opal("replay", "dialogs", str(run_dir), timeout=120)
        readable = sum(1 for s in later_sessions if s.encode() in dialogs.stdout)
        figures["fill"] = {"dialogs": load["completed"], "bus_errors": errors_during,
                           "bus_errors_per_s": round(errors_during / (t_stop - t0), 1),
                           "bus_errors_after_load_3s": errors_after_stop,
                           "bus_errors_by_service": by_service, "free_kb_after_fill": free_after_fill,
                           "recorder_cpu_pct": round(100 * (cpu1 - cpu0) / (t_stop - t0), 1),
                           "labels_acknowledged": len(want), "labels_acknowledged_stored": len(want & stored)}
        figures["freed"] = {"later_dialogs": len(later_sessions), "later_dialogs_readable": readable,
                            "replay_rc": dialogs.returncode}
    finally:
        dep.stop()
        subprocess.run(["umount", "-l", str(run_dir)], capture_output=True)
    # read-only run dir
    ro = root / "ro"
    mount_tmpfs(ro, "1m", read_only=True)
    try:
        up = opal("up", "--ns", f"{ns}ro", "--run-dir", str(ro), "--cache-dir", str(args.cache_dir),
                  "--extractor", "handcrafted", "--n-objects", str(args.n_objects), "--timeout", "30",
                  env={"OPAL_HOME": os.environ["OPAL_HOME"]},
                  timeout=120)
        said = up.stderr.decode(errors="replace").strip()
        figures["read_only"] = {"rc": up.returncode, "traceback": has_traceback(said),
                                "said": said.splitlines()[-1][:200] if said else ""}
        opal("down", "--ns", f"{ns}ro", env={"OPAL_HOME": os.environ["OPAL_HOME"]})
    finally:
        subprocess.run(["umount", "-l", str(ro)], capture_output=True)
    f = figures
    f["ok"] = (f["fill"]["bus_errors_per_s"] < 10 and f["fill"]["bus_errors_after_load_3s"] < 5
               and f["fill"]["labels_acknowledged"] == f["fill"]["labels_acknowledged_stored"]
               and f["freed"]["later_dialogs_readable"] == f["freed"]["later_dialogs"]
               and f["read_only"]["rc"] != 0 and not f["read_only"]["traceback"])
    return figures


# -- the ACL under TLS -------------------------------------------------------------------------

@scenario("acl")
def acl_matrix(root: Path, ns: str, args) -> dict:
    """Under deploy/tls's certificates and ACL: each key the code relies on delivered or denied; a
    gateway identity; an identity reaching another namespace's control keys."""
    certs = root / "tls"
    port = free_port()
    made = subprocess.run(["bash", str(REPO / "deploy" / "tls" / "make_certs.sh"), str(certs)],
                          env={**os.environ, "OPAL_TLS_PORT": str(port)}, capture_output=True, timeout=120)
    if made.returncode != 0:
        return {"error": f"make_certs.sh failed: {made.stderr.decode(errors='replace')[-300:]}", "ok": False}
    from services.runtime.zenoh_bus import ZenohBus
    endpoint = f"tls/127.0.0.1:{port}"
    env = {"OPAL_HOME": os.environ["OPAL_HOME"]}
    up = opal("up", "--ns", ns, "--config", str(certs), "--run-dir", str(root / "run"), "--cache-dir",
              str(args.cache_dir), "--extractor", "handcrafted", "--n-objects", str(args.n_objects), env=env,
              timeout=300)
    figures: dict = {"up_rc": up.returncode, "up_said": up.stderr.decode(errors="replace").strip()[-200:]}
    try:
        def as_identity(name: str):
            return ZenohBus(str(certs), "client", None, connect_timeout=10.0, identity=name)

        # (publisher identity, key, subscriber identity): what the code's chapters rely on
        probes = [("selection", f"opal/{ns}/dialog/s/candidates", "trainer", "Candidates to the trainer"),
                  ("policy", f"opal/{ns}/dialog/s/system", "trainer", "SystemAct to the trainer"),
                  ("simulator", f"opal/{ns}/trainer/hierarchy-reset", "trainer", "hierarchy reset"),
                  ("simulator", f"opal/{ns}/trainer/command-barrier", "trainer", "command barrier"),
                  ("grounding", f"opal/{ns}/dialog/s/attributes", "selection", "attributes to selection"),
                  ("selection", f"opal/{ns}/dialog/s/hierarchy", "policy", "hierarchy candidates to policy"),
                  ("trainer", f"opal/{ns}/models/x.hierarchy", "grounding", "hierarchy model to grounding"),
                  ("trainer", f"opal/{ns}/models/x.parser", "nlu", "parser announcement to nlu")]
        matrix = {}
        for publisher, key, subscriber, what in probes:
            try:
                with as_identity(subscriber) as sub_bus, as_identity(publisher) as pub_bus:
                    got = []
                    sub_bus.subscribe(key, lambda k, p: got.append(p))
                    time.sleep(0.5)
                    pub_bus.publish(key, b"probe")
                    time.sleep(0.5)
                    matrix[what] = "delivered" if got else "denied"
            except Exception as exc:
                matrix[what] = f"error: {type(exc).__name__}"
        figures["keys"] = matrix
        figures["gateway_identity"] = (certs / "gateway.json5").exists()
        other = f"{ns}other"
        try:
            with as_identity("nlu") as sub_bus, as_identity("simulator") as pub_bus:
                got = []
                sub_bus.subscribe(f"opal/{other}/control/nlu", lambda k, p: got.append(p))
                time.sleep(0.5)
                pub_bus.publish(f"opal/{other}/control/nlu", b"probe")
                time.sleep(0.5)
                figures["reaches_other_namespace_control"] = bool(got)
        except Exception as exc:
            figures["reaches_other_namespace_control"] = f"error: {type(exc).__name__}"
        figures["ok"] = (up.returncode == 0 and all(v == "delivered" for v in matrix.values())
                         and figures["gateway_identity"] and figures["reaches_other_namespace_control"] is False)
        return figures
    finally:
        opal("down", "--ns", ns, env=env)


# -- running the scenarios -----------------------------------------------------------------

ORDER = ("traversal", "forged", "stalling", "bomb", "corrupt", "handoff", "acl", "full_disk", "double_up",
         "stalled_trainer", "replay", "web", "restarts", "trainer_restart")
assert set(ORDER) == set(SCENARIOS)


def sweep(token: str, folder: Path) -> list[int]:
    """Whatever still names the scenario's namespace is killed; its mounts are released."""
    left = processes_naming(token)
    for pid in left:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    unmount_all_under(str(folder))
    return left


def run_child(name: str, folder: Path, ns: str, args) -> None:
    """In the child: run one scenario, print its figures as one JSON line."""
    os.environ["OPAL_HOME"] = str(folder / "home")
    started = time.monotonic()
    try:
        figures = SCENARIOS[name](folder, ns, args)
    except Exception as exc:
        progress(traceback.format_exc())
        figures = {"error": f"{type(exc).__name__}: {exc}", "ok": False}
    figures["elapsed_s"] = round(time.monotonic() - started, 1)
    print(json.dumps(figures, default=str), flush=True)


def run_scenario(name: str, args, argv: list[str]) -> dict:
    folder = Path(tempfile.mkdtemp(prefix=f"{TMP_PREFIX}{name}-"))
    ns = f"{MARK}{name.replace('_', '')[:8]}{os.getpid() % 100000}"
    progress(f"{name}: ns {ns}, folder {folder}")
    child = subprocess.Popen([sys.executable, __file__, *argv, "--child", name, "--child-folder", str(folder),
                              "--child-ns", ns], stdout=subprocess.PIPE, cwd=REPO, start_new_session=True)
    try:
        out, _ = child.communicate(timeout=args.scenario_timeout)
        line = out.decode(errors="replace").strip().splitlines()[-1:] or [""]
        try:
            figures = json.loads(line[0])
        except ValueError:
            figures = {"error": f"the scenario exited with {child.returncode} and no figures", "ok": False}
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(child.pid, signal.SIGKILL)
        child.wait()
        figures = {"error": f"timed out after {args.scenario_timeout:g} s", "ok": False}
    finally:
        left = sweep(ns, folder)
        if left:
            figures_left = len(left)
            progress(f"{name}: killed {figures_left} processes left behind")
        shutil.rmtree(folder, ignore_errors=True)
    if left:
        figures["processes_left_by_scenario"] = len(left)
    progress(f"{name}: ok={figures.get('ok')} {figures.get('error') or ''}")
    return figures


def short(value) -> str:
    text = json.dumps(value, default=str)
    return text if len(text) <= 110 else text[:107] + "..."


def print_table(results: dict) -> None:
    print(f"{'scenario':16s} {'ok':5s} figures")
    for name, figures in results.items():
        rest = {k: v for k, v in figures.items() if k not in ("ok",)}
        first = True
        for key, value in rest.items():
            print(f"{name if first else '':16s} {str(figures.get('ok')) if first else '':5s} {key}: {short(value)}")
            first = False


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", action="store_true", help="print only one JSON object")
    parser.add_argument("--only", default=None, help=f"comma-separated scenarios: {','.join(ORDER)}")
    parser.add_argument("--quick", action="store_true", help="smaller counts and durations (a few minutes)")
    parser.add_argument("--stall-s", type=float, default=None, help="stalled trainer: SIGSTOP seconds (60; quick 15)")
    parser.add_argument("--cache-dir", type=Path, default=REPO / "runs" / "cache")
    parser.add_argument("--n-objects", type=int, default=3000, help="objects in the deployments' world (3000)")
    parser.add_argument("--scenario-timeout", type=float, default=900.0, help="seconds per scenario (900)")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--child-folder", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--child-ns", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    args.cache_dir = args.cache_dir.resolve()
    quick = args.quick
    args.stall_s = args.stall_s if args.stall_s is not None else (15.0 if quick else 60.0)
    args.window_s = 6.0 if quick else 10.0
    args.restart_watch_s = 30.0 if quick else 60.0  # restarts take ~10 s on a loaded 2-core machine
    args.gets = 1000 if quick else 10_000
    args.idle_connections = 100 if quick else 300
    args.idle_wait_s = 15.0 if quick else 30.0  # past the gateway's 10 s header timeout
    args.replay_runs = 3 if quick else 13
    args.disk_load_s = 10.0 if quick else 20.0
    args.recorder_rate = 200.0 if quick else 800.0
    args.demo_warmup_s = 2.0
    if args.child:
        run_child(args.child, args.child_folder, args.child_ns, args)
        return
    names = ORDER if args.only is None else tuple(n.strip() for n in args.only.split(",") if n.strip())
    unknown = [n for n in names if n not in SCENARIOS]
    if unknown:
        parser.error(f"unknown scenarios {unknown}; choose from {', '.join(ORDER)}")
    from services.worlds.context import world_and_features
    world_and_features(Settings(cache_dir=args.cache_dir, extractor="handcrafted", n_objects=args.n_objects),
                       progress=True)  # the features cached once, before the scenarios
    argv = [a for a in sys.argv[1:]]
    started = time.monotonic()
    results = {}
    for name in names:
        try:
            results[name] = run_scenario(name, args, argv)
        except Exception as exc:  # the bench's own failure on one scenario: reported, the others still run
            results[name] = {"error": f"bench: {type(exc).__name__}: {exc}", "ok": False}
    summary = {"scenarios": results, "all_ok": all(r.get("ok") for r in results.values()),
               "quick": quick, "elapsed_s": round(time.monotonic() - started, 1)}
    if not args.json:
        print_table(results)
    print(json.dumps(summary, default=str))


if __name__ == "__main__":
    main()
