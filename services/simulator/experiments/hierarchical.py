"""Chapter 6's experiment (section 6.5): a hierarchical policy for clarification and active
learning in attribute-based image retrieval.

The split of section 6.5.1 is services/worlds/attribute_splits.py; pretraining and the
classifier's updates are services/trainer/attribute_updates.py.

Then each condition (static or learned pi_D, pi_C, pi_AL) runs section 6.5.2's phases
(`run_condition`): initialisation (static policies with oracle clarifications act, the
learned levels learn), training and testing, in batches of dialogs (`run_phase`,
`run_dialog`); `run_cli` adds the grid, chapter 7's setup, the Welch test and the plots.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.grounding.attribute_belief import active_sets, description_attributes, guess, log_belief
from services.grounding.attribute_net import AttributeNet, AttributeNetSettings
from services.policy.hierarchical_learned import POLICY_KINDS, Condition, HierarchicalPolicy, choose_turn
from services.policy.hierarchical_static import StaticHierarchySettings
from services.runtime.seeding import turn_rng
from services.selection.hierarchical_candidates import DescriptionHistory, Neighbourhood, TurnInputs, turn_candidates
from services.simulator.noisy_answers import AnswerNoise
from services.trainer.attribute_updates import AttributeKnowledge, Pretrained, pretrain, update_classifier
from services.worlds.attribute_splits import attribute_matrix, policy_pools


# -- dialogs (section 6.4) ---------------------------------------------------------
@dataclass(frozen=True)
class DialogSettings:
    active_images: int = 1000  # K: the active test set (retrieved) and the active training set (random)
    max_turns: int = 20  # then the guess is forced
    correct: float = 20.0
    wrong: float = -20.0
    query: float = -1.0
    one_attribute: bool = False  # chapter 7: the description names one attribute, sampled from the target's
    random_candidates: bool = False  # chapter 7 (l.1309): K random test images with the target, not retrieval's


@dataclass
class HierarchicalDialog:
    success: bool
    turns: int
    reward: float
    target_retrieved: bool  # whether retrieval put the target in the active test set at all
    clarifications: int
    label_queries: int
    example_queries: int
    labels: list[tuple[int, int, bool]]  # (image, attribute, value) from the answers
    described: list[int]
    target: int


@dataclass
class Environment:
    """What the dialogs of a phase run against: one policy split's pools, the classifier and
    what it was taught, and the simulated user's answer noise."""

    world: object
    features: np.ndarray
    labels: np.ndarray
    pools: dict[str, np.ndarray]
    net: AttributeNet
    f1: np.ndarray
    knowledge: AttributeKnowledge
    settings: DialogSettings
    noise: AnswerNoise = AnswerNoise()

    def __post_init__(self):
        self.history = DescriptionHistory.empty(self.labels.shape[1])
        self.neighbourhood = Neighbourhood(self.features, self.pools["classifier-train"])


