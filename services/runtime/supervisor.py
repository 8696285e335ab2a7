"""Keeps one OS process per service running; restarts crashed ones with exponential backoff.

Never imports zenoh: it only starts (fork+exec, i.e. fresh interpreters) and watches
processes. `opal up` launches it detached; `opal down` sends it SIGTERM, and it stops
its children cleanly (SIGTERM, then SIGKILL after a grace period).

`opal swap` drives it through command files in `<registry>.control/` (no bus needed):
"standby" starts a second, standby instance of a service; "promote" makes that instance
the supervised one and retires the old one; "abort" stops a standby instance.
"""
from __future__ import annotations

import argparse
import contextlib
import errno
import fcntl
import ipaddress
import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from services.runtime.registry import SERVICES
from services.runtime.settings import Settings

MAX_BACKOFF_S = 30.0
HEALTHY_AFTER_S = 30.0  # a run this long resets the backoff
GRACE_S = 10.0


PROBE_BYTES = 64 * 1024  # written and removed at start: a disk this close to full cannot run a deployment


class RunDirUnusable(RuntimeError):
    """The run dir cannot be written: the one line a command prints instead of a traceback."""


def check_run_dir(run_dir: Path) -> None:
    """Create the run dir and write a probe file in it (what every service does at once: logs, labels,
    models); RunDirUnusable says why it cannot be used (read-only, no permission, full disk)."""
    probe = Path(run_dir) / f".write-probe-{os.getpid()}"
    try:
        probe.parent.mkdir(parents=True, exist_ok=True)
        with open(probe, "wb") as stream:
            stream.write(b"\0" * PROBE_BYTES)
            stream.flush()
            os.fsync(stream.fileno())
    except OSError as exc:
        reason = {errno.EROFS: "it is on a read-only file system", errno.EACCES: "permission denied",
                  errno.EPERM: "permission denied", errno.ENOSPC: "its disk is full",
                  errno.EDQUOT: "the disk quota is used up"}.get(exc.errno, exc.strerror or str(exc))
        raise RunDirUnusable(f"run dir {run_dir} cannot be written: {reason} (choose another --run-dir or "
                             f"free space)") from None
    finally:
        with contextlib.suppress(OSError):
            probe.unlink()


def opal_home() -> Path:
    return Path(os.environ.get("OPAL_HOME", Path.home() / ".opal"))


def registry_path(ns: str) -> Path:
    return opal_home() / "supervisors" / f"{ns}.json"


def control_dir(ns: str) -> Path:
    return opal_home() / "supervisors" / f"{ns}.control"


@contextlib.contextmanager
def locked(path: Path, waiting: str | None = None):
    """An exclusive flock on path, released when the block ends or the process dies (no stale locks)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if waiting:
                print(waiting, file=sys.stderr, flush=True)
            fcntl.flock(handle, fcntl.LOCK_EX)
        yield


def pid_alive(pid: int) -> bool:
    """True for a running process; an exited one not yet reaped (a zombie) counts as gone."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/status") as status:
            return not any(line.startswith("State:") and "Z" in line.split()[1] for line in status)
    except FileNotFoundError:
        return False


class AlreadySupervised(RuntimeError):
    pass


