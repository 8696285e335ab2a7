"""schemas/: message dataclasses, the validating msgpack codec and the generated JSON Schemas."""
from __future__ import annotations

import copy
import dataclasses
import json
import random

import jsonschema
import msgpack
import numpy as np
import pytest

from schemas.codec import (MAX_LIST_LEN, MAX_MESSAGE_BYTES, MAX_STR_LEN, DecodeError, decode, decode_envelope, encode,
                           mark_replayed)
from schemas.jsonschema import SCHEMA_DIR, message_schema, write_all
from schemas.messages import (
    MESSAGES, Action, ActionResult, AttributeGrounding, GroundReply, GroundRequest, PredicateScore, RankedObject, BusError, CandidateQuery, Candidates, CommandAct, CommandBarrier, CommandCandidates,
    CommandGrounding, CommandHypothesis, CommandParse, CommandPartition, CommandReset, CommandState, CommandStep,
    CommandTurn, Committed, DialogState, Grounding, Handoff, HierarchyCandidates, HierarchyLabel, HierarchyQuery,
    HierarchyReset, HierarchyState, Label, ModelVersion, Outcome, PredicateInfo, Query, SystemAct, TrainBarrier,
    SessionAbandoned, StudyAnswer, SurveyResponse, Understanding, UserTurn,
)


def make_state(**changes) -> DialogState:
    state = DialogState(
        session="s-42", agent="inquisitive-c1", round=2, training=True, test_objects=[3, 7, 11],
        train_objects=[20, 21, 22, 23], turn=4, seed=987654, description=["red", "mug"],
        words={"red": "red", "mug": "mugs"},
        asked=[Query("label", "red", True, object_id=21, label=False),
               Query("example", "shini", False, example=22),
               Query("example", "tall", False, none_of_these=True)],
        pending=Query("label", "mug", True, object_id=23))
    return dataclasses.replace(state, **changes)


