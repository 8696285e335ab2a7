"""Starting, finding and stopping a supervised deployment (used by `opal up/down/demo`).

The supervisor is started as a fresh interpreter (spawn semantics) before this process
opens any Zenoh session, so nothing is ever forked after zenoh was used.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

from services.runtime.bus import Bus
from services.runtime.service import Settings
from services.runtime.supervisor import SERVICES, registry_path


def free_port() -> int:
    """A TCP port nothing listens on at 127.0.0.1 now (tests and benchmarks isolate runs by port)."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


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


def start_supervisor(settings: Settings, services: tuple[str, ...] = SERVICES) -> int:
    settings.run_dir.mkdir(parents=True, exist_ok=True)
    log = open(settings.run_dir / "supervisor.log", "ab")
    process = subprocess.Popen([sys.executable, "-m", "services.runtime.supervisor", *settings.to_argv(),
                                "--services", ",".join(services)],
                               stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                               start_new_session=True)  # outlives the command that started it
    log.close()
    return process.pid


def live_services(bus: Bus, ns: str) -> dict[str, list[str]]:
    """service -> instances, from liveliness tokens opal/<ns>/alive/<service>/<instance>."""
    live: dict[str, list[str]] = {}
    for key in bus.alive(f"opal/{ns}/alive/**"):
        parts = key.split("/")
        if len(parts) == 5:
            live.setdefault(parts[3], []).append(parts[4])
    return live


def wait_live(bus: Bus, ns: str, services: tuple[str, ...] = SERVICES, timeout: float = 180.0,
              supervisor_pid: int | None = None) -> dict[str, list[str]]:
    deadline = time.time() + timeout
    while True:
        live = live_services(bus, ns)
        missing = [s for s in services if s not in live]
        if not missing:
            return live
        if supervisor_pid is not None and not pid_alive(supervisor_pid):
            raise RuntimeError(f"the supervisor exited; see its log (services missing: {missing})")
        if time.time() > deadline:
            raise TimeoutError(f"services not live after {timeout:.0f}s: {missing}")
        time.sleep(0.2)


def _stop_orphans(state: dict) -> bool:
    """The supervisor died without stopping its services (e.g. SIGKILL): stop them directly."""
    stopped = False
    for child in state.get("children", {}).values():
        pid = child.get("pid")
        try:
            cmdline = open(f"/proc/{pid}/cmdline", "rb").read()
        except (OSError, TypeError):
            continue
        if b"services." in cmdline and state["ns"].encode() in cmdline:  # still ours, not a reused pid
            os.kill(pid, signal.SIGTERM)
            stopped = True
    return stopped


def stop_supervisor(ns: str, timeout: float = 30.0) -> bool:
    """SIGTERM the supervisor of ns and wait for it; False if nothing was running."""
    try:
        recorded = json.loads(registry_path(ns).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        recorded = None
    state = running_supervisor(ns)
    if state is None:
        return bool(recorded) and _stop_orphans(recorded)
    os.kill(state["pid"], signal.SIGTERM)
    deadline = time.time() + timeout
    while pid_alive(state["pid"]) and time.time() < deadline:
        try:  # reap it if it is our child (opal demo)
            os.waitpid(state["pid"], os.WNOHANG)
        except ChildProcessError:
            pass
        time.sleep(0.1)
    if pid_alive(state["pid"]):
        raise TimeoutError(f"supervisor {state['pid']} of ns {ns} did not stop within {timeout:.0f}s")
    _stop_orphans(state)  # anything it could not stop
    return True


def start_in_process(bus: Bus, settings: Settings, services: tuple[str, ...] = SERVICES) -> list:
    """Every service in this process on one bus (the in-memory path of tests and benchmarks)."""
    from services.cli import service_class
    started = []
    for name in services:
        service = service_class(name)(bus, settings, instance=f"{name}-inproc")
        service.start()
        started.append(service)
    return started
