"""Chapter 6's experiment (section 6.5): a hierarchical policy for clarification and active
learning in attribute-based image retrieval.

The split of section 6.5.1 is services/worlds/attribute_splits.py; pretraining and the
classifier's updates are services/skills/hierarchy/attribute_updates.py.

Then each condition (static or learned pi_D, pi_C, pi_AL) runs section 6.5.2's phases
(`run_condition`): initialisation (static policies with oracle clarifications act, the
learned levels learn), training and testing, in batches of dialogs (`run_phase`,
`run_dialog`); a learned condition may choose its rewards on policy_val first
(`run_condition_choosing_rewards`); through the services a condition runs the same phases
(`run_condition_on_bus`, `--bus`). `run_cli` runs the (seed, condition) pairs
(`run_seed_condition`, through reproduce.run_seeds), with the protocol's settings
(`protocol_config`: THESIS_CHAPTER6 or today's), the grid, chapter 7's setup, the Welch tests,
Table 6.1's comparison and the plots.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from schemas.messages import DialogState, HierarchyReset, HierarchyState, Outcome, TrainBarrier
from services.skills.hierarchy.attribute_belief import active_sets, description_attributes, guess, log_belief
from services.skills.hierarchy.attribute_net import AttributeNet, AttributeNetSettings
from services.skills.hierarchy.hierarchical_learned import POLICY_KINDS, Condition, HierarchicalPolicy, choose_turn
from services.skills.hierarchy.hierarchical_static import StaticHierarchySettings
from services.runtime.seeding import turn_rng
from services.skills.hierarchy.hierarchical_candidates import DescriptionHistory, Neighbourhood, TurnInputs, turn_candidates
from services.simulator.experiments.partial import GaveUp, Ledger
from services.simulator.noisy_answers import AnswerNoise
from services.skills.hierarchy.attribute_updates import AttributeKnowledge, Pretrained, pretrain, update_classifier
from services.skills.hierarchy.hierarchy_model import hierarchy_model
from services.worlds.attribute_splits import attribute_matrix, policy_split


# -- dialogs (section 6.4) ---------------------------------------------------------
@dataclass(frozen=True)
class DialogSettings:
    active_images: int = 1000  # K: the active test set (retrieved) and the active training set (random)
    max_turns: int = 20  # then the guess is forced
    correct: float = 20.0
    wrong: float = -20.0
    query: float = -1.0
    one_attribute: bool = False  # chapter 7: the description names one attribute, sampled from the target's
    # Not in the thesis: a Q-learning pi_D also learns, at each of its turns, the reward a guess would have earned
    # there (the simulator knows the target). Imitating a static policy that asks until the forced guess never
    # shows pi_D a guess, so without it Q(s, guess) keeps its initial value and every max over next actions with it.
    counterfactual_guess: bool = False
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
            if settings.counterfactual_guess and policy.decision.pending is not None:
                right = int(test[guess(inputs.log_b)]) == target
                policy.decision.pending.guess_reward = settings.correct if right else settings.wrong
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
    attributes_per_split: int | None = None  # instead of the fractions: this many new attributes per policy split ...
    max_prevalence: float = 1.0  # ... drawn among those holding for at most this share of the images
    calibration: str = "val"  # the split whose classifier-test images start the validation set
    batch_size: int = 100
    init_batches: int = 4
    train_batches: int = 4
    test_batches: int = 5
    dialog: DialogSettings = DialogSettings()
    static: StaticHierarchySettings = StaticHierarchySettings()
    classifier: AttributeNetSettings = AttributeNetSettings()
    noise: AnswerNoise = AnswerNoise()
    # (correct, wrong, per question) rewards a learned condition chooses from on policy_val dialogs; empty: `dialog`'s
    reward_grid: tuple[tuple[float, float, float], ...] = ()
    seed: int = 0

    def dialogs(self, condition: Condition) -> int:
        if not condition.learned:
            return self.test_batches * self.batch_size
        learning = self.init_batches + self.train_batches
        if self.reward_grid:  # each reward: learning and the policy_val testing phase; then policy_test once
            return (len(self.reward_grid) * (learning + self.test_batches) + self.test_batches) * self.batch_size
        return (learning + self.test_batches) * self.batch_size

    def split(self, labels: np.ndarray, sensitive: list[int]):
        """The policy splits' attributes and image pools (section 6.5.1) of this experiment's seed."""
        return policy_split(labels, self.seed, self.split_fractions, sensitive, self.attributes_per_split,
                            self.max_prevalence)


# Chapter 6's protocol in the thesis (sections 6.4-6.6), on the tabletop world:
THESIS_CHAPTER6 = HierarchicalExperiment(
    # 6.5.1 divides the attributes into four subsets, each policy split bringing new attributes. Tabletop has 43
    # attributes in 8 families, some holding for a third to three quarters of the objects; 3 per split among those
    # holding for at most 10 % (the categories and colours) give every split a pool of about 200-260 candidate
    # images and leave pretraining about half of the images (`split_attributes_bounded`).
    attributes_per_split=3, max_prevalence=0.1,
    calibration="pretrain",  # l.1054: thresholds and F1 on policy_pretrain's classifier_test, then expanded
    batch_size=100, init_batches=4, train_batches=4, test_batches=5,  # 6.5.2, 6.6: 4 / 4 / 5 batches of 100
    # Table 6.1: dialogs are at most 20 turns, the guess included (the A3C decision rows all end at 20.0); the
    # static decision policy asks until then (its 20.0 turns, l.1238-1246)
    dialog=DialogSettings(max_turns=19), static=StaticHierarchySettings(length=19),
    # l.1082, 1192: the rewards are hyperparameters chosen for the highest success on policy_val dialogs
    reward_grid=((20.0, -20.0, -1.0), (20.0, -20.0, -0.5), (20.0, -20.0, -0.1)),
)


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


def environment(world, features, labels, pools, pretrained: Pretrained, config: HierarchicalExperiment,
                split: str) -> Environment:
    """A phase's environment on a policy split: the pretrained classifier (a copy) and its labels."""
    import copy
    return Environment(world, features, labels, pools[split], copy.deepcopy(pretrained.net),
                       pretrained.validation["f1"],
                       AttributeKnowledge.from_pretraining(labels, pools, calibration=pretrained.calibration),
                       config.dialog, config.noise)


