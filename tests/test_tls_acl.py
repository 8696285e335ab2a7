"""TLS with mutual authentication and the router's access-control list (deploy/tls/), on loopback.

Every router and deployment of this module is started (as a subprocess) before this process
opens its first zenoh session: the module fixture does it all up front.
"""
from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import time
from contextlib import ExitStack
from pathlib import Path
from types import SimpleNamespace

import pytest

from services.runtime.certs import IDENTITIES, make_certs, write_client_config
from services.runtime.registry import SERVICES
from tests.conftest import free_port, wait_until

REPO = Path(__file__).resolve().parents[1]
OPENSSL = "/usr/bin/openssl" if Path("/usr/bin/openssl").exists() else "openssl"
N_OBJECTS = 240
NS = "acl"  # the bare router's namespace: its ACL admits no other


def openssl(*args: str) -> str:
    return subprocess.run([OPENSSL, *args], check=True, capture_output=True, text=True).stdout


def listening(port: int) -> bool:
    import socket
    with socket.socket() as probe:
        probe.settimeout(0.2)
        return probe.connect_ex(("127.0.0.1", port)) == 0


def stop(process: subprocess.Popen) -> None:
    process.terminate()
    try:
        process.wait(timeout=10)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


@pytest.fixture(scope="module")
def tls(tmp_path_factory):
    root = tmp_path_factory.mktemp("tls")
    patch = pytest.MonkeyPatch()
    patch.setenv("OPAL_HOME", str(root / "home"))
    cli = [sys.executable, "-m", "services.cli"]
    with ExitStack() as stack:
        # 1. a bare router session with the TLS + ACL config, for the transport-level checks
        port = free_port()
        certs = make_certs(root / "certs", port=port)
        log = stack.enter_context(open(root / "router.log", "w"))
        router = subprocess.Popen([sys.executable, "-m", "services.runtime.router", "--config",
                                   str(certs / "router.json5"), "--ns", NS], cwd=REPO, stdout=log,
                                  stderr=subprocess.STDOUT)
        stack.callback(stop, router)
        wait_until(lambda: listening(port) or router.poll() is not None, 20, message="the TLS router")
        assert router.poll() is None, (root / "router.log").read_text()

        # 2. a whole deployment: `opal up --config DIR` (router + one process per service, each
        #    with its own certificate), started before any zenoh session exists in this process
        up_port = free_port()
        deployment = make_certs(root / "deployment", port=up_port)
        ns = f"tls{os.getpid()}"
        settings = ["--ns", ns, "--config", str(deployment), "--run-dir", str(root / "run"),
                    "--cache-dir", str(root / "cache"), "--n-objects", str(N_OBJECTS), "--extractor", "handcrafted"]
        up = subprocess.run([*cli, "up", *settings, "--timeout", "60"], cwd=REPO, capture_output=True,
                            text=True, timeout=120)
        stack.callback(lambda: subprocess.run([*cli, "down", "--ns", ns], cwd=REPO, capture_output=True, timeout=60))
        assert up.returncode == 0, up.stdout + up.stderr
        yield SimpleNamespace(dir=certs, port=port, endpoint=f"tls/127.0.0.1:{port}", root=root,
                              deployment=deployment, up_port=up_port, ns=ns, settings=settings, cli=cli)
    patch.undo()


def bus(config, connect_timeout: float = 10.0, **kw):
    from services.runtime.zenoh_bus import ZenohBus
    return ZenohBus(config_path=str(config), role="client", connect_timeout=connect_timeout, **kw)


def collect(target, key_expr: str) -> queue.Queue:
    received: queue.Queue = queue.Queue()
    target.subscribe(key_expr, lambda key, payload: received.put((key, payload)))
    return received


def drain(received: queue.Queue) -> list:
    items = []
    while True:
        try:
            items.append(received.get_nowait())
        except queue.Empty:
            return items


