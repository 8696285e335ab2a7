"""Answers become labels (section 4.3):
  label query answered yes/no      -> that label for (predicate, object);
  example query answered object o  -> a positive for (predicate, o);
  example query, "none of these"   -> a negative for (predicate, o) for every active training object.
"""
from __future__ import annotations

from schemas.messages import DialogState, Label, Query


def labels_from_answer(state: DialogState, answer: Query) -> list[Label]:
    def label(object_id: int, value: bool) -> Label:
        return Label(label_id=f"{state.session}/{state.turn}/{answer.predicate}/{object_id}", agent=state.agent,
                     predicate=answer.predicate, object_id=object_id, value=value, session=state.session,
                     turn=state.turn)
    if answer.kind == "label" and answer.label is not None and answer.object_id is not None:
        return [label(answer.object_id, answer.label)]
    if answer.kind == "example" and answer.example is not None:
        return [label(answer.example, True)]
    if answer.kind == "example" and answer.none_of_these:
        return [label(obj, False) for obj in state.train_objects]
    return []
