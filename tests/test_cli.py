"""The `opal` command on a shared machine, as real processes: deployments isolated by default (an
endpoint of their own, found from the registry), one supervisor per namespace, Ctrl-C leaving nothing
behind, fast one-line failures without services, quiet pipes, readable logs, per-subcommand help."""
from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.writer import Writer

from services.progress import progress_bar
from tests.conftest import free_port, wait_until

SMALL = ["--n-objects", "240", "--extractor", "handcrafted"]


def opal(env: dict, cwd: Path, *argv, timeout: float = 200) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *map(str, argv)], capture_output=True, text=True,
                          env=env, cwd=cwd, timeout=timeout)


def assert_clean(stderr: str) -> None:
    assert "Traceback" not in stderr and ".rs:" not in stderr, stderr


def processes_of(ns: str) -> list[int]:
    """Live (not zombie) processes whose command line names the namespace."""
    found = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            cmdline = (proc / "cmdline").read_bytes().split(b"\0")
            state = (proc / "status").read_text().split("State:")[1].split()[0]
        except (OSError, IndexError):
            continue
        if ns.encode() in cmdline and state != "Z":
            found.append(int(proc.name))
    return found


@pytest.fixture
def home(tmp_path):
    """An OPAL_HOME and a working directory of this test's own (the default run dirs land there)."""
    env = {**os.environ, "OPAL_HOME": str(tmp_path / "home")}
    env.pop("OPAL_NS", None)
    return env, tmp_path


@pytest.fixture(scope="module")
def two(tmp_path_factory):
    """Two deployments started like a person would, neither naming an endpoint."""
    root = tmp_path_factory.mktemp("two")
    env = {**os.environ, "OPAL_HOME": str(root / "home")}
    names = [f"a{os.getpid()}", f"b{os.getpid()}"]
    try:
        for ns in names:
            up = opal(env, root, "up", "--ns", ns, "--only", "nlu,policy", "--run-dir", root / ns,
                      "--cache-dir", root / "cache", *SMALL)
            assert up.returncode == 0, up.stdout + up.stderr
        yield env, root, names
    finally:
        for ns in names:
            opal(env, root, "down", "--ns", ns, timeout=60)


def test_each_deployment_gets_its_own_endpoint_and_ls_lists_them(two):
    env, root, names = two
    listed = opal(env, root, "ls", "--json")
    assert listed.returncode == 0, listed.stderr
    rows = {row["ns"]: row for row in json.loads(listed.stdout)["deployments"]}
    assert set(rows) == set(names)
    assert rows[names[0]]["endpoint"] != rows[names[1]]["endpoint"]
    for ns in names:
        assert rows[ns]["endpoint"].startswith("tcp/127.0.0.1:")
        assert rows[ns]["services"] == ["nlu", "policy"] and rows[ns]["run_dir"] == str(root / ns)
        registry = json.loads((root / "home" / "supervisors" / f"{ns}.json").read_text())
        assert registry["endpoint"] == rows[ns]["endpoint"]
    table = opal(env, root, "ls")
    assert all(ns in table.stdout for ns in names) and rows[names[0]]["endpoint"] in table.stdout


