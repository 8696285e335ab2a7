"""Chapter 3's experiment (sections 3.6-3.7): command dialogs in the office, learning the parser
and the dialog policy from clarification dialogs.

A dialog: the user gives a command; each response is parsed into a beam, grounded in the
knowledge base and folded into the HIS belief; the policy picks a summary act on Table 3.1's
features, mapped to a full act (repeat, confirm, request, execute); executing ends the dialog.

Four agents meet the same users (paired draws: a dialog's goal and every user choice come from
its seed): parser learning only, dialog learning only, both once after all training (*full*),
and both after every batch (*batchwise*); an agent that never learns is the reference. After
training in batches of dialogs, each is tested on dialogs whose (action, arguments)
combinations never occurred in training (Table 3.2), its parser on held-out annotated commands
(Recall@1 / Recall@10, Table 3.3), and its belief fed the top parse only instead of the beam
(Table 3.4). The same dialogs run in one process (`run_experiment`) or through the services
(`run_on_services`, `opal experiment commands --bus`).
"""
from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy import stats

from schemas.messages import CommandBarrier, CommandReset, DialogState, ModelVersion, Outcome, SystemAct, UserTurn
from services.skills.commands.command_grounding import ground_command
from services.skills.commands.command_wire import act_of
from services.skills.commands.his_belief import Act, GoalSpace
from services.skills.commands.knowledge_base import KnowledgeBase
from services.skills.commands.ccg.parser import SemanticParser, shared_lexicon
from services.skills.commands.ccg.training import retrain
from services.skills.commands.command_parser import parser_model, seed_parser, understand_command
from services.skills.commands.command_decide import decide_command
from services.skills.commands.command_ktdq import CommandPolicy, Step, episode
from services.runtime.seeding import turn_rng
from services.skills.commands.command_candidates import command_candidates
from services.simulator.command_users import (CommandUser, HeldoutParaphraser, Paraphraser, PeopleParaphraser,
                                              RecognitionNoise, generator_words, people_words)
from services.simulator.experiments.partial import Ledger
from services.skills.commands import command_dialog_state
from services.models.names import command_policy_model
from services.worlds.office import Goal, OfficeWorld

# which models an agent updates, and when ("batch": after every batch, "end": once after all), and
# the beam its belief is fed in training and testing (default 10)
AGENTS = {
    "initial": {"parser": False, "policy": False, "when": "batch"},
    "parser": {"parser": True, "policy": False, "when": "batch"},
    "dialog": {"parser": False, "policy": True, "when": "batch"},
    "full": {"parser": True, "policy": True, "when": "end"},
    "batchwise": {"parser": True, "policy": True, "when": "batch"},
    # Table 3.4 (l.580-582): batchwise learning, but the belief fed only the top parse, in
    # training as in testing ("otherwise trained using similar interactions")
    "batchwise-top1": {"parser": True, "policy": True, "when": "batch", "beam": 1},
}
DEFAULT_BEAM = 10


def agent_beam(name: str) -> int:
    return AGENTS[name].get("beam", DEFAULT_BEAM)


@dataclass
class CommandDomain:
    world: OfficeWorld
    kb: KnowledgeBase = field(init=False)
    space: GoalSpace = field(init=False)
    paraphraser: Paraphraser = field(init=False)  # the training users' (and by default the test users')
    heldout: Paraphraser = field(init=False)  # templates kept out of training (--test-users heldout)
    people: dict[str, PeopleParaphraser] = field(init=False)  # --users people: "train" and "test" phase

    def __post_init__(self):
        self.kb = KnowledgeBase(self.world)
        self.space = GoalSpace(self.world)
        self.paraphraser = Paraphraser(self.world)
        self.heldout = HeldoutParaphraser(self.world)
        self.people = {phase: PeopleParaphraser(self.world, phase) for phase in ("train", "test")}

    def train_users(self, config: CommandExperiment) -> Paraphraser:
        return self.people["train"] if config.users == "people" else self.paraphraser

    def test_users(self, config: CommandExperiment) -> Paraphraser:
        if config.users == "people":
            return self.people["test"]
        return self.heldout if config.test_users == "heldout" else self.paraphraser

    def noise(self, config: CommandExperiment) -> RecognitionNoise | None:
        """--asr-noise: what the system hears is the users' words with some dropped or misheard
        as another word the users or the seed lexicon know."""
        if config.asr_noise <= 0:
            return None
        lexicon = shared_lexicon(self.world, None).seed_words
        return RecognitionNoise(config.asr_noise, generator_words(self.world) | people_words("train") | lexicon)


