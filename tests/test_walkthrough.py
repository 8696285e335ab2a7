"""docs/walkthrough.md, run as written: its commands, in order, on a folder of twelve photos, with a
person typing truthful answers into the chats (they know their photos by file name)."""
from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

from tests.conftest import free_port
from tests.test_folder_world import converse, photo_folder

ROOT = Path(__file__).resolve().parents[1]
WALKTHROUGH = ROOT / "docs" / "walkthrough.md"


def walkthrough_commands() -> list[str]:
    text = WALKTHROUGH.read_text()
    block = text.split("```sh\n", 1)[1].split("```", 1)[0]
    return [line for line in block.splitlines() if line.strip()]


class Person:
    """Answers what the robot asks about the photos truthfully: a word applies to a photo when the
    photo's file name has it. They mean `wanted` if it is in front of them, else the first photo
    shown, and describe it by its file name's words; `command`: what they say to a command chat."""

    def __init__(self, wanted: str = "", command: str = ""):
        self.wanted, self.command, self.target = wanted, command, ""
        self.files: dict[str, str] = {}  # object number -> file, as the chat lists them
        self.described = False

    @property
    def description(self) -> str:
        if self.command:
            return self.command
        shown = list(self.files.values())
        self.target = self.wanted if self.wanted in shown else shown[0]
        return "the " + " ".join(re.split(r"[_.]", self.target)[:-1])

    def applies(self, word: str, number: str) -> bool:
        return word in re.split(r"[_.]", self.files.get(number, ""))

    def answer(self, said: str, prompt: str) -> str:
        self.files.update(re.findall(r"object (\d+) \(([^)]+)\)", said))
        if prompt.startswith("you> "):
            reply, self.described = ("quit" if self.described else self.description), True
            return reply
        if "Which object was it?" in prompt:
            return next(n for n, f in self.files.items() if f == self.target)
        asked = re.findall(r"'([a-z]+)'", said.rsplit("robot>", 1)[-1])
        word = asked[0] if asked else ""
        if "number" in prompt:  # an example query: the first listed photo the word applies to
            listed = re.findall(r"object (\d+) \(", said.rsplit("Look at these:", 1)[-1])
            return next((n for n in listed if self.applies(word, n)), "none of these")
        number = re.findall(r"object (\d+)\?", said.rsplit("robot>", 1)[-1])
        return "yes" if number and self.applies(word, number[0]) else "no"


def test_the_walkthrough_runs_as_written(tmp_path):
    photos = photo_folder(tmp_path / "photos", annotated=())
    env = {**os.environ, "OPAL_HOME": str(tmp_path / "home")}
    ns = f"walk{os.getpid()}"
    commands = walkthrough_commands()
    assert [c.split()[1] for c in commands if c.startswith("opal ")] == ["up", "chat", "ground", "chat", "down"]
    executors = []
    said = {}

    def argv(command: str) -> list[str]:
        words = shlex.split(command.rstrip(" &").replace("~/photos", str(photos)).replace("--ns mine", f"--ns {ns}"))
        if words[0] == "opal":
            words = [sys.executable, "-m", "services.cli", *words[1:]]
            if words[3] == "up":  # this run's own port, run dir and cache, beside other tests
                words += ["--endpoint", f"tcp/127.0.0.1:{free_port()}", "--run-dir", str(tmp_path / "run"),
                          "--cache-dir", str(tmp_path / "cache")]
        else:  # "python examples/...": this interpreter
            words = [sys.executable, *words[1:]]
        return words
    try:
        for command in commands:
            words = argv(command)
            if command.endswith("&"):
                executors.append(subprocess.Popen(words, stdout=subprocess.PIPE, text=True, env=env, cwd=ROOT))
                assert "acting for ns" in executors[-1].stdout.readline()
                time.sleep(0.5)
            elif "chat" in words and "objects" in words:
                objects_chat = words
                said["objects"], _ = converse(words, Person(wanted="red_mug.png").answer, env)
            elif "chat" in words:
                said["commands"], _ = converse(words, Person(command="go to the kitchen").answer, env)
            elif "ground" in words:
                converse(objects_chat, Person(wanted="red_mug.png").answer, env)  # a second dialog first
                done = subprocess.run(words, capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
                assert done.returncode == 0, done.stderr
                said["ground"] = done.stdout
            else:
                done = subprocess.run(words, capture_output=True, text=True, env=env, cwd=ROOT, timeout=400)
                assert done.returncode == 0, done.stderr[-2000:]
    finally:
        for process in executors:
            process.terminate()
            process.wait(timeout=30)
        subprocess.run([sys.executable, "-m", "services.cli", "down", "--ns", ns], capture_output=True, env=env,
                       timeout=120)
    assert ".png)" in said["objects"] and "Which object was it?" in said["objects"]
    # the agent the chats taught: every word with its backend (`classifier` once it has enough labels:
    # tests/test_ground_api.py checks the ranking a trained bank gives), three photos by name
    assert re.search(r"^agent inquisitive-chat \(inquisitive-chat\.classifiers v\d+\)$", said["ground"], flags=re.M)
    assert re.search(r"^predicates: red \((classifier|none), C=[\d.]+\), mug \(", said["ground"], flags=re.M)
    assert len(re.findall(r"^\s+\d+\s+\d+\s+[-\d.]+.*\s\S+\.png$", said["ground"], flags=re.M)) == 3
    assert "robot> I could not reach the kitchen: the kitchen door is locked." in said["commands"]
