"""Chapter 3's belief and acts as they travel in messages (CommandState), and back."""
from __future__ import annotations

from schemas.messages import CommandAct, CommandHypothesis, CommandPartition
from services.skills.commands.his_belief import Act, GoalSpace, Hypothesis, Partition, initial_belief
from services.worlds.office import Goal


def act_message(act: Act) -> CommandAct:
    goal = act.goal
    return CommandAct(act.kind, action=goal.action if goal else "", args=goal.arguments if goal else {},
                      role=act.role or "", value=act.value or "")


def act_of(message: CommandAct) -> Act:
    goal = Goal(message.action, tuple(sorted(message.args.items()))) if message.action else None
    return Act(message.kind, goal=goal, role=message.role or None, value=message.value or None)


def belief_message(belief: list[Partition]) -> list[CommandPartition]:
    return [CommandPartition(sorted(p.goals), p.belief) for p in belief]


def belief_of(message: list[CommandPartition], space: GoalSpace) -> list[Partition]:
    return [Partition(frozenset(p.goals), p.belief) for p in message] or initial_belief(space)


def hypotheses_message(hypotheses: list[Hypothesis]) -> list[CommandHypothesis]:
    return [CommandHypothesis(h.kind, sorted(h.goals), h.probability) for h in hypotheses]


def hypotheses_of(message: list[CommandHypothesis]) -> list[Hypothesis]:
    return [Hypothesis(h.kind, frozenset(h.goals), h.probability) for h in message]


def entity_name(world, entity: str) -> str:
    """How a person names a knowledge-base entity: "Carol Clark's office", "the kitchen"."""
    if entity in world.people:
        person = world.people[entity]
        return f"{person.first} {person.last}"
    if entity in world.places:
        place = world.places[entity]
        owner = world.people.get(place.owner) if place.owner else None
        # a person says "Carol Clark's office" and "the kitchen", not "carol's office" and "kitchen"
        return f"{entity_name(world, owner.id)}'s office" if owner else f"the {place.names[0]}"
    return f"the {world.items[entity].names[0]}"


def failure_text(world, action: str, args: dict[str, str], reason: str) -> str:
    """What the robot says when its executor could not act: "I could not reach the kitchen: ..."."""
    if action == "navigate":
        goal = f"reach {entity_name(world, args['location'])}"
    else:
        goal = f"bring {entity_name(world, args['item'])} to {entity_name(world, args['recipient'])}"
    return f"I could not {goal}: {reason}." if reason else f"I could not {goal}."


def act_text(act: Act, world) -> str:
    """What the robot says."""
    def name(entity: str) -> str:
        return entity_name(world, entity)

    def goal_text(goal: Goal) -> str:
        args = goal.arguments
        if goal.action == "navigate":
            return f"go to {name(args['location'])}"
        return f"bring {name(args['item'])} to {name(args['recipient'])}"
    questions = {"location": "Where should I go?", "item": "What should I bring?", "recipient": "Who should get it?"}
    if act.kind == "repeat":
        return "Sorry, I did not understand. What should I do?"
    if act.kind == "request":
        return questions[act.role]
    if act.kind == "confirm":
        if act.goal is not None:
            return f"You want me to {goal_text(act.goal)}?"
        return f"Is the {act.role} {name(act.value)}?"
    return f"Okay: I will {goal_text(act.goal)}."
