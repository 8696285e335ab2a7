"""`opal study export`: the web study's sessions, answers and surveys from MCAP logs, as CSV and
JSON.

A study session is a dialog the gateway ran (its session id starts with "web-"). Per session:
what the system asked and what the person answered, turn by turn (the description first), how
it ended, and the exit survey with its completion code. A message seen twice (a turn re-sent
while the services were away) is kept once.
"""
from __future__ import annotations

import csv
import json
from collections.abc import Iterable
from pathlib import Path

from schemas.messages import Outcome, SurveyResponse, SystemAct, UserTurn
from services.gateway.sessions import SURVEY

SURVEY_KEYS = [key for key, _ in SURVEY]


def study_sessions(messages: Iterable) -> list[dict]:
    """Sessions in the order they began."""
    sessions: dict[str, dict] = {}
    for message in messages:
        if not isinstance(message, (UserTurn, SystemAct, Outcome, SurveyResponse)):
            continue
        name = message.session if isinstance(message, SurveyResponse) else message.state.session
        if not name.startswith("web-"):
            continue
        session = sessions.setdefault(name, {"session": name, "agent": "", "turns": {}, "outcome": None,
                                             "survey": None})
        if isinstance(message, UserTurn):
            session["agent"] = message.state.agent
            session["turns"].setdefault(message.state.turn, {})["answer"] = message.text
        elif isinstance(message, SystemAct):
            session["turns"].setdefault(message.state.turn + 1, {})["question"] = message.text
            session["turns"][message.state.turn + 1]["act"] = message.act
        elif isinstance(message, Outcome):
            session["outcome"] = {"target": message.target, "guess": message.guess, "success": message.success,
                                  "gave_up": message.gave_up}
        else:
            session["survey"] = {"completion_code": message.completion_code, "success": message.success,
                                 "comment": message.comment, **message.answers}
    found = []
    for session in sessions.values():
        turns = session.pop("turns")
        session["answers"] = [{"turn": n, "act": turns[n].get("act", "description"),
                               "question": turns[n].get("question", "(description)"), "answer": turns[n]["answer"]}
                              for n in sorted(turns) if "answer" in turns[n]]
        found.append(session)
    return found


def export(sessions: list[dict], out: Path) -> dict[str, Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = {name: out / f"{name}.csv" for name in ("sessions", "answers", "surveys")}
    with open(paths["sessions"], "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["session", "agent", "answers", "target", "guess", "success", "gave_up", "completion_code"])
        for s in sessions:
            outcome, survey = s["outcome"] or {}, s["survey"] or {}
            writer.writerow([s["session"], s["agent"], len(s["answers"]), outcome.get("target", ""),
                             outcome.get("guess", ""), outcome.get("success", ""), outcome.get("gave_up", ""),
                             survey.get("completion_code", "")])
    with open(paths["answers"], "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["session", "turn", "act", "question", "answer"])
        for s in sessions:
            for a in s["answers"]:
                writer.writerow([s["session"], a["turn"], a["act"], a["question"], a["answer"]])
    with open(paths["surveys"], "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["session", "completion_code", "success", *SURVEY_KEYS, "comment"])
        for s in sessions:
            if s["survey"]:
                survey = s["survey"]
                writer.writerow([s["session"], survey["completion_code"], survey["success"],
                                 *(survey.get(k, "") for k in SURVEY_KEYS), survey["comment"]])
    paths["json"] = out / "sessions.json"
    paths["json"].write_text(json.dumps({"sessions": sessions}, indent=2))
    return paths
