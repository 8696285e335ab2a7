"""A deployment of its own for one run, and the ways the edges (the `opal` commands, the demo, the
experiments, the benchmarks) reach a deployment.

`deployment(...)` is what every run over the services does around its dialogs: bring up a
supervised deployment (its run dir checked, holding nothing an earlier run learned), wait until
its services are live, open a bus and an edge client, and stop every process it started when the
block ends, however it ends (an exception, Ctrl-C, or SIGTERM turned into KeyboardInterrupt).
`in_process_deployment(...)` is the same for the services in this process on one in-memory bus.
"""
from __future__ import annotations

import contextlib
import dataclasses
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import msgpack

from services.progress import progress_bar
from services.runtime.client import TRAINER_TIMEOUT_S, DialogClient
from services.runtime.config import local_hub_endpoint
from services.runtime.bus import Bus, InMemoryBus
from services.runtime.launch import (last_line, live_services, running_deployments, running_supervisor,
                                     start_in_process, start_supervisor, stop_supervisor, wait_live)
from services.runtime.registry import REQUIRED_SERVICES, SERVICES
from services.runtime.settings import Settings
from services.runtime.supervisor import check_run_dir, pid_alive
from services.runtime.zenoh_bus import BusUnreachable, ZenohBus


class NoServices(RuntimeError):
    """Nothing serves the namespace: the one line a command prints instead of waiting."""

    def __init__(self, ns: str, detail: str = ""):
        super().__init__(f"no opal services in namespace '{ns}'{detail} — {self._hint(ns)}")

    @staticmethod
    def _hint(ns: str) -> str:
        """What to do: start ns, or, when this host runs it or others, say so (a person who ran `opal up
        --ns mine` and then a command without --ns is told which namespaces there are)."""
        try:
            running = {state["ns"]: state for state in running_deployments()}
        except (OSError, ValueError, KeyError):
            running = {}
        if ns in running:  # its router refused or did not answer this command
            return f"yet its supervisor runs (pid {running[ns]['pid']}, {running[ns].get('endpoint')}): see `opal ls`"
        hint = f"start them with `opal up --ns {ns}`"
        if running:
            hint += f"; running here: {', '.join(sorted(running))} (choose one with --ns)"
        return hint


def edge_settings(args) -> Settings:
    """Settings from the options. Without --config and --endpoint the endpoint stays None: a new
    deployment then gets a free loopback port of its own (start_supervisor)."""
    settings = Settings.from_args(args)
    if settings.config is not None or settings.endpoint is not None:
        # single host: the loopback hub the supervisor starts; several hosts: the config's router
        settings.endpoint = local_hub_endpoint(settings.config, settings.endpoint) or settings.endpoint
    return settings


def experiment_settings(args, prefix: str, **changes) -> Settings:
    """The settings of an experiment's own deployment: a fresh namespace `<prefix>-<time>` unless --ns
    names one (nothing learned before leaks into the experiment), its run dir runs/<ns> unless
    --run-dir, and the barrier schedule (the trainer learns when a batch is over, as in-process)."""
    ns = f"{prefix}-{time.strftime('%Y%m%d-%H%M%S')}" if args.ns == "default" else args.ns
    return dataclasses.replace(edge_settings(args), ns=ns, run_dir=args.run_dir or Path("runs") / ns,
                               train_schedule="barrier", **changes)


def registry_settings(args) -> Settings:
    """The settings of the deployment running ns on this host (from its registry: endpoint, world, run
    dir); a --config or --endpoint of the command replaces the registry's way to its router. Without a
    registry, only a command naming a router (services on other hosts) has anywhere to go."""
    running = running_supervisor(args.ns)
    if running is None and args.config is None and args.endpoint is None:
        raise NoServices(args.ns)
    settings = Settings.from_argv(running["settings"]) if running else edge_settings(args)
    if running and (args.config or args.endpoint):
        settings.config = args.config or settings.config
        settings.endpoint = edge_settings(args).endpoint
    return settings


def edge_bus(settings: Settings, connect_timeout: float = 30.0, identity: str = "simulator") -> ZenohBus:
    return ZenohBus(settings.config, "client", settings.endpoint, connect_timeout, identity=identity)


def reach(settings: Settings, identity: str = "simulator") -> ZenohBus:
    """A bus to the deployment's router, or NoServices at once (a running router answers in milliseconds)."""
    try:
        return edge_bus(settings, 1.0, identity)
    except BusUnreachable as exc:
        raise NoServices(settings.ns, f" ({exc})") from None


def wait_services(bus, settings: Settings, timeout: float, services: tuple[str, ...] = REQUIRED_SERVICES) -> None:
    """Wait for a deployment that is warming up; fail at once when none runs (no live service, no supervisor)."""
    if not live_services(bus, settings.ns) and running_supervisor(settings.ns) is None:
        raise NoServices(settings.ns)
    wait_live(bus, settings.ns, services, timeout=timeout)


