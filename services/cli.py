"""The `opal` command."""
from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path

from services.runtime.service import Settings
from services.runtime.supervisor import SERVICES

SERVICE_CLASSES = {
    "recorder": "services.recorder.service:RecorderService",
    "nlu": "services.nlu.service:NluService",
    "grounding": "services.grounding.service:GroundingService",
    "selection": "services.selection.service:SelectionService",
    "policy": "services.policy.service:PolicyService",
    "trainer": "services.trainer.service:TrainerService",
}


def service_class(name: str):
    module, cls = SERVICE_CLASSES[name].split(":")
    return getattr(importlib.import_module(module), cls)


def _settings(args) -> Settings:
    from services.runtime.config import listen_endpoint
    settings = Settings.from_args(args)
    settings.endpoint = listen_endpoint(settings.config, settings.endpoint)  # the supervisor never parses json5
    return settings


def _bus(settings: Settings, connect_timeout: float = 30.0):
    from services.runtime.zenoh_bus import ZenohBus
    return ZenohBus(settings.config, "client", settings.endpoint, connect_timeout)


def cmd_run(args) -> int:
    from services.runtime.service import run_service
    run_service(service_class(args.service), args.rest)
    return 0


def _cache_features(settings: Settings) -> None:
    from services.worlds.context import world_and_features
    print(f"world {settings.world}: {settings.n_objects} objects, seed {settings.seed}, "
          f"{settings.extractor} features (cached in {settings.cache_dir})", file=sys.stderr)
    world_and_features(settings, progress=True)


def bring_up(settings: Settings, timeout: float, services: tuple[str, ...] = SERVICES) -> tuple[int, dict]:
    """Start a supervised deployment (features cached first, so services start warm)."""
    from services.runtime.launch import start_supervisor, wait_live
    _cache_features(settings)
    pid = start_supervisor(settings, services)
    with _bus(settings) as bus:
        live = wait_live(bus, settings.ns, services, timeout=timeout, supervisor_pid=pid)
    return pid, live


def _service_list(text: str) -> tuple[str, ...]:
    names = tuple(n for n in text.split(",") if n)
    unknown = [n for n in names if n not in SERVICE_CLASSES]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown services {unknown}; choose from {', '.join(SERVICES)}")
    return names


def cmd_up(args) -> int:
    from services.runtime.launch import running_supervisor
    settings = _settings(args)
    running = running_supervisor(settings.ns)
    if running:
        print(f"ns {settings.ns} is already up (supervisor pid {running['pid']})")
        return 0
    pid, live = bring_up(settings, args.timeout, args.services)
    print(f"ns {settings.ns} up: supervisor pid {pid}; run dir {settings.run_dir}")
    for name, instances in sorted(live.items()):
        print(f"  {name:10s} {', '.join(instances)}")
    return 0


def status(settings: Settings, timeout: float = 2.0) -> list[dict]:
    import msgpack

    from services.runtime.launch import live_services
    rows = []
    with _bus(settings, connect_timeout=timeout) as bus:
        for name, instances in sorted(live_services(bus, settings.ns).items()):
            for instance in instances:
                replies = bus.query(f"opal/{settings.ns}/health/{name}/{instance}", timeout=timeout)
                health = msgpack.unpackb(replies[0][1]) if replies else {}
                rows.append({"service": name, "instance": instance, "pid": health.get("pid"),
                             "uptime_s": health.get("uptime_s"), "models": health.get("models", {}),
                             **{k: v for k, v in health.items() if k not in ("service", "instance", "pid", "uptime_s", "models")}})
    return rows


def cmd_status(args) -> int:
    rows = status(_settings(args))
    if args.json:
        print(json.dumps({"services": rows}))
        return 0
    if not rows:
        print(f"no live services in ns {args.ns}")
        return 1
    print(f"{'service':10s} {'instance':24s} {'pid':>7s} {'uptime_s':>9s} {'handled':>8s} {'errors':>6s}  models")
    for row in rows:
        models = ", ".join(f"{k}@{v}" for k, v in row["models"].items()) or "-"
        print(f"{row['service']:10s} {row['instance']:24s} {row['pid'] or '?':>7} {row['uptime_s'] or 0:>9.1f} "
              f"{row.get('handled', 0):>8} {row.get('errors', 0):>6}  {models}")
    return 0


