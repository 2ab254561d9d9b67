"""Which agent a command scores: a torch-free baseline of navsim_io by name, or a learned agent of e2e from a
checkpoint and / or an agent config (`make_agent`). torch is imported only for a learned agent, so that scoring a
baseline keeps its process plain numpy (its scoring pool then forks, `navsim_io.parallel`)."""

from __future__ import annotations

from navsim_io.agents_basic import AGENT_FACTORIES, build_agent
from navsim_io.config import ConfigError, read_yaml

DEFAULT_AGENT = "constant_velocity"


def make_agent(name: str | None, checkpoint: str | None, agent_config: str | None = None):
    """A torch-free baseline by name, else a learned agent of e2e: from `agent_config` (an agent YAML or a saved
    config.yaml) with `checkpoint`'s weights, or, with a checkpoint alone, from the config saved in it. `name`
    None: the agent that checkpoint / agent_config holds (constant velocity without either)."""
    if name is None and checkpoint is None and agent_config is None:
        name = DEFAULT_AGENT
    if name in AGENT_FACTORIES and checkpoint is None and agent_config is None:
        return build_agent(name)
    try:
        from e2e.agents import agent_from_checkpoint, agent_section, build_agent as build_learned_agent
        from e2e.checkpoints import CHECKPOINT_FORMAT
    except ImportError as exc:
        raise ConfigError(f"agent '{name}' is not a baseline ({', '.join(sorted(AGENT_FACTORIES))}) and the "
                          f"learned agents of e2e cannot be imported: {exc}") from None
    try:
        if agent_config is None and checkpoint is not None:
            try:
                agent = agent_from_checkpoint(checkpoint)
            except ValueError as exc:
                if f"not a {CHECKPOINT_FORMAT} file" not in str(exc):
                    raise
                raise ConfigError(
                    f"{exc}. checkpoint= alone works for tools/train_e2e.py checkpoints, which hold their agent's "
                    f"config; this file holds none (e.g. a NAVSIM Lightning .ckpt or a bare state dict): pass "
                    f"agent=<name> agent_config=configs/<agent>.yaml (or the run's config.yaml) with "
                    f"checkpoint={checkpoint}") from None
            if name is not None and agent.name() != name:
                raise ConfigError(f"checkpoint {checkpoint} holds agent '{agent.name()}', not agent={name}; "
                                  f"leave agent= unset to score the checkpoint's agent")
            return agent
        config = agent_section(read_yaml(agent_config), agent_config) if agent_config else {}
        if name is None:
            name = config.get("agent")
            if not name:
                raise ConfigError(f"agent_config={agent_config} names no agent (no 'agent' key): give agent=")
        if checkpoint is not None:
            config["checkpoint_path"] = str(checkpoint)
        return build_learned_agent(name, config)
    except (KeyError, ValueError) as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(str(exc.args[0]) if exc.args else repr(exc)) from None


def agent_names(cfg: dict) -> list[str | None]:
    """The agent= names; [None] when agent= is unset (the checkpoint's / agent config's agent, or the default)."""
    if cfg["agent"] is None:
        return [None] if cfg["checkpoint"] is not None or cfg["agent_config"] is not None else [DEFAULT_AGENT]
    names = cfg["agent"] if isinstance(cfg["agent"], list) else [cfg["agent"]]
    if not names:
        raise ConfigError("option 'agent' is an empty list; give at least one agent name")
    if cfg["checkpoint"] is not None and len(names) != 1:
        raise ConfigError("checkpoint= scores one agent; give a single agent=")
    return [str(n) for n in names]