def instances() -> list:
    state = make_state()
    confirm = CommandAct("confirm", action="bring", args={"item": "calendar", "recipient": "francis"})
    command_state = make_state(pending=None, asked=[], commands=CommandState(
        dialog_seed="0/train/1/4", policy="learned", explore=True, act=confirm,
        belief=[CommandPartition([40], 0.6), CommandPartition([0, 1, 2], 0.4)], previous_top=[40],
        turns=[CommandTurn(CommandAct("repeat"), "bring frannie a calander")],
        steps=[CommandStep([0.6, 0.4, 1.0], 1)]))
    hierarchical = make_state(pending=None, asked=[], phase="training", hierarchy=HierarchyState(
        dialog_seed="0/training/1/7", split="train", split_seed=0, split_fractions=[0.03, 0.03, 0.03],
        described=[1], test_images=[9, 4, 2], train_positions=[0, 5], confirmed=[1], denied=[0],
        asked=[HierarchyQuery("clarify", 1), HierarchyQuery("clarify", 0)], pending=HierarchyQuery("example", 1),
        labels=[HierarchyLabel(12, 1, True)]))
    answer = Query("label", "mug", True, object_id=23, label=True)
    return [
        UserTurn(state=state, text="yes, it is"),
        Understanding(state=make_state(pending=None), intent="answer", answer=answer),
        Understanding(state=make_state(asked=[], pending=None), intent="describe", predicates=["red", "mug"]),
        Grounding(state=state, intent="describe", scores=[0.5, -1.25, 0.0], guess=3,
                  predicates=[PredicateInfo("red", 3, 5, 0.625, True, [0.125, 0.9, 1.0, 0.0]),
                              PredicateInfo("mug", 0, 0, 0.0, False, [0.0, 0.0, 0.0, 0.0])],
                  model_versions={"inquisitive-c1.classifiers": 7}),
        Candidates(state=state, guess=3, scores=[0.5, -1.25, 0.0],
                   queries=[CandidateQuery("label", "red", True, object_id=20, probability=0.75,
                                           features=[0.75, 1.0, 0.625, 0.125, 1.386, 1.792, 1.0]),
                            CandidateQuery("example", "shini", False)]),
        SystemAct(state=state, act="label_query", text="Would you use the word 'mug' to describe object 23?",
                  query=Query("label", "mug", True, object_id=23), model_versions={"x.classifiers": 1}),
        SystemAct(state=make_state(pending=None), act="guess", text="I think you mean object 3.", guess=3),
        Outcome(state=make_state(pending=None), target=7, guess=3, success=False),
        Label(label_id="s-42/4/mug/23", agent="inquisitive-c1", predicate="mug", object_id=23, value=True,
              session="s-42", turn=4),
        ModelVersion(name="inquisitive-c1.classifiers", version=7, content_hash="ab" * 32,
                     path="/runs/t/models/inquisitive-c1.classifiers/7/model.npz",
                     metrics={"mean_kappa": 0.4, "labels": 12.0}),
        ModelVersion(name="baseline.classifiers", version=2, content_hash="cd" * 32, path="/x/model.npz",
                     barrier="run1-baseline-b0003"),
        TrainBarrier(agent="baseline", batch="run1-baseline-b0003", sessions=["s-41", "s-42"]),
        Committed(session="s-42", labels=5),
        Handoff(service="grounding", old_instance="host-1", new_instance="host-2", at_ns=1_797_000_000_000_000_000),
        BusError(service="nlu", instance="host-1", source_key="opal/t/dialog/s-42/user",
                 error="rejected: type: unknown", count=3),
        AttributeGrounding(state=hierarchical, log_belief=[-0.1, -2.5, -3.0], guess=9,
                           model_versions={"h.hierarchy": 3}),
        HierarchyCandidates(state=hierarchical, guess=9, summary=[1.0, 0.6, 0.3, 0.3, 0.27], gains=[0.2, 0.0],
                            f1=[0.5, 0.0], description_f1=0.5, static_clarification=0,
                            static_active=HierarchyQuery("label", 1, 0), static_active_margin=0.05,
                            clarifications=[0, 1], clarification_rows=[[0.5, 1.0], [0.25, 1.0]],
                            actions=[HierarchyQuery("example", 1), HierarchyQuery("label", 1, 0)],
                            action_rows=[[0.0, 1.0], [1.0, 1.0]], action_margins=[None, 0.05]),
        HierarchyReset(agent="h", request="h/reset/initialisation", phase="initialisation", levels=["q", "q", "a3c"],
                       seed=0, split_seed=0, split_fractions=[0.03, 0.03, 0.03], sensitive=[4]),
        UserTurn(state=command_state, text="bring frannie a calander"),
        Understanding(state=command_state, intent="command", model_versions={"c.parser": 2},
                      parses=[CommandParse("bring(calendar,francis)", 0.75, "S"), CommandParse("francis", 0.25, "NP")]),
        CommandGrounding(state=command_state, hypotheses=[CommandHypothesis("command", [40], 0.75),
                                                          CommandHypothesis("entity", [13, 40, 50], 0.25)]),
        CommandCandidates(state=command_state, features=[0.5, 0.25, 1.0], static=1,
                          acts=[CommandAct("repeat"), confirm, CommandAct("request", role="item"),
                                CommandAct("execute", action="bring", args={"item": "calendar", "recipient": "francis"})]),
        SystemAct(state=command_state, act="confirm", text="bring the calendar to Francis?", command=confirm),
        Outcome(state=command_state, target=-1, guess=-1, success=False, gave_up=True),
        CommandReset(agent="c", request="c/reset", goals=[0, 3, 5]),
        CommandBarrier(agent="c", batch="c/b1", sessions=["s-1", "s-2"], parser=True, policy="learn"),
        SurveyResponse(session="web-1a2b", agent="web", answers={"understood": 3, "again": 4}, comment="nice",
                       completion_code="9F3A77C1", success=True),
        StudyAnswer(session="web-1a2b", agent="web", turn=2, act="label_query", question="Does 'striped' apply?",
                    property="striped", images=[12, 40], answer="can't tell"),
        SessionAbandoned(session="web-1a2b", agent="web", turns=3, idle_s=1800.5, finished=False),
        Action(session="chat-commands-1", action="navigate", args={"location": "kitchen"}, speaker="bob"),
        ActionResult(session="chat-commands-1", success=False, reason="the kitchen door is locked", executor="h-1"),
        GroundRequest(description="the heavy red mug", agent="inquisitive-chat", objects=[3, 17]),
        GroundReply(agent="inquisitive-chat", description="the heavy red mug",
                    predicates=[PredicateScore("red", "red", "classifier", 0.8),
                                PredicateScore("heavi", "heavy", "embedding, zero-shot", 0.4)],
                    ranking=[RankedObject(17, "red_mug.jpg", 1.2, [0.9, 0.35]), RankedObject(3, "box.png", -1.2,
                                                                                       [-0.5, -0.1])],
                    model_versions={"inquisitive-chat.classifiers": 3}),
    ]


