"""The options every chapter's reproduction takes, apart from reproduce.py so that `opal`'s parser
imports no science stack."""
from __future__ import annotations

from pathlib import Path

PROTOCOLS = ("thesis", "current")


def add_protocol_arguments(parser, seeds_default: int = 5) -> None:
    """--protocol, --seeds, --jobs and --report for an experiment's subcommand."""
    parser.add_argument("--protocol", choices=PROTOCOLS, default="thesis",
                        help="thesis: the thesis' protocol (batches, lengths, resets, candidates, calibration); "
                             "current: opal's shorter settings before the reproduction, for comparison "
                             "(default: thesis; flags given explicitly override either)")
    parser.add_argument("--seeds", type=int, default=seeds_default,
                        help=f"seeds from --seed on, each a full run (default: {seeds_default})")
    parser.add_argument("--jobs", type=int, default=1,
                        help="seeds (and conditions) run in this many processes (default: 1)")
    parser.add_argument("--report", type=Path, default=None,
                        help="directory for table.md and the plots (default: <run dir>/reports/<experiment>-<protocol>)")
