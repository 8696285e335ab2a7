"""Model names: each agent's models are scoped by its name, with the kind as suffix."""
from __future__ import annotations


def classifiers_model(agent: str) -> str:
    """Models are scoped by agent, so agents learning side by side never share labels."""
    return f"{agent}.classifiers"


def agent_of(model_name: str) -> str:
    return model_name.removesuffix(".classifiers")


def policy_model(agent: str) -> str:
    """A learned dialog policy (chapter 5), named by the agent that learns it."""
    return f"{agent}.policy"


def command_policy_model(agent: str) -> str:
    """Chapter 3's KTD-Q command-dialog policy of an agent."""
    return f"{agent}.command-policy"
