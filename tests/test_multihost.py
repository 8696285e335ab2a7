"""Several hosts: network namespaces (created here) joined by veth pairs to a router host.

h0 runs `opal router`; h1 runs nlu, grounding, selection; h2 runs policy, trainer, recorder
and the simulated experiment. Each host has its own OPAL_HOME and run dir, so grounding on
h1 gets the trainer's models over the bus.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import uuid

import pytest

from tests.conftest import free_port, wait_until

pytestmark = pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None,
                                reason="needs root and iproute2 for network namespaces")


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=30)


@pytest.fixture
def hosts():
    tag = uuid.uuid4().hex[:6]
    names = [f"opal{tag}h{i}" for i in range(3)]
    try:
        for name in names:
            ip("netns", "add", name)
            ip("netns", "exec", name, "ip", "link", "set", "lo", "up")
        for i in (1, 2):  # h0 <-> h_i on 10.77.i.0/24
            a, b = f"v{tag}{i}a", f"v{tag}{i}b"
            ip("link", "add", a, "type", "veth", "peer", "name", b)
            ip("link", "set", a, "netns", names[0])
            ip("link", "set", b, "netns", names[i])
            ip("netns", "exec", names[0], "ip", "addr", "add", f"10.77.{i}.1/24", "dev", a)
            ip("netns", "exec", names[i], "ip", "addr", "add", f"10.77.{i}.2/24", "dev", b)
            ip("netns", "exec", names[0], "ip", "link", "set", a, "up")
            ip("netns", "exec", names[i], "ip", "link", "set", b, "up")
        yield names
    finally:
        for name in names:
            pids = subprocess.run(["ip", "netns", "pids", name], capture_output=True, text=True).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except ProcessLookupError:
                    pass
            subprocess.run(["ip", "netns", "delete", name], capture_output=True)


def in_host(host: str, home, *argv: str, **kwargs) -> subprocess.CompletedProcess:
    command = ["ip", "netns", "exec", host, "env", f"OPAL_HOME={home}", sys.executable, "-m", "services.cli", *argv]
    return subprocess.run(command, capture_output=True, text=True, timeout=240, **kwargs)


@pytest.mark.parametrize("transport", ["tcp", "tls"])
def test_an_experiment_runs_across_three_hosts(hosts, tmp_path, transport):
    h0, h1, h2 = hosts
    port = free_port()
    if transport == "tls":  # mutual TLS and the ACL; the router listens on both of h0's links
        from services.runtime.certs import make_certs
        config = make_certs(tmp_path / "certs", port=port, listen_host="0.0.0.0", host="10.77.1.1",
                            extra_ips=["10.77.1.1", "10.77.2.1"])
        router_config = config / "router.json5"
    else:
        config = "deploy/multi-host/services.json5"
        router_config = tmp_path / "router.json5"
        router_config.write_text(json.dumps({
            "mode": "router", "listen": {"endpoints": [f"tcp/10.77.1.1:{port}", f"tcp/10.77.2.1:{port}"]},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}))
    # over TCP, user/password authentication: the hub generates the credentials, each host gets a copy
    hub_run = ["--run-dir", str(tmp_path / "hub-run")] if transport == "tcp" else []
    router = subprocess.Popen(["ip", "netns", "exec", h0, sys.executable, "-m", "services.cli", "router",
                               "--config", str(router_config), "--ns", "mh", *hub_run],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    common = ["--config", str(config), "--ns", "mh", "--cache-dir", str(tmp_path / "cache"),
              "--n-objects", "240", "--extractor", "handcrafted"]
    try:
        if transport == "tls":  # a process with a certificate from another CA is refused
            rogue = in_host(h1, tmp_path / "rogue", "status", "--config", str(config / "rogue.json5"), "--ns", "mh",
                            "--endpoint", f"tls/10.77.1.1:{port}", "--json")
            assert rogue.returncode == 1 and "no zenoh router answers" in rogue.stderr
        else:  # a process without the credentials is refused; the hosts' run dirs get a copy
            hub_credentials = tmp_path / "hub-run" / "credentials.json"
            wait_until(hub_credentials.exists, 30, message="the hub's credentials")
            rogue = in_host(h1, tmp_path / "rogue", "status", "--config", config, "--ns", "mh",
                            "--endpoint", f"tcp/10.77.1.1:{port}", "--json")
            assert rogue.returncode == 1 and "refused this client" in rogue.stderr, rogue.stderr
            for host in (h1, h2):
                (tmp_path / f"{host}-run").mkdir()
                shutil.copy(hub_credentials, tmp_path / f"{host}-run" / "credentials.json")
        for host, subnet, only in ((h1, 1, "nlu,grounding,selection"), (h2, 2, "policy,trainer,recorder")):
            up = in_host(host, tmp_path / host, "up", *common, "--endpoint", f"{transport}/10.77.{subnet}.1:{port}",
                         "--only", only, "--run-dir", str(tmp_path / f"{host}-run"))
            assert up.returncode == 0, up.stdout + up.stderr
        demo = in_host(h2, tmp_path / h2, "demo", "--quick", "--attach", "mh", "--dialogs", "4", "--rounds", "2",
                       "--run-dir", str(tmp_path / "results"), "--json", str(tmp_path / "results.json"))
        assert demo.returncode == 0, demo.stdout + demo.stderr
        results = json.loads((tmp_path / "results.json").read_text())
        assert [(r["agent"], r["round"], r["dialogs"]) for r in results["rows"]] == [
            ("baseline", 1, 4), ("baseline", 2, 4), ("inquisitive", 1, 4), ("inquisitive", 2, 4)]
        assert results["messages"] > 100, "the recorder on h2 logged the run"
        # grounding on h1 could not see h2's model files: it fetched them over the bus
        fetched = list((tmp_path / f"{h1}-run" / "models").glob("*.classifiers/*/model.npz"))
        trained = list((tmp_path / f"{h2}-run" / "models").glob("*.classifiers/*/model.npz"))
        assert fetched and trained
        status = in_host(h1, tmp_path / h1, "status", *common[:4], "--endpoint", f"{transport}/10.77.1.1:{port}",
                         "--json")  # status takes the deployment options only
        services = json.loads(status.stdout)["services"]
        assert sorted(s["service"] for s in services) == sorted(
            ["nlu", "grounding", "selection", "policy", "trainer", "recorder"])
    finally:
        for host in (h1, h2):
            in_host(host, tmp_path / host, "down", "--ns", "mh")
        router.terminate()
        router.wait(timeout=30)
