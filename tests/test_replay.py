"""replay/: `opal replay play|train|export|dialogs` on real opal logs, torn files and foreign files."""
from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import os
import random
import subprocess
import sys
from collections import Counter
from pathlib import Path

import jsonschema
import msgpack
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from replay.dialogs import format_dialogs, transcripts
from replay.play import (MARK_EVERY, Receipts, classified, format_summary, marker_key, merged_records, renamespace,
                         run, schedule)
from replay.reader import Record, iter_records
from replay.study import export, study_sessions
from replay.train import collect, combined_hash
from schemas.codec import decode, decode_envelope, encode, to_plain
from schemas.messages import (BusError, CandidateQuery, Candidates, DialogState, Grounding, Label, ModelVersion,
                              Outcome, PredicateInfo, Query, SessionAbandoned, StudyAnswer, SurveyResponse, SystemAct,
                              Understanding, UserTurn)
from services.cli import main
from services.recorder.mcap_log import INVALID_TOPIC, McapLog
from services.runtime.bus import key_matches
from services.runtime.settings import Settings
from services.skills.objects.features import QUERY_FEATURES
from services.skills.objects.label_store import LabelStore
from services.skills.objects.labels import labels_from_answer
from services.trainer.service import train_bank
from tests.conftest import free_port, wait_until

NS = "rec"
T0 = 1_700_000_000_000_000_000
STEP_NS = 10_000_000  # 10 ms between recorded messages
BAD_PAYLOAD = b"\xc1 not msgpack"


# -- realistic logs ------------------------------------------------------------

def dialog(session, agent, train, test, target, text, predicates, questions, guess=None):
    """The messages of one dialog as the services produce them (UserTurn, Understanding,
    Grounding, Candidates, SystemAct per turn; Labels as the trainer emits them; the Outcome).
    questions: (pending query, user's words, the answered query)."""
    versions = {f"{agent}.classifiers": 3}
    state = DialogState(session=session, agent=agent, round=1, training=True, test_objects=test,
                        train_objects=train, seed=7)
    messages = [UserTurn(state=state, text=text)]
    state = dataclasses.replace(state, description=predicates)
    messages.append(Understanding(state=state, intent="describe", predicates=predicates))

    def stages(intent, upcoming=None):
        """Grounding and Candidates; the candidates offer the query the policy is about to ask."""
        info = [PredicateInfo(p, 1, 1, 0.0, False, [0.0] * len(train)) for p in predicates]
        messages.append(Grounding(state=state, intent=intent, scores=[0.0] * len(test), guess=test[0],
                                  predicates=info, model_versions=versions))
        offered = [CandidateQuery("label", predicates[0], True, train[0], 0.5,
                                  [0.5, 1.0] + [0.7] * (len(QUERY_FEATURES) - 2))]
        if upcoming is not None and (upcoming.kind, upcoming.predicate, upcoming.object_id) != \
                ("label", predicates[0], train[0]):
            offered.append(CandidateQuery(upcoming.kind, upcoming.predicate, True, upcoming.object_id, 0.5,
                                          [0.5, 1.0] + [0.3] * (len(QUERY_FEATURES) - 2)))
        messages.append(Candidates(state=state, guess=test[0], scores=[0.0] * len(test), model_versions=versions,
                                   queries=offered))
    intent = "describe"
    for pending, words, answered in questions:
        stages(intent, pending)
        state = dataclasses.replace(state, pending=pending)
        wording = (f"Would you use the word '{pending.predicate}' to describe object {pending.object_id}?"
                   if pending.kind == "label" else
                   f"Can you show me an object among these that you would describe as '{pending.predicate}'?")
        messages.append(SystemAct(state=state, act=f"{pending.kind}_query", text=wording, query=pending,
                                  model_versions=versions))
        state = dataclasses.replace(state, turn=state.turn + 1)
        messages.append(UserTurn(state=state, text=words))
        state = dataclasses.replace(state, asked=[*state.asked, answered], pending=None)
        messages.append(Understanding(state=state, intent="answer", answer=answered))
        messages += labels_from_answer(state, answered)
        intent = "answer"
    stages(intent)
    guess = test[1] if guess is None else guess
    messages.append(SystemAct(state=state, act="guess", text=f"Is it object {guess}?", guess=guess,
                              model_versions=versions))
    messages.append(Outcome(state=state, target=target, guess=guess, success=guess == target))
    messages += [label for answer in state.asked for label in labels_from_answer(state, answer)]
    return messages


def label_q(predicate, obj, answer=None):
    return Query("label", predicate, True, object_id=obj, label=answer)


def example_q(predicate, example=None, none=False):
    return Query("example", predicate, True, example=example, none_of_these=none)


def scenario(flip: bool = False):
    """Three dialogs of two agents; `flip` changes the user's first answer."""
    s1 = dialog("s1", "baseline-t", list(range(10, 18)), [100, 101, 102, 103], 101, "the red mug", ["red", "mug"], [
        (label_q("red", 10), "no" if flip else "yes", label_q("red", 10, not flip)),
        (example_q("red"), "object 11", example_q("red", example=11)),
        (label_q("mug", 12), "no", label_q("mug", 12, False))])
    s2 = dialog("s2", "baseline-t", list(range(20, 28)), [110, 111, 112, 113], 112, "um a red bowl", ["red", "bowl"], [
        (example_q("red"), "none of these", example_q("red", none=True)),
        (example_q("mug"), "this one, 21", example_q("mug", example=21)),
        (label_q("mug", 22), "yes", label_q("mug", 22, True)),
        (label_q("mug", 23), "nope", label_q("mug", 23, False))], guess=112)
    s3 = dialog("s3", "inquisitive-t", list(range(30, 38)), [120, 121, 122, 123], 120, "the heavy ball",
                ["heavi", "ball"], [
        (label_q("heavi", 30), "yes", label_q("heavi", 30, True)),
        (example_q("ball"), "none of these", example_q("ball", none=True)),
        (label_q("heavi", 31), "no", label_q("heavi", 31, False))])
    return s1 + s2 + s3


