"""Starting, finding and stopping a supervised deployment (used by `opal up/down/demo`).

The supervisor is started as a fresh interpreter (spawn semantics) before this process
opens any Zenoh session, so nothing is ever forked after zenoh was used.
"""
from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from services.runtime import credentials
from services.runtime.bus import Bus
from services.runtime.registry import REQUIRED_SERVICES, SERVICES, service_class
from services.runtime.settings import Settings
from services.runtime.supervisor import (GRACE_S, endpoint_in_use, is_loopback, locked, opal_home, pid_alive,
                                         registries_lock, registry_path, write_registry)

FIRST_PORT = 7447  # Zenoh's usual port: the first deployment of a machine gets it


def free_port() -> int:
    """A TCP port nothing listens on at 127.0.0.1 now (tests and benchmarks isolate runs by port)."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def running_supervisor(ns: str) -> dict | None:
    """The registry of a live supervisor for ns, or None (a stale registry is removed)."""
    path = registry_path(ns)
    try:
        state = json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None
    if not pid_alive(state["pid"]):
        path.unlink(missing_ok=True)
        return None
    return state


def running_deployments() -> list[dict]:
    """The registries of every live supervisor of $OPAL_HOME, by namespace."""
    folder = opal_home() / "supervisors"
    found = (running_supervisor(path.stem) for path in sorted(folder.glob("*.json"))) if folder.is_dir() else ()
    return [state for state in found if state]


def starting_lock(ns: str):
    """Held by the command that brings ns up, from the check that nothing runs until its services
    are live: a second `opal up --ns X` waits, then finds X running instead of starting a twin."""
    return locked(opal_home() / "supervisors" / f"{ns}.lock", f"another command is starting ns {ns}; waiting for it")


def _free_loopback_endpoint(taken: set[str]) -> str:
    """The first free port from FIRST_PORT up that no deployment of $OPAL_HOME has chosen:
    each deployment gets its own router, so none rides on (or is stranded by) another one's."""
    for port in [FIRST_PORT, *range(FIRST_PORT + 2, FIRST_PORT + 100)]:  # 7448: deploy/tls's router
        endpoint = f"tcp/127.0.0.1:{port}"
        if endpoint in taken:
            continue
        with socket.socket() as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the router binds: TIME_WAIT is free
            try:
                probe.bind(("127.0.0.1", port))
            except OSError:
                continue
        return endpoint
    return f"tcp/127.0.0.1:{free_port()}"


def start_supervisor(settings: Settings, services: tuple[str, ...] = SERVICES) -> int:
    """Start the supervisor of settings.ns and write its first registry entry (pid, endpoint, run dir)
    at once, so that the next command finds it. Settings naming neither config nor endpoint get a
    free loopback endpoint of their own (settings.endpoint is set).

    A deployment that runs its own loopback hub gets new bus credentials in its run dir, and its
    router admits only them, each identity to what services/runtime/acl.py grants it in settings.ns:
    so another namespace cannot ride on that router."""
    with registries_lock():  # one chooser of endpoints and run dirs at a time; the supervisor waits to write
        others = running_deployments()
        for state in others:
            if state["ns"] == settings.ns:
                raise RuntimeError(f"ns {settings.ns} is already running (supervisor pid {state['pid']})")
            if Path(state["run_dir"]).resolve() == settings.run_dir.resolve():
                raise RuntimeError(f"run dir {settings.run_dir} is in use by ns {state['ns']} (supervisor pid "
                                   f"{state['pid']}); choose another --run-dir")
            if settings.endpoint and is_loopback(settings.endpoint) and state.get("endpoint") == settings.endpoint:
                raise RuntimeError(f"{settings.endpoint} is the router of ns {state['ns']}, which admits only that "
                                   f"namespace; choose another --endpoint (or none: a free one is picked)")
        if settings.config is None and settings.endpoint is None:
            settings.endpoint = _free_loopback_endpoint({state.get("endpoint") for state in others})
        # absolute, so that commands run from another directory find the same run dir and features
        settings.run_dir, settings.cache_dir = settings.run_dir.resolve(), Path(settings.cache_dir).resolve()
        settings.run_dir.mkdir(parents=True, exist_ok=True)
        if settings.endpoint and is_loopback(settings.endpoint) and not endpoint_in_use(settings.endpoint):
            credentials.generate(settings.run_dir)  # the supervisor starts this deployment's own router
        log = open(settings.run_dir / "supervisor.log", "ab")
        process = subprocess.Popen([sys.executable, "-m", "services.runtime.supervisor", *settings.to_argv(),
                                    "--services", ",".join(services)],
                                   stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                   start_new_session=True)  # outlives the command; a Ctrl-C reaches the command only
        log.close()
        write_registry(settings, process.pid, {}, {})
    return process.pid


def live_services(bus: Bus, ns: str) -> dict[str, list[str]]:
    """service -> instances, from liveliness tokens opal/<ns>/alive/<service>/<instance>."""
    live: dict[str, list[str]] = {}
    for key in bus.alive(f"opal/{ns}/alive/**"):
        parts = key.split("/")
        if len(parts) == 5:
            live.setdefault(parts[3], []).append(parts[4])
    return live


