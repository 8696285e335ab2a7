"""Objects: a person describes an object among the test objects; opal guesses it, asking label and
example questions along the way. Chapter 4 (an agent of services/skills/objects/static.py: baseline or
inquisitive) and chapter 5 (the dialog names a static or learned policy, `state.policy`).

stages.py: the stage functions and the stage classes the stage services route to.
trainer.py: the trainer's hooks (answers, outcomes, barriers, resets, the models it announces).
web.py: its pages for `opal web`.
"""
from __future__ import annotations

import numpy as np

from schemas.messages import DialogState

TEST_OBJECTS, TRAIN_OBJECTS = 4, 8


def object_dialog_state(world, session: str, agent: str, rng: np.random.Generator, test_size: int = TEST_OBJECTS,
                        train_size: int = TRAIN_OBJECTS) -> DialogState:
    """A chapter 4 dialog's first state: test objects the target is among, training objects the
    system may ask about, and the dialog's seed, all drawn from `rng`."""
    objects = rng.choice(world.n_objects, test_size + train_size, replace=False)
    test, train = [int(o) for o in objects[:test_size]], [int(o) for o in objects[test_size:]]
    return DialogState(session=session, agent=agent, round=0, training=True, test_objects=test, train_objects=train,
                       seed=int(rng.integers(2**31)))
