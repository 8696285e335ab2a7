"""policy on the bus: Candidates -> SystemAct."""
from __future__ import annotations

from schemas.messages import Candidates
from services.policy.static import agent_for, decide
from services.runtime.seeding import turn_rng
from services.runtime.service import Service


class PolicyService(Service):
    name = "policy"

    def setup(self) -> None:
        self.on("dialog/*/candidates", Candidates, self._on_candidates)

    def _on_candidates(self, candidates: Candidates, key: str) -> None:
        state = candidates.state
        self.emit(decide(agent_for(state.agent), candidates, turn_rng(state.seed, state.turn, "policy")))
