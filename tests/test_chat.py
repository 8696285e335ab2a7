"""`opal chat`: a person's terminal dialogs over the running services (real processes, Zenoh on
loopback), recorded and learned from like any other."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys

import pytest

from replay.reader import iter_records
from schemas.codec import decode
from schemas.messages import ModelVersion
from services.gateway.terminal import chat_commands, chat_objects
from services.runtime.launch import stop_supervisor
from services.runtime.client import DialogClient
from services.skills.commands.command_learning import CommandDialogLog
from services.worlds.context import world_and_features
from services.worlds.office import OfficeWorld
from tests.conftest import opal_up, wait_until


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    root = tmp_path_factory.mktemp("chat")
    patch = pytest.MonkeyPatch()
    patch.setenv("OPAL_HOME", str(root / "home"))
    settings = opal_up(root, "chat", n_objects=240)
    cli = [sys.executable, "-m", "services.cli"]
    from services.runtime.zenoh_bus import ZenohBus
    bus = ZenohBus(endpoint=settings.endpoint)
    yield {"settings": settings, "client": DialogClient(bus, settings.ns), "cli": cli}
    bus.close()
    stop_supervisor(settings.ns)
    patch.undo()


def scripted(replies):
    """A person: each prompt gets the first reply whose pattern matches the robot's last words."""
    said, heard = [], []

    def write(text):
        heard.append(text)

    def read(prompt):
        context = " ".join(heard[-12:]) + " " + prompt
        for pattern, reply in replies:
            if re.search(pattern, context.split("robot>")[-1]):
                said.append(reply(context) if callable(reply) else reply)
                return said[-1]
        raise EOFError
    return read, write, said, heard


def test_a_command_dialog_is_executed_logged_and_learned_from(deployment):
    client, settings = deployment["client"], deployment["settings"]
    answers = iter(["bring robert a coffee"])
    read, write, _, heard = scripted([
        (r"What should I do\? \(type quit", lambda c: next(answers, "quit")),
        (r"Did I get it right", "yes"),
        (r"Thanks!", "quit"),
        (r"You want me to bring the coffee to Robert Brown\?", "yes"),
        (r"\?", "bring robert a coffee"),
    ])
    world = OfficeWorld.load()
    assert chat_commands(client, "chatter", "learned", read, write, timeout=60, world=world, speaker="") == 1
    assert any("I will bring the coffee to Robert Brown" in line for line in heard), heard
    log = CommandDialogLog(settings.run_dir / "commands")
    _, _, ready, outcomes = log.load("chatter")
    assert len(outcomes) == 1 and outcomes[0].success and not ready  # the policy waits for more dialogs
    # continuous schedule: the trainer retrained the parser from the dialog and announced it
    versions = []

    def announced():
        versions[:] = [decode(r.data) for r in iter_records([settings.run_dir]) if r.topic == "ModelVersion"]
        return any(isinstance(v, ModelVersion) and v.name == "chatter.parser" for v in versions)
    assert wait_until(announced, timeout=30)
    assert not any(v.name == "chatter.command-policy" for v in versions)


