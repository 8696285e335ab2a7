"""grounding on the bus: Understanding -> the skill's grounding (Grounding, CommandGrounding or
AttributeGrounding), with each agent's models swapped in between two turns when the trainer
announces a new version."""
from __future__ import annotations

from services.skills.router import StageService


class GroundingService(StageService):
    name = "grounding"
