"""Chapter 3 on hand-written commands (a benchmark, not a test): Recall@1 / @10 of the seed
parser and of each agent the chapter 3 experiment trains, the seed agent's first-turn
understanding, and dialog success when a simulated user opens with each sentence
(services/simulator/experiments/commands_language.py says how each is measured).

  python bench/commands_language.py [--set bench/data/commands_handwritten.jsonl] [--quick] [--seed-only] [--json]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.simulator.experiments.commands import CommandExperiment  # noqa: E402
from services.simulator.experiments.commands_language import evaluate, load_commands  # noqa: E402
from services.worlds.office import OfficeWorld  # noqa: E402

DEFAULT_SET = Path(__file__).with_name("data") / "commands_handwritten.jsonl"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--set", type=Path, default=DEFAULT_SET, help=f"JSON Lines commands (default: {DEFAULT_SET})")
    parser.add_argument("--office", type=Path, default=None, help="the building (default: Figure 3.1's)")
    parser.add_argument("--seed", type=int, default=0, help="the experiment's seed (default: 0)")
    parser.add_argument("--quick", action="store_true", help="train the agents on 4 x 10 dialogs instead of 4 x 50")
    parser.add_argument("--seed-only", action="store_true", help="the seed agent only (no agents trained)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = parser.parse_args()
    world = OfficeWorld.load(args.office)
    commands = load_commands(args.set, world)
    config = None if args.seed_only else (
        CommandExperiment(batch_size=10, test_dialogs=10, heldout_commands=20, imitation_dialogs=30, seed=args.seed)
        if args.quick else CommandExperiment(seed=args.seed))
    result = {"set": str(args.set), "quick": args.quick, **evaluate(world, commands, config)}
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"{result['commands']} commands from {args.set}")
    print(f"{'agent':10s} {'Recall@1':>9s} {'Recall@10':>10s} {'first turn':>11s} {'dialog success':>15s} {'avg length':>11s} {'static policy':>14s}")
    for row in result["rows"]:
        first = f"{row['first_turn']:.3f}" if "first_turn" in row else "-"
        length = "-" if row["avg_success_length"] is None else f"{row['avg_success_length']:.1f}"
        static = f"{row['dialog_success_static_policy']:.3f}" if "dialog_success_static_policy" in row else "-"
        print(f"{row['agent']:10s} {row['recall_at_1']:9.3f} {row['recall_at_10']:10.3f} {first:>11s} "
              f"{row['dialog_success']:15.3f} {length:>11s} {static:>14s}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