@dataclass
class CommandAgent:
    parser: SemanticParser
    policy: CommandPolicy
    static: bool = False  # act by the hand-written policy instead of Q

    def copy(self) -> CommandAgent:
        return copy.deepcopy(self)


@dataclass
class CommandDialog:
    goal: Goal
    state: DialogState  # the last system act's: every turn and step of the dialog
    gave_up: bool

    @property
    def turns(self) -> list[tuple[Act, str]]:
        """The system act each user response answered, and the response."""
        return [(act_of(t.act), t.text) for t in self.state.commands.turns]

    @property
    def executed(self) -> Goal | None:
        act = self.state.commands.act
        return act_of(act).goal if act.kind == "execute" else None

    @property
    def success(self) -> bool:
        return self.executed == self.goal

    @property
    def steps(self) -> list[Step]:
        return episode(self.state.commands.steps, self.success)

    @property
    def length(self) -> int:
        return len(self.state.commands.steps)


def in_process_turn(domain: CommandDomain, agent: CommandAgent) -> Callable[[UserTurn], SystemAct]:
    """The services' pure functions, composed without the bus."""
    def take(turn: UserTurn) -> SystemAct:
        understood = understand_command(turn, agent.parser, {})
        candidates = command_candidates(ground_command(understood, domain.kb, domain.space), domain.space)
        return decide_command(candidates, None if agent.static else agent.policy, domain.world, {})
    return take


def play_dialog(domain: CommandDomain, take_turn: Callable[[UserTurn], SystemAct], state: DialogState,
                goal: Goal, opening: str | None = None, users: Paraphraser | None = None,
                noise: RecognitionNoise | None = None) -> CommandDialog:
    """The simulated user with `goal` talks until the system executes or the user gives up;
    `opening`: its first sentence instead of a paraphrase of its own; `users`: its paraphraser
    (default: the training users'); `noise`: what the system hears instead of what was said."""
    users = users or domain.paraphraser
    user = CommandUser(users, goal, max_turns=state.commands.max_turns)
    user_rng = turn_rng("commands-user", state.commands.dialog_seed)
    noise_rng = turn_rng("commands-recognition", state.commands.dialog_seed)  # its own draws: users say the same
    text = users.command(goal, user_rng) if opening is None else opening
    while True:
        if noise is not None:
            text = noise.hear(text, noise_rng)
        act = take_turn(UserTurn(state=state, text=text))
        state = act.state
        if act.command.kind == "execute":
            return CommandDialog(goal, state, gave_up=False)
        text = user.respond(act_of(act.command), len(state.commands.turns), user_rng)
        if text is None:
            return CommandDialog(goal, state, gave_up=True)


def run_dialog(domain: CommandDomain, agent: CommandAgent, goal: Goal, seed: str, explore: bool,
               beam_size: int = 10, opening: str | None = None, speaker: str = "",
               users: Paraphraser | None = None, noise: RecognitionNoise | None = None) -> CommandDialog:
    state = command_dialog_state(seed, "in-process", seed, agent.static, explore, beam_size, speaker)
    return play_dialog(domain, in_process_turn(domain, agent), state, goal, opening, users, noise)


def split_goals(world: OfficeWorld, seed: int, test_fraction: float = 0.25) -> tuple[list[Goal], list[Goal]]:
    """Training and test goals: no (action, arguments) combination is in both."""
    goals = world.goals()
    order = np.random.default_rng(seed).permutation(len(goals))
    cut = round(len(goals) * test_fraction)
    return [goals[n] for n in order[cut:]], [goals[n] for n in order[:cut]]


def draw_goals(goals: list[Goal], count: int, seed: str) -> list[Goal]:
    rng = turn_rng("commands-goals", seed)
    return [goals[int(rng.integers(len(goals)))] for _ in range(count)]


