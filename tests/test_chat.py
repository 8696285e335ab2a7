"""`opal chat`: a person's terminal dialogs over the running services (real processes, Zenoh on
loopback), recorded and learned from like any other."""
from __future__ import annotations

import re
import subprocess
import sys

import pytest

from replay.reader import iter_records
from schemas.codec import decode
from schemas.messages import ModelVersion
from services.gateway.terminal import chat_commands, chat_objects
from services.runtime.launch import stop_supervisor
from services.simulator.client import DialogClient
from services.trainer.command_learning import CommandDialogLog
from services.worlds.context import world_and_features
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
        (r"You want me to bring coffee to Robert Brown\?", "yes"),
        (r"\?", "bring robert a coffee"),
    ])
    assert chat_commands(client, "chatter", "learned", read, write, timeout=60) == 1
    assert any("I will bring coffee to Robert Brown" in line for line in heard), heard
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
    done = subprocess.run([*deployment["cli"], "chat", "--domain", "commands", "--agent", "piped", *settings.edge_argv()],
                          input="go to the kitchen\n", capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "robot>" in done.stdout and "bye (0 dialogs finished)" in done.stderr
    _, _, _, outcomes = CommandDialogLog(settings.run_dir / "commands").load("piped")
    assert len(outcomes) == 1 and outcomes[0].gave_up and outcomes[0].state.commands.turns[0].text == "go to the kitchen"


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
        (r"show me an object", "none of these"),
        (r"describe the object", "the red one"),
    ])
    assert chat_objects(client, world, "inquisitive-chat", read, write, timeout=60) == 1
    assert heard[0] == "robot> The objects in front of us:" and "I think you mean object" in " ".join(heard)
    assert wait_until(lambda: any(r.topic == "Outcome" and decode(r.data).state.agent == "inquisitive-chat"
                                  for r in iter_records([settings.run_dir])), timeout=30)
