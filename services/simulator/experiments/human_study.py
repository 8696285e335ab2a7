"""Chapter 7's experiment in simulation (sections 7.1-7.3, Table 7.1): the static hierarchical
policy against a learned one, in chapter 7's simpler task, without and with answer noise.

A seed's job (`run_seed`) builds the world of that seed, pretrains the attribute-net and runs
chapter 6's phases (services/simulator/experiments/hierarchical.py: `run_condition`) for the
static and the learned condition, each without and with noise. `run_cli` runs the seeds, compares
the final test batches with Table 7.1 (95 % intervals over seeds, Welch's t-test learned vs
static) and writes the results JSON and the report.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from services.policy.hierarchical_learned import Condition
from services.policy.hierarchical_static import StaticHierarchySettings
from services.simulator.experiments.hierarchical import DialogSettings, HierarchicalDialog, HierarchicalExperiment


@dataclass(frozen=True)
class HumanStudyProtocol:
    """What `--setup human-study --protocol P` sets; the flags still override it."""

    batches: tuple[int, int, int]  # initialisation, training, testing
    learned: Condition  # the learned condition compared with the static one (pi_D, pi_C, pi_AL)
    random_candidates: bool  # K random test images with the target among them, not retrieval's top K
    max_turns: int  # the guess is forced at this turn (0-based), so a dialog has at most max_turns + 1
    static_length: int  # the static policy guesses at this turn


PROTOCOLS = {
    # 10 / 10 / 5 batches (l.1313, l.1416); Q for pi_D, A3C for pi_C and pi_AL (l.1294); 100 random
    # candidates with the target among them (l.1309). Table 7.1's static and learned dialogs are 20.0
    # turns long (l.1423-1424), the guess counted (Table 6.1's immediate guess is 1.0 turn long).
    "thesis": HumanStudyProtocol((10, 10, 5), Condition("q", "a3c", "a3c"), True, 19, 19),
    # before issue 16: chapter 6's batches, q everywhere, retrieval's top 100, a 10-question static policy
    "current": HumanStudyProtocol((4, 4, 5), Condition("q", "q", "q"), False, 20, 10),
}

# Table 7.1, simulation (l.1423-1424). The thesis' simulated users answer without noise (l.1435
# proposes noise as future work), so the no-noise rows are the ones compared; the noise rows
# have no thesis figure. Its AMT figures (static 0.06 / 19.16, learned 0.16 / 18.86) are human users.
THESIS_TABLE = {("static", "success"): 0.23, ("static", "dialog length"): 20.0,
                ("learned", "success"): 0.65, ("learned", "dialog length"): 20.0}
REWARDS = (25.0, -25.0, -1.0)  # correct, wrong, per question (l.1311)
POLICIES = ("static", "learned")


@dataclass(frozen=True)
class HumanStudySpec:
    """Everything a seed's job needs; picklable, so seeds can run in other processes."""

    world: str
    n_objects: int
    extractor: str
    cache_dir: str
    config: HierarchicalExperiment  # its seed is the job's
    learned: Condition
    flip_rate: float
    confusion_rate: float
    confusable: str  # "a:b,c:d"
    sensitive: tuple[str, ...] = ()


def experiment_config(protocol: HumanStudyProtocol, batches=None, batch_size: int | None = None,
                      active_images: int = 100, epochs: int = 30) -> HierarchicalExperiment:
    """Chapter 7's task (section 7.3): K = 100, a description of one attribute drawn from the
    target's, rewards +25 / -25 / -1; the protocol's batches, candidates and lengths."""
    correct, wrong, query = REWARDS
    dialog = DialogSettings(active_images=active_images, max_turns=protocol.max_turns, correct=correct, wrong=wrong,
                            query=query, one_attribute=True, random_candidates=protocol.random_candidates)
    init, train, test = batches or protocol.batches
    from services.grounding.attribute_net import AttributeNetSettings
    return HierarchicalExperiment(batch_size=batch_size or 100, init_batches=init, train_batches=train,
                                  test_batches=test, dialog=dialog,
                                  static=StaticHierarchySettings(length=protocol.static_length),
                                  classifier=AttributeNetSettings(epochs=epochs))


def batch_summary(batch: list[HierarchicalDialog]) -> dict:
    return {"success": float(np.mean([d.success for d in batch])),
            "dialog length": float(np.mean([d.turns for d in batch])),
            "return": float(np.mean([d.reward for d in batch])),
            "clarifications": float(np.mean([d.clarifications for d in batch])),
            "label queries": float(np.mean([d.label_queries for d in batch])),
            "example queries": float(np.mean([d.example_queries for d in batch])),
            "target among candidates": float(np.mean([d.target_retrieved for d in batch]))}


def run_seed(spec: HumanStudySpec, seed: int) -> dict:
    """One seed: its world, pretraining, then each policy without and with noise. Returns, per
    run "<policy>" / "<policy>, noise", every phase's batch summaries, the final test batch's
    successes and lengths per dialog, and the run's wall time."""
    from services.runtime.service import Settings
    from services.simulator.experiments.hierarchical import attribute_indices, parse_pairs, run_condition
    from services.simulator.noisy_answers import AnswerNoise
    from services.trainer.attribute_updates import pretrain
    from services.worlds.attribute_splits import attribute_matrix, policy_pools
    from services.worlds.context import world_and_features

    world, features = world_and_features(Settings(world=spec.world, n_objects=spec.n_objects, seed=seed,
                                                  extractor=spec.extractor, cache_dir=Path(spec.cache_dir)))
    labels = attribute_matrix(world)
    config = replace(spec.config, seed=seed)
    pools = policy_pools(labels, seed, config.split_fractions,
                         attribute_indices(",".join(spec.sensitive), world.attributes))
    if any(len(images) < 2 for sides in pools.values() for images in sides.values()):
        raise SystemExit("error: a policy split has fewer than 2 images left (too small a world, or too many "
                         "sensitive attributes)")
    pretrained = pretrain(features, labels, pools, config.classifier)
    noisy = AnswerNoise(spec.flip_rate, spec.confusion_rate, parse_pairs(spec.confusable, world.attributes))
    runs = {}
    for noise in (False, True):
        for name, condition in (("static", Condition()), ("learned", spec.learned)):
            started = time.monotonic()
            phases = run_condition(world, features, labels, pools, pretrained,
                                   replace(config, noise=noisy if noise else AnswerNoise()), condition)
            final = phases["testing"][-1]
            runs[run_name(name, noise)] = {
                "condition": [condition.decision, condition.clarification, condition.al],
                "phases": {phase: [batch_summary(batch) for batch in batches] for phase, batches in phases.items()},
                "final_successes": [int(d.success) for d in final], "final_lengths": [d.turns for d in final],
                "dialogs": sum(len(batch) for batches in phases.values() for batch in batches),
                "wall_time_s": time.monotonic() - started}
    return {"seed": seed, "runs": runs, "attribute_net": {"val_mean_f1": pretrained.validation["mean_f1"],
                                                          "test_mean_f1": pretrained.test["mean_f1"]}}


def run_name(policy: str, noise: bool) -> str:
    return f"{policy}, noise" if noise else policy