def learn_condition(world, features, labels, pools, pretrained: Pretrained, config: HierarchicalExperiment,
                    condition: Condition, on_dialog=lambda: None
                    ) -> tuple[HierarchicalPolicy, dict[str, list[list[HierarchicalDialog]]]]:
    """The condition's policy after section 6.5.2's learning phases, frozen: initialised from
    static dialogs with oracle clarifications, then trained on-policy, on the train split. Only
    static policies: nothing to learn."""
    policy = condition.policy(config.static, config.seed)
    results = {}
    if condition.learned:
        env = environment(world, features, labels, pools, pretrained, config, "train")
        policy.imitate = True
        results["initialisation"] = run_phase(env, policy, config, config.init_batches, "initialisation", on_dialog)
        policy.imitate = False
        results["training"] = run_phase(env, policy, config, config.train_batches, "training", on_dialog)
        policy.freeze()
    return policy, results


TESTING_PHASES = {"val": "validation", "test": "testing"}


def test_policy(world, features, labels, pools, pretrained: Pretrained, config: HierarchicalExperiment,
                policy: HierarchicalPolicy, split: str, on_dialog=lambda: None) -> list[list[HierarchicalDialog]]:
    """The testing phase on a split ("val": hyperparameters are chosen on it; "test": the
    reported one), the classifier reset to its pretrained state. A frozen policy is not changed
    by it, so every split meets the same policy."""
    return run_phase(environment(world, features, labels, pools, pretrained, config, split), policy, config,
                     config.test_batches, TESTING_PHASES[split], on_dialog)


def run_condition(world, features, labels, pools, pretrained: Pretrained, config: HierarchicalExperiment,
                  condition: Condition, on_dialog=lambda: None) -> dict[str, list[list[HierarchicalDialog]]]:
    """Section 6.5.2's phases after pretraining: learning (`learn_condition`), then testing on
    policy_test with the classifier reset to its pretrained state."""
    policy, results = learn_condition(world, features, labels, pools, pretrained, config, condition, on_dialog)
    results["testing"] = test_policy(world, features, labels, pools, pretrained, config, policy, "test", on_dialog)
    return results


def reward_label(rewards) -> str:
    return "/".join(f"{r:g}" for r in rewards)


def run_condition_choosing_rewards(world, features, labels, pools, pretrained: Pretrained,
                                   config: HierarchicalExperiment, condition: Condition, on_dialog=lambda: None
                                   ) -> tuple[dict[str, list[list[HierarchicalDialog]]], dict | None]:
    """`run_condition`; a learned condition with `config.reward_grid` learns once per reward,
    each is tested on policy_val, and the one with the highest success over the policy_val
    testing batches (l.1082: "the maximum dialog success rate within this dialog length on
    validation data"; the first of equals) is tested on policy_test: never chosen on
    policy_test. Returns the results (with the chosen reward's "validation" batches) and the
    choice (None without a grid)."""
    if not condition.learned or not config.reward_grid:
        return run_condition(world, features, labels, pools, pretrained, config, condition, on_dialog), None
    tried = {}
    for rewards in config.reward_grid:
        correct, wrong, query = rewards
        rewarded = replace(config, dialog=replace(config.dialog, correct=correct, wrong=wrong, query=query))
        policy, results = learn_condition(world, features, labels, pools, pretrained, rewarded, condition, on_dialog)
        results["validation"] = test_policy(world, features, labels, pools, pretrained, rewarded, policy, "val",
                                            on_dialog)
        success = float(np.mean([d.success for batch in results["validation"] for d in batch]))
        tried[tuple(rewards)] = (success, rewarded, policy, results)
    chosen = max(tried, key=lambda r: tried[r][0])
    _, rewarded, policy, results = tried[chosen]
    results["testing"] = test_policy(world, features, labels, pools, pretrained, rewarded, policy, "test", on_dialog)
    return results, {"rewards": list(chosen), "validation_success": {reward_label(r): t[0] for r, t in tried.items()}}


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


