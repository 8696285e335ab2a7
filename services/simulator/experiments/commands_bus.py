"""Chapter 3's experiment through the services (`opal experiment commands --bus`).

The simulated users talk over Zenoh; each turn goes nlu (the agent's parser) -> grounding (the
knowledge base and the HIS belief) -> selection (the summary state and candidate acts) ->
policy (static or the agent's KTD-Q). The trainer resets each agent (CommandReset: the seed
parser over the training goals, the policy imitating the static one's dialogs), logs every
finished dialog and learns at each CommandBarrier. The users, the goals and every draw are the
in-process experiment's, and the services run the same pure functions, so the dialogs are the
same.
"""
from __future__ import annotations

from schemas.messages import CommandBarrier, CommandReset, DialogState, ModelVersion, Outcome, SystemAct, UserTurn
from services.nlu.ccg.parser import SemanticParser
from services.nlu.command_parser import parser_model
from services.simulator.experiments.commands import (AGENTS, CommandDialog, CommandDomain, CommandExperiment,
                                                      agent_beam, draw_goals, heldout_commands,
                                                      play_dialog, recall, split_goals, switched_off_beam)
from services.simulator.experiments.partial import Ledger
from services.skills.commands import command_dialog_state
from services.trainer.model_store import command_policy_model

MODEL_SERVICES = {"parser": ["nlu"], "policy": ["policy"]}


class BusAgent:
    """`timeout`: how long a turn is waited for; the trainer (resets, barriers, stored labels) is
    waited for as long as the client's trainer_timeout."""

    def __init__(self, client, domain: CommandDomain, agent: str, timeout: float):
        self.client, self.domain, self.agent, self.timeout = client, domain, agent, timeout
        self.announced: dict[str, ModelVersion] = {}  # "parser" / "policy" -> the version in use

    def _await(self, request, batch: str) -> None:
        names = {"parser": parser_model(self.agent), "policy": command_policy_model(self.agent)}
        announced = self.client.await_versions(request, batch, {names[m]: MODEL_SERVICES[m] for m in names})
        self.announced = {m: announced[name] for m, name in names.items()}

    def reset(self, goals: list[int], policy_from: str = "") -> None:
        request = f"{self.agent}/reset"
        self._await(CommandReset(agent=self.agent, request=request, goals=goals, policy_from=policy_from), request)

    def barrier(self, batch: str, sessions: list[str], parser: bool, policy: str) -> None:
        self._await(CommandBarrier(agent=self.agent, batch=batch, sessions=sessions, parser=parser, policy=policy),
                    batch)

    def parser(self, store) -> SemanticParser:
        """The parser in use, fetched from the trainer's store and checked."""
        world = self.domain.world
        return store.fetch_verified(self.announced["parser"], self.client.bus, self.client.ns,
                                    lambda path: SemanticParser.load(world, path))

    def dialog(self, goal, seed: str, session: str, static: bool, explore: bool, beam_size: int = 10,
               report: bool = True, users=None, noise=None) -> CommandDialog:
        client = self.client

        def take(turn: UserTurn) -> SystemAct:
            client.say(turn.state, turn.text)
            return client.wait_act(session, self.timeout)
        state: DialogState = command_dialog_state(session, self.agent, seed, static, explore, beam_size)
        client.open(session)
        try:
            dialog = play_dialog(self.domain, take, state, goal, users=users, noise=noise)
        finally:
            client.close(session)
        if report:
            client.report(Outcome(state=dialog.state, target=-1, guess=-1, success=dialog.success,
                                  gave_up=dialog.gave_up))
        return dialog


def run_on_services(client, store, domain: CommandDomain, config: CommandExperiment, run_id: str,
                    concurrency: int = 8, tick=lambda: None, timeout: float = 180.0, ledger: Ledger | None = None,
                    results: dict | None = None) -> dict:
    """`run_experiment` with every dialog through the services and every model from the trainer.
    `timeout`: how long a turn is waited for. Each batch is recorded in `ledger`, and `results`
    filled in as each part (the setup, an agent) is over; GaveUp when a service stops answering."""
    ledger = ledger or Ledger()
    results = {} if results is None else results
    try:
        return _run_agents(client, store, domain, config, run_id, concurrency, tick, timeout, ledger, results)
    except BaseException as exc:
        ledger.fail(exc)
        ledger.raise_failure([exc])
        raise


