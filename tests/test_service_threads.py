"""The supervisor starts each stage with one-thread OpenMP/BLAS pools (spinning pools of more took
the cores from the next stage's process), the trainer with the machine's; the environment wins."""
from __future__ import annotations

import json
import sys

from services.runtime.supervisor import Child

PROBE = "import json, torch; print(json.dumps(torch.get_num_threads()))"


def threads_of(name: str, tmp_path) -> int:
    child = Child(name, [sys.executable, "-c", PROBE], tmp_path / f"{name}.log")
    assert child.start().wait(timeout=120) == 0
    return json.loads(child.log_path.read_text().strip().splitlines()[-1])


def test_stages_get_one_thread_and_the_trainer_every_core(tmp_path, monkeypatch):
    for variable in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        monkeypatch.delenv(variable, raising=False)
    import os
    cores = len(os.sched_getaffinity(0))
    assert threads_of("grounding", tmp_path) == 1
    assert threads_of("trainer", tmp_path) == cores
    monkeypatch.setenv("OMP_NUM_THREADS", str(cores))  # the deployment's own choice (torch caps it at the cores)
    assert threads_of("selection", tmp_path) == cores