# -- over the services (`opal experiment hierarchical --bus`) ----------------------------
# The simulated user here plays each dialog over Zenoh. The dialog goes through the services:
# - nlu finds W_d and the answers;
# - grounding retrieves the active sets and computes the belief with the agent's attribute-net;
# - selection computes J and the candidates;
# - policy chooses with the agent's levels;
# - the trainer pretrains and resets the agent at each phase's start (HierarchyReset), and after
#   each batch (TrainBarrier) learns the classifier, the history and the levels from the
#   logged dialogs, then announces "<agent>.hierarchy".
#
# Every draw comes from the same (dialog seed, turn, purpose) as in-process, and every update
# happens in the same order, so a condition gives the in-process experiment's dialogs.

HIERARCHY_SERVICES = ["grounding", "selection", "policy"]  # every one acts with "<agent>.hierarchy"


def description_text(world, target: int, one_attribute: bool, user: np.random.Generator) -> str:
    """The user's description; with one_attribute, the name of one of its attributes (chapter 7)."""
    text = world.describe(target, user)
    described = description_attributes(text, world.synonyms)
    if one_attribute and described:
        return described[int(user.integers(len(described)))]
    return text


def answer_text(query, world_labels: np.ndarray, target: int, train_images: np.ndarray, noise,
                rng: np.random.Generator) -> str:
    """The simulated user's answer to a clarification, label or example query."""
    if query.kind == "clarify":
        return "yes" if noise.answer(world_labels[target], query.attribute, rng) else "no"
    if query.kind == "label":
        return "yes" if noise.answer(world_labels[int(train_images[query.image])], query.attribute, rng) else "no"
    having = train_images[world_labels[train_images, query.attribute] == 1]
    return f"this one: {int(rng.choice(having))}" if len(having) else "none of these"


def run_dialog_on_bus(client, world, labels: np.ndarray, pools: dict, config: HierarchicalExperiment, agent: str,
                      phase: str, split: str, seed: str, session: str, sensitive: list[int],
                      timeout: float = 120.0) -> HierarchicalDialog:
    settings = config.dialog
    user = turn_rng(seed, "user")
    target = int(user.choice(pools[split]["classifier-test"]))
    text = description_text(world, target, settings.one_attribute, user)
    imitating = phase == "initialisation"
    state = DialogState(session=session, agent=agent, round=0, training=phase != "testing", test_objects=[],
                        train_objects=[], phase=phase, hierarchy=HierarchyState(
                            dialog_seed=seed, split=split, split_seed=config.seed,
                            split_fractions=list(config.split_fractions), sensitive=list(sensitive),
                            max_turns=settings.max_turns, active_images=settings.active_images,
                            one_attribute=settings.one_attribute, oracle_target=target if imitating else -1,
                            oracle_truth=[int(v) for v in labels[target]] if imitating else []))
    client.open(session)
    try:
        client.say(state, text)
        while True:
            act = client.wait_act(session, timeout)
            h = act.state.hierarchy
            if act.act == "guess":
                outcome = Outcome(state=act.state, target=target, guess=act.guess, success=act.guess == target)
                client.report(outcome)
                return finished_dialog(outcome, settings)
            train_images = pools[split]["classifier-train"][h.train_positions]
            answer = answer_text(h.pending, labels, target, train_images, config.noise,
                                 turn_rng(seed, act.state.turn, "answer"))
            client.say(replace(act.state, turn=act.state.turn + 1), answer)
    finally:
        client.close(session)


def finished_dialog(outcome: Outcome, settings: DialogSettings) -> HierarchicalDialog:
    """The dialog as the in-process experiment records it, from its outcome."""
    h = outcome.state.hierarchy
    kinds = [q.kind for q in h.asked]
    turns = outcome.state.turn + 1
    reward = (settings.correct if outcome.success else settings.wrong) + settings.query * (turns - 1)
    return HierarchicalDialog(outcome.success, turns, reward, outcome.target in h.test_images, kinds.count("clarify"),
                              kinds.count("label"), kinds.count("example"),
                              [(lab.image, lab.attribute, lab.value) for lab in h.labels], list(h.described),
                              outcome.target)