def run_dialog(env: Environment, policy: HierarchicalPolicy, seed: str) -> HierarchicalDialog:
    """One dialog against a user simulated from the world's annotations: clarifications and
    label queries answered from the labels (through `env.noise`), example queries with a
    training image that has the attribute (or "none of these"). No question is repeated.
    Every draw comes from the dialog's seed and the turn (`turn_rng`), so a dialog of one
    condition meets the same user as the same dialog of another."""
    settings, features, labels = env.settings, env.features, env.labels
    user = turn_rng(seed, "user")
    target = int(user.choice(env.pools["classifier-test"]))
    described = [env.world.attributes.index(a)
                 for a in description_attributes(env.world.describe(target, user), env.world.synonyms)]
    if settings.one_attribute and described:
        described = [described[int(user.integers(len(described)))]]
    test, positions = active_sets(env.net, features, env.pools, described, settings.active_images, seed,
                                  target if settings.random_candidates else None)
    train = env.pools["classifier-train"][positions]
    p_test, p_train = env.net.predict_proba(features[test]), env.net.predict_proba(features[train])
    target_at = np.flatnonzero(test == target)  # the target's place in the active test set (empty: not retrieved)
    confirmed, denied, asked, answers, rewards = [], [], set(), [], []
    counts = {"clarify": 0, "label": 0, "example": 0}
    usage, succeeded = env.history.usage(), env.history.success()
    for turn in range(settings.max_turns + 1):
        for level in policy.learners:
            level.pending = None
        inputs = TurnInputs(log_belief(p_test, described, confirmed, denied), p_test, p_train, env.f1, described,
                            confirmed, denied, asked, usage, succeeded, env.neighbourhood.density,
                            env.neighbourhood.neighbours, env.knowledge.known, positions)
        offered = turn_candidates(inputs, policy.static, policy.clarify, policy.imitate,
                                  policy.clarification is not None, policy.active is not None,
                                  turn_rng(seed, turn, "active-learning"),
                                  (int(target_at[0]), labels[target]) if policy.imitate and len(target_at) else None)
        _, action = choose_turn(policy, offered, counts["clarify"], turn, settings.max_turns, seed)
        if policy.decision is not None:
            policy.decision.executed()
        if action is None:  # a guess, or nothing left to ask
            success = int(test[guess(inputs.log_b)]) == target
            rewards.append(settings.correct if success else settings.wrong)
            for level in policy.learners:
                level.end_dialog(rewards)
            return HierarchicalDialog(success, turn + 1, float(sum(rewards)), bool(len(target_at)),
                                      counts["clarify"], counts["label"], counts["example"], answers, described,
                                      target)
        rewards.append(settings.query)
        counts[action.kind] += 1
        rng = turn_rng(seed, turn, "answer")
        level = policy.clarification if action.kind == "clarify" else policy.active
        if level is not None:
            level.executed()
        if action.kind == "clarify":
            asked.add(("clarify", action.attribute))
            yes = env.noise.answer(labels[target], action.attribute, rng)
            (confirmed if yes else denied).append(action.attribute)
        elif action.kind == "label":
            asked.add(("label", action.attribute, action.image))
            image = int(train[action.image])
            answers.append((image, action.attribute, env.noise.answer(labels[image], action.attribute, rng)))
        else:
            asked.add(("example", action.attribute))
            having = train[labels[train, action.attribute] == 1]
            answers += [(int(rng.choice(having)), action.attribute, True)] if len(having) else \
                [(int(image), action.attribute, False) for image in train]
    raise AssertionError("unreachable: the last turn forces a guess")


# -- the experiment (section 6.5.2) -----------------------------------------------------

@dataclass(frozen=True)
class HierarchicalExperiment:
    split_fractions: tuple[float, float, float] = (0.03, 0.03, 0.03)  # test, val, train attributes
    batch_size: int = 100
    init_batches: int = 4
    train_batches: int = 4
    test_batches: int = 5
    dialog: DialogSettings = DialogSettings()
    static: StaticHierarchySettings = StaticHierarchySettings()
    classifier: AttributeNetSettings = AttributeNetSettings()
    noise: AnswerNoise = AnswerNoise()
    seed: int = 0

    def dialogs(self, condition: Condition) -> int:
        learning = (self.init_batches + self.train_batches) if condition.learned else 0
        return (learning + self.test_batches) * self.batch_size


def run_phase(env: Environment, policy: HierarchicalPolicy, config: HierarchicalExperiment, batches: int,
              phase: str, on_dialog=lambda: None) -> list[list[HierarchicalDialog]]:
    """Batches of dialogs; after each, the description history, the classifier and the policies
    learn from it (models change only between batches, so a batch's dialogs could run in any
    order or at once). Dialog i of batch b of a phase has the seed "<seed>/<phase>/b/i"."""
    done = []
    for number in range(batches):
        batch = []
        for i in range(config.batch_size):
            batch.append(run_dialog(env, policy, f"{config.seed}/{phase}/{number}/{i}"))
            on_dialog()
        for dialog in batch:  # the dialogs of a batch are independent of each other
            env.history.record(dialog.described, dialog.success)
        changed = env.knowledge.add([answer for dialog in batch for answer in dialog.labels],
                                    turn_rng(config.seed, phase, number, "validation"))
        env.f1 = update_classifier(env.net, env.features, env.knowledge, changed)["f1"]
        policy.update()
        done.append(batch)
    return done


