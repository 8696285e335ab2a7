"""Per-deployment zenoh user/password credentials (no zenoh import).

`opal up` writes `<run dir>/credentials.json` (one random password per identity of
services/runtime/acl.py) and `<run dir>/credentials.dict` (zenoh's `user:password` dictionary
for the router), both mode 0600, before it starts the router. Every opal process of the host
finds them by the endpoint it connects to (the registry of the deployment on that endpoint names
its run dir), or from $OPAL_CREDENTIALS (a copy of credentials.json, e.g. on another host).
"""
from __future__ import annotations

import json
import os
import secrets
from pathlib import Path

from services.runtime.acl import IDENTITIES
from services.runtime.supervisor import pid_alive

CREDENTIALS = "credentials.json"
DICTIONARY = "credentials.dict"
ENV = "OPAL_CREDENTIALS"


class CredentialsError(RuntimeError):
    pass


def _write_private(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.unlink(missing_ok=True)
    with os.fdopen(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600), "w") as handle:
        handle.write(text)
    os.replace(tmp, path)


def generate(run_dir: Path) -> Path:
    """New passwords for every identity (a new deployment invalidates the last one's)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    users = {identity: secrets.token_urlsafe(24) for identity in ("router", *IDENTITIES)}
    _write_private(run_dir / DICTIONARY, "".join(f"{user}:{password}\n" for user, password in users.items()))
    _write_private(run_dir / CREDENTIALS, json.dumps({"users": users}, indent=2) + "\n")
    return run_dir / CREDENTIALS


def load(path: Path) -> dict[str, str]:
    try:
        users = json.loads(path.read_text())["users"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CredentialsError(f"cannot read the bus credentials {path}: {exc}") from None
    if not isinstance(users, dict) or not all(isinstance(v, str) for v in users.values()):
        raise CredentialsError(f"{path} is not an opal credentials file")
    return users


def find(endpoints: list[str], home: Path) -> Path | None:
    """The credentials of the deployment reached at one of endpoints: $OPAL_CREDENTIALS, else the
    run dir of a live deployment of this host ($OPAL_HOME/supervisors/*.json) on that endpoint."""
    if os.environ.get(ENV) == "none":  # a client that presents nothing (probes of the router's refusal)
        return None
    if os.environ.get(ENV):
        return Path(os.environ[ENV])
    folder = home / "supervisors"
    for registry in sorted(folder.glob("*.json")) if folder.is_dir() else ():
        try:
            state = json.loads(registry.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(state, dict) and state.get("endpoint") in endpoints and isinstance(state.get("pid"), int) \
                and pid_alive(state["pid"]):
            candidate = Path(state.get("run_dir", "")) / CREDENTIALS
            if candidate.is_file():
                return candidate
    return None


def user_password(path: Path, identity: str) -> tuple[str, str]:
    users = load(path)
    if identity not in users:
        raise CredentialsError(f"{path} has no credentials for identity {identity!r} "
                               f"(it has {', '.join(sorted(users))})")
    return identity, users[identity]
