"""The services of a deployment: their names and where each one's class lives.

Classes are named by import path, not imported: the runtime starts services as processes (or, for
tests and benchmarks, in this process) without depending on the stage packages that import it.
"""
from __future__ import annotations

import importlib

SERVICE_CLASSES = {
    "recorder": "services.recorder.service:RecorderService",
    "recorder-backup": "services.recorder.service:RecorderBackupService",
    "nlu": "services.nlu.service:NluService",
    "grounding": "services.grounding.service:GroundingService",
    "selection": "services.selection.service:SelectionService",
    "policy": "services.policy.service:PolicyService",
    "trainer": "services.trainer.service:TrainerService",
}
SERVICES = tuple(SERVICE_CLASSES)  # what `opal up` runs
# what the edges (demo, experiments, chat, web) wait for: the backup only covers the recorder's restarts,
# and a deployment without it (other hosts' `--services`) still serves dialogs
REQUIRED_SERVICES = tuple(name for name in SERVICES if name != "recorder-backup")


def service_class(name: str):
    module, cls = SERVICE_CLASSES[name].split(":")
    return getattr(importlib.import_module(module), cls)
