"""Chapter 3's thesis protocol (`opal experiment commands --protocol thesis`): its settings, the
people's-language users with words only test users say, recognition noise, the separately
trained top-1 agent of Table 3.4, and the comparison cells and paired tests over seeds."""
import numpy as np
import pytest
from scipy import stats

from services.skills.commands.his_belief import Act
from services.skills.commands.ccg.lexicon import tokenize
from services.skills.commands.command_parser import seed_parser
from services.runtime.seeding import turn_rng
from services.simulator.command_users import (CommandUser, PeopleParaphraser, RecognitionNoise, generator_words,
                                              people_words)
from services.simulator.experiments import commands
from services.skills.commands import command_dialog_state
from services.worlds.office import OfficeWorld


@pytest.fixture(scope="module")
def world():
    return OfficeWorld.load()


def test_each_protocol_pins_its_settings():
    thesis, current = commands.protocol_config("thesis"), commands.protocol_config("current")
    # l.487: 4 batches of 50 dialogs across the four agents, about 12 per agent and batch; l.489: 100 test dialogs
    assert (thesis.batches, thesis.batch_size, thesis.test_dialogs) == (4, 12, 100)
    assert thesis.users == "people" and thesis.asr_noise == 0.0  # typed on Mechanical Turk: no recognition noise
    assert thesis.switched_off == ("batchwise",) and current.switched_off is None  # Table 3.4 switches off batchwise
    assert "batchwise-top1" in thesis.agents and commands.agent_beam("batchwise-top1") == 1
    assert (current.batches, current.batch_size, current.users) == (4, 50, "generator")
    assert current.agents == ("initial", "parser", "dialog", "full", "batchwise")  # today's
    overridden = commands.protocol_config("thesis", seed=3, batch_size=5, asr_noise=0.2, users=None)
    assert (overridden.batch_size, overridden.asr_noise, overridden.users, overridden.seed) == (5, 0.2, "people", 3)
    assert commands.protocol_config("thesis", quick=True).batch_size < thesis.batch_size


def heldout_only(world) -> set[str]:
    """The words only test users say: in people's held-out language and nowhere else."""
    lexicon = seed_parser(world)[0].lexicon
    return people_words("heldout") - people_words("train") - generator_words(world) - lexicon.seed_words


def said(users: PeopleParaphraser, world, dialogs: int, name: str) -> list[str]:
    """Commands and answers to requests and confirmations of users of random goals."""
    goals, rng, texts = world.goals(), turn_rng(name), []
    for _ in range(dialogs):
        goal = goals[int(rng.integers(len(goals)))]
        user = CommandUser(users, goal)
        texts.append(users.command(goal, rng))
        for role in goal.arguments:
            texts.append(user.respond(Act("request", role=role), 1, rng))
        texts.append(user.respond(Act("confirm", goal=goal), 1, rng))
        texts.append(user.respond(Act("confirm", role="recipient", value="nobody"), 1, rng))
    return texts


def test_heldout_words_are_in_no_training_data_and_in_the_test_users_language(world):
    parser, seed_pairs = seed_parser(world)
    unheard = heldout_only(world)
    assert len(unheard) >= 30 and {"espresso", "whopper", "swing", "affirmative"} <= unheard
    seed_tokens = {w for text, _ in seed_pairs for w in tokenize(text)}
    assert not unheard & (seed_tokens | parser.lexicon.seed_words)  # the initial parser never saw them
    training = {w for text in said(PeopleParaphraser(world, "train"), world, 400, "train") for w in tokenize(text)}
    assert not unheard & training
    test_texts = said(PeopleParaphraser(world, "test"), world, 400, "test")
    heard = [set(tokenize(text)) & unheard for text in test_texts]
    assert len(set().union(*heard)) >= 0.6 * len(unheard)  # most of them occur ...
    assert 0.1 < np.mean([bool(h) for h in heard]) < 0.6  # ... in some of the test users' sentences, not all
    # people's training-phase words are out of the seed too: what the parser can learn from dialogs
    learnable = people_words("train") - generator_words(world) - parser.lexicon.seed_words
    assert {"grab", "send", "drive", "latte", "boardroom", "yup"} <= learnable & training


def test_people_users_are_harder_for_the_seed_parser_than_the_generator_users(world):
    domain = commands.CommandDomain(world)
    _, test_goals = commands.split_goals(world, 0)
    parser = seed_parser(world)[0]
    recall = {}
    for users in ("generator", "people"):
        config = commands.CommandExperiment(heldout_commands=12, users=users)
        recall[users] = commands.recall(parser, domain.kb, commands.heldout_commands(domain, test_goals, config), 1).mean()
    assert recall["people"] < recall["generator"] - 0.1


def test_recognition_noise_drops_and_mishears_words_at_its_rate(world):
    vocabulary = generator_words(world)
    noise = RecognitionNoise(0.3, vocabulary)
    sentence = "please bring the coffee to dave daniel in the kitchen now"
    assert RecognitionNoise(0.0, vocabulary).hear(sentence, turn_rng("n")) == sentence
    assert noise.hear(sentence, turn_rng("n", 1)) == noise.hear(sentence, turn_rng("n", 1))
    words = sentence.split()
    kept = dropped = misheard = 0
    for n in range(300):
        heard = noise.hear(sentence, turn_rng("n", n)).split()
        dropped += len(words) - len(heard)
        kept += sum(w in words for w in heard)
        misheard += sum(w not in words for w in heard)
    total = 300 * len(words)
    assert 0.25 < (dropped + misheard) / total < 0.35 and 0.4 < dropped / (dropped + misheard) < 0.6
    assert noise.similar("coffee") and "coffee" not in noise.similar("coffee")
    config = commands.CommandExperiment(asr_noise=0.3)
    assert commands.CommandDomain(world).noise(commands.CommandExperiment()) is None
    assert commands.CommandDomain(world).noise(config).rate == 0.3