def hold_lock(path: Path, what: str):
    """An exclusive flock on path for the rest of this process's life (the open file is returned: keep
    it); AlreadySupervised names the holder when another process has it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle = open(path, "a+")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        holder = handle.read().strip() or "?"
        handle.close()
        raise AlreadySupervised(f"{what} already has a supervisor (pid {holder}; lock {path})") from None
    handle.truncate(0)
    handle.write(str(os.getpid()))
    handle.flush()
    return handle


def registries_lock():
    """Held while a registry is written or a new deployment picks its endpoint and run dir."""
    return locked(opal_home() / "supervisors" / ".lock")


def write_registry(settings: Settings, pid: int, children: dict, standby: dict) -> None:
    """$OPAL_HOME/supervisors/<ns>.json: how `opal status/chat/web/swap/down/ls` find the deployment
    (the caller holds registries_lock)."""
    _write_json(registry_path(settings.ns), {
        "pid": pid, "ns": settings.ns, "endpoint": settings.endpoint, "run_dir": str(settings.run_dir),
        "settings": settings.to_argv(), "children": children, "standby": standby})


def _write_json(path: Path, value: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(value, indent=2))
    os.replace(tmp, path)


def endpoint_host_port(endpoint: str) -> tuple[str, int]:
    host, port = endpoint.split("/", 1)[-1].rsplit(":", 1)
    return host.strip("[]"), int(port)


def is_loopback(endpoint: str) -> bool:
    host, _ = endpoint_host_port(endpoint)
    try:
        return host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def endpoint_in_use(endpoint: str) -> bool:
    host, port = endpoint_host_port(endpoint)
    with socket.socket() as probe:
        probe.settimeout(0.5)
        return probe.connect_ex((host, int(port))) == 0


# A stage handles one message at a time, beside the other services on the same cores: its OpenMP
# and BLAS pools get one thread. Pools of more spin between calls, and those spinning threads took
# the cores from the next stage's process (bench/bus_overhead.py: Zenoh p50 9.4 -> 5.9 ms a turn,
# the in-memory path 4.4 -> 4.0 ms). The trainer's fits keep every core; an environment that sets
# any of these chose for itself.
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
MANY_THREADS = ("trainer",)


def child_environment(name: str) -> dict[str, str]:
    chosen = name in MANY_THREADS or any(variable in os.environ for variable in ONE_THREAD)
    return dict(os.environ) if chosen else {**ONE_THREAD, **os.environ}


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    process: subprocess.Popen | None = None
    started: float = 0.0
    restarts: int = 0
    failures: int = 0  # consecutive short-lived runs
    restart_at: float = 0.0
    pending: tuple[str, ...] = ()  # options of a standby instance, the slot's own once it is promoted

    def start(self, extra: tuple[str, ...] = ()) -> subprocess.Popen:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "ab") as log_file:
            process = subprocess.Popen([*self.argv, *extra], stdout=log_file, stderr=subprocess.STDOUT,
                                       stdin=subprocess.DEVNULL, env=child_environment(self.name))
        if not extra:
            self.process, self.started = process, time.time()
        return process


class Retiring:
    """Processes told to stop (a swapped-out instance): SIGKILL if they outstay the grace period."""

    def __init__(self):
        self.processes: list[tuple[subprocess.Popen, float]] = []

    def add(self, process: subprocess.Popen) -> None:
        if process.poll() is None:
            process.terminate()
            self.processes.append((process, time.time() + GRACE_S))

    def poll(self) -> None:
        waiting = []
        for process, deadline in self.processes:
            if process.poll() is None:
                if time.time() > deadline:
                    process.kill()
                waiting.append((process, deadline))
        self.processes = [(p, d) for p, d in waiting if p.poll() is None]


def handle_commands(ns: str, children: list[Child], standby: dict[str, subprocess.Popen],
                    retiring: Retiring) -> bool:
    """Carry out `opal swap`'s command files; each gets a `.done` (or `.failed`) answer."""
    folder = control_dir(ns)
    changed = False
    for request in sorted(folder.glob("*.json")) if folder.is_dir() else []:
        try:
            command = json.loads(request.read_text())
            slot = next(c for c in children if c.name == command["service"])
            if command["op"] == "standby":
                if command["service"] in standby:
                    raise RuntimeError(f"a swap of {command['service']} is already under way")
                slot.pending = tuple(command.get("args", ()))  # e.g. another grounding backend
                standby[slot.name] = slot.start(("--standby", *slot.pending))
                answer = {"pid": standby[slot.name].pid}
            elif command["op"] == "promote":
                new = standby.pop(slot.name)
                if new.poll() is not None:
                    raise RuntimeError(f"the new {slot.name} instance exited with {new.returncode}")
                old, slot.process, slot.started = slot.process, new, time.time()
                slot.argv, slot.pending = [*slot.argv, *slot.pending], ()  # a restart keeps the new options
                if old is not None:
                    retiring.add(old)
                answer = {"pid": new.pid, "retired": old.pid if old else None}
            elif command["op"] == "abort":
                if slot.name in standby:
                    retiring.add(standby.pop(slot.name))
                slot.pending = ()
                answer = {}
            else:
                raise ValueError(f"unknown command {command['op']!r}")
            _write_json(request.with_suffix(".done"), answer)
        except (StopIteration, KeyError, ValueError, RuntimeError, json.JSONDecodeError) as exc:
            _write_json(request.with_suffix(".failed"), {"error": f"{type(exc).__name__}: {exc}"})
        request.unlink(missing_ok=True)
        changed = True
    return changed


