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
from services.skills.objects.answers import parse_example, parse_yes_no
from services.skills.commands.ccg.lexicon import person_named
from services.runtime.actions import Actions
from services.runtime.client import DialogFailed, DialogTimeout
from services.skills.commands.command_wire import failure_text
from services.skills.commands import command_dialog_state
from services.skills.objects import object_dialog_state

QUIT = {"quit", "exit", "bye"}
THINKING_S = 2.0  # a reply slower than this is announced, so the person knows the robot is at work


class Left(Exception):
    """The person quit."""


def asker(read: Callable[[str], str]) -> Callable[[str], str]:
    """Asks until the person types something (an empty line sends nothing: the prompt comes again)."""
    def ask(prompt: str) -> str:
        line = ""
        while not line:
            try:
                line = read(prompt).strip()
            except EOFError:
                raise Left from None
        if line.lower() in QUIT:
            raise Left
        return line
    return ask


def ask_until(ask: Callable[[str], str], prompt: str, again: str, understood: Callable[[str], bool]) -> str:
    """The first answer `understood` accepts; any other gets `again` (an answer the chat could only
    guess at, e.g. a new command typed instead of yes or no, is never taken for one)."""
    answer = ask(prompt)
    while not understood(answer):
        answer = ask(again)
    return answer


def reply(client, session: str, timeout: float, write: Callable[[str], None]):
    """The system's act; a line saying the robot is thinking once it takes longer than THINKING_S
    (the first turn of a fresh deployment can take many seconds)."""
    if timeout <= THINKING_S:
        return client.wait_act(session, timeout)
    try:
        return client.wait_act(session, THINKING_S)
    except DialogTimeout:
        write("robot> (thinking…)")
        return client.wait_act(session, timeout - THINKING_S)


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
                  timeout: float = 60.0, world=None, speaker: str | None = None, actions: Actions | None = None) -> int:
    """Command dialogs until the person quits; returns how many were finished. `speaker`: who is
    talking (a person id of `world`), or None to ask once. `actions`: where an executed goal is
    acted out (services/runtime/actions.py); what the executor did is said and kept in the Outcome."""
    ask, finished, stamp = asker(read), 0, time.strftime("%Y%m%d-%H%M%S")
    if speaker is None:
        try:
            speaker = ask_speaker(world, ask, write)
        except Left:
            return finished
    if world is not None:
        rooms = [place.names[0] for place in world.places.values() if place.owner is None]
        write(f"robot> I can go to someone's office or to the {', the '.join(rooms)}, or bring someone one of "
              f"these: {', '.join(item.names[0] for item in world.items.values())}.")
    write("robot> What should I do? (type quit to leave)")
    while True:
        try:
            text = ask("you> ")
        except Left:
            return finished
        session = f"chat-{agent}-{stamp}-{finished}"
        state = command_dialog_state(session, agent, session, policy == "static", explore=False, beam_size=10,
                             speaker=speaker)
        client.open(session)
        try:
            while True:
                client.say(state, text)
                act = reply(client, session, timeout, write)
                state = act.state
                write(f"robot> {act.text}")
                if act.command.kind == "execute":
                    done = actions.perform(session, act.command, speaker or "") if actions is not None else None
                    if done is not None:
                        write("robot> Done." if done.success else
                              f"robot> {failure_text(world, act.command.action, act.command.args, done.reason)}")
                    right = parse_yes_no(ask_until(ask, "robot> Did I get it right? [yes/no] ",
                                                   "robot> Please answer yes or no: did I get it right? [yes/no] ",
                                                   lambda answer: parse_yes_no(answer) is not None))
                    client.report(Outcome(state=state, target=-1, guess=-1, success=right, action_result=done),
                                  timeout=timeout)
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

    file_of = getattr(world, "file_of", None)  # a folder world's objects are the person's photos: named by file

    def show(objects: list[int]) -> None:
        for o in objects:
            file = f" ({file_of(o)})" if file_of else ""
            write(f"  object {o}{file}: {', '.join(a for a in world.attributes if world.has(o, a))}")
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
                act = reply(client, session, timeout, write)
                if act.act == "guess":
                    write(f"robot> {act.text}")
                    answer = ask_until(ask, f"robot> Which object was it? {test} ",
                                       f"robot> Please type the number of the object you described: {test} ",
                                       lambda answer: parse_example(answer, test) not in (None, "none"))
                    target = parse_example(answer, test)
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