def test_the_cli_chat_reads_stdin_and_a_dialog_left_open_counts_as_given_up(deployment):
    settings = deployment["settings"]
    done = subprocess.run([*deployment["cli"], "chat", "--domain", "commands", "--agent", "piped", "--user", "alice",
                           *settings.edge_argv()],
                          input="go to the kitchen\n", capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "robot>" in done.stdout and "bye (0 dialogs finished)" in done.stderr
    _, _, _, outcomes = CommandDialogLog(settings.run_dir / "commands").load("piped")
    assert len(outcomes) == 1 and outcomes[0].gave_up and outcomes[0].state.commands.turns[0].text == "go to the kitchen"


def test_the_cli_chat_says_so_in_one_line_when_the_services_stop_answering(deployment):
    settings = deployment["settings"]
    status = subprocess.run([*deployment["cli"], "status", "--ns", settings.ns, "--endpoint", settings.endpoint,
                             "--json"], capture_output=True, text=True, timeout=60)
    nlu = next(s["pid"] for s in json.loads(status.stdout)["services"] if s["service"] == "nlu")
    os.kill(nlu, signal.SIGSTOP)  # nlu hangs (for less than zenoh's 10 s lease, so it still looks live)
    try:
        done = subprocess.run([*deployment["cli"], "chat", "--domain", "commands", "--agent", "frozen", "--user",
                               "alice", "--timeout", "3", *settings.edge_argv()],
                              input="go to the kitchen\n", capture_output=True, text=True, timeout=120)
    finally:
        os.kill(nlu, signal.SIGCONT)
    assert done.returncode == 1, done.stderr[-2000:]
    assert "did not answer within 3 s" in done.stderr and "Traceback" not in done.stderr, done.stderr[-2000:]


def test_an_object_dialog_ends_in_a_guess_the_person_scores(deployment):
    client, settings = deployment["client"], deployment["settings"]
    world, _ = world_and_features(settings)
    shown = []

    def which(context):
        shown.extend(int(n) for n in re.findall(r"object (\d+):", context))
        guess = re.findall(r"I think you mean object (\d+)", context)
        return guess[-1] if guess else "0"
    read, write, said, heard = scripted([
        (r"describe it to me", lambda c: "quit" if said.count("the red one") else "the red one"),
        (r"Which object was it", which),
        (r"Would you use the word", "no"),
        (r"Which of these objects", "none of these"),
        (r"describe the object", "the red one"),
    ])
    assert chat_objects(client, world, "inquisitive-chat", read, write, timeout=60) == 1
    assert heard[0] == "robot> The objects in front of us:" and "I think you mean object" in " ".join(heard)
    assert wait_until(lambda: any(r.topic == "Outcome" and decode(r.data).state.agent == "inquisitive-chat"
                                  for r in iter_records([settings.run_dir])), timeout=30)


def test_object_questions_list_their_objects_use_the_persons_word_and_take_plain_answers(deployment):
    """A baseline agent asks only about the description's predicate: "striped" (stem "stripe")."""
    client, settings = deployment["client"], deployment["settings"]
    world, _ = world_and_features(settings)
    read, write, said, heard = scripted([
        (r"describe it to me", lambda c: "quit" if said.count("striped") else "striped"),
        (r"Which object was it", lambda c: re.findall(r"Which object was it\? \[(\d+)", c)[-1]),
        (r"Would you use the word", "can't tell"),
        (r"Which one\?", "none of these"),
        (r"Which of these objects", "yes"),  # no number: asked which one, not "did not understand"
    ])
    assert chat_objects(client, world, "baseline-striped", read, write, timeout=60) == 1
    questions = [(n, line) for n, line in enumerate(heard)
                 if "Would you use the word" in line or "Which of these" in line]
    assert questions and not any("did not understand" in line for line in heard), heard
    for n, line in questions:
        assert "'striped'" in line and "stripe'" not in line
        if "Would you use the word" in line:  # the object it asks about was listed just before, with attributes
            asked = re.search(r"object (\d+)\?", line).group(1)
            listed = heard[n - 1]
            assert listed.startswith(f"  object {asked}: ") and len(listed) > len(f"  object {asked}: ")
        else:
            assert "none of these" in line and heard[n - 9] == "robot> Look at these:"  # the 8 training objects
            assert all(listed.startswith("  object ") for listed in heard[n - 8:n])


class ScriptedClient:
    """The services, played by a script of SystemActs (what the terminal shows and sends)."""

    def __init__(self, acts):
        self.acts, self.said = acts, []

    def open(self, session):
        pass

    def close(self, session):
        pass

    def say(self, state, text):
        self.said.append(text)

    def wait_act(self, session, timeout):
        return self.acts.pop(0)(self.state_of(session))

    def state_of(self, session):
        from schemas.messages import DialogState
        return DialogState(session=session, agent="baseline-x", round=0, training=True, test_objects=[1, 2],
                           train_objects=[3, 4], words={"stripe": "striped"})

    def report(self, outcome, timeout):
        self.outcome = outcome


def test_a_yes_to_an_example_query_asks_which_one_before_anything_is_sent():
    from schemas.messages import Query, SystemAct
    example = Query("example", "stripe", True)

    class World:
        attributes, n_objects = ["red", "striped"], 4

        def has(self, o, a):
            return (o + len(a)) % 2 == 0
    client = ScriptedClient([
        lambda s: SystemAct(state=s, act="example_query", query=example, text="Which of these objects ...?"),
        lambda s: SystemAct(state=s, act="guess", guess=1, text="I think you mean object 1."),
    ])
    read, write, said, heard = scripted([
        (r"describe it to me", lambda c: "quit" if said.count("striped") else "striped"),
        (r"Which one\?", "number 4"),
        (r"Which of these objects", "yes"),
        (r"Which object was it", lambda c: re.findall(r"Which object was it\? \[(\d+)", c)[-1]),
    ])
    assert chat_objects(client, World(), "baseline-x", read, write, test_size=2, train_size=2) == 1
    assert client.said == ["striped", "number 4"]  # the bare "yes" never went to the services
    assert heard[heard.index("robot> Look at these:") + 1].startswith("  object ")
    assert client.outcome.guess == 1  # the dialog ended and was reported, and the person told the result
    assert ("robot> I got it right!" if client.outcome.success else "robot> Sorry, I guessed wrong.") in heard


def test_a_service_error_ends_the_object_chat_with_the_error_as_it_is():
    from schemas.messages import BusError
    from services.runtime.client import DialogFailed

    class World:
        attributes, n_objects = ["red"], 4

        def has(self, o, a):
            return True

    def fail(state):
        raise DialogFailed(BusError(service="policy", instance="p", source_key="k", count=1,
                                    error="failed: ValueError: unknown agent 'web'"))
    read, write, said, heard = scripted([(r"describe it to me", "red")])
    assert chat_objects(ScriptedClient([fail]), World(), "web", read, write, test_size=2, train_size=2) == 0
    assert heard[-1] == "robot> Sorry, something went wrong: the policy service failed: ValueError: unknown agent 'web'."


def test_an_answer_the_chat_cannot_read_is_asked_again_never_guessed():
    """A new command typed at "did I get it right?", or no number at "which object was it?", is
    asked again instead of being taken for "no" (before: the dialog counted as a failure)."""
    from schemas.messages import CommandAct, SystemAct
    execute = CommandAct("execute", "navigate", {"location": "kitchen"})
    client = ScriptedClient([lambda s: SystemAct(state=s, act="command", text="Okay: I will go to the kitchen.",
                                                 command=execute)])
    read, write, said, heard = scripted([
        (r"Please answer yes or no", "yes"),
        (r"Did I get it right", "take me to the lab"),
        (r"Thanks!", "quit"),
        (r"What should I do\?", "go to the kitchen"),
    ])
    assert chat_commands(client, "x", "learned", read, write, world=OfficeWorld.load(), speaker="") == 1
    assert said == ["go to the kitchen", "take me to the lab", "yes", "quit"] and client.outcome.success
    assert client.said == ["go to the kitchen"]  # the command typed instead of an answer went nowhere

    class World:
        attributes, n_objects = ["red"], 4

        def has(self, o, a):
            return True
    objects = ScriptedClient([lambda s: SystemAct(state=s, act="guess", guess=1, text="I think you mean object 1.")])
    read, write, said, heard = scripted([
        (r"describe it to me", lambda c: "quit" if said.count("red") else "red"),
        (r"Please type the number", lambda c: "none of these" if said.count("none of these") == 0 else
         "it was object " + re.findall(r"described: \[(\d+)", c)[-1]),
        (r"Which object was it", "I don't know"),
    ])
    assert chat_objects(objects, World(), "baseline-x", read, write, test_size=2, train_size=2) == 1
    assert said[1:3] == ["I don't know", "none of these"] and said[3].startswith("it was object ")
    assert objects.outcome.target == int(said[3].split()[-1]) and objects.outcome.guess == 1


def test_an_empty_line_sends_nothing_and_a_slow_reply_says_the_robot_is_thinking():
    from schemas.messages import CommandAct, SystemAct
    from services.gateway import terminal
    from services.runtime.client import DialogTimeout

    class SlowClient(ScriptedClient):
        def wait_act(self, session, timeout):
            if timeout <= terminal.THINKING_S:  # the reply comes after the first wait
                raise DialogTimeout("not yet")
            return super().wait_act(session, timeout)
    client = SlowClient([lambda s: SystemAct(state=s, act="command", text="Okay: I will go to the lab.",
                                             command=CommandAct("execute", "navigate", {"location": "lab"}))])
    lines = iter(["", "   ", "go to the lab", "yes", "quit"])
    heard = []
    assert chat_commands(client, "x", "learned", lambda prompt: next(lines), heard.append, timeout=60,
                         world=OfficeWorld.load(), speaker="") == 1
    assert client.said == ["go to the lab"]
    assert heard.index("robot> (thinking…)") == heard.index("robot> Okay: I will go to the lab.") - 1
    assert heard[0].startswith("robot> I can go to someone's office or to the kitchen") and "stapler" in heard[0]
