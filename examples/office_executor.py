"""An example executor: acts out opal's executed command goals in a simulated office, and fails on request.

    python examples/office_executor.py --ns NS [--fail kitchen,coffee] [--reason TEXT] [--delay S]

It joins the deployment of NS on this machine as the `executor` identity, with the credentials in the
deployment's run dir, like every opal process. It declares its liveliness token under
`opal/<ns>/alive/executor/`, so the chat knows an executor is there. Then it answers each `Action` on
`opal/<ns>/actions/<session>` with an `ActionResult` on `.../result`:

- failure, with `--reason`, when the goal names an entity of `--fail`;
- failure when the goal names something the office does not have;
- success otherwise.

A robot's executor has the same shape: replace `act` with your action server's call. Ctrl-C or
SIGTERM stops it.
"""
from __future__ import annotations

import argparse
import os
import queue
import signal
import socket
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from schemas.codec import DecodeError, decode_envelope, encode  # noqa: E402
from schemas.messages import Action, ActionResult  # noqa: E402
from services.runtime.deployment import edge_bus  # noqa: E402
from services.runtime.launch import running_supervisor  # noqa: E402
from services.runtime.settings import Settings  # noqa: E402
from services.worlds.context import office_world  # noqa: E402


def act(action: Action, office, failing: set[str], reason: str) -> tuple[bool, str]:
    """(success, why not): what the simulated robot managed."""
    unknown = [v for v in action.args.values() if v not in office.places and v not in office.items
               and v not in office.people]
    if unknown:
        return False, f"there is no {unknown[0]} in this building"
    blocked = [v for v in action.args.values() if v in failing]
    return (False, reason) if blocked else (True, "")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ns", default=os.environ.get("OPAL_NS", "default"), help="the deployment's namespace")
    parser.add_argument("--fail", default="", help="entities whose goals fail, e.g. kitchen,coffee")
    parser.add_argument("--reason", default="the way is blocked", help="what a failure says")
    parser.add_argument("--delay", type=float, default=0.2, help="seconds an action takes (default: 0.2)")
    args = parser.parse_args()
    running = running_supervisor(args.ns)
    if running is None:
        print(f"office_executor: no opal deployment of ns {args.ns!r} runs here (opal up --ns {args.ns})",
              file=sys.stderr)
        return 2
    settings = Settings.from_argv(running["settings"])
    office, failing = office_world(settings), {v for v in args.fail.split(",") if v}
    instance = f"{socket.gethostname()}-{os.getpid()}"
    stop = False

    def stopping(*_):
        nonlocal stop
        stop = True
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, stopping)
    actions: queue.SimpleQueue = queue.SimpleQueue()
    with edge_bus(settings, identity="executor") as bus:
        bus.subscribe(f"opal/{args.ns}/actions/*", lambda key, payload: actions.put(payload))
        bus.declare_liveliness(f"opal/{args.ns}/alive/executor/{instance}")
        print(f"office_executor {instance}: acting for ns {args.ns}", flush=True)
        while not stop:
            try:
                payload = actions.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                action = decode_envelope(payload).message
            except DecodeError as exc:
                print(f"office_executor: refused a message: {exc}", file=sys.stderr, flush=True)
                continue
            if not isinstance(action, Action):
                continue
            time.sleep(args.delay)
            success, why = act(action, office, failing, args.reason)
            result = ActionResult(session=action.session, success=success, reason=why, executor=instance)
            bus.publish(result.key(args.ns), encode(result))
            print(f"office_executor: {action.action} {action.args}: {'done' if success else why}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
