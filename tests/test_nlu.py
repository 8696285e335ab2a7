"""services/nlu: predicate extraction, answer parsing and `understand`."""
from __future__ import annotations

import dataclasses

import pytest
from sklearn.feature_extraction.text import ENGLISH_STOP_WORDS

from schemas.messages import DialogState, HierarchyQuery, HierarchyState, Query, UserTurn
from services.skills.objects.answers import cannot_tell, parse_example, parse_yes_no
from services.worlds.predicates import extract_predicates, predicate_words, stem
from services.skills.hierarchy.stages import understand_attributes
from services.skills.objects.stages import understand
from services.skills.objects.static import question_text
from services.skills.objects.labels import labels_from_answer, labels_from_hierarchy


def test_predicates_drop_stop_words_stem_dedupe_and_ignore_case_and_punctuation():
    assert extract_predicates("The big RED mugs, red!") == ["big", "red", "mug"]


def test_predicates_keep_first_occurrence_order_of_stems():
    # "mugs" and "Mug" share the stem; "cups" comes after it
    assert extract_predicates("Mugs... cups; MUG?") == ["mug", "cup"]


def test_predicates_use_sklearn_stop_words_and_snowball_stems():
    text = "it is a very shiny one and it is running"
    assert {"it", "is", "a", "very", "one", "and"} <= ENGLISH_STOP_WORDS
    assert extract_predicates(text) == ["shini", "run"]  # snowball: shiny -> shini, running -> run
    assert stem("Running") == "run"


def test_predicates_ignore_digits_and_single_letters():
    assert extract_predicates("3 x tall-ish 42") == ["tall", "ish"]
    assert extract_predicates("the of and, it!") == []


@pytest.mark.parametrize("text, expected", [
    ("Yes!", True), ("yeah, sure", True), ("Correct.", True),
    ("no", False), ("Nope, it isn't", False), ("definitely NOT", None),  # yes-word and no-word: ambiguous
    ("yes and no", None), ("maybe", None), ("", None), ("the red one", None),
])
def test_parse_yes_no(text, expected):
    assert parse_yes_no(text) is expected


@pytest.mark.parametrize("text, offered, expected", [
    ("object 7", [5, 7, 9], 7),
    ("12, I mean 7", [5, 7], 7),  # 12 was not offered
    ("it is 8", [5, 7], None),
    ("17", [7], None),  # whole numbers only
    ("none of these", [5, 7], "none"),
    ("Nothing fits", [5, 7], "none"),
    ("no object like that", [5, 7], "none"),
    ("5 or 7", [5, 7], None),  # ambiguous
    ("I am not sure", [5, 7], None),
    ("no", [5, 7], "none"),  # "which of these is X?" - "no"
    ("I do not know", [5, 7], None),  # "not", but not a no
])
def test_parse_example(text, offered, expected):
    assert parse_example(text, offered) == expected


@pytest.mark.parametrize("text, expected", [
    ("can't tell", True), ("I cant tell", True), ("I can't tell", True), ("don't know", True), ("not sure", True),
    ("no idea", True), ("yes", False), ("no", False), ("the red one", False),
])
def test_cannot_tell(text, expected):
    assert cannot_tell(text) is expected


def test_a_word_with_letters_beyond_a_z_stays_one_predicate():
    """Before, "rötlich" gave the predicates "r" (dropped) and "tlich", and the system asked about 'tlich'."""
    assert predicate_words("die rötlich Tasse, café") == {"die": "die", "rotlich": "rotlich", "tass": "tasse",
                                                           "cafe": "cafe"}
    assert extract_predicates("the piñata") == extract_predicates("the pinata") == ["pinata"]  # as the emoji world
    assert extract_predicates("红色 杯子") == ["红色", "杯子"]  # other scripts are words too
    assert extract_predicates("mug_2") == ["mug"]


def test_predicate_words_keep_the_word_typed_first_for_each_stem():
    assert predicate_words("Striped mugs, the stripes") == {"stripe": "striped", "mug": "mugs"}
    assert list(predicate_words("Striped mugs")) == extract_predicates("Striped mugs")


def test_parse_example_repeated_id_is_not_ambiguous():
    assert parse_example("7... yes, number 7", [5, 7]) == 7


# -- understand -----------------------------------------------------------------

def state(**changes) -> DialogState:
    base = DialogState(session="s", agent="baseline", round=0, training=True, test_objects=[1, 2, 3],
                       train_objects=[10, 11, 12], turn=2)
    for name, value in changes.items():
        setattr(base, name, value)
    return base


