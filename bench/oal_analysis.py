"""What a chapter 4 run did, from its run dir (the MCAP log and the models): per agent and
round the questions asked, how many were on-topic and how many were about words that name
an attribute of the world, and the success rate of guesses made with a usable classifier
(some description predicate with C(p) > 0: the scores were not all tied) and without;
per agent the classifiers of its last model version.

  python bench/oal_analysis.py runs/<timestamp> [--json]
"""
from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from replay.reader import iter_records  # noqa: E402
from replay.train import log_metadata_records, resolve_settings  # noqa: E402
from schemas.codec import decode  # noqa: E402
from services.models.names import agent_of  # noqa: E402
from services.models.store import ModelStore  # noqa: E402
from services.simulator.users import SimulatedUser  # noqa: E402
from services.skills.objects.classifiers import ClassifierBank  # noqa: E402
from services.worlds.context import world_and_features  # noqa: E402


def analyse(run_dir: Path) -> dict:
    settings = resolve_settings(log_metadata_records([run_dir]))
    world, _ = world_and_features(settings)
    user = SimulatedUser(world)
    last_grounding, outcomes = {}, {}
    for record in iter_records([run_dir], topics=["Grounding", "Outcome"]):
        message = decode(record.data)
        (last_grounding if record.topic == "Grounding" else outcomes)[message.state.session] = message
    rounds: dict = collections.defaultdict(lambda: collections.Counter())
    for session, outcome in outcomes.items():
        state = outcome.state
        counts = rounds[(agent_of(state.agent).split("-")[0], state.round)]
        counts["dialogs"] += 1
        counts["questions"] += len(state.asked)
        counts["on_topic"] += sum(q.on_topic for q in state.asked)
        counts["attribute_words"] += sum(q.predicate in user.attributes_of_stem for q in state.asked)
        scored = len(set(last_grounding[session].scores)) > 1 if session in last_grounding else False
        counts["scored" if scored else "tied"] += 1
        counts["scored_success" if scored else "tied_success"] += outcome.success
    rows = []
    for (agent, r), c in sorted(rounds.items()):
        rows.append({"agent": agent, "round": r, "dialogs": c["dialogs"], "questions": c["questions"],
                     "on_topic": c["on_topic"] / max(1, c["questions"]),
                     "attribute_words": c["attribute_words"] / max(1, c["questions"]),
                     "with_classifier": c["scored"], "success_with_classifier": c["scored_success"] / max(1, c["scored"]),
                     "success_tied": c["tied_success"] / max(1, c["tied"])})
    store = ModelStore(run_dir / "models")
    models = {}
    for name in store.names():
        bank = store.load(name, store.latest(name), ClassifierBank.load)
        models[name] = {"heard": len(bank.models), "classifiers": sum(m.has_classifier for m in bank.models.values()),
                        "usable": sum(bank.kappa(p) > 0 for p in bank.models)}
    return {"rows": rows, "models": models}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    result = analyse(args.run_dir)
    if args.json:
        print(json.dumps(result))
        return
    print(f"{'agent':12s} {'round':>5s} {'questions':>9s} {'on-topic':>8s} {'attr words':>10s} "
          f"{'with clf':>8s} {'success w/':>10s} {'success tied':>12s}")
    for row in result["rows"]:
        print(f"{row['agent']:12s} {row['round']:>5d} {row['questions']:>9d} {row['on_topic']:>8.2f} "
              f"{row['attribute_words']:>10.2f} {row['with_classifier']:>8d} {row['success_with_classifier']:>10.3f} "
              f"{row['success_tied']:>12.3f}")
    for name, model in sorted(result["models"].items()):
        print(f"{name}: {model['heard']} predicates heard, {model['classifiers']} classifiers, "
              f"{model['usable']} with C(p) > 0")


if __name__ == "__main__":
    main()