def test_instances_cover_every_message_class():
    assert {type(m) for m in instances()} == set(MESSAGES)


@pytest.mark.parametrize("message", instances(), ids=lambda m: type(m).KIND)
def test_round_trip(message):
    envelope = decode_envelope(encode(message, sent_ns=1_700_000_000_123_456_789))
    assert envelope.message == message  # dataclass equality also checks the nested classes
    assert envelope.sent_ns == 1_700_000_000_123_456_789
    assert decode(encode(message)) == message


def test_round_trip_keeps_nested_types_and_optionals():
    turn = decode(encode(instances()[0]))
    assert isinstance(turn.state, DialogState) and isinstance(turn.state.pending, Query)
    assert [type(q) for q in turn.state.asked] == [Query] * 3
    assert turn.state.asked[1].label is None and turn.state.asked[1].example == 22
    assert decode(encode(UserTurn(make_state(pending=None), "hi"))).state.pending is None


@pytest.mark.parametrize("message", instances(), ids=lambda m: type(m).KIND)
def test_the_wire_format_is_msgpack_of_the_dataclass_fields(message):
    envelope = {"type": message.KIND, "v": message.VERSION, "ts": 5, "body": dataclasses.asdict(message), "src": "a/b"}
    assert encode(message, sent_ns=5, source="a/b") == msgpack.packb(envelope, use_bin_type=True)


def test_encodes_numpy_scalars_that_are_python_floats_and_strings_as_msgpack_did():
    info = PredicateInfo(np.str_("red"), 3, 5, np.float64(0.625), True, [np.float64(0.5)])
    grounding = dataclasses.replace(instances()[3], predicates=[info])
    assert decode(encode(grounding)) == grounding
    with pytest.raises(TypeError):
        encode(dataclasses.replace(grounding, guess=np.int64(3)))  # msgpack refused it too


# -- rejections ---------------------------------------------------------------

def packed(body, kind="UserTurn", v=1, ts=1) -> bytes:
    return msgpack.packb({"type": kind, "v": v, "ts": ts, "body": body}, use_bin_type=True)


def body_of(message) -> dict:
    return copy.deepcopy(dataclasses.asdict(message))


def rejected(data) -> DecodeError:
    with pytest.raises(DecodeError) as info:
        decode(data)
    return info.value


def turn_body() -> dict:
    return body_of(instances()[0])


def test_rejects_bytes_that_are_not_msgpack():
    assert rejected(b"\xc1\xc1\xc1").field == "$"  # 0xc1 is never used by msgpack
    assert rejected(packed(turn_body())[:-5]).field == "$"  # truncated
    assert rejected("not bytes").field == "$"


def test_rejects_envelope_that_is_not_a_map():
    assert rejected(msgpack.packb(["UserTurn", 1, 1, {}])).field == "$"
    assert rejected(msgpack.packb({"type": "UserTurn", "v": 1, "body": turn_body()})).field == "$"  # no ts


def test_rejects_a_model_announcement_whose_name_or_version_could_leave_the_model_store():
    announced = ModelVersion(name="baseline.classifiers", version=3, content_hash="0" * 64, path="/x/model.npz")
    assert decode(encode(announced)) == announced
    for name in ("../../../../tmp/x/x.classifiers", "a/b.classifiers", "..classifiers", "", ".hidden"):
        assert "is not a name" in str(rejected(packed(body_of(dataclasses.replace(announced, name=name)),
                                                      kind="ModelVersion")))
    for version in (0, -1, 2**63 - 1):
        assert "outside" in str(rejected(packed(body_of(dataclasses.replace(announced, version=version)),
                                                kind="ModelVersion")))


