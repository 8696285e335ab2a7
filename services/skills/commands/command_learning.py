"""The trainer's side of chapter 3: an agent's parser and KTD-Q policy, learned from its logged
command dialogs (section 3.4's induced pairs, section 3.5's KTD-Q), and the durable log of those
dialogs.

`learn_parser` retrains from the seed weights on the seed pairs plus the pairs induced (with
the current parser) from every successful dialog since the agent's reset, in session order
(what the in-process experiment does after a batch). `learn_policy` runs KTD-Q over the
episodes of a batch, or fits the policy to the static one's episodes ("imitate").

Deployed (the continuous schedule), an agent learns after every dialog: the parser at once;
the policy once IMITATE_AFTER dialogs decided by the static policy (no learned policy is
announced before) were imitated, by KTD-Q from then on.
"""
from __future__ import annotations

import base64
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from schemas.codec import DecodeError, decode, encode
from schemas.messages import Outcome
from services.skills.commands.command_wire import act_of
from services.skills.commands.knowledge_base import KnowledgeBase
from services.skills.commands.ccg.parser import SemanticParser
from services.skills.commands.ccg.training import retrain
from services.skills.commands.command_parser import seed_parser
from services.skills.commands.command_ktdq import CommandPolicy, episode
from services.worlds.office import Goal, OfficeWorld


IMITATE_AFTER = 20


def executed_goal(outcome: Outcome) -> Goal | None:
    act = outcome.state.commands.act
    return act_of(act).goal if act.kind == "execute" else None


@dataclass
class CommandAgentModels:
    parser: SemanticParser
    seed_weights: dict[str, float]
    seed_pairs: list[tuple[str, str]]
    policy: CommandPolicy = field(default_factory=CommandPolicy)
    policy_ready: bool = False  # imitated the static policy (or copied a policy that did)
    dialogs: dict[str, Outcome] = field(default_factory=dict)  # session -> outcome

    @classmethod
    def fresh(cls, world: OfficeWorld, goals: list[int]) -> CommandAgentModels:
        every = world.goals()
        parser, pairs = seed_parser(world, [every[n] for n in goals])
        return cls(parser, dict(parser.weights), pairs)

    def learn_parser(self, kb: KnowledgeBase) -> dict[str, float]:
        finished = [([(act_of(t.act), t.text) for t in o.state.commands.turns], executed_goal(o), o.state.commands.speaker)
                    for o in (self.dialogs[s] for s in sorted(self.dialogs))
                    if o.success]  # the user agreed with the executed action
        self.parser, metrics = retrain(self.parser, kb, self.seed_weights, self.seed_pairs, finished)
        return metrics

    def learn_policy(self, sessions: list[str], how: str) -> dict[str, float]:
        episodes = [episode(self.dialogs[s].state.commands.steps, self.dialogs[s].success) for s in sessions
                    if s in self.dialogs]
        if how == "imitate":
            self.policy, self.policy_ready = CommandPolicy(), True
            return {"episodes": float(len(episodes)), "agreement": self.policy.imitate(episodes)}
        return {"episodes": float(len(episodes)), "innovation": self.policy.learn(episodes)}


class CommandDialogLog:
    """One file per agent: its reset (the seed goals) and every finished dialog, appended and
    fsynced before the trainer acknowledges the outcome, so a restarted trainer loses nothing."""

    def __init__(self, root: Path):
        self.root = Path(root)

    def path(self, agent: str) -> Path:
        return self.root / f"{agent}.jsonl"

    def _append(self, agent: str, record: dict, truncate: bool = False) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        with open(self.path(agent), "w" if truncate else "a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def reset(self, agent: str, goals: list[int], policy_from: str, policy_ready: bool) -> None:
        self._append(agent, {"reset": goals, "policy_from": policy_from, "policy_ready": policy_ready},
                     truncate=True)

    def mark_ready(self, agent: str) -> None:
        """The agent's policy has imitated the static one: announce it from now on."""
        self._append(agent, {"policy_ready": True})

    def add(self, agent: str, outcome: Outcome) -> None:
        self._append(agent, {"outcome": base64.b64encode(encode(outcome)).decode()})

    def agents(self) -> list[str]:
        return sorted(p.stem for p in self.root.glob("*.jsonl")) if self.root.is_dir() else []

    def load(self, agent: str) -> tuple[list[int], str, bool, list[Outcome]]:
        """The reset's goals and policy source, whether the policy is ready, and the dialogs (a
        torn last line is skipped)."""
        goals, policy_from, ready, outcomes = [], "", False, []
        for line in self.path(agent).read_text().splitlines():
            try:
                record = json.loads(line)
                if "reset" in record:
                    goals, policy_from = record["reset"], record.get("policy_from", "")
                ready = ready or bool(record.get("policy_ready"))
                if "outcome" in record:
                    outcomes.append(decode(base64.b64decode(record["outcome"])))
            except (ValueError, KeyError, DecodeError):
                continue
        return goals, policy_from, ready, outcomes


def learn_continuously(models: CommandAgentModels, session: str, kb: KnowledgeBase) -> tuple[dict[str, float], bool]:
    """After one finished dialog: the metrics, and whether the policy is ready to announce."""
    metrics = {f"parser_{k}": v for k, v in models.learn_parser(kb).items()}
    if models.policy_ready:
        metrics |= {f"policy_{k}": v for k, v in models.learn_policy([session], "learn").items()}
    elif len(models.dialogs) >= IMITATE_AFTER:
        metrics |= {f"policy_{k}": v for k, v in models.learn_policy(sorted(models.dialogs), "imitate").items()}
    return metrics, models.policy_ready
