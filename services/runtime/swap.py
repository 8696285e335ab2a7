"""Live swap of one service, make-before-break (`opal swap SERVICE`).

1. The supervisor starts a second instance with --standby (and any new options, e.g. another
   grounding backend): it loads its models, subscribes and announces liveliness, but
   handles nothing.
2. Once it is live (which means warm), a Handoff names a time T a margin ahead: every
   instance sees every publication, and each message goes to exactly one of them by its
   publish time (old: before T, new: from T on), so no turn is lost or handled twice.
   Both instances must acknowledge the handoff (health) before T.
3. After T, when the old instance has drained what it received before T, the supervisor
   promotes the new instance and retires the old one (SIGTERM, which drains and closes).
"""
from __future__ import annotations

import json
import time
import uuid

import msgpack

from schemas.codec import encode
from schemas.messages import Handoff
from services.runtime.bus import Bus
from services.runtime.launch import live_services, running_supervisor
from services.runtime.supervisor import control_dir, pid_alive


class SwapError(RuntimeError):
    pass


def supervisor_command(ns: str, command: dict, timeout: float = 15.0) -> dict:
    """Hand a command file to the supervisor of ns and wait for its answer."""
    folder = control_dir(ns)
    folder.mkdir(parents=True, exist_ok=True)
    name = f"{time.time_ns()}-{uuid.uuid4().hex[:8]}"
    tmp = folder / f"{name}.tmp"
    tmp.write_text(json.dumps(command))
    tmp.rename(folder / f"{name}.json")
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for suffix, failed in ((".done", False), (".failed", True)):
            answer = folder / f"{name}{suffix}"
            if answer.exists():
                result = json.loads(answer.read_text())
                answer.unlink()
                if failed:
                    raise SwapError(f"supervisor refused {command['op']}: {result['error']}")
                return result
        time.sleep(0.05)
    raise SwapError(f"the supervisor of ns {ns} did not answer {command['op']} within {timeout:.0f}s")


def healths(bus: Bus, ns: str, service: str) -> dict[str, dict]:
    """instance -> health, for every live instance of service."""
    found = {}
    for instance in live_services(bus, ns).get(service, []):
        replies = bus.query(f"opal/{ns}/health/{service}/{instance}", timeout=2.0)
        if replies:
            found[instance] = msgpack.unpackb(replies[0][1])
    return found


def _wait(condition, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.05)
    raise SwapError(f"timed out after {timeout:.0f}s waiting for {what}")


def swap(bus: Bus, ns: str, service: str, timeout: float = 120.0, margin_s: float = 1.0,
         args: tuple[str, ...] = ()) -> dict:
    """args: options the new instance runs with on top of the deployment's (and keeps after
    a restart), e.g. ("--grounding-backend", "embedding")."""
    registry = running_supervisor(ns)
    if registry is None:
        raise SwapError(f"no supervisor runs ns {ns}: start it with `opal up --ns {ns}`")
    if service not in registry["children"]:
        raise SwapError(f"ns {ns} does not run {service} (it runs {', '.join(registry['children'])})")
    old_pid = registry["children"][service]["pid"]
    by_pid = lambda pid: next((i for i, h in healths(bus, ns, service).items() if h["pid"] == pid), None)
    old = _wait(lambda: by_pid(old_pid), 30, f"the running {service} (pid {old_pid})")
    new_pid = supervisor_command(ns, {"op": "standby", "service": service, "args": list(args)})["pid"]
    try:
        new = _wait(lambda: by_pid(new_pid), timeout, f"the new {service} (pid {new_pid}) to be live and warm")
        at_ns = time.time_ns() + int(margin_s * 1e9)
        handoff = Handoff(service=service, old_instance=old, new_instance=new, at_ns=at_ns)
        bus.publish(handoff.key(ns), encode(handoff))

        def acknowledged() -> bool:
            current = healths(bus, ns, service)
            return (current.get(old, {}).get("active_until_ns") == at_ns
                    and current.get(new, {}).get("active_from_ns") == at_ns)
        _wait(acknowledged, margin_s * 0.8, "both instances to acknowledge the handoff before its time")
    except BaseException:
        supervisor_command(ns, {"op": "abort", "service": service})
        raise
    time.sleep(max(0.0, (at_ns - time.time_ns()) / 1e9) + 0.2)
    _wait(lambda: healths(bus, ns, service).get(old, {"inbox": 0})["inbox"] == 0, 30,
          f"the old {service} to drain its inbox")
    before = healths(bus, ns, service)
    promoted = supervisor_command(ns, {"op": "promote", "service": service})
    _wait(lambda: not pid_alive(old_pid), 30, f"the old {service} (pid {old_pid}) to exit")
    return {"service": service, "handoff_at_ns": at_ns,
            "old": {"instance": old, "pid": old_pid, "handled": before.get(old, {}).get("handled")},
            "new": {"instance": new, "pid": promoted["pid"]}}