def test_rejects_unknown_type_and_unsupported_version():
    assert rejected(packed(turn_body(), kind="DialogState")).field == "type"
    assert rejected(packed(turn_body(), kind=7)).field == "type"
    assert rejected(packed(turn_body(), v=2)).field == "v"
    assert rejected(packed(turn_body(), v=True)).field == "v"
    assert rejected(packed(turn_body(), ts="now")).field == "ts"


@pytest.mark.parametrize("where, value, field", [
    (("state", "test_objects", 1), "7", "UserTurn.state.test_objects[1]"),
    (("state", "asked", 0, "label"), "no", "UserTurn.state.asked[0].label"),
    (("state", "pending", "object_id"), 2.5, "UserTurn.state.pending.object_id"),
    (("state", "round"), True, "UserTurn.state.round"),  # bool is not an int
    (("state", "training"), 1, "UserTurn.state.training"),  # nor an int a bool
    (("state", "asked"), {"0": None}, "UserTurn.state.asked"),
    (("text",), None, "UserTurn.text"),  # not Optional
    (("text",), b"bytes", "UserTurn.text"),
])
def test_rejects_wrong_type_naming_the_field(where, value, field):
    body = turn_body()
    target = body
    for step in where[:-1]:
        target = target[step]
    target[where[-1]] = value
    assert rejected(packed(body)).field == field


def test_rejects_nan_and_bool_in_deep_number_fields():
    body = body_of(instances()[3])
    body["predicates"][1]["train_confidence"][2] = float("nan")
    assert rejected(packed(body, kind="Grounding")).field == "Grounding.predicates[1].train_confidence[2]"
    body = body_of(instances()[3])
    body["model_versions"]["inquisitive-c1.classifiers"] = False
    assert rejected(packed(body, kind="Grounding")).field == "Grounding.model_versions.inquisitive-c1.classifiers"


def test_infinities_pass_and_nan_is_refused_after_them():
    body = body_of(instances()[3])
    body["scores"][0], body["votes"] = float("inf"), [float("-inf")]
    assert decode(packed(body, kind="Grounding")).scores[0] == float("inf")
    body["predicates"][0]["train_confidence"][3] = float("nan")
    assert rejected(packed(body, kind="Grounding")).field == "Grounding.predicates[0].train_confidence[3]"
    body = body_of(instances()[3])
    body["scores"][1] = float("nan")
    single = msgpack.packb({"type": "Grounding", "v": 1, "ts": 1, "body": body}, use_single_float=True)
    assert rejected(single).field == "Grounding.scores[1]"  # a 32-bit NaN too


def test_ints_are_64_bit():
    handoff = instances()[13]
    for at_ns in (-2**63, 2**63 - 1):
        assert decode(encode(dataclasses.replace(handoff, at_ns=at_ns))).at_ns == at_ns
    assert rejected(packed({**body_of(handoff), "at_ns": 2**63}, kind="Handoff")).field == "Handoff.at_ns"


def test_list_and_map_length_limits_name_the_field():
    body = turn_body()
    body["state"]["test_objects"] = [1] * MAX_LIST_LEN
    assert len(decode(packed(body)).state.test_objects) == MAX_LIST_LEN
    body["state"]["test_objects"].append(1)
    assert rejected(packed(body)).field == "UserTurn.state.test_objects"
    body = turn_body()
    body["state"]["words"] = {str(i): "w" for i in range(MAX_LIST_LEN + 1)}
    assert rejected(packed(body)).field == "UserTurn.state.words"
    body = turn_body()
    body["state"]["words"] = {"a" * (MAX_STR_LEN + 1): "w"}
    assert rejected(packed(body)).field == "UserTurn.state.words.<key>"


def test_rejects_nesting_deeper_than_the_decoder_goes():
    assert rejected(b"\x91" * 100_000 + b"\x00").field == "$"
    body = turn_body()
    body["mood"] = None
    deep = packed(body).replace(msgpack.packb("mood") + b"\xc0", msgpack.packb("mood") + b"\x91" * 100_000 + b"\x00")
    assert rejected(deep).field == "$"


