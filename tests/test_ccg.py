"""Chapter 3's semantic parser: categories, β-reduction, CKY with a beam, perceptron learning,
candidate entries for unknown words, and grounding in the knowledge base."""
import pytest

from services.skills.commands.knowledge_base import KnowledgeBase
from services.skills.commands.ccg.categories import category, combine
from services.skills.commands.ccg.lexicon import tokenize
from services.skills.commands.ccg.logic import Const, Lam, Var, apply, pred, read_term
from services.skills.commands.ccg.parser import SemanticParser
from services.skills.commands.command_parser import seed_parser
from services.worlds.office import Goal, OfficeWorld

ALICE_OFFICE = "navigate(the(λx.office(x) ∧ possess(alice,x) ∧ person(alice)))"


@pytest.fixture(scope="module")
def world():
    return OfficeWorld.load()


@pytest.fixture(scope="module")
def kb(world):
    return KnowledgeBase(world)


@pytest.fixture()
def parser(world):
    return seed_parser(world)[0]


def test_categories_parse_print_and_combine():
    bring = category("(S/NP)/NP")
    assert str(bring) == "(S/NP)/NP" and category("S/NP/NP") == bring
    assert str(category("(NP/N)\\NP")) == "(NP/N)\\NP"
    assert combine(bring, category("NP")) == (category("S/NP"), "left")
    assert combine(category("NP"), category("(NP/N)\\NP")) == (category("NP/N"), "right")
    assert combine(category("NP"), category("NP")) is None
    with pytest.raises(ValueError):
        category("(S/NP")


def test_beta_reduction_and_printing():
    bring = Lam("y", Lam("x", pred("bring", "x", "y")))
    assert apply(apply(bring, Const("dave")), Const("calendar")).text == "bring(calendar,dave)"
    with pytest.raises(TypeError):
        apply(Const("dave"), Const("calendar"))
    identity = Lam("x", Var("x"))
    assert apply(identity, Const("kitchen")) == Const("kitchen")


def test_tokenize_splits_possessives_and_drops_punctuation():
    assert tokenize("Go to Alice's office, please!") == ("go", "to", "alice", "'s", "office", "please")


def test_seed_parses_commands_answers_and_confirmations(parser):
    assert parser.parse("go to alice's office")[0].logical_form == ALICE_OFFICE
    assert parser.parse("bring dave a calendar")[0].logical_form == "bring(calendar,dave)"
    assert parser.parse("bring the coffee to peggy")[0].logical_form == "bring(coffee,peggy)"
    assert parser.parse("go to the office of walter")[0].logical_form == \
        "navigate(the(λx.office(x) ∧ possess(walter,x) ∧ person(walter)))"
    assert parser.parse("dave daniel")[0].logical_form == "dave"
    assert parser.parse("yes")[0].logical_form == "yes"


def test_beam_is_top_n_with_normalised_scores_and_distinct_meanings(parser):
    beam = parser.parse("please bring frannie a day planner", beam_size=10)
    assert 1 < len(beam) <= 10
    assert sum(p.score for p in beam) == pytest.approx(1.0)
    assert [p.score for p in beam] == sorted((p.score for p in beam), reverse=True)
    assert len({p.logical_form for p in beam}) == len(beam)
    assert len(parser.parse("please bring frannie a day planner", beam_size=3)) == 3
    assert parser.parse("") == []


def test_unknown_words_are_learned_from_pairs_and_generalise(world, kb, parser):
    """A nickname and a verb outside the seed lexicon get candidate entries; one perceptron pass
    over pairs using them makes new sentences with those words parse right."""
    def top_goal(text):
        grounded = kb.ground(parser.parse(text)[0].meaning)
        return grounded.goal if grounded is not None else None
    frannie = Goal("navigate", (("location", "francis_office"),))
    hand = Goal("bring", (("item", "stapler"), ("recipient", "carol")))
    parser.fit([("bring frannie a coffee", "bring(coffee,francis)"),
                ("bring frannie a juice", "bring(juice,francis)"),
                ("deliver the pen to walter", "bring(pen,walter)"),
                ("deliver a mail to dave", "bring(mail,dave)")])
    assert top_goal("go to frannie's office") == frannie
    assert top_goal("deliver the stapler to carol") == hand


def test_update_reports_right_updated_and_unreachable(parser):
    assert parser.update("bring dave a calendar", "bring(calendar,dave)") is True
    assert parser.update("bring dave a calendar", "bring(calendar,walter)") is None  # no parse means that
    assert parser.update("go to alice's office", "the(λx.office(x) ∧ possess(alice,x) ∧ person(alice))") is False
    assert parser.parse("go to alice's office")[0].logical_form != ALICE_OFFICE


