"""Chapter 3's command dialogs: HIS belief, summary space, static and KTD-Q policies, simulated
users, induced training pairs, the experiment and `opal parse` / `opal experiment commands`."""
import json
import subprocess
import sys

import numpy as np
import pytest

from services.skills.commands.his_belief import (MISMATCH, TYPE_GIVEN_ACT, Act, GoalSpace, Hypothesis, Partition, initial_belief, joint_belief,
                                           split, update)
from services.skills.commands.knowledge_base import Grounded, KnowledgeBase
from services.skills.commands.ccg.training import induced_pairs
from services.skills.commands.command_parser import seed_parser
from services.skills.commands.command_ktdq import CommandPolicy, Step
from services.skills.commands.command_summary import DIM, full_act, static_act, summarise
from services.runtime.seeding import turn_rng
from services.simulator.command_users import MISSPELLINGS, NO, YES, CommandUser, Paraphraser
from services.simulator.experiments import commands
from services.worlds.office import Goal, OfficeWorld

COFFEE_DAVE = Goal("bring", (("item", "coffee"), ("recipient", "dave")))


@pytest.fixture(scope="module")
def world():
    return OfficeWorld.load()


@pytest.fixture(scope="module")
def space(world):
    return GoalSpace(world)


def covers(space, belief):
    goals = [g for p in belief for g in p.goals]
    return sorted(goals) == sorted(space.everything) and len(goals) == len(set(goals))


def test_a_confident_command_makes_its_goal_the_top_partition(space):
    beam = [(Grounded("command", goal=COFFEE_DAVE), 0.9), (None, 0.1)]
    belief = update(initial_belief(space), space.hypotheses(beam, Act("repeat")), Act("repeat"))
    assert covers(space, belief) and sum(p.belief for p in belief) == pytest.approx(1.0)
    assert belief[0].goals == {space.index[COFFEE_DAVE]} and belief[0].belief > 0.5


def test_answers_are_read_against_the_system_act(world, space):
    dave = space.hypotheses([(Grounded("entity", entity="dave"), 1.0)], Act("request", role="recipient"))
    assert len(dave) == 1 and dave[0].kind == "entity"
    assert {space.goals[g].arguments["recipient"] for g in dave[0].goals} == {"dave"}
    # a person named where a location is asked means their office
    alice = space.hypotheses([(Grounded("entity", entity="alice"), 1.0)], Act("request", role="location"))
    assert {space.goals[g] for g in alice[0].goals} == {Goal("navigate", (("location", "alice_office"),))}
    confirm = Act("confirm", goal=COFFEE_DAVE)
    no = space.hypotheses([(Grounded("no"), 1.0)], confirm)[0]
    assert no.kind == "confirmation" and space.index[COFFEE_DAVE] not in no.goals
    assert len(no.goals) == len(space.goals) - 1
    yes_to_nothing = space.hypotheses([(Grounded("yes"), 1.0)], Act("repeat"))[0]
    assert yes_to_nothing.kind == "none" and yes_to_nothing.goals == space.everything


def test_no_to_a_confirmation_lowers_its_goal_and_yes_raises_it(space):
    start = update(initial_belief(space), space.hypotheses([(Grounded("command", goal=COFFEE_DAVE), 0.6)],
                                                            Act("repeat")), Act("repeat"))
    prior = next(p.belief for p in start if p.goals == {space.index[COFFEE_DAVE]})
    confirm = Act("confirm", goal=COFFEE_DAVE)
    for answer, direction in (("yes", 1), ("no", -1)):
        after = update(start, space.hypotheses([(Grounded(answer), 0.95)], confirm), confirm)
        posterior = next(p.belief for p in after if p.goals == {space.index[COFFEE_DAVE]})
        assert np.sign(posterior - prior) == direction and covers(space, after)


def test_joint_belief_is_the_product_of_its_factors():
    """b(p,u) = k P(u) T(m,u) M(u,m,p) b(p) / B(u), hand-computed for two partitions and two
    hypotheses, B(u) = sum_p M(u,m,p) |p| / |goals|."""
    partitions = [Partition(frozenset({0}), 0.25), Partition(frozenset({1, 2}), 0.75)]
    hypotheses = [Hypothesis("command", frozenset({0}), 0.8), Hypothesis("none", frozenset({0, 1, 2}), 0.2)]
    joint = joint_belief(partitions, hypotheses, Act("repeat"))
    T = TYPE_GIVEN_ACT["repeat"]
    command_prior = 1 / 3 + 2 / 3 * MISMATCH  # goal 0 is one of three
    expected = np.array([[0.25 * 0.8 * T["command"] / command_prior, 0.25 * 0.2 * T["none"]],
                         [0.75 * 0.8 * T["command"] * MISMATCH / command_prior, 0.75 * 0.2 * T["none"]]])
    assert np.allclose(joint, expected / expected.sum())