def test_noise_changes_what_the_system_hears_not_what_the_user_says(world):
    domain = commands.CommandDomain(world)
    agent = commands.CommandAgent(seed_parser(world)[0], commands.CommandPolicy(), static=True)
    noise = RecognitionNoise(0.5, generator_words(world))
    heard = {}
    for name, hearing in (("clean", None), ("noisy", noise)):
        take, heard[name] = commands.in_process_turn(domain, agent), []

        def listening(turn, take=take, texts=heard[name]):
            texts.append(turn.text)
            return take(turn)
        commands.play_dialog(domain, listening, command_dialog_state("s", "a", "noise/1", True, False, 10),
                             world.goals()[5], noise=hearing)
    said, noisy = heard["clean"][0].split(), heard["noisy"][0].split()  # the same opening, heard otherwise
    assert noisy != said and set(noisy) - set(said) <= set(noise.vocabulary)


def test_the_top1_agent_is_trained_and_tested_with_the_top_parse_only(world, monkeypatch):
    beams: dict[int, set[tuple[str, int]]] = {}  # per agent object, in the order the agents run
    run_dialog = commands.run_dialog

    def recording(domain, agent, goal, seed, explore, beam_size=10, **kw):
        if "/imitate/" not in seed:
            beams.setdefault(id(agent), set()).add((seed.split("/")[1], beam_size))
        return run_dialog(domain, agent, goal, seed, explore, beam_size, **kw)
    monkeypatch.setattr(commands, "run_dialog", recording)
    config = commands.CommandExperiment(batches=1, batch_size=2, test_dialogs=2, heldout_commands=2,
                                        imitation_dialogs=2, users="people", agents=("batchwise", "batchwise-top1"))
    results = commands.run_experiment(world, config)
    batchwise, top1 = beams.values()
    assert batchwise == {("train", 10), ("test", 10), ("test", 1)}  # the beam switched off at test only
    assert top1 == {("train", 1), ("test", 1)}  # trained with the top parse only throughout
    rows = {row["agent"]: row for row in commands.summary_rows(results)}
    assert rows["batchwise-top1"]["beam"] == 1
    assert rows["batchwise-top1"]["success_rate"] == rows["batchwise-top1"]["top1_success_rate"]


def summary(seed: int, success: dict[str, list[float]], recall: dict[str, list[float]]) -> dict:
    rows = [{"agent": a, "success_rate": float(np.mean(s)), "avg_success_length": 2.0 + seed, "recall_at_1": np.mean(recall[a]),
             "recall_at_10": 1.0, "top1_success_rate": 0.5, "top1_avg_success_length": 1.0,
             "train_success_per_batch": [0.1, 0.2], "train_length_per_batch": [3.0, 2.0]} for a, s in success.items()]
    outcomes = {a: {"success": s, "success_lengths": [2, 3], "top1_success": s[::-1], "top1_success_lengths": [1, 2],
                    "recall_at_1": recall[a], "recall_at_10": [1.0] * len(recall[a])} for a, s in success.items()}
    outcomes["initial-parser"] = {"recall_at_1": recall["initial"], "recall_at_10": [1.0] * len(recall["initial"])}
    return {"rows": rows, "outcomes": outcomes}


def test_comparisons_carry_the_thesis_figures_and_the_tests_pair_the_same_dialogs():
    summaries = [summary(seed, {"initial": [0, 1, 0, 0], "parser": [1, 0, 1, 0], "batchwise": [1, 1, 1, seed % 2]},
                         {"initial": [0, 1], "parser": [1, 1], "batchwise": [1, seed % 2]}) for seed in range(3)]
    cells = {(c.table, c.row, c.metric): c for c in commands.comparisons(summaries)}
    batchwise = cells[("3.2", "Parser & Dialog - batchwise", "% successful dialogs")]
    assert batchwise.thesis == 78 and batchwise.ours["n"] == 3
    assert batchwise.ours["mean"] == pytest.approx(100 * (0.75 + 1.0 + 0.75) / 3)  # percent, as the thesis
    assert cells[("3.3", "None", "Recall@10")].thesis == 0.611 and cells[("3.4", "10", "Dialog length")].thesis == 12.18
    assert cells[("3.2", "Parser & Dialog - batchwise", "Average dialog length")].ours["mean"] == pytest.approx(3.0)
    tests = {t["test"]: t for t in commands.significance(summaries)}
    pooled = [np.concatenate([s["outcomes"][a]["success"] for s in summaries]) for a in ("batchwise", "parser")]
    assert tests["success, batchwise vs parser"]["paired_over_dialogs"] == pytest.approx(
        stats.ttest_rel(*pooled).pvalue)
    assert tests["success, batchwise vs parser"]["dialogs"] == 12
    recall_1 = [np.concatenate([s["outcomes"][a]["recall_at_1"] for s in summaries]) for a in ("parser", "initial")]
    assert tests["Recall@1, parser vs the initial parser"]["paired_over_commands"] == pytest.approx(
        stats.ttest_rel(*recall_1).pvalue)
    assert all(line.startswith("Table 3.") for line in commands.test_lines(list(tests.values())))