def service_argv(name: str, settings: Settings) -> list[str]:
    if name == "router":  # it admits this namespace only (its ACL, the run dir's credentials)
        return [sys.executable, "-m", "services.runtime.router", *settings.to_argv(), "--exit-with-parent"]
    return [sys.executable, "-m", "services.cli", "run", name, *settings.to_argv(), "--exit-with-parent"]


def supervise(settings: Settings, names: list[str]) -> None:
    # one supervisor per namespace and per run dir, whoever starts it (held until this process ends)
    locks = [hold_lock(registry_path(settings.ns).with_suffix(".supervisor.lock"), f"ns {settings.ns}"),
             hold_lock(settings.run_dir / "supervisor.lock", f"run dir {settings.run_dir}")]
    stopping = False

    def request_stop(*_):
        nonlocal stopping
        stopping = True
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, request_stop)

    logs = settings.run_dir / "logs"
    children = [Child(n, service_argv(n, settings), logs / f"{n}.log") for n in names]
    # the CLI sets the endpoint only for a single-host (loopback) hub; the supervisor never parses json5
    if settings.endpoint and is_loopback(settings.endpoint) and not endpoint_in_use(settings.endpoint):
        children.insert(0, Child("router", service_argv("router", settings), logs / "router.log"))
    registry = registry_path(settings.ns)
    registry.parent.mkdir(parents=True, exist_ok=True)

    standby: dict[str, subprocess.Popen] = {}
    retiring = Retiring()

    def update_registry():
        with registries_lock():  # after `opal up` wrote the first entry
            write_registry(settings, os.getpid(),
                           {c.name: {"pid": c.process.pid if c.process else None, "restarts": c.restarts}
                            for c in children},
                           {name: {"pid": process.pid} for name, process in standby.items()})

    for child in children:
        child.start()
        if child.name == "router":
            time.sleep(0.3)  # let the hub bind before clients connect
    update_registry()
    while not stopping:
        time.sleep(0.1)
        changed = handle_commands(settings.ns, children, standby, retiring)
        retiring.poll()
        for child in children:
            if child.process is None:
                if time.time() >= child.restart_at:
                    child.start()
                    child.restarts += 1
                    changed = True
            elif child.process.poll() is not None:
                lived = time.time() - child.started
                child.failures = 0 if lived > HEALTHY_AFTER_S else child.failures + 1
                delay = min(MAX_BACKOFF_S, 0.5 * 2 ** max(0, child.failures - 1))
                print(f"{child.name} exited with {child.process.returncode} after {lived:.1f}s; "
                      f"restarting in {delay:.1f}s", flush=True)
                child.process = None
                child.restart_at = time.time() + delay
        if changed:
            update_registry()
    # stop services before the router so their sessions close cleanly
    services = [c.process for c in children if c.name != "router"] + list(standby.values()) + \
        [p for p, _ in retiring.processes]
    for group in (services, [c.process for c in children if c.name == "router"]):
        running = [p for p in group if p and p.poll() is None]
        for process in running:
            process.terminate()
        deadline = time.time() + GRACE_S
        for process in running:
            try:
                process.wait(timeout=max(0.1, deadline - time.time()))
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
    registry.unlink(missing_ok=True)
    for handle in locks:
        handle.close()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="opal-supervisor", description="Supervise opal services.")
    Settings.add_arguments(parser)
    parser.add_argument("--services", default=",".join(SERVICES))
    args = parser.parse_args(argv)
    settings = Settings.from_args(args)
    try:
        check_run_dir(settings.run_dir)
        supervise(settings, [s for s in args.services.split(",") if s])
    except (RunDirUnusable, AlreadySupervised) as exc:  # AlreadySupervised: a second `opal up` of the namespace or run dir
        print(f"opal-supervisor: {exc}", file=sys.stderr, flush=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
