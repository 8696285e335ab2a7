"""Shared helpers: free loopback ports, an isolated OPAL_HOME, polling."""
from __future__ import annotations

import time

import pytest

from services.runtime.launch import free_port  # noqa: F401  (tests import it from here)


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

    from services.runtime.service import Settings
    settings = Settings(ns=f"{ns}{os.getpid()}", endpoint=f"tcp/127.0.0.1:{free_port()}", run_dir=root / "run",
                        cache_dir=root / "cache", n_objects=n_objects, extractor="handcrafted", **changes)
    up = subprocess.run([sys.executable, "-m", "services.cli", "up", *settings.to_argv(), "--timeout", str(timeout)],
                        capture_output=True, text=True, timeout=timeout + 100)
    assert up.returncode == 0, up.stdout + up.stderr
    return settings