@pytest.mark.parametrize("message", instances(), ids=lambda m: type(m).KIND)
def test_mangled_bytes_decode_or_raise_a_decode_error_and_nothing_else(message):
    rng = random.Random(message.KIND)
    data = encode(message, sent_ns=5, source="a/b")
    for _ in range(200):
        mangled = bytearray(data)
        at = rng.randrange(len(mangled))
        if rng.random() < 0.6:
            mangled[at] = rng.randrange(256)
        elif rng.random() < 0.5:
            del mangled[at:at + rng.randint(1, 8)]
        else:
            mangled[at:at] = rng.randbytes(rng.randint(1, 8))
        try:
            decode(bytes(mangled))
        except DecodeError:
            pass


def test_a_repeated_key_is_refused_with_a_decode_error():
    def entry(key, value) -> bytes:
        return msgpack.packb(key) + msgpack.packb(value)
    envelope = entry("v", 1) + entry("ts", 1) + msgpack.packb("body")
    bad_turn = msgpack.packb({"state": 5, "text": "x"})
    assert rejected(b"\x85" + entry("type", "UserTurn") + envelope + bad_turn + entry("type", "Label")).field == "type"
    state_twice = b"\x82" + entry("state", {"session": 3}) + entry("state", [1])
    assert rejected(b"\x84" + entry("type", "UserTurn") + envelope + state_twice).field == "UserTurn.state.session"
    versions_twice = b"\x82" + entry("model_versions", {"a": True}) + entry("model_versions", [1])
    assert rejected(b"\x84" + entry("type", "Grounding") + envelope + versions_twice).field.startswith(
        "Grounding.model_versions")


def test_rejects_missing_required_field_but_defaults_optional_ones():
    body = turn_body()
    del body["text"]
    assert rejected(packed(body)).field == "UserTurn.text"
    body = turn_body()
    del body["state"]["session"]
    assert rejected(packed(body)).field == "UserTurn.state.session"
    body = turn_body()
    del body["state"]["pending"], body["state"]["asked"]
    state = decode(packed(body)).state
    assert state.pending is None and state.asked == []


def test_rejects_unknown_fields():
    body = turn_body()
    body["mood"] = "happy"
    assert rejected(packed(body)).field == "UserTurn.mood"
    body = turn_body()
    body["state"]["asked"][2]["confidence"] = 1.0
    assert rejected(packed(body)).field == "UserTurn.state.asked[2].confidence"


def test_rejects_message_over_size_limit():
    error = rejected(b"\x00" * (MAX_MESSAGE_BYTES + 1))
    assert error.field == "$" and "limit" in error.problem


def test_string_length_limit():
    body = turn_body()
    body["text"] = "a" * MAX_STR_LEN
    assert decode(packed(body)).text == body["text"]  # the limit itself is allowed
    body["text"] = "a" * (MAX_STR_LEN + 1)
    rejected(packed(body))


def test_string_over_limit_names_the_field():
    body = turn_body()
    body["text"] = "a" * (MAX_STR_LEN + 1)
    assert rejected(packed(body)).field == "UserTurn.text"


def test_schema_valid_multibyte_string_is_accepted():
    message = UserTurn(make_state(), "é" * MAX_STR_LEN)
    jsonschema.validate(msgpack.unpackb(encode(message)), message_schema(UserTurn))  # valid per the contract
    assert decode(encode(message)) == message


def test_encode_refuses_non_messages():
    for thing in (make_state(), Query("label", "red", True), {"type": "UserTurn"}, "text"):
        with pytest.raises(TypeError):
            encode(thing)


# -- JSON Schema --------------------------------------------------------------

def test_checked_in_schemas_match_the_code(tmp_path):
    written = write_all(tmp_path)
    assert sorted(p.name for p in written) == sorted(p.name for p in SCHEMA_DIR.glob("*.schema.json"))
    for path in written:
        assert path.read_bytes() == (SCHEMA_DIR / path.name).read_bytes(), f"{path.name} drifted: regenerate"