def test_description_without_pending_query():
    result = understand(UserTurn(state(), "A tall blue bottle"))
    assert result.intent == "describe"
    assert result.predicates == ["tall", "blue", "bottl"]
    assert result.state.description == result.predicates
    assert result.answer is None and result.state.asked == []


def test_questions_use_the_persons_word_and_keep_the_stem_as_the_predicate():
    described = understand(UserTurn(state(), "the striped one"))
    assert described.predicates == ["stripe"] and described.state.words == {"stripe": "striped"}
    asked = Query("label", "stripe", True, object_id=10)
    assert "'striped'" in question_text(asked, described.state.words)
    assert "'stripe'" in question_text(asked, {})  # a predicate of an earlier dialog: no word typed here
    answered = understand(UserTurn(dataclasses.replace(described.state, pending=asked), "yes"))
    assert labels_from_answer(answered.state, answered.answer)[0].predicate == "stripe"


def test_cannot_tell_answers_a_label_query_without_a_label():
    pending = Query("label", "soft", True, object_id=10)
    result = understand(UserTurn(state(pending=pending), "I can't tell"))
    assert result.intent == "answer" and result.state.pending is None and result.state.asked == [pending]
    assert result.answer.label is None and labels_from_answer(result.state, result.answer) == []


@pytest.mark.parametrize("kind", ["clarify", "label"])
def test_cannot_tell_answers_a_chapter_6_question_without_confirming_denying_or_labelling(kind):
    pending = HierarchyQuery(kind, attribute=1, image=0)
    h = HierarchyState(dialog_seed="s", split="test", split_seed=0, split_fractions=[0.1, 0.1, 0.1],
                       train_positions=[0], pending=pending)
    result = understand_attributes(UserTurn(state(hierarchy=h), "can't tell"), ["red", "soft"], {}, [40])
    answered = result.state.hierarchy
    assert result.intent == "answer" and answered.pending is None and answered.asked == [pending]
    assert answered.confirmed == answered.denied == answered.labels == []
    assert labels_from_hierarchy(result.state, target=7, attributes=["red", "soft"]) == []


def test_empty_description_is_unclear():
    result = understand(UserTurn(state(), "it is the one"))
    assert result.intent == "unclear" and result.predicates == []
    assert result.state.description == []


def test_label_answer_is_recorded_and_pending_cleared():
    earlier = Query("example", "blue", True, example=11)
    pending = Query("label", "tall", True, object_id=12)
    result = understand(UserTurn(state(description=["tall"], asked=[earlier], pending=pending), "yes"))
    assert result.intent == "answer"
    assert result.answer == Query("label", "tall", True, object_id=12, label=True)
    assert result.state.asked == [earlier, result.answer]
    assert result.state.pending is None
    assert result.state.description == ["tall"]


def test_label_answer_no():
    pending = Query("label", "tall", False, object_id=10)
    assert understand(UserTurn(state(pending=pending), "no, it is not")).answer.label is False


def test_example_answer_with_an_offered_object():
    pending = Query("example", "blue", True)
    result = understand(UserTurn(state(pending=pending), "object 11 is"))
    assert result.intent == "answer"
    assert result.answer == Query("example", "blue", True, example=11)
    assert result.state.asked == [result.answer] and result.state.pending is None


def test_example_answer_none_of_these():
    pending = Query("example", "blue", True)
    result = understand(UserTurn(state(pending=pending), "None of these"))
    assert result.answer == Query("example", "blue", True, none_of_these=True)
    assert result.answer.example is None and result.state.pending is None


@pytest.mark.parametrize("pending, text", [
    (Query("label", "tall", True, object_id=10), "hmm, blue"),
    (Query("example", "blue", True), "object 99"),  # not a training object
])
def test_unparseable_answer_is_unclear_and_keeps_pending(pending, text):
    result = understand(UserTurn(state(pending=pending), text))
    assert result.intent == "unclear" and result.answer is None
    assert result.state.pending == pending and result.state.asked == []


def test_stemming_is_safe_from_several_threads():
    import threading
    words = ["rattling", "checkered", "lightweight", "squishy", "spotted", "tangerine"] * 200
    expected = [stem(w) for w in words]
    results, threads = {}, []
    for t in range(8):
        threads.append(threading.Thread(target=lambda t=t: results.__setitem__(t, [stem(w) for w in words])))
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert all(result == expected for result in results.values())
