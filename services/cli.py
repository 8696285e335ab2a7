"""The `opal` command."""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import sys
from pathlib import Path

from services.gateway.limits import MAX_CONNECTIONS as MAX_WEB_CONNECTIONS, MAX_SESSIONS as MAX_WEB_SESSIONS
from services.runtime.registry import SERVICE_CLASSES, SERVICES, service_class
from services.runtime.settings import DEPLOYMENT, Settings, namespace
from services.runtime.profile import ProfileError, add_profile_option, apply_profile, profile_in
from services.worlds.specs import FEATURES_ONLY, extractor_spec, parse_world, world_spec

WORLD_ELSEWHERE = ("for services on other hosts; a deployment of this machine is read from its registry "
                   "($OPAL_HOME/supervisors/<ns>.json)")
# The settings an experiment takes: its world, its run dir, and for --bus the deployment it starts and its
# recorder; the trainer's schedule (barrier) and C(p) are the experiment's to set, not options.
EXPERIMENT = (*DEPLOYMENT, "run_dir", "world", "recorder")
# services.simulator.experiments.commands.AGENTS, named here so that `opal --help` imports no science stack
COMMAND_AGENTS = ("initial", "parser", "dialog", "full", "batchwise", "batchwise-top1")


def cmd_run(args) -> int:
    from services.runtime.service import run_service
    run_service(service_class(args.service), args.rest)
    return 0


def _add_bus_arguments(parser: argparse.ArgumentParser, bus_help: str) -> None:
    """An experiment's --bus and the options that go with it."""
    parser.add_argument("--bus", action="store_true", help=bus_help)
    parser.add_argument("--concurrency", type=int, default=8, help="--bus: dialogs of a batch run at once (default: 8)")
    parser.add_argument("--timeout", type=float, default=180.0, help="--bus: seconds to wait for the services")
    parser.add_argument("--trainer-timeout", type=float, default=600.0,
                        help="--bus: seconds a stalled trainer is waited for (saying so every 10 s) before the "
                             "experiment gives up and writes results.json with the batches that finished, marked "
                             "incomplete (default: 600)")


def _service_list(text: str) -> tuple[str, ...]:
    names = tuple(n for n in text.split(",") if n)
    unknown = [n for n in names if n not in SERVICE_CLASSES]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown services {unknown}; choose from {', '.join(SERVICES)}")
    return names


def cmd_up(args) -> int:
    from services.runtime.deployment import edge_settings, start
    from services.runtime.launch import running_supervisor, starting_lock
    from services.worlds.context import cache_features
    settings = edge_settings(args)
    with starting_lock(settings.ns):
        running = running_supervisor(settings.ns)
        if running:
            print(f"ns {settings.ns} is already up (supervisor pid {running['pid']}, {running.get('endpoint')})")
            return 0
        pid, bus, live = start(settings, args.timeout, args.services, warm=cache_features)
        bus.close()  # the deployment runs on without this command
    print(f"ns {settings.ns} up: supervisor pid {pid}; endpoint {settings.endpoint}; run dir {settings.run_dir}")
    for name, instances in sorted(live.items()):
        print(f"  {name:15s} {', '.join(instances)}")
    return 0


def service_state(row: dict) -> str:
    """What an instance is doing, from its health: a Handoff it waits to confirm (`opal swap`, or a
    forged one it drops after its timeout), a standby, a recorder paused on a full disk, or live."""
    if row.get("handoff_pending"):
        return "handoff pending"
    if row.get("standby"):
        return "standby"
    if row.get("paused"):
        return "paused (disk)"
    return "no answer" if row.get("pid") is None else "live"


def cmd_status(args) -> int:
    from services.runtime.deployment import NoServices, health, reach, registry_settings
    try:
        settings = registry_settings(args)
        with reach(settings) as bus:
            rows, missing = health(bus, settings.ns), None
    except NoServices as exc:
        rows, missing = [], exc
    if not rows:
        print(missing or NoServices(args.ns), file=sys.stderr)
    if args.json:
        print(json.dumps({"services": rows}))
    elif rows:
        print(f"{'service':15s} {'instance':24s} {'pid':>7s} {'state':15s} {'uptime_s':>9s} {'handled':>8s} "
              f"{'errors':>6s}  models")
        for row in rows:
            models = ", ".join(f"{k}@{v}" for k, v in row["models"].items()) or "-"
            print(f"{row['service']:15s} {row['instance']:24s} {row['pid'] or '?':>7} {service_state(row):15s} "
                  f"{row['uptime_s'] or 0:>9.1f} {row.get('handled', 0):>8} {row.get('errors', 0):>6}  {models}")
    return 0 if rows else 1


def cmd_down(args) -> int:
    from services.runtime.launch import stop_supervisor
    stopped = stop_supervisor(args.ns, timeout=args.timeout)
    print(f"ns {args.ns}: stopped {', '.join(stopped)}" if stopped else f"nothing to stop in ns {args.ns}")
    return 0


def cmd_ls(args) -> int:
    """The deployments of this machine's $OPAL_HOME whose supervisor is alive."""
    from services.runtime.launch import running_deployments
    from services.runtime.supervisor import pid_alive
    rows = [{"ns": state["ns"], "endpoint": state.get("endpoint"), "run_dir": state["run_dir"], "pid": state["pid"],
             "services": sorted(name for name, child in state["children"].items()
                                if name != "router" and child["pid"] and pid_alive(child["pid"]))}
            for state in running_deployments()]
    if args.json:
        print(json.dumps({"deployments": rows}))
        return 0
    if not rows:
        print("no opal deployments running (start one with `opal up --ns NAME`)", file=sys.stderr)
        return 0
    print(f"{'ns':16s} {'endpoint':22s} {'services':>8s}  run dir")
    for row in rows:
        print(f"{row['ns']:16s} {row['endpoint'] or '-':22s} {len(row['services']):>8d}  {row['run_dir']}")
    return 0


def cmd_log_info(args) -> int:
    from replay.reader import log_info, not_logs
    problem = not_logs(args.files)
    if problem:
        print(f"opal log info: {problem}", file=sys.stderr)
        return 2
    info = log_info(args.files)
    if args.json:
        print(json.dumps({k: info[k] for k in ("messages", "channels", "start_ns", "end_ns")}))
        return 0
    print(f"{info['messages']} messages in {len(info['files'])} file(s)")
    if info["start_ns"] is not None:
        print(f"time range: {_utc(info['start_ns'])} .. {_utc(info['end_ns'])} "
              f"({(info['end_ns'] - info['start_ns']) / 1e9:.3f} s)")
    for topic, count in info["channels"].items():
        print(f"  {topic:16s} {count}")
    return 0


