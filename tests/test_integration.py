"""Services as real OS processes over real Zenoh on loopback, started by `opal up`."""
from __future__ import annotations

import json
import os
import traceback
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from schemas.codec import decode, decode_envelope, encode
from schemas.messages import DIALOG_STAGES, BusError, Label, ModelVersion
from replay.reader import iter_records
from services.runtime.acl import IDENTITIES, allowed
from services.runtime.launch import live_services, running_supervisor, stop_supervisor
from services.runtime.settings import Settings
from services.runtime.registry import SERVICES
from services.runtime.client import DialogClient
from services.simulator.experiments.oal_rounds import RoundsConfig, plan_dialogs, run_dialog
from services.simulator.users import SimulatedUser
from services.worlds.context import world_and_features
from tests.conftest import free_port, wait_until

N_OBJECTS = 240


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    root = tmp_path_factory.mktemp("deploy")
    patch = pytest.MonkeyPatch()
    patch.setenv("OPAL_HOME", str(root / "home"))  # the supervisor registry of this run only
    settings = Settings(ns=f"it{os.getpid()}", endpoint=f"tcp/127.0.0.1:{free_port()}", run_dir=root / "run",
                        cache_dir=root / "cache", n_objects=N_OBJECTS, extractor="handcrafted")
    cli = [sys.executable, "-m", "services.cli"]
    # started before this process opens any zenoh session (never fork after zenoh)
    up = subprocess.run([*cli, "up", *settings.to_argv(), "--timeout", "120"], capture_output=True, text=True,
                        timeout=180)
    assert up.returncode == 0, up.stdout + up.stderr
    status = subprocess.run([*cli, "status", "--ns", settings.ns, "--endpoint", settings.endpoint, "--json"],
                            capture_output=True, text=True, timeout=60)
    assert status.returncode == 0, status.stderr
    from services.runtime.zenoh_bus import ZenohBus
    buses: dict[str, ZenohBus] = {}

    def bus_as(identity: str) -> ZenohBus:
        """A bus of that identity (the deployment's access-control list grants each only its own keys)."""
        if identity not in buses:
            buses[identity] = ZenohBus(endpoint=settings.endpoint, identity=identity)
        return buses[identity]
    bus = bus_as("simulator")
    world, _ = world_and_features(settings)
    yield {"settings": settings, "bus": bus, "bus_as": bus_as, "world": world, "status": json.loads(status.stdout),
           "client": DialogClient(bus, settings.ns)}
    for opened in buses.values():
        opened.close()
    stop_supervisor(settings.ns)
    patch.undo()


def process_gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text().split("State:")[1].split()[0]
    except FileNotFoundError:
        return True
    return state == "Z"  # exited, not yet reaped by its parent


def service_pids(bus, ns) -> dict[str, int]:
    import msgpack
    pids = {}
    for name, instances in live_services(bus, ns).items():
        for instance in instances:
            replies = bus.query(f"opal/{ns}/health/{name}/{instance}", timeout=2.0)
            if replies:
                pids[name] = msgpack.unpackb(replies[0][1])["pid"]
    return pids


def run_dialogs(deployment, count: int, tag: str, first: int = 0):
    world, client = deployment["world"], deployment["client"]
    plans = plan_dialogs(world, RoundsConfig(rounds=1, dialogs_per_round=first + count, seed=1))[first:]
    user = SimulatedUser(world)
    return [run_dialog(client, user, "inquisitive-it", plan, f"{tag}{plan.index}", training=True, turn_timeout=3.0,
                       retries=20) for plan in plans]


def sessions_in_log(settings: Settings) -> dict[str, dict[tuple[int, str], int]]:
    """session -> {(turn, stage): count} from every MCAP file of the run (torn ones included)."""
    stage_of = {cls.KIND: stage for stage, cls in DIALOG_STAGES.items()}
    found: dict[str, dict] = {}
    for record in iter_records([settings.run_dir]):
        if record.topic in stage_of:
            message = decode(record.data)
            seen = found.setdefault(message.state.session, {})
            key = (message.state.turn, stage_of[record.topic])
            seen[key] = seen.get(key, 0) + 1
    return found


def assert_complete(log: dict, outcomes) -> None:
    for outcome in outcomes:
        seen = log.get(outcome.state.session)
        assert seen, f"{outcome.state.session} not in the log"
        for turn in range(outcome.state.turn + 1):
            for stage in ("user", "nlu", "grounding", "candidates", "system"):
                assert (turn, stage) in seen, f"{outcome.state.session} turn {turn} lacks {stage}"
        assert (outcome.state.turn, "outcome") in seen


