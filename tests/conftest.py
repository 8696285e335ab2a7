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
