"""Hierarchy: a person describes an image among many; opal's hierarchical policy chooses, each turn,
between a clarification about the target (pi_C), an active-learning query about a training image
(pi_AL) and the guess (pi_D). Chapters 6 and 7; the agent's model "<agent>.hierarchy" holds the
attribute-net, the description history and the learned levels.

stages.py: the stage functions and the stage classes the stage services route to.
trainer.py: the trainer's hooks (answers, outcomes, barriers, resets, the models it announces).
web.py: its pages for `opal web` (chapter 7's human study).
"""