def test_up_starts_each_service_as_its_own_process(deployment):
    rows = deployment["status"]["services"]
    assert sorted(r["service"] for r in rows) == sorted(SERVICES)
    pids = {r["pid"] for r in rows}
    assert len(pids) == len(SERVICES) and os.getpid() not in pids
    for row in rows:
        cmdline = Path(f"/proc/{row['pid']}/cmdline").read_bytes().split(b"\0")
        assert row["service"].encode() in cmdline and b"run" in cmdline
        assert row["uptime_s"] >= 0 and isinstance(row["models"], dict)


def test_dialogs_complete_and_every_stage_is_recorded(deployment):
    outcomes = run_dialogs(deployment, 6, "plain")
    assert len(outcomes) == 6
    assert all(o.state.asked for o in outcomes), "the inquisitive agent asks questions"
    time.sleep(1.5)  # the recorder closes its chunk at least once a second
    assert_complete(sessions_in_log(deployment["settings"]), outcomes)
    # the trainer learned from the answers and grounding swapped to its models
    pids = service_pids(deployment["bus"], deployment["settings"].ns)
    assert set(pids) == set(SERVICES)


def test_killed_grounding_is_restarted_and_the_run_completes(deployment):
    bus, ns = deployment["bus"], deployment["settings"].ns
    before = service_pids(bus, ns)["grounding"]
    results = []
    worker = threading.Thread(target=lambda: results.extend(run_dialogs(deployment, 8, "crash")))
    worker.start()
    time.sleep(0.3)
    os.kill(before, signal.SIGKILL)
    worker.join(timeout=120)
    assert not worker.is_alive()
    assert len(results) == 8
    after = wait_until(lambda: service_pids(bus, ns).get("grounding"), 30, message="grounding back")
    assert after != before
    registry = running_supervisor(ns)
    assert registry["children"]["grounding"]["restarts"] >= 1


def test_malformed_bytes_on_every_key_leave_services_up(deployment):
    bus, ns = deployment["bus"], deployment["settings"].ns
    before = service_pids(bus, ns)
    errors = []
    undeclare = bus.subscribe(f"opal/{ns}/errors", lambda key, payload: errors.append(decode(payload)))
    keys = [f"opal/{ns}/dialog/bad/{stage}" for stage in DIALOG_STAGES] + [f"opal/{ns}/labels",
                                                                            f"opal/{ns}/models/x.classifiers"]
    wrong_type = encode(Label(label_id="x", agent="a", predicate="p", object_id=1, value=True, session="s", turn=0))
    for key in keys:  # each from the identity allowed to publish there (the router refuses anyone else)
        publisher = deployment["bus_as"](next(i for i in IDENTITIES if allowed(i, "publish", ns, key, ns)))
        for payload in (b"\x00\xffnot msgpack", b"\x93\x01\x02\x03", wrong_type if "labels" not in key else b"{}"):
            publisher.publish(key, payload)
    expected = {"nlu", "grounding", "selection", "policy", "trainer"}
    wait_until(lambda: expected <= {e.service for e in errors}, 15, message="BusErrors from every service")
    assert all(isinstance(e, BusError) and e.error for e in errors)
    undeclare()
    assert service_pids(bus, ns) == before, "no service died or restarted"
    assert len(run_dialogs(deployment, 1, "after-bad")) == 1


def test_log_is_complete_after_the_recorder_is_killed(deployment):
    bus, settings = deployment["bus"], deployment["settings"]
    before_kill = run_dialogs(deployment, 3, "prekill")
    time.sleep(1.5)  # flushed
    old = service_pids(bus, settings.ns)["recorder"]
    os.kill(old, signal.SIGKILL)
    wait_until(lambda: service_pids(bus, settings.ns).get("recorder") not in (None, old), 30,
               message="recorder restarted")
    after_restart = run_dialogs(deployment, 3, "postkill", first=3)
    time.sleep(1.5)
    assert_complete(sessions_in_log(settings), before_kill + after_restart)
    assert len(list(settings.run_dir.glob("*.mcap"))) >= 2, "the restarted recorder writes a new file"


