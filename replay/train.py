"""`opal replay train`: rebuild every agent's classifier bank offline from a log (and, for
chapter 3's command dialogs, each agent's parser and KTD-Q policy: `train_command_agents`).

Labels come from the log's `Label` messages and, as the trainer derives them, from the
answers in it: each answering `Understanding` and every answered query in an `Outcome`'s
state (`services.skills.objects.labels.labels_from_answer`), so a log whose Label channel is
missing still trains. They are deduplicated by label id (a Label message wins over a
derived copy) and stored in label order (session, turn, label id), which does not depend
on the order of the files or of the messages in them. Heard predicates come from
describing Understandings, Outcomes' descriptions and the labels' predicates.

The world and its features are the deployment's, from the log's "opal" metadata record
(its settings argv), each part overridable; every bank is fit from scratch with
`train_bank(store, agent, features, contexts, None, None, seed)`, so the same log and seed
give the same content hashes.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
import tempfile
from collections import Counter, defaultdict
from collections.abc import Iterable
from dataclasses import astuple, dataclass, field
from pathlib import Path

from replay.play import ReplayError, classified, log_metadata_records
from schemas.messages import Candidates, CommandReset, Label, Outcome, SystemAct, Understanding
from services.progress import progress_bar
from services.runtime.settings import Settings
from services.skills import kind_of
from services.skills.objects.label_store import LabelStore
from services.skills.objects.labels import labels_from_answer, labels_from_dialog
from services.models.names import classifiers_model
from services.models.store import ModelStore
from services.trainer.service import train_bank

SOURCES = ("label", "answer", "outcome")  # priority when two copies share a label id


@dataclass
class TrainingData:
    labels: list[Label] = field(default_factory=list)  # deduplicated, in label order
    heard: dict[str, set[str]] = field(default_factory=dict)  # agent -> predicates
    sources: Counter = field(default_factory=Counter)  # kept labels per source
    skipped: Counter = field(default_factory=Counter)  # records that are not opal messages
    dialog_messages: list = field(default_factory=list)  # Candidates, SystemActs, Outcomes: policy episodes
    command_dialogs: dict[str, dict[str, Outcome]] = field(default_factory=dict)  # chapter 3: agent -> session -> outcome
    command_goals: dict[str, list[int]] = field(default_factory=dict)  # chapter 3: an agent's last reset's goals


@dataclass
class Found:
    """What `collect` has found so far: (source, label) pairs and heard predicates, per agent."""
    candidates: list[tuple[int, Label]] = field(default_factory=list)
    heard: dict[str, set[str]] = field(default_factory=lambda: defaultdict(set))
    dialog_messages: list = field(default_factory=list)
    command_dialogs: dict[str, dict[str, Outcome]] = field(default_factory=lambda: defaultdict(dict))
    command_goals: dict[str, list[int]] = field(default_factory=dict)


def from_objects_dialog(message: Understanding | Outcome, found: Found) -> None:
    """Chapter 4: descriptions are heard; answers, and every answered query of an outcome, labelled."""
    state = message.state
    if isinstance(message, Outcome):
        found.heard[state.agent].update(state.description)
        found.candidates += [(2, label) for label in labels_from_dialog(state)]
    elif message.intent == "describe":
        found.heard[state.agent].update(message.predicates)
    elif message.intent == "answer" and message.answer is not None:
        found.candidates += [(1, label) for label in labels_from_answer(state, message.answer)]


def from_commands_dialog(message: Understanding | Outcome, found: Found) -> None:
    """Chapter 3: each outcome holds its whole dialog, which the parser and the policy learn from."""
    if isinstance(message, Outcome):
        found.command_dialogs[message.state.agent][message.state.session] = message


def from_hierarchy_dialog(message: Understanding | Outcome, found: Found) -> None:
    """Chapter 6's models (the attribute net and the policy levels) are the trainer's to rebuild: its
    dialogs make no classifier banks here."""


FROM_DIALOGS = {"objects": from_objects_dialog, "commands": from_commands_dialog, "hierarchy": from_hierarchy_dialog}


def collect(records: Iterable, skipped: Counter | None = None) -> TrainingData:
    """Labels and heard predicates from log records (any order)."""
    skipped = Counter() if skipped is None else skipped
    found = Found()
    for item in classified(records, skipped):
        message = item.message
        if isinstance(message, (Candidates, SystemAct, Outcome)):
            found.dialog_messages.append(message)
        if message is None:
            skipped["invalid"] += 1
        elif isinstance(message, Label):
            found.candidates.append((0, message))
        elif isinstance(message, CommandReset):
            found.command_goals[message.agent] = message.goals
        elif isinstance(message, (Understanding, Outcome)):
            FROM_DIALOGS[kind_of(message.state)](message, found)
    candidates, heard = found.candidates, found.heard
    candidates.sort(key=lambda c: (c[1].session, c[1].turn, c[1].label_id, c[0], astuple(c[1])))
    data = TrainingData(skipped=skipped, dialog_messages=found.dialog_messages,
                        command_dialogs=dict(found.command_dialogs), command_goals=found.command_goals)
    ids: set[str] = set()
    for source, label in candidates:
        if label.label_id in ids:
            continue
        ids.add(label.label_id)
        data.labels.append(label)
        data.sources[SOURCES[source]] += 1
        heard[label.agent].add(label.predicate)
    data.heard = dict(heard)
    return data


# -- which world ---------------------------------------------------------------

def deployment_settings(metadata: list[tuple[str, dict[str, str]]]) -> Settings | None:
    """The settings of the first "opal" metadata record that has them (None without one)."""
    for name, values in metadata:
        if name != "opal" or "settings" not in values:
            continue
        try:
            argv = json.loads(values["settings"])
            if not isinstance(argv, list) or not all(isinstance(a, str) for a in argv):
                continue
        except ValueError:
            continue
        parser = argparse.ArgumentParser(add_help=False, exit_on_error=False)
        Settings.add_arguments(parser)
        try:  # options this version does not know (an older or newer deployment) are ignored
            known, _ = parser.parse_known_args(argv)
        except (argparse.ArgumentError, SystemExit):
            continue
        return Settings.from_args(known)
    return None


def resolve_settings(metadata: list[tuple[str, dict[str, str]]], world: str | None = None,
                     n_objects: int | None = None, extractor: str | None = None, world_seed: int | None = None,
                     cache_dir: Path | None = None) -> Settings:
    settings = deployment_settings(metadata)
    if settings is None:
        if world is None and n_objects is None and extractor is None:
            raise ReplayError("the log has no readable opal metadata record with the deployment's settings, so its world "
                              "is unknown: pass --world, --n-objects and --extractor (and --world-seed) as the "
                              "deployment had them")
        settings = Settings()
    if world is not None:
        settings.world = world
    if n_objects is not None:
        settings.n_objects = n_objects
    if extractor is not None:
        settings.extractor = extractor
    if world_seed is not None:
        settings.seed = world_seed
    if cache_dir is not None:
        settings.cache_dir = Path(cache_dir)
    return settings


# -- training ------------------------------------------------------------------

def combined_hash(models: dict[str, str]) -> str:
    """sha256 over the JSON list of sorted [name, content hash] pairs."""
    return hashlib.sha256(json.dumps(sorted(models.items())).encode()).hexdigest()


def train(data: TrainingData, settings: Settings, out: Path, seed: int, progress: bool = False,
          policy: str | None = None, policy_epochs: int = 20) -> dict:
    """Store the labels in out/labels.sqlite, fit a bank per agent, save each to out/models;
    with policy="reinforce", also learn a dialog policy from the logged episodes.

    Returns {"hash", "models": {name: hash}, "details": {name: {...}}}."""
    from services.worlds.context import feature_contexts, world_and_features
    out = Path(out)
    if (out / "labels.sqlite").exists() or any((out / "models").glob("*")):
        raise ReplayError(f"{out} already holds labels or models; give an empty or new --out directory")
    try:
        _, features = world_and_features(settings, progress=progress)
        contexts = feature_contexts(settings)
    except ValueError as exc:
        raise ReplayError(f"cannot load the world: {exc}") from None
    outside = [l for l in data.labels if not 0 <= l.object_id < len(features)]
    if outside:
        raise ReplayError(f"label {outside[0].label_id} names object {outside[0].object_id}, outside the world of "
                          f"{len(features)} objects: the log is of another world (see --world/--n-objects)")
    store = LabelStore(out / "labels.sqlite")
    models = ModelStore(out / "models")
    try:
        store.add(data.labels)
        for agent, predicates in sorted(data.heard.items()):
            store.hear(agent, sorted(predicates))
        agents = sorted(store.agents())
        bar = progress_bar(total=sum(len(store.heard(a)) for a in agents), desc="training", unit="predicate",
                   file=sys.stderr, disable=not progress)
        hashes, details = {}, {}
        for agent in agents:
            bar.set_postfix_str(agent)
            bank = train_bank(store, agent, features, contexts, None, None, seed)
            name = classifiers_model(agent)
            version, path = models.save(name, bank)
            hashes[name] = bank.content_hash()
            trained = [m for m in bank.models.values() if m.has_classifier]
            details[name] = {"agent": agent, "labels": store.count(agent), "predicates": len(bank.models),
                             "classifiers": len(trained),
                             "mean_kappa": sum(m.kappa for m in trained) / len(trained) if trained else 0.0,
                             "version": version, "path": str(path)}
            bar.update(len(bank.models))
        bar.close()
        if policy is not None:
            name, learned, detail = train_policy(data, policy, policy_epochs, progress)
            models.save(name, learned)
            hashes[name], details[name] = learned.content_hash(), detail
        for name, model, detail in train_command_agents(data, settings):
            version, path = models.save(name, model)
            hashes[name], details[name] = model.content_hash(), {**detail, "version": version, "path": str(path)}
    finally:
        store.close()
    return {"hash": combined_hash(hashes), "models": hashes, "details": details}


def train_command_agents(data: TrainingData, settings: Settings) -> list[tuple[str, object, dict]]:
    """Chapter 3, per agent with logged command dialogs: the parser from the seed pairs (over
    its last reset's goals, else every goal) and the pairs induced from every successful dialog;
    the KTD-Q policy imitating the logged decisions, then one KTD-Q pass over their episodes;
    both in session order. Deterministic."""
    from services.skills.commands.knowledge_base import KnowledgeBase
    from services.skills.commands.command_parser import parser_model
    from services.skills.commands.command_learning import CommandAgentModels
    from services.models.names import command_policy_model
    from services.worlds.context import office_world
    if not data.command_dialogs:
        return []
    office = office_world(settings)
    kb = KnowledgeBase(office)
    trained = []
    for agent, dialogs in sorted(data.command_dialogs.items()):
        models = CommandAgentModels.fresh(office, data.command_goals.get(agent, list(range(len(office.goals())))))
        models.dialogs = dict(dialogs)
        parser = models.learn_parser(kb)
        sessions = sorted(dialogs)
        imitated = models.learn_policy(sessions, "imitate")
        learned = models.learn_policy(sessions, "learn")
        detail = {"agent": agent, "dialogs": len(dialogs), "successes": sum(o.success for o in dialogs.values())}
        trained.append((parser_model(agent), models.parser, {**detail, **parser}))
        trained.append((command_policy_model(agent), models.policy,
                        {**detail, "agreement": imitated["agreement"], "innovation": learned["innovation"]}))
    return trained


POLICY_BATCH = 100  # episodes per update, as the thesis' batches of dialogs


def train_policy(data: TrainingData, policy: str, epochs: int, progress: bool) -> tuple[str, object, dict]:
    """Off-policy: the learned policy updated from the logged (e.g. static-policy) dialogs, in
    session order, batches of POLICY_BATCH episodes, `epochs` passes. Deterministic."""
    from services.skills.objects.episodes import episodes_from_messages
    from services.skills.objects.reinforce import ReinforcePolicy
    if policy != "reinforce":
        raise ReplayError(f"unknown policy learner {policy!r}; available: reinforce")
    try:
        episodes = episodes_from_messages(data.dialog_messages)
    except ValueError as exc:
        raise ReplayError(f"cannot learn a policy from this log: {exc}") from None
    if not episodes:
        raise ReplayError("the log holds no complete dialog (Candidates, SystemAct and Outcome) to learn a policy from")
    learner = ReinforcePolicy()
    mean_return = 0.0
    for _ in progress_bar(range(epochs), desc="policy", unit="epoch", file=sys.stderr, disable=not progress):
        for start in range(0, len(episodes), POLICY_BATCH):
            mean_return = learner.update(episodes[start:start + POLICY_BATCH])
    return "policy.reinforce", learner, {"episodes": len(episodes), "steps": sum(len(e.steps) for e in episodes),
                                         "epochs": epochs, "last_mean_return": mean_return}


def train_logs(paths: list, out: Path | None = None, seed: int | None = None, progress: bool = False,
               policy: str | None = None, **world) -> dict:
    """collect + resolve_settings + train; without `out` the models go to a temporary
    directory that is removed afterwards. `world`: resolve_settings' overrides."""
    from replay.play import merged_records
    skipped: Counter = Counter()
    data = collect(merged_records(paths), skipped)
    settings = resolve_settings(log_metadata_records(paths), **world)
    seed = settings.seed if seed is None else seed
    scratch = None if out is not None else Path(tempfile.mkdtemp(prefix="opal-replay-train-"))
    try:
        result = train(data, settings, out if out is not None else scratch, seed, progress, policy)
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)
    result.update(data=data, settings=settings, seed=seed, out=None if out is None else Path(out))
    return result


