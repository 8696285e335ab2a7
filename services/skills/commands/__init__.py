"""Commands: a person asks opal to do something in the building; opal parses the command into a
goal, grounds it in the knowledge base, keeps the HIS belief over goals, and confirms, requests
or executes. Chapter 3.

stages.py: the stage functions and the stage classes the stage services route to.
trainer.py: the trainer's hooks (answers, outcomes, barriers, resets, the models it announces).
web.py: its pages for `opal web`.
"""
from __future__ import annotations

from schemas.messages import CommandState, DialogState
from services.skills.commands.command_summary import MAX_TURNS

def command_dialog_state(session: str, agent: str, seed: str, static: bool, explore: bool, beam_size: int,
                         speaker: str = "") -> DialogState:
    """A command dialog's first state; `speaker` is whom "me" names (a person id, "" unknown)."""
    commands = CommandState(dialog_seed=seed, policy="static" if static else "learned", explore=explore,
                            beam_size=beam_size, max_turns=MAX_TURNS, speaker=speaker)
    return DialogState(session=session, agent=agent, round=0, training=explore, test_objects=[], train_objects=[],
                       commands=commands, kind="commands")
