"""nlu on the bus: UserTurn -> Understanding."""
from __future__ import annotations

import dataclasses

from schemas.messages import Understanding, UserTurn
from services.nlu.answers import parse_example, parse_yes_no
from services.nlu.predicates import extract_predicates
from services.runtime.service import Service


def understand(turn: UserTurn) -> Understanding:
    """A description when nothing is pending, else an answer to the pending query."""
    state = turn.state
    pending = state.pending
    if pending is None:
        predicates = extract_predicates(turn.text)
        if not predicates:
            return Understanding(state=state, intent="unclear")
        return Understanding(state=dataclasses.replace(state, description=predicates),
                             intent="describe", predicates=predicates)
    if pending.kind == "label":
        value = parse_yes_no(turn.text)
        answer = None if value is None else dataclasses.replace(pending, label=value)
    else:
        choice = parse_example(turn.text, state.train_objects)
        answer = (None if choice is None else
                  dataclasses.replace(pending, none_of_these=True) if choice == "none" else
                  dataclasses.replace(pending, example=choice))
    if answer is None:
        return Understanding(state=state, intent="unclear")
    answered = dataclasses.replace(state, asked=[*state.asked, answer], pending=None)
    return Understanding(state=answered, intent="answer", answer=answer)


class NluService(Service):
    name = "nlu"

    def setup(self) -> None:
        self.on("dialog/*/user", UserTurn, lambda turn, key: self.emit(understand(turn)))
