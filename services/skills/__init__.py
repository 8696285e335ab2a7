"""Dialog kinds ("skills") behind one registry.

Each skill is one package holding everything a kind of dialog needs:

- `services/skills/objects/`: describe an object; chapters 4 and 5.
- `services/skills/commands/`: command dialogs; chapter 3.
- `services/skills/hierarchy/`: hierarchical clarification and active learning; chapters 6 and 7.

A skill's `stages` module has its pure stage functions (understand, ground, select, decide) and
`STAGES`, one stage class per stage service; its `trainer` module the trainer's hooks. A stage class is built with the service that runs it, and answers
the messages it `inputs` with the next stage's message. It `take`s the model announcements it acts
with. A stage service is a router (services/skills/router.py): it calls the stage of the dialog's
skill, `kind_of(state)`, so no service asks which chapter a dialog is.
"""
from __future__ import annotations

import importlib
from types import ModuleType

from schemas.messages import DialogState, TrainBarrier
from services.runtime.settings import SKILLS as KINDS  # one list: --skills chooses among them

STAGE_NAMES = ("nlu", "grounding", "selection", "policy")


def kind_of(state: DialogState) -> str:
    """The dialog's kind, which its state says."""
    return state.kind


def refuse_unserved(kind: str, served: tuple[str, ...]) -> None:
    """A dialog of a kind the deployment does not serve (--skills) fails as one BusError naming it."""
    if kind not in served:
        raise ValueError(f"this deployment serves {', '.join(served)} dialogs, not {kind} (--skills)")


def barrier_kind(barrier: TrainBarrier) -> str:
    """A TrainBarrier's kind: chapter 6's name the agent's hierarchy model ("<agent>.hierarchy") as
    their policy; chapter 4's name none, chapter 5's the learned policy model."""
    return "hierarchy" if barrier.policy.endswith(".hierarchy") else "objects"


def skill_module(kind: str, part: str) -> ModuleType:
    """A part ("stages" or "trainer") of a skill, imported at its first use: a stage service loads
    no trainer, and no stage service loads another stage's models."""
    if kind not in KINDS:
        raise KeyError(f"no skill {kind!r} (skills: {', '.join(KINDS)})")
    return importlib.import_module(f"services.skills.{kind}.{part}")