def settings(tmp: Path) -> Settings:
    return Settings(ns=NS, n_objects=200, extractor="handcrafted", cache_dir=tmp / "cache", run_dir=tmp / "run")


def write_log(directory: Path, messages, tmp: Path | None = None, skip=(), extra=True, **log_options) -> Path:
    """Record `messages` (plus a BusError, a ModelVersion and an undecodable payload) with the
    recorder's writer; returns the file. `tmp`: write the deployment metadata for that world."""
    metadata = {"ns": NS, "settings": json.dumps(settings(tmp).to_argv())} if tmp is not None else None
    log = McapLog(directory, metadata=metadata, **log_options)
    if extra:
        messages = [ModelVersion("baseline-t.classifiers", 3, "ab" * 32, "/x/model.npz"), *messages,
                    BusError("nlu", "i1", f"opal/{NS}/dialog/s1/user", "rejected", 1)]
    t = T0
    for i, message in enumerate(messages):
        if type(message).KIND in skip:
            continue
        if extra and i == 5:
            log.write(f"opal/{NS}/dialog/s1/user", BAD_PAYLOAD, log_time_ns=t)
            t += STEP_NS
        log.write(message.key(NS), encode(message, sent_ns=t - 1_000), log_time_ns=t)
        log.tick()
        t += STEP_NS
    path = log.current
    log.close()
    return path


def write_foreign(path: Path) -> Path:
    """Another tool's file: a json channel with its own schema, a json channel named like an
    opal kind, garbage on msgpack channels named UserTurn and opal.invalid."""
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="", library="someone else")
        schema = writer.register_schema("acme.Pose", "jsonschema", b'{"type": "object"}')
        pose = writer.register_channel("/robot/pose", "json", schema)
        label = writer.register_channel("Label", "json", 0)
        turns = writer.register_channel("UserTurn", "msgpack", 0)
        invalid = writer.register_channel(INVALID_TOPIC, "msgpack", 0)
        for i in range(3):
            writer.add_message(pose, log_time=T0 + i, publish_time=T0 + i, data=json.dumps({"x": i}).encode())
        writer.add_message(label, log_time=T0 + 5, publish_time=T0 + 5, data=b'{"predicate": "red"}')
        writer.add_message(turns, log_time=T0 + 6, publish_time=T0 + 6, data=b"\x93\x01\x02")
        writer.add_message(invalid, log_time=T0 + 7, publish_time=T0 + 7, data=msgpack.packb([1, 2]))
        writer.finish()
    return path


def cli(capsys, *argv) -> tuple[int, str, str]:
    code = main(list(map(str, argv)))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("replay")
    return {"tmp": tmp, "full": write_log(tmp / "full", scenario(), tmp),
            "foreign": write_foreign(tmp / "foreign.mcap")}


# -- play: the timing, pure --------------------------------------------------

def record(topic, t_ns, data, encoding="msgpack"):
    return Record(topic, encoding, topic, "jsonschema", t_ns, t_ns, data, Path("x.mcap"))


def label(i, value=True) -> Label:
    return Label(f"s/{i}/red/{i}", "a", "red", i, value, "s", i)


def test_schedule_scales_original_gaps_and_rebuilds_keys():
    sent = [label(1), label(2), UserTurn(DialogState("s9", "a", 1, True, [1], [2]), "hi"), label(3)]
    times = [T0, T0 + 1_000_000_000, T0 + 1_500_000_000, T0 + 3_000_000_000]
    records = [record(m.KIND, t, encode(m, sent_ns=t)) for m, t in zip(sent, times)]
    published = Counter()
    plan = list(schedule(records, "new", speed=2.0, published=published))
    assert [d for d, _, _ in plan] == pytest.approx([0.0, 0.5, 0.25, 0.75])
    assert [k for _, k, _ in plan] == ["opal/new/labels"] * 2 + ["opal/new/dialog/s9/user", "opal/new/labels"]
    assert [p for _, _, p in plan] == [r.data for r in records]  # the recorded bytes, untouched
    assert published == {"Label": 3, "UserTurn": 1}
    assert [d for d, _, _ in schedule(records, "n")] == pytest.approx([0.0, 1.0, 0.5, 1.5])
    assert [d for d, _, _ in schedule(records, "n", speed=float("inf"))] == [0.0] * 4