def test_a_top_parse_outweighs_all_other_goals_on_the_first_turn(space):
    """The first-turn bug of issue 14: a beam whose top parse names one goal of 133 while much of
    its mass grounds to nothing. The named goal, not "all other goals", is the top partition."""
    alice_office = Goal("navigate", (("location", "alice_office"),))
    beam = [(Grounded("command", goal=alice_office), 0.38), (None, 0.45), (Grounded("entity", entity="alice"), 0.17)]
    belief = update(initial_belief(space), space.hypotheses(beam, Act("repeat")), Act("repeat"))
    assert belief[0].goals == {space.index[alice_office]} and belief[0].belief > 0.8
    # the null hypothesis alone says nothing: the belief stays as it was
    start = update(initial_belief(space), space.hypotheses([(Grounded("command", goal=COFFEE_DAVE), 0.5)],
                                                            Act("repeat")), Act("repeat"))
    after = update(start, space.hypotheses([(None, 1.0)], Act("repeat")), Act("repeat"))
    assert sorted((sorted(p.goals), round(p.belief, 9)) for p in after) == \
        sorted((sorted(p.goals), round(p.belief, 9)) for p in start)


def test_evidence_accumulates_over_turns(space):
    """A "sure" the parser reads as yes or no alike still raises the confirmed goal, turn after
    turn: B(u) is the goal prior's. (Divided by the current belief instead, each turn's belief
    was the parser's split again, 0.5, and the static policy confirmed until the user gave up.)"""
    start = update(initial_belief(space), space.hypotheses([(Grounded("command", goal=COFFEE_DAVE), 0.4),
                                                            (None, 0.6)], Act("repeat")), Act("repeat"))
    confirm = Act("confirm", goal=COFFEE_DAVE)
    unsure = [(Grounded("yes"), 0.4), (Grounded("no"), 0.4), (None, 0.2)]
    beliefs = [next(p.belief for p in start if p.goals == {space.index[COFFEE_DAVE]})]
    belief = start
    for _ in range(2):
        belief = update(belief, space.hypotheses(unsure, confirm), confirm)
        beliefs.append(next(p.belief for p in belief if p.goals == {space.index[COFFEE_DAVE]}))
    assert beliefs[0] < beliefs[1] < beliefs[2] and beliefs[2] > 0.8


def test_split_shares_belief_by_goal_counts():
    parts = split([Partition(frozenset(range(4)), 0.8)], frozenset({0}))
    assert sorted((len(p.goals), round(p.belief, 6)) for p in parts) == [(1, 0.2), (3, 0.6)]


def test_summary_features_and_static_policy(space):
    belief = initial_belief(space)
    lost = summarise(space, belief, None, [], 1)
    assert lost.vector().shape == (DIM,) and static_act(lost) == "repeat"
    sure = update(belief, space.hypotheses([(Grounded("command", goal=COFFEE_DAVE), 1.0)], Act("repeat")),
                  Act("repeat"))
    summary = summarise(space, sure, belief[0].goals, space.hypotheses([(Grounded("command", goal=COFFEE_DAVE),
                                                                         1.0)], Act("repeat")), 2)
    assert summary.top_goals == 1 and summary.uncertain == 0 and summary.last_type == "command"
    assert not summary.same_partition and summary.action == "bring"
    assert static_act(summary) == "execute"
    assert full_act("execute", space, sure, summary) == Act("execute", goal=COFFEE_DAVE)
    assert full_act("confirm", space, sure, summary) == Act("confirm", goal=COFFEE_DAVE)
    dave = space.hypotheses([(Grounded("entity", entity="dave"), 1.0)], Act("request", role="recipient"))
    partial = update(belief, dave, Act("request", role="recipient"))
    partial_summary = summarise(space, partial, None, dave, 2)
    assert partial_summary.uncertain == 1 and static_act(partial_summary) == "request"
    assert full_act("request", space, partial, partial_summary) == Act("request", role="item")


def test_ktdq_imitates_a_policy_then_learns_from_rewards(tmp_path):
    rng = np.random.default_rng(0)
    states = [np.r_[rng.random(DIM - 1), 1.0] for _ in range(60)]
    episodes = [[Step(s, int(s[0] > 0.5) * 3, -1.0)] for s in states]  # execute when feature 0 is high
    policy = CommandPolicy(epsilon=0.0)
    assert policy.imitate(episodes) > 0.9
    before = policy.learner.theta.copy()
    policy.learn([[Step(states[0], 3, 20.0)]])
    assert not np.allclose(before, policy.learner.theta)
    policy.save(tmp_path / "policy.npz")
    loaded = CommandPolicy.load(tmp_path / "policy.npz")
    assert loaded.content_hash() == policy.content_hash()
    assert np.allclose(loaded.values(states[1]), policy.values(states[1]))