def test_every_message_class_has_a_checked_in_schema():
    for cls in MESSAGES:
        schema = json.loads((SCHEMA_DIR / f"{cls.KIND}.schema.json").read_text())
        assert schema["title"] == cls.KIND
        assert schema["properties"]["v"] == {"const": cls.VERSION}


def checked_in_validator(kind: str) -> jsonschema.Draft202012Validator:
    schema = json.loads((SCHEMA_DIR / f"{kind}.schema.json").read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


@pytest.mark.parametrize("message", instances(), ids=lambda m: type(m).KIND)
def test_encoded_messages_validate_against_their_schema(message):
    checked_in_validator(message.KIND).validate(msgpack.unpackb(encode(message)))


@pytest.mark.parametrize("message", instances(), ids=lambda m: type(m).KIND)
def test_tampered_messages_fail_schema_and_decode(message):
    validator = checked_in_validator(message.KIND)
    wire = msgpack.unpackb(encode(message))
    first_field = dataclasses.fields(message)[0].name  # state, label_id, name or service: never an int
    for tamper in ({"body": {**wire["body"], first_field: 12345}},
                   {"body": {**wire["body"], "bogus": 1}},
                   {"type": "Other"},
                   {"v": 99}):
        bad = {**wire, **tamper}
        assert not validator.is_valid(bad), tamper
        with pytest.raises(DecodeError):
            decode(msgpack.packb(bad))


def test_deep_tamper_fails_schema():
    wire = msgpack.unpackb(encode(instances()[3]))
    wire["body"]["predicates"][0]["kappa"] = "high"
    assert not checked_in_validator("Grounding").is_valid(wire)
    wire = msgpack.unpackb(encode(instances()[0]))
    wire["body"]["state"]["asked"][0]["object_id"] = "21"
    assert not checked_in_validator("UserTurn").is_valid(wire)


def test_a_replay_mark_keeps_the_message_and_old_envelopes_decode_unmarked():
    label = Label("s/1", "a", "red", 1, True, "s", 1)
    plain = encode(label, sent_ns=5, source="trainer/t1")
    assert decode_envelope(plain).replayed is False  # what every log before the mark holds
    marked = decode_envelope(mark_replayed(plain))
    assert (marked.message, marked.sent_ns, marked.source, marked.replayed) == (label, 5, "trainer/t1", True)
    checked_in_validator("Label").validate(msgpack.unpackb(mark_replayed(plain)))
    with pytest.raises(DecodeError, match="replay"):
        decode(msgpack.packb({**msgpack.unpackb(plain), "replay": "yes"}))


def test_a_state_says_its_kind_and_a_kind_without_its_sub_state_is_refused():
    states = {m.state.kind for m in instances() if hasattr(m, "state")}
    assert states == {"objects", "commands", "hierarchy"}
    body = turn_body()
    body["state"]["kind"] = "commands"  # an objects dialog's state calling itself a command dialog
    assert "wrong sub-state" in rejected(packed(body)).problem
    body["state"]["kind"] = "chess"
    assert "unknown dialog kind" in rejected(packed(body)).problem
    del body["state"]["kind"]  # a log from before `kind`: an objects state
    assert decode(packed(body)).state.kind == "objects"


def test_a_state_logged_before_kind_existed_takes_its_sub_states_kind():
    command_state = next(m.state for m in instances() if hasattr(m, "state") and m.state.commands is not None)
    body = body_of(UserTurn(state=command_state, text="bring me coffee"))
    del body["state"]["kind"]
    assert decode(packed(body)).state.kind == "commands"


def test_a_replay_mark_leaves_every_other_byte_as_it_was():
    body = body_of(instances()[3])
    other_encoder = msgpack.packb({"type": "Grounding", "v": 1, "ts": 5, "body": body}, use_single_float=True)
    for data in (encode(instances()[3], sent_ns=5), other_encoder):  # 32-bit floats stay 32-bit
        assert mark_replayed(data) == bytes([data[0] + 1]) + data[1:] + msgpack.packb("replay") + msgpack.packb(True)
    for bad in (b"\xc1", msgpack.packb([1, 2])):
        with pytest.raises(DecodeError):
            mark_replayed(bad)
