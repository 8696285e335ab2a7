"""services/recorder/mcap_log.py (writing) and replay/reader.py (reading, also torn and foreign files)."""
from __future__ import annotations

import contextlib
import json
import shutil

import msgpack
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from replay.reader import iter_records, log_info
from schemas.codec import encode
from schemas.jsonschema import schema_text
from schemas.messages import BusError, DialogState, Label, UserTurn
from services.recorder.mcap_log import INVALID_TOPIC, McapLog


def label(i: int) -> Label:
    return Label(label_id=f"s/{i}/red/{i}", agent="a", predicate="red", object_id=i, value=i % 2 == 0,
                 session="s", turn=i)


def turn(i: int) -> UserTurn:
    state = DialogState(session=f"s{i}", agent="a", round=0, training=True, test_objects=[1, 2],
                        train_objects=[3, 4], turn=i)
    return UserTurn(state=state, text=f"the red mug number {i}")


def error() -> BusError:
    return BusError(service="nlu", instance="i", source_key="opal/t/dialog/s/user", error="bad", count=1)


def only_file(directory):
    (path,) = directory.glob("*.mcap")
    return path


def test_one_channel_per_kind_with_jsonschema_records(tmp_path):
    log = McapLog(tmp_path)
    sent = [turn(1), label(1), label(2), error()]
    payloads = [encode(m, sent_ns=1000 + i) for i, m in enumerate(sent)]
    for i, (message, payload) in enumerate(zip(sent, payloads)):
        assert log.write(message.key("t"), payload, log_time_ns=2000 + i) == message.KIND
    log.close()
    with open(only_file(tmp_path), "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        schemas = {s.name: s for s in summary.schemas.values()}
        assert set(schemas) == {"UserTurn", "Label", "BusError"}
        assert {s.encoding for s in schemas.values()} == {"jsonschema"}
        assert schemas["Label"].data == schema_text(Label).encode()
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == {"UserTurn", "Label", "BusError"}
        assert {c.message_encoding for c in channels.values()} == {"msgpack"}
        assert all(schemas[c.topic].id == c.schema_id for c in channels.values())
        read = [(channel.topic, message.data, message.publish_time, message.log_time)
                for _, channel, message in reader.iter_messages(log_time_order=True)]
    expected = [(m.KIND, p, 1000 + i, 2000 + i) for i, (m, p) in enumerate(zip(sent, payloads))]
    assert read == expected  # the bytes exactly as they travelled


def test_undecodable_payload_goes_to_the_invalid_channel(tmp_path):
    log = McapLog(tmp_path)
    bad = [b"\xc1 not msgpack", msgpack.packb({"type": "Label", "v": 99, "ts": 1, "body": {}})]
    assert [log.write("opal/t/labels", payload) for payload in bad] == [INVALID_TOPIC] * 2
    log.close()
    records = list(iter_records([tmp_path]))
    assert [(r.topic, r.message_encoding, r.schema_name) for r in records] == [(INVALID_TOPIC, "msgpack", None)] * 2
    assert [msgpack.unpackb(r.data) for r in records] == [{"key": "opal/t/labels", "payload": p} for p in bad]


def test_split_by_size_keeps_every_message(tmp_path):
    log = McapLog(tmp_path, max_bytes=2_000, chunk_size=500)
    for i in range(60):
        log.write("opal/t/labels", encode(label(i)))
    log.write("opal/t/dialog/s/user", encode(turn(0)))
    log.close()
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) > 1 and log.files == files
    info = log_info([tmp_path])
    assert info["messages"] == 61 and info["channels"] == {"Label": 60, "UserTurn": 1}
    assert info["files"] == [str(f) for f in files]
    object_ids = [msgpack.unpackb(r.data)["body"]["object_id"] for r in iter_records([tmp_path], topics=["Label"])]
    assert object_ids == list(range(60))


def test_flushed_messages_survive_a_killed_writer(tmp_path):
    log = McapLog(tmp_path / "run", flush_interval_s=0)
    for i in range(25):
        log.write("opal/t/labels", encode(label(i)), log_time_ns=1_000 + i)
        log.tick()
    copy = tmp_path / "killed.mcap"
    shutil.copy(log.current, copy)  # the writer is still open: no summary, no footer
    info = log_info([copy])
    assert info["messages"] == 25 and info["channels"] == {"Label": 25}
    assert (info["start_ns"], info["end_ns"]) == (1_000, 1_024)
    log.close()


