"""The stages of the commands skill:

nlu: UserTurn -> Understanding (the beam of parses, with the agent's parser "<agent>.parser")
grounding: -> CommandGrounding (the beam grounded in the knowledge base, the belief updated)
selection: -> CommandCandidates (the summary state and the full act of each summary act)
policy: -> SystemAct (the static policy, or the agent's KTD-Q "<agent>.command-policy")
"""
from __future__ import annotations

from functools import cached_property

from schemas.messages import CommandCandidates, CommandGrounding, ModelVersion, SystemAct, Understanding, UserTurn
from services.skills.commands.command_grounding import ground_command
from services.skills.commands.his_belief import GoalSpace
from services.skills.commands.knowledge_base import KnowledgeBase
from services.skills.commands.ccg.parser import SemanticParser
from services.skills.commands.command_parser import seed_parser, understand_command
from services.skills.commands.command_decide import decide_command
from services.skills.commands.command_ktdq import CommandPolicy
from services.skills.commands.command_candidates import command_candidates
from services.models.announced import AnnouncedModels
from services.models.store import ModelStore
from services.worlds.context import office_world


class Understand:
    inputs = (("dialog/*/user", UserTurn),)

    def __init__(self, service):
        self.office = office_world(service.settings)
        self.parsers = AnnouncedModels(service, ModelStore(service.settings.run_dir / "models"), ".parser",
                                       lambda path: SemanticParser.load(self.office, path), warm_start=True)

    @cached_property
    def seed(self) -> SemanticParser:
        """The seed-initialised parser, for agents the trainer has not trained."""
        return seed_parser(self.office)[0]

    def __call__(self, turn: UserTurn) -> Understanding:
        parser, versions = self.parsers.get(turn.state.agent)
        return understand_command(turn, parser or self.seed, versions)

    def take(self, announced: ModelVersion) -> bool:
        return self.parsers.take(announced)


class Ground:
    inputs = (("dialog/*/nlu", Understanding),)

    def __init__(self, service):
        self.settings = service.settings

    @cached_property
    def office(self) -> tuple[KnowledgeBase, GoalSpace]:
        """The building's knowledge base and goal space, built at the first command dialog."""
        world = office_world(self.settings)
        return KnowledgeBase(world), GoalSpace(world)

    def __call__(self, understanding: Understanding) -> CommandGrounding:
        return ground_command(understanding, *self.office)

    def take(self, announced: ModelVersion) -> bool:
        return False


class Select:
    inputs = (("dialog/*/command-grounding", CommandGrounding),)

    def __init__(self, service):
        self.settings = service.settings

    @cached_property
    def goal_space(self) -> GoalSpace:
        return GoalSpace(office_world(self.settings))

    def __call__(self, grounding: CommandGrounding) -> CommandCandidates:
        return command_candidates(grounding, self.goal_space)

    def take(self, announced: ModelVersion) -> bool:
        return False


class Decide:
    inputs = (("dialog/*/command-candidates", CommandCandidates),)

    def __init__(self, service):
        self.office = office_world(service.settings)
        self.policies = AnnouncedModels(service, ModelStore(service.settings.run_dir / "models"), ".command-policy",
                                        CommandPolicy.load, warm_start=True)

    def __call__(self, candidates: CommandCandidates) -> SystemAct:
        policy, versions = self.policies.get(candidates.state.agent)  # none yet: the static policy
        return decide_command(candidates, policy, self.office, versions)

    def take(self, announced: ModelVersion) -> bool:
        return self.policies.take(announced)


STAGES = {"nlu": Understand, "grounding": Ground, "selection": Select, "policy": Decide}
