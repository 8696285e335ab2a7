"""Chapter 3 on people's language: the seed lexicon from the building (names, titles, roles,
possessives without apostrophe, needs, fillers), the speaker ("me", "my"), zero-shot verbs,
the held-out-template users and the hand-written-commands measures (on a dev set of our own)."""
from pathlib import Path

import numpy as np
import pytest

from services.skills.commands.knowledge_base import KnowledgeBase
from services.skills.commands.ccg.lexicon import Lexicon, person_named
from services.skills.commands.ccg.parser import SemanticParser
from services.skills.commands.command_parser import seed_parser
from services.runtime.seeding import turn_rng
from services.simulator.command_users import HeldoutParaphraser, Paraphraser
from services.simulator.experiments import commands
from services.simulator.experiments.commands_language import evaluate, first_turn, load_commands
from services.worlds.office import Goal, OfficeWorld

DEV = Path(__file__).with_name("data") / "commands_dev.jsonl"


@pytest.fixture(scope="module")
def world():
    return OfficeWorld.load()


@pytest.fixture(scope="module")
def parser(world):
    return seed_parser(world)[0]


def top_goal(parser, world, text):
    """The goal the best parse grounds to, or None."""
    grounded = KnowledgeBase(world).ground(parser.parse(text)[0].meaning)
    return grounded.goal if grounded is not None and grounded.kind == "command" else None


@pytest.mark.parametrize("text, goal", [
    ("bring bob a coffee", Goal("bring", (("item", "coffee"), ("recipient", "robert")))),
    ("go to walters office", Goal("navigate", (("location", "walter_office"),))),
    ("could you please bring dr parker a burger", Goal("bring", (("item", "hamburger"), ("recipient", "peggy")))),
    ("hey robot, go to the meeting room", Goal("navigate", (("location", "conference_room"),))),
    ("the director needs a day planner", Goal("bring", (("item", "calendar"), ("recipient", "mallory")))),
    ("frannie wants a sandwich, bring it to her", Goal("bring", (("item", "sandwich"), ("recipient", "francis")))),
    ("find the secretary in her office", Goal("navigate", (("location", "alice_office"),))),
    ("go to francis office", Goal("navigate", (("location", "francis_office"),))),
    ("take the stapler to walters office", Goal("bring", (("item", "stapler"), ("recipient", "walter")))),
])
def test_the_seed_parser_reads_the_buildings_words_first(parser, world, text, goal):
    assert top_goal(parser, world, text) == goal


def test_me_and_my_are_the_speaker_bound_at_grounding(parser, world):
    kb = KnowledgeBase(world)
    top = parser.parse("bring me a coffee")[0]
    assert "speaker" in top.logical_form
    assert kb.ground(top.meaning) is None  # nobody known is speaking: it does not ground
    assert kb.ground(top.meaning, "carol").goal == Goal("bring", (("item", "coffee"), ("recipient", "carol")))
    mine = parser.parse("go to my office")[0]
    assert kb.ground(mine.meaning, "dave").goal == Goal("navigate", (("location", "dave_office"),))
    assert kb.ground(parser.parse("i need a pen")[0].meaning, "evelyn").goal.arguments["recipient"] == "evelyn"


def test_people_are_named_by_any_of_their_names(world):
    assert person_named(world, "I'm Dr Parker") == "peggy"
    assert person_named(world, "bob") == "robert" and person_named(world, "walter") == "walter"
    assert person_named(world, "the director") == "mallory"
    assert person_named(world, "zorro") is None and person_named(world, "dr") is None  # several PhDs


def test_unknown_verbs_get_zero_shot_meanings_from_the_text_encoder(world):
    lexicon = Lexicon(world, encoder=None)
    assert not lexicon.related("carry")  # no encoder: no meaning feature
    with_encoder = SemanticParser(world).lexicon
    related = with_encoder.related("carry")
    bring = next(v for (cat, meaning), v in related.items() if str(cat) == "(S/PP)/NP")
    assert bring > 0 and bring > np.mean(list(related.values()))
    assert any(name == "meaning" for entry in with_encoder.candidates("carry") for name, _ in entry.features)


def test_heldout_users_say_what_no_training_user_says(world):
    goals = world.goals()
    training, heldout = Paraphraser(world, misspelling_rate=0), HeldoutParaphraser(world, misspelling_rate=0)
    rng = turn_rng("train-users")
    said = {training.command(goals[int(rng.integers(len(goals)))], rng) for _ in range(20000)}
    rng = turn_rng("heldout-users")
    unheard = [heldout.command(goals[int(rng.integers(len(goals)))], rng) for _ in range(300)]
    assert not said & set(unheard)
    config = commands.CommandExperiment(heldout_commands=20, test_users="heldout")
    domain = commands.CommandDomain(world)
    _, test = commands.split_goals(world, 0)
    assert [t for t, _ in commands.heldout_commands(domain, test, config)] != \
        [t for t, _ in commands.heldout_commands(domain, test, commands.CommandExperiment(heldout_commands=20))]


def test_dev_commands_are_understood_on_the_first_turn(world):
    dev = load_commands(DEV, world)
    assert len(dev) >= 30 and any(c.speaker for c in dev)
    result = evaluate(world, dev)
    (seed,) = result["rows"]
    assert seed["agent"] == "seed" and seed["recall_at_1"] >= 0.85 and seed["first_turn"] >= 0.95
    assert 0 <= seed["recall_at_1"] <= seed["recall_at_10"] <= 1 and seed["dialog_success"] >= 0.9


def test_first_turn_counts_only_the_right_goal(world):
    domain = commands.CommandDomain(world)
    agent = commands.CommandAgent(seed_parser(world)[0], commands.CommandPolicy(), static=True)
    right, = load_commands(DEV, world)[:1]
    assert first_turn(domain, agent, right)
    wrong = type(right)(right.text, Goal("bring", (("item", "pen"), ("recipient", "robert"))), None, "")
    assert not first_turn(domain, agent, wrong)


def test_load_commands_refuses_goals_and_speakers_the_building_lacks(world, tmp_path):
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"text": "go to the pool", "action": "navigate", "args": {"location": "pool"}, "speaker": null}\n')
    with pytest.raises(ValueError, match="no goal"):
        load_commands(bad, world)
    bad.write_text('{"text": "go to the lab", "action": "navigate", "args": {"location": "lab"}, "speaker": "zorro"}\n')
    with pytest.raises(ValueError, match="nobody"):
        load_commands(bad, world)