def test_a_closed_pipe_ends_status_without_a_traceback(two):
    env, root, names = two
    status = subprocess.Popen([sys.executable, "-m", "services.cli", "status", "--ns", names[0]], env=env, cwd=root,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    status.stdout.close()  # `opal status | head` whose head has already left
    _, stderr = status.communicate(timeout=60)
    assert status.returncode != 0 and stderr == ""


def test_the_demo_does_not_use_a_running_namespace_unless_attached(two):
    env, root, names = two
    refused = opal(env, root, "demo", "--quick", "--ns", names[0], *SMALL, timeout=60)
    assert refused.returncode == 2 and f"--attach {names[0]}" in refused.stderr
    assert_clean(refused.stderr)
    missing = opal(env, root, "demo", "--quick", "--attach", "nobody", timeout=60)
    assert missing.returncode == 2 and "no opal services in namespace 'nobody'" in missing.stderr


def test_one_deployment_going_down_leaves_the_other_running(two):
    env, root, names = two
    first = json.loads((root / "home" / "supervisors" / f"{names[0]}.json").read_text())
    pids = [first["pid"], *(child["pid"] for child in first["children"].values())]
    down = opal(env, root, "down", "--ns", names[0], timeout=60)
    assert down.returncode == 0 and "stopped" in down.stdout
    assert not [pid for pid in pids if pid in processes_of(names[0])], "down stops everything it reports"
    status = opal(env, root, "status", "--ns", names[1], "--json", timeout=60)
    assert status.returncode == 0, status.stderr
    assert sorted(row["service"] for row in json.loads(status.stdout)["services"]) == ["nlu", "policy"]


def test_no_services_names_the_namespaces_running_here_and_a_refused_one_is_not_told_to_start(two):
    env, root, names = two
    running = sorted(row["ns"] for row in json.loads(opal(env, root, "ls", "--json").stdout)["deployments"])
    assert names[1] in running  # the first may have gone down in an earlier test of the module
    other = opal(env, root, "status", "--ns", "nobody", timeout=60)
    assert other.returncode == 1 and "opal up --ns nobody" in other.stderr
    assert f"running here: {', '.join(running)} (choose one with --ns)" in other.stderr
    refused = opal({**env, "OPAL_CREDENTIALS": "none"}, root, "status", "--ns", names[1], timeout=60)
    assert refused.returncode == 1 and "refused this client" in refused.stderr, refused.stderr
    assert "yet its supervisor runs" in refused.stderr and "opal up" not in refused.stderr
    assert_clean(refused.stderr)


@pytest.mark.parametrize("ns", ["a/b", "my ns", "x*", ""])
def test_a_namespace_that_is_no_key_chunk_is_refused_before_anything_is_made(home, ns):
    env, cwd = home
    done = opal(env, cwd, "up", "--ns", ns, timeout=60)
    assert done.returncode == 2 and f"argument --ns: {ns!r} is not a namespace" in done.stderr, done.stderr
    assert_clean(done.stderr)
    assert not (cwd / "runs").exists() and not list((Path(env["OPAL_HOME"]) / "supervisors").glob("*"))
    from_env = opal({**env, "OPAL_NS": ns}, cwd, "status", timeout=60)
    assert from_env.returncode == 2 and "is not a namespace" in from_env.stderr


def test_two_ups_a_second_apart_start_one_supervisor(home):
    env, cwd = home
    ns = f"twice{os.getpid()}"
    argv = [sys.executable, "-m", "services.cli", "up", "--ns", ns, "--only", "nlu", "--cache-dir", cwd / "cache",
            *SMALL]
    first = subprocess.Popen(list(map(str, argv)), env=env, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
    try:
        time.sleep(1.0)
        second = opal(env, cwd, *argv[3:])
        out, err = first.communicate(timeout=200)
        assert first.returncode == 0 and second.returncode == 0, out + err + second.stdout + second.stderr
        assert f"ns {ns} up" in out and f"ns {ns} is already up" in second.stdout
        supervisors = [pid for pid in processes_of(ns)
                       if b"services.runtime.supervisor" in Path(f"/proc/{pid}/cmdline").read_bytes()]
        assert len(supervisors) == 1
    finally:
        down = opal(env, cwd, "down", "--ns", ns, timeout=60)
    assert down.returncode == 0 and "supervisor" in down.stdout
    assert processes_of(ns) == []
    again = opal(env, cwd, "down", "--ns", ns, timeout=60)
    assert again.returncode == 0 and f"nothing to stop in ns {ns}" in again.stdout


@pytest.mark.parametrize("argv", [["chat"], ["web", "--port", "0"], ["swap", "nlu"], ["status"]])
def test_without_services_a_command_fails_at_once_with_one_line_and_a_hint(home, argv):
    env, cwd = home
    started = time.monotonic()
    opal(env, cwd, "status", "--help", timeout=60)  # what starting opal costs on this machine now
    startup = time.monotonic() - started
    for where in ([], ["--endpoint", f"tcp/127.0.0.1:{free_port()}"]):  # nothing registered; nothing listening
        started = time.monotonic()
        done = opal(env, cwd, *argv, "--ns", "nobody", *where, timeout=60)
        elapsed = time.monotonic() - started
        assert done.returncode != 0 and elapsed < 2 * startup + 3.0, (elapsed, startup, done.stderr)  # no waiting
        assert done.stderr.strip().count("\n") == 0, done.stderr
        assert "no opal services in namespace 'nobody'" in done.stderr and "opal up --ns nobody" in done.stderr
        assert_clean(done.stderr)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])  # Ctrl-C; kill or timeout
