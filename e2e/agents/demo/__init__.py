"""DeMo-E2E++: `agent` (registered as "demo_e2e": the TransFuser encoder + the decoupled planner), `planner`,
`losses` (the planner's winner-take-all terms)."""

from e2e.agents.demo.agent import DeMoE2EAgent

__all__ = ["DeMoE2EAgent"]
