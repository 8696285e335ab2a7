"""nlu on the bus: UserTurn -> Understanding, by the dialog's skill (services/skills)."""
from __future__ import annotations

from services.skills.router import StageService


class NluService(StageService):
    name = "nlu"