def test_file_torn_inside_its_last_chunk_yields_the_earlier_chunks(tmp_path):
    log = McapLog(tmp_path / "run", flush_interval_s=0)
    for i in range(10):
        log.write("opal/t/labels", encode(label(i)))
    log.tick()
    first_chunks_end = log.current.stat().st_size
    for i in range(10):
        log.write("opal/t/dialog/s/user", encode(turn(i)))
    log.tick()
    second_chunk_end = log.current.stat().st_size
    data = log.current.read_bytes()
    log.close()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[: (first_chunks_end + second_chunk_end) // 2])
    info = log_info([torn])
    assert info["messages"] == 10 and info["channels"] == {"Label": 10}


def test_reads_a_foreign_mcap_file(tmp_path):
    path = tmp_path / "foreign.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="", library="someone else")
        schema = writer.register_schema("acme.Pose", "jsonschema", b'{"type": "object"}')
        poses = writer.register_channel("/robot/pose", "json", schema)
        notes = writer.register_channel("/notes", "json", 0)
        for i in range(3):
            writer.add_message(poses, log_time=100 + i, publish_time=100 + i, data=json.dumps({"x": i}).encode())
        writer.add_message(notes, log_time=50, publish_time=50, data=b'"hello"')
        writer.finish()
    records = list(iter_records([path]))
    assert [(r.topic, r.message_encoding, r.schema_name, r.schema_encoding) for r in records] == (
        [("/notes", "json", None, None)] + [("/robot/pose", "json", "acme.Pose", "jsonschema")] * 3)
    assert [json.loads(r.data) for r in records[1:]] == [{"x": 0}, {"x": 1}, {"x": 2}]
    assert [r.topic for r in iter_records([path], topics=["/notes"])] == ["/notes"]
    info = log_info([path])
    assert info["messages"] == 4 and info["channels"] == {"/notes": 1, "/robot/pose": 3}
    assert (info["start_ns"], info["end_ns"]) == (50, 102)


def test_missing_log_is_an_error(tmp_path):
    with pytest.raises(FileNotFoundError):
        log_info([tmp_path / "nope.mcap"])


class FullDisk:
    """A file on a full disk: every write fails with ENOSPC."""

    def write(self, data):
        raise OSError(28, "No space left on device")

    def tell(self):
        return 0

    def close(self):
        pass


def test_a_full_disk_pauses_recording_with_one_error_and_recording_resumes_in_a_new_file(tmp_path, monkeypatch):
    import errno

    from schemas.codec import decode
    from services.recorder import mcap_log
    from services.recorder.service import RecorderService
    from services.runtime.bus import InMemoryBus
    from services.runtime.settings import Settings
    from tests.conftest import wait_until
    bus = InMemoryBus()
    errors = []
    bus.subscribe("opal/t/errors", lambda key, payload: errors.append(decode(payload)))
    recorder = RecorderService(bus, Settings(ns="t", run_dir=tmp_path / "run", cache_dir=tmp_path / "cache"))
    recorder.start()
    try:
        bus.publish("opal/t/labels", encode(label(0)))
        wait_until(lambda: recorder.log.messages == 1, message="the first label recorded")
        recorder.log.close()  # the next write opens a new file: on the full disk
        monkeypatch.setattr(mcap_log, "open", lambda path, mode: FullDisk(), raising=False)
        for i in range(1, 200):  # each BusError is itself a message the recorder tries to record
            bus.publish("opal/t/labels", encode(label(i)))
        wait_until(lambda: recorder.failing and recorder.log.dropped > 0, message="recording paused")
        mine = [e for e in errors if e.service == "recorder"]
        assert len(mine) == 1 and "recording paused" in mine[0].error and str(errno.ENOSPC) in mine[0].error
        monkeypatch.undo()  # space again: after the pause, a new file
        wait_until(lambda: (bus.publish("opal/t/labels", encode(label(500))), not recorder.failing)[1],
                   timeout=10, message="recording resumed")
        assert len([e for e in errors if e.service == "recorder"]) == 1
    finally:
        recorder.stop()
    records = [r for r in iter_records([tmp_path / "run"]) if r.topic == "Label"]
    assert decode(records[0].data) == label(0)  # the file before the fill
    assert decode(records[-1].data) == label(500)  # the file after it
    assert len(list((tmp_path / "run").glob("*.mcap"))) == 2  # nothing half-written left behind


class FreeSpace:
    """os.statvfs of a disk of `size` bytes with `free` bytes available."""

    def __init__(self, free: int, size: int = 2**40):
        self.free, self.size = free, size

    def __call__(self, path):
        import types
        return types.SimpleNamespace(f_bavail=self.free // 4096, f_frsize=4096, f_blocks=self.size // 4096)


def test_below_the_free_space_minimum_the_file_is_finished_and_recording_resumes_in_a_new_one(tmp_path, monkeypatch):
    import errno

    from schemas.codec import decode
    from services.recorder import mcap_log
    disk = FreeSpace(100 * 2**20)
    monkeypatch.setattr(mcap_log.os, "statvfs", disk)
    monkeypatch.setattr(mcap_log, "RETRY_S", 0.05)
    log = McapLog(tmp_path, min_free_bytes=10 * 2**20, flush_interval_s=0.0)
    log.write("opal/t/labels", encode(label(0)))
    log.tick()
    disk.free = 2**20
    log.write("opal/t/labels", encode(label(1)))
    with pytest.raises(OSError) as raised:
        log.tick()
    assert raised.value.errno == errno.ENOSPC and "--min-free-mb" in str(raised.value)
    (first,) = log.files
    with open(first, "rb") as stream:
        assert make_reader(stream).get_summary() is not None  # finished: readable by any MCAP tool
    assert log.write("opal/t/labels", encode(label(2))) is None and log.dropped == 1  # paused
    import time
    time.sleep(0.06)
    with pytest.raises(OSError):  # still low: no new file
        log.write("opal/t/labels", encode(label(3)))
    assert log.files == [first]
    disk.free = 100 * 2**20
    time.sleep(0.06)
    assert log.write("opal/t/labels", encode(label(4))) == "Label"
    log.close()
    assert len(log.files) == 2
    assert [decode(r.data).object_id for r in iter_records([tmp_path])] == [0, 1, 4]


def test_a_free_space_minimum_larger_than_an_eighth_of_the_disk_is_capped(tmp_path, monkeypatch):
    """The default 64 MB on a 5 MB disk: the recorder used to refuse every write on it, so nothing
    after a fill (and nothing before it) was ever recorded."""
    from schemas.codec import decode
    from services.recorder import mcap_log
    disk = FreeSpace(3 * 2**20, size=5 * 2**20)
    monkeypatch.setattr(mcap_log.os, "statvfs", disk)
    log = McapLog(tmp_path, min_free_bytes=64 * 2**20, flush_interval_s=0.0)
    assert log.write("opal/t/labels", encode(label(0))) == "Label"  # 3 MB free: above 5 MB / 8
    disk.free = 600 * 1024  # below 640 KB, an eighth of the disk
    with pytest.raises(OSError) as raised:
        log.tick()
    assert "below the 0.625 MB minimum (--min-free-mb, capped at 1/8 of the disk)" in str(raised.value)
    assert [decode(r.data).object_id for r in iter_records([tmp_path])] == [0]


def test_the_recorder_service_reports_low_space_once_and_resumes(tmp_path, monkeypatch):
    from schemas.codec import decode
    from services.recorder import mcap_log
    from services.recorder.service import RecorderService
    from services.runtime.bus import InMemoryBus
    from services.runtime.settings import Settings
    from tests.conftest import wait_until
    disk = FreeSpace(100 * 2**20)
    monkeypatch.setattr(mcap_log.os, "statvfs", disk)
    bus = InMemoryBus()
    errors = []
    bus.subscribe("opal/t/errors", lambda key, payload: errors.append(decode(payload)))
    recorder = RecorderService(bus, Settings(ns="t", run_dir=tmp_path / "run", cache_dir=tmp_path / "cache",
                                             min_free_mb=10))
    recorder.start()
    try:
        bus.publish("opal/t/labels", encode(label(0)))
        wait_until(lambda: recorder.log.messages == 1, message="the first label recorded")
        disk.free = 2**20
        for i in range(1, 100):
            bus.publish("opal/t/labels", encode(label(i)))
        wait_until(lambda: recorder.failing, timeout=5, message="recording paused")
        mine = [e for e in errors if e.service == "recorder"]
        assert len(mine) == 1 and "below the 10 MB minimum" in mine[0].error
        assert recorder.health()["paused"] is True
        disk.free = 100 * 2**20
        wait_until(lambda: (bus.publish("opal/t/labels", encode(label(500))), not recorder.failing)[1],
                   timeout=10, message="recording resumed")
        assert len([e for e in errors if e.service == "recorder"]) == 1
    finally:
        recorder.stop()
    files = sorted((tmp_path / "run").glob("*.mcap"))
    assert len(files) == 2
    with open(files[0], "rb") as stream:
        assert make_reader(stream).get_summary() is not None
    labels = [decode(r.data) for r in iter_records(files) if r.topic == "Label"]
    assert labels[0] == label(0) and labels[-1] == label(500)


@contextlib.contextmanager
def tmpfs(where, options: str):
    """A real small file system (root only: services run as root in a container)."""
    import os
    import subprocess
    where.mkdir(parents=True)
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)],
                                           capture_output=True).returncode != 0:
        pytest.skip("mounting a tmpfs needs root")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=True)


