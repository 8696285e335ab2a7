"""`opal replay dialogs`: readable transcripts of the dialogs in a log.

One block per session, in log-time order: what the user said, what the system did (its
act, its words and the model versions behind them) and how the dialog ended.
A message seen twice (a turn re-sent after a lost answer) is shown once.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Iterable

from schemas.messages import Outcome, SystemAct, UserTurn

SHOWN = (UserTurn, SystemAct, Outcome)


def _models(versions: dict[str, int]) -> str:
    return ", ".join(f"{name}@{version}" for name, version in sorted(versions.items())) or "none"


def printable(text: str) -> str:
    """Text as a terminal should show it: control characters (ESC, BEL, ...) escaped, never
    interpreted, whatever a person or a forged message put in."""
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode() for c in text)


def format_line(message, source: str = "") -> str:
    if isinstance(message, UserTurn):
        return f"user: {printable(message.text)}"
    if isinstance(message, SystemAct):
        by = f"; by {printable(source)}" if source else ""
        models = printable(_models(message.model_versions))
        return f"system [{printable(message.act)}] {printable(message.text)} (models: {models}{by})"
    if isinstance(message, Outcome):
        verdict = "success" if message.success else "failure"
        return f"outcome: target {message.target}, guess {message.guess}, {verdict}"
    raise TypeError(f"not shown in transcripts: {type(message).__name__}")


def transcripts(messages: Iterable, sessions: Iterable[str] | None = None, limit: int | None = None) -> list[str]:
    """One text block per session from messages in time order (any kinds; only user turns,
    system acts and outcomes are shown), sessions in the order they began. Items may be
    envelopes (schemas.codec.Envelope): a system act then names the instance that made it.

    `sessions` keeps only those sessions; `limit` keeps the first N of them."""
    wanted = None if sessions is None else set(sessions)
    order: list[str] = []
    lines: dict[str, list[str]] = {}
    heads: dict[str, str] = {}
    seen: dict[str, set] = {}
    repeated: dict[str, int] = {}
    ended: set[str] = set()
    for item in messages:
        message, source = getattr(item, "message", item), getattr(item, "source", "")
        state = getattr(message, "state", None)
        if state is None or (wanted is not None and state.session not in wanted):
            continue
        session = state.session
        if session not in lines:
            if limit is not None and len(order) >= limit:
                continue
            order.append(session)
            lines[session], seen[session], repeated[session] = [], set(), 0
            mode = "training" if state.training else "test"
            heads[session] = printable(f"session {session} (agent {state.agent}, round {state.round}, {mode})")
        if not isinstance(message, SHOWN):
            continue
        identity = (type(message).KIND, repr(dataclasses.asdict(message)))
        if identity in seen[session]:
            repeated[session] += 1
            continue
        seen[session].add(identity)
        lines[session].append(format_line(message, source))
        if isinstance(message, Outcome):
            ended.add(session)
    blocks = []
    for session in order:
        body = [heads[session], *(f"  {line}" for line in lines[session])]
        if session not in ended:
            body.append("  (no outcome: the dialog did not end within the log)")
        if repeated[session]:
            body.append(f"  ({repeated[session]} repeated message(s) not shown)")
        blocks.append("\n".join(body))
    return blocks


def format_dialogs(messages: Iterable, sessions: Iterable[str] | None = None, limit: int | None = None) -> str:
    return "\n\n".join(transcripts(messages, sessions, limit))
