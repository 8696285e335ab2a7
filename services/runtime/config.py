"""Zenoh configuration from a deploy/*.json5 file, specialised per role."""
from __future__ import annotations

import json
from pathlib import Path

import zenoh

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "deploy" / "local.json5"


def zenoh_config(path: str | None, role: str, endpoint: str | None = None) -> zenoh.Config:
    """role "router" listens (the hub `opal up` starts); "client" connects; "peer" keeps both.

    endpoint, e.g. "tcp/127.0.0.1:7500", replaces the file's endpoints (tests pick free ports).
    """
    config_file = Path(path) if path else DEFAULT_CONFIG
    if not config_file.exists():
        raise FileNotFoundError(f"zenoh config {config_file} does not exist")
    config = zenoh.Config.from_file(str(config_file))
    if endpoint:
        for section in ("listen", "connect"):
            config.insert_json5(f"{section}/endpoints", json.dumps([endpoint]))
    config.insert_json5("mode", json.dumps(role))
    if role == "router":
        config.insert_json5("connect/endpoints", "[]")
    elif role == "client":
        config.insert_json5("listen/endpoints", "[]")
    return config


def listen_endpoint(path: str | None, endpoint: str | None = None) -> str:
    """The endpoint the hub listens on (what clients connect to)."""
    if endpoint:
        return endpoint
    endpoints = json.loads(zenoh_config(path, "router").get_json("listen/endpoints"))
    if not endpoints:
        raise ValueError(f"{path or DEFAULT_CONFIG} has no listen endpoint for the router")
    return endpoints[0]
