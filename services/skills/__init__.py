"""Dialog kinds ("skills") behind one registry.

Each skill is one module holding everything a kind of dialog needs:

- `services/skills/objects.py`: describe an object; chapters 4 and 5.
- `services/skills/commands.py`: command dialogs; chapter 3.
- `services/skills/hierarchy.py`: hierarchical clarification and active learning; chapters 6 and 7.

A skill module has its pure stage functions (understand, ground, select, decide) and `STAGES`, one
stage class per stage service. A stage class is built with the service that runs it, and answers
the messages it `inputs` with the next stage's message. It `take`s the model announcements it acts
with. A stage service is a router (services/skills/router.py): it calls the stage of the dialog's
skill, `kind_of(state)`, so no service asks which chapter a dialog is.
"""
from __future__ import annotations

import importlib
from types import ModuleType

from schemas.messages import DialogState

SKILL_MODULES = {"objects": "services.skills.objects", "commands": "services.skills.commands",
                 "hierarchy": "services.skills.hierarchy"}
STAGE_NAMES = ("nlu", "grounding", "selection", "policy")


def kind_of(state: DialogState) -> str:
    """The dialog's kind: a command dialog carries its CommandState, a chapter 6 one its HierarchyState."""
    if state.commands is not None:
        return "commands"
    if state.hierarchy is not None:
        return "hierarchy"
    return "objects"


def skill(kind: str) -> ModuleType:
    """The skill's module, imported at its first use: a deployment loads only the skills it serves."""
    if kind not in SKILL_MODULES:
        raise KeyError(f"no skill {kind!r} (skills: {', '.join(SKILL_MODULES)})")
    return importlib.import_module(SKILL_MODULES[kind])
