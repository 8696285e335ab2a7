"""The objects skill's trainer hooks. The labels of every answer and outcome are the trainer's own
(services/trainer/service.py: stored, then the classifiers refit on its schedule); here, chapter
5's learned dialog policy: the decisions of the dialogs it learns from are held until their
outcome and kept with it, and at the batch's TrainBarrier REINFORCE learns from the logged
episodes (services/skills/objects/reinforce.py) and the new version is announced."""
from __future__ import annotations

import time
from collections import OrderedDict

from schemas.codec import decode
from schemas.messages import Candidates, DialogState, ModelVersion, Outcome, SystemAct, TrainBarrier, Understanding
from services.skills.objects.episodes import episodes_from_messages
from services.skills.objects.oal import LEARNING_RATE
from services.skills.objects.reinforce import ReinforcePolicy
from services.skills.objects.labels import labels_from_dialog


def learns_policy(state: DialogState) -> bool:
    """Dialogs whose episodes update a learned policy: it acts, or learns from the static one."""
    return state.policy not in ("", "static") and state.training


class Trainer:
    OPEN_DIALOGS = 10_000  # policy-learning dialogs whose decisions are held until their outcome

    def __init__(self, service):
        self.service = service
        self.labels = service.labels
        self.policies: dict[str, ReinforcePolicy] = {}  # learned dialog policies, by model name
        self.decisions: OrderedDict[str, dict] = OrderedDict()  # open policy-learning dialogs' messages
        self.last_turns: OrderedDict[str, int] = OrderedDict()  # finished ones: the turn of their guess
        self.recovered_batches: set[str] = set()  # policy barriers whose missed decisions were asked for

    def on_understanding(self, understanding: Understanding) -> None:
        """Chapter 4: what the user described is heard, what they answered is labelled (the
        trainer's own label store and classifier banks)."""
        self.service.hear_or_learn(understanding)

    def on_decision(self, message: Candidates | SystemAct, payload: bytes) -> None:
        """Held in memory until the dialog's Outcome, then committed with it in one transaction
        (a commit per turn would fall behind the dialogs); a trainer restarted mid-dialog lacks
        some decisions, and the episode is then left out."""
        state = message.state
        if not learns_policy(state):
            return
        if state.session in self.last_turns:  # it came after the dialog's outcome
            self.labels.keep_decisions(state.session, [(state.turn, message.KIND, payload)])
        else:
            turns = self.decisions.setdefault(state.session, {})
            turns[(state.turn, message.KIND)] = payload  # as it came: never encoded again
            self.decisions.move_to_end(state.session)
            while len(self.decisions) > self.OPEN_DIALOGS:  # dialogs whose outcome never came
                self.decisions.popitem(last=False)

    def on_outcome(self, outcome: Outcome, payload: bytes) -> None:
        state = outcome.state
        if learns_policy(state):
            kept = dict(self.decisions.get(state.session, {}))
            kept[(1 << 30, outcome.KIND)] = payload  # after every turn
            self.labels.keep_decisions(state.session, [(turn, kind, payload) for (turn, kind), payload in kept.items()])
            self.decisions.pop(state.session, None)  # only once kept: a refused write keeps them for the re-sent outcome
            self.last_turns[state.session] = state.turn
            while len(self.last_turns) > self.OPEN_DIALOGS:
                self.last_turns.popitem(last=False)
        self.service.commit_outcome(outcome, labels_from_dialog(state))

    def _decided(self, sessions: list[str]) -> bool:
        """Whether the guess of each of these dialogs has been kept too: a SystemAct may come in
        after the Outcome (they are published by different services)."""
        return all(self.labels.has_decision(s, self.last_turns[s], "SystemAct") for s in set(sessions)
                   if s in self.last_turns)

    def update_policy(self, barrier: TrainBarrier) -> ModelVersion:
        """REINFORCE on the barrier's logged episodes; announce it. A barrier already served
        (re-sent, or after a restart) announces its version again."""
        service, name = self.service, barrier.policy
        served = self.labels.policy_update(barrier.batch)
        if served is not None:
            policy = ReinforcePolicy.load(service.store.path(name, served))
            announced = ModelVersion(name=name, version=served, content_hash=policy.content_hash(),
                                     path=str(service.store.path(name, served).resolve()), barrier=barrier.batch)
            service.emit(announced)
            return announced
        if name not in self.policies:
            found = service.load_latest(name, ReinforcePolicy.load)
            self.policies[name] = found[1] if found else ReinforcePolicy(learning_rate=LEARNING_RATE)
        messages = [decode(payload) for payload in self.labels.decisions(barrier.sessions)]
        episodes = episodes_from_messages(messages)
        policy = self.policies[name]
        mean_return = policy.update(episodes)
        version, path = service.store.save(name, policy, pinned=True)  # a re-sent barrier loads it again
        self.labels.record_policy_update(barrier.batch, version)
        service.models[name] = version
        announced = ModelVersion(name=name, version=version, content_hash=policy.content_hash(),
                                 path=str(path.resolve()), barrier=barrier.batch,
                                 metrics={"episodes": float(len(episodes)), "dialogs": float(len(set(barrier.sessions))),
                                          "mean_return": mean_return})
        service.emit(announced)
        return announced

    def serve_barrier(self, since: float, barrier: TrainBarrier) -> bool:
        """Serve the barrier once its dialogs are in (or after BARRIER_WAIT_S): the policy update,
        then the classifiers' retrain; whether it must wait."""
        service = self.service
        complete = self.labels.finished(barrier.sessions) and (not barrier.policy or self._decided(barrier.sessions))
        if not complete and time.monotonic() - since <= service.BARRIER_WAIT_S:
            return True
        if barrier.policy and barrier.batch not in self.recovered_batches and \
                self.labels.policy_update(barrier.batch) is None:
            gaps = self._without_episode(barrier.sessions)
            if gaps:  # decisions made while this trainer was down: ask once, then learn
                service.ask_recorder(gaps, then=lambda: self.recovered_batches.add(barrier.batch), force=True)
                return True
        if barrier.policy:
            self.update_policy(barrier)
        service.retrain(barrier.agent, barrier=barrier.batch, refit=barrier.refit)
        return False

    def _without_episode(self, sessions: list[str]) -> list[str]:
        """Policy-learning dialogs whose kept decisions make no whole episode (some were missed)."""
        by_session: dict[str, list] = {}
        for payload in self.labels.decisions(sessions):
            message = decode(payload)
            by_session.setdefault(message.state.session, []).append(message)
        return sorted(s for s in set(sessions) if not episodes_from_messages(by_session.get(s, [])))

    def heard_again(self, message, payload: bytes, waiting: set[str]) -> int:
        """The recorder's copy of a missed decision of a finished dialog (kept like one heard after
        the outcome)."""
        state = message.state
        if isinstance(message, (Candidates, SystemAct)) and learns_policy(state) \
                and self.labels.finished([state.session]) \
                and not self.labels.has_decision(state.session, state.turn, message.KIND):
            self.labels.keep_decisions(state.session, [(state.turn, message.KIND, payload)])
            return 1
        return 0

    def idle(self) -> None:
        """Barriers are served by the trainer's queue."""
