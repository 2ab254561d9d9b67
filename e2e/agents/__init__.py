"""Agents: NAVSIM's `AbstractAgent` interface (`base`), one package or module per model, each registering its
agent names where it is defined (`ego_mlp`; `transfuser`: agent, model, features, loss; `demo`: agent, planner,
losses), and the registry every tool builds agents from (`registry.build_agent(name, config)`).

Importing this package imports every model package, so that every agent name is registered.
"""

from e2e.agents import demo, ego_mlp, transfuser  # noqa: F401  (each registers its agents)
from e2e.agents.base import AbstractAgent, load_if_given
from e2e.agents.ego_mlp import EgoStatusMLPAgent
from e2e.agents.registry import (AGENT_REGISTRY, TOOL_SECTIONS, agent_from_checkpoint, agent_section, build_agent,
                                 register_agent, resolved_agent_config)
from e2e.agents.transfuser import TransfuserAgent

__all__ = ["AGENT_REGISTRY", "TOOL_SECTIONS", "AbstractAgent", "EgoStatusMLPAgent", "TransfuserAgent",
           "agent_from_checkpoint", "agent_section", "build_agent", "load_if_given", "register_agent",
           "resolved_agent_config"]