def until_received(received: queue.Queue, publish, expected, timeout: float = 10.0) -> list:
    """Publish (again) until `expected` arrives: subscriptions take a moment to reach the router."""
    seen: list = []

    def arrived():
        publish()
        time.sleep(0.05)
        seen.extend(drain(received))
        return expected in seen
    wait_until(arrived, timeout, interval=0.1, message=f"{expected} to arrive")
    return seen


# -- the certificates and configs -------------------------------------------------------

def test_make_certs_issues_one_identity_per_name_and_is_idempotent(tmp_path):
    out = make_certs(tmp_path / "c", port=17448, extra_ips=["10.77.0.1", "10.77.0.2"])
    for name in IDENTITIES:
        assert (out / f"{name}.key").stat().st_mode & 0o077 == 0, "private keys are private"
        subject = openssl("x509", "-in", str(out / f"{name}.pem"), "-noout", "-subject")
        assert subject.strip().endswith(f"CN = {name}")
        san = openssl("x509", "-in", str(out / f"{name}.pem"), "-noout", "-ext", "subjectAltName")
        for entry in ("IP Address:127.0.0.1", "DNS:localhost", "IP Address:10.77.0.1", "IP Address:10.77.0.2"):
            assert entry in san
        assert "OK" in openssl("verify", "-CAfile", str(out / "ca.pem"), str(out / f"{name}.pem"))
        assert (out / f"{name}.json5").exists()
    # the rogue claims to be nlu but is signed by another CA
    assert openssl("x509", "-in", str(out / "rogue.pem"), "-noout", "-subject").strip().endswith("CN = nlu")
    verify = subprocess.run([OPENSSL, "verify", "-CAfile", str(out / "ca.pem"), str(out / "rogue.pem")],
                            capture_output=True, text=True)
    assert verify.returncode != 0

    before = {p.name: p.read_bytes() for p in out.iterdir()}
    make_certs(tmp_path / "c", port=17448, extra_ips=["10.77.0.1", "10.77.0.2"])
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before, "a second run changes nothing"
    make_certs(tmp_path / "c", port=17449, extra_ips=["10.77.0.3"])
    assert (out / "ca.pem").read_bytes() == before["ca.pem"], "the CA is kept"
    assert (out / "nlu.pem").read_bytes() != before["nlu.pem"], "a changed address list re-issues"
    assert "10.77.0.3" in openssl("x509", "-in", str(out / "nlu.pem"), "-noout", "-ext", "subjectAltName")
    assert "tls/127.0.0.1:17449" in (out / "nlu.json5").read_text()


def test_config_keeps_the_tls_settings_and_the_acl(tls):
    from services.runtime.config import router_config, zenoh_config
    client = zenoh_config(str(tls.dir / "nlu.json5"), "client")
    assert json.loads(client.get_json("connect/endpoints")) == [tls.endpoint]
    assert json.loads(client.get_json("transport/link/tls/connect_certificate")) == str(tls.dir / "nlu.pem")
    assert json.loads(client.get_json("transport/link/tls/connect_private_key")) == str(tls.dir / "nlu.key")
    assert json.loads(client.get_json("transport/link/tls/root_ca_certificate")) == str(tls.dir / "ca.pem")
    assert json.loads(client.get_json("transport/link/tls/enable_mtls")) is True
    router = router_config(str(tls.dir / "router.json5"), None, NS, None)
    assert json.loads(router.get_json("listen/endpoints")) == [tls.endpoint]
    assert json.loads(router.get_json("transport/link/tls/listen_certificate")) == str(tls.dir / "router.pem")
    acl = json.loads(router.get_json("access_control"))  # generated for the namespace: services/runtime/acl.py
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert {s["cert_common_names"][0] for s in acl["subjects"]} == set(IDENTITIES) - {"router"}
    assert all(key.startswith(f"opal/{NS}/") for rule in acl["rules"] for key in rule["key_exprs"])
    # a folder of configs: each process picks the file of its identity
    folder = zenoh_config(str(tls.dir), "client", identity="trainer")
    assert json.loads(folder.get_json("transport/link/tls/connect_certificate")) == str(tls.dir / "trainer.pem")