def run_condition(world, features, labels, pools, pretrained: Pretrained, config: HierarchicalExperiment,
                  condition: Condition, on_dialog=lambda: None) -> dict[str, list[list[HierarchicalDialog]]]:
    """Section 6.5.2's phases after pretraining. With only static policies there is only the
    testing phase. Otherwise the policies are initialised from static dialogs with oracle
    clarifications, trained on-policy on the train split, then frozen and tested, the classifier
    reset to its pretrained state."""
    import copy

    def environment(split: str) -> Environment:
        return Environment(world, features, labels, pools[split], copy.deepcopy(pretrained.net),
                           pretrained.validation["f1"], AttributeKnowledge.from_pretraining(labels, pools),
                           config.dialog, config.noise)

    policy = condition.policy(config.static, config.seed)
    results = {}
    if condition.learned:
        env = environment("train")
        policy.imitate = True
        results["initialisation"] = run_phase(env, policy, config, config.init_batches, "initialisation", on_dialog)
        policy.imitate = False
        results["training"] = run_phase(env, policy, config, config.train_batches, "training", on_dialog)
        policy.freeze()
    results["testing"] = run_phase(environment("test"), policy, config, config.test_batches, "testing", on_dialog)
    return results


def batch_row(condition: Condition, batch: list[HierarchicalDialog], number: int | None = None) -> dict:
    row = {"decision": condition.decision, "clarification": condition.clarification, "al": condition.al,
           "success_rate": float(np.mean([d.success for d in batch])),
           "avg_dialog_length": float(np.mean([d.turns for d in batch])), "dialogs": len(batch),
           "avg_return": float(np.mean([d.reward for d in batch])),
           "clarifications": float(np.mean([d.clarifications for d in batch])),
           "label_queries": float(np.mean([d.label_queries for d in batch])),
           "example_queries": float(np.mean([d.example_queries for d in batch])),
           "target_retrieved": float(np.mean([d.target_retrieved for d in batch]))}
    if number is None:
        return row
    return {**row, "batch": number, "outcomes": [[d.target, d.turns, d.success] for d in batch]}


def not_worse_than_best(finals: dict[Condition, list[HierarchicalDialog]]) -> dict[Condition, float]:
    """Welch's t-test of each condition's final-batch successes against the best condition's
    (one-sided: worse); returns the p-values (the best: 1.0). p >= alpha: not significantly worse."""
    from scipy.stats import ttest_ind
    rates = {c: np.array([d.success for d in batch], dtype=float) for c, batch in finals.items()}
    best = max(rates, key=lambda c: rates[c].mean())
    p_values = {}
    for condition, successes in rates.items():
        if condition == best or np.array_equal(successes, rates[best]):
            p_values[condition] = 1.0
        else:
            p = ttest_ind(rates[best], successes, equal_var=False, alternative="greater").pvalue
            p_values[condition] = 1.0 if np.isnan(p) else float(p)  # nan: both constant and equal
    return p_values


def _run_condition_job(job):
    import torch
    torch.set_num_threads(1)  # conditions run in parallel processes
    world, features, labels, pools, pretrained, config, condition = job
    return condition, run_condition(world, features, labels, pools, pretrained, config, condition)["testing"]


def run_conditions(world, features, labels, pools, pretrained, config, conditions: list[Condition], jobs: int,
                   progress) -> dict[Condition, list[list[HierarchicalDialog]]]:
    """The testing batches of each condition; with jobs > 1 in that many processes."""
    if jobs <= 1:
        return {c: run_condition(world, features, labels, pools, pretrained, config, c, progress)["testing"]
                for c in conditions}
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    results = {}
    with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(_run_condition_job, (world, features, labels, pools, pretrained, config, c))
                   for c in conditions]
        for future in as_completed(futures):
            condition, batches = future.result()
            results[condition] = batches
            for _ in range(config.dialogs(condition)):
                progress()
    return {c: results[c] for c in conditions}


