"""What a web session says and shows, per setup (no HTTP here; the bus through a DialogClient).

- human-study (chapter 7): the person sees a target image and describes it; the chapter 6
  dialog asks one question per page (clarification with example images of the attribute, label
  query on one image, example query on a grid of the active training set), then guesses; an
  exit survey gives a completion code.
- objects (chapter 4): the person sees the test objects, describes one, answers label and
  example queries, and says whether the guess was right.
- commands (chapter 3): the person gives a command and answers the robot.

Form answers become the utterances a simulated user would type ("yes", "this one: 12",
"none of these"), so every human answer travels, is recorded and is learned from exactly like
a simulated one. A turn the services do not answer in time is kept and re-sent.
"""
from __future__ import annotations

import dataclasses
import secrets

import numpy as np

from schemas.codec import encode
from schemas.messages import DialogState, HierarchyReset, HierarchyState, Outcome, SurveyResponse, TrainBarrier
from services.gateway.sessions import WebSession
from services.simulator.client import DialogTimeout
from services.simulator.experiments.commands import dialog_state as command_state
from services.trainer.hierarchy_model import hierarchy_model

HUMAN_STUDY = {"split_fractions": [0.03, 0.03, 0.03], "active_images": 100, "max_turns": 20}
EXAMPLES_SHOWN = 4  # example images of an attribute on a clarification page
TEST_OBJECTS, TRAIN_OBJECTS = 4, 8  # objects setup


def object_dialog_state(world, session: str, agent: str, rng: np.random.Generator, test_size: int = TEST_OBJECTS,
                        train_size: int = TRAIN_OBJECTS) -> DialogState:
    """A chapter 4 dialog's first state: test objects the target is among, training objects the
    system may ask about, and the dialog's seed, all drawn from `rng`."""
    objects = rng.choice(world.n_objects, test_size + train_size, replace=False)
    test, train = [int(o) for o in objects[:test_size]], [int(o) for o in objects[test_size:]]
    return DialogState(session=session, agent=agent, round=0, training=True, test_objects=test, train_objects=train,
                       seed=int(rng.integers(2**31)))