def _utc(ns: int) -> str:
    from datetime import datetime, timezone
    return datetime.fromtimestamp(ns / 1e9, timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def cmd_router(args) -> int:
    from services.runtime.router import main as router_main
    from services.runtime import credentials
    if args.run_dir and not (args.run_dir / credentials.CREDENTIALS).is_file():
        print(f"bus credentials: {credentials.generate(args.run_dir)} (copy it to every host's run dir)", file=sys.stderr)
    router_main([*(["--config", args.config] if args.config else []),
                 *(["--endpoint", args.endpoint] if args.endpoint else []), "--ns", args.ns,
                 *(["--run-dir", str(args.run_dir)] if args.run_dir else [])])
    return 0


def cmd_swap(args) -> int:
    from services.runtime.deployment import reach, registry_settings, wait_services
    from services.runtime.swap import SwapError, swap
    settings = registry_settings(args)
    try:
        with reach(settings, identity="swap") as bus:  # the only identity allowed to publish Handoffs
            wait_services(bus, settings, args.timeout, (args.service,))
            result = swap(bus, settings.ns, args.service, timeout=args.timeout, margin_s=args.margin_s,
                          args=tuple(shlex.split(args.new_args)))
    except SwapError as exc:
        print(f"opal swap: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{args.service}: {result['old']['instance']} (pid {result['old']['pid']}) -> "
              f"{result['new']['instance']} (pid {result['new']['pid']}), handoff at {result['handoff_at_ns']}")
    return 0


def cmd_worlds(args) -> int:
    """The worlds opal can run on, with their sizes (datasets only when a local copy is named)."""
    from services.worlds.context import WORLDS
    from services.worlds.datasets import DatasetError, IMaterialistWorld, VisualGenomeWorld
    rows = []
    for name, world_class in WORLDS.items():
        world = world_class(seed=0)  # each world's default size
        rows.append({"world": name, "objects": world.n_objects, "predicates": len(world.attributes),
                     "source": "generated" if name == "tabletop" else "Noto colour emoji + CLDR names"})
    for name, loader, directory in (("visual-genome", VisualGenomeWorld, args.visual_genome),
                                    ("imaterialist", IMaterialistWorld, args.imaterialist)):
        if directory is None:
            rows.append({"world": name, "objects": None, "predicates": None,
                         "source": f"a local copy (--{name} DIR)"})
            continue
        try:
            world = loader(directory)
        except DatasetError as exc:
            print(f"opal worlds: {name}: {exc}", file=sys.stderr)
            return 2
        rows.append({"world": name, "objects": world.n_objects, "predicates": len(world.attributes),
                     "source": str(directory)})
    if args.json:
        print(json.dumps({"worlds": rows}))
        return 0
    for row in rows:
        size = f"{row['objects']} objects, {row['predicates']} predicates" if row["objects"] is not None else "-"
        print(f"{row['world']:14s} {size:36s} {row['source']}")
    return 0


def cmd_experiment(args) -> int:
    from services.simulator.experiments.oal_policy import run_cli
    return run_cli(args)


def cmd_experiment_hierarchical(args) -> int:
    if args.setup == "human-study" and not args.bus:  # chapter 7: its protocols over seeds
        from services.simulator.experiments.human_study import run_cli
    else:
        from services.simulator.experiments.hierarchical import run_cli
    return run_cli(args)


def cmd_experiment_embedding_clarify(args) -> int:
    from services.simulator.experiments.embedding_clarify import run_cli
    return run_cli(args)


def cmd_experiment_commands(args) -> int:
    from services.simulator.experiments.commands import run_cli
    return run_cli(args)


def cmd_parse(args) -> int:
    """The beam of the current parser (the trainer's latest for --agent, else the seed one)."""
    from services.skills.commands.knowledge_base import KnowledgeBase
    from services.skills.commands.command_parser import beam_json, current_parser
    from services.runtime.deployment import edge_settings
    settings = edge_settings(args)
    world, speaker = _office_and_user(settings, args.user, "parse")
    if world is None:
        return 2
    parser, version = current_parser(world, settings.run_dir / "models", args.agent,
                                     lambda error: print(f"opal parse: {error}", file=sys.stderr))
    result = beam_json(parser.parse(args.text, args.beam), KnowledgeBase(world), speaker)
    if args.json:
        print(json.dumps(result, ensure_ascii=False))
        return 0
    print(f"parser: {'seed-initialised' if version == 0 else f'{args.agent}.parser v{version}'}")
    if not result["beam"]:
        print("no parse")
    for row in result["beam"]:
        grounded = (f"{row['action']}({', '.join(f'{k}={v}' for k, v in row['args'].items())})" if row["action"]
                    else row.get("grounding", "does not ground"))
        print(f"{row['score']:.3f}  {row['category']:3s} {row['logical_form']}  ->  {grounded}")
    return 0


def object_ids(text: str) -> list[int]:
    """argparse's type for --objects: "3,17,42"."""
    try:
        return [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--objects {text!r}: expected object ids separated by commas, "
                                         "e.g. 3,17,42") from None


def ground_offline(settings, request):
    """The GroundReply of the latest "<agent>.classifiers" in the run dir's model store."""
    from services.models.names import classifiers_model
    from services.models.store import ModelStore
    from services.skills.objects.embedding_bank import bank_loader
    from services.skills.objects.ground_api import rank_objects, refusal
    from services.worlds.context import world_and_features
    from services.worlds.text_encoder import TextEncoder
    world, features = world_and_features(settings, progress=True)
    name = classifiers_model(request.agent)
    found = ModelStore(settings.run_dir / "models").load_latest(
        name, bank_loader(TextEncoder(settings.cache_dir), features.shape),
        lambda error: print(f"opal ground: {error}", file=sys.stderr))
    if found is None:
        return refusal(request, f"no {name} in {settings.run_dir / 'models'} (--run-dir, --agent)")
    version, bank = found
    return rank_objects(request, bank, features, world.name_of, {name: version})


def print_ground_reply(reply, top: int) -> None:
    versions = ", ".join(f"{name} v{version}" for name, version in reply.model_versions.items())
    print(f"agent {reply.agent} ({versions})")
    print("predicates: " + ", ".join(f"{p.word} ({p.backend}, C={p.kappa:.2f})" for p in reply.predicates))
    header = "".join(f"{p.word[:8]:>9s}" for p in reply.predicates)
    print(f"{'rank':>4s} {'object':>6s} {'score':>6s}{header}  name")
    for rank, ranked in enumerate(reply.ranking[:top], 1):
        margins = "".join(f"{m:+9.2f}" for m in ranked.margins)
        print(f"{rank:4d} {ranked.object_id:6d} {ranked.score:6.2f}{margins}  {ranked.name}")
    if len(reply.ranking) > top:
        print(f"... {len(reply.ranking) - top} more (--top N)")


def cmd_ground(args) -> int:
    """Rank objects for a description with an agent's current classifiers: the running
    deployment's grounding service, or with --offline the latest models on disk."""
    from schemas.codec import DecodeError, decode, encode
    from schemas.messages import GroundReply, GroundRequest
    from services.runtime.deployment import edge_settings, reach, registry_settings
    from services.runtime.launch import running_supervisor
    request = GroundRequest(description=args.text, agent=args.agent, objects=args.objects or [])
    if args.offline:  # the deployment's world and run dir when it runs here, else the options'
        settings = registry_settings(args) if running_supervisor(args.ns) else edge_settings(args)
        reply = ground_offline(settings, request)
    else:
        settings = registry_settings(args)
        with reach(settings) as bus:
            replies = bus.query(request.key(settings.ns), encode(request), timeout=args.timeout)
        if not replies:
            raise RuntimeError(f"no grounding service of ns {settings.ns} answered within {args.timeout:g} s "
                               f"(see `opal status --ns {settings.ns}`; --offline uses the models on disk)")
        try:
            reply = decode(replies[0][1])
        except DecodeError as exc:
            raise RuntimeError(f"the grounding service's reply is not a GroundReply: {exc}") from None
        if not isinstance(reply, GroundReply):
            raise RuntimeError(f"the grounding service replied with a {type(reply).KIND}, not a GroundReply")
    if reply.error:
        print(f"opal ground: {reply.error}", file=sys.stderr)
        return 2
    if args.json:
        from schemas.codec import to_plain
        print(json.dumps(to_plain(reply), ensure_ascii=False))
    else:
        print_ground_reply(reply, args.top)
    return 0


def _office_and_user(settings, user: str | None, command: str):
    """The building and the person `--user` names (None: not given), or (None, None) after
    saying why not."""
    from services.skills.commands.ccg.lexicon import person_named
    from services.worlds.context import office_world
    from services.worlds.office import OfficeError
    try:
        world = office_world(settings)
    except OfficeError as exc:
        print(f"opal {command}: {exc}", file=sys.stderr)
        return None, None
    if user is None:
        return world, None
    speaker = person_named(world, user)
    if speaker is None:
        print(f"opal {command}: --user {user!r} is nobody of the building (one of: {', '.join(world.people)})",
              file=sys.stderr)
        return None, None
    return world, speaker


def cmd_chat(args) -> int:
    """A terminal chat over the running services (start them with `opal up`)."""
    from services.runtime.deployment import reach, registry_settings, wait_services
    settings = registry_settings(args)
    agent = args.agent or ("commands" if args.domain == "commands" else "inquisitive-chat")

    def read(prompt: str) -> str:
        print(prompt, end="", flush=True)
        line = sys.stdin.readline()
        if not line:
            raise EOFError
        return line

    def write(text: str) -> None:
        print(text, flush=True)
    with reach(settings) as bus:
        wait_services(bus, settings, args.timeout)  # before the imports: no services is said at once
        from services.gateway.terminal import chat_commands, chat_objects
        from services.runtime.client import DialogClient, DialogTimeout
        if args.domain == "commands":  # after the services answered: without them the chat fails at once
            world, speaker = _office_and_user(settings, args.user, "chat")
            if world is None:
                return 2
        client = DialogClient(bus, settings.ns)
        try:
            if args.domain == "commands":  # an executed goal goes to the executor, when one is live
                from services.runtime.actions import Actions
                actions = Actions(bus, settings.ns, args.executor_timeout)
                try:
                    finished = chat_commands(client, agent, args.policy, read, write, args.timeout, world, speaker,
                                             actions)
                finally:
                    actions.close()
            else:
                from services.worlds.context import world_and_features
                world, _ = world_and_features(settings)
                finished = chat_objects(client, world, agent, read, write, settings.seed, timeout=args.timeout)
        except DialogTimeout:
            print(f"opal chat: the services did not answer within {args.timeout:g} s — see `opal status --ns "
                  f"{settings.ns}`", file=sys.stderr)
            return 1
        finally:
            client.shutdown()
    print(f"bye ({finished} dialog{'s' if finished != 1 else ''} finished)", file=sys.stderr)
    return 0


def cmd_web(args) -> int:
    """The web gateway in the foreground, until Ctrl-C or SIGTERM (the services: `opal up`)."""
    import logging
    import signal
    import threading
    import time

    from services.runtime.deployment import reach, registry_settings, wait_services
    settings = registry_settings(args)
    if args.setup != "commands" and parse_world(settings.world)[0] in FEATURES_ONLY:
        print(f"opal web: --world {settings.world} has features but no images to show people; for a study with "
              "your own objects use --world images:DIR (a folder of them)", file=sys.stderr)
        return 2
    speaker = ""
    if args.user is not None:  # before the bus: a refused --user leaves no session open
        world, speaker = _office_and_user(settings, args.user, "web")
        if world is None:
            return 2
    bus = reach(settings, identity="gateway")
    try:  # before the imports and before serving pages that could only say the services are away
        wait_services(bus, settings, args.reply_timeout)
    except BaseException:
        bus.close()
        raise
    from services.gateway.service import GatewayError, GatewayService, WebSettings, escape_log_controls
    logging.basicConfig(level=os.environ.get("OPAL_LOG", "INFO"), format="%(asctime)s gateway %(levelname)s %(message)s")
    escape_log_controls()
    web = WebSettings(host=args.host, port=args.port, setup=args.setup, view=args.view, agent=args.agent or "",
                      reply_timeout=args.reply_timeout, pretrain_epochs=args.pretrain_epochs,
                      admin_token=args.admin_token or "", session_timeout=args.session_timeout, user=speaker,
                      max_sessions=args.max_sessions, max_connections=args.max_connections,
                      allow_hosts=args.allow_host, behind_https=args.behind_https)
    stop = threading.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: stop.set())
    service = GatewayService(bus, settings, web)
    try:
        service.start()
        print(f"opal web: http://{args.host}:{args.port}/ ({args.setup}, {args.view}, agent {web.agent})", flush=True)
        for warning in web.warnings():
            print(f"opal web: warning: {warning}", file=sys.stderr, flush=True)
        if web.admin_token:
            print(f"opal web: admin page: http://{args.host}:{args.port}/admin?token={web.admin_token}", flush=True)
        getting_ready = not service.dialogs.ready
        if getting_ready:  # the pages say "getting ready" meanwhile; whoever started it should know too
            print(f"opal web: the trainer is pretraining agent {web.agent} for the study; the pages start once it "
                  f"is done", flush=True)
        started = time.monotonic()
        while not stop.wait(0.5):
            if getting_ready and service.dialogs.ready:
                getting_ready = False
                print(f"opal web: ready (agent {web.agent} pretrained in {time.monotonic() - started:.0f} s)",
                      flush=True)
    except GatewayError as exc:
        print(f"opal web: {exc}", file=sys.stderr)
        return 2
    finally:
        service.stop()
        bus.close()
    print("opal web: stopped", file=sys.stderr)  # Ctrl-C or SIGTERM: how a server is meant to end
    return 0