# -- the command --------------------------------------------------------------------------
def plot_testing(batches: dict[Condition, list[list[HierarchicalDialog]]], directory) -> list:
    """Figure 6.3 (success per test batch, each condition) and Figure 6.4 (dialog acts of each
    type per dialog, per test batch) as PNG files; returns their paths."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from pathlib import Path

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    figure, axes = plt.subplots(figsize=(6, 4))
    for condition, runs in batches.items():
        axes.plot(range(1, len(runs) + 1), [np.mean([d.success for d in batch]) for batch in runs], marker="o",
                  label=f"D {condition.decision} / C {condition.clarification} / AL {condition.al}")
    axes.set(xlabel="test batch", ylabel="success rate", title="Success per test batch (Figure 6.3)", ylim=(0, None),
             xticks=range(1, 1 + max(len(runs) for runs in batches.values())))
    axes.legend(fontsize=7)
    success = directory / "hierarchical_success.png"
    figure.tight_layout()
    figure.savefig(success, dpi=120)
    plt.close(figure)
    acts = (("clarifications", "clarification"), ("label_queries", "label query"), ("example_queries", "example query"))
    figure, grid = plt.subplots(1, len(batches), figsize=(3.2 * len(batches), 3.4), sharey=True, squeeze=False)
    for axes, (condition, runs) in zip(grid[0], batches.items()):
        numbers = np.arange(1, len(runs) + 1)
        bottom = np.zeros(len(runs))
        for field_name, label in acts:
            heights = np.array([np.mean([getattr(d, field_name) for d in batch]) for batch in runs])
            axes.bar(numbers, heights, bottom=bottom, label=label)
            bottom += heights
        axes.set(xlabel="test batch", title=f"D {condition.decision} / C {condition.clarification} / AL {condition.al}")
        axes.title.set_fontsize(8)
    grid[0][0].set_ylabel("acts per dialog")
    grid[0][-1].legend(fontsize=7)
    figure.suptitle("Dialog acts per test batch (Figure 6.4)", fontsize=10)
    counts = directory / "hierarchical_acts.png"
    figure.tight_layout()
    figure.savefig(counts, dpi=120)
    plt.close(figure)
    return [success, counts]


def parse_pairs(text: str, attributes: list[str]) -> tuple[tuple[int, int], ...]:
    """"red:orange,blue:teal" -> attribute index pairs."""
    pairs = []
    for pair in filter(None, text.split(",")):
        names = pair.split(":")
        if len(names) != 2 or any(name not in attributes for name in names):
            raise SystemExit(f"error: confusable pair {pair!r}: expected two of the world's attributes as a:b")
        pairs.append((attributes.index(names[0]), attributes.index(names[1])))
    return tuple(pairs)


def attribute_indices(text: str, attributes: list[str]) -> list[int]:
    names = [name for name in text.split(",") if name]
    unknown = [name for name in names if name not in attributes]
    if unknown:
        raise SystemExit(f"error: --sensitive: not attributes of this world: {', '.join(unknown)}")
    return [attributes.index(name) for name in names]


def requested_condition(args) -> Condition:
    condition = Condition(args.decision, args.clarification, args.al)
    if args.setup == "human-study" and not condition.learned:
        return Condition("q", "q", "q")  # Table 7.1 compares static with a learned policy
    return condition


def run_on_services(args, settings, world, labels, pools, configs, runs, sensitive, on_dialog
                    ) -> tuple[dict, list[dict]]:
    """Bring up the services in a fresh namespace, run every condition through them side by
    side (each its own agent), stop them. Returns each run's test batches and the progress of
    every batch; GaveUp (its ledger: what finished) when a service stops answering in time."""
    import sys
    import time

    from services.cli import _bus, bring_up
    from services.runtime.launch import stop_supervisor, wait_live
    from services.simulator.client import DialogClient
    from services.simulator.experiments.hierarchical_bus import condition_labels, run_condition_on_bus
    from services.simulator.experiments.partial import Ledger

    print(f"over the services in ns {settings.ns} (run dir {settings.run_dir})", file=sys.stderr)
    stamp = time.strftime("%H%M%S")
    bring_up(settings, args.timeout)
    try:
        with _bus(settings) as bus:
            wait_live(bus, settings.ns, timeout=args.timeout)
            client = DialogClient(bus, settings.ns, trainer_timeout=args.trainer_timeout)
            ledger = Ledger()
            try:
                done = ledger.join([lambda c=c, noise=noise: run_condition_on_bus(
                    client, world, labels, pools, configs[noise], c, f"h{stamp}{'n' if noise else ''}", sensitive,
                    args.concurrency, on_dialog, ledger=ledger, recorded_as=condition_labels(c, noise))
                    for c, noise in runs])
            finally:
                client.shutdown()
    finally:
        print(f"stopping ns {settings.ns}", file=sys.stderr, flush=True)
        stop_supervisor(settings.ns)
    return {run: result["testing"] for run, result in zip(runs, done)}, ledger.progress()


def finished_testing(ledger, runs) -> dict:
    """Each run's testing batches whose every dialog ended, from the ledger of an experiment that gave up."""
    from services.simulator.experiments.hierarchical_bus import condition_labels
    return {(c, noise): [b.results() for b in ledger.finished("testing", **condition_labels(c, noise))]
            for c, noise in runs}


