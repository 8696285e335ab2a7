"""A stage service as a router: each dialog message goes to its skill's stage, whose answer is
published; model announcements go to the stage that acts with them."""
from __future__ import annotations

from typing import Any

from schemas.messages import ModelVersion
from services.runtime.service import Service
from services.skills import kind_of, refuse_unserved, skill_module


class StageService(Service):
    """Subclasses set `name` to a stage of services.skills.STAGE_NAMES."""

    def setup(self) -> None:
        # only the skills this deployment serves (--skills): no other kind's resources are loaded
        self.stages = {kind: skill_module(kind, "stages").STAGES[self.name](self) for kind in self.settings.served}
        routes = {(kind, message_type): stage for kind, stage in self.stages.items()
                  for _, message_type in stage.inputs}
        self.routes = routes
        for topic, message_type in dict.fromkeys(i for stage in self.stages.values() for i in stage.inputs):
            self.on(topic, message_type, self._route)
        self.on_models(self._on_model)

    def _route(self, message: Any, key: str) -> None:
        kind = kind_of(message.state)
        refuse_unserved(kind, self.settings.served)
        stage = self.routes.get((kind, type(message)))
        if stage is None:  # e.g. a chapter 6 state in a chapter 4 message: refused as a BusError
            raise ValueError(f"a {kind} dialog's {self.name} does not take {type(message).__name__}")
        self.emit(stage(message))

    def _on_model(self, announced: ModelVersion) -> None:
        any(stage.take(announced) for stage in self.stages.values())  # each kind takes only its own names
