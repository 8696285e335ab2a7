"""TLS material for opal (deploy/tls/): a thin wrapper around deploy/tls/make_certs.sh.

`make_certs(dir)` writes a CA, a key + certificate per identity (CN = the name) and one complete
zenoh config per process: `dir/router.json5` (listens on tls/HOST:PORT, mTLS, the ACL) and
`dir/<name>.json5` (a client presenting <name>'s certificate), plus an untrusted `rogue` identity
for negative tests. No zenoh import here: safe to call before any session exists.
"""
from __future__ import annotations

import os
import subprocess
from collections.abc import Iterable
from pathlib import Path

from services.runtime.acl import IDENTITIES as ACL_IDENTITIES

SCRIPT = Path(__file__).resolve().parents[2] / "deploy" / "tls" / "make_certs.sh"
IDENTITIES = ("router", *ACL_IDENTITIES)  # one certificate per identity of the access-control list
DEFAULT_PORT = 7448


def make_certs(out_dir: str | os.PathLike, names: Iterable[str] = (), port: int | None = None,
               host: str | None = None, listen_host: str | None = None,
               extra_ips: Iterable[str] = ()) -> Path:
    """Run make_certs.sh into out_dir (idempotent); returns out_dir as an absolute Path.

    port/host/listen_host/extra_ips set OPAL_TLS_PORT / OPAL_TLS_HOST / OPAL_TLS_LISTEN_HOST /
    OPAL_TLS_IPS for the script; names default to IDENTITIES.
    """
    env = dict(os.environ)
    for var, value in (("OPAL_TLS_PORT", port), ("OPAL_TLS_HOST", host), ("OPAL_TLS_LISTEN_HOST", listen_host)):
        if value is not None:
            env[var] = str(value)
    ips = " ".join(extra_ips)
    if ips:
        env["OPAL_TLS_IPS"] = ips
    subprocess.run(["bash", str(SCRIPT), str(out_dir), *(tuple(names) or IDENTITIES)], env=env, check=True,
                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return Path(out_dir).resolve()


def write_client_config(path: str | os.PathLike, endpoint: str, root_ca: str | os.PathLike,
                        key: str | os.PathLike | None = None, certificate: str | os.PathLike | None = None) -> Path:
    """A one-off TLS client config (e.g. one that presents no certificate, to test mTLS refusal)."""
    tls = [f'root_ca_certificate: "{Path(root_ca).resolve()}"', f"enable_mtls: {'true' if key else 'false'}"]
    if key and certificate:
        tls += [f'connect_private_key: "{Path(key).resolve()}"', f'connect_certificate: "{Path(certificate).resolve()}"']
    text = ("{\n  mode: \"client\",\n"
            f"  connect: {{ endpoints: [\"{endpoint}\"] }},\n"
            "  scouting: { multicast: { enabled: false }, gossip: { enabled: false } },\n"
            "  transport: { link: { tls: { " + ", ".join(tls) + " } } },\n}\n")
    Path(path).write_text(text)
    return Path(path)