def cmd_demo(args) -> int:
    from services.simulator.demo import run_demo
    return run_demo(args)


def cmd_replay_play(args) -> int:
    import math
    from collections import Counter

    import time
    import uuid

    from replay.play import Receipts, format_summary, marker_key, merged_records, record_count_hint, run, schedule
    from replay.reader import log_files
    from services.progress import progress_bar
    from services.runtime.launch import live_services, running_supervisor
    from services.runtime.zenoh_bus import ZenohBus
    files = log_files(args.logs)  # a missing log fails before the bus is opened
    speed = math.inf if args.max_speed else args.speed
    if not speed > 0:
        print(f"opal replay play: --speed must be positive, got {args.speed}", file=sys.stderr)
        return 2
    published, skipped, undelivered = Counter(), Counter(), Counter()
    interrupted, unconfirmed = False, 0
    running = running_supervisor(args.ns)
    # into a deployment of this host: its own endpoint, from its registry
    endpoint = running["endpoint"] if running and args.config is None and args.endpoint is None else args.endpoint
    with ZenohBus(args.config, "client", endpoint, identity="replay") as bus:
        live = sorted(live_services(bus, args.ns))
        if (live or running) and not args.into_live:
            print(f"opal replay play: ns {args.ns} is live ({', '.join(live) or 'its supervisor runs'}): its services "
                  f"would answer the recorded dialogs again; replay into another --ns, or pass --into-live to mark "
                  f"the messages as replayed (its services then record them and do not answer)", file=sys.stderr)
            return 2
        records = progress_bar(merged_records(files), total=record_count_hint(files), desc="replay", unit="msg")
        # a second session receives the delivery markers: once the last is back, closing loses nothing
        with ZenohBus(args.config, "client", endpoint, identity="replay") as echo:
            receipts, markers = Receipts(), marker_key(args.ns, uuid.uuid4().hex[:16])
            echo.subscribe(markers, receipts.on_marker)
            give_up = time.monotonic() + args.wait_subscribers
            while not bus.has_subscribers(markers) and time.monotonic() < give_up:
                time.sleep(0.01)
            try:
                count = run(schedule(records, args.ns, speed, args.topics, args.start, args.end, published, skipped,
                                     mark=args.into_live), bus.publish, subscribed=bus.has_subscribers,
                            wait_s=args.wait_subscribers, undelivered=undelivered,
                            mark=lambda n: bus.publish(markers, str(n).encode()))
                unconfirmed = count - receipts.wait(count, args.confirm_timeout)
            except KeyboardInterrupt:
                interrupted = True
            records.close()
    print(format_summary(published, skipped, args.ns, undelivered, marked=args.into_live, unconfirmed=unconfirmed,
                         confirm_s=args.confirm_timeout) + ("\ninterrupted" if interrupted else ""))
    return 130 if interrupted else 1 if undelivered or unconfirmed else 0