def start_alone(command: str, run_dir) -> "subprocess.CompletedProcess":
    import subprocess
    import sys

    from tests.conftest import free_port
    return subprocess.run([sys.executable, "-m", "services.cli", *command.split(), "--ns", "unwritable",
                           "--endpoint", f"tcp/127.0.0.1:{free_port()}", "--run-dir", str(run_dir),
                           "--cache-dir", str(run_dir.parent / "cache")],
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("command", ["run recorder", "up"])
def test_an_unwritable_run_dir_is_one_line_at_start(tmp_path, opal_home, command):
    (tmp_path / "a-file").write_text("")
    done = start_alone(command, tmp_path / "a-file" / "run")
    assert done.returncode == 2 and "Traceback" not in done.stderr
    (line,) = done.stderr.strip().splitlines()
    assert "a-file/run cannot be written" in line and not (opal_home / "supervisors" / "unwritable.json").exists()


def test_a_read_only_or_full_run_dir_is_refused_with_its_reason(tmp_path):
    from services.runtime.supervisor import RunDirUnusable, check_run_dir
    with tmpfs(tmp_path / "ro", "ro,size=1m") as read_only:
        with pytest.raises(RunDirUnusable, match="read-only file system"):
            check_run_dir(read_only / "run")
        done = start_alone("run recorder", read_only / "run")
        assert done.returncode == 2 and "read-only file system" in done.stderr and "Traceback" not in done.stderr
    with tmpfs(tmp_path / "full", "size=1m") as full:
        check_run_dir(full / "run")  # writable while there is room
        with open(full / "filler", "wb") as filler, pytest.raises(OSError):
            while True:
                filler.write(b"\0" * 65536)
                filler.flush()
        with pytest.raises(RunDirUnusable, match="disk is full"):
            check_run_dir(full / "run")
        assert list((full / "run").iterdir()) == []  # no probe left behind


def test_the_backup_writes_its_window_and_the_gap_until_a_new_recorder_settled(tmp_path):
    from services.recorder.backup import BACKUP_PREFIX, RecorderBackup
    backup = RecorderBackup(McapLog(tmp_path, prefix=BACKUP_PREFIX))
    backup.recorder("r1", True, now=0.0)
    for i in range(20):  # t = 0 .. 19 s; the window keeps the last 10 s
        backup.receive("opal/t/labels", encode(label(i)), log_time_ns=i, now=float(i))
    assert not backup.covering and list(tmp_path.glob("*.mcap")) == []
    backup.recorder("r1", False, now=19.5)  # killed
    backup.receive("opal/t/labels", encode(label(20)), log_time_ns=20, now=19.8)  # not yet: it may be a blip
    backup.tick(now=20.0)
    assert backup.covering and backup.covered == 1
    backup.receive("opal/t/labels", encode(label(21)), log_time_ns=21, now=21.0)
    backup.recorder("r2", True, now=22.0)  # restarted: written until it has flushed
    backup.receive("opal/t/labels", encode(label(22)), log_time_ns=22, now=24.0)
    backup.receive("opal/t/labels", encode(label(23)), log_time_ns=23, now=25.5)
    assert not backup.covering
    backup.receive("opal/t/labels", encode(label(24)), log_time_ns=24, now=26.0)
    (written,) = tmp_path.glob(f"{BACKUP_PREFIX}-*.mcap")
    with open(written, "rb") as stream:
        assert make_reader(stream).get_summary() is not None  # finished once the new recorder settled
    assert [decode_label(r).object_id for r in iter_records([tmp_path])] == list(range(10, 23))


def decode_label(record) -> Label:
    from schemas.codec import decode
    return decode(record.data)


def test_readers_leave_out_the_backups_copies_of_what_the_recorder_wrote(tmp_path):
    from services.recorder.backup import BACKUP_PREFIX
    payloads = [encode(label(i), sent_ns=1000 + i) for i in range(10)]
    recorder = McapLog(tmp_path, prefix="opal")
    for i in (0, 1, 2, 3, 7, 8, 9):  # 4-6 published while it restarted
        recorder.write("opal/t/labels", payloads[i], log_time_ns=10**9 + i)
    recorder.write("opal/t/labels", payloads[9], log_time_ns=10**9 + 10)  # re-sent: the same bytes again
    recorder.close()
    backup = McapLog(tmp_path, prefix=BACKUP_PREFIX)
    for i in range(2, 9):
        backup.write("opal/t/labels", payloads[i], log_time_ns=10**9 + i)
    backup.close()
    ids = [decode_label(r).object_id for r in iter_records([tmp_path])]
    assert sorted(ids) == [*range(10), 9]
    assert log_info([tmp_path])["messages"] == 11
    from replay.play import merged_records
    assert [decode_label(r).object_id for r in merged_records([tmp_path])] == [*range(10), 9]  # in log time order


def test_a_killed_recorder_loses_no_message_with_its_backup_running(tmp_path, opal_home):
    """Real processes: the recorder SIGKILLed while Labels are published at a steady rate; every id
    is in the logs once (the backup covers the gap and the killed writer's unflushed chunk)."""
    import os
    import signal
    import subprocess
    import sys
    import time
    from collections import Counter

    from schemas.codec import decode
    from services.runtime.launch import live_services, stop_supervisor
    from services.runtime.settings import Settings
    from tests.conftest import free_port, wait_until
    settings = Settings(ns=f"rbk{os.getpid()}", endpoint=f"tcp/127.0.0.1:{free_port()}", run_dir=tmp_path / "run",
                        cache_dir=tmp_path / "cache", n_objects=50, extractor="handcrafted")
    up = subprocess.run([sys.executable, "-m", "services.cli", "up", *settings.to_argv(),
                         "--services", "recorder,recorder-backup", "--timeout", "120"],
                        capture_output=True, text=True, timeout=200)
    assert up.returncode == 0, up.stdout + up.stderr
    from services.runtime.zenoh_bus import ZenohBus
    published = 0
    try:
        # the ACL lets only the trainer publish Labels; the simulator identity watches the recorder
        with ZenohBus(endpoint=settings.endpoint) as bus, \
                ZenohBus(endpoint=settings.endpoint, identity="trainer") as trainer:
            def recorder_pid():
                import msgpack
                instances = live_services(bus, settings.ns).get("recorder", [])
                replies = bus.query(f"opal/{settings.ns}/health/recorder/{instances[0]}") if instances else []
                return msgpack.unpackb(replies[0][1])["pid"] if replies else None

            def publish_for(seconds: float) -> None:
                nonlocal published
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    trainer.publish(f"opal/{settings.ns}/labels", encode(label(published)))
                    published += 1
                    time.sleep(0.005)
            old = wait_until(recorder_pid, 10, message="the recorder's pid")
            publish_for(1.5)
            os.kill(old, signal.SIGKILL)
            wait_until(lambda: (publish_for(0.1), recorder_pid() not in (None, old))[1], 30,
                       message="a new recorder")
            publish_for(1.0)
            time.sleep(1.5)  # flushed
    finally:
        stop_supervisor(settings.ns)
    ids = Counter(decode(r.data).object_id for r in iter_records([settings.run_dir]) if r.topic == "Label")
    assert published > 300 and ids == Counter(range(published))  # each once: none lost, none twice
    assert any(p.name.startswith("opal-backup-") for p in settings.run_dir.glob("*.mcap"))


def test_recent_sessions_answer_with_a_dialogs_messages_in_order_within_their_bounds():
    from services.recorder.sessions import RecentSessions, messages_of_reply
    kept = RecentSessions(max_sessions=2, max_bytes=10_000)
    turns = [encode(turn(i)) for i in range(3)]
    for i in range(3):
        kept.add(f"opal/t/dialog/s{i}/user", turns[i])
        kept.add(f"opal/t/dialog/s{i}/system", b"act")
    kept.add("opal/t/labels", encode(label(0)))  # not a dialog's: not kept
    assert messages_of_reply(kept.reply("s0")) == []  # the oldest session went first
    assert messages_of_reply(kept.reply("s2")) == [("opal/t/dialog/s2/user", turns[2]),
                                                   ("opal/t/dialog/s2/system", b"act")]
    small = RecentSessions(max_bytes=len(turns[0]) + 10)
    small.add("opal/t/dialog/a/user", turns[0])
    small.add("opal/t/dialog/b/user", turns[1])  # over the byte bound: a goes
    assert messages_of_reply(small.reply("a")) == [] and len(messages_of_reply(small.reply("b"))) == 1
    assert messages_of_reply(b"\xc1 not msgpack") == [] and messages_of_reply(msgpack.packb({"a": 1})) == []
