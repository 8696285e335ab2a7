"""`opal study export`: the web study's sessions, answers and surveys from MCAP logs, as CSV and
JSON.

A study session is a dialog the gateway ran (its session id starts with "web-"). Per session:
each answer the person gave, one row each in the order given (the description first), with
the page's question, the property word it asked about and the ids of the images it showed (the
gateway's StudyAnswer records); how it ended (the Outcome, or abandoned when the person left it
idle); and the exit survey with its completion code. A "can't tell" stays a "can't tell". A
message seen twice (a turn re-sent while the services were away) is kept once.
"""
from __future__ import annotations

import csv
import json
from collections.abc import Iterable
from pathlib import Path

from schemas.messages import Outcome, SessionAbandoned, StudyAnswer, SurveyResponse
from services.gateway.sessions import SURVEY

SURVEY_KEYS = [key for key, _ in SURVEY]


def study_sessions(messages: Iterable) -> list[dict]:
    """Sessions in the order they began."""
    sessions: dict[str, dict] = {}
    for message in messages:
        if isinstance(message, Outcome):
            name = message.state.session
        elif isinstance(message, (StudyAnswer, SurveyResponse, SessionAbandoned)):
            name = message.session
        else:
            continue
        if not name.startswith("web-"):
            continue
        session = sessions.setdefault(name, {"session": name, "agent": "", "answers": {}, "outcome": None,
                                             "abandoned": False, "survey": None})
        if isinstance(message, StudyAnswer):
            session["agent"] = message.agent
            session["answers"].setdefault((message.turn, message.act), {
                "turn": message.turn, "act": message.act, "property": message.property, "images": message.images,
                "question": message.question, "answer": message.answer})
        elif isinstance(message, Outcome):
            session["outcome"] = {"target": message.target, "guess": message.guess, "success": message.success,
                                  "gave_up": message.gave_up}
        elif isinstance(message, SessionAbandoned):
            session["abandoned"] = True
        else:
            session["survey"] = {"completion_code": message.completion_code, "success": message.success,
                                 "comment": message.comment, **message.answers}
    for session in sessions.values():
        session["answers"] = list(session["answers"].values())
    return list(sessions.values())


def ended(session: dict) -> str:
    return ("surveyed" if session["survey"] else "abandoned" if session["abandoned"] else
            "guessed" if session["outcome"] else "open")


def spreadsheet_safe(cell):
    """A cell a spreadsheet shows as text: one that starts like a formula ("=HYPERLINK(...", "+1",
    "@SUM") gets a leading apostrophe (OWASP's CSV-injection advice)."""
    return f"'{cell}" if isinstance(cell, str) and cell[:1] in ("=", "+", "-", "@", "\t", "\r") else cell


class SafeWriter:
    def __init__(self, f):
        self.writer = csv.writer(f)

    def writerow(self, row) -> None:
        self.writer.writerow([spreadsheet_safe(cell) for cell in row])


def export(sessions: list[dict], out: Path) -> dict[str, Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = {name: out / f"{name}.csv" for name in ("sessions", "answers", "surveys")}
    with open(paths["sessions"], "w", newline="") as f:
        writer = SafeWriter(f)
        writer.writerow(["session", "agent", "answers", "target", "guess", "success", "gave_up", "ended",
                         "completion_code"])
        for s in sessions:
            outcome, survey = s["outcome"] or {}, s["survey"] or {}
            writer.writerow([s["session"], s["agent"], len(s["answers"]), outcome.get("target", ""),
                             outcome.get("guess", ""), outcome.get("success", ""), outcome.get("gave_up", ""),
                             ended(s), survey.get("completion_code", "")])
    with open(paths["answers"], "w", newline="") as f:
        writer = SafeWriter(f)
        writer.writerow(["session", "turn", "act", "property", "images", "question", "answer"])
        for s in sessions:
            for a in s["answers"]:
                writer.writerow([s["session"], a["turn"], a["act"], a["property"], " ".join(map(str, a["images"])),
                                 a["question"], a["answer"]])
    with open(paths["surveys"], "w", newline="") as f:
        writer = SafeWriter(f)
        writer.writerow(["session", "completion_code", "success", *SURVEY_KEYS, "comment"])
        for s in sessions:
            if s["survey"]:
                survey = s["survey"]
                writer.writerow([s["session"], survey["completion_code"], survey["success"],
                                 *(survey.get(k, "") for k in SURVEY_KEYS), survey["comment"]])
    paths["json"] = out / "sessions.json"
    paths["json"].write_text(json.dumps({"sessions": sessions}, indent=2))
    return paths