def cmd_replay_train(args) -> int:
    from replay.train import format_table, train_logs
    result = train_logs(args.logs, out=args.out, seed=args.seed, progress=True, policy=args.policy, world=args.world,
                        n_objects=args.n_objects, extractor=args.extractor, world_seed=args.world_seed,
                        cache_dir=args.cache_dir)
    print(json.dumps({"hash": result["hash"], "models": result["models"]}) if args.json else format_table(result))
    return 0


def cmd_replay_export(args) -> int:
    from replay.export import export_logs, format_summary
    print(format_summary(export_logs(args.logs, args.out, progress=True), args.out))
    return 0


def cmd_replay_dialogs(args) -> int:
    from collections import Counter

    from replay.dialogs import transcripts
    from replay.play import classified, merged_records
    skipped = Counter()

    def messages():
        for item in classified(merged_records(args.logs), skipped):
            if item.message is None:
                skipped["opal.invalid"] += 1
            else:
                yield item.envelope  # with its publisher: which instance made each act
    blocks = transcripts(messages(), args.session, args.limit)
    for block in blocks:
        print(block, end="\n\n")
    print(f"{len(blocks)} dialog(s)" + "".join(f"; skipped {n} {kind} record(s)" for kind, n in sorted(skipped.items())))
    return 0


def cmd_study_export(args) -> int:
    from replay.play import classified, merged_records
    from replay.study import export, study_sessions
    try:
        sessions = study_sessions(item.message for item in classified(merged_records(args.logs)) if item.message)
    except FileNotFoundError as exc:
        print(f"opal study export: {exc}", file=sys.stderr)
        return 2
    paths = export(sessions, args.out)
    surveys = sum(1 for s in sessions if s["survey"])
    print(f"{len(sessions)} session(s), {surveys} survey(s): " + ", ".join(str(p) for p in paths.values()))
    return 0


