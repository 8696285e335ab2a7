"""Answers become labels (section 4.3):
  label query answered yes/no      -> that label for (predicate, object);
  example query answered object o  -> a positive for (predicate, o);
  example query, "none of these"   -> a negative for (predicate, o) for every active training object.
A label's id is <session>/<n>/<predicate>/<object>, n the answer's position in the dialog
(1 = first answer), so the same answer seen twice (in its Understanding and again in the
dialog's Outcome, or in a replay) is stored once.
"""
from __future__ import annotations

from schemas.messages import DialogState, Label, Query


def labels_from_answer(state: DialogState, answer: Query) -> list[Label]:
    """Labels from one answer in `state.asked` (an answer not in it counts as the next one)."""
    position = (state.asked.index(answer) if answer in state.asked else len(state.asked)) + 1

    def label(object_id: int, value: bool) -> Label:
        return Label(label_id=f"{state.session}/{position}/{answer.predicate}/{object_id}", agent=state.agent,
                     predicate=answer.predicate, object_id=object_id, value=value, session=state.session,
                     turn=position)
    if answer.kind == "label" and answer.label is not None and answer.object_id is not None:
        return [label(answer.object_id, answer.label)]
    if answer.kind == "example" and answer.example is not None:
        return [label(answer.example, True)]
    if answer.kind == "example" and answer.none_of_these:
        return [label(obj, False) for obj in state.train_objects]
    return []


def labels_from_dialog(state: DialogState) -> list[Label]:
    """Every label a dialog's answers give (what its Outcome carries)."""
    return [label for answer in state.asked for label in labels_from_answer(state, answer)]


def labels_from_hierarchy(state: DialogState, target: int, attributes: list[str]) -> list[Label]:
    """Chapter 6 dialogs: the label and example answers (state.hierarchy.labels), and the
    clarifications, which label the target (when the outcome names it). Ids as above, with the
    answer's position among the dialog's labels."""
    h = state.hierarchy
    found = [(label.image, label.attribute, label.value) for label in h.labels]
    if target >= 0:
        found += [(target, a, True) for a in h.confirmed] + [(target, a, False) for a in h.denied]
    return [Label(label_id=f"{state.session}/{n}/{attributes[a]}/{image}", agent=state.agent, predicate=attributes[a],
                  object_id=image, value=value, session=state.session, turn=n)
            for n, (image, a, value) in enumerate(found, start=1)]
