"""A trainer SIGKILLed mid-batch comes back without the chapter 6 turns published while it was down;
at the barrier it asks the recorder for them and answers it (real processes over Zenoh loopback)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading

import msgpack
import pytest

from schemas.messages import HierarchyReset, TrainBarrier
from tests.conftest import opal_up, wait_until

N_OBJECTS = 240


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    root = tmp_path_factory.mktemp("recovery")
    patch = pytest.MonkeyPatch()
    patch.setenv("OPAL_HOME", str(root / "home"))
    settings = opal_up(root, "recovery", N_OBJECTS, train_schedule="barrier")
    yield settings
    subprocess.run([sys.executable, "-m", "services.cli", "down", "--ns", settings.ns], capture_output=True, timeout=60)
    patch.undo()


def trainer_health(bus, ns: str) -> dict | None:
    replies = bus.query(f"opal/{ns}/health/trainer/*", timeout=2.0)
    return msgpack.unpackb(replies[0][1]) if replies else None


def test_a_restarted_trainer_learns_the_batch_whose_turns_it_missed(deployment):
    from services.skills.hierarchy.attribute_net import AttributeNetSettings
    from services.skills.hierarchy.hierarchical_learned import Condition
    from services.runtime.client import DialogClient
    from services.runtime.zenoh_bus import ZenohBus
    from services.simulator.experiments.hierarchical import (HIERARCHY_SERVICES, DialogSettings,
                                                             HierarchicalExperiment, run_dialog_on_bus)
    from services.skills.hierarchy.hierarchy_model import hierarchy_model
    from services.worlds.attribute_splits import attribute_matrix, policy_pools
    from services.worlds.context import world_and_features

    ns = deployment.ns
    static = Condition()
    world, _ = world_and_features(deployment)
    config = HierarchicalExperiment(batch_size=3, init_batches=0, train_batches=0, test_batches=1,
                                    dialog=DialogSettings(active_images=40, max_turns=4),
                                    classifier=AttributeNetSettings(epochs=1))
    labels = attribute_matrix(world)
    pools = policy_pools(labels, config.seed, config.split_fractions, [])
    agent = "recovering-static-static-static"
    model = hierarchy_model(agent)
    with ZenohBus(endpoint=deployment.endpoint, identity="simulator") as edge:
        client = DialogClient(edge, ns, trainer_timeout=120)
        try:
            reset = HierarchyReset(agent=agent, request=f"{agent}/reset/testing", phase="testing",
                                   levels=[static.decision, static.clarification, static.al],
                                   seed=config.seed, split_seed=config.seed,
                                   split_fractions=list(config.split_fractions), sensitive=[],
                                   pretrain_epochs=config.classifier.epochs,
                                   rewards=[config.dialog.correct, config.dialog.wrong, config.dialog.query])
            client.await_versions(reset, reset.request, {model: HIERARCHY_SERVICES}, 120)
            killed = trainer_health(edge, ns)["pid"]
            os.kill(killed, signal.SIGKILL)  # the batch's dialogs run while no trainer hears them
            sessions = [f"{agent}-test0-d{i:03d}" for i in range(config.batch_size)]
            dialogs, failures = [], []

            def play(i: int) -> None:
                try:
                    dialogs.append(run_dialog_on_bus(client, world, labels, pools, config, agent, "testing", "test",
                                                     f"{config.seed}/testing/0/{i}", sessions[i], [], timeout=60))
                except Exception as exc:  # reported below
                    failures.append(exc)
            players = [threading.Thread(target=play, args=(i,)) for i in range(config.batch_size)]
            for player in players:
                player.start()
            for player in players:
                player.join(timeout=150)
            assert failures == [] and len(dialogs) == config.batch_size
            barrier = TrainBarrier(agent=agent, batch=f"{config.seed}/testing/0", sessions=sessions, policy=model)
            announced = client.await_versions(barrier, barrier.batch, {model: HIERARCHY_SERVICES}, 120)[model]
            assert announced.metrics["dialogs"] == config.batch_size
            health = wait_until(lambda: trainer_health(edge, ns), 10, message="the new trainer's health")
            assert health["pid"] != killed
            assert health["recovered"] > 0  # what it learned from includes turns only the recorder heard
        finally:
            client.shutdown()
