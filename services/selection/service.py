"""selection on the bus: a skill's grounding -> its candidates (Candidates, CommandCandidates or
HierarchyCandidates), by the dialog's skill (services/skills)."""
from __future__ import annotations

from services.skills.router import StageService


class SelectionService(StageService):
    name = "selection"
