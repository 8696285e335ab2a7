"""The README's command examples typed into `opal chat --domain commands` (real processes, Zenoh
on loopback): each fully specified command is executed within two turns by the seed agent,
"me" and "my" naming the speaker given by --user or asked for once."""
from __future__ import annotations

import os
import select
import subprocess
import sys

import pytest

from services.runtime.launch import stop_supervisor
from services.skills.commands.command_learning import CommandDialogLog
from services.worlds.office import Goal
from tests.conftest import opal_up

PROMPTS = ("you> ", "[yes/no] ", "e.g. alice) ")


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    root = tmp_path_factory.mktemp("chat-commands")
    patch = pytest.MonkeyPatch()
    patch.setenv("OPAL_HOME", str(root / "home"))
    settings = opal_up(root, "chatcmd", n_objects=240)
    yield settings
    stop_supervisor(settings.ns)
    patch.undo()


class Chat:
    """`opal chat` as a person at the terminal: read up to the next prompt, answer it."""

    def __init__(self, argv: list[str]):
        self.process = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        self.seen = ""

    def until_prompt(self, limit: float = 120.0) -> str:
        """What the robot says up to its next prompt (limit: a guard against a hung process)."""
        out = b""
        while not out.decode(errors="replace").endswith(PROMPTS):
            ready, _, _ = select.select([self.process.stdout], [], [], limit)
            chunk = os.read(self.process.stdout.fileno(), 4096) if ready else b""
            if not chunk:
                raise AssertionError(f"opal chat stopped or hung; so far:\n{self.seen}{out.decode()}\n"
                                     f"{self.process.stderr.read().decode()[-2000:] if not ready else ''}")
            out += chunk
        self.seen += out.decode()
        return out.decode()

    def say(self, text: str) -> None:
        self.process.stdin.write(f"{text}\n".encode())
        self.process.stdin.flush()

    def close(self) -> int:
        self.process.stdin.close()
        return self.process.wait(timeout=60)


def command_dialogs(chat: Chat, commands: list[str]) -> list[int]:
    """Give each command, say yes to a confirmation and to "did I get it right"; the number of
    system acts until each was executed."""
    acts = []
    for command in commands:
        chat.say(command)
        turns = 1
        while True:
            said = chat.until_prompt()
            if said.endswith("[yes/no] "):
                chat.say("yes")
                chat.until_prompt()  # "Thanks! What else can I do?" and the next prompt
                break
            assert "You want me to" in said, said  # confirmed, not asked again
            chat.say("yes")
            turns += 1
        acts.append(turns)
    return acts


def executed(settings, agent: str) -> list[Goal]:
    _, _, _, outcomes = CommandDialogLog(settings.run_dir / "commands").load(agent)
    goals = []
    for outcome in outcomes:
        act = outcome.state.commands.act
        assert act.kind == "execute" and outcome.success
        goals.append(Goal(act.action, tuple(sorted(act.args.items()))))
    return goals


def bring(item: str, recipient: str) -> Goal:
    return Goal("bring", (("item", item), ("recipient", recipient)))


def navigate(location: str) -> Goal:
    return Goal("navigate", (("location", location),))


def test_the_readmes_commands_are_executed_within_two_turns(deployment):
    examples = [("bring bob a coffee", bring("coffee", "robert")),
                ("go to alice's office", navigate("alice_office")),
                ("go to the kitchen", navigate("kitchen")),
                ("bring me a coffee", bring("coffee", "carol")),
                ("go to my office", navigate("carol_office")),
                ("could you please take the mail to the director", bring("mail", "mallory")),
                ("dave needs a stapler", bring("stapler", "dave")),
                ("go to walters office", navigate("walter_office"))]
    chat = Chat([sys.executable, "-m", "services.cli", "chat", "--domain", "commands", "--agent", "readme",
                 "--user", "carol", *deployment.edge_argv()])
    assert "What should I do?" in chat.until_prompt()
    acts = command_dialogs(chat, [text for text, _ in examples])
    assert chat.close() == 0
    assert all(n <= 2 for n in acts), list(zip(examples, acts))
    assert executed(deployment, "readme") == [goal for _, goal in examples]


def test_without_user_the_chat_asks_once_who_is_speaking(deployment):
    chat = Chat([sys.executable, "-m", "services.cli", "chat", "--domain", "commands", "--agent", "asked",
                 *deployment.edge_argv()])
    assert "Who are you?" in chat.until_prompt()
    chat.say("I'm Dr Parker")
    greeting = chat.until_prompt()
    assert "Hello, Peggy Parker" in greeting and "What should I do?" in greeting
    assert all(n <= 2 for n in command_dialogs(chat, ["bring me a sandwich", "go to the lab"]))
    assert chat.close() == 0
    assert "Who are you?" not in chat.seen.split("Hello", 1)[1]  # asked once
    assert executed(deployment, "asked") == [bring("sandwich", "peggy"), navigate("lab")]