def initial_agent(domain: CommandDomain, train_goals: list[Goal], seed: int, imitation_dialogs: int = 100,
                  users: Paraphraser | None = None,
                  noise: RecognitionNoise | None = None) -> tuple[CommandAgent, dict, list[tuple[str, str]]]:
    """The seed parser trained on template pairs, and KTD-Q imitating the static policy on
    dialogs of that parser with the training users."""
    parser, seed_pairs = seed_parser(domain.world, train_goals)
    static = CommandAgent(parser, CommandPolicy(), static=True)
    dialogs = [run_dialog(domain, static, goal, f"{seed}/imitate/{n}", explore=False, users=users, noise=noise)
               for n, goal in enumerate(draw_goals(train_goals, imitation_dialogs, f"{seed}/imitate"))]
    policy = CommandPolicy()
    agreement = policy.imitate([d.steps for d in dialogs])
    setup = {"seed_pairs": len(seed_pairs), "static_success": float(np.mean([d.success for d in dialogs])),
             "imitation_agreement": agreement}
    return CommandAgent(parser, policy), setup, seed_pairs


def learn(agent: CommandAgent, schedule: dict, domain: CommandDomain, initial: SemanticParser,
          seed_pairs: list[tuple[str, str]], dialogs: list[CommandDialog], new: list[CommandDialog]) -> None:
    """Retrain the parser from the seed pairs and every dialog's induced pairs; one KTD-Q pass
    over the new dialogs."""
    if schedule["parser"]:  # from the dialogs whose user agreed with the executed action
        agent.parser, _ = retrain(agent.parser, domain.kb, initial.weights, seed_pairs,
                                  [(d.turns, d.executed, d.state.commands.speaker) for d in dialogs if d.success])
    if schedule["policy"]:
        agent.policy.learn([d.steps for d in new])


def recall(parser: SemanticParser, kb: KnowledgeBase, commands: list[tuple[str, Goal]], k: int,
           speakers: list[str | None] | None = None) -> np.ndarray:
    """Per command: 1 if a parse among the top k grounds to its goal ("me" naming its speaker)."""
    hits = []
    for n, (text, goal) in enumerate(commands):
        speaker = speakers[n] if speakers else None
        grounded = [kb.ground(p.meaning, speaker) for p in parser.parse(text, k)]
        hits.append(float(any(g is not None and g.goal == goal for g in grounded)))
    return np.array(hits)


def paired_p(a: np.ndarray, b: np.ndarray) -> float | None:
    """Two-sided paired t-test (scipy); None when the pairs never differ."""
    if np.allclose(a, b):
        return None
    return float(stats.ttest_rel(a, b).pvalue)


@dataclass
class CommandExperiment:
    batches: int = 4
    batch_size: int = 50
    test_dialogs: int = 100
    heldout_commands: int = 200
    imitation_dialogs: int = 100  # the static policy's dialogs KTD-Q starts from
    seed: int = 0
    agents: tuple[str, ...] = tuple(a for a in AGENTS if a != "batchwise-top1")
    test_users: str = "paraphrase"  # | "heldout": test dialogs and held-out commands from templates kept out of training
    users: str = "generator"  # | "people": people's language, with words only test users say (PeopleParaphraser)
    asr_noise: float = 0.0  # recognition-like noise: the rate of dropped or misheard words
    switched_off: tuple[str, ...] | None = None  # agents also tested with the beam switched off (None: every agent)


def heldout_commands(domain: CommandDomain, test_goals: list[Goal], config: CommandExperiment) -> list[tuple[str, Goal]]:
    """Annotated commands for parser recall: the test users' paraphrases of test goals."""
    rng = turn_rng("commands-heldout", config.seed)
    users = domain.test_users(config)
    return [(users.command(goal, rng), goal)
            for goal in draw_goals(test_goals, config.heldout_commands, f"{config.seed}/heldout")]


