"""The registry every tool builds agents from: `build_agent(name, config)`, and `agent_from_checkpoint`.

Each model registers itself where it is defined (`@register_agent(name)`); `e2e.agents` imports every model
package, so every name is registered whatever the caller imported.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Callable

import torch
from torch import nn

from e2e.checkpoints import CheckpointError, load_checkpoint, load_model_state
from navsim_io.config import ConfigError

if TYPE_CHECKING:
    from e2e.agents.base import AbstractAgent

AGENT_REGISTRY: dict[str, Callable[[dict], AbstractAgent]] = {}
# The training tool's section of an agent YAML (configs/*.yaml), not part of the agent's config.
TOOL_SECTIONS = ("train",)


def register_agent(name: str, factory: Callable[[dict], AbstractAgent] | None = None):
    """Make `build_agent(name, config)` construct an agent with `factory(config)`; a name is registered once.

    Without `factory`, a decorator: `@register_agent("ego_mlp")` above the class (or factory function) where the
    model is defined."""
    if factory is None:
        return lambda f: register_agent(name, f)
    if name in AGENT_REGISTRY and AGENT_REGISTRY[name] is not factory:
        raise ValueError(f"agent name '{name}' is already registered")
    AGENT_REGISTRY[name] = factory
    return factory


def build_agent(name: str, config: dict | None = None) -> AbstractAgent:
    """The agent called `name`, from its config dict (the agent YAML: `agent`, `checkpoint_path`, model keys)."""
    config = dict(config or {})
    if config.get("agent") not in (None, name):
        raise ValueError(f"build_agent('{name}'): the config is for agent '{config['agent']}'")
    if name not in AGENT_REGISTRY:
        raise KeyError(f"unknown agent '{name}' (known: {', '.join(sorted(AGENT_REGISTRY))})")
    return AGENT_REGISTRY[name](config)


def agent_section(loaded: dict, source: str = "config") -> dict:
    """The agent config in a YAML: the `agent:` mapping of a run's saved config.yaml, or an agent YAML
    (configs/*.yaml: `agent: <name>` + model keys) without the training tool's `train:` section."""
    if isinstance(loaded.get("agent"), dict):
        return dict(loaded["agent"])
    if isinstance(loaded.get("agent"), str):
        return {k: v for k, v in loaded.items() if k not in TOOL_SECTIONS}
    raise ConfigError(f"{source}: needs a top-level 'agent' (an agent name, as in configs/*.yaml, or the agent "
                     f"section of a saved config.yaml)")



def resolved_agent_config(agent_yaml: dict) -> dict:
    """Every model key of the agent in an agent YAML (`agent: <name>` + keys), as the agent resolves them."""
    section = agent_section(agent_yaml)
    name = section["agent"]
    return {"agent": name, **build_agent(name, section).config}


def agent_from_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> nn.Module:
    """Rebuild a trained agent from one of our checkpoints: the registry config saved in it, then its weights."""
    state = load_checkpoint(path, map_location=map_location)
    config = dict(state.get("agent_config") or {})
    config.pop("checkpoint_path", None)  # the weights come from this file
    name = config.get("agent") or state["agent"]
    try:
        agent = build_agent(name, config)
    except KeyError as exc:
        raise CheckpointError(f"{path}: agent '{name}' is not registered ({exc}); its model package must "
                              f"register it and be imported by e2e/agents/__init__.py") from None
    load_model_state(agent, state, path)
    return agent.to(map_location)
