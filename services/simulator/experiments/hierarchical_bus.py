"""Chapter 6's experiment through the services (`opal experiment hierarchical --bus`).

The simulated user here plays each dialog over Zenoh. The dialog goes through the services:
- nlu finds W_d and the answers;
- grounding retrieves the active sets and computes the belief with the agent's attribute-net;
- selection computes J and the candidates;
- policy chooses with the agent's levels;
- the trainer pretrains and resets the agent at each phase's start (HierarchyReset), and after
  each batch (TrainBarrier) learns the classifier, the history and the levels from the
  logged dialogs, then announces "<agent>.hierarchy".

Every draw comes from the same (dialog seed, turn, purpose) as in-process, and every update
happens in the same order, so a condition gives the in-process experiment's dialogs.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from schemas.messages import DialogState, HierarchyReset, HierarchyState, Outcome, TrainBarrier
from services.grounding.attribute_belief import description_attributes
from services.policy.hierarchical_learned import Condition
from services.runtime.seeding import turn_rng
from services.simulator.experiments.hierarchical import DialogSettings, HierarchicalDialog, HierarchicalExperiment
from services.simulator.experiments.partial import Ledger
from services.trainer.hierarchy_model import hierarchy_model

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
            client.say(dataclasses.replace(act.state, turn=act.state.turn + 1), answer)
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
