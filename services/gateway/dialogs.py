"""What a web session says and shows, per setup (no HTTP here; the bus through a DialogClient).

- human-study (chapter 7): instructions and consent first; the person sees a target image and
  describes it; the chapter 6 dialog asks one question per page (clarification with example
  images of the attribute, label query on one image, example query on a grid of the active
  training set), the target always in view, then guesses; the survey page says whether the
  guess was right, and submitting it gives a completion code.
- objects (chapter 4): the person sees the test objects, describes the highlighted one, answers
  label and example queries about the objects shown, and says whether the guess was right.
- commands (chapter 3): the person gives a command and answers the robot.

Form answers become the utterances a simulated user would type ("yes", "this one: 12",
"none of these", "I can't tell"), so every human answer travels, is recorded and is learned
from exactly like a simulated one; each is also logged as a StudyAnswer with the property word
and the images its page showed. A turn the services do not answer in time is kept and re-sent;
a service's error on it is shown as what it is. The guess's answer (the dialog's Outcome) is
kept in the session until the trainer has stored it: if the trainer is slow, the survey page
says so and the gateway sends it again in the background (`deliver`).
"""
from __future__ import annotations

import dataclasses
import logging
import secrets

import numpy as np

from schemas.codec import encode
from schemas.messages import DialogState, HierarchyReset, HierarchyState, Outcome, StudyAnswer, SurveyResponse, \
    TrainBarrier
from services.gateway.sessions import CANNOT_TELL, WebSession
from services.policy.static import agent_for
from services.simulator.client import DialogFailed, DialogTimeout
from services.simulator.experiments.commands import dialog_state as command_state
from services.trainer.hierarchy_model import hierarchy_model