def test_a_signal_stops_a_demo_and_everything_it_started(home, signum):
    env, cwd = home
    demo = subprocess.Popen([sys.executable, "-m", "services.cli", "demo", "--quick", "--cache-dir", str(cwd / "cache"),
                             *SMALL], env=env, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ns = None
    try:
        first = demo.stderr.readline()  # "ns demo-<time>; log, models, labels and results in runs/<time>"
        ns = first.split(";")[0].removeprefix("ns ")
        assert ns.startswith("demo-"), first
        lines = [first]
        while not any(line.startswith("services live:") for line in lines):  # then the dialogs run
            lines.append(demo.stderr.readline())
            assert lines[-1], "".join(lines)
        endpoint = json.loads((cwd / "home" / "supervisors" / f"{ns}.json").read_text())["endpoint"]
        assert len(processes_of(ns)) >= 7 and len(processes_of(endpoint)) >= 8  # supervisor, six services; and router
        time.sleep(1.0)
        demo.send_signal(signum)
        _, rest = demo.communicate(timeout=120)
    except BaseException:
        demo.kill()
        if ns:  # a failed or killed demo may not have stopped its deployment: leave none to the next tests
            opal(env, cwd, "down", "--ns", ns, timeout=60)
        raise
    stderr = "".join(lines) + rest
    assert demo.returncode == 130 and "interrupted" in stderr
    assert_clean(stderr)
    assert processes_of(ns) == [] and processes_of(endpoint) == []
    assert not (cwd / "home" / "supervisors" / f"{ns}.json").exists()
    listed = opal(env, cwd, "ls", "--json", timeout=60)
    assert json.loads(listed.stdout) == {"deployments": []}


def test_log_info_prints_utc_times_and_refuses_what_is_not_mcap(home, tmp_path):
    env, cwd = home
    log = tmp_path / "one.mcap"
    t0 = 1_765_000_000_123_000_000  # 2025-12-06T05:46:40.123Z
    with open(log, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="", library="test")
        channel = writer.register_channel("Label", "json", 0)
        for i in range(2):
            writer.add_message(channel, log_time=t0 + i * 1_500_000_000, publish_time=t0, data=b"{}")
        writer.finish()
    info = opal(env, cwd, "log", "info", log, timeout=60)
    assert info.returncode == 0, info.stderr
    assert "2025-12-06T05:46:40.123Z .. 2025-12-06T05:46:41.623Z (1.500 s)" in info.stdout
    readme, empty = Path(__file__).resolve().parents[1] / "README.md", tmp_path / "empty"
    empty.mkdir()
    for path, why in ((readme, "is not an MCAP file"), (empty, "no MCAP files in")):
        refused = opal(env, cwd, "log", "info", path, timeout=60)
        assert refused.returncode == 2 and why in refused.stderr
        assert refused.stderr.count("\n") == 1 and refused.stdout == ""


def test_each_subcommand_lists_only_the_options_it_uses(home):
    env, cwd = home
    helps = {name: opal(env, cwd, name, "--help", timeout=60).stdout for name in ("up", "status", "chat", "web", "parse")}
    assert all(option in helps["up"] for option in ("--train-schedule", "--log-max-mb", "--world", "--endpoint"))
    for name in ("status", "chat", "web", "parse"):
        assert "--train-schedule" not in helps[name] and "--log-max-mb" not in helps[name], name
    assert "--world" not in helps["status"] and "--endpoint" not in helps["parse"]
    experiments = ("oal-policy", "hierarchical", "commands", "embedding-clarify")
    helps.update({name: opal(env, cwd, "experiment", name, "--help", timeout=60).stdout for name in experiments})
    for name in experiments:  # an experiment sets its trainer's schedule itself
        assert "--world" in helps[name] and "--train-schedule" not in helps[name], name
    assert "--grounding-backend" in helps["oal-policy"] and "--grounding-backend" not in helps["hierarchical"]
    assert "--office" in helps["commands"] and "--office" not in helps["oal-policy"]
    assert "--endpoint" not in helps["embedding-clarify"] and "--log-max-mb" not in helps["embedding-clarify"]


def test_progress_off_a_terminal_is_one_line_per_phase_and_one_a_minute_in_long_ones(monkeypatch):
    out = io.StringIO()
    with progress_bar(total=40, desc="features", unit="img", file=out) as bar:
        for _ in range(4):
            bar.update(10)
    for _ in progress_bar(range(3), desc="dialogs", unit="dialog", file=out):
        pass
    lines = out.getvalue().splitlines()
    assert len(lines) == 2 and "\r" not in out.getvalue()
    assert lines[0].startswith("features: 40 img in ") and lines[1].startswith("dialogs: 3 dialog in ")
    monkeypatch.setattr("services.progress.HEARTBEAT_S", 0.0)  # every update is "a minute later"
    with progress_bar(total=2, desc="services live", unit="services", file=out) as bar:
        bar.update(1)
    assert out.getvalue().splitlines()[2].startswith("services live: 1/2 services after ")


def test_replay_into_a_live_namespace_is_refused_unless_marked_and_then_not_answered(home):
    from schemas.codec import encode
    from schemas.messages import DialogState, UserTurn
    from services.recorder.mcap_log import McapLog
    env, cwd = home
    ns = f"live{os.getpid()}"
    log = McapLog(cwd / "old")
    for i in range(30):
        turn = UserTurn(state=DialogState(f"old{i}", "baseline-x", 1, True, [1, 2, 3, 4], [5, 6, 7, 8]), text="a red mug")
        log.write(turn.key("rec"), encode(turn), log_time_ns=1_700_000_000_000_000_000 + i)
    log.close()
    up = opal(env, cwd, "up", "--ns", ns, "--only", "recorder,nlu", "--cache-dir", cwd / "cache", *SMALL)
    assert up.returncode == 0, up.stdout + up.stderr

    def health(service: str) -> dict:
        rows = json.loads(opal(env, cwd, "status", "--ns", ns, "--json", timeout=60).stdout)["services"]
        return next(row for row in rows if row["service"] == service)
    try:
        refused = opal(env, cwd, "replay", "play", cwd / "old", "--max-speed", "--ns", ns, timeout=60)
        assert refused.returncode == 2 and "--into-live" in refused.stderr and refused.stderr.count("\n") == 1
        assert_clean(refused.stderr)
        before = health("recorder")["recorded"]
        played = opal(env, cwd, "replay", "play", cwd / "old", "--max-speed", "--ns", ns, "--into-live", timeout=60)
        assert played.returncode == 0 and "published 30 messages" in played.stdout, played.stdout + played.stderr
        wait_until(lambda: health("nlu")["replayed"] == 30, timeout=20, message="nlu saw every replayed turn")
        time.sleep(1.0)  # what nlu would have answered has had time to arrive
        assert health("recorder")["recorded"] - before == 30  # the turns, marked; no Understanding came of them
        assert health("nlu")["handled"] == 0
    finally:
        opal(env, cwd, "down", "--ns", ns, timeout=60)


def test_a_demo_whose_trainer_stalls_gives_up_writing_what_finished_marked_incomplete(home):
    env, cwd = home
    demo = subprocess.Popen([sys.executable, "-m", "services.cli", "demo", "--rounds", "2", "--dialogs", "20",
                             "--trainer-timeout", "4", "--run-dir", str(cwd / "run"), "--cache-dir", str(cwd / "cache"),
                             *SMALL], env=env, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    trainer = None
    try:
        lines = [demo.stderr.readline()]
        ns = lines[0].split(";")[0].removeprefix("ns ")
        while not any(line.startswith("services live:") for line in lines):
            lines.append(demo.stderr.readline())
            assert lines[-1], "".join(lines)
        trainer = json.loads((cwd / "home" / "supervisors" / f"{ns}.json").read_text())["children"]["trainer"]["pid"]
        os.kill(trainer, signal.SIGSTOP)  # stalled, not dead: the supervisor sees nothing wrong
        out, rest = demo.communicate(timeout=120)
    finally:
        if demo.poll() is None:
            demo.kill()
            if ns:  # a killed demo cannot stop its deployment: leave none behind for the next tests
                opal(env, cwd, "down", "--ns", ns, timeout=60)
    stderr = "".join(lines) + rest
    assert demo.returncode == 1, stderr
    assert_clean(stderr)
    assert stderr.strip().splitlines()[-1].startswith("opal demo: gave up (no trainer committed the labels of")
    results = json.loads((cwd / "run" / "results.json").read_text())
    finished = sum(row["dialogs"] for row in results["rows"])
    assert results["complete"] is False and "no trainer committed" in results["gave_up"]
    assert 2 <= finished < 80  # each agent's first dialog ended; its labels were never stored
    assert len(results["unstored_label_sessions"]) >= 2 and "INCOMPLETE" in out
    assert processes_of(ns) == []  # the stopped trainer too


def test_a_second_supervisor_of_a_namespace_or_run_dir_exits_with_one_line(two):
    env, root, names = two
    registry = json.loads((root / "home" / "supervisors" / f"{names[1]}.json").read_text())
    twin = subprocess.run([sys.executable, "-m", "services.runtime.supervisor", *registry["settings"],
                           "--services", "nlu"], env=env, cwd=root, capture_output=True, text=True, timeout=60)
    assert twin.returncode == 2 and twin.stdout == ""
    assert twin.stderr == f"opal-supervisor: ns {names[1]} already has a supervisor (pid {registry['pid']}; lock " \
                          f"{root / 'home' / 'supervisors' / (names[1] + '.supervisor.lock')})\n"
    elsewhere = {**env, "OPAL_HOME": str(root / "another-home")}  # its registry knows nothing of the others
    up = opal(elsewhere, root, "up", "--ns", "other", "--only", "nlu", "--run-dir", root / names[1],
              "--cache-dir", root / "cache", *SMALL)
    assert up.returncode == 2 and f"run dir {root / names[1]} already has a supervisor (pid {registry['pid']}" \
        in up.stderr, up.stderr
    assert up.stderr.strip().splitlines()[-1].startswith("opal up: run dir") and "Traceback" not in up.stderr
    rows = json.loads(opal(env, root, "ls", "--json").stdout)["deployments"]
    assert [row["services"] for row in rows if row["ns"] == names[1]] == [["nlu", "policy"]]  # untouched


def test_a_namespace_is_refused_another_namespaces_router_and_down_honours_opal_ns(home):
    """Each namespace has its own router (its ACL and credentials admit that namespace only)."""
    env, cwd = home
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    first, second = f"first{os.getpid()}", f"second{os.getpid()}"
    try:
        up = opal(env, cwd, "up", "--ns", first, "--only", "nlu", "--endpoint", endpoint, "--cache-dir", cwd / "cache",
                  *SMALL)
        assert up.returncode == 0, up.stdout + up.stderr
        refused = opal(env, cwd, "up", "--ns", second, "--only", "nlu", "--endpoint", endpoint,
                       "--cache-dir", cwd / "cache", *SMALL)
        assert refused.returncode == 2 and "Traceback" not in refused.stderr
        assert f"{endpoint} is the router of ns {first}" in refused.stderr
        assert processes_of(second) == []
        status = opal(env, cwd, "status", "--ns", first, "--json", timeout=60)  # the first is untouched
        assert status.returncode == 0 and [row["service"] for row in json.loads(status.stdout)["services"]] == ["nlu"]
        last = opal({**env, "OPAL_NS": first}, cwd, "down", timeout=60)  # OPAL_NS, as up and status honour it
        assert last.returncode == 0 and f"ns {first}: stopped" in last.stdout
        assert processes_of(first) == [] and processes_of(endpoint.rsplit(":", 1)[1]) == []
    finally:
        for ns in (first, second):
            opal(env, cwd, "down", "--ns", ns, timeout=60)