def test_trainer_publishes_models_that_grounding_uses(deployment):
    bus, ns = deployment["bus"], deployment["settings"].ns
    announced = []
    undeclare = bus.subscribe(f"opal/{ns}/models/**", lambda key, payload: announced.append(decode(payload)))
    run_dialogs(deployment, 2, "models", first=10)
    wait_until(lambda: announced, 10, message="a ModelVersion")
    undeclare()
    assert all(isinstance(m, ModelVersion) and m.name == "inquisitive-it.classifiers" for m in announced)
    latest = max(m.version for m in announced)
    import msgpack
    def grounding_version():
        (name, instances), = [(n, i) for n, i in live_services(bus, ns).items() if n == "grounding"]
        health = msgpack.unpackb(bus.query(f"opal/{ns}/health/grounding/{instances[0]}")[0][1])
        return health["models"].get("inquisitive-it.classifiers", 0) >= latest
    wait_until(grounding_version, 10, message="grounding on the latest model")


def health_of(bus, ns: str, service: str) -> dict:
    import msgpack
    (instance,) = live_services(bus, ns)[service]
    return msgpack.unpackb(bus.query(f"opal/{ns}/health/{service}/{instance}")[0][1])


def grounding_errors(bus, ns: str) -> list[BusError]:
    errors: list[BusError] = []
    bus.subscribe(f"opal/{ns}/errors", lambda key, payload: errors.append(decode(payload)))
    return errors


def forged(name: str, version: int) -> ModelVersion:
    return ModelVersion(name=name, version=version, content_hash="0" * 64, path="/nowhere/model.npz")


def test_a_silent_announcer_does_not_stall_dialogs_and_is_one_bus_error(deployment):
    """Its artifact query never replies: grounding fetches off its worker thread, so dialogs go on
    while the fetch waits; after the announcement timeout, one BusError and the model in use stays."""
    from services.models.store import ANNOUNCEMENT_TIMEOUT_S
    bus, ns = deployment["bus"], deployment["settings"].ns
    announcer = deployment["bus_as"]("trainer")  # under the ACL only the trainer's identity announces models
    name, version = "inquisitive-it.classifiers", 10**6
    in_use = health_of(bus, ns, "grounding")["models"].get(name, 0)
    errors = grounding_errors(bus, ns)
    held = []  # queries kept unanswered until the asker gives up
    silent = announcer.session.declare_queryable(f"opal/{ns}/artifacts/{name}/{version}", held.append)
    try:
        announced = forged(name, version)
        announcer.publish(announced.key(ns), encode(announced))
        wait_until(lambda: held, 10, message="grounding asking for the artifact")
        outcomes = run_dialogs(deployment, 1, "silent", first=30)
        assert len(outcomes) == 1 and not [e for e in errors if e.service == "grounding"], \
            "the dialog completed while the fetch still waited"
        wait_until(lambda: [e for e in errors if e.service == "grounding"], ANNOUNCEMENT_TIMEOUT_S + 15,
                   message="a BusError for the silent announcement")
        time.sleep(0.5)
        (error,) = [e for e in errors if e.service == "grounding"]
        assert "no reply" in error.error and f"v{version}" in error.error
        # the forged version is not in use (a version the trainer announced meanwhile may be)
        assert in_use <= health_of(bus, ns, "grounding")["models"].get(name, 0) < version
    finally:
        held.clear()
        silent.undeclare()


def zip_bomb(megabytes: int) -> bytes:
    """An npz of one uint8 array of `megabytes` MB of zeros, deflated to about 1/1000 of that."""
    import io
    import zipfile

    import numpy as np
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        with archive.open("weights.npy", "w", force_zip64=True) as member:
            np.lib.format.write_array_header_1_0(member, {"descr": "|u1", "fortran_order": False,
                                                          "shape": (megabytes * 2**20,)})
            for _ in range(megabytes):
                member.write(bytes(2**20))
    return buffer.getvalue()


def memory_kb(pid: int, field: str) -> int:
    line, = [row for row in Path(f"/proc/{pid}/status").read_text().splitlines() if row.startswith(field + ":")]
    return int(line.split()[1])


