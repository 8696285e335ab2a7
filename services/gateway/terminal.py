"""`opal chat`: a person talks to the running services from a terminal. Every turn goes over the
bus like a simulated user's (and so is recorded), and each finished dialog is reported to the
trainer, which learns from it.

- `--domain commands` (chapter 3): give a command ("bring bob a coffee"), answer the robot's
  questions; when it acts, say whether it got it right. Who is speaking (`--user`, else asked
  once) travels in the dialog state, so "bring me a coffee" and "go to my office" resolve.
- `--domain objects` (chapters 4-5): the objects in front of you are listed with their
  attributes; think of one, describe it, answer the robot's questions, and say which one it was.
Type `quit` (or end the input) to leave; a dialog left unfinished counts as given up.
"""
from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np

from schemas.messages import Outcome
from services.gateway.dialogs import object_dialog_state
from services.nlu.answers import parse_example, parse_yes_no
from services.nlu.ccg.lexicon import person_named
from services.simulator.client import DialogFailed
from services.simulator.experiments.commands import dialog_state

QUIT = {"quit", "exit", "bye"}


class Left(Exception):
    """The person quit."""


def asker(read: Callable[[str], str]) -> Callable[[str], str]:
    def ask(prompt: str) -> str:
        try:
            line = read(prompt).strip()
        except EOFError:
            raise Left from None
        if line.lower() in QUIT:
            raise Left
        return line
    return ask


def ask_speaker(world, ask: Callable[[str], str], write: Callable[[str], None]) -> str:
    """Who is talking, asked once; "" (and "me" will not be understood) if the answer names nobody."""
    answer = ask("robot> Who are you? (your name in the building, e.g. alice) ")
    speaker = person_named(world, answer)
    if speaker is None:
        write(f"robot> I don't know {answer!r} here, so I won't know who \"me\" is.")
        return ""
    person = world.people[speaker]
    write(f"robot> Hello, {person.first} {person.last}.")
    return speaker


def chat_commands(client, agent: str, policy: str, read: Callable[[str], str], write: Callable[[str], None],
                  timeout: float = 60.0, world=None, speaker: str | None = None) -> int:
    """Command dialogs until the person quits; returns how many were finished. `speaker`: who is
    talking (a person id of `world`), or None to ask once."""
    ask, finished, stamp = asker(read), 0, time.strftime("%Y%m%d-%H%M%S")
    if speaker is None:
        try:
            speaker = ask_speaker(world, ask, write)
        except Left:
            return finished
    write("robot> What should I do? (type quit to leave)")
    while True:
        try:
            text = ask("you> ")
        except Left:
            return finished
        session = f"chat-{agent}-{stamp}-{finished}"
        state = dialog_state(session, agent, session, policy == "static", explore=False, beam_size=10,
                             speaker=speaker)
        client.open(session)
        try:
            while True:
                client.say(state, text)
                act = client.wait_act(session, timeout)
                state = act.state
                write(f"robot> {act.text}")
                if act.command.kind == "execute":
                    right = parse_yes_no(ask("robot> Did I get it right? [yes/no] ")) is True
                    client.report(Outcome(state=state, target=-1, guess=-1, success=right), timeout=timeout)
                    finished += 1
                    write("robot> Thanks! What else can I do?" if right else "robot> Sorry. What should I do?")
                    break
                text = ask("you> ")
        except DialogFailed as exc:
            write(f"robot> Sorry, something went wrong: {exc}.")
            return finished
        except Left:
            client.report(Outcome(state=state, target=-1, guess=-1, success=False, gave_up=True), timeout=timeout)
            return finished
        finally:
            client.close(session)


def chat_objects(client, world, agent: str, read: Callable[[str], str], write: Callable[[str], None],
                 seed: int = 0, test_size: int = 4, train_size: int = 8, timeout: float = 60.0) -> int:
    """Chapter 4's object dialogs until the person quits; returns how many were finished. A
    question lists the objects it asks about (with their attributes, as the object list shows
    them) before asking, and says how to answer it."""
    ask, finished, stamp = asker(read), 0, time.strftime("%Y%m%d-%H%M%S")
    rng = np.random.default_rng(seed)

    def show(objects: list[int]) -> None:
        for o in objects:
            write(f"  object {o}: {', '.join(a for a in world.attributes if world.has(o, a))}")
    while True:
        session = f"chat-{agent}-{stamp}-{finished}"
        state = object_dialog_state(world, session, agent, rng, test_size, train_size)
        test = state.test_objects
        write("robot> The objects in front of us:")
        show(test)
        write("robot> Think of one of them and describe it to me (type quit to leave).")
        client.open(session)
        try:
            text, shown = ask("you> "), None
            while True:
                client.say(state, text)
                act = client.wait_act(session, timeout)
                if act.act == "guess":
                    write(f"robot> {act.text}")
                    answer = ask(f"robot> Which object was it? {test} ")
                    target = next((o for o in test if str(o) in answer.split()), -1)
                    client.report(Outcome(state=act.state, target=target, guess=act.guess,
                                          success=target == act.guess), timeout=timeout)
                    write("robot> I got it right!" if target == act.guess else "robot> Sorry, I guessed wrong.")
                    finished += 1
                    break
                query = act.query
                if query is not None and query != shown:  # a question asked again is not listed again
                    write("robot> Look at this one:" if query.kind == "label" else "robot> Look at these:")
                    show([query.object_id] if query.kind == "label" else act.state.train_objects)
                    shown = query
                write(f"robot> {act.text}")
                state = dataclasses.replace(act.state, turn=act.state.turn + 1)
                text = ask("you [yes / no / can't tell]> " if query is not None and query.kind == "label" else
                           "you [a number / none of these]> " if query is not None else "you> ")
                while query is not None and query.kind == "example" and parse_example(text, act.state.train_objects) \
                        is None and parse_yes_no(text):  # "yes" to "which of these ...?"
                    text = ask("robot> Which one? Type its number, or 'none of these'.\nyou> ")
        except DialogFailed as exc:
            write(f"robot> Sorry, something went wrong: {exc}.")
            return finished
        except Left:
            return finished
        finally:
            client.close(session)