def health(bus, ns: str, timeout: float = 2.0) -> list[dict]:
    """Every live instance of ns with its health (what `opal status` lists)."""
    rows = []
    for name, instances in sorted(live_services(bus, ns).items()):
        for instance in instances:
            replies = bus.query(f"opal/{ns}/health/{name}/{instance}", timeout=timeout)
            answer = msgpack.unpackb(replies[0][1]) if replies else {}
            rows.append({"service": name, "instance": instance, "pid": answer.get("pid"),
                         "uptime_s": answer.get("uptime_s"), "models": answer.get("models", {}),
                         **{k: v for k, v in answer.items() if k not in ("service", "instance", "pid", "uptime_s",
                                                                         "models")}})
    return rows


def refuse_learned_state(directories: list[Path]) -> None:
    """A run's agents start from nothing: a directory where a trainer left labels or models would have
    its services start from them (and the results would measure an earlier run's learning too)."""
    found = [path for directory in directories for path in (Path(directory) / "labels.sqlite",
                                                            Path(directory) / "models") if path.exists()]
    if found:
        raise RuntimeError(f"{found[0]} is an earlier run's (labels or models the trainer would start from); "
                           f"remove {found[0].parent} or give another --run-dir")


def _supervised_bus(settings: Settings, supervisor_pid: int, timeout: float) -> ZenohBus:
    """A bus to the router a new supervisor is starting; the supervisor's own last word if it exits first
    (another supervisor holds the namespace or the run dir)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return edge_bus(settings, 1.0)
        except BusUnreachable:
            if not pid_alive(supervisor_pid):
                said = last_line(settings.run_dir / "supervisor.log")
                raise RuntimeError(said.removeprefix("opal-supervisor: ") if said.startswith("opal-supervisor: ")
                                   else "the supervisor exited; see its log") from None
            if time.monotonic() > deadline:
                raise


def start(settings: Settings, timeout: float, services: tuple[str, ...] = SERVICES,
          warm: Callable[[Settings], None] | None = None) -> tuple[int, ZenohBus, dict[str, list[str]]]:
    """Start a supervised deployment on an endpoint of its own (unless the settings name a config or
    endpoint) and wait until its services are live; its supervisor's pid, a bus to it and the live
    instances. `warm(settings)` runs first (e.g. cache the world's features, so that the services
    start warm). If its services do not come up, or Ctrl-C comes first, what was started is stopped."""
    check_run_dir(settings.run_dir)  # one line (RunDirUnusable), not a traceback of a service
    if warm is not None:
        warm(settings)
    pid = start_supervisor(settings, services)
    try:
        bus = _supervised_bus(settings, pid, timeout)
        try:
            with progress_bar(total=len(services), desc="services live", unit="services") as bar:
                live = wait_live(bus, settings.ns, services, timeout=timeout, supervisor_pid=pid,
                                 on_live=lambda count: bar.update(count - bar.n),
                                 supervisor_log=settings.run_dir / "supervisor.log")
        except BaseException:
            bus.close()
            raise
    except BaseException:
        stop_supervisor(settings.ns)
        raise
    return pid, bus, live


@dataclasses.dataclass
class Running:
    """A deployment in use: its settings, a bus to it, an edge client on that bus, and the pid of its
    supervisor (None when attached to one that runs anyway)."""

    settings: Settings
    bus: Bus
    client: DialogClient
    supervisor: int | None


@contextlib.contextmanager
def in_process_deployment(settings: Settings, services: tuple[str, ...] = SERVICES) -> Iterator[Running]:
    """The services in this process on one in-memory bus, and a client on it, for the block: the
    in-process path of the demo, the tests and the benchmarks (the same service code as over Zenoh)."""
    bus = InMemoryBus()
    started = start_in_process(bus, settings, services)
    client = DialogClient(bus, settings.ns)
    try:
        yield Running(settings, bus, client, None)
    finally:
        client.shutdown()
        for service in started:
            service.stop()


@contextlib.contextmanager
def deployment(settings: Settings, services: tuple[str, ...] = SERVICES, timeout: float = 180.0,
               trainer_timeout: float = TRAINER_TIMEOUT_S, warm: Callable[[Settings], None] | None = None,
               fresh: bool = True, attach: bool = False,
               skills: str | None = None) -> Iterator[Running]:
    """A deployment of its own for the block (see `start`, also for `warm`), stopped
    when the block ends.

    skills: the dialog kinds its services serve (--skills; default: the settings').
    fresh=False: the run dir may hold labels or models (a benchmark seeds them on purpose).
    attach=True: the services already running in settings.ns (their settings from its registry),
    waited for but neither started nor stopped."""
    if skills is not None:
        settings = dataclasses.replace(settings, skills=skills)
    if attach:
        supervisor, bus = None, edge_bus(settings)
        try:
            wait_live(bus, settings.ns, timeout=timeout)
        except BaseException:
            bus.close()
            raise
    else:
        if fresh:
            refuse_learned_state([settings.run_dir])
        supervisor, bus, _ = start(settings, timeout, services, warm)
    try:
        client = DialogClient(bus, settings.ns, trainer_timeout=trainer_timeout)
        try:
            yield Running(settings, bus, client, supervisor)
        finally:
            client.shutdown()
    finally:
        bus.close()
        if supervisor is not None:
            print(f"stopping ns {settings.ns}", file=sys.stderr, flush=True)
            stop_supervisor(settings.ns)
