"""The Zenoh hub `opal up` starts: a router session every service connects to as a client.

It serves one namespace: with the deployment's credentials (in --run-dir) or mTLS certificates
it admits only known identities, each to what services/runtime/acl.py grants it in --ns."""
from __future__ import annotations

import argparse
import os
import signal
import threading

import zenoh

from services.runtime.config import router_config


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="opal run router", description="Run the Zenoh router session.")
    parser.add_argument("--config", default=None)
    parser.add_argument("--endpoint", default=None)
    parser.add_argument("--ns", default=os.environ.get("OPAL_NS", "default"),
                        help="the namespace whose access-control list the router enforces")
    parser.add_argument("--run-dir", default=None,
                        help="the deployment's run dir: its credentials.json/.dict turn authentication on")
    parser.add_argument("--exit-with-parent", action="store_true",
                        help="stop when the parent process (the supervisor) goes away and no other namespace of "
                             "$OPAL_HOME uses this endpoint")
    args, _ = parser.parse_known_args(argv)
    stop = threading.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: stop.set())
    parent = os.getppid()
    with zenoh.open(router_config(args.config, args.endpoint, args.ns, args.run_dir)):
        print("router listening", flush=True)
        while not stop.wait(0.5):
            # a killed supervisor leaves no router behind, unless another namespace still rides on it
            if args.exit_with_parent and os.getppid() != parent:
                break


if __name__ == "__main__":
    main()
