"""Shared helpers: free loopback ports, an isolated OPAL_HOME, polling."""
from __future__ import annotations

import signal
import time

import pytest

from services.runtime.launch import free_port  # noqa: F401  (tests import it from here)


def pytest_configure(config):
    # a shell's background job (`make test &`) starts with Ctrl-C ignored, and every process it
    # starts inherits that: the tests of what Ctrl-C stops would see nothing. Tests run as if typed.
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def wait_until(predicate, timeout: float = 10.0, interval: float = 0.05, message: str = "condition"):
    deadline = time.time() + timeout
    while time.time() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout}s waiting for {message}")


@pytest.fixture
def opal_home(tmp_path, monkeypatch):
    home = tmp_path / "opal-home"
    monkeypatch.setenv("OPAL_HOME", str(home))
    return home


def opal_up(root, ns: str, n_objects: int, timeout: float = 200.0, **changes):
    """`opal up` in its own namespace, port, run dir and OPAL_HOME (set by the caller) under
    `root`, before the test process opens any zenoh session; returns the Settings (changes: other
    settings, e.g. train_schedule)."""
    import os
    import subprocess
    import sys

    from services.runtime.settings import Settings
    settings = Settings(ns=f"{ns}{os.getpid()}", endpoint=f"tcp/127.0.0.1:{free_port()}", run_dir=root / "run",
                        cache_dir=root / "cache", n_objects=n_objects, extractor="handcrafted", **changes)
    up = subprocess.run([sys.executable, "-m", "services.cli", "up", *settings.to_argv(), "--timeout", str(timeout)],
                        capture_output=True, text=True, timeout=timeout + 100)
    assert up.returncode == 0, up.stdout + up.stderr
    return settings


def run_with_stalled_trainer(command: list[str], env: dict, ns: str) -> tuple[int, str, str]:
    """Start an experiment over the bus, SIGSTOP its trainer once the services are live (stalled,
    not dead), and wait for the experiment to give up; its exit code, stdout and stderr."""
    import json
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    experiment = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        lines = [experiment.stderr.readline()]
        while not lines[-1].startswith("services live:"):
            lines.append(experiment.stderr.readline())
            assert lines[-1], "".join(lines)
        registry = json.loads((Path(env["OPAL_HOME"]) / "supervisors" / f"{ns}.json").read_text())
        os.kill(registry["children"]["trainer"]["pid"], signal.SIGSTOP)
        out, rest = experiment.communicate(timeout=120)
    finally:
        if experiment.poll() is None:
            experiment.kill()
            subprocess.run([sys.executable, "-m", "services.cli", "down", "--ns", ns], env=env, timeout=60)
    return experiment.returncode, out, "".join(lines) + rest
