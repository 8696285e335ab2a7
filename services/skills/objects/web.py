"""The objects skill on the web (chapter 4): the person sees the test objects,
describes the highlighted one, answers label and example queries about the objects shown, and
says whether the guess was right."""
from __future__ import annotations

import numpy as np

from schemas.messages import DialogState, Outcome
from services.skills.objects.static import agent_for
from services.skills.objects import object_dialog_state
from services.worlds.context import world_and_features


class WebSkill:
    consent_first = False
    chat = False  # the pages view by default
    noun = "object"

    @staticmethod
    def load_world(settings):
        return world_and_features(settings)[0]

    def __init__(self, dialogs):
        self.dialogs = dialogs
        self.budget = agent_for(dialogs.agent).budget  # raises for a name that is not a chapter 4 agent
        self.ready = True

    def prepare(self) -> None:
        """Nothing to wait for: the agent starts without classifiers."""

    def first_state(self, bus_session: str, rng: np.random.Generator) -> tuple[DialogState, int]:
        state = object_dialog_state(self.dialogs.world, bus_session, self.dialogs.agent, rng)
        return state, int(rng.choice(state.test_objects))

    def page(self, session, act) -> dict:
        """The question names the object it shows, in the person's own word."""
        state, target = session.state, session.target
        describe = {"kind": "describe", "act": "description", "images": state.test_objects, "target": target}
        if act is None:
            return {**describe, "text": "Describe the highlighted object so that the system can find it among the "
                    "others."}
        if act.act == "guess":
            return {"kind": "guess", "act": "guess", "text": "Is this the object you described?",
                    "images": [act.guess], "target": target}
        if act.query is None:
            return {**describe, "text": act.text}
        word = state.words.get(act.query.predicate, act.query.predicate)
        progress = f"Question {len(state.asked) + 1} of at most {self.budget(state.training)}"
        question = {"act": act.act, "property": word, "target": target, "progress": progress,
                    "note": "This question helps the system learn the word: it is about the objects here, not yours."}
        if act.act == "label_query":
            return {**question, "kind": "yes-no", "can_tell": True, "images": [act.query.object_id],
                    "text": f"Would you use the word '{word}' to describe the object below?"}
        return {**question, "kind": "pick", "images": state.train_objects,
                "text": f"Click an object that you would describe as '{word}', or 'none of these'."}

    def delivered(self, outcome: Outcome) -> None:
        """The trainer stored the outcome's labels; the classifiers refit on its schedule."""