def test_a_zip_bomb_artifact_is_refused_without_growing_memory(deployment):
    from services.models.artifacts import MAX_UNCOMPRESSED_BYTES
    bus, ns = deployment["bus"], deployment["settings"].ns
    name, version = "inquisitive-it.classifiers", 2 * 10**6
    bomb = zip_bomb(2 * MAX_UNCOMPRESSED_BYTES // 2**20)
    assert len(bomb) < 2**20
    pid = service_pids(bus, ns)["grounding"]
    rss, peak = memory_kb(pid, "VmRSS"), memory_kb(pid, "VmHWM")
    errors = grounding_errors(bus, ns)
    announcer = deployment["bus_as"]("trainer")  # under the ACL only the trainer's identity announces models
    serving = announcer.declare_queryable(f"opal/{ns}/artifacts/{name}/{version}", lambda key, payload: bomb)
    try:
        announced = forged(name, version)
        announcer.publish(announced.key(ns), encode(announced))
        wait_until(lambda: [e for e in errors if e.service == "grounding"], 30, message="the bomb refused")
        (error,) = [e for e in errors if e.service == "grounding"]
        assert "refused" in error.error and "exceed" in error.error
        # never decompressed: the peak stays below what the bomb's array alone would take
        assert memory_kb(pid, "VmHWM") < max(peak, rss + MAX_UNCOMPRESSED_BYTES // 1024)
        assert not (deployment["settings"].run_dir / "models" / name / str(version)).exists()
        assert len(run_dialogs(deployment, 1, "bomb", first=31)) == 1
    finally:
        serving()


def test_a_corrupt_latest_version_on_disk_is_skipped_at_start(deployment):
    """grounding restarts onto a truncated latest model.npz: it quarantines it with one BusError,
    uses the previous version, and stays up (no crash loop)."""
    from services.models.store import ModelStore
    bus, settings = deployment["bus"], deployment["settings"]
    ns, store = settings.ns, ModelStore(settings.run_dir / "models")
    trained = "inquisitive-it.classifiers"
    if store.latest(trained) is None:
        run_dialogs(deployment, 2, "before-corrupt", first=32)
        wait_until(lambda: store.latest(trained), 30, message="a version on disk")
    # an agent the trainer does not retrain meanwhile: v1 valid, v2 (the latest) truncated
    name, good = "warm-it.classifiers", 1
    valid = store.path(trained, store.latest(trained)).read_bytes()
    for version, data in ((good, valid), (good + 1, valid[:1000])):
        store.path(name, version).parent.mkdir(parents=True)
        store.path(name, version).write_bytes(data)
    corrupt = store.path(name, good + 1)
    errors = grounding_errors(bus, ns)
    before = service_pids(bus, ns)["grounding"]
    os.kill(before, signal.SIGKILL)
    wait_until(lambda: service_pids(bus, ns).get("grounding") not in (None, before), 60, message="grounding back")
    assert health_of(bus, ns, "grounding")["models"][name] == good
    wait_until(lambda: [e for e in errors if e.service == "grounding"], 10, message="the BusError")
    (error,) = [e for e in errors if e.service == "grounding"]
    assert f"{name} v{good + 1} on disk" in error.error and "previous valid version" in error.error
    assert store.versions(name)[-1] == good and not corrupt.parent.exists()
    assert any(p.name.startswith(f"{name}.{good + 1}.") for p in (store.root / ".quarantine").iterdir())
    outcome, = run_dialogs(deployment, 1, "after-corrupt", first=33)
    assert service_pids(bus, ns).get("grounding") not in (None, before)
    assert running_supervisor(ns)["children"]["grounding"]["restarts"] >= 1


def test_live_swap_loses_and_duplicates_no_turn(deployment):
    from services.runtime.swap import swap
    ns = deployment["settings"].ns
    observer, swapper = deployment["bus_as"]("recorder"), deployment["bus_as"]("swap")  # who may see / hand off
    seen: dict[tuple, int] = {}
    publishers = set()

    def count(key, payload):
        envelope = decode_envelope(payload)
        turn = (envelope.message.state.session, envelope.message.state.turn, key.rsplit("/", 1)[1])
        seen[turn] = seen.get(turn, 0) + 1
        publishers.add(envelope.source)
    undeclare = [observer.subscribe(f"opal/{ns}/dialog/*/{stage}", count) for stage in ("grounding", "system")]
    results, failures, done = [], [], threading.Event()

    def keep_talking(worker: int):  # dialogs before, during and after the swap
        index = 0
        while not done.is_set():
            try:
                results.extend(run_dialogs(deployment, 1, f"swap{worker}-{index}-", first=20 + index % 10))
            except Exception:
                failures.append(traceback.format_exc())
                return
            index += 1
    workers = [threading.Thread(target=keep_talking, args=(i,)) for i in range(4)]
    old = service_pids(swapper, ns)["grounding"]
    for worker in workers:
        worker.start()
    time.sleep(0.3)
    result = swap(swapper, ns, "grounding", margin_s=0.5)
    time.sleep(0.5)
    done.set()
    for worker in workers:
        worker.join(timeout=120)
    for stop in undeclare:
        stop()
    assert not failures
    assert len(results) >= 8 and all(o.state.asked for o in results)
    assert result["old"]["pid"] == old and result["new"]["pid"] == service_pids(swapper, ns)["grounding"] != old
    assert process_gone(old)
    assert all(count == 1 for count in seen.values()), {k: v for k, v in seen.items() if v > 1}
    assert len({p for p in publishers if p.startswith("grounding/")}) == 2, "both instances took turns"
    assert running_supervisor(ns)["children"]["grounding"]["pid"] == result["new"]["pid"]


def test_a_live_swap_of_the_trainer_switches_the_deployment_to_the_embedding_backend(deployment):
    """`opal swap trainer --new-args "--grounding-backend embedding"`: the next versions are joint
    embeddings (chapter 8) and grounding, left running, loads and uses them."""
    import msgpack
    import numpy as np
    settings = deployment["settings"]
    bus, ns = deployment["bus"], settings.ns
    swapped = subprocess.run([sys.executable, "-m", "services.cli", "swap", "trainer", "--ns", ns, "--endpoint",
                              settings.endpoint, "--new-args", "--grounding-backend embedding", "--json"],
                             capture_output=True, text=True, timeout=180)
    assert swapped.returncode == 0, swapped.stdout + swapped.stderr
    announced = []
    undeclare = bus.subscribe(f"opal/{ns}/models/**", lambda key, payload: announced.append(decode(payload)))
    outcomes = run_dialogs(deployment, 2, "embedding", first=40)
    wait_until(lambda: announced, 60, message="a version from the swapped trainer")
    undeclare()
    latest = max(announced, key=lambda m: m.version)
    with np.load(latest.path, allow_pickle=False) as data:
        assert "embedding.f.weight" in data.files and "image_index.index" in data.files  # an EmbeddingBank

    def grounding_uses_it() -> bool:
        (instance,) = live_services(bus, ns)["grounding"]
        health = msgpack.unpackb(bus.query(f"opal/{ns}/health/grounding/{instance}")[0][1])
        return health["models"].get(latest.name, 0) >= latest.version and health["errors"] == 0
    wait_until(grounding_uses_it, 60, message="grounding on the embedding version, without errors")
    assert all(o.state.asked for o in outcomes)
    new_trainer = json.loads(swapped.stdout)["new"]["pid"]
    command = Path(f"/proc/{new_trainer}/cmdline").read_bytes().split(b"\0")
    assert command[-4:] == [b"--standby", b"--grounding-backend", b"embedding", b""]  # the later option wins


def test_down_stops_every_process(deployment):
    settings = deployment["settings"]
    pids = service_pids(deployment["bus"], settings.ns)
    supervisor = running_supervisor(settings.ns)["pid"]
    assert stop_supervisor(settings.ns)
    for pid in [*pids.values(), supervisor]:
        wait_until(lambda: process_gone(pid), 10, message=f"process {pid} gone")
    assert running_supervisor(settings.ns) is None


def test_services_exit_when_their_supervisor_is_killed(tmp_path, opal_home):
    settings = Settings(ns=f"orphan{os.getpid()}", endpoint=f"tcp/127.0.0.1:{free_port()}", run_dir=tmp_path / "run",
                        cache_dir=tmp_path / "cache", n_objects=N_OBJECTS, extractor="handcrafted")
    up = subprocess.run([sys.executable, "-m", "services.cli", "up", *settings.to_argv(), "--services", "nlu,policy"],
                        capture_output=True, text=True, timeout=180)
    assert up.returncode == 0, up.stderr
    registry = running_supervisor(settings.ns)
    children = {name: child["pid"] for name, child in registry["children"].items()}
    assert set(children) == {"router", "nlu", "policy"}
    os.kill(registry["pid"], signal.SIGKILL)
    for name in ("router", "nlu", "policy"):  # --exit-with-parent: nothing is left running without its supervisor
        wait_until(lambda: process_gone(children[name]), 15, message=f"{name} gone")
    assert stop_supervisor(settings.ns) == [], "nothing was left to stop"
    assert running_supervisor(settings.ns) is None