def test_schedule_window_topics_invalid_and_foreign_records():
    invalid = msgpack.packb({"key": "opal/old/dialog/s1/user", "payload": BAD_PAYLOAD}, use_bin_type=True)
    unroutable = msgpack.packb({"key": "elsewhere", "payload": b"x"}, use_bin_type=True)
    records = [record("Label", T0, encode(label(1))),
               record(INVALID_TOPIC, T0 + 1_000_000_000, invalid),
               record("/robot/pose", T0 + 2_000_000_000, b"{}", encoding="json"),
               record("Label", T0 + 2_500_000_000, b"\x93garbage"),
               record(INVALID_TOPIC, T0 + 2_600_000_000, unroutable),
               record("Label", T0 + 3_000_000_000, encode(label(2))),
               record("Label", T0 + 9_000_000_000, encode(label(3)))]
    published, skipped = Counter(), Counter()
    plan = list(schedule(records, "ns2", start_s=0.5, end_s=3.0, published=published, skipped=skipped))
    assert [(d, k, p) for d, k, p in plan] == [(0.0, "opal/ns2/dialog/s1/user", BAD_PAYLOAD),
                                               (pytest.approx(2.0), "opal/ns2/labels", records[5].data)]
    assert published == {INVALID_TOPIC: 1, "Label": 1}
    assert skipped == {"window": 2, "foreign": 1, "undecodable": 1, "unroutable": 1}
    only_labels = list(schedule(records, "n", topics=["Label"], skipped=(skipped := Counter())))
    assert [k for _, k, _ in only_labels] == ["opal/n/labels"] * 3 and skipped["topics"] == 3
    with pytest.raises(ValueError):
        list(schedule(records, "n", speed=0))
    assert renamespace("opal/a/b/c", "z") == "opal/z/b/c" and renamespace("opal/a", "z") is None


def test_run_waits_by_deadlines_without_drift():
    now = [0.0]
    sleeps, sent = [], []

    def sleep(seconds):
        sleeps.append(round(seconds, 6))
        now[0] += seconds

    def publish(key, payload):
        sent.append((round(now[0], 6), key))
        now[0] += 0.1  # publishing takes time: the next wait is shorter, not later

    plan = [(0.0, "a", b""), (0.5, "b", b""), (0.05, "c", b""), (1.0, "d", b"")]
    assert run(plan, publish, sleep=sleep, clock=lambda: now[0]) == 4
    assert sent == [(0.0, "a"), (0.5, "b"), (0.6, "c"), (1.55, "d")]  # c was due at 0.55: sent at once
    assert sleeps == [0.4, 0.85]


def test_run_waits_for_a_subscriber_first_and_counts_what_none_took():
    now = [0.0]

    def sleep(seconds):
        now[0] += seconds
    joined_at = 0.3  # the subscribers a fresh session hears of a moment after it opens
    subscribed = lambda key: key != "nobody" and now[0] >= joined_at  # noqa: E731
    sent, undelivered = [], Counter()
    plan = [(0.0, "a", b""), (0.0, "nobody", b""), (0.0, "a", b"")]
    assert run(plan, lambda k, p: sent.append((round(now[0], 2), k)), sleep=sleep, clock=lambda: now[0],
               subscribed=subscribed, wait_s=5.0, undelivered=undelivered) == 3
    assert sent[0] == (0.3, "a") and [k for _, k in sent] == ["a", "nobody", "a"]
    assert undelivered == {"nobody": 1}
    now[0], undelivered = 0.0, Counter()  # nobody ever subscribes: it gives up after wait_s and says so
    assert run([(0.0, "nobody", b"")] * 2, lambda k, p: None, sleep=sleep, clock=lambda: now[0],
               subscribed=lambda key: False, wait_s=1.0, undelivered=undelivered) == 2
    assert 1.0 <= now[0] < 1.1 and undelivered == {"nobody": 2}


def test_schedule_into_a_live_namespace_marks_every_message_and_skips_bad_bytes():
    invalid = msgpack.packb({"key": "opal/old/dialog/s1/user", "payload": BAD_PAYLOAD}, use_bin_type=True)
    records = [record("Label", T0, encode(label(1))), record(INVALID_TOPIC, T0 + 1, invalid)]
    skipped = Counter()
    (plan,) = list(schedule(records, "live", mark=True, skipped=skipped))
    envelope = decode_envelope(plan[2])
    assert plan[1] == "opal/live/labels" and envelope.replayed and envelope.message == label(1)
    assert skipped == {"unmarkable": 1}
    assert not any(decode_envelope(p).replayed for _, _, p in schedule(records[:1], "other"))


COUNTER = """
import signal, sys, time
from services.runtime.zenoh_bus import ZenohBus
count, stop = [0], []
signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
pause = float(sys.argv[3]) if len(sys.argv) > 3 else 0.002  # seconds per message
identity = sys.argv[4] if len(sys.argv) > 4 else None
with ZenohBus(None, "client", sys.argv[1], connect_timeout=10, identity=identity) as bus:
    bus.subscribe(sys.argv[2], lambda key, payload: (time.sleep(pause), count.__setitem__(0, count[0] + 1)))
    print("ready", flush=True)
    seen = -1
    while not (stop and seen == count[0]):  # after SIGTERM, until nothing more arrives
        seen = count[0]
        time.sleep(0.3)
print(count[0], flush=True)
"""