class WebDialogs:
    def __init__(self, client, settings, setup: str, agent: str, world, reply_timeout: float = 30.0,
                 pretrain_epochs: int = 30, user: str = ""):
        from services.worlds.context import policy_pool_cache
        self.client, self.settings, self.setup, self.agent, self.world = client, settings, setup, agent, world
        self.reply_timeout = reply_timeout
        self.user = user  # commands: whom "me" names
        self.pretrain_epochs = pretrain_epochs
        self.ready = setup != "human-study"  # human-study waits for the trainer's reset of the agent
        if setup == "human-study":
            cache = policy_pool_cache(settings)
            self.labels = cache.labels
            self.pools = cache.pools(settings.seed, HUMAN_STUDY["split_fractions"], [])["test"]

    def prepare(self) -> None:
        """Human-study: the trainer pretrains and resets the agent (static levels, frozen)."""
        if self.setup != "human-study":
            return
        reset = HierarchyReset(agent=self.agent, request=f"{self.agent}/reset/web", phase="testing",
                               levels=["static", "static", "static"], seed=self.settings.seed,
                               split_seed=self.settings.seed, split_fractions=HUMAN_STUDY["split_fractions"],
                               pretrain_epochs=self.pretrain_epochs, rewards=[25.0, -25.0, -1.0])
        self.client.await_versions(reset, reset.request, {hierarchy_model(self.agent): ["grounding", "selection",
                                                                                        "policy"]}, timeout=600.0)
        self.ready = True

    # -- sessions -------------------------------------------------------------------------
    def first_state(self, bus_session: str) -> tuple[DialogState, int]:
        """The dialog's first state and its target (-1 for commands)."""
        rng = np.random.default_rng(secrets.randbits(64))  # one per dialog: requests run on several threads
        if self.setup == "commands":
            return command_state(bus_session, self.agent, bus_session, False, explore=False, beam_size=10,
                                 speaker=self.user), -1
        if self.setup == "objects":
            state = object_dialog_state(self.world, bus_session, self.agent, rng)
            return state, int(rng.choice(state.test_objects))
        target = int(rng.choice(self.pools["classifier-test"]))
        hierarchy = HierarchyState(dialog_seed=bus_session, split="test", split_seed=self.settings.seed,
                                   split_fractions=HUMAN_STUDY["split_fractions"], max_turns=HUMAN_STUDY["max_turns"],
                                   active_images=HUMAN_STUDY["active_images"], one_attribute=True)
        return DialogState(session=bus_session, agent=self.agent, round=0, training=False, test_objects=[],
                           train_objects=[], phase="testing", hierarchy=hierarchy), target

    def start(self, store) -> WebSession:
        """A new dialog; its bus name is not the cookie's id, so logs never carry the cookie."""
        state, target = self.first_state(f"web-{secrets.token_hex(6)}")
        return store.new(self.setup, state, target)

    def say(self, session: WebSession, text: str) -> None:
        """Send the person's turn and wait for the system's act; if the services do not answer in
        time, keep the turn to re-send (`retry`)."""
        session.pending = text
        session.transcript.append(("you", text))
        self._send(session)

    def retry(self, session: WebSession) -> None:
        if session.pending is not None:
            self._send(session)

    def _send(self, session: WebSession) -> None:
        client, name = self.client, session.state.session
        client.open(name)
        try:
            client.say(session.state, session.pending)
            act = client.wait_act(name, self.reply_timeout)
        except DialogTimeout:
            return  # pending stays: the page says the services are away and offers to retry
        finally:
            client.close(name)
        session.pending = None
        session.act = act
        session.state = dataclasses.replace(act.state, turn=act.state.turn + 1)
        session.transcript.append(("robot", act.text))

    # -- what the page shows ----------------------------------------------------------------
    def attribute(self, index: int) -> str:
        return self.world.attributes[index]

    def train_images(self, session: WebSession) -> list[int]:
        h = session.state.hierarchy
        return [int(i) for i in self.pools["classifier-train"][h.train_positions]]

    def page(self, session: WebSession) -> dict:
        """The page's kind (which answers it takes), its text and the ids of the images it shows."""
        act = session.act
        if session.survey is not None:
            return {"kind": "done", "text": "Thank you!", "images": [], "code": session.completion_code}
        if session.finished:
            return {"kind": "survey", "text": "A few questions about the system.", "images": []}
        if session.pending is not None:
            return {"kind": "waiting", "text": "The system is not answering right now. Your answer is kept: try again "
                    "in a moment.", "images": []}
        if act is None:
            if self.setup == "human-study":
                return {"kind": "describe", "text": "Describe this image with one property, in a few words.",
                        "images": [session.target]}
            if self.setup == "objects":
                return {"kind": "describe", "text": "Describe the highlighted object so that the system can find it "
                        "among the others.", "images": session.state.test_objects, "target": session.target}
            return {"kind": "describe", "text": "What should the robot do? (e.g. bring Dave a coffee)", "images": []}
        if self.setup == "commands":
            if act.command is not None and act.command.kind == "execute":
                return {"kind": "confirm-action", "text": act.text + " Did I get it right?", "images": []}
            return {"kind": "reply", "text": act.text, "images": []}
        if self.setup == "objects":
            if act.act == "guess":
                return {"kind": "guess", "text": f"{act.text} Is this the object?", "images": [act.guess]}
            if act.act == "label_query":
                return {"kind": "yes-no", "text": act.text, "images": [act.query.object_id]}
            if act.act == "example_query":
                return {"kind": "pick", "text": act.text, "images": session.state.train_objects}
            return {"kind": "describe", "text": act.text, "images": session.state.test_objects,
                    "target": session.target}
        h = act.state.hierarchy
        if act.act == "guess":
            return {"kind": "guess", "text": "Is this the image you were looking for?", "images": [act.guess]}
        name = self.attribute(h.pending.attribute)
        if act.act == "clarification":
            having = [int(i) for i in self.pools["classifier-train"] if self.labels[i, h.pending.attribute]]
            examples = [int(i) for i in np.random.default_rng(h.pending.attribute).permutation(having)[:EXAMPLES_SHOWN]]
            return {"kind": "yes-no", "text": f"Does the property '{name}' apply to the product you want?",
                    "images": examples, "note": f"Images that have '{name}':"}
        if act.act == "label_query":
            image = self.train_images(session)[h.pending.image]
            return {"kind": "yes-no", "text": f"Does the property '{name}' apply to the image below?", "images": [image]}
        return {"kind": "pick", "text": f"Click the image that has the property '{name}', or 'none of these'.",
                "images": self.train_images(session)}

    def visible_images(self, session: WebSession) -> set[int]:
        page = self.page(session)
        return set(page["images"]) | ({session.target} if session.target >= 0 else set())

    # -- answers ------------------------------------------------------------------------------
    def answer_text(self, page: dict, value: str | int | None) -> str:
        """A page's answer as the utterance a simulated user would type."""
        if page["kind"] == "pick":
            return "none of these" if value is None else f"this one: {value}"
        return str(value)

    def finish(self, session: WebSession, right: bool) -> None:
        """The person said whether the guess (or the action) was right: report the outcome; the
        trainer stores its labels, and a human-study dialog is learned from at once."""
        act, state = session.act, session.act.state
        guess = act.guess if act.guess is not None else -1
        self.client.report(Outcome(state=state, target=session.target if self.setup != "commands" else -1,
                                   guess=guess, success=right), timeout=self.reply_timeout)
        session.outcome = right
        session.transcript.append(("you", "yes" if right else "no"))
        if self.setup == "human-study":
            barrier = TrainBarrier(agent=self.agent, batch=f"{state.session}/learn", sessions=[state.session],
                                   policy=hierarchy_model(self.agent))
            self.client.bus.publish(barrier.key(self.client.ns), encode(barrier))

    def survey(self, session: WebSession, answers: dict[str, int], comment: str) -> None:
        session.completion_code = secrets.token_hex(4).upper()
        response = SurveyResponse(session=session.state.session, agent=self.agent, answers=answers, comment=comment,
                                  completion_code=session.completion_code, success=bool(session.outcome))
        self.client.bus.publish(response.key(self.client.ns), encode(response))
        session.survey = answers