log = logging.getLogger("gateway")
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
        if setup == "objects":
            self.budget = agent_for(agent).budget  # raises for a name that is not a chapter 4 agent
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
        """A new dialog; its bus name is not the cookie's id, so logs never carry the cookie.
        Human-study dialogs begin with the instructions and consent page."""
        state, target = self.first_state(f"web-{secrets.token_hex(6)}")
        return store.new(self.setup, state, target, consented=self.setup != "human-study")

    def answer(self, session: WebSession, page: dict, answer: str, text: str, keep=lambda session: None) -> None:
        """The person's answer to `page` (as shown: "yes", "can't tell", an image id, the text
        typed), logged with what the page showed, and sent as the utterance `text`. `keep(session)`
        is called once the answer is in the session, before waiting for the services."""
        self.record(session, page, answer)
        self.say(session, text, keep)

    def record(self, session: WebSession, page: dict, answer: str) -> None:
        images = ([page["target"]] if page.get("target", -1) >= 0 else []) + list(page["images"])
        record = StudyAnswer(session=session.state.session, agent=self.agent, turn=session.state.turn,
                             act=page["act"], question=page["text"], property=page.get("property", ""),
                             images=list(dict.fromkeys(images)), answer=answer)
        self.client.bus.publish(record.key(self.client.ns), encode(record))

    def say(self, session: WebSession, text: str, keep=lambda session: None) -> None:
        """Send the person's turn and wait for the system's act; if the services do not answer in
        time, keep the turn to re-send (`retry`)."""
        session.pending = text
        session.transcript.append(("you", text))
        keep(session)
        self._send(session)

    def retry(self, session: WebSession) -> None:
        if session.pending is not None:
            self._send(session)

    def _send(self, session: WebSession) -> None:
        client, name = self.client, session.state.session
        session.failure = None
        client.open(name)
        try:
            client.say(session.state, session.pending)
            act = client.wait_act(name, self.reply_timeout)
        except DialogTimeout:
            return  # pending stays: the page says the services are away and offers to retry
        except DialogFailed as exc:  # pending stays too, and the page says what went wrong
            session.failure = str(exc)
            log.warning("session %s: %s", name, exc)
            return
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
        """The page: its kind (which answers it takes), the act it answers (for the log), its
        text, the ids of the images it shows, and, on question pages, the target to keep in view
        (`target`), the property asked about and the progress line."""
        act = session.act
        if not session.consented:
            return {"kind": "consent", "act": "consent", "text": "Before you start", "images": []}
        if session.survey is not None:
            return {"kind": "done", "act": "", "text": "Thank you!", "images": [], "code": session.completion_code}
        if session.finished:
            return {"kind": "survey", "act": "", "text": "A few questions about the system.", "images": [],
                    **self.result(session)}
        if session.failure is not None:
            return {"kind": "failed", "act": "", "text": f"Sorry, something went wrong on our side: "
                    f"{session.failure}. Your answer is kept: try again, or tell the study's organisers.",
                    "images": []}
        if session.pending is not None:
            return {"kind": "waiting", "act": "", "text": "The system is not answering right now. Your answer is "
                    "kept: try again in a moment.", "images": []}
        if self.setup == "commands":
            return self._command_page(act)
        if self.setup == "objects":
            return self._object_page(session, act)
        return self._study_page(session, act)

    def _command_page(self, act) -> dict:
        if act is None:
            return {"kind": "describe", "act": "command", "text": "What should the robot do? (e.g. bring Dave a "
                    "coffee)", "images": []}
        if act.command is not None and act.command.kind == "execute":
            return {"kind": "confirm-action", "act": "execute", "text": act.text + " Did I get it right?",
                    "images": []}
        return {"kind": "reply", "act": act.act, "text": act.text, "images": []}

    def _object_page(self, session: WebSession, act) -> dict:
        """Chapter 4: the question names the object it shows, in the person's own word."""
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

    def _study_page(self, session: WebSession, act) -> dict:
        target = session.target
        if act is None:
            return {"kind": "describe", "act": "description", "text": "Describe this image with one property, in a "
                    "few words.", "images": [target]}
        if act.act == "guess":
            return {"kind": "guess", "act": "guess", "text": "Is this the image you were looking for?",
                    "images": [act.guess], "target": target}
        h = act.state.hierarchy
        name = self.attribute(h.pending.attribute)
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

    def result(self, session: WebSession) -> dict:
        """After the guess: whether it was the target (which the gateway knows), for the page."""
        guess = session.act.guess if session.act is not None else None
        if self.setup == "commands" or guess is None:
            return {}
        right = guess == session.target
        return {"result": "right" if right else "wrong", "images": [] if right else [session.target, guess]}

    def visible_images(self, session: WebSession) -> set[int]:
        page = self.page(session)
        return set(page["images"]) | ({session.target} if session.target >= 0 else set())

    # -- answers ------------------------------------------------------------------------------
    def answer_text(self, page: dict, value: str | int | None) -> str:
        """A page's answer as the utterance a simulated user would type."""
        if page["kind"] == "pick":
            return "none of these" if value is None else f"this one: {value}"
        return "I can't tell" if value == CANNOT_TELL else str(value)

    def finish(self, session: WebSession, said_right: bool, keep=lambda session: None) -> None:
        """The person said whether the guess (or the action) was right: report the outcome; the
        trainer stores its labels, and a human-study dialog is learned from at once. A guess is
        right when it is the target the gateway showed (a slip of the person's finger is in the
        StudyAnswer, not in the reward); an action, when the person says so. `keep(session)` is
        called once the outcome is in the session, before waiting for the trainer."""
        act, state = session.act, session.act.state
        guess = act.guess if act.guess is not None else -1
        right = said_right if self.setup == "commands" else guess == session.target
        session.unreported = Outcome(state=state, target=session.target if self.setup != "commands" else -1,
                                     guess=guess, success=right)
        session.outcome = right
        session.transcript.append(("you", "yes" if said_right else "no"))
        keep(session)
        self.deliver(session, self.reply_timeout)

    def deliver(self, session: WebSession, timeout: float) -> bool:
        """Report the session's kept Outcome and wait up to `timeout` for the trainer to store its
        labels; True once stored (then a human-study dialog's one-dialog TrainBarrier follows).
        The Outcome stays kept (and is sent again by the next call) until then: labels
        deduplicate, so sending it twice stores nothing twice."""
        outcome = session.unreported
        if outcome is None:
            return True
        try:
            self.client.report(outcome, timeout=timeout)
        except DialogTimeout:
            log.warning("session %s: the trainer has not stored the outcome yet; kept, sent again later",
                        outcome.state.session)
            return False
        session.unreported = None
        if self.setup == "human-study":
            barrier = TrainBarrier(agent=self.agent, batch=f"{outcome.state.session}/learn",
                                   sessions=[outcome.state.session], policy=hierarchy_model(self.agent))
            self.client.bus.publish(barrier.key(self.client.ns), encode(barrier))
        return True

    def survey(self, session: WebSession, answers: dict[str, int], comment: str) -> None:
        session.completion_code = secrets.token_hex(4).upper()
        response = SurveyResponse(session=session.state.session, agent=self.agent, answers=answers, comment=comment,
                                  completion_code=session.completion_code, success=bool(session.outcome))
        self.client.bus.publish(response.key(self.client.ns), encode(response))
        session.survey = answers