@contextlib.contextmanager
def running_router(endpoint: str, *options: str, env: dict | None = None):
    """A zenoh router on `endpoint` (a fresh interpreter, started before this process opens any
    zenoh session), stopped on leaving."""
    router = subprocess.Popen([sys.executable, "-m", "services.runtime.router", "--endpoint", endpoint, *options],
                              stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert router.stdout.readline().strip() == "router listening"
        yield
    finally:
        router.terminate()
        router.wait(timeout=10)


def counting_subscriber(endpoint: str, key_expr: str, *options: str, env: dict | None = None) -> subprocess.Popen:
    """COUNTER in a process of its own, once its subscription is declared; it prints its count
    when terminated."""
    counter = subprocess.Popen([sys.executable, "-c", COUNTER, endpoint, key_expr, *options], stdout=subprocess.PIPE,
                               text=True, env=env)
    assert counter.stdout.readline().strip() == "ready"
    return counter


def test_play_waits_for_a_subscriber_process_and_reports_what_none_took(tmp_path):
    """A subscriber in a process of its own, slower than the replay, counts what it got."""
    messages = [label(i) for i in range(400)]
    log = write_log(tmp_path / "many", messages, extra=False)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with running_router(endpoint):
        ns = f"count{free_port()}"
        counter = counting_subscriber(endpoint, f"opal/{ns}/**")
        played = subprocess.run([sys.executable, "-m", "services.cli", "replay", "play", str(log), "--max-speed",
                                 "--ns", ns, "--endpoint", endpoint], capture_output=True, text=True, timeout=60)
        counter.terminate()
        assert int(counter.stdout.readline()) == 400
        assert played.returncode == 0 and f"published 400 messages into ns {ns}" in played.stdout, played.stderr
        assert "not delivered" not in played.stdout
        alone = subprocess.run([sys.executable, "-m", "services.cli", "replay", "play", str(log), "--max-speed",
                                "--ns", "nobody-listens", "--endpoint", endpoint, "--wait-subscribers", "0.5"],
                               capture_output=True, text=True, timeout=60)
        assert alone.returncode == 1, alone.stderr
        assert "not delivered: 400 of them had no subscriber when published (e.g. opal/nobody-listens/labels)" \
            in alone.stdout


def test_play_delivers_everything_to_a_subscriber_slower_than_the_replay(tmp_path):
    """The subscriber takes 5 ms a message, so most of the 600 are still queued when the replay has
    published them all. Two losses, each reproduced in every run before the fix: messages of 3 KB
    and more went by zenoh's shared memory, whose buffers the exiting replay invalidated (~280 lost,
    no error anywhere); and closing the session dropped what its queue still held (the tail). Now
    no shared memory, and the replay closes only once its last delivery marker came back."""
    big = [UserTurn(DialogState(f"s{i}", "a", 1, True, [1], [i]), f"{i:04d}" + "x" * 30_000) for i in range(600)]
    log = write_log(tmp_path / "big", big, extra=False)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with running_router(endpoint):
        ns = f"slow{free_port()}"
        counter = counting_subscriber(endpoint, f"opal/{ns}/**", "0.005")
        played = subprocess.run([sys.executable, "-m", "services.cli", "replay", "play", str(log), "--max-speed",
                                 "--ns", ns, "--endpoint", endpoint], capture_output=True, text=True, timeout=60)
        assert played.returncode == 0 and f"published 600 messages into ns {ns}" in played.stdout, played.stderr
        assert "not confirmed" not in played.stdout
        counter.terminate()  # it counts on until nothing more arrives
        assert int(counter.stdout.readline()) == 600  # the markers are not among them: `**` misses `@replay`


def test_play_confirms_its_markers_through_a_router_with_the_access_control_list(tmp_path):
    """Under a deployment's credentials and ACL the replay identity may publish and receive its own
    markers (and only the replay identity: the recorder's `**` never sees them)."""
    from services.runtime import credentials
    ns = f"acl{free_port()}"
    run_dir = tmp_path / "run"
    env = {**os.environ, credentials.ENV: str(credentials.generate(run_dir))}
    log = write_log(tmp_path / "labels", [label(i) for i in range(450)], extra=False)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with running_router(endpoint, "--ns", ns, "--run-dir", str(run_dir), env=env):
        counter = counting_subscriber(endpoint, f"opal/{ns}/**", "0", "recorder", env=env)
        played = subprocess.run([sys.executable, "-m", "services.cli", "replay", "play", str(log), "--max-speed",
                                 "--ns", ns, "--endpoint", endpoint, "--confirm-timeout", "5"],
                                capture_output=True, text=True, timeout=60, env=env)
        assert played.returncode == 0 and "not confirmed" not in played.stdout, played.stdout + played.stderr
        counter.terminate()
        assert int(counter.stdout.readline()) == 450


def test_markers_confirm_what_left_the_session_and_report_the_rest():
    """A marker follows every MARK_EVERY messages and the last; what came after the last marker
    that came back is what `replay play` reports as not confirmed."""
    plan = [(0.0, f"opal/x/labels/{i}", b"m") for i in range(2 * MARK_EVERY + 50)]
    marks, receipts = [], Receipts()
    echoed = lambda n: n <= MARK_EVERY  # noqa: E731  the link stalls after the first marker

    def mark(n):
        marks.append(n)
        if echoed(n):
            receipts.on_marker(marker_key("x", "n1"), str(n).encode())
    count = run(plan, lambda key, payload: None, mark=mark)
    assert count == len(plan) and marks == [MARK_EVERY, 2 * MARK_EVERY, len(plan)]
    assert receipts.wait(count, idle_s=0.2) == MARK_EVERY  # gives up after 0.2 s without progress
    receipts.on_marker("", b"not a count")
    receipts.on_marker("", str(len(plan)).encode())
    assert receipts.wait(count, idle_s=0.2) == len(plan)
    assert "not confirmed: the last 250 of them" in format_summary(Counter(Label=count), Counter(), "x",
                                                                   unconfirmed=count - MARK_EVERY, confirm_s=10)
    assert key_matches("opal/x/**", "opal/x/labels") and not key_matches("opal/x/**", marker_key("x", "n1"))


# -- play: over a real zenoh router on loopback --------------------------------

def test_play_over_zenoh_delivers_every_message(logs, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with running_router(endpoint):
        from services.runtime.zenoh_bus import ZenohBus
        ns = f"play{free_port()}"
        received = []
        with ZenohBus(None, "client", endpoint, connect_timeout=10) as bus:
            bus.subscribe(f"opal/{ns}/**", lambda key, payload: received.append((key, payload)))
            played = subprocess.run([sys.executable, "-m", "services.cli", "replay", "play", str(logs["full"]),
                                     str(logs["foreign"]), "--max-speed", "--ns", ns, "--endpoint", endpoint],
                                    capture_output=True, text=True, timeout=60)
            assert played.returncode == 0, played.stderr
            expected, refused = [], 0
            for r in iter_records([logs["full"]]):
                if r.topic == INVALID_TOPIC:
                    expected.append((f"opal/{ns}/dialog/s1/user", BAD_PAYLOAD))
                elif isinstance(decode(r.data), ModelVersion):  # the trainer's to announce: never replayed
                    refused += 1
                else:
                    expected.append((decode(r.data).key(ns), r.data))
            wait_until(lambda: len(received) >= len(expected), timeout=15, message="every replayed message")
        assert Counter(received) == Counter(expected)
        for key in {k for k, _ in expected}:  # in recorded order on every key
            assert [p for k, p in received if k == key] == [p for k, p in expected if k == key]
        assert f"published {len(expected)} messages into ns {ns}" in played.stdout
        assert "  Label            " in played.stdout and "skipped 4 foreign records" in played.stdout
        assert "skipped 2 undecodable records on opal channels" in played.stdout
        assert refused > 0 and f"skipped {refused} model announcements and Handoffs" in played.stdout


# -- train ------------------------------------------------------------------

def expected_labels(messages) -> dict[str, dict[str, dict[int, bool]]]:
    """agent -> predicate -> object -> value, from the answers themselves."""
    out: dict = {}
    for m in messages:
        if isinstance(m, Understanding) and m.answer is not None:
            for label in labels_from_answer(m.state, m.answer):
                out.setdefault(label.agent, {}).setdefault(label.predicate, {})[label.object_id] = label.value
    return out


def train_json(capsys, *argv) -> dict:
    code, out, err = cli(capsys, "replay", "train", *argv, "--json")
    assert code == 0, err
    return json.loads(out)


def test_train_matches_a_bank_trained_directly_and_saves_it(logs, capsys, tmp_path):
    result = train_json(capsys, logs["full"], "--out", tmp_path / "out")
    assert set(result["models"]) == {"baseline-t.classifiers", "inquisitive-t.classifiers"}
    assert result["hash"] == combined_hash(result["models"])
    # the same labels, stored and trained by hand, give the same banks
    from services.worlds.context import feature_contexts, world_and_features
    world = settings(logs["tmp"])
    _, features = world_and_features(world)
    store = LabelStore(tmp_path / "direct.sqlite")
    for agent, predicates in expected_labels(scenario()).items():
        for predicate, values in predicates.items():
            store.add([Label(f"{agent}/{predicate}/{o}", agent, predicate, o, v, "x", 0) for o, v in values.items()])
    store.hear("baseline-t", ["red", "mug", "bowl"])
    store.hear("inquisitive-t", ["heavi", "ball"])
    bank = train_bank(store, "baseline-t", features, feature_contexts(world), None, None, world.seed)
    assert bank.content_hash() == result["models"]["baseline-t.classifiers"]
    assert bank.models["red"].has_classifier and bank.models["mug"].has_classifier  # real SVMs, not empty models
    saved = LabelStore(tmp_path / "out" / "labels.sqlite")
    assert saved.labels("baseline-t", "red") == {10: True, 11: True, **{o: False for o in range(20, 28)}}
    assert saved.heard("inquisitive-t") == ["ball", "heavi"]
    saved.close()
    from services.models.store import ModelStore
    from services.skills.objects.classifiers import ClassifierBank
    loaded = ModelStore(tmp_path / "out" / "models").load("baseline-t.classifiers", 1, ClassifierBank.load)
    assert loaded.content_hash() == bank.content_hash()
    # a second run into the same directory would mix labels: refused
    code, _, err = cli(capsys, "replay", "train", logs["full"], "--out", tmp_path / "out")
    assert code == 2 and "already holds" in err


def test_train_is_deterministic_and_independent_of_file_order(logs, capsys, tmp_path):
    first = train_json(capsys, logs["full"])
    assert train_json(capsys, logs["full"]) == first
    messages = scenario()
    cut = next(i for i, m in enumerate(messages) if getattr(m, "state", None) and m.state.session == "s2")
    a = write_log(tmp_path / "a", messages[cut:], logs["tmp"])  # s2, s3 (recorded first)
    b = write_log(tmp_path / "b", messages[:cut], logs["tmp"])  # s1
    assert train_json(capsys, a, b) == train_json(capsys, b, a) == first
    shuffled = list(merged_records([logs["full"]]))
    random.Random(3).shuffle(shuffled)
    assert collect(shuffled).labels == collect(merged_records([logs["full"]])).labels
    other_seed = train_json(capsys, logs["full"], "--seed", "5")
    assert other_seed["models"].keys() == first["models"].keys()


def test_train_hash_changes_when_a_label_changes(logs, capsys, tmp_path):
    first = train_json(capsys, logs["full"])
    flipped = train_json(capsys, write_log(tmp_path / "flip", scenario(flip=True), logs["tmp"]))
    assert flipped["models"]["baseline-t.classifiers"] != first["models"]["baseline-t.classifiers"]
    assert flipped["models"]["inquisitive-t.classifiers"] == first["models"]["inquisitive-t.classifiers"]
    assert flipped["hash"] != first["hash"]


def test_train_recovers_labels_from_outcomes_without_the_label_channel(logs, capsys, tmp_path):
    first = train_json(capsys, logs["full"])
    no_labels = write_log(tmp_path / "nolabels", scenario(), logs["tmp"], skip={"Label"})
    assert "Label" not in {r.topic for r in iter_records([no_labels])}
    assert train_json(capsys, no_labels) == first
    answers_gone = [m for m in scenario() if not isinstance(m, Label)
                    and not (isinstance(m, Understanding) and m.intent == "answer")]
    only_outcomes = write_log(tmp_path / "outcomes", answers_gone, logs["tmp"])
    data = collect(merged_records([only_outcomes]))
    assert data.sources == {"outcome": len(data.labels)} and len(data.labels) > 0
    assert train_json(capsys, only_outcomes) == first
    code, out, _ = cli(capsys, "replay", "train", only_outcomes)
    assert code == 0 and "from outcomes" in out and "baseline-t.classifiers" in out and first["hash"] in out
    no_answers = write_log(tmp_path / "none", [m for m in answers_gone if not isinstance(m, Outcome)], logs["tmp"])
    assert train_json(capsys, no_answers)["hash"] != first["hash"]


def test_train_makes_no_classifier_bank_of_a_chapter_6_dialog():
    """A hierarchy dialog's described attributes and outcome are its own skill's to learn from:
    replay makes no chapter 4 bank (nor an empty one) of its agent; a chapter 4 dialog's are heard."""
    from schemas.messages import HierarchyState
    objects = DialogState(session="o", agent="a", round=1, training=True, test_objects=[1, 2], train_objects=[3],
                          description=["round"])
    hierarchy = dataclasses.replace(objects, session="h", agent="h6", kind="hierarchy",
                                    hierarchy=HierarchyState(dialog_seed="h", split="train", split_seed=0,
                                                             split_fractions=[0.1, 0.1, 0.1]))
    messages = [Understanding(state=hierarchy, intent="describe", predicates=["striped"]),
                Outcome(state=hierarchy, target=1, guess=2, success=False),
                Understanding(state=objects, intent="describe", predicates=["round"]),
                Outcome(state=objects, target=1, guess=1, success=True)]
    data = collect(record(m.KIND, i, encode(m)) for i, m in enumerate(messages))
    assert data.heard == {"a": {"round"}} and data.labels == [] and data.command_dialogs == {}


def test_train_needs_the_world(logs, capsys, tmp_path):
    bare = write_log(tmp_path / "bare", scenario())  # no metadata
    code, out, err = cli(capsys, "replay", "train", bare)
    assert code == 2 and out == "" and "--n-objects" in err and "metadata" in err
    given = train_json(capsys, bare, "--world", "tabletop", "--n-objects", 200, "--extractor", "handcrafted",
                       "--cache-dir", logs["tmp"] / "cache")
    assert given == train_json(capsys, logs["full"])
    code, _, err = cli(capsys, "replay", "train", bare, "--n-objects", 20, "--extractor", "handcrafted",
                       "--cache-dir", tmp_path / "cache")
    assert code == 2 and "outside the world of 20 objects" in err


# -- export -------------------------------------------------------------------

def test_export_is_json_with_valid_jsonschemas(logs, capsys, tmp_path):
    out = tmp_path / "export.mcap"
    code, text, err = cli(capsys, "replay", "export", logs["full"], logs["foreign"], "--out", out)
    assert code == 0, err
    source = [r for r in iter_records([logs["full"]]) if r.topic != INVALID_TOPIC]
    with open(out, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == {r.topic for r in source}
        assert {c.message_encoding for c in channels.values()} == {"json"}
        schemas = {s.id: s for s in summary.schemas.values()}
        assert {schemas[c.schema_id].encoding for c in channels.values()} == {"jsonschema"}
        assert {schemas[c.schema_id].name for c in channels.values()} == set(channels)
        metadata = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
        exported = [(ch.topic, m.log_time, m.publish_time, json.loads(m.data), schemas[ch.schema_id])
                    for _, ch, m in reader.iter_messages(log_time_order=True)]
    assert metadata and metadata[0][0] == "opal" and json.loads(metadata[0][1]["settings"])[:2] == ["--ns", NS]
    assert [(t, lt, pt) for t, lt, pt, _, _ in exported] == [(r.topic, r.log_time, r.publish_time) for r in source]
    for (topic, _, _, document, schema), r in zip(exported, source):
        message = decode(r.data)
        assert document == {"type": topic, "v": type(message).VERSION, "ts": r.publish_time,
                            "body": json.loads(json.dumps(to_plain(message)))}
    validated = set()
    for topic, _, _, document, schema in exported:
        if topic not in validated:  # one of every kind against its channel's schema
            jsonschema.validate(document, json.loads(schema.data))
            validated.add(topic)
    assert {"UserTurn", "Understanding", "Grounding", "Candidates", "SystemAct", "Outcome", "Label"} <= validated
    broken = dict(exported[1][3], body={**exported[1][3]["body"], "unexpected": 1})
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(broken, json.loads(exported[1][4].data))
    assert f"wrote {len(source)} messages" in text
    assert "skipped 1 opal.invalid records" in text and "skipped 4 foreign records" in text
    assert "skipped 2 undecodable records on opal channels" in text


# -- dialogs -------------------------------------------------------------------

def test_transcripts_format(logs):
    messages = [m for m in scenario() if getattr(m, "state", None) and m.state.session == "s1"]
    messages.insert(3, messages[0])  # a re-sent turn is shown once
    (block,) = transcripts(messages)
    assert block.splitlines() == [
        "session s1 (agent baseline-t, round 1, training)",
        "  user: the red mug",
        "  system [label_query] Would you use the word 'red' to describe object 10? (models: baseline-t.classifiers@3)",
        "  user: yes",
        "  system [example_query] Can you show me an object among these that you would describe as 'red'? "
        "(models: baseline-t.classifiers@3)",
        "  user: object 11",
        "  system [label_query] Would you use the word 'mug' to describe object 12? (models: baseline-t.classifiers@3)",
        "  user: no",
        "  system [guess] Is it object 101? (models: baseline-t.classifiers@3)",
        "  outcome: target 101, guess 101, success",
        "  (1 repeated message(s) not shown)"]
    unfinished = transcripts([m for m in messages if not isinstance(m, Outcome)])[0]
    assert unfinished.endswith("(no outcome: the dialog did not end within the log)\n  (1 repeated message(s) not shown)")
    everything = scenario()
    assert [b.splitlines()[0].split()[1] for b in transcripts(everything)] == ["s1", "s2", "s3"]
    assert [b.splitlines()[0].split()[1] for b in transcripts(everything, sessions=["s3", "s2"])] == ["s2", "s3"]
    assert [b.splitlines()[0].split()[1] for b in transcripts(everything, limit=1)] == ["s1"]
    assert format_dialogs(everything).count("\n\nsession ") == 2


def test_dialogs_cli(logs, capsys):
    code, out, err = cli(capsys, "replay", "dialogs", logs["full"], logs["foreign"], "--session", "s2")
    assert code == 0, err
    assert out.startswith("session s2 (agent baseline-t, round 1, training)\n  user: um a red bowl\n")
    assert "  user: none of these\n" in out and "  outcome: target 112, guess 112, success\n" in out
    assert "session s1" not in out
    assert out.rstrip().splitlines()[-1] == ("1 dialog(s); skipped 4 foreign record(s); skipped 1 opal.invalid "
                                             "record(s); skipped 2 undecodable record(s)")
    code, out, _ = cli(capsys, "replay", "dialogs", logs["full"], "--limit", "2")
    assert code == 0 and out.count("\nsession ") + out.startswith("session ") == 2


# -- torn and foreign files ----------------------------------------------------

def test_every_command_reads_a_torn_log(logs, capsys, tmp_path):
    log = McapLog(tmp_path / "run", flush_interval_s=0,
                  metadata={"ns": NS, "settings": json.dumps(settings(logs["tmp"]).to_argv())})
    messages = scenario()
    for i, message in enumerate(messages):
        log.write(message.key(NS), encode(message, sent_ns=T0 + i), log_time_ns=T0 + i * STEP_NS)
        log.tick()  # one chunk per message
    data = log.current.read_bytes()  # the writer is still open: no summary, no footer
    log.close()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[: int(len(data) * 0.7)])  # and cut inside a chunk
    kept = list(iter_records([torn]))
    assert 0 < len(kept) < len(messages)
    assert [r.data for r in kept] == [encode(m, sent_ns=T0 + i) for i, m in enumerate(messages[:len(kept)])]
    plan = list(schedule(merged_records([torn]), "n", speed=float("inf")))
    assert [k for _, k, _ in plan] == [m.key("n") for m in messages[:len(kept)]]
    code, out, err = cli(capsys, "replay", "export", torn, "--out", tmp_path / "torn-export.mcap")
    assert code == 0 and f"wrote {len(kept)} messages" in out, err
    with open(tmp_path / "torn-export.mcap", "rb") as stream:
        assert sum(1 for _ in make_reader(stream).iter_messages()) == len(kept)
    code, out, err = cli(capsys, "replay", "dialogs", torn)
    sessions = {m.state.session for m in messages[:len(kept)] if hasattr(m, "state")}
    ended = {m.state.session for m in messages[:len(kept)] if isinstance(m, Outcome)}
    assert code == 0 and out.count("\nsession s") + out.startswith("session s") == len(sessions), err
    assert out.count("(no outcome") == len(sessions - ended)
    result = train_json(capsys, torn)  # the world comes from the torn file's metadata
    trained = collect(kept)
    assert set(result["models"]) == {f"{agent}.classifiers" for agent in trained.heard}


def test_foreign_file_is_counted_and_skipped_by_every_command(logs, capsys, tmp_path):
    foreign = logs["foreign"]
    skipped = Counter()
    assert list(classified(merged_records([foreign]), skipped)) == []
    assert skipped == {"foreign": 4, "undecodable": 2}
    skipped = Counter()
    assert list(schedule(merged_records([foreign]), "n", skipped=skipped)) == [] and sum(skipped.values()) == 6
    code, out, err = cli(capsys, "replay", "dialogs", foreign)
    assert code == 0 and out.strip() == "0 dialog(s); skipped 4 foreign record(s); skipped 2 undecodable record(s)"
    code, out, err = cli(capsys, "replay", "export", foreign, "--out", tmp_path / "f.mcap")
    assert code == 0 and "wrote 0 messages" in out and "skipped 4 foreign records" in out
    with open(tmp_path / "f.mcap", "rb") as stream:
        assert list(make_reader(stream).iter_messages()) == []
    code, _, err = cli(capsys, "replay", "train", foreign)
    assert code == 2 and "metadata" in err
    result = train_json(capsys, foreign, "--n-objects", 200, "--extractor", "handcrafted",
                        "--cache-dir", logs["tmp"] / "cache")
    assert result == {"hash": combined_hash({}), "models": {}}
    code, out, _ = cli(capsys, "replay", "train", foreign, "--n-objects", 200, "--extractor", "handcrafted",
                       "--cache-dir", logs["tmp"] / "cache")
    assert code == 0 and "nothing to train" in out and "4 foreign" in out


@pytest.mark.parametrize("command", ["play", "train", "export", "dialogs"])
def test_help(command, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["replay", command, "--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: opal replay {command}") and "LOG" in out


def test_transcripts_name_the_instance_that_made_each_act():
    from replay.dialogs import transcripts
    from schemas.codec import decode_envelope, encode
    from schemas.messages import DialogState, SystemAct
    state = DialogState(session="s1", agent="a", round=1, training=True, test_objects=[1], train_objects=[2])
    act = SystemAct(state=state, act="guess", text="I think you mean object 1.", guess=1)
    (block,) = transcripts([decode_envelope(encode(act, source="policy/host-7"))])
    assert "by policy/host-7" in block


def test_train_learns_a_policy_from_the_logged_dialogs_deterministically(logs, capsys, tmp_path):
    first = train_json(capsys, logs["full"], "--policy", "reinforce", "--out", tmp_path / "out")
    assert "policy.reinforce" in first["models"]
    assert train_json(capsys, logs["full"], "--policy", "reinforce") == first
    from services.skills.objects.reinforce import ReinforcePolicy
    saved = ReinforcePolicy.load(tmp_path / "out" / "models" / "policy.reinforce" / "1" / "model.npz")
    assert saved.content_hash() == first["models"]["policy.reinforce"] and saved.theta.any()


# -- the web study's export ----------------------------------------------------------

def test_study_export_writes_property_words_images_and_one_row_per_answer(tmp_path):
    def answer(session, turn, act, prop, images, given):
        return StudyAnswer(session=session, agent="web", turn=turn, act=act, question=f"{act}?", property=prop,
                           images=images, answer=given)
    state = DialogState(session="web-1", agent="web", round=0, training=False, test_objects=[], train_objects=[])
    messages = [answer("web-1", 0, "description", "", [7], "soft"),
                answer("web-1", 1, "clarification", "soft", [7, 20, 21], "can't tell"),
                answer("web-1", 1, "clarification", "soft", [7, 20, 21], "can't tell"),  # re-sent: kept once
                answer("web-1", 2, "example_query", "red", [7, 30, 31], "31"),
                answer("web-1", 3, "guess", "", [7, 9], "no"),
                Outcome(state=state, target=7, guess=9, success=False),
                SurveyResponse(session="web-1", agent="web", answers={k: 2 for k in ("understood", "questions",
                               "sensible", "again")}, comment="", completion_code="AB12CD34", success=False),
                answer("web-2", 0, "description", "", [5], "red"),
                SessionAbandoned(session="web-2", agent="web", turns=1, idle_s=1800.0, finished=False),
                answer("chat-3", 0, "description", "", [5], "red")]  # not a web session
    export(study_sessions(messages), tmp_path)
    with open(tmp_path / "answers.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["session"], r["act"], r["property"], r["images"], r["answer"]) for r in rows] == [
        ("web-1", "description", "", "7", "soft"), ("web-1", "clarification", "soft", "7 20 21", "can't tell"),
        ("web-1", "example_query", "red", "7 30 31", "31"), ("web-1", "guess", "", "7 9", "no"),
        ("web-2", "description", "", "5", "red")]
    with open(tmp_path / "sessions.csv") as f:
        sessions = {r["session"]: r for r in csv.DictReader(f)}
    assert sessions["web-1"]["ended"] == "surveyed" and sessions["web-1"]["answers"] == "4"
    assert sessions["web-2"]["ended"] == "abandoned" and sessions["web-2"]["target"] == ""


def test_study_export_cells_that_start_like_a_formula_are_text(tmp_path):
    hostile = '=HYPERLINK("http://x","click")'
    messages = [StudyAnswer(session="web-1", agent="web", turn=0, act="description", question="Describe it",
                            property="", images=[7], answer=hostile),
                StudyAnswer(session="web-1", agent="web", turn=1, act="clarification", question="@SUM(1)?",
                            property="-red", images=[7], answer="yes")]
    export(study_sessions(messages), tmp_path)
    with open(tmp_path / "answers.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["answer"] for r in rows] == ["'" + hostile, "yes"]
    assert rows[1]["question"] == "'@SUM(1)?" and rows[1]["property"] == "'-red"
    assert json.loads((tmp_path / "sessions.json").read_text())["sessions"][0]["answers"][0]["answer"] == hostile


def test_transcripts_never_send_control_characters_to_the_terminal():
    state = DialogState(session="s\x1b]0;x\x07", agent="a", round=1, training=False, test_objects=[1],
                        train_objects=[])
    (block,) = transcripts([UserTurn(state=state, text="red \x1b[2J\x07mug")])
    assert "\x1b" not in block and "\x07" not in block
    assert "user: red \\x1b[2J\\x07mug" in block