def result_rows(results: dict[tuple[Condition, bool], list[list[HierarchicalDialog]]], test_batches: int
                ) -> tuple[list[dict], list[dict]]:
    """results.json's rows (each condition's final test batch, Welch's test against the best) and
    batches (every test batch). A condition with fewer than `test_batches` (an experiment that gave
    up) has its batches listed but no row: it has no final batch."""
    rows, per_batch = [], []
    for noise in (False, True):
        finals = {c: b[-1] for (c, n), b in results.items() if n == noise and len(b) == test_batches}
        p_values = not_worse_than_best(finals) if finals else {}
        for condition, final in finals.items():
            rows.append({**batch_row(condition, final), "noise": noise, "p_worse_than_best": p_values[condition],
                         "not_worse_than_best": p_values[condition] >= 0.05})
        per_batch += [{**batch_row(c, batch, number), "noise": noise} for (c, n), b in results.items() if n == noise
                      for number, batch in enumerate(b, start=1)]
    return rows, per_batch


def run_cli(args) -> int:
    import sys
    import time
    from dataclasses import replace
    from pathlib import Path

    from rich.console import Console
    from rich.table import Table

    from services.progress import progress_bar
    from services.runtime.service import Settings
    from services.simulator.experiments.partial import GaveUp, partial_fields
    from services.worlds.context import world_and_features

    if args.setup == "human-study" and not args.bus:  # chapter 7: its protocols over seeds (human_study.py)
        from services.simulator.experiments.human_study import run_cli as run_human_study
        return run_human_study(args)
    if args.setup == "human-study" and args.protocol == "thesis":
        raise SystemExit("error: --setup human-study --protocol thesis runs in-process only (its random candidates "
                         "are drawn with the target); over the services use --protocol current")
    args.batches = args.batches or [4, 4, 5]
    if args.bus:
        from services.cli import _settings
        if args.ns == "default":  # a fresh namespace: nothing learned before leaks into the experiment
            args.ns = f"hierarchical-{time.strftime('%Y%m%d-%H%M%S')}"
        args.run_dir = args.run_dir or Path("runs") / args.ns
        args.train_schedule = "barrier"
        settings = _settings(args)
    else:
        settings = Settings.from_args(args)
    world, features = world_and_features(settings, progress=True)
    human = args.setup == "human-study"
    dialog = DialogSettings(active_images=100 if human else (100 if args.quick else args.active_images),
                            correct=25.0 if human else 20.0, wrong=-25.0 if human else -20.0, one_attribute=human)
    config = HierarchicalExperiment(batch_size=args.batch_size or (20 if args.quick else 100),
                                    init_batches=args.batches[0], train_batches=args.batches[1],
                                    test_batches=args.batches[2], dialog=dialog,
                                    classifier=AttributeNetSettings(epochs=10 if args.quick else 30), seed=args.seed)
    labels = attribute_matrix(world)
    sensitive = attribute_indices(args.sensitive, world.attributes)
    pools = policy_pools(labels, config.seed, config.split_fractions, sensitive)
    if any(len(images) < 2 for sides in pools.values() for images in sides.values()):
        raise SystemExit("error: a policy split has fewer than 2 images left (too small a world, or too many "
                         "sensitive attributes)")
    with progress_bar(total=config.classifier.epochs, desc="pretraining", unit="epoch", file=sys.stderr) as bar:
        pretrained = pretrain(features, labels, pools, config.classifier, progress=lambda: bar.update(1))
    print(f"attribute-net: mean per-attribute F1 {pretrained.validation['mean_f1']:.3f} (val), "
          f"{pretrained.test['mean_f1']:.3f} (test)", file=sys.stderr)

    requested = requested_condition(args)
    noisy = AnswerNoise(args.flip_rate, args.confusion_rate, parse_pairs(args.confusable, world.attributes))
    if args.grid:
        runs = [(c, False) for c in (Condition(d, c, a) for d in POLICY_KINDS for c in POLICY_KINDS
                                     for a in POLICY_KINDS)]
    elif human:
        runs = [(c, noise) for noise in (False, True) for c in (Condition(), requested)]
    else:
        runs = list(dict.fromkeys([(requested, False), (requested.without_clarification(), False),
                                   (Condition(), False), (Condition().without_clarification(), False)]))
    configs = {noise: replace(config, noise=noisy if noise else AnswerNoise()) for noise in (False, True)}
    results: dict[tuple[Condition, bool], list[list[HierarchicalDialog]]] = {}
    total = sum(configs[noise].dialogs(c) for c, noise in runs)
    started = time.monotonic()
    gave_up, progress = None, None
    with progress_bar(total=total, desc="dialogs", unit="dialog", file=sys.stderr) as bar:
        if args.bus:
            try:
                results, progress = run_on_services(args, settings, world, labels, pools, configs, runs, sensitive,
                                                    lambda: bar.update(1))
            except GaveUp as exc:  # a service stopped answering: keep and report what finished
                gave_up, results, progress = exc, finished_testing(exc.ledger, runs), exc.ledger.progress()
        else:
            for noise in (False, True):
                conditions = [c for c, n in runs if n == noise]
                if conditions:
                    batches = run_conditions(world, features, labels, pools, pretrained, configs[noise], conditions,
                                             args.jobs, lambda: bar.update(1))
                    results.update({(c, noise): b for c, b in batches.items()})
    wall_s = time.monotonic() - started
    ran = total if gave_up is None else sum(len(b.ended) for b in gave_up.ledger.batches)
    print(f"{'over the services' if args.bus else 'in-process'}: {ran} dialogs in {wall_s:.0f} s", file=sys.stderr)

    rows, per_batch = result_rows(results, config.test_batches)
    title = ("Table 7.1 analogue: static vs learned, without and with answer noise" if human else
             "Table 6.1 analogue" if args.grid else "Hierarchical policy, final test batch")
    table = Table(title=f"{title} ({settings.world}; * = not significantly worse than the best, Welch p >= 0.05)")
    for column in ("decision", "clarification", "AL", *(["noise"] if human else []), "success rate", "avg length",
                   "avg return", "clar.", "label q.", "example q.", "p vs best"):
        table.add_column(column, justify="left" if column in ("decision", "clarification", "AL", "noise") else "right")
    for row in rows:
        table.add_row(row["decision"], row["clarification"], row["al"], *(["yes" if row["noise"] else "no"] * human),
                      f"{row['success_rate']:.3f}{' *' if row['not_worse_than_best'] else ''}",
                      f"{row['avg_dialog_length']:.2f}", f"{row['avg_return']:.1f}", f"{row['clarifications']:.2f}",
                      f"{row['label_queries']:.2f}", f"{row['example_queries']:.2f}", f"{row['p_worse_than_best']:.3f}")
    Console(width=130).print(table)
    if gave_up is not None:
        print(f"INCOMPLETE: gave up ({gave_up}); the table has the conditions whose test batches all finished. "
              f"Finished:")
        for line in gave_up.ledger.summary(lambda c: f"  D {c['decision']} / C {c['clarification']} / AL {c['al']}"
                                                     f"{' (noise)' if c['noise'] else ''}"):
            print(line)
    if args.plots:
        shown = {c: b for (c, n), b in results.items() if not n and b}
        if args.grid:  # the figures of the best condition and the static ones
            best = max(shown, key=lambda c: np.mean([d.success for d in shown[c][-1]]))
            shown = {c: shown[c] for c in dict.fromkeys([best, Condition(), Condition().without_clarification()])
                     if c in shown}
        for path in plot_testing(shown, args.plots):
            print(f"wrote {path}", file=sys.stderr)
    document = {"experiment": "hierarchical", "complete": gave_up is None, "setup": args.setup,
                "world": settings.world, "seed": config.seed, "bus": args.bus, "wall_time_s": wall_s,
                "rows": rows, "batches": per_batch, "sensitive": [world.attributes[w] for w in sensitive],
                "attribute_net": {"val_mean_f1": pretrained.validation["mean_f1"],
                                  "test_mean_f1": pretrained.test["mean_f1"]}}
    if args.bus:
        document["progress"] = progress
    if gave_up is not None:
        document.update(partial_fields(gave_up))
    from services.simulator.experiments.partial import write_results
    return write_results("hierarchical", document, settings.run_dir, args.bus, args.json, gave_up)