def test_saved_weights_load_to_the_same_beam(world, parser, tmp_path):
    parser.fit([("fetch frannie the stapler", "bring(stapler,francis)")])
    parser.save(tmp_path / "parser.npz")
    loaded = SemanticParser.load(world, tmp_path / "parser.npz")
    text = "fetch frannie a coffee"
    assert [(p.logical_form, round(p.score, 9)) for p in loaded.parse(text)] == \
        [(p.logical_form, round(p.score, 9)) for p in parser.parse(text)]


def test_grounding_type_checks_and_resolves_descriptions(world, kb, parser):
    office = parser.parse("robert's office")[0].meaning
    assert kb.ground(office).entity == "robert_office"
    assert kb.ground(parser.parse("bring dave a calendar")[0].meaning).goal == \
        Goal("bring", (("item", "calendar"), ("recipient", "dave")))
    assert kb.ground(pred("bring", "dave", "calendar")) is None  # a person is not an item
    assert kb.ground(pred("navigate", "calendar")) is None
    assert kb.ground(parser.parse("go to the office")[0].meaning) is None  # ten offices fit
    assert kb.ground(Const("yes")).kind == "yes"


def test_logical_forms_read_back_to_the_same_meanings(parser):
    """What nlu sends grounding over the bus is the printed logical form."""
    for text in ("go to alice's office", "bring dave a calendar", "please bring frannie a day planner",
                 "go to the office of walter", "dave daniel", "yes", "5"):
        for parse in parser.parse(text, 50):
            assert read_term(parse.logical_form) == parse.meaning
    with pytest.raises(ValueError):
        read_term("bring(calendar")


def test_tokenize_splits_contractions_and_keeps_the_arrow():
    assert tokenize("I'm thirsty, it's late") == ("i", "'m", "thirsty", "it", "'s", "late")
    assert tokenize("stapler -> walter") == ("stapler", "->", "walter")


@pytest.fixture(scope="module")
def seed(world):
    return seed_parser(world)[0]


def bring(item, recipient):
    return Goal("bring", (("item", item), ("recipient", recipient)))


def navigate(location):
    return Goal("navigate", (("location", location),))


@pytest.mark.parametrize("text, speaker, goal", [
    # verbless: the item, then to / for / -> the recipient
    ("coffee for bob", None, bring("coffee", "robert")),
    ("juice to the director", None, bring("juice", "mallory")),
    ("stapler -> walter", None, bring("stapler", "walter")),
    # "take me to": the speaker is the one taken
    ("take me to the lab", "alice", navigate("lab")),
    ("please take me to mr ward's office", "evelyn", navigate("walter_office")),
    # contractions and side clauses
    ("i'm thirsty, could you get me some water", "alice", bring("water", "alice")),
    ("i'd like a cup of coffee", "mallory", bring("coffee", "mallory")),
    ("i need you to go to dr parker's office", None, navigate("peggy_office")),
    # questions and requests for oneself
    ("can you get peggy some juice?", None, bring("juice", "peggy")),
    ("could i get a coffee", "peggy", bring("coffee", "peggy")),
    # more verbs: give, hand, drop off, see, head, could use
    ("please give dave the pen", None, bring("pen", "dave")),
    ("hand frannie the stapler", None, bring("stapler", "francis")),
    ("drop off the mail with eve", None, bring("mail", "evelyn")),
    ("go see the secretary", None, navigate("alice_office")),
    ("head to walter ward's office", None, navigate("walter_office")),
    ("walter could use a coffee", None, bring("coffee", "walter")),
    # "for me" after a command is a favour, not the recipient
    ("take the notebook to frannie for me", "dave", bring("notebook", "francis")),
])
def test_the_seed_parser_reads_how_people_phrase_commands(seed, kb, text, speaker, goal):
    grounded = kb.ground(seed.parse(text)[0].meaning, speaker)
    assert grounded is not None and grounded.kind == "command" and grounded.goal == goal


def test_a_seed_phrase_outscores_its_words_and_verbless_yields_to_a_verb(seed):
    take_me = seed.complete_parses("take me to the lab")
    assert take_me[0].logical_form == "navigate(lab)"
    assert [" ".join(leaf.words) for leaf in take_me[0].leaves][0] == "take me"
    assert any(item.logical_form == "bring(speaker,lab)" for item in take_me)  # the word-by-word reading, lower
    request = [item.logical_form for item in seed.complete_parses("i need you to go to the lab")]
    assert request[0] == "navigate(lab)" and "bring(speaker,lab)" in request  # "i | to the lab", lower