def format_table(result: dict) -> str:
    data, settings = result["data"], result["settings"]
    sources = ", ".join(f"{data.sources[s]} from {name}" for s, name in
                        (("label", "Label messages"), ("answer", "answers"), ("outcome", "outcomes")) if data.sources[s])
    lines = [f"world {settings.world}: {settings.n_objects} objects, world seed {settings.seed}, "
             f"{settings.extractor} features; training seed {result['seed']}",
             f"{len(data.labels)} labels" + (f" ({sources})" if sources else "")]
    if data.skipped:
        lines.append("skipped: " + ", ".join(f"{n} {k}" for k, n in sorted(data.skipped.items())))
    lines.append("")
    if not result["models"]:
        lines.append("no labels, heard predicates or command dialogs in the log: nothing to train")
    else:
        lines.append(f"{'model':28s} {'labels':>7s} {'predicates':>10s} {'classifiers':>11s} {'mean C(p)':>9s}  hash")
        for name, digest in sorted(result["models"].items()):
            d = result["details"][name]
            if "episodes" in d:  # a dialog policy
                lines.append(f"{name:28s} {d['episodes']} episodes, {d['steps']} decisions, {d['epochs']} epochs, "
                             f"mean return {d['last_mean_return']:.1f}  {digest[:16]}")
                continue
            if "dialogs" in d:  # chapter 3's parser or policy
                what = (f"{d['induced']:.0f} induced pairs" if "induced" in d else
                        f"imitation agrees on {d['agreement']:.0%} of the decisions")
                lines.append(f"{name:28s} {d['dialogs']} command dialogs ({d['successes']} successful), {what}  "
                             f"{digest[:16]}")
                continue
            lines.append(f"{name:28s} {d['labels']:>7d} {d['predicates']:>10d} {d['classifiers']:>11d} "
                         f"{d['mean_kappa']:>9.3f}  {digest[:16]}")
    lines.append(f"combined hash {result['hash']}")
    if result["out"] is not None:
        lines.append(f"models saved under {result['out'] / 'models'}, labels in {result['out'] / 'labels.sqlite'}")
    return "\n".join(lines)
