"""Zenoh configuration from a deploy/*.json5 file (or a folder of them), specialised per role.

A folder holds one file per identity — `router.json5`, `<service>.json5`, `simulator.json5`
(the edge and the `opal` commands) — for deployments where each process has its own
certificate (deploy/tls/).
"""
from __future__ import annotations

import json
from pathlib import Path

import zenoh

from services.runtime.supervisor import is_loopback

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "deploy" / "local.json5"


def config_file(path: str | None, identity: str) -> Path:
    chosen = Path(path) if path else DEFAULT_CONFIG
    if chosen.is_dir():
        chosen = chosen / f"{identity}.json5"
    if not chosen.exists():
        raise FileNotFoundError(f"zenoh config {chosen} does not exist")
    return chosen


def zenoh_config(path: str | None, role: str, endpoint: str | None = None, identity: str | None = None) -> zenoh.Config:
    """role "router" listens (the hub `opal up` starts); "client" connects; "peer" keeps both.

    endpoint, e.g. "tcp/127.0.0.1:7500", replaces the file's endpoints (tests pick free ports).
    identity picks the file when path is a folder (default: the role).
    """
    config_file_path = config_file(path, identity or role)
    config = zenoh.Config.from_file(str(config_file_path))
    if endpoint:
        for section in ("listen", "connect"):
            config.insert_json5(f"{section}/endpoints", json.dumps([endpoint]))
    config.insert_json5("mode", json.dumps(role))
    if role == "router":
        config.insert_json5("connect/endpoints", "[]")
    elif role == "client":
        config.insert_json5("listen/endpoints", "[]")
    return config


def local_hub_endpoint(path: str | None, endpoint: str | None = None) -> str | None:
    """The loopback endpoint of a single-host deployment's hub (the router `opal up` starts),
    or None when the config points at a router elsewhere (multi-host: run `opal router` there)."""
    if not endpoint:
        config = zenoh.Config.from_file(str(config_file(path, "router")))
        endpoints = json.loads(config.get_json("connect/endpoints")) or json.loads(config.get_json("listen/endpoints"))
        endpoint = endpoints[0] if endpoints else None
    return endpoint if endpoint is not None and is_loopback(endpoint) else None