def _run_agents(client, store, domain, config, run_id, concurrency, tick, timeout, ledger, results) -> dict:
    world = domain.world
    train_goals, test_goals = split_goals(world, config.seed)
    goal_ids = [domain.space.index[g] for g in train_goals]
    train_users, test_users, noise = domain.train_users(config), domain.test_users(config), domain.noise(config)

    def batch(agent: BusAgent, part: dict, phase: str, number: int, goals, seeds, sessions, static: bool,
              explore: bool, beam_size: int = 10, report: bool = True, users=None):
        users = users or train_users
        started = ledger.batch(part, phase, number, len(goals))

        def one(i: int) -> CommandDialog:
            dialog = agent.dialog(goals[i], seeds[i], sessions[i], static, explore, beam_size, report, users, noise)
            tick()
            return dialog
        return started, ledger.run(started, one, concurrency,
                                   lambda i, outcome: CommandDialog(goals[i], outcome.state, outcome.gave_up))

    # the initial agent: the seed parser, and KTD-Q imitating the static policy's dialogs
    imitation = BusAgent(client, domain, f"{run_id}-imitation", timeout)
    ledger.wait(lambda: imitation.reset(goal_ids))
    seed_pairs = imitation.announced["parser"].metrics["seed_pairs"]
    goals = draw_goals(train_goals, config.imitation_dialogs, f"{config.seed}/imitate")
    sessions = [f"{imitation.agent}-d{n:04d}" for n in range(len(goals))]
    imitated, static_dialogs = batch(imitation, {"agent": "imitation"}, "imitation", 0, goals,
                                     [f"{config.seed}/imitate/{n}" for n in range(len(goals))], sessions,
                                     static=True, explore=False)
    ledger.barrier(imitated, lambda: imitation.barrier(f"{imitation.agent}/imitate", sessions, parser=False,
                                                       policy="imitate"))
    heldout = heldout_commands(domain, test_goals, config)
    results.update({"setup": {"seed_pairs": int(seed_pairs),
                              "static_success": sum(d.success for d in static_dialogs) / max(1, len(static_dialogs)),
                              "imitation_agreement": imitation.announced["policy"].metrics["policy_agreement"],
                              "train_goals": len(train_goals), "test_goals": len(test_goals)}, "agents": {}})
    initial_parser = imitation.parser(store)
    results["initial_recall"] = {k: recall(initial_parser, domain.kb, heldout, k) for k in (1, 10)}
    train_draws = [draw_goals(train_goals, config.batch_size, f"{config.seed}/train/{b}") for b in range(config.batches)]
    test_draws = draw_goals(test_goals, config.test_dialogs, f"{config.seed}/test")
    for name in config.agents:
        schedule, beam = AGENTS[name], agent_beam(name)
        agent = BusAgent(client, domain, f"{run_id}-{name}", timeout)
        ledger.wait(lambda: agent.reset(goal_ids, policy_from=imitation.agent))
        every, per_batch, lengths = [], [], []
        for b, goals in enumerate(train_draws):
            sessions = [f"{agent.agent}-b{b:03d}-d{n:04d}" for n in range(len(goals))]
            trained, new = batch(agent, {"agent": name}, "training", b, goals,
                                 [f"{config.seed}/train/{b}/{n}" for n in range(len(goals))], sessions,
                                 static=False, explore=schedule["policy"], beam_size=beam)
            every += sessions
            per_batch.append(sum(d.success for d in new) / len(new))
            lengths.append(sum(d.length for d in new) / len(new))
            if schedule["when"] == "batch" or b == config.batches - 1:
                learning = sessions if schedule["when"] == "batch" else every
                ledger.barrier(trained, lambda: agent.barrier(f"{agent.agent}/b{b}", learning,
                                                              parser=schedule["parser"],
                                                              policy="learn" if schedule["policy"] else ""))
        tested = {}
        for beam_size in dict.fromkeys((beam, *switched_off_beam(config, name))):
            sessions = [f"{agent.agent}-test{beam_size}-d{n:04d}" for n in range(len(test_draws))]
            _, tested[beam_size] = batch(agent, {"agent": name, "beam_size": beam_size}, "testing", 0, test_draws,
                                         [f"{config.seed}/test/{n}" for n in range(len(test_draws))], sessions,
                                         static=False, explore=False, beam_size=beam_size, report=False,
                                         users=test_users)
        parser = agent.parser(store)
        results["agents"][name] = {"train_success": per_batch, "train_length": lengths, "test": tested, "beam": beam,
                                   "recall": {k: recall(parser, domain.kb, heldout, k) for k in (1, 10)}}
    return results