def run_condition_on_bus(client, world, labels: np.ndarray, pools: dict, config: HierarchicalExperiment,
                         condition: Condition, run_id: str, sensitive: list[int], concurrency: int = 8,
                         on_dialog=lambda: None, timeout: float | None = None, ledger: Ledger | None = None,
                         recorded_as: dict | None = None) -> dict[str, list[list[HierarchicalDialog]]]:
    """The phases of `run_condition` through the services: the trainer resets the agent at the
    start of initialisation (learned conditions) and of testing, and learns after every batch.
    `timeout`: how long the trainer is waited for (default: the client's trainer_timeout). Every
    batch is recorded in `ledger` (labelled with `recorded_as`, default: the condition) as it goes."""
    ledger = ledger or Ledger()
    recorded_as = recorded_as or condition_labels(condition)
    agent = f"{run_id}-{condition.decision}-{condition.clarification}-{condition.al}"
    model = hierarchy_model(agent)
    settings = config.dialog
    phases = [("initialisation", "train", config.init_batches), ("training", "train", config.train_batches),
              ("testing", "test", config.test_batches)]
    results = {}
    for phase, split, batches in phases:
        if phase != "testing" and not condition.learned:
            continue
        if phase != "training":
            reset = HierarchyReset(agent=agent, request=f"{agent}/reset/{phase}", phase=phase,
                                   levels=[condition.decision, condition.clarification, condition.al],
                                   seed=config.seed, split_seed=config.seed,
                                   split_fractions=list(config.split_fractions), sensitive=list(sensitive),
                                   pretrain_epochs=config.classifier.epochs,
                                   rewards=[settings.correct, settings.wrong, settings.query])
            ledger.wait(lambda: client.await_versions(reset, reset.request, {model: HIERARCHY_SERVICES}, timeout))
        done = []
        for number in range(batches):
            batch = ledger.batch(recorded_as, phase, number, config.batch_size)
            sessions = [f"{agent}-{phase[:4]}{number}-d{i:03d}" for i in range(config.batch_size)]

            def one(i: int) -> HierarchicalDialog:
                dialog = run_dialog_on_bus(client, world, labels, pools, config, agent, phase, split,
                                           f"{config.seed}/{phase}/{number}/{i}", sessions[i], sensitive)
                on_dialog()
                return dialog
            done.append(ledger.run(batch, one, concurrency, lambda i, outcome: finished_dialog(outcome, settings)))
            batch_id = f"{config.seed}/{phase}/{number}"
            ledger.barrier(batch, lambda: client.await_versions(
                TrainBarrier(agent=agent, batch=batch_id, sessions=sessions, policy=model), batch_id,
                {model: HIERARCHY_SERVICES}, timeout))
        results[phase] = done
    return results


def condition_labels(condition: Condition, noise: bool = False) -> dict:
    """How results.json names a condition's batches."""
    return {"decision": condition.decision, "clarification": condition.clarification, "al": condition.al,
            "noise": noise}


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
    condition = Condition(args.decision or "static", args.clarification or "static", args.al or "static")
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

    from services.runtime.deployment import deployment
    from services.worlds.context import cache_features

    print(f"over the services in ns {settings.ns} (run dir {settings.run_dir})", file=sys.stderr)
    stamp = time.strftime("%H%M%S")
    ledger = Ledger()
    with deployment(settings, skills="hierarchy", timeout=args.timeout, trainer_timeout=args.trainer_timeout,
                    warm=cache_features) as running:
        done = ledger.join([lambda c=c, noise=noise: run_condition_on_bus(
            running.client, world, labels, pools, configs[noise], c, f"h{stamp}{'n' if noise else ''}", sensitive,
            args.concurrency, on_dialog, ledger=ledger, recorded_as=condition_labels(c, noise))
            for c, noise in runs])
    return {run: result["testing"] for run, result in zip(runs, done)}, ledger.progress()


def finished_testing(ledger, runs) -> dict:
    """Each run's testing batches whose every dialog ended, from the ledger of an experiment that gave up."""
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


# -- seeds x conditions, and the Table 6.1 comparison ------------------------------------------
# Table 6.1 (final test batch): (decision, clarification, active learning) -> (success, average dialog length)
TABLE_6_1 = {
    ("q", "q", "q"): (0.12, 15.45), ("q", "q", "a3c"): (0.18, 16.96), ("q", "q", "static"): (0.14, 11.83),
    ("q", "a3c", "q"): (0.06, 1.0), ("q", "a3c", "a3c"): (0.33, 9.4), ("q", "a3c", "static"): (0.15, 14.16),
    ("q", "static", "q"): (0.17, 13.96), ("q", "static", "a3c"): (0.09, 1.0), ("q", "static", "static"): (0.17, 3.81),
    ("a3c", "q", "q"): (0.09, 20.0), ("a3c", "q", "a3c"): (0.19, 20.0), ("a3c", "q", "static"): (0.17, 20.0),
    ("a3c", "a3c", "q"): (0.13, 20.0), ("a3c", "a3c", "a3c"): (0.09, 20.0), ("a3c", "a3c", "static"): (0.15, 20.0),
    ("a3c", "static", "q"): (0.12, 20.0), ("a3c", "static", "a3c"): (0.13, 20.0),
    ("a3c", "static", "static"): (0.16, 20.0),
    ("static", "q", "q"): (0.29, 20.0), ("static", "q", "a3c"): (0.24, 20.0), ("static", "q", "static"): (0.1, 20.0),
    ("static", "a3c", "q"): (0.24, 20.0), ("static", "a3c", "a3c"): (0.27, 20.0),
    ("static", "a3c", "static"): (0.14, 20.0), ("static", "static", "q"): (0.15, 20.0),
    ("static", "static", "a3c"): (0.16, 20.0), ("static", "static", "static"): (0.17, 20.0),
}
# The thesis protocol's conditions: Table 6.1's best cell, its fully Q-learned cell and the fully static one (and
# the static one without clarifications, which costs little); `--ablations` adds the learned ones without.
THESIS_CONDITIONS = (Condition("q", "a3c", "a3c"), Condition("q", "q", "q"), Condition(),
                     Condition().without_clarification())


def row_name(condition: Condition) -> str:
    """Table 6.1's row: "Q/A3C/A3C" (decision / clarification / active learning); "static" for the fully static."""
    if condition == Condition():
        return "static"
    return "/".join({"q": "Q", "a3c": "A3C", "static": "Static", "none": "none"}[kind]
                    for kind in (condition.decision, condition.clarification, condition.al))


