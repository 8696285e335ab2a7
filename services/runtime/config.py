"""Zenoh configuration from a deploy/*.json5 file (or a folder of them), specialised per role.

A folder holds one file per identity — `router.json5`, `<service>.json5`, `simulator.json5`
(the edge and the `opal` commands) — for deployments where each process has its own
certificate (deploy/tls/).

A client joining a deployment with user/password authentication (the default of `opal up`)
presents its identity's password from that deployment's credentials (services/runtime/credentials.py),
found by the endpoint it connects to: callers only name their identity.
"""
from __future__ import annotations

import json
from pathlib import Path

import zenoh

from services.runtime import credentials
from services.runtime.acl import zenoh_acl
from services.runtime.supervisor import is_loopback, opal_home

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
    identity picks the file when path is a folder (default: the role), and the credentials a
    client presents (default: simulator, the identity of the `opal` commands).
    """
    config_file_path = config_file(path, identity or role)
    config = zenoh.Config.from_file(str(config_file_path))
    if endpoint:
        for section in ("listen", "connect"):
            config.insert_json5(f"{section}/endpoints", json.dumps([endpoint]))
    config.insert_json5("mode", json.dumps(role))
    # zenoh 1.x sends payloads of 3 KB and more (groundings, candidates) through the publisher's
    # shared memory on one host; when the publisher exits (a command, a restarted service) before a
    # slow subscriber has read them, their buffers are invalidated and the messages are lost without
    # an error on either side. Every opal session sends its bytes over the link instead.
    config.insert_json5("transport/shared_memory/enabled", "false")
    if role == "router":
        config.insert_json5("connect/endpoints", "[]")
    elif role == "client":
        config.insert_json5("listen/endpoints", "[]")
        _add_credentials(config, identity or "simulator")
    return config


def _get(config: zenoh.Config, key: str):
    try:
        return json.loads(config.get_json(key))
    except (zenoh.ZError, ValueError):
        return None


def uses_mtls(config: zenoh.Config) -> bool:
    return _get(config, "transport/link/tls/enable_mtls") is True


def _add_credentials(config: zenoh.Config, identity: str) -> None:
    """The deployment's password for identity, unless the config authenticates otherwise (mTLS,
    its own usrpwd) or the deployment has no credentials (a router without authentication)."""
    if uses_mtls(config) or (_get(config, "transport/auth/usrpwd") or {}).get("user"):
        return
    found = credentials.find(_get(config, "connect/endpoints") or [], opal_home())
    if found is not None:
        user, password = credentials.user_password(found, identity)
        config.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))


def router_config(path: str | None, endpoint: str | None, ns: str, run_dir: str | None) -> zenoh.Config:
    """The hub of namespace ns: with mTLS (deploy/tls) identities are certificate CNs; otherwise,
    when run_dir holds the deployment's credentials, user names. Either way the router enforces
    the access-control list generated for ns (services/runtime/acl.py)."""
    config = zenoh_config(path, "router", endpoint)
    dictionary = Path(run_dir) / credentials.DICTIONARY if run_dir else None
    if uses_mtls(config):
        subject = "cert_common_names"
    elif dictionary is not None and dictionary.is_file():
        users = credentials.load(Path(run_dir) / credentials.CREDENTIALS)
        config.insert_json5("transport/auth/usrpwd", json.dumps(
            {"user": "router", "password": users["router"], "dictionary_file": str(dictionary.resolve())}))
        subject = "usernames"
    else:
        return config  # no way to tell identities apart: the file's own settings
    config.insert_json5("access_control", json.dumps(zenoh_acl(ns, subject)))
    return config


def local_hub_endpoint(path: str | None, endpoint: str | None = None) -> str | None:
    """The loopback endpoint of a single-host deployment's hub (the router `opal up` starts),
    or None when the config points at a router elsewhere (multi-host: run `opal router` there)."""
    if not endpoint:
        config = zenoh.Config.from_file(str(config_file(path, "router")))
        endpoints = json.loads(config.get_json("connect/endpoints")) or json.loads(config.get_json("listen/endpoints"))
        endpoint = endpoints[0] if endpoints else None
    return endpoint if endpoint is not None and is_loopback(endpoint) else None
