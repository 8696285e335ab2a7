"""Commands: a person asks opal to do something in the building; opal parses the command into a
goal, grounds it in the knowledge base, keeps the HIS belief over goals, and confirms, requests
or executes. Chapter 3.

stages.py: the stage functions and the stage classes the stage services route to.
trainer.py: the trainer's hooks (answers, outcomes, barriers, resets, the models it announces).
"""