@dataclass(frozen=True)
class SeedRuns:
    """What every (seed, condition, noise) run shares; picklable, for `reproduce.run_seeds`."""
    world: object
    features: np.ndarray
    labels: np.ndarray
    sensitive: tuple[int, ...]
    configs: dict  # noise (bool) -> HierarchicalExperiment (its seed is the run's)
    pools: dict  # seed -> its split's pools (section 6.5.1)
    pretrained: dict  # seed -> its pretrained classifier (`pretrain_seed`), shared by the seed's conditions


def pretrain_seed(shared: SeedRuns, seed: int) -> Pretrained:
    """A seed's pretraining phase (section 6.5.2); answer noise does not change it."""
    config = shared.configs[False]
    return pretrain(shared.features, shared.labels, shared.pools[seed], config.classifier,
                    calibration=config.calibration)


def split_report(labels: np.ndarray, attributes: dict, pools: dict, names: list[str], active_images: int) -> dict:
    """Each policy split's new attributes with their share of its candidate images, and the pool
    sizes; `candidates`: the active test set of a dialog on that split (min(K, classifier-test))."""
    from services.worlds.attribute_splits import POLICY_SPLITS
    report = {}
    for split in POLICY_SPLITS:
        test_pool = pools[split]["classifier-test"]
        report[split] = {"classifier_train": len(pools[split]["classifier-train"]),
                         "classifier_test": len(test_pool), "candidates": min(active_images, len(test_pool))}
        if split != "pretrain":
            report[split]["attributes"] = {names[w]: float(labels[test_pool, w].mean()) if len(test_pool) else 0.0
                                           for w in attributes[split]}
    return report


def run_seed_condition(shared: SeedRuns, item: tuple[int, Condition, bool]) -> dict:
    """One seed of one condition: on the seed's split and pretrained classifier, the phases with
    the reward choice (`run_condition_choosing_rewards`)."""
    import time
    started, cpu = time.monotonic(), time.process_time()
    seed, condition, noise = item
    config = replace(shared.configs[noise], seed=seed)
    pools, pretrained = shared.pools[seed], shared.pretrained[seed]
    results, choice = run_condition_choosing_rewards(shared.world, shared.features, shared.labels, pools, pretrained,
                                                     config, condition)
    learning = {phase: [batch_row(condition, batch) for batch in results[phase]]
                for phase in ("initialisation", "training", "validation") if phase in results}
    return {"seed": seed, "condition": condition, "noise": noise, "testing": results["testing"],
            "learning": learning, "reward_choice": choice, "dialogs": config.dialogs(condition),
            "wall_s": time.monotonic() - started, "cpu_s": time.process_time() - cpu,
            "attribute_net": {"calibration": pretrained.calibration,
                              "calibration_mean_f1": float(pretrained.validation["mean_f1"]),
                              "calibration_f1_above_0": int((np.asarray(pretrained.validation["f1"]) > 0).sum()),
                              "test_mean_f1": float(pretrained.test["mean_f1"])}}


def final_outcomes(batches: list[list[HierarchicalDialog]]) -> tuple[list[float], list[float]]:
    return [float(d.success) for d in batches[-1]], [float(d.turns) for d in batches[-1]]


def table_6_1_comparison(by_run: dict[tuple[Condition, bool], dict[int, list[list[HierarchicalDialog]]]]
                         ) -> tuple[list, list[str], dict]:
    """The Comparison cells (success and dialog length of the final test batch, mean over seeds
    with its 95 % interval, thesis beside), Welch's t-test of each condition against the static
    one on the final-batch dialogs of all seeds, and the per-batch curves."""
    from services.simulator.experiments.reproduce import Comparison, mean_ci95, welch_p
    comparisons, tests, curves = [], [], {"success": {}, "dialog length": {}}
    runs = {c: seeds for (c, noise), seeds in by_run.items() if not noise}
    static = runs.get(Condition())
    for condition, seeds in runs.items():
        name, thesis = row_name(condition), TABLE_6_1.get((condition.decision, condition.clarification, condition.al))
        finals = {seed: final_outcomes(batches) for seed, batches in seeds.items()}
        for metric, index in (("success", 0), ("dialog length", 1)):
            ours = mean_ci95([float(np.mean(f[index])) for f in finals.values()])
            comparisons.append(Comparison("6.1", name, metric, None if thesis is None else thesis[index], ours))
        curves["success"][name] = [[float(np.mean([d.success for d in b])) for b in batches]
                                   for batches in seeds.values()]
        curves["dialog length"][name] = [[float(np.mean([d.turns for d in b])) for b in batches]
                                         for batches in seeds.values()]
        if static is not None and condition != Condition():
            mine = [s for f in finals.values() for s in f[0]]
            theirs = [s for batches in static.values() for s in final_outcomes(batches)[0]]
            p = welch_p(mine, theirs)
            tests.append(f"{name} vs static, success on the final test batch ({len(mine)} vs {len(theirs)} dialogs "
                         f"over {len(seeds)} seeds): {np.mean(mine):.3f} vs {np.mean(theirs):.3f}, Welch p = "
                         + ("undefined" if p is None else f"{p:.3g}"))
    return comparisons, tests, curves