def run_experiment(world: OfficeWorld, config: CommandExperiment, tick=lambda: None) -> dict:
    domain = CommandDomain(world)
    train_users, test_users, noise = domain.train_users(config), domain.test_users(config), domain.noise(config)
    train_goals, test_goals = split_goals(world, config.seed)
    start, setup, seed_pairs = initial_agent(domain, train_goals, config.seed, config.imitation_dialogs,
                                             train_users, noise)
    train_draws = [draw_goals(train_goals, config.batch_size, f"{config.seed}/train/{b}") for b in range(config.batches)]
    test_draws = draw_goals(test_goals, config.test_dialogs, f"{config.seed}/test")
    heldout = heldout_commands(domain, test_goals, config)
    initial_recall = {k: recall(start.parser, domain.kb, heldout, k) for k in (1, 10)}
    results = {"setup": {**setup, "train_goals": len(train_goals), "test_goals": len(test_goals)}, "agents": {}}
    for name in config.agents:
        schedule, agent, beam = AGENTS[name], start.copy(), agent_beam(name)
        dialogs: list[CommandDialog] = []
        per_batch, lengths = [], []
        for b, goals in enumerate(train_draws):
            new = []
            for n, goal in enumerate(goals):
                new.append(run_dialog(domain, agent, goal, f"{config.seed}/train/{b}/{n}", explore=schedule["policy"],
                                      beam_size=beam, users=train_users, noise=noise))
                tick()
            dialogs += new
            per_batch.append(float(np.mean([d.success for d in new])))
            lengths.append(float(np.mean([d.length for d in new])))
            last = b == config.batches - 1
            if schedule["when"] == "batch" or last:
                learn(agent, schedule, domain, start.parser, seed_pairs, dialogs,
                      new if schedule["when"] == "batch" else dialogs)
        tested = {}
        for beam_size in dict.fromkeys((beam, *switched_off_beam(config, name))):  # Table 3.4's other row
            runs = []
            for n, goal in enumerate(test_draws):
                runs.append(run_dialog(domain, agent, goal, f"{config.seed}/test/{n}", explore=False, beam_size=beam_size,
                                       users=test_users, noise=noise))
                tick()
            tested[beam_size] = runs
        hits = {k: recall(agent.parser, domain.kb, heldout, k) for k in (1, 10)}
        results["agents"][name] = {"train_success": per_batch, "train_length": lengths, "test": tested,
                                   "recall": hits, "agent": agent, "beam": beam}
    results["initial_recall"] = initial_recall
    return results


def switched_off_beam(config: CommandExperiment, agent: str) -> tuple[int, ...]:
    """(1,) if the agent is also tested with the beam switched off (the top parse only)."""
    return (1,) if config.switched_off is None or agent in config.switched_off else ()


def test_dialog_count(config: CommandExperiment) -> int:
    """Test dialogs over all agents: each with its own beam, and some with the beam switched off."""
    return sum(config.test_dialogs * len({agent_beam(a), *switched_off_beam(config, a)}) for a in config.agents)


def summary_rows(results: dict) -> list[dict]:
    """One row per agent: Table 3.2 (test success, length of successful dialogs), Table 3.3
    (held-out recall, paired t-tests against the initial parser) and Table 3.4 (top-1 belief:
    the beam switched off at test; the top-1 agent was also trained so)."""
    rows = []
    initial = results["initial_recall"]
    for name, measured in results["agents"].items():
        beam_size = measured.get("beam", DEFAULT_BEAM)
        beam, top1 = measured["test"][beam_size], measured["test"].get(1, [])
        successes = np.array([d.success for d in beam], dtype=float)
        lengths = [d.length for d in beam if d.success]
        top1_lengths = [d.length for d in top1 if d.success]
        rows.append({
            "agent": name,
            "beam": beam_size,
            "success_rate": float(successes.mean()),
            "avg_success_length": float(np.mean(lengths)) if lengths else None,
            "recall_at_1": float(measured["recall"][1].mean()),
            "recall_at_10": float(measured["recall"][10].mean()),
            "recall_at_1_p": paired_p(measured["recall"][1], initial[1]),
            "recall_at_10_p": paired_p(measured["recall"][10], initial[10]),
            "top1_success_rate": float(np.mean([d.success for d in top1])) if top1 else None,
            "top1_avg_success_length": float(np.mean(top1_lengths)) if top1_lengths else None,
            "top1_success_p": paired_p(successes, np.array([d.success for d in top1], dtype=float)) if top1 else None,
            "gave_up": float(np.mean([d.gave_up for d in beam])),
            "train_success_per_batch": measured["train_success"],
            "train_length_per_batch": measured.get("train_length"),
        })
    return rows


