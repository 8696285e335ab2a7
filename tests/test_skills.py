"""--skills: a deployment's services load only the dialog kinds it serves, and refuse the others
with one BusError naming the setting (issue 17)."""
from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from schemas.codec import decode, encode
from schemas.messages import BusError, DialogState, Understanding
from services.grounding.service import GroundingService
from services.runtime.bus import InMemoryBus
from services.runtime.settings import Settings, skill_list
from services.skills.commands import command_dialog_state
from services.trainer.service import TrainerService
from tests.conftest import wait_until


def settings(tmp_path: Path, skills: str) -> Settings:
    return Settings(ns="t", run_dir=tmp_path / "run", cache_dir=tmp_path / "cache", n_objects=200,
                    extractor="handcrafted", skills=skills)


def test_the_option_takes_known_kinds_and_refuses_others():
    assert skill_list("commands, objects,commands") == "commands,objects"
    for bad in ("", "chess", "objects,chess"):
        with pytest.raises(argparse.ArgumentTypeError, match="objects, commands, hierarchy"):
            skill_list(bad)
    assert Settings(skills="hierarchy,objects").served == ("objects", "hierarchy")
    assert Settings().served == ("objects", "commands", "hierarchy")  # the default: every kind
    argv = Settings.from_argv(["--skills", "commands"]).to_argv()  # what the supervisor hands its services
    assert argv[argv.index("--skills") + 1] == "commands"


def test_a_service_builds_only_the_stages_it_serves_and_refuses_other_dialogs(tmp_path):
    bus = InMemoryBus()
    errors = []
    bus.subscribe("opal/t/errors", lambda key, payload: errors.append(decode(payload)))
    grounding = GroundingService(bus, settings(tmp_path, "objects"))
    trainer = TrainerService(bus, settings(tmp_path, "objects"))
    grounding.start()
    trainer.start()
    try:
        assert set(grounding.stages) == {"objects"} and set(trainer.learners) == {"objects"}
        state = command_dialog_state("c1", "agent", "seed", static=True, explore=False, beam_size=5)
        bus.publish("opal/t/dialog/c1/nlu", encode(Understanding(state=state, intent="describe")))
        wait_until(lambda: errors, timeout=10)
        assert isinstance(errors[0], BusError) and errors[0].service == "grounding"
        assert "serves objects dialogs, not commands (--skills)" in errors[0].error
        objects = DialogState(session="o1", agent="baseline", round=1, training=False, test_objects=[1, 2],
                              train_objects=[3], description=["red"])
        answered = []
        bus.subscribe("opal/t/dialog/o1/grounding", lambda key, payload: answered.append(decode(payload)))
        bus.publish("opal/t/dialog/o1/nlu", encode(Understanding(state=objects, intent="describe",
                                                                 predicates=["red"])))
        wait_until(lambda: answered, timeout=30)  # an objects dialog is served
        assert len(errors) == 1
    finally:
        grounding.stop()
        trainer.stop()
        bus.close()


def test_grounding_describes_a_dialogs_unchanged_predicates_once(tmp_path, monkeypatch):
    """Over the bus as in one process, a later turn of a dialog reuses what grounding described of
    each predicate whose model, usage and training objects did not change (issue 17: nothing
    computed again per turn)."""
    import dataclasses

    import services.skills.objects.stages as stages
    described = []
    original = stages.describe_predicate
    monkeypatch.setattr(stages, "describe_predicate",
                        lambda predicate, *rest: described.append(predicate) or original(predicate, *rest))
    bus = InMemoryBus()
    grounding = GroundingService(bus, settings(tmp_path, "objects"))
    answered = []
    bus.subscribe("opal/t/dialog/*/grounding", lambda key, payload: answered.append(decode(payload)))
    grounding.start()
    try:
        state = DialogState(session="o1", agent="baseline", round=1, training=False, test_objects=[1, 2, 3],
                            train_objects=[4, 5], description=["red", "round"])
        for turn, session in ((0, "o1"), (1, "o1"), (0, "o2")):
            turned = dataclasses.replace(state, turn=turn, session=session)
            bus.publish(f"opal/t/dialog/{session}/nlu", encode(Understanding(state=turned, intent="describe",
                                                                             predicates=["red", "round"])))
            wait_until(lambda: len(answered) == [(0, "o1"), (1, "o1"), (0, "o2")].index((turn, session)) + 1,
                       timeout=30)
        assert described == ["red", "round", "red", "round"]  # o1's second turn described nothing again
        first, second, other = answered
        assert first.predicates == second.predicates == other.predicates
    finally:
        grounding.stop()
        bus.close()