def protocol_config(args, human: bool) -> HierarchicalExperiment:
    """The experiment's settings: chapter 6's thesis protocol (THESIS_CHAPTER6) or today's
    (`--protocol current`, and chapter 7's setup), each overridden by the flags given."""
    if args.protocol == "thesis" and not human:
        config = THESIS_CHAPTER6
        dialog = replace(config.dialog, active_images=args.active_images or (100 if args.quick else 1000),
                         counterfactual_guess=args.counterfactual_guess)
        config = replace(config, dialog=dialog, batch_size=args.batch_size or (20 if args.quick else config.batch_size),
                         classifier=AttributeNetSettings(epochs=10 if args.quick else 30), seed=args.seed)
        if args.batches:
            config = replace(config, init_batches=args.batches[0], train_batches=args.batches[1],
                             test_batches=args.batches[2])
        if args.rewards is not None:
            config = replace(config, reward_grid=args.rewards)
        return config
    batches = args.batches or [4, 4, 5]
    dialog = DialogSettings(active_images=100 if human else (args.active_images or (100 if args.quick else 1000)),
                            correct=25.0 if human else 20.0, wrong=-25.0 if human else -20.0, one_attribute=human,
                            counterfactual_guess=args.counterfactual_guess)
    return HierarchicalExperiment(batch_size=args.batch_size or (20 if args.quick else 100),
                                  init_batches=batches[0], train_batches=batches[1], test_batches=batches[2],
                                  dialog=dialog, reward_grid=args.rewards or (),
                                  classifier=AttributeNetSettings(epochs=10 if args.quick else 30), seed=args.seed)


def cli_settings(args, human: bool):
    """The run's Settings: the deployment's for --bus (refused for what runs in-process only), else the flags'."""
    from services.runtime.settings import Settings
    if args.setup == "human-study" and args.protocol == "thesis":
        raise SystemExit("error: --setup human-study --protocol thesis runs in-process only (its random candidates "
                         "are drawn with the target); over the services use --protocol current")
    if not args.bus:
        return Settings.from_args(args)
    if args.protocol == "thesis" and not human:
        raise SystemExit("error: chapter 6's thesis protocol runs in-process; with --bus use --protocol current")
    if args.counterfactual_guess:
        raise SystemExit("error: --counterfactual-guess runs in-process only")
    from services.runtime.deployment import experiment_settings
    return experiment_settings(args, "hierarchical")


def seed_splits(config: HierarchicalExperiment, world, labels: np.ndarray, sensitive: list[int], seeds: list[int]
                ) -> dict[int, dict]:
    """Each seed's policy split: its pools, its `split_report` and its silent attributes."""
    from services.worlds.attribute_splits import silent_attributes
    splits = {}
    for seed in seeds:
        attributes, pools = replace(config, seed=seed).split(labels, sensitive)
        if any(len(images) < 2 for sides in pools.values() for images in sides.values()):
            raise SystemExit("error: a policy split has fewer than 2 images left (too small a world, or too many "
                             "sensitive attributes)")
        splits[seed] = {"pools": pools, "report": split_report(labels, attributes, pools, world.attributes,
                                                               config.dialog.active_images),
                        "silent": [(split, world.attributes[w]) for split, w in
                                   silent_attributes(labels, attributes, pools)]}
    return splits


def cli_runs(args, human: bool) -> list[tuple[Condition, bool]]:
    """The (condition, answer noise) pairs to run: the grid, chapter 7's static and learned with and
    without noise, the thesis protocol's conditions, or the requested one and the static one, each
    also without clarifications."""
    requested = requested_condition(args)
    explicit = any(getattr(args, level) is not None for level in ("decision", "clarification", "al"))
    if args.grid:
        return [(c, False) for c in (Condition(d, c, a) for d in POLICY_KINDS for c in POLICY_KINDS
                                     for a in POLICY_KINDS)]
    if human:
        return [(c, noise) for noise in (False, True) for c in (Condition(), requested)]
    if args.protocol == "thesis" and not explicit:
        conditions = [*THESIS_CONDITIONS, *([Condition("q", "a3c", "a3c").without_clarification(),
                                              Condition("q", "q", "q").without_clarification()]
                                             if args.ablations else [])]
        return [(c, False) for c in conditions]
    return list(dict.fromkeys([(requested, False), (requested.without_clarification(), False),
                               (Condition(), False), (Condition().without_clarification(), False)]))


@dataclass
class CliRuns:
    """What run_cli's runs gave: each run's test batches by seed, the in-process runs' results
    (`run_seed_condition`'s), how many dialogs ran, and over the bus its progress and whether it gave up."""
    by_run: dict[tuple[Condition, bool], dict[int, list[list[HierarchicalDialog]]]]
    seed_results: list[dict]
    dialogs: int
    gave_up: GaveUp | None = None
    progress: list[dict] | None = None


def run_cli_on_services(args, settings, world, labels: np.ndarray, pools: dict, configs: dict,
                        runs: list[tuple[Condition, bool]], sensitive: list[int], seed: int) -> CliRuns:
    """`run_on_services` with a progress bar; when it gives up, the test batches that finished."""
    import sys

    from services.progress import progress_bar
    total = sum(configs[noise].dialogs(c) for c, noise in runs)
    gave_up = None
    with progress_bar(total=total, desc="dialogs", unit="dialog", file=sys.stderr) as bar:
        try:
            results, progress = run_on_services(args, settings, world, labels, pools, configs, runs, sensitive,
                                                lambda: bar.update(1))
        except GaveUp as exc:  # a service stopped answering: keep and report what finished
            gave_up, results, progress = exc, finished_testing(exc.ledger, runs), exc.ledger.progress()
    by_run = {run: {seed: batches} for run, batches in results.items()}
    ran = total if gave_up is None else sum(len(b.ended) for b in gave_up.ledger.batches)
    return CliRuns(by_run, [], ran, gave_up, progress)