def dialog_rows(dialogs: list[CommandDialog]) -> list[dict]:
    return [{"goal": {"action": d.goal.action, "args": d.goal.arguments}, "success": d.success, "turns": d.length,
             "gave_up": d.gave_up, "dialog": [[act.kind, text] for act, text in d.turns]} for d in dialogs]


def results_document(config: CommandExperiment, results: dict, bus: bool, progress: list[dict] | None = None,
                     gave_up=None) -> dict:
    """results.json: the rows and test dialogs of the agents that finished (every agent, unless the
    experiment gave up: then also why, and `progress`, every batch started and which dialogs ended)."""
    from services.simulator.experiments.partial import partial_fields
    document = {"experiment": "commands", "complete": gave_up is None, "bus": bus, "config": config.__dict__,
                "setup": results.get("setup"), "rows": summary_rows(results) if "initial_recall" in results else [],
                "test_dialogs": {name: dialog_rows(measured["test"][measured.get("beam", DEFAULT_BEAM)])
                                 for name, measured in results.get("agents", {}).items()}}
    if progress is not None:
        document["progress"] = progress
    if gave_up is not None:
        document.update(partial_fields(gave_up))
    return document


# -- over the services (`opal experiment commands --bus`) -----------------------------------------
# The simulated users talk over Zenoh; each turn goes nlu (the agent's parser) -> grounding (the
# knowledge base and the HIS belief) -> selection (the summary state and candidate acts) ->
# policy (static or the agent's KTD-Q). The trainer resets each agent (CommandReset: the seed
# parser over the training goals, the policy imitating the static one's dialogs), logs every
# finished dialog and learns at each CommandBarrier. The users, the goals and every draw are the
# in-process experiment's, and the services run the same pure functions, so the dialogs are the
# same.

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
        state = command_dialog_state(session, self.agent, seed, static, explore, beam_size)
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


def run_on_bus(args, settings, world: OfficeWorld, config: CommandExperiment, tick) -> tuple[dict, list[dict]]:
    """Bring up the services in a fresh namespace, run every agent through them, stop them. Returns
    the results and the progress of every batch; GaveUp when a service stopped answering (its
    `results`: the parts that were over)."""
    import sys
    import time

    from services.runtime.deployment import deployment
    from services.simulator.experiments.partial import GaveUp, Ledger
    from services.models.store import ModelStore
    from services.worlds.context import cache_features

    print(f"over the services in ns {settings.ns} (run dir {settings.run_dir})", file=sys.stderr)
    ledger, results = Ledger(), {}
    with deployment(settings, skills="commands", timeout=args.timeout, trainer_timeout=args.trainer_timeout,
                    warm=cache_features) as running:
        try:
            run_on_services(running.client, ModelStore(settings.run_dir / "models"), CommandDomain(world), config,
                            f"c{time.strftime('%H%M%S')}", args.concurrency, tick, args.timeout, ledger, results)
        except GaveUp as exc:
            raise GaveUp(exc.cause, exc.ledger, results) from exc.cause
    return results, ledger.progress()


# The protocols' settings: "thesis" is section 3.6's (4 batches of 50 training dialogs across the
# four agents, i.e. about 12 per agent per batch, l.487; 100 test dialogs, l.489; the people's
# language of the Mechanical Turk users, l.479; typed, so no recognition noise; the top-1 agent
# of Table 3.4, l.580); "current" is opal's before the reproduction (50 a batch per agent, the
# generator's users).
CURRENT_AGENTS = ("initial", "parser", "dialog", "full", "batchwise")
PROTOCOLS = {
    "thesis": {"batches": 4, "batch_size": 12, "test_dialogs": 100, "heldout": 200, "imitation": 100,
               "users": "people", "asr_noise": 0.0, "agents": tuple(AGENTS), "switched_off": ("batchwise",)},
    "current": {"batches": 4, "batch_size": 50, "test_dialogs": 100, "heldout": 200, "imitation": 100,
                "users": "generator", "asr_noise": 0.0, "agents": CURRENT_AGENTS, "switched_off": None},
}
QUICK = {"thesis": {"batch_size": 6, "test_dialogs": 30, "heldout": 60, "imitation": 30},
         "current": {"batch_size": 10, "test_dialogs": 30, "heldout": 60, "imitation": 30}}


