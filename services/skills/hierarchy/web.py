"""The hierarchy skill on the web: chapter 7's human study. Instructions and consent first; the
person sees a target image and describes it; the chapter 6 dialog asks one question per page
(clarification with example images of the attribute, label query on one image, example query on
a grid of the active training set), the target always in view, then guesses; the survey page says
whether the guess was right. Each finished dialog is learned from at once (a one-dialog
TrainBarrier)."""
from __future__ import annotations

import numpy as np

from schemas.codec import encode
from schemas.messages import DialogState, HierarchyReset, HierarchyState, Outcome, TrainBarrier
from services.skills.hierarchy.hierarchy_model import hierarchy_model
from services.worlds.context import policy_pool_cache, world_and_features

HUMAN_STUDY = {"split_fractions": [0.03, 0.03, 0.03], "active_images": 100, "max_turns": 20}
EXAMPLES_SHOWN = 4  # example images of an attribute on a clarification page


class WebSkill:
    consent_first = True
    chat = False
    noun = "image"

    @staticmethod
    def load_world(settings):
        return world_and_features(settings)[0]

    def __init__(self, dialogs):
        self.dialogs = dialogs
        self.ready = False  # until the trainer's reset of the agent
        cache = policy_pool_cache(dialogs.settings)
        self.labels = cache.labels
        self.pools = cache.pools(dialogs.settings.seed, HUMAN_STUDY["split_fractions"], [])["test"]

    def prepare(self) -> None:
        """The trainer pretrains and resets the agent (static levels, frozen)."""
        dialogs = self.dialogs
        reset = HierarchyReset(agent=dialogs.agent, request=f"{dialogs.agent}/reset/web", phase="testing",
                               levels=["static", "static", "static"], seed=dialogs.settings.seed,
                               split_seed=dialogs.settings.seed, split_fractions=HUMAN_STUDY["split_fractions"],
                               pretrain_epochs=dialogs.pretrain_epochs, rewards=[25.0, -25.0, -1.0])
        dialogs.client.await_versions(reset, reset.request, {hierarchy_model(dialogs.agent): [
            "grounding", "selection", "policy"]}, timeout=600.0)
        self.ready = True

    def first_state(self, bus_session: str, rng: np.random.Generator) -> tuple[DialogState, int]:
        target = int(rng.choice(self.pools["classifier-test"]))
        hierarchy = HierarchyState(dialog_seed=bus_session, split="test", split_seed=self.dialogs.settings.seed,
                                   split_fractions=HUMAN_STUDY["split_fractions"], max_turns=HUMAN_STUDY["max_turns"],
                                   active_images=HUMAN_STUDY["active_images"], one_attribute=True)
        return DialogState(session=bus_session, agent=self.dialogs.agent, round=0, training=False, test_objects=[],
                           train_objects=[], phase="testing", hierarchy=hierarchy, kind="hierarchy"), target

    def train_images(self, session) -> list[int]:
        h = session.state.hierarchy
        return [int(i) for i in self.pools["classifier-train"][h.train_positions]]

    def page(self, session, act) -> dict:
        target = session.target
        if act is None:
            return {"kind": "describe", "act": "description", "text": "Describe this image with one property, in a "
                    "few words.", "images": [target]}
        if act.act == "guess":
            return {"kind": "guess", "act": "guess", "text": "Is this the image you were looking for?",
                    "images": [act.guess], "target": target}
        h = act.state.hierarchy
        name = self.dialogs.world.attributes[h.pending.attribute]
        question = {"act": act.act, "property": name, "target": target,
                    "progress": f"Question {len(h.asked) + 1} of at most {h.max_turns}"}
        if act.act == "clarification":
            having = [int(i) for i in self.pools["classifier-train"] if self.labels[i, h.pending.attribute]]
            examples = [int(i) for i in np.random.default_rng(h.pending.attribute).permutation(having)[:EXAMPLES_SHOWN]]
            return {**question, "kind": "yes-no", "can_tell": True, "images": examples,
                    "text": f"Does the property '{name}' apply to your image?",
                    "note": f"Other images that have '{name}', as examples:"}
        learning = "This question helps the system learn the word: it is about the images here, not yours."
        if act.act == "label_query":
            image = self.train_images(session)[h.pending.image]
            return {**question, "kind": "yes-no", "can_tell": True, "images": [image], "note": learning,
                    "text": f"Does the property '{name}' apply to the image below?"}
        return {**question, "kind": "pick", "images": self.train_images(session), "note": learning,
                "text": f"Click an image that has the property '{name}', or 'none of these'."}

    def delivered(self, outcome: Outcome) -> None:
        """The trainer stored the outcome: the dialog is learned from at once."""
        dialogs = self.dialogs
        barrier = TrainBarrier(agent=dialogs.agent, batch=f"{outcome.state.session}/learn",
                               sessions=[outcome.state.session], policy=hierarchy_model(dialogs.agent))
        dialogs.client.bus.publish(barrier.key(dialogs.client.ns), encode(barrier))
