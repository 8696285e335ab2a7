"""Encode and decode+validate time of every bus message, the old codec beside the new (a benchmark, not a test).

For every kind in schemas.messages.MESSAGE_TYPES it builds a realistic instance: the chapter 4-5 dialog
messages carry bench/turn_latency.py's turn (1,000 candidate objects, 8 training objects, 43 predicates
heard); chapter 6's carry a thesis-sized turn (1,000 active test and 1,000 active training images, 43
attributes, learned clarification and active-learning levels); the others are as the services fill them.

"old" is schemas/codec.py as it was at --baseline (a git revision, by default the last pure-Python
codec), loaded from git; "new" is the working tree's. Both encode the same message and decode their own
bytes; each figure is the median per call over --repeat timings, each of enough calls to take ~2 ms.
`same` says whether the two codecs wrote the same bytes and decoded the same message.

  python bench/codec.py [--baseline REV] [--repeat 30] [--json]
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from schemas import codec as new_codec  # noqa: E402
from schemas.messages import (  # noqa: E402
    MESSAGE_TYPES, AttributeGrounding, BusError, CandidateQuery, Candidates, CommandAct, CommandBarrier,
    CommandCandidates, CommandGrounding, CommandHypothesis, CommandPartition, CommandReset,
    CommandState, CommandStep, CommandTurn, Committed, DialogState, Grounding, Handoff, HierarchyCandidates,
    HierarchyLabel, HierarchyQuery, HierarchyReset, HierarchyState, Label, ModelVersion, Outcome, PredicateInfo,
    Query, SessionAbandoned, StudyAnswer, SurveyResponse, SystemAct, TrainBarrier, Understanding, UserTurn,
)

BASELINE = "3919f3f9d90b"  # main before issue 17: the recursive pure-Python validator
SENT_NS = 1_797_000_000_123_456_789
CANDIDATES, TRAIN_OBJECTS, PREDICATES = 1000, 8, 43
ATTRIBUTES, ACTIVE_IMAGES = 43, 1000
WORDS = ("red", "blue", "green", "yellow", "orange", "purple", "black", "white", "brown", "pink", "grey", "mug",
         "bowl", "cup", "bottle", "box", "ball", "can", "jar", "plate", "big", "small", "tall", "short", "heavy",
         "light", "hard", "soft", "round", "square", "striped", "spotted", "shini", "matt", "empti", "full",
         "wooden", "plastic", "metal", "glass", "rattl", "squeaki", "smooth")


def load_codec(revision: str) -> types.ModuleType:
    """schemas/codec.py as committed at `revision`, as a module of its own (over today's messages)."""
    source = subprocess.run(["git", "-C", str(ROOT), "show", f"{revision}:schemas/codec.py"], check=True,
                            capture_output=True, text=True).stdout
    module = types.ModuleType("codec_baseline")
    sys.modules[module.__name__] = module  # dataclasses looks its module up while decorating
    exec(compile(source, f"{revision}:schemas/codec.py", "exec"), module.__dict__)
    return module


def objects_dialog(rng: np.random.Generator) -> DialogState:
    """bench/turn_latency.py's turn, three answers in."""
    objects = [int(o) for o in rng.choice(3000, CANDIDATES + TRAIN_OBJECTS, replace=False)]
    train = objects[CANDIDATES:]
    return DialogState(
        session="bench-7f3a2c", agent="inquisitive-bench", round=2, training=True, test_objects=objects[:CANDIDATES],
        train_objects=train, turn=3, seed=1_234_567, description=["big", "red", "stripe", "mug", "rattl"],
        words={"big": "big", "red": "red", "stripe": "striped", "mug": "mug", "rattl": "rattles"},
        asked=[Query("label", "red", True, object_id=train[2], label=True),
               Query("example", "squeaki", False, example=train[5]),
               Query("example", "wooden", False, none_of_these=True)],
        pending=Query("label", "mug", True, object_id=train[0]), policy="inquisitive-bench.policy", phase="training")


def floats(rng: np.random.Generator, n: int, scale: float = 1.0) -> list[float]:
    return (rng.standard_normal(n) * scale).tolist()


def objects_messages(rng: np.random.Generator) -> list:
    state = objects_dialog(rng)
    versions = {"inquisitive-bench.classifiers": 14, "inquisitive-bench.policy": 6}
    infos = [PredicateInfo(word, int(rng.integers(40)), int(rng.integers(40)), float(rng.random()), True,
                           rng.random(TRAIN_OBJECTS).tolist(), floats(rng, TRAIN_OBJECTS),
                           rng.random(TRAIN_OBJECTS).tolist(), [bool(b) for b in rng.random(TRAIN_OBJECTS) < 0.3],
                           float(rng.random()), float(rng.random()), new=False) for word in WORDS]
    scores = floats(rng, CANDIDATES, 3.0)
    queries = [CandidateQuery("label", word, word in state.description, object_id=state.train_objects[i % 8],
                              probability=1 / PREDICATES, features=floats(rng, 13)) for i, word in enumerate(WORDS)]
    queries += [CandidateQuery("example", word, False, probability=0.5, features=floats(rng, 13))
                for word in ("squeaki", "glass")]
    return [
        UserTurn(state=state, text="yes, it is a mug"),
        Understanding(state=state, intent="answer", predicates=[],
                      answer=Query("label", "mug", True, object_id=state.train_objects[0], label=True),
                      model_versions=versions),
        Grounding(state=state, intent="answer", scores=scores, guess=state.test_objects[17], predicates=infos,
                  model_versions=versions, votes=floats(rng, CANDIDATES), top_two_agree=True,
                  train_density=rng.random(TRAIN_OBJECTS).tolist(),
                  best_decisions=rng.choice([-1.0, 1.0], CANDIDATES).tolist(),
                  second_decisions=rng.choice([-1.0, 1.0], CANDIDATES).tolist()),
        Candidates(state=state, guess=state.test_objects[17], scores=scores, queries=queries, model_versions=versions,
                   guess_features=floats(rng, 19)),
        SystemAct(state=state, act="label_query", text="Would you use the word 'heavy' to describe object 1822?",
                  query=Query("label", "heavy", False, object_id=state.train_objects[3]), model_versions=versions),
        Outcome(state=state, target=state.test_objects[17], guess=state.test_objects[17], success=True),
    ]


def hierarchy_dialog(rng: np.random.Generator) -> DialogState:
    """A chapter 6 test-phase turn of the thesis protocol, two clarifications and a label query in."""
    return DialogState(
        session="h-0-testing-3-12", agent="hier-qqq", round=0, training=False, test_objects=[], train_objects=[],
        turn=3, phase="testing", hierarchy=HierarchyState(
            dialog_seed="0/testing/3/12", split="test", split_seed=0, split_fractions=[0.03, 0.03, 0.03],
            max_turns=20, active_images=ACTIVE_IMAGES, description_text="a small red ball", described=[4, 19],
            test_images=[int(i) for i in rng.choice(3000, ACTIVE_IMAGES, replace=False)],
            train_positions=[int(i) for i in rng.choice(1400, ACTIVE_IMAGES, replace=False)],
            confirmed=[7], denied=[30],
            asked=[HierarchyQuery("clarify", 7), HierarchyQuery("clarify", 30), HierarchyQuery("label", 12, 415)],
            labels=[HierarchyLabel(2217, 12, False)]))


def hierarchy_messages(rng: np.random.Generator) -> list:
    state = hierarchy_dialog(rng)
    images = state.hierarchy.test_images
    unclarified = [w for w in range(ATTRIBUTES) if w not in (7, 30)]
    actions = [HierarchyQuery("example", w) for w in range(ATTRIBUTES)]
    actions += [HierarchyQuery("label", w, int(rng.integers(ACTIVE_IMAGES))) for w in range(ATTRIBUTES) if w != 12]
    margins = [None] * ATTRIBUTES + rng.random(len(actions) - ATTRIBUTES).tolist()
    return [
        AttributeGrounding(state=state, log_belief=floats(rng, ACTIVE_IMAGES, 4.0), guess=images[3],
                           model_versions={"hier-qqq.hierarchy": 9}),
        HierarchyCandidates(state=state, guess=images[3], summary=rng.random(5).tolist(),
                            gains=rng.random(ATTRIBUTES).tolist(), f1=rng.random(ATTRIBUTES).tolist(),
                            description_f1=0.61, static_clarification=None, static_active=None,
                            static_active_margin=None, clarifications=unclarified,
                            clarification_rows=[[*rng.random(17).tolist(), 1.0] for _ in unclarified],
                            actions=actions, action_rows=[[*rng.random(9).tolist(), 1.0] for _ in actions],
                            action_margins=margins, model_versions={"hier-qqq.hierarchy": 9}),
        HierarchyReset(agent="hier-qqq", request="hier-qqq/reset/testing", phase="testing", levels=["q", "q", "q"],
                       seed=0, split_seed=0, split_fractions=[0.03, 0.03, 0.03], sensitive=[]),
    ]


def commands_messages() -> list:
    execute = CommandAct("execute", action="bring", args={"item": "calendar", "recipient": "francis"})
    confirm = CommandAct("confirm", action="bring", args={"item": "calendar", "recipient": "francis"})
    state = DialogState(
        session="cmd-3-train-21", agent="commands-learned", round=0, training=True, test_objects=[],
        train_objects=[], turn=2, commands=CommandState(
            dialog_seed="0/train/3/21", policy="learned", explore=True, speaker="alice", act=confirm,
            belief=[CommandPartition([40], 0.71), CommandPartition([41, 43], 0.18),
                    CommandPartition(list(range(60)), 0.11)], previous_top=[40],
            turns=[CommandTurn(CommandAct("repeat"), "bring frannie a calander"),
                   CommandTurn(CommandAct("request", role="item"), "the calendar")],
            steps=[CommandStep([0.42, 0.31, 0.11, 1.0, 0.0, 0.05], 2), CommandStep([0.71, 0.18, 0.53, 1.0, 1.0, 0.1], 1)]))
    versions = {"commands-learned.parser": 4, "commands-learned.command-policy": 4}
    return [
        CommandGrounding(state=state, hypotheses=[CommandHypothesis("command", [40], 0.62),
                                                  CommandHypothesis("entity", [13, 40, 50], 0.25),
                                                  CommandHypothesis("none", [], 0.13)], model_versions=versions),
        CommandCandidates(state=state, features=[0.71, 0.18, 0.53, 1.0, 1.0, 0.1], static=1,
                          acts=[CommandAct("repeat"), confirm, CommandAct("request", role="recipient"), execute],
                          model_versions=versions),
        CommandReset(agent="commands-learned", request="commands-learned/reset", goals=list(range(0, 120, 2))),
        CommandBarrier(agent="commands-learned", batch="commands-learned/train/3",
                       sessions=[f"cmd-3-train-{i}" for i in range(10)], parser=True, policy="learn"),
    ]


def other_messages() -> list:
    return [
        Label(label_id="bench-7f3a2c/2/mug/1822", agent="inquisitive-bench", predicate="mug", object_id=1822,
              value=True, session="bench-7f3a2c", turn=2),
        ModelVersion(name="inquisitive-bench.classifiers", version=14, content_hash="9c" * 32,
                     path="/runs/20260101-120000/models/inquisitive-bench.classifiers/14/model.npz",
                     metrics={"mean_kappa": 0.41, "labels": 212.0, "predicates": 43.0}, barrier="run1-b0003"),
        TrainBarrier(agent="inquisitive-bench", batch="run1-b0003", sessions=[f"bench-{i:04d}" for i in range(40)],
                     policy="inquisitive-bench.policy"),
        Committed(session="bench-7f3a2c", labels=5),
        Handoff(service="grounding", old_instance="host-1-4242", new_instance="host-2-4343",
                at_ns=1_797_000_000_000_000_000),
        BusError(service="nlu", instance="host-1-4242", source_key="opal/default/dialog/bench-7f3a2c/user",
                 error="rejected: UserTurn.state.round: Expected `int`, got `bool`", count=3),
        SurveyResponse(session="web-1a2b", agent="web", answers={"understood": 3, "again": 4, "natural": 2},
                       comment="it asked good questions", completion_code="9F3A77C1", success=True),
        StudyAnswer(session="web-1a2b", agent="web", turn=2, act="label_query", question="Does 'striped' apply?",
                    property="striped", images=[12, 40], answer="can't tell"),
        SessionAbandoned(session="web-1a2b", agent="web", turns=3, idle_s=1800.5, finished=False),
    ]


def instances() -> dict[str, object]:
    """One realistic message of every kind, by kind (the first of a kind where a builder has several)."""
    rng = np.random.default_rng(0)
    built = {}
    for message in [*objects_messages(rng), *hierarchy_messages(rng), *commands_messages(), *other_messages()]:
        built.setdefault(message.KIND, message)
    missing = MESSAGE_TYPES.keys() - built.keys()
    if missing:
        raise SystemExit(f"bench/codec.py builds no {sorted(missing)}: add them")
    return {kind: built[kind] for kind in MESSAGE_TYPES}


def median_us(call, seconds: float, repeat: int) -> float:
    """The median per-call time of `call`, in µs, over `repeat` timings of enough calls to take `seconds`."""
    start = time.perf_counter()
    call()
    number = max(1, int(seconds / max(time.perf_counter() - start, 1e-7)))
    timings = []
    for _ in range(repeat):
        start = time.perf_counter()
        for _ in range(number):
            call()
        timings.append((time.perf_counter() - start) / number)
    return statistics.median(timings) * 1e6


def measure(message, old, new, repeat: int) -> dict:
    old_bytes, new_bytes = old.encode(message, sent_ns=SENT_NS), new.encode(message, sent_ns=SENT_NS)
    same = old_bytes == new_bytes and old.decode(old_bytes) == new.decode(new_bytes) == message
    row = {"bytes": len(new_bytes), "same": same}
    for name, codec, data in (("old", old, old_bytes), ("new", new, new_bytes)):
        row[f"{name}_encode_us"] = median_us(lambda: codec.encode(message, sent_ns=SENT_NS), 0.002, repeat)
        row[f"{name}_decode_us"] = median_us(lambda: codec.decode(data), 0.002, repeat)
    row["encode_ratio"] = row["old_encode_us"] / row["new_encode_us"]
    row["decode_ratio"] = row["old_decode_us"] / row["new_decode_us"]
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--baseline", default=BASELINE, help="git revision of the old codec (default %(default)s)")
    parser.add_argument("--repeat", type=int, default=30, help="timings per figure (default %(default)s)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = parser.parse_args()
    old = load_codec(args.baseline)
    rows = {kind: measure(message, old, new_codec, args.repeat) for kind, message in instances().items()}
    if args.json:
        print(json.dumps({"baseline": args.baseline, "repeat": args.repeat, "messages": rows}, indent=2))
        return 0
    print(f"median µs per call over {args.repeat} timings; old = schemas/codec.py at {args.baseline}, new = working tree")
    print(f"{'message':20s} {'bytes':>7s} | {'encode old':>10s} {'new':>8s} {'old/new':>8s} | "
          f"{'decode old':>10s} {'new':>8s} {'old/new':>8s} | same")
    for kind, row in rows.items():
        print(f"{kind:20s} {row['bytes']:>7d} | {row['old_encode_us']:>10.1f} {row['new_encode_us']:>8.1f} "
              f"{row['encode_ratio']:>8.1f} | {row['old_decode_us']:>10.1f} {row['new_decode_us']:>8.1f} "
              f"{row['decode_ratio']:>8.1f} | {'yes' if row['same'] else 'NO'}")
    return 0 if all(row["same"] for row in rows.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