def protocol_config(protocol: str, quick: bool = False, seed: int = 0, **overrides) -> CommandExperiment:
    """The protocol's experiment; `overrides` (None: the protocol's) are the flags given."""
    settings = {**PROTOCOLS[protocol], **(QUICK[protocol] if quick else {})}
    settings.update({k: v for k, v in overrides.items() if v is not None and k in settings})
    return CommandExperiment(batches=settings["batches"], batch_size=settings["batch_size"],
                             test_dialogs=settings["test_dialogs"], heldout_commands=settings["heldout"],
                             imitation_dialogs=settings["imitation"], seed=seed, agents=tuple(settings["agents"]),
                             test_users=overrides.get("test_users") or "paraphrase", users=settings["users"],
                             asr_noise=settings["asr_noise"], switched_off=settings["switched_off"])


def seed_summary(results: dict) -> dict:
    """One seed's results as plain data (what a seed's process sends back): the rows, the test
    dialogs, and per dialog and command the outcomes the tests pair."""
    outcomes = {}
    for name, measured in results["agents"].items():
        beam = measured.get("beam", DEFAULT_BEAM)
        outcomes[name] = {"success": [float(d.success) for d in measured["test"][beam]],
                          "success_lengths": [d.length for d in measured["test"][beam] if d.success],
                          "top1_success": [float(d.success) for d in measured["test"].get(1, [])],
                          "top1_success_lengths": [d.length for d in measured["test"].get(1, []) if d.success],
                          "recall_at_1": measured["recall"][1].tolist(), "recall_at_10": measured["recall"][10].tolist()}
    outcomes["initial-parser"] = {"recall_at_1": results["initial_recall"][1].tolist(),
                                  "recall_at_10": results["initial_recall"][10].tolist()}
    return {"setup": results["setup"], "rows": summary_rows(results), "outcomes": outcomes,
            "test_dialogs": {name: dialog_rows(measured["test"][measured.get("beam", DEFAULT_BEAM)])
                             for name, measured in results["agents"].items()}}


def seed_job(item: tuple[str | None, dict]) -> dict:
    """One seed in its own process: (the building's file or None, the experiment's fields)."""
    office, fields = item
    return seed_summary(run_experiment(OfficeWorld.load(office), CommandExperiment(**fields)))


# The thesis' rows and figures (section 3.7): Table 3.2 in percent and turns, Table 3.3 as
# fractions, Table 3.4 as a fraction and turns; dialog lengths are of successful dialogs (l.559, 588)
TABLE_3_2 = {"initial": ("None (initial agent)", None, None), "parser": ("Parser", 75, 12.43),
             "dialog": ("Dialog", 59, 11.73), "full": ("Parser & Dialog - full", 72, 12.76),
             "batchwise": ("Parser & Dialog - batchwise", 78, 10.61)}
TABLE_3_3 = {"initial": ("None", 0.564, 0.611), "parser": ("Only parser", 0.588, 0.671),
             "dialog": ("Only dialog", 0.564, 0.623), "full": ("Parser and dialog - full", 0.588, 0.647),
             "batchwise": ("Parser and dialog - batchwise", 0.576, 0.670),
             "batchwise-top1": ("Parser and dialog - batchwise, top parse only (trained so)", None, None)}
TOP1_TRAINED, TOP1_AT_TEST = "1", "1 (batchwise agent, beam switched off at test only)"