def run_cli_in_process(args, world, features, labels: np.ndarray, splits: dict[int, dict], configs: dict,
                       runs: list[tuple[Condition, bool]], sensitive: list[int], seeds: list[int]) -> CliRuns:
    """Every seed's pretraining, then every (seed, condition, noise) run, in --jobs processes."""
    import sys
    from functools import partial

    from services.progress import progress_bar
    from services.simulator.experiments.reproduce import run_seeds
    items = [(seed, c, noise) for seed in seeds for c, noise in runs]
    shared = SeedRuns(world, features, labels, tuple(sensitive), configs,
                      {seed: splits[seed]["pools"] for seed in seeds}, {})
    with progress_bar(total=len(seeds), desc="pretraining (seeds)", unit="seed", file=sys.stderr) as bar:
        pretrained = run_seeds(partial(pretrain_seed, shared), seeds, args.jobs, lambda: bar.update(1))
    job = partial(run_seed_condition, replace(shared, pretrained=dict(zip(seeds, pretrained))))
    with progress_bar(total=len(items), desc="runs (seed x condition)", unit="run", file=sys.stderr) as bar:
        seed_results = run_seeds(job, items, args.jobs, lambda: bar.update(1))
    by_run: dict[tuple[Condition, bool], dict[int, list[list[HierarchicalDialog]]]] = {run: {} for run in runs}
    for result in seed_results:
        by_run[(result["condition"], result["noise"])][result["seed"]] = result["testing"]
    return CliRuns(by_run, seed_results, sum(configs[noise].dialogs(c) for _, c, noise in items))


def seed_rows(by_run: dict, seeds: list[int], test_batches: int) -> tuple[list[dict], list[dict]]:
    """`result_rows` of every seed, each row with its seed."""
    rows, per_batch = [], []
    for seed in seeds:
        rows_of_seed, batches_of_seed = result_rows({run: b[seed] for run, b in by_run.items() if seed in b},
                                                    test_batches)
        rows += [{**row, "seed": seed} for row in rows_of_seed]
        per_batch += [{**row, "seed": seed} for row in batches_of_seed]
    return rows, per_batch


def print_rows(rows: list[dict], args, human: bool, world_name: str) -> None:
    from rich.console import Console
    from rich.table import Table
    title = ("Table 7.1 analogue: static vs learned, without and with answer noise" if human else
             "Table 6.1 analogue" if args.grid else "Hierarchical policy, final test batch")
    table = Table(title=f"{title} ({world_name}; * = not significantly worse than the best, Welch p >= 0.05)")
    for column in ("seed", "decision", "clarification", "AL", *(["noise"] if human else []), "success rate",
                   "avg length", "avg return", "clar.", "label q.", "example q.", "p vs best"):
        table.add_column(column, justify="left" if column in ("decision", "clarification", "AL", "noise") else "right")
    for row in rows:
        table.add_row(str(row["seed"]), row["decision"], row["clarification"], row["al"],
                      *(["yes" if row["noise"] else "no"] * human),
                      f"{row['success_rate']:.3f}{' *' if row['not_worse_than_best'] else ''}",
                      f"{row['avg_dialog_length']:.2f}", f"{row['avg_return']:.1f}", f"{row['clarifications']:.2f}",
                      f"{row['label_queries']:.2f}", f"{row['example_queries']:.2f}", f"{row['p_worse_than_best']:.3f}")
    Console(width=140).print(table)


def report_table_6_1(args, human: bool, done: CliRuns, config: HierarchicalExperiment, seeds: list[int], run_dir
                     ) -> tuple[list, list[str]]:
    """Over the runs whose test batches all finished, Table 6.1's comparison and Welch tests,
    printed and written to the report directory; none for chapter 7's setup."""
    import sys

    from services.simulator.experiments.reproduce import comparison_markdown, report_directory, write_report
    complete_runs = {run: b for run, b in done.by_run.items() if b and all(len(x) == config.test_batches
                                                                            for x in b.values())}
    comparison, tests, curves = ([], [], {}) if human else table_6_1_comparison(complete_runs)
    if comparison:
        print(comparison_markdown(comparison))
        for line in tests:
            print(f"- {line}")
        directory = report_directory(args, run_dir, "hierarchical")
        for path in write_report(directory, f"Table 6.1 ({args.protocol} protocol, {len(seeds)} seeds)", comparison,
                                 curves, tests):
            print(f"wrote {path}", file=sys.stderr)
    return comparison, tests


def plot_first_seed(args, by_run: dict, seed: int) -> None:
    """`plot_testing` of the seed's runs without answer noise; of the grid, the best and the static ones."""
    import sys
    shown = {c: b[seed] for (c, n), b in by_run.items() if not n and b.get(seed)}
    if args.grid:  # the figures of the best condition and the static ones
        best = max(shown, key=lambda c: np.mean([d.success for d in shown[c][-1]]))
        shown = {c: shown[c] for c in dict.fromkeys([best, Condition(), Condition().without_clarification()])
                 if c in shown}
    for path in plot_testing(shown, args.plots):
        print(f"wrote {path}", file=sys.stderr)