def cmd_down(args) -> int:
    from services.runtime.launch import stop_supervisor
    if stop_supervisor(args.ns, timeout=args.timeout):
        print(f"ns {args.ns} stopped")
        return 0
    print(f"no supervisor running for ns {args.ns}")
    return 1


def cmd_log_info(args) -> int:
    from replay.reader import log_info
    info = log_info(args.files)
    if args.json:
        print(json.dumps({k: info[k] for k in ("messages", "channels", "start_ns", "end_ns")}))
        return 0
    print(f"{info['messages']} messages in {len(info['files'])} file(s)")
    if info["start_ns"] is not None:
        print(f"time range: {info['start_ns']} .. {info['end_ns']} ns ({(info['end_ns'] - info['start_ns']) / 1e9:.3f} s)")
    for topic, count in info["channels"].items():
        print(f"  {topic:16s} {count}")
    return 0


def cmd_demo(args) -> int:
    from services.simulator.demo import run_demo
    return run_demo(args)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="opal", description="opal: a dialog system that learns while it works.")
    sub = parser.add_subparsers(dest="command", required=True)

    up = sub.add_parser("up", help="start every service as its own process under a supervisor")
    Settings.add_arguments(up)
    up.add_argument("--timeout", type=float, default=180.0, help="seconds to wait for all services to be live")
    up.add_argument("--services", type=_service_list, default=SERVICES,
                    help=f"comma-separated services to run here (default: {','.join(SERVICES)})")
    up.set_defaults(func=cmd_up)

    st = sub.add_parser("status", help="list live services (from liveliness) with their health")
    Settings.add_arguments(st)
    st.add_argument("--json", action="store_true", help="machine-readable output")
    st.set_defaults(func=cmd_status)

    down = sub.add_parser("down", help="stop the services of a namespace cleanly")
    down.add_argument("--ns", default="default", help="key namespace (default: default)")
    down.add_argument("--timeout", type=float, default=30.0)
    down.set_defaults(func=cmd_down)

    run = sub.add_parser("run", help="run one service in the foreground (what the supervisor starts)",
                         description="Run one service in the foreground; `opal run SERVICE --help` lists its options.")
    run.add_argument("service", choices=sorted(SERVICE_CLASSES))
    run.add_argument("rest", nargs=argparse.REMAINDER, help="service options (see opal run SERVICE --help)")
    run.set_defaults(func=cmd_run)

    log = sub.add_parser("log", help="inspect MCAP logs")
    log_sub = log.add_subparsers(dest="log_command", required=True)
    info = log_sub.add_parser("info", help="messages per channel and time range")
    info.add_argument("files", nargs="+", help="MCAP files or directories of them")
    info.add_argument("--json", action="store_true")
    info.set_defaults(func=cmd_log_info)

    demo = sub.add_parser("demo", help="run the chapter 4 experiment over Zenoh and print the Table 4.1 analogue")
    Settings.add_arguments(demo)
    demo.add_argument("--quick", action="store_true", help="a small version (fewer dialogs)")
    demo.add_argument("--json", type=Path, default=None, help="also write results.json here")
    demo.add_argument("--rounds", type=int, default=3)
    demo.add_argument("--dialogs", type=int, default=None, help="dialogs per agent per round (default 80; quick 12)")
    demo.add_argument("--batch-size", type=int, default=1,
                      help="dialogs run together between retrains (default: 1, retrain after every dialog)")
    demo.add_argument("--timeout", type=float, default=180.0, help="seconds to wait for services")
    demo.set_defaults(func=cmd_demo)

    args = parser.parse_args(argv)
    from services.runtime.zenoh_bus import BusUnreachable
    try:
        return args.func(args)
    except (BusUnreachable, TimeoutError, FileNotFoundError, RuntimeError) as exc:
        print(f"opal {args.command}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