def comparisons(summaries: list[dict]) -> list:
    """The Comparison cells of Tables 3.2-3.4, each over the seeds."""
    from services.simulator.experiments.reproduce import Comparison, mean_ci95

    def over_seeds(agent: str, key: str, scale: float = 1.0):
        values = [row[key] for s in summaries for row in s["rows"] if row["agent"] == agent and row[key] is not None]
        return mean_ci95([v * scale for v in values])
    agents = [row["agent"] for row in summaries[0]["rows"]]
    cells = []
    for agent in agents:
        if agent in TABLE_3_2:
            name, success, length = TABLE_3_2[agent]
            cells += [Comparison("3.2", name, "% successful dialogs", success, over_seeds(agent, "success_rate", 100)),
                      Comparison("3.2", name, "Average dialog length", length, over_seeds(agent, "avg_success_length"))]
    for agent in agents:
        name, at_1, at_10 = TABLE_3_3[agent]
        cells += [Comparison("3.3", name, "Recall@1", at_1, over_seeds(agent, "recall_at_1")),
                  Comparison("3.3", name, "Recall@10", at_10, over_seeds(agent, "recall_at_10"))]
    if "batchwise-top1" in agents:
        cells += [Comparison("3.4", TOP1_TRAINED, "% successful dialogs", 0.59, over_seeds("batchwise-top1", "success_rate")),
                  Comparison("3.4", TOP1_TRAINED, "Dialog length", 9.17, over_seeds("batchwise-top1", "avg_success_length"))]
    if "batchwise" in agents:
        cells += [Comparison("3.4", "10", "% successful dialogs", 0.64, over_seeds("batchwise", "success_rate")),
                  Comparison("3.4", "10", "Dialog length", 12.18, over_seeds("batchwise", "avg_success_length")),
                  Comparison("3.4", TOP1_AT_TEST, "% successful dialogs", None,
                             over_seeds("batchwise", "top1_success_rate")),
                  Comparison("3.4", TOP1_AT_TEST, "Dialog length", None,
                             over_seeds("batchwise", "top1_avg_success_length"))]
    return cells


def significance(summaries: list[dict]) -> list[dict]:
    """The thesis' tests: paired t-tests (scipy.stats.ttest_rel) of success between agents on the
    same test users, over the seeds' success rates and over every test dialog (the thesis'
    unit); Recall paired over the same held-out commands against the initial parser (Table
    3.3); the lengths of successful dialogs, which do not pair, by Welch's test."""
    from services.simulator.experiments.reproduce import paired_p, welch_p

    def pooled(agent: str, key: str) -> list[float]:
        return [v for s in summaries for v in s["outcomes"][agent][key]]

    def seed_means(agent: str, key: str) -> list[float]:
        return [float(np.mean(s["outcomes"][agent][key])) for s in summaries]
    agents = list(summaries[0]["outcomes"])
    found = []

    def success_test(table: str, a: str, key_a: str, b: str, key_b: str, label: str) -> None:
        found.append({"table": table, "test": f"success, {label}", "paired_over_seeds": paired_p(
            seed_means(a, key_a), seed_means(b, key_b)), "paired_over_dialogs": paired_p(pooled(a, key_a), pooled(b, key_b)),
            "seeds": len(summaries), "dialogs": len(pooled(a, key_a))})
        length_a, length_b = pooled(a, key_a + "_lengths"), pooled(b, key_b + "_lengths")
        found.append({"table": table, "test": f"length of successful dialogs, {label}",
                      "welch_over_dialogs": welch_p(length_a, length_b), "dialogs": [len(length_a), len(length_b)]})
    if "batchwise" in agents:
        for other in ("parser", "dialog", "full", "initial"):
            if other in agents:
                success_test("3.2", "batchwise", "success", other, "success", f"batchwise vs {other}")
    for agent in agents:
        if agent in ("initial", "initial-parser"):
            continue
        for k in (1, 10):
            key = f"recall_at_{k}"
            found.append({"table": "3.3", "test": f"Recall@{k}, {agent} vs the initial parser",
                          "paired_over_commands": paired_p(pooled(agent, key), pooled("initial-parser", key)),
                          "commands": len(pooled(agent, key))})
    if "batchwise" in agents:
        if "batchwise-top1" in agents:
            success_test("3.4", "batchwise", "success", "batchwise-top1", "success", "beam of 10 vs the top-1 agent")
        success_test("3.4", "batchwise", "success", "batchwise", "top1_success", "beam of 10 vs beam switched off at test")
    return found


def test_lines(tests: list[dict]) -> list[str]:
    def p(value) -> str:
        return "undefined" if value is None else f"{value:.3g}"
    lines = []
    for test in tests:
        ps = ", ".join(f"{key.replace('_', ' ')} p = {p(value)}" for key, value in test.items()
                       if key.startswith(("paired", "welch")))
        lines.append(f"Table {test['table']}, {test['test']}: {ps}")
    return lines


def curves(summaries: list[dict]) -> dict:
    """Training success and dialog length per batch, per agent, per seed."""
    found = {"success": {}, "dialog length": {}}
    for summary in summaries:
        for row in summary["rows"]:
            found["success"].setdefault(row["agent"], []).append(row["train_success_per_batch"])
            found["dialog length"].setdefault(row["agent"], []).append(row["train_length_per_batch"])
    return found


