"""What a web session says and shows (no HTTP here; the bus through a DialogClient). What is
particular to a setup is its skill's (services/skills/<kind>/web.py): human-study (chapter 7's
study, the hierarchy skill), objects (chapter 4) and commands (chapter 3).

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
import importlib
import logging
import secrets

import numpy as np

from schemas.codec import encode
from schemas.messages import DialogState, Outcome, StudyAnswer, SurveyResponse
from services.gateway.sessions import CANNOT_TELL, WebSession
from services.runtime.client import DialogFailed, DialogTimeout

log = logging.getLogger("gateway")
SETUP_SKILLS = {"human-study": "hierarchy", "objects": "objects", "commands": "commands"}


def web_skill(setup: str):
    """The WebSkill class of a setup's skill."""
    return importlib.import_module(f"services.skills.{SETUP_SKILLS[setup]}.web").WebSkill


class WebDialogs:
    def __init__(self, client, settings, setup: str, agent: str, world, reply_timeout: float = 30.0,
                 pretrain_epochs: int = 30, user: str = ""):
        self.client, self.settings, self.setup, self.agent, self.world = client, settings, setup, agent, world
        self.reply_timeout = reply_timeout
        self.user = user  # commands: whom "me" names
        self.pretrain_epochs = pretrain_epochs
        self.skill = web_skill(setup)(self)

    @property
    def ready(self) -> bool:
        """Whether dialogs can start (human-study waits for the trainer's reset of the agent)."""
        return self.skill.ready

    def prepare(self) -> None:
        self.skill.prepare()

    # -- sessions -------------------------------------------------------------------------
    def first_state(self, bus_session: str) -> tuple[DialogState, int]:
        """The dialog's first state and its target (-1 for commands)."""
        rng = np.random.default_rng(secrets.randbits(64))  # one per dialog: requests run on several threads
        return self.skill.first_state(bus_session, rng)

    def start(self, store) -> WebSession:
        """A new dialog; its bus name is not the cookie's id, so logs never carry the cookie.
        Human-study dialogs begin with the instructions and consent page."""
        state, target = self.first_state(f"web-{secrets.token_hex(6)}")
        return store.new(self.setup, state, target, consented=not self.skill.consent_first)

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
        return self.skill.page(session, act)

    def result(self, session: WebSession) -> dict:
        """After the guess: whether it was the target (which the gateway knows), for the page."""
        guess = session.act.guess if session.act is not None else None
        if session.target < 0 or guess is None:  # commands: no target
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
        StudyAnswer, not in the reward); an action (commands: no target), when the person says so.
        `keep(session)` is called once the outcome is in the session, before waiting for the trainer."""
        act, state = session.act, session.act.state
        guess = act.guess if act.guess is not None else -1
        right = guess == session.target if session.target >= 0 else said_right
        session.unreported = Outcome(state=state, target=session.target, guess=guess, success=right)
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
        self.skill.delivered(outcome)
        return True

    def survey(self, session: WebSession, answers: dict[str, int], comment: str) -> None:
        session.completion_code = secrets.token_hex(4).upper()
        response = SurveyResponse(session=session.state.session, agent=self.agent, answers=answers, comment=comment,
                                  completion_code=session.completion_code, success=bool(session.outcome))
        self.client.bus.publish(response.key(self.client.ns), encode(response))
        session.survey = answers
