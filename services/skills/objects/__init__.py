"""Objects: a person describes an object among the test objects; opal guesses it, asking label and
example questions along the way. Chapter 4 (an agent of services/policy/static.py: baseline or
inquisitive) and chapter 5 (the dialog names a static or learned policy, `state.policy`).

stages.py: the stage functions and the stage classes the stage services route to.
trainer.py: the trainer's hooks (answers, outcomes, barriers, resets, the models it announces).
"""
