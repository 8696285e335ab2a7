"""Chapter 4's experiment (section 4.5, Table 4.1): what each protocol of `opal demo` sets, the
comparison cells over seeds, and the count of label queries that asked a labelled pair again."""
from __future__ import annotations

import pytest

from schemas.messages import DialogState, Outcome, Query
from services.cli import build_parser
from services.simulator.demo import THESIS, over_seeds, rounds_config
from services.simulator.experiments.oal_rounds import relabelling_queries


def config_of(*argv):
    return rounds_config(build_parser().parse_args(["demo", *argv]))


def test_the_thesis_protocol_is_the_default_and_refits_between_rounds_without_asking_a_labelled_pair():
    default, thesis = config_of(), config_of("--protocol", "thesis")
    assert default == thesis
    assert (thesis.rounds, thesis.retrain, thesis.unlabeled_only, thesis.dialogs_per_round) == (3, "round", True, 40)
    assert (thesis.test_size, thesis.train_size, thesis.fold_size, thesis.batch_size) == (4, 8, 8, 1)
    assert build_parser().parse_args(["demo"]).seeds == 1  # `make demo`: one seed over the services


def test_the_current_protocol_keeps_todays_demo():
    current = config_of("--protocol", "current")
    assert (current.rounds, current.retrain, current.unlabeled_only, current.dialogs_per_round) == (3, "dialog", False, 80)
    assert config_of("--protocol", "current", "--quick").dialogs_per_round == 12


def test_flags_override_the_protocol():
    changed = config_of("--protocol", "thesis", "--retrain", "dialog", "--no-unlabeled-only", "--dialogs", "7")
    assert (changed.retrain, changed.unlabeled_only, changed.dialogs_per_round) == ("dialog", False, 7)
    assert config_of("--protocol", "current", "--unlabeled-only").unlabeled_only


def outcome(round_: int, asked: list[Query], train=(10, 11, 12)) -> Outcome:
    state = DialogState(session="s", agent="baseline", round=round_, training=True, test_objects=[1, 2],
                        train_objects=list(train), asked=asked)
    return Outcome(state=state, target=1, guess=2, success=False)


def test_relabelling_queries_count_label_queries_on_pairs_earlier_answers_labelled():
    dialogs = [outcome(1, [Query("label", "red", True, object_id=10, label=True),
                           Query("example", "mug", False, none_of_these=True)]),
               outcome(1, [Query("label", "red", True, object_id=10, label=False),  # asked in dialog 1
                           Query("label", "mug", False, object_id=12, label=False),  # "none of these" labelled it
                           Query("label", "red", True, object_id=11, label=True)]),
               outcome(2, [Query("example", "tall", True, example=11), Query("label", "red", True, object_id=11)])]
    assert relabelling_queries(dialogs) == [0, 2, 1]


def test_over_seeds_gives_table_4_1_cells_with_intervals_and_the_tests():
    def rows(seed_rates):
        return [{"agent": agent, "round": r, "success_rate": rate, "dialogs": 40, "mean_questions": 3.0,
                 "mean_length": 4.0 + r, "relabelling_queries": 0}
                for agent, rates in seed_rates.items() for r, rate in enumerate(rates, start=1)]
    per_seed = [{"seed": s, "rows": rows({"baseline": (0.25 + d, 0.375 + d, 0.25 + d), "inquisitive": (0.5 + d / 2, 0.5 - d, 0.5 + d)})}
                for s, d in enumerate((0.0, 0.0625, 0.125))]
    comparisons, curves, tests = over_seeds(per_seed, rounds=3)
    cells = {(c.table, c.row, c.metric): c for c in comparisons}
    last = cells[("4.1", "round 3", "inquisitive success rate")]
    assert last.thesis == THESIS["inquisitive"][2] == 0.325
    assert last.ours["n"] == 3 and last.ours["mean"] == pytest.approx(0.5625)
    assert last.ours["ci95"][0] < 0.5625 < last.ours["ci95"][1]
    assert cells[("4.1", "round 2", "baseline dialog length")].ours["mean"] == pytest.approx(6.0)
    assert curves["success"]["baseline"] == [[0.25, 0.375, 0.25], [0.3125, 0.4375, 0.3125], [0.375, 0.5, 0.375]]
    # round 3: inquisitive is 0.25 above baseline in every seed
    assert tests["round 3: inquisitive vs baseline success, Welch p over seeds"] < 0.05
    assert tests["round 3: inquisitive vs baseline success, paired p over seeds"] is None  # the differences are constant
    assert tests["round 1: inquisitive vs baseline success, paired p over seeds"] < 0.05


@pytest.mark.parametrize("in_process", [True, False])
def test_the_demo_refuses_a_run_dir_where_an_earlier_run_left_labels(tmp_path, capsys, in_process):
    """A rerun into the same --run-dir would have the trainer start from the earlier run's labels."""
    from services.cli import main
    earlier = tmp_path / "seeds" / "1" if in_process else tmp_path
    earlier.mkdir(parents=True, exist_ok=True)
    (earlier / "labels.sqlite").write_bytes(b"")
    argv = ["demo", "--run-dir", str(tmp_path), "--seed", "0", "--seeds", "2", *(["--in-process"] if in_process else [])]
    assert main(argv) == 2
    error = capsys.readouterr().err
    assert f"{earlier / 'labels.sqlite'} is an earlier run's" in error and "--run-dir" in error
    assert not (tmp_path / "results.json").exists()
