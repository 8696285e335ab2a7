"""The commands skill on the web (chapter 3): the person gives a command and answers the robot,
then says whether the action was right."""
from __future__ import annotations

import numpy as np

from schemas.messages import DialogState, Outcome
from services.skills.commands import command_dialog_state
from services.worlds.context import office_world


class WebSkill:
    consent_first = False
    chat = True  # a command dialog reads as a conversation
    noun = "image"

    @staticmethod
    def load_world(settings):
        return office_world(settings)

    def __init__(self, dialogs):
        self.dialogs = dialogs
        self.ready = True

    def prepare(self) -> None:
        """Nothing to wait for: an agent never reset starts from the seed parser."""

    def first_state(self, bus_session: str, rng: np.random.Generator) -> tuple[DialogState, int]:
        """No target: the person knows what they want done."""
        return command_dialog_state(bus_session, self.dialogs.agent, bus_session, False, explore=False, beam_size=10,
                                    speaker=self.dialogs.user), -1

    def page(self, session, act) -> dict:
        if act is None:
            return {"kind": "describe", "act": "command", "text": "What should the robot do? (e.g. bring Dave a "
                    "coffee)", "images": []}
        if act.command is not None and act.command.kind == "execute":
            return {"kind": "confirm-action", "act": "execute", "text": act.text + " Did I get it right?",
                    "images": []}
        return {"kind": "reply", "act": act.act, "text": act.text, "images": []}

    def delivered(self, outcome: Outcome) -> None:
        """The trainer logged the dialog; deployed, it learns from it at once."""