def results_document(args, settings, world, config: HierarchicalExperiment, sensitive: list[int], seeds: list[int],
                     splits: dict[int, dict], done: CliRuns, wall_s: float, rows: list[dict], per_batch: list[dict],
                     comparison: list, tests: list[str]) -> dict:
    """results.json."""
    from services.simulator.experiments.partial import partial_fields
    document = {"experiment": "hierarchical", "protocol": args.protocol, "complete": done.gave_up is None,
                "setup": args.setup, "world": settings.world, "seed": config.seed, "seeds": seeds, "bus": args.bus,
                "wall_time_s": wall_s, "rows": rows, "batches": per_batch,
                "sensitive": [world.attributes[w] for w in sensitive],
                "settings": {"batch_size": config.batch_size,
                             "batches": [config.init_batches, config.train_batches, config.test_batches],
                             "active_images": config.dialog.active_images, "max_turns": config.dialog.max_turns,
                             "static_length": config.static.length, "calibration": config.calibration,
                             "attributes_per_split": config.attributes_per_split,
                             "max_prevalence": config.max_prevalence, "split_fractions": list(config.split_fractions),
                             "reward_grid": [list(r) for r in config.reward_grid],
                             "counterfactual_guess": config.dialog.counterfactual_guess,
                             "rewards": [config.dialog.correct, config.dialog.wrong, config.dialog.query]},
                "splits": {str(seed): {**splits[seed]["report"], "silent": splits[seed]["silent"]} for seed in seeds},
                "comparison": [asdict(c) for c in comparison], "tests": tests,
                "runs": [{"seed": r["seed"], "decision": r["condition"].decision,
                          "clarification": r["condition"].clarification, "al": r["condition"].al, "noise": r["noise"],
                          "reward_choice": r["reward_choice"], "learning": r["learning"], "dialogs": r["dialogs"],
                          "wall_s": r["wall_s"], "cpu_s": r["cpu_s"]} for r in done.seed_results],
                "attribute_net": {str(r["seed"]): r["attribute_net"] for r in done.seed_results}}
    if args.bus:
        document["progress"] = done.progress
    if done.gave_up is not None:
        document.update(partial_fields(done.gave_up))
    return document


def run_cli(args) -> int:
    import sys
    import time

    from services.simulator.experiments.partial import write_results
    from services.worlds.context import world_and_features

    human = args.setup == "human-study"
    settings = cli_settings(args, human)
    world, features = world_and_features(settings, progress=True)
    config = protocol_config(args, human)
    labels = attribute_matrix(world)
    sensitive = attribute_indices(args.sensitive, world.attributes)
    # the world is the one of --seed; each seed draws its own split, users, and learners' initialisation
    seeds = [config.seed] if args.bus else list(range(config.seed, config.seed + max(1, args.seeds)))
    splits = seed_splits(config, world, labels, sensitive, seeds)
    first = splits[seeds[0]]["report"]
    print(f"split (seed {seeds[0]}): " + "; ".join(
        f"{split} {', '.join(first[split].get('attributes', {})) or '-'}: {first[split]['candidates']} candidates"
        for split in ("train", "val", "test")), file=sys.stderr)

    runs = cli_runs(args, human)
    noisy = AnswerNoise(args.flip_rate, args.confusion_rate, parse_pairs(args.confusable, world.attributes))
    configs = {noise: replace(config, noise=noisy if noise else AnswerNoise()) for noise in (False, True)}
    started, process_started = time.monotonic(), time.process_time()
    if args.bus:
        done = run_cli_on_services(args, settings, world, labels, splits[seeds[0]]["pools"], configs, runs,
                                   sensitive, seeds[0])
    else:
        done = run_cli_in_process(args, world, features, labels, splits, configs, runs, sensitive, seeds)
    wall_s = time.monotonic() - started
    print(f"{'over the services' if args.bus else 'in-process'}: {done.dialogs} dialogs in {wall_s:.0f} s "
          f"({time.process_time() - process_started:.0f} s of this process' CPU)", file=sys.stderr)

    rows, per_batch = seed_rows(done.by_run, seeds, config.test_batches)
    print_rows(rows, args, human, settings.world)
    if done.gave_up is not None:
        print(f"INCOMPLETE: gave up ({done.gave_up}); the table has the conditions whose test batches all finished. "
              f"Finished:")
        for line in done.gave_up.ledger.summary(lambda c: f"  D {c['decision']} / C {c['clarification']} / "
                                                          f"AL {c['al']}{' (noise)' if c['noise'] else ''}"):
            print(line)
    comparison, tests = report_table_6_1(args, human, done, config, seeds, settings.run_dir)
    if args.plots:
        plot_first_seed(args, done.by_run, seeds[0])
    document = results_document(args, settings, world, config, sensitive, seeds, splits, done, wall_s, rows,
                                per_batch, comparison, tests)
    return write_results("hierarchical", document, settings.run_dir, args.bus, args.json, done.gave_up)