def wait_live(bus: Bus, ns: str, services: tuple[str, ...] = REQUIRED_SERVICES, timeout: float = 180.0,
              supervisor_pid: int | None = None, on_live=None, supervisor_log: Path | None = None
              ) -> dict[str, list[str]]:
    """Until every service is live; on_live(count) hears how many are so far (a progress bar)."""
    deadline = time.time() + timeout
    while True:
        live = live_services(bus, ns)
        missing = [s for s in services if s not in live]
        if on_live:
            on_live(len(services) - len(missing))
        if not missing:
            return live
        if supervisor_pid is not None and not pid_alive(supervisor_pid):
            said = last_line(supervisor_log) if supervisor_log else ""
            if said.startswith("opal-supervisor: "):  # it said why (another supervisor has the namespace)
                raise RuntimeError(said.removeprefix("opal-supervisor: "))
            raise RuntimeError(f"the supervisor exited; see its log (services missing: {missing})")
        if time.time() > deadline:
            raise TimeoutError(f"services not live after {timeout:.0f}s: {missing}")
        time.sleep(0.2)


def last_line(path: Path) -> str:
    try:
        lines = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return lines[-1] if lines else ""


def _ours(pid: int | None, ns: str) -> bool:
    """pid still runs one of ns's opal processes (not a reused pid)."""
    try:
        cmdline = open(f"/proc/{pid}/cmdline", "rb").read().split(b"\0")
    except (OSError, TypeError):
        return False
    return pid_alive(pid) and any(arg.startswith(b"services.") for arg in cmdline) and ns.encode() in cmdline


def _terminate(pids: list[int], timeout: float) -> None:
    """SIGTERM, then SIGKILL what outlives timeout; returns once every one is gone."""
    for pid in pids:
        with contextlib.suppress(ProcessLookupError):  # it may have just exited
            os.kill(pid, signal.SIGTERM)
    deadline = time.time() + timeout
    while any(pid_alive(pid) for pid in pids):
        for pid in pids:
            try:  # reap it if it is our child (opal demo)
                os.waitpid(pid, os.WNOHANG)
            except ChildProcessError:
                pass
            if time.time() > deadline and pid_alive(pid):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
        time.sleep(0.1)


def _cmdlines() -> dict[int, list[str]]:
    found = {}
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                found[int(proc.name)] = (proc / "cmdline").read_bytes().decode(errors="replace").split("\0")
            except OSError:
                continue
    return found


def _has(argv: list[str], option: str, value: str) -> bool:
    return any(a == option and b == value for a, b in zip(argv, argv[1:]))


def _strays(ns: str, run_dir: str) -> list[int]:
    """Processes of ns (its run dir) the registry did not name: a supervisor, services or standbys
    started while the registry was being rewritten."""
    found = []
    for pid, argv in _cmdlines().items():
        ours = "services.runtime.supervisor" in argv or "services.runtime.router" in argv or \
            argv[2:4] == ["services.cli", "run"]
        if ours and pid != os.getpid() and _has(argv, "--ns", ns) and _has(argv, "--run-dir", run_dir) \
                and _same_home(pid) and pid_alive(pid):
            found.append(pid)
    return found


def _same_home(pid: int) -> bool:
    """pid runs with this $OPAL_HOME (another home's deployment of the same ns is not ours to stop)."""
    try:
        environ = open(f"/proc/{pid}/environ", "rb").read().split(b"\0")
    except OSError:
        return False
    home = next((item.split(b"=", 1)[1].decode(errors="replace") for item in environ if item.startswith(b"OPAL_HOME=")),
                None)
    return Path(home or Path.home() / ".opal") == opal_home()


def stop_supervisor(ns: str, timeout: float = 30.0) -> list[str]:
    """Stop ns's supervisor (it stops its services cleanly), then whatever of ns it left running (it
    was killed, or stuck, or a process was not yet in the registry), and wait until all of them are
    gone; only then is the registry removed. Returns the names of the processes that were running
    (empty: nothing to stop)."""
    try:
        recorded = json.loads(registry_path(ns).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return []
    pids = {"supervisor": recorded["pid"], **{name: child.get("pid") for name, child in recorded["children"].items()},
            **{f"{name} (standby)": child.get("pid") for name, child in recorded.get("standby", {}).items()}}
    running = {name: pid for name, pid in pids.items() if _ours(pid, ns)}
    if "supervisor" in running:
        _terminate([running["supervisor"]], timeout)
    _terminate([pid for name, pid in running.items() if name != "supervisor" and pid_alive(pid)], GRACE_S)
    strays = _strays(ns, recorded["run_dir"])
    _terminate(strays, GRACE_S)
    registry_path(ns).unlink(missing_ok=True)
    return list(running) + [f"unregistered pid {pid}" for pid in strays]


def start_in_process(bus: Bus, settings: Settings, services: tuple[str, ...] = SERVICES) -> list:
    """Every service in this process on one bus (the in-memory path of tests and benchmarks)."""
    started = []
    for name in services:
        service = service_class(name)(bus, settings, instance=f"{name}-inproc")
        service.start()
        started.append(service)
    return started