def _terminated(signum, frame):
    """SIGTERM (`kill`, `timeout`) ends a command like Ctrl-C: through its finally blocks, which stop
    what it started (its supervisor is in a session of its own and would otherwise outlive it)."""
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    import signal
    signal.signal(signal.SIGTERM, _terminated)
    try:
        parser = build_parser()
        words = sys.argv[1:] if argv is None else list(argv)
        if (path := profile_in(words)) is not None:  # its settings become the command's defaults
            try:
                apply_profile(parser, words, path)
            except ProfileError as exc:
                print(f"opal: {exc}", file=sys.stderr)
                return 2
        args = parser.parse_args(words)
        from services.runtime.zenoh_bus import BusUnreachable
        from services.worlds.datasets import DatasetError
        try:
            code = args.func(args)
            sys.stdout.flush()  # here, where a closed pipe is caught, not at exit
            return code
        except (BusUnreachable, TimeoutError, FileNotFoundError, RuntimeError, DatasetError) as exc:
            print(f"opal {args.command}: {exc}", file=sys.stderr)
            return 2
    except KeyboardInterrupt:  # what the command started was stopped on the way out (finally blocks)
        print("opal: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `opal status | head`: the reader left; say nothing more to it
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


def _add_edge_arguments(parser: argparse.ArgumentParser) -> None:
    """`opal chat` and `opal web`: which deployment, and its world for services on other hosts."""
    Settings.add_arguments(parser, DEPLOYMENT)
    Settings.add_arguments(parser.add_argument_group("world", WORLD_ELSEWHERE), ("world", "office"))


def _rewards(text: str) -> tuple[float, float, float]:
    """"200,-100,-1" -> (200, -100, -1): a correct guess, a wrong one, a question."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"{text!r}: expected correct,wrong,per-question")
    return values


def _reward_grid(text: str) -> tuple[tuple[float, float, float], ...]:
    """"20,-20,-1;20,-20,-0.5" -> ((20, -20, -1), (20, -20, -0.5)): rewards to choose from."""
    return tuple(_rewards(triple) for triple in filter(None, text.split(";")))


def _numbers(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated numbers") from None


def _positive_int(text: str) -> int:
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number of at least 1, got {text!r}")
    return int(text)


def _add_deployment_commands(sub) -> None:
    """up, status, down, ls and run: a deployment's processes."""
    up = sub.add_parser("up", help="start every service as its own process under a supervisor")
    Settings.add_arguments(up)  # every group: the services get them all
    up.add_argument("--timeout", type=float, default=180.0, help="seconds to wait for all services to be live")
    _add_services_option(up)
    up.set_defaults(func=cmd_up)

    st = sub.add_parser("status", help="list live services (from liveliness) with their health")
    Settings.add_arguments(st, DEPLOYMENT)
    st.add_argument("--json", action="store_true", help="machine-readable output")
    st.set_defaults(func=cmd_status)

    down = sub.add_parser("down", help="stop the services of a namespace cleanly")
    Settings.add_arguments(down, ("ns",))
    down.add_argument("--timeout", type=float, default=30.0,
                      help="seconds the supervisor gets to stop its services before it is killed (default: 30)")
    down.set_defaults(func=cmd_down)

    ls = sub.add_parser("ls", help="list the deployments running on this machine (this $OPAL_HOME)")
    ls.add_argument("--json", action="store_true",
                    help='print {"deployments": [{"ns", "endpoint", "services", "run_dir", "pid"}]}')
    ls.set_defaults(func=cmd_ls)

    run = sub.add_parser("run", help="run one service in the foreground (what the supervisor starts)",
                         description="Run one service in the foreground; `opal run SERVICE --help` lists its options.")
    run.add_argument("service", choices=sorted(SERVICE_CLASSES))
    run.add_argument("rest", nargs=argparse.REMAINDER, help="service options (see opal run SERVICE --help)")
    run.set_defaults(func=cmd_run)


def _add_tool_commands(sub) -> None:
    """log, router, swap and worlds."""
    log = sub.add_parser("log", help="inspect MCAP logs")
    log_sub = log.add_subparsers(dest="log_command", required=True)
    info = log_sub.add_parser("info", help="messages per channel and time range")
    info.add_argument("files", nargs="+", help="MCAP files or directories of them")
    info.add_argument("--json", action="store_true")
    info.set_defaults(func=cmd_log_info)

    router = sub.add_parser("router", help="run a Zenoh router session in the foreground (multi-host hub)",
                            description="Run a Zenoh session in router mode; services on other hosts connect to it. "
                                        "In production, zenohd (the Rust router) can take its place.")
    router.add_argument("--config", default=None, help="zenoh json5 config, or a folder with router.json5")
    router.add_argument("--endpoint", default=None, help="listen endpoint replacing the config's")
    Settings.add_arguments(router, ("ns",),
                           ns={"help": "the namespace the router's access-control list admits (default: default)"})
    router.add_argument("--run-dir", type=Path, default=None,
                        help="turn user/password authentication on with this run dir's credentials.json "
                             "(generated if missing; copy it into the run dir of every host's services)")
    router.set_defaults(func=cmd_router)

    swap = sub.add_parser("swap", help="replace one service's instance live (make-before-break)")
    swap.add_argument("service", choices=sorted(SERVICE_CLASSES))
    Settings.add_arguments(swap, DEPLOYMENT)
    swap.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for the new instance")
    swap.add_argument("--margin-s", type=float, default=1.0, help="how far ahead the handoff time is set")
    swap.add_argument("--new-args", default="",
                      help="options the new instance runs with, e.g. \"--grounding-backend embedding\" (swap the "
                           "trainer so: the grounding service loads whichever kind of model the trainer announces)")
    swap.add_argument("--json", action="store_true")
    swap.set_defaults(func=cmd_swap)

    worlds = sub.add_parser("worlds", help="list the worlds with their sizes")
    worlds.add_argument("--visual-genome", type=Path, default=None, help="a local Visual Genome copy with features")
    worlds.add_argument("--imaterialist", type=Path, default=None, help="a local iMaterialist copy with features")
    worlds.add_argument("--json", action="store_true")
    worlds.set_defaults(func=cmd_worlds)


def _add_oal_policy(experiments) -> None:
    """opal experiment oal-policy (chapter 5)."""
    from services.simulator.experiments.protocol_options import add_protocol_arguments
    policy = experiments.add_parser(
        "oal-policy", help="chapter 5: a learned dialog policy for opportunistic active learning vs static",
        description="Chapter 5 (section 5.5): initialisation, training and testing phases; prints the Table 5.1 "
                    "analogue (with --ablate all also every single-feature ablation, Table 5.2).")
    policy.add_argument("--learner", default="reinforce", choices=["reinforce", "q", "ktdq", "actor-critic", "a3c", "static"])
    Settings.add_arguments(policy, (*EXPERIMENT, "grounding"))  # --bus: chapter 4/5 dialogs' grounding backend
    add_protocol_arguments(policy, seeds_default=5)
    policy.add_argument("--batches", type=int, nargs=3, default=None, metavar=("INIT", "TRAIN", "TEST"),
                        help="batches per phase (thesis: 10 10 10; current: 2 4 2)")
    policy.add_argument("--batch-size", type=int, default=None, help="dialogs per batch (default: 100)")
    policy.add_argument("--ablate", default=None, help="guess, query, a feature name, or all")
    policy.add_argument("--conditions", default=None,
                        help="comma-separated conditions to run instead, e.g. learned,static (or -guess, -<feature>)")
    policy.add_argument("--quick", action="store_true", help="batches of 20 dialogs (thesis protocol: 2 2 2 of them)")
    policy.add_argument("--static-queries", type=int, default=None,
                        help="questions the static policy asks before its guess (thesis: 15; current: 5)")
    policy.add_argument("--retrain-in-dialog", action=argparse.BooleanOptionalAction, default=None,
                        help="refit an asked predicate at once, so a query can help its own dialog's guess "
                             "(thesis: on, l.757; current: off)")
    policy.add_argument("--learning-rate", type=float, default=None,
                        help="REINFORCE's step size (thesis: chosen on policy_val, see docs/chapter5.md)")
    policy.add_argument("--rewards", type=_rewards, default=None, metavar="CORRECT,WRONG,QUERY",
                        help="rewards of a correct guess, a wrong one and a query (default: 200,-100,-1, l.758)")
    policy.add_argument("--select", action="store_true",
                        help="choose the learning rate and rewards: run the learned policy with each of a grid "
                             "and test it on policy_val dialogs (never policy-test); prints and writes the grid")
    policy.add_argument("--grid-rates", type=_numbers, default=None, metavar="A,B,...",
                        help="--select: the learning rates to try (default: 0.01,0.03,0.1,0.3,1)")
    policy.add_argument("--grid-rewards", type=_reward_grid, default=None, metavar="C,W,Q;C,W,Q",
                        help="--select: the rewards to try, ';'-separated (default: 200,-100,-1;100,-100,-1;200,-100,-5)")
    policy.add_argument("--query-credit", type=float, default=0.0, metavar="BETA",
                        help="add BETA x (the F1 gain of its predicate at the batch's retrain) to each query's "
                             "reward (default: 0, as in the thesis)")
    _add_bus_arguments(policy, "run it over the Zenoh services (learned and static; a deployment of its own)")
    policy.add_argument("--json", type=Path, default=None, help="write results.json here")
    policy.set_defaults(func=cmd_experiment)


def _add_hierarchical(experiments) -> None:
    """opal experiment hierarchical (chapters 6-7)."""
    from services.simulator.experiments.protocol_options import add_protocol_arguments
    hierarchical = experiments.add_parser(
        "hierarchical", help="chapters 6-7: a hierarchical policy for clarification and active learning",
        description="Chapter 6 (section 6.5): attribute-net pretraining; the decision (pi_D), clarification (pi_C) "
                    "and active-learning (pi_AL) policies each static or learned (q: Q-learning, a3c: actor-critic); "
                    "learned ones are initialised from static dialogs with oracle clarifications, trained, then "
                    "tested. Prints the final test batch of the requested policy and of the static one, each with "
                    "and without clarifications; --grid: all 27 combinations (Table 6.1); --setup human-study: "
                    "chapter 7's setup, static vs learned, without and with answer noise (Table 7.1).")
    Settings.add_arguments(hierarchical, EXPERIMENT)  # chapter 6 dialogs always ground with the attribute-net
    for level, name in (("decision", "pi_D"), ("clarification", "pi_C"), ("al", "pi_AL")):
        hierarchical.add_argument(f"--{level}", default=None, choices=["static", "q", "a3c"],
                                  help=f"{name}: static (section 6.4.9) or learned (default: static; the chapter 6 "
                                       f"thesis protocol without any of the three: Table 6.1's Q/A3C/A3C, Q/Q/Q and "
                                       f"static)")
    hierarchical.add_argument("--grid", action="store_true", help="all 27 combinations: the Table 6.1 analogue")
    hierarchical.add_argument("--setup", default="chapter6", choices=["chapter6", "human-study"],
                              help="human-study: chapter 7 (100 candidates, a one-attribute description, rewards "
                                   "+25/-25/-1), static vs learned (the protocol's: thesis q/a3c/a3c, current "
                                   "q/q/q, unless a level is given), without and with answer noise")
    hierarchical.add_argument("--flip-rate", type=float, default=0.1,
                              help="answer noise: a yes/no answer is flipped with this probability (default: 0.1)")
    hierarchical.add_argument("--confusable", default="red:orange",
                              help="answer noise: attribute pairs users mix up, a:b,c:d (default: red:orange)")
    hierarchical.add_argument("--confusion-rate", type=float, default=0.5,
                              help="answer noise: how often a confusable attribute is answered as the other one "
                                   "(default: 0.5)")
    hierarchical.add_argument("--sensitive", default="",
                              help="comma-separated attributes whose images leave every policy split (section 7.2)")
    hierarchical.add_argument("--batch-size", type=int, default=None,
                              help="dialogs per batch (default: 100; --quick: 20)")
    hierarchical.add_argument("--batches", type=int, nargs=3, default=None, metavar=("INIT", "TRAIN", "TEST"),
                              help="batches per phase (default: the protocol's: 4 4 5, human-study thesis 10 10 5; "
                                   "only static policies: only TEST)")
    hierarchical.add_argument("--active-images", type=int, default=None,
                              help="K: active test (retrieved) and training images per dialog (default: 1000; "
                                   "--quick: 100)")
    hierarchical.add_argument("--rewards", type=_reward_grid, default=None, metavar="C,W,Q;...",
                              help="the rewards (correct, wrong, per question) a learned condition chooses from on "
                                   "policy_val dialogs (default: the chapter 6 thesis protocol's grid "
                                   "20,-20,-1;20,-20,-0.5;20,-20,-0.1; --protocol current: none, 20,-20,-1)")
    hierarchical.add_argument("--counterfactual-guess", action="store_true",
                              help="not in the thesis, in-process only: a Q-learning pi_D also learns at each of its "
                                   "turns what a guess would have earned there")
    hierarchical.add_argument("--ablations", action="store_true",
                              help="chapter 6 thesis protocol: also run the learned conditions without clarifications")
    add_protocol_arguments(hierarchical, seeds_default=5)
    _add_bus_arguments(hierarchical, "run the dialogs through the services (nlu, grounding, selection, policy, "
                                     "trainer, recorder) over Zenoh, in a fresh namespace unless --ns")
    hierarchical.add_argument("--quick", action="store_true",
                              help="batches of 20 (unless --batch-size), K = 100, 10 pretraining epochs")
    hierarchical.add_argument("--plots", type=Path, default=None,
                              help="write Figure 6.3 and 6.4 analogues (PNG) into this directory")
    hierarchical.add_argument("--json", type=Path, default=None, help="write results.json here")
    hierarchical.set_defaults(func=cmd_experiment_hierarchical)


def _add_embedding_clarify(experiments) -> None:
    """opal experiment embedding-clarify (chapter 8)."""
    clarify = experiments.add_parser(
        "embedding-clarify", help="chapter 8: clarification words from the joint embedding space",
        description="Chapter 8 (section 8.4): trains the joint embedding on the pretrain split, then for dialog "
                    "contexts with 20 random or 20 nearest-neighbour candidates measures whether the clarification "
                    "words of each threshold raise the target's belief, against J(q) (Figure 8.2), with the "
                    "thesis' calibration and an isotonic one.")
    Settings.add_arguments(clarify, ("world",))  # in one process; it writes only --json and --plots
    clarify.set_defaults(world="emoji")
    clarify.add_argument("--contexts", type=int, default=None, help="dialog contexts (default: 1000; --quick: 100)")
    clarify.add_argument("--min-regions", type=int, default=5,
                         help="a vocabulary word names at least this many images (default: 5)")
    clarify.add_argument("--split-fractions", type=float, nargs=3, default=None, metavar=("TEST", "VAL", "TRAIN"),
                         help="the vocabulary's share in each policy split (default: 0.1 each; tabletop, where every "
                              "image has 8 words: 0.03)")
    clarify.add_argument("--quick", action="store_true", help="100 contexts, 10 training epochs")
    clarify.add_argument("--plots", type=Path, default=None, help="write the Figure 8.2 analogues (PNG) here")
    clarify.add_argument("--json", type=Path, default=None, help="write results.json here")
    clarify.set_defaults(func=cmd_experiment_embedding_clarify)


def _add_commands_experiment(experiments) -> None:
    """opal experiment commands (chapter 3)."""
    from services.simulator.experiments.protocol_options import add_protocol_arguments
    commands = experiments.add_parser(
        "commands", help="chapter 3: command dialogs learning the parser and the dialog policy",
        description="Chapter 3 (sections 3.6-3.7): training in batches, then test dialogs on unseen (action, "
                    "arguments) combinations; prints the Table 3.2-3.4 analogues.")
    Settings.add_arguments(commands, (*EXPERIMENT, "office"))  # --seed: the goal split and every draw
    add_protocol_arguments(commands, seeds_default=5)
    commands.add_argument("--batches", type=int, default=None, help="training batches (default: 4)")
    commands.add_argument("--batch-size", type=int, default=None,
                          help="training dialogs per agent and batch (default: thesis 12, l.487; current 50; "
                               "--quick 6 / 10)")
    commands.add_argument("--test-dialogs", type=int, default=None, help="test dialogs per agent (default: 100; --quick 30)")
    commands.add_argument("--heldout", type=int, default=None,
                          help="held-out annotated commands for parser recall (default: 200; --quick 60)")
    commands.add_argument("--agents", nargs="+", default=None, choices=list(COMMAND_AGENTS),
                          help="which agents (default: thesis all, current all but batchwise-top1; 'initial' never "
                               "learns; 'batchwise-top1' learns batchwise with the belief fed the top parse only)")
    commands.add_argument("--imitation", type=int, default=None,
                          help="the static policy's dialogs KTD-Q is initialised from (default: 100; --quick 30)")
    commands.add_argument("--users", default=None, choices=["generator", "people"],
                          help="the simulated users' language: the paraphrase generator's, or people's, with words "
                               "and frames only test users say (default: thesis people, current generator)")
    commands.add_argument("--test-users", default="paraphrase", choices=["paraphrase", "heldout"],
                          help="with --users generator: test dialogs and held-out commands from the training users' "
                               "paraphrases, or from templates kept out of training (default: paraphrase)")
    commands.add_argument("--asr-noise", type=float, default=None, metavar="RATE",
                          help="recognition-like noise: each word the users say is dropped or misheard with this "
                               "probability (default: 0; the thesis' users typed)")
    commands.add_argument("--quick", action="store_true", help="small batches, for a look")
    _add_bus_arguments(commands, "run it over the Zenoh services (a deployment of its own)")
    commands.add_argument("--json", type=Path, default=None, help="write results.json here")
    commands.set_defaults(func=cmd_experiment_commands)


def _add_parse_and_chat(sub) -> None:
    """opal parse and opal chat."""
    parse = sub.add_parser("parse", help="chapter 3: parse a command and show the beam with its groundings")
    parse.add_argument("text")
    Settings.add_arguments(parse, ("ns", "run_dir", "office"))  # the run dir: the model store
    parse.add_argument("--agent", default="commands", help="whose trained parser (default: commands)")
    parse.add_argument("--beam", type=int, default=10, help="parses in the beam (default: 10)")
    parse.add_argument("--user", default=None, help='who is speaking, a person of the building ("me", "my")')
    parse.add_argument("--json", action="store_true",
                       help='print {"beam": [{"logical_form", "score", "action", "args"}, ...]}')
    parse.set_defaults(func=cmd_parse)

    ground = sub.add_parser("ground", help="rank objects for a description with an agent's current classifiers")
    ground.add_argument("text", help='a description, e.g. "the heavy red mug"')
    ground.add_argument("--objects", type=object_ids, default=None, help="the objects to rank, e.g. 3,17,42 "
                                                                         "(default: every object of the world)")
    ground.add_argument("--agent", default="inquisitive-chat",
                        help="whose classifiers (default: inquisitive-chat, `opal chat --domain objects`'s)")
    ground.add_argument("--offline", action="store_true",
                        help="the latest models in the run dir instead of asking the running grounding service")
    ground.add_argument("--top", type=int, default=10, help="objects to print (default: 10; --json has all)")
    ground.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the reply (default: 10)")
    ground.add_argument("--json", action="store_true",
                        help='print {"predicates": [{"predicate", "word", "backend", "kappa"}], '
                             '"ranking": [{"object_id", "name", "score", "margins"}], ...}')
    Settings.add_arguments(ground, (*DEPLOYMENT, "run_dir", "world"))
    ground.set_defaults(func=cmd_ground)

    chat = sub.add_parser("chat", help="talk to the running services from a terminal (every turn is recorded)")
    chat.add_argument("--executor-timeout", type=float, default=30.0,
                      help="commands: seconds to wait for a live executor's result of an executed goal (default: 30)")
    chat.add_argument("--domain", default="commands", choices=["commands", "objects"],
                      help="chapter 3's commands, or chapters 4-5's object descriptions (default: commands)")
    _add_edge_arguments(chat)
    chat.add_argument("--agent", default=None,
                      help="whose models (default: commands; objects: inquisitive-chat, a chapter 4 agent kind)")
    chat.add_argument("--policy", default="learned", choices=["learned", "static"],
                      help="commands: the agent's KTD-Q (static until the trainer has one) or the static policy")
    chat.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for the services (default: 60)")
    chat.add_argument("--user", default=None,
                      help='commands: who is speaking, a person of the building ("me" and "my" name them); '
                           "asked once when not given")
    chat.set_defaults(func=cmd_chat)


def _add_web(sub) -> None:
    """opal web."""
    web = sub.add_parser("web", help="the web gateway: people talk to the running services in a browser")
    web.add_argument("--port", type=int, default=8000, help="HTTP port (default: 8000)")
    web.add_argument("--host", default="127.0.0.1", help="HTTP address (default: 127.0.0.1, this machine only)")
    web.add_argument("--setup", default="human-study", choices=["human-study", "objects", "commands"],
                     help="chapter 7's study pages, chapter 4's object dialogs, or chapter 3's commands "
                          "(default: human-study)")
    web.add_argument("--view", default="pages", choices=["pages", "chat"],
                     help="one question per page, or the pages with the dialog as a chat (default: pages)")
    _add_edge_arguments(web)
    web.add_argument("--agent", default=None,
                     help="the agent whose models answer (default: web; objects: inquisitive-web, a chapter 4 agent "
                          "kind: baseline-NAME or inquisitive-NAME)")
    web.add_argument("--admin-token", default=None,
                     help="the token /admin needs (?token=...; default: a random one, printed at start)")
    web.add_argument("--session-timeout", type=float, default=1800.0,
                     help="seconds without a request after which a session ends as abandoned (default: 1800)")
    web.add_argument("--max-sessions", type=_positive_int, default=MAX_WEB_SESSIONS,
                     help=f"sessions open at once; beyond it a new visitor gets a 'busy, try later' page "
                          f"(default: {MAX_WEB_SESSIONS})")
    web.add_argument("--max-connections", type=_positive_int, default=MAX_WEB_CONNECTIONS,
                     help=f"HTTP connections open at once; one more gets a 503 (default: {MAX_WEB_CONNECTIONS})")
    web.add_argument("--allow-host", action="append", default=[], metavar="NAME",
                     help="a Host name the pages answer to besides 127.0.0.1, localhost, ::1 and --host "
                          "(repeatable; others get a 400)")
    web.add_argument("--behind-https", action="store_true",
                     help="a TLS proxy in front serves the pages over HTTPS: cookies are sent only over HTTPS")
    web.add_argument("--user", default=None,
                     help='commands: who is speaking, a person of the building ("me" and "my" name them)')
    web.add_argument("--reply-timeout", type=float, default=30.0,
                     help="seconds to wait for the services before saying they are away (default: 30)")
    web.add_argument("--pretrain-epochs", type=int, default=30,
                     help="human-study: the attribute-net's pretraining epochs at the agent's reset (default: 30)")
    web.set_defaults(func=cmd_web)


def _add_study_and_demo(sub) -> None:
    """opal study export and opal demo."""
    from services.simulator.experiments.protocol_options import add_protocol_arguments
    study = sub.add_parser("study", help="the web study's data")
    study_sub = study.add_subparsers(dest="study_command", required=True)
    export_help = "write the web sessions, answers and surveys of MCAP logs as CSV and JSON"
    study_export = study_sub.add_parser("export", help=export_help, description=export_help + ".")
    study_export.add_argument("logs", nargs="+", help="MCAP files or directories of them")
    study_export.add_argument("--out", type=Path, required=True, help="folder for sessions.csv, answers.csv, "
                              "surveys.csv and sessions.json")
    study_export.set_defaults(func=cmd_study_export)

    demo = sub.add_parser("demo", help="run the chapter 4 experiment over Zenoh and print the Table 4.1 analogue")
    Settings.add_arguments(demo, DEPLOYMENT, ns={"default": None, "help": "key namespace of the deployment it "
                                                                          "starts (default: a fresh one, demo-<time>)"})
    demo.add_argument("--attach", metavar="NS", default=None,
                      help="run on the services already running in NS (their world, run dir and log) "
                           "instead of starting a deployment of its own")
    Settings.add_arguments(demo, ("run_dir", "world"), run_dir={"help": "its MCAP log, models, labels and "
                                                                        "results.json (default: runs/<time>; with "
                                                                        "--attach only results.json)"})
    demo.add_argument("--quick", action="store_true", help="a small version (fewer dialogs)")
    demo.add_argument("--json", type=Path, default=None, help="also write results.json here")
    add_protocol_arguments(demo, seeds_default=1)
    demo.add_argument("--in-process", action="store_true",
                      help="run each seed on an in-memory bus, every service in one process (--jobs at once), "
                           "instead of over Zenoh")
    demo.add_argument("--rounds", type=int, default=3, help="rounds; the last one is the test round (default: 3)")
    demo.add_argument("--dialogs", type=int, default=None,
                      help="dialogs per agent per round (default: thesis protocol 40, current 80; quick 12)")
    demo.add_argument("--retrain", choices=["dialog", "round"], default=None,
                      help="refit the classifiers after every batch of dialogs, or at the end of each round with "
                           "the labels recorded after every batch (default: thesis protocol round, current dialog)")
    demo.add_argument("--unlabeled-only", action=argparse.BooleanOptionalAction, default=None,
                      help="label queries only about (predicate, object) pairs without a label yet (default: "
                           "thesis protocol yes, current no)")
    demo.add_argument("--batch-size", type=int, default=1, help="dialogs run together on the same models (default: 1)")
    demo.add_argument("--timeout", type=float, default=180.0, help="seconds to wait for services")
    demo.add_argument("--trainer-timeout", type=float, default=600.0,
                      help="seconds a stalled trainer is waited for (saying so every 10 s) before the demo gives up "
                           "and writes results.json with the dialogs that finished, marked incomplete (default: 600)")
    demo.set_defaults(func=cmd_demo)


def _add_replay(sub) -> None:
    """opal replay play, train, export and dialogs."""
    from schemas.messages import MESSAGE_TYPES
    from services.recorder.mcap_log import INVALID_TOPIC
    replay = sub.add_parser("replay", help="replay, retrain from, export and read recorded MCAP logs")
    replay_sub = replay.add_subparsers(dest="replay_command", required=True)
    logs_help = "MCAP logs: files or directories of them (torn and foreign files too)"
    play_help = "republish a log's opal messages into a namespace with their original timing"
    play = replay_sub.add_parser("play", help=play_help, description=play_help + ".")
    play.add_argument("logs", nargs="+", metavar="LOG", help=logs_help)
    pace = play.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=1.0, help="play X times as fast as recorded (default: 1)")
    pace.add_argument("--max-speed", action="store_true", help="publish without waiting")
    play.add_argument("--topics", nargs="+", metavar="KIND", choices=[*MESSAGE_TYPES, INVALID_TOPIC],
                      help="only these channels (message kinds, or opal.invalid)")
    play.add_argument("--start", type=float, default=None, metavar="T", help="from T seconds after the log start")
    play.add_argument("--end", type=float, default=None, metavar="T", help="up to T seconds after the log start")
    play.add_argument("--ns", default="replay", type=namespace, help="namespace to publish into (default: replay)")
    play.add_argument("--config", default=None, help="zenoh json5 config (default: deploy/local.json5)")
    play.add_argument("--endpoint", default=None, help="zenoh endpoint replacing the config's, e.g. tcp/127.0.0.1:7447")
    play.add_argument("--into-live", action="store_true",
                      help="allow a namespace whose services run; the messages are marked as replayed, so they are "
                           "recorded but not answered")
    play.add_argument("--wait-subscribers", type=float, default=5.0, metavar="S",
                      help="seconds to wait for a subscriber before the first message (default: 5); messages no "
                           "subscriber took are reported, and the exit status is then 1")
    play.add_argument("--confirm-timeout", type=float, default=10.0, metavar="S",
                      help="seconds without progress after which messages not yet confirmed to have reached the "
                           "router are reported, with exit status 1 (default: 10)")
    play.set_defaults(func=cmd_replay_play)

    train_help = "rebuild every agent's classifiers offline from a log's labels and answers"
    train = replay_sub.add_parser("train", help=train_help, description=train_help + ".")
    train.add_argument("logs", nargs="+", metavar="LOG", help=logs_help)
    train.add_argument("--out", type=Path, default=None,
                       help="keep labels.sqlite and models/ in this new directory (default: a temporary one)")
    train.add_argument("--json", action="store_true", help='print {"hash": .., "models": {name: hash}}')
    train.add_argument("--seed", type=int, default=None, help="training seed (default: the deployment's seed)")
    train.add_argument("--cache-dir", type=Path, default=None, help="feature cache (default: the deployment's)")
    train.add_argument("--world", default=None, type=world_spec,
                       help="tabletop, emoji, images:DIR, visual-genome:DIR or imaterialist:DIR (default: the deployment's)")
    train.add_argument("--n-objects", type=int, default=None, help="objects in the world (default: the deployment's)")
    train.add_argument("--extractor", default=None, type=extractor_spec,
                       help="image features (default: the deployment's)")
    train.add_argument("--world-seed", type=int, default=None, help="world seed (default: the deployment's seed)")
    train.add_argument("--policy", default=None, choices=["reinforce"],
                       help="also learn a dialog policy off-policy from the logged dialogs (REINFORCE)")
    train.set_defaults(func=cmd_replay_train)

    export_help = "write a log's opal messages as JSON with JSON Schemas, for Foxglove"
    export = replay_sub.add_parser("export", help=export_help, description=export_help + ".")
    export.add_argument("logs", nargs="+", metavar="LOG", help=logs_help)
    export.add_argument("--out", type=Path, required=True, metavar="OUT.mcap", help="the MCAP file to write")
    export.set_defaults(func=cmd_replay_export)

    dialogs_help = "print readable transcripts of a log's dialogs, per session"
    dialogs = replay_sub.add_parser("dialogs", help=dialogs_help, description=dialogs_help + ".")
    dialogs.add_argument("logs", nargs="+", metavar="LOG", help=logs_help)
    dialogs.add_argument("--session", action="append", default=None, metavar="S",
                         help="only this session (repeatable)")
    dialogs.add_argument("--limit", type=int, default=None, metavar="N", help="at most N dialogs")
    dialogs.set_defaults(func=cmd_replay_dialogs)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="opal", description="opal: a dialog system that learns while it works.")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_deployment_commands(sub)
    _add_tool_commands(sub)
    experiment = sub.add_parser("experiment", help="thesis experiments run in one process")
    experiments = experiment.add_subparsers(dest="experiment", required=True)
    for add in (_add_oal_policy, _add_hierarchical, _add_embedding_clarify, _add_commands_experiment):
        add(experiments)
    for add in (_add_parse_and_chat, _add_web, _add_study_and_demo, _add_replay, _add_config):
        add(sub)
    add_profile_option(parser)
    return parser


def _add_services_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--services", "--only", type=_service_list, default=SERVICES,
                        help=f"comma-separated services to run on this host (default: {','.join(SERVICES)})")


def _add_config(sub) -> None:
    config = sub.add_parser("config", help="the effective settings of a deployment file and flags")
    commands = config.add_subparsers(dest="config_command", required=True)
    show = commands.add_parser("show", help="print the settings that --profile FILE and these flags give")
    Settings.add_arguments(show)
    _add_services_option(show)  # as `opal up` takes it
    show.add_argument("--json", action="store_true", help="print them as JSON")
    show.set_defaults(func=cmd_config_show)


def cmd_config_show(args) -> int:
    """The effective settings: the profile's, overridden by the flags, else the defaults."""
    settings = Settings.from_args(args)
    values = {f.name: getattr(settings, f.name) for f in dataclasses.fields(settings)}
    values["services"] = list(args.services)
    if args.json:
        print(json.dumps(values, default=str, indent=2))
        return 0
    for name, value in values.items():
        shown = ", ".join(value) if isinstance(value, list) else "" if value is None else value
        print(f"{name:18s} {shown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