def test_simulated_users_paraphrase_answer_and_give_up(world):
    say = Paraphraser(world, misspelling_rate=0.0)
    texts = {say.command(COFFEE_DAVE, turn_rng("t", n)) for n in range(40)}
    assert len(texts) > 20  # a rich paraphrase generator
    assert say.command(COFFEE_DAVE, turn_rng("same")) == say.command(COFFEE_DAVE, turn_rng("same"))
    assert any("coffee" in t for t in texts) and any("daniel" in t for t in texts)
    assert Paraphraser(world, misspelling_rate=1.0).misspell("calendar", turn_rng("x")) == MISSPELLINGS["calendar"]
    user = CommandUser(Paraphraser(world, off_topic_rate=0.0), COFFEE_DAVE, patience=3, give_up_rate=1.0)
    assert user.respond(Act("confirm", goal=COFFEE_DAVE), 1, turn_rng("a")) in YES
    assert user.respond(Act("confirm", role="recipient", value="carol"), 1, turn_rng("b")) in NO
    assert user.respond(Act("repeat"), 3, turn_rng("c")) is None


def test_induced_pairs_keep_responses_that_ground_to_the_final_goal(world):
    parser = seed_parser(world)[0]
    kb = KnowledgeBase(world)
    turns = [(Act("repeat"), "bring dave a coffee please"), (Act("request", role="item"), "a coffee"),
             (Act("confirm", goal=COFFEE_DAVE), "yes"), (Act("repeat"), "5")]
    pairs = induced_pairs(parser, kb, turns, COFFEE_DAVE)
    assert pairs == [("bring dave a coffee please", "bring(coffee,dave)"), ("a coffee", "coffee"), ("yes", "yes")]


def test_experiment_pairs_users_and_learning_agents_change(world):
    config = commands.CommandExperiment(batches=2, batch_size=6, test_dialogs=6, heldout_commands=12,
                                        agents=("initial", "parser", "batchwise"))
    results = commands.run_experiment(world, config)
    goals = {name: [d.goal for d in measured["test"][10]] for name, measured in results["agents"].items()}
    assert goals["initial"] == goals["parser"] == goals["batchwise"]  # the same users
    train, test = commands.split_goals(world, 0)
    assert not set(train) & set(test) and set(goals["initial"]) <= set(test)
    rows = {row["agent"]: row for row in commands.summary_rows(results)}
    assert set(rows) == {"initial", "parser", "batchwise"}
    for row in rows.values():
        assert 0 <= row["success_rate"] <= 1 and 0 <= row["recall_at_1"] <= row["recall_at_10"] <= 1
    assert rows["initial"]["recall_at_1_p"] is None  # the initial parser against itself
    initial, learned = results["initial_recall"], results["agents"]["parser"]["recall"]
    assert not np.array_equal(initial[1], learned[1]) or rows["parser"]["recall_at_1_p"] is None


def test_cli_parse_json_and_experiment(tmp_path):
    out = subprocess.run([sys.executable, "-m", "services.cli", "parse", "bring robert a coffee", "--json",
                          "--run-dir", str(tmp_path / "run")], capture_output=True, text=True, check=True)
    beam = json.loads(out.stdout)["beam"]
    assert beam[0]["action"] == "bring" and beam[0]["args"] == {"item": "coffee", "recipient": "robert"}
    assert set(beam[0]) >= {"logical_form", "score", "action", "args"}
    results = tmp_path / "results.json"
    subprocess.run([sys.executable, "-m", "services.cli", "experiment", "commands", "--protocol", "current",
                    "--seeds", "1", "--quick", "--batches", "1", "--batch-size", "3", "--test-dialogs", "3",
                    "--heldout", "5", "--agents", "initial", "dialog", "--json", str(results),
                    "--report", str(tmp_path / "report")], capture_output=True, text=True, check=True)
    document = json.loads(results.read_text())
    rows = document["rows"]
    assert [r["agent"] for r in rows] == ["initial", "dialog"] and document["protocol"] == "current"
    cells = {(c["table"], c["row"], c["metric"]) for c in document["comparison"]}
    assert ("3.2", "Dialog", "% successful dialogs") in cells and ("3.3", "None", "Recall@1") in cells
    assert (tmp_path / "report" / "table.md").exists() and (tmp_path / "report" / "success.png").exists()
    for row in rows:
        assert set(row) >= {"agent", "success_rate", "avg_success_length", "recall_at_1", "recall_at_10"}


def test_cli_agents_match_the_experiment():
    from services.cli import COMMAND_AGENTS
    assert COMMAND_AGENTS == tuple(commands.AGENTS)