def run_cli(args) -> int:
    import dataclasses
    import sys
    from pathlib import Path

    from rich.console import Console

    from services.progress import progress_bar
    from services.simulator.experiments.partial import GaveUp, write_results
    from services.simulator.experiments.reproduce import comparison_markdown, report_directory, run_seeds, write_report
    from services.worlds.office import OfficeError

    try:
        world = OfficeWorld.load(args.office)
    except OfficeError as exc:
        print(f"opal experiment commands: {exc}", file=sys.stderr)
        return 2
    if args.bus and args.seeds > 1:
        print("opal experiment commands --bus: one seed per deployment (add --seeds 1)", file=sys.stderr)
        return 2
    seeds = list(range(args.seed, args.seed + args.seeds))
    configs = [protocol_config(args.protocol, args.quick, seed, batches=args.batches, batch_size=args.batch_size,
                               test_dialogs=args.test_dialogs, heldout=args.heldout, imitation=args.imitation,
                               agents=args.agents, users=args.users, asr_noise=args.asr_noise,
                               test_users=args.test_users) for seed in seeds]
    config = configs[0]
    gave_up, progress, run_dir = None, None, args.run_dir
    if args.bus:
        from services.runtime.deployment import experiment_settings
        settings = experiment_settings(args, "commands")
        run_dir = settings.run_dir
        total = len(config.agents) * config.batches * config.batch_size + test_dialog_count(config)
        with progress_bar(total=total + config.imitation_dialogs, desc="dialogs", unit="dialog", file=sys.stderr) as bar:
            try:
                results, progress = run_on_bus(args, settings, world, config, lambda: bar.update(1))
            except GaveUp as exc:  # a service stopped answering: keep and report the agents that finished
                gave_up, results, progress = exc, exc.results, exc.ledger.progress()
        summaries = [seed_summary(results)] if "initial_recall" in results else []
    else:
        office = str(args.office) if args.office else None
        with progress_bar(total=len(seeds), desc="seeds", unit="seed", file=sys.stderr) as bar:
            summaries = run_seeds(seed_job, [(office, dataclasses.asdict(c)) for c in configs], args.jobs,
                                  lambda: bar.update(1))
    console = Console(width=130)
    if args.bus:
        document = results_document(config, results, True, progress, gave_up)
    else:  # the first seed's as before, and every seed's
        first = summaries[0]
        document = {"experiment": "commands", "complete": True, "bus": False, "config": dataclasses.asdict(config),
                    "setup": first["setup"], "rows": first["rows"], "test_dialogs": first["test_dialogs"],
                    "per_seed": [{"seed": seed, **{k: s[k] for k in ("setup", "rows", "test_dialogs", "outcomes")}}
                                 for seed, s in zip(seeds, summaries)]}
    document["protocol"] = args.protocol
    if summaries:
        cells, tests = comparisons(summaries), significance(summaries)
        document.update({"comparison": [dataclasses.asdict(c) for c in cells], "tests": tests})
        for seed, summary in zip(seeds, summaries):
            setup = summary["setup"]
            console.print(f"seed {seed}: {setup['train_goals']} training goals, {setup['test_goals']} unseen test goals; "
                          f"{setup['seed_pairs']} seed pairs; KTD-Q agrees with the static policy on "
                          f"{setup['imitation_agreement']:.0%} of its turns (static success "
                          f"{setup['static_success']:.2f})")
        title = f"Chapter 3 ({args.protocol} protocol, {config.batches} x {config.batch_size} dialogs per agent)"
        report = report_directory(args, run_dir or Path("runs"), "commands")
        written = write_report(report, title, cells, curves(summaries), test_lines(tests))
        console.print(comparison_markdown(cells), markup=False)
        for line in test_lines(tests):
            console.print(f"- {line}", markup=False)
        console.print(f"report: {', '.join(map(str, written))}", markup=False)
    if gave_up is not None:
        console.print(f"INCOMPLETE: gave up ({gave_up}); the results have the agents that finished. Finished:")
        for line in gave_up.ledger.summary(lambda part: f"  {part['agent']}"):
            console.print(line)
    return write_results("commands", document, run_dir, bool(args.bus), args.json, gave_up)