# -- (a)-(c): the transport ----------------------------------------------------------------

def test_certified_clients_exchange_messages_over_tls(tls):
    key = f"opal/{NS}/dialog/s1/nlu"
    with bus(tls.dir / "nlu.json5") as nlu, bus(tls.dir / "grounding.json5") as grounding:
        received = collect(grounding, f"opal/{NS}/dialog/*/nlu")
        until_received(received, lambda: nlu.publish(key, b"probe"), (key, b"probe"))
        drain(received)
        for i in range(20):  # the same (cached) publisher, again and again
            nlu.publish(key, b"turn %d" % i)
        wait_until(lambda: received.qsize() >= 20, 10, message="20 publications")
        assert [payload for _, payload in drain(received)] == [b"turn %d" % i for i in range(20)]


def test_plain_tcp_cannot_reach_the_tls_router(tls):
    from services.runtime.zenoh_bus import BusUnreachable
    with pytest.raises(BusUnreachable):
        bus(REPO / "deploy" / "local.json5", connect_timeout=2.0, endpoint=f"tcp/127.0.0.1:{tls.port}")


def test_a_certificate_from_another_ca_is_refused(tls):
    from services.runtime.zenoh_bus import BusUnreachable
    started = time.monotonic()
    with pytest.raises(BusUnreachable):
        bus(tls.dir / "rogue.json5", connect_timeout=2.0)
    assert time.monotonic() - started < 2.0 + 4.0


def test_a_client_without_a_certificate_is_refused(tls, tmp_path):
    from services.runtime.zenoh_bus import BusUnreachable
    bare = write_client_config(tmp_path / "bare.json5", tls.endpoint, tls.dir / "ca.pem")
    started = time.monotonic()
    with pytest.raises(BusUnreachable):
        bus(bare, connect_timeout=2.0)
    assert time.monotonic() - started < 2.0 + 4.0
    # the same config with nlu's certificate gets in: the certificate made the difference
    with_cert = write_client_config(tmp_path / "cert.json5", tls.endpoint, tls.dir / "ca.pem",
                                    tls.dir / "nlu.key", tls.dir / "nlu.pem")
    with bus(with_cert, connect_timeout=5.0):
        pass


# -- (d): the access-control list --------------------------------------------------------------

def test_acl_lets_each_identity_publish_only_its_own_keys(tls):
    ns = NS
    with bus(tls.dir / "recorder.json5") as recorder, bus(tls.dir / "nlu.json5") as nlu, \
            bus(tls.dir / "trainer.json5") as trainer:
        everything = collect(recorder, f"opal/{ns}/**")
        nlu_labels = collect(nlu, f"opal/{ns}/labels")  # nlu may not read labels
        allowed = f"opal/{ns}/dialog/s/nlu"
        until_received(everything, lambda: nlu.publish(allowed, b"understanding"), (allowed, b"understanding"))

        models = f"opal/{ns}/models/m"
        nlu.publish(models, b"forged by nlu")
        nlu.publish(f"opal/{ns}/labels", b"forged by nlu")
        time.sleep(1.0)
        seen = drain(everything)
        seen += until_received(everything, lambda: trainer.publish(models, b"from trainer"), (models, b"from trainer"))
        trainer.publish(f"opal/{ns}/labels", b"label")
        wait_until(lambda: (seen.extend(drain(everything)) or (f"opal/{ns}/labels", b"label") in seen), 5,
                   message="the trainer's label")
        assert (models, b"forged by nlu") not in seen
        assert (f"opal/{ns}/labels", b"forged by nlu") not in seen
        assert {payload for key, payload in seen if key == models} == {b"from trainer"}
        # nlu's own forgery reaches its own subscriber inside its session (zenoh delivers locally,
        # the router never sees it), but nothing from the router: nlu may not read labels
        time.sleep(0.3)  # the recorder has the label; nlu would have it by now if it were allowed
        assert (f"opal/{ns}/labels", b"label") not in drain(nlu_labels)


