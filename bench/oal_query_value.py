"""What a query is worth to its own dialog, and to later ones (chapter 5, thesis protocol).

REINFORCE maximises each episode's return: +correct / wrong for the guess, `query` per question.
A query pays off within its episode only through the in-dialog refit of the asked classifier
(l.757); what its label adds to later dialogs is no part of the episode's return. This measures
both on the same dialogs:

  within   success of the static policy asking 15 questions (with in-dialog refits) minus that
           of guessing at once, each dialog starting from the same classifiers (its labels are
           undone after it), after `--warmup` static dialogs built them;
  later    success of guessing at once after the warm-up dialogs minus that without classifiers.

`--on-topic` asks, instead of the static policy's random beam queries, only queries about the
description's own predicates (any other only when the beam has none): an upper reference for what
a query policy could gain within its dialog.

    python bench/oal_query_value.py [--warmup 300] [--dialogs 200] [--seed 0] [--on-topic] [--json PATH]
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.skills.objects.oal import StaticPolicy  # noqa: E402
from services.runtime.settings import Settings  # noqa: E402
from services.search.neighbours import ObjectIndex  # noqa: E402
from services.simulator.experiments.oal_policy import (PROTOCOLS, Knowledge, run_dialog,  # noqa: E402
                                                       split_by_predicates)
from services.simulator.users import SimulatedUser  # noqa: E402
from services.worlds.context import feature_contexts, world_and_features  # noqa: E402


class OnTopicPolicy(StaticPolicy):
    """`queries` questions drawn from the beam's on-topic ones (from all when it has none), then the guess."""

    def choose(self, candidates, features, asked, rng) -> int:
        if asked >= self.queries or not candidates.queries:
            return 0
        on_topic = [i + 1 for i, q in enumerate(candidates.queries) if q.on_topic]
        return int(rng.choice(on_topic or range(1, len(candidates.queries) + 1)))


def success_rate(world, user, knowledge: Knowledge, policy: StaticPolicy, pools, config, seed: int, dialogs: int,
                 undo: bool) -> float:
    """Dialogs i = 0..dialogs-1 drawn from (seed, i) alone, so each arm sees the same dialogs;
    with `undo` each starts from the knowledge as it was (only its own answers help it)."""
    wins = 0
    for i in range(dialogs):
        saved = (copy.deepcopy(knowledge.labels), list(knowledge.heard), dict(knowledge.bank.models),
                 dict(knowledge.usage), knowledge.dialogs) if undo else None
        wins += run_dialog(world, user, knowledge, policy, pools, config,
                           np.random.default_rng((seed, 1, i))).success
        if saved:
            knowledge.labels, knowledge.heard, knowledge.bank.models, knowledge.usage, knowledge.dialogs = saved
    return wins / dialogs


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--warmup", type=int, default=300, help="static dialogs that build the classifiers")
    parser.add_argument("--dialogs", type=int, default=200, help="dialogs per arm")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--on-topic", action="store_true", help="ask only about the description's predicates")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    settings = Settings()
    world, features = world_and_features(settings)
    config = dataclasses.replace(PROTOCOLS["thesis"], seed=args.seed)
    pools = split_by_predicates(world, config)["policy-train"]
    user = SimulatedUser(world)
    knowledge = Knowledge(features, feature_contexts(settings), ObjectIndex(features))
    knowledge.retrain(args.seed)
    cold = success_rate(world, user, knowledge, StaticPolicy(0), pools, config, args.seed, args.dialogs, undo=True)
    rng = np.random.default_rng((args.seed, 0))
    for _ in range(args.warmup):  # the static policy's dialogs, as in the initialisation phase
        knowledge.learn(run_dialog(world, user, knowledge, StaticPolicy(config.static_queries), pools, config,
                                   rng).labels)
    knowledge.retrain(args.seed)
    at_once = success_rate(world, user, knowledge, StaticPolicy(0), pools, config, args.seed, args.dialogs, undo=True)
    asking_policy = (OnTopicPolicy if args.on_topic else StaticPolicy)(config.static_queries)
    asking = success_rate(world, user, knowledge, asking_policy, pools, config, args.seed, args.dialogs, undo=True)
    rewards, asked = config.rewards, config.static_queries
    within = asking - at_once
    result = {"warmup_dialogs": args.warmup, "dialogs_per_arm": args.dialogs, "seed": args.seed,
              "queries": "on-topic" if args.on_topic else "static (random beam queries)",
              "success_without_classifiers": cold, "success_guessing_at_once": at_once,
              f"success_asking_{asked}": asking, f"within_dialog_gain_of_{asked}_queries": within,
              "later_gain_of_the_warmup_labels": at_once - cold,
              f"return_gain_of_{asked}_queries": within * (rewards.correct - rewards.wrong) + asked * rewards.query}
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
