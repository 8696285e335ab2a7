"""policy on the bus: a skill's candidates -> SystemAct, by the dialog's skill (services/skills),
with the learned policies the trainer announces."""
from __future__ import annotations

from services.skills.router import StageService


class PolicyService(StageService):
    name = "policy"