def test_acl_health_liveliness_and_artifacts(tls):
    ns = NS
    with bus(tls.dir / "simulator.json5") as simulator, bus(tls.dir / "grounding.json5") as grounding, \
            bus(tls.dir / "trainer.json5") as trainer, bus(tls.dir / "nlu.json5") as nlu:
        nlu.declare_queryable(f"opal/{ns}/health/nlu/i1", lambda key, payload: b"healthy")
        nlu.declare_liveliness(f"opal/{ns}/alive/nlu/i1")
        trainer.declare_queryable(f"opal/{ns}/artifacts/m/**", lambda key, payload: b"model bytes")
        # the simulator (the identity of the `opal` commands) sees health and liveliness ...
        assert wait_until(lambda: simulator.query(f"opal/{ns}/health/nlu/*", timeout=1.0), 10, message="health") == \
            [(f"opal/{ns}/health/nlu/i1", b"healthy")]
        assert wait_until(lambda: simulator.alive(f"opal/{ns}/alive/**", timeout=1.0), 10, message="alive") == \
            [f"opal/{ns}/alive/nlu/i1"]
        # ... every service fetches artifacts, which only the trainer serves
        assert wait_until(lambda: grounding.query(f"opal/{ns}/artifacts/m/1", timeout=1.0), 10) == \
            [(f"opal/{ns}/artifacts/m/1", b"model bytes")]
        assert grounding.query(f"opal/{ns}/health/nlu/*", timeout=1.0) == [], "grounding may not query health"
        assert grounding.alive(f"opal/{ns}/alive/**", timeout=1.0) == [], "nor watch liveliness"
        nlu.declare_queryable(f"opal/{ns}/artifacts/forged/**", lambda key, payload: b"forged")
        time.sleep(0.5)
        assert grounding.query(f"opal/{ns}/artifacts/forged/1", timeout=1.0) == [], "only the trainer serves models"


# -- the whole system over TLS + ACL ------------------------------------------------------------

def test_opal_up_with_a_tls_folder_runs_dialogs(tls):
    from services.runtime.client import DialogClient
    from services.simulator.experiments.oal_rounds import RoundsConfig, plan_dialogs, run_dialog
    from services.simulator.users import SimulatedUser
    from services.runtime.settings import Settings
    from services.worlds.context import world_and_features

    status = subprocess.run([*tls.cli, "status", "--ns", tls.ns, "--config", str(tls.deployment), "--json"],
                            cwd=REPO, capture_output=True, text=True, timeout=60)
    assert status.returncode == 0, status.stderr
    services = json.loads(status.stdout)["services"]
    assert sorted(row["service"] for row in services) == sorted(SERVICES)
    settings = Settings.from_argv(tls.settings)
    world, _ = world_and_features(settings)
    with bus(tls.deployment, identity="simulator") as edge:
        client = DialogClient(edge, tls.ns)
        plans = plan_dialogs(world, RoundsConfig(rounds=1, dialogs_per_round=3, seed=1))
        user = SimulatedUser(world)
        outcomes = [run_dialog(client, user, "inquisitive-tls", plan, f"tls{plan.index}", training=True,
                               turn_timeout=3.0, retries=5) for plan in plans]
        client.shutdown()
    assert len(outcomes) == 3 and all(o.state.asked for o in outcomes)


def test_the_gateway_and_swap_identities_have_certificates_and_their_grants(tls):
    """`opal web --config DIR` and `opal swap` join a TLS deployment as themselves."""
    for identity in ("gateway", "swap"):
        assert (tls.deployment / f"{identity}.json5").exists()
        with bus(tls.deployment, identity=identity) as edge:
            assert wait_until(lambda: edge.query(f"opal/{tls.ns}/health/grounding/*", timeout=1.0), 10,
                              message=f"{identity}'s health query")
            assert "grounding" in {key.split("/")[3] for key in edge.alive(f"opal/{tls.ns}/alive/**")}
