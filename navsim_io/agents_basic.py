"""Agents that need no learning, with NAVSIM's `compute_trajectory` semantics, and the agent protocol they share.

`navsim_io` cannot import torch, so the torch `AbstractAgent` lives in `e2e.agents`; the evaluator only relies on
the small protocol below, which that class satisfies too (it has NAVSIM's method names). Privileged agents
(`requires_scene = True`) receive the ground-truth `Scene` as a second argument, as in NAVSIM's
`run_pdm_score.py`; the submission writer refuses them.
"""

from __future__ import annotations

from typing import Callable, Protocol, runtime_checkable

import numpy as np

from navsim_io.geometry import absolute_to_relative_se2
from navsim_io.scene import NAVSIM_INTERVAL_LENGTH, AgentInput, Scene, SensorConfig, Trajectory, TrajectorySampling

DEFAULT_SAMPLING = TrajectorySampling(time_horizon=4, interval_length=0.5)


@runtime_checkable
class Agent(Protocol):
    """What the evaluator calls: NAVSIM's AbstractAgent inference interface, without torch."""

    requires_scene: bool

    def name(self) -> str: ...

    def initialize(self) -> None: ...

    def get_sensor_config(self) -> SensorConfig: ...

    def compute_trajectory(self, agent_input: AgentInput, scene: Scene | None = None) -> Trajectory: ...


class _SensorlessAgent:
    """Shared plumbing of the agents here: no sensors, nothing to initialise, a fixed output sampling."""

    requires_scene = False
    agent_name = ""

    def __init__(self, trajectory_sampling: TrajectorySampling = DEFAULT_SAMPLING) -> None:
        self._sampling = trajectory_sampling

    def name(self) -> str:
        return self.agent_name

    def initialize(self) -> None:
        pass

    def get_sensor_config(self) -> SensorConfig:
        return SensorConfig.build_no_sensors()

    def _scene_or_error(self, scene: Scene | None) -> Scene:
        if scene is None:
            raise ValueError(f"{type(self).__name__} is privileged: compute_trajectory needs the scene")
        return scene


class ConstantVelocityAgent(_SensorlessAgent):
    """NAVSIM's baseline: drive straight ahead at the current speed, `[(k+1)·dt·|v|, 0, 0]`."""

    agent_name = "constant_velocity"

    def compute_trajectory(self, agent_input: AgentInput, scene: Scene | None = None) -> Trajectory:
        speed = float(np.linalg.norm(agent_input.ego_statuses[-1].ego_velocity))
        times = self._sampling.interval_length * np.arange(1, self._sampling.num_poses + 1)
        poses = np.zeros((self._sampling.num_poses, 3))
        poses[:, 0] = speed * times
        return Trajectory(poses, self._sampling)


class StandStillAgent(_SensorlessAgent):
    """The floor every learned planner must clear: stay at the current pose (all-zero poses).

    Under PDMS v1.1 such a plan, if nobody hits the braking ego, keeps NC, DAC and TTC (and comfort when it is
    already slow) and loses most of ego progress where the reference moves; where the reference barely moves it
    scores 1. That share of scenes sets the floor a learned planner must clear.
    """

    agent_name = "stand_still"

    def compute_trajectory(self, agent_input: AgentInput, scene: Scene | None = None) -> Trajectory:
        return Trajectory(np.zeros((self._sampling.num_poses, 3)), self._sampling)


class HumanAgent(_SensorlessAgent):
    """Privileged log replay: the recorded future ego poses (NAVSIM's `scene.get_future_trajectory`)."""

    requires_scene = True
    agent_name = "human"

    def __init__(self, trajectory_sampling: TrajectorySampling = DEFAULT_SAMPLING) -> None:
        if not np.isclose(trajectory_sampling.interval_length, NAVSIM_INTERVAL_LENGTH):
            raise ValueError(f"HumanAgent replays the {NAVSIM_INTERVAL_LENGTH} s log frames; got an interval of "
                             f"{trajectory_sampling.interval_length} s")
        super().__init__(trajectory_sampling)

    def compute_trajectory(self, agent_input: AgentInput, scene: Scene | None = None) -> Trajectory:
        return self._scene_or_error(scene).get_future_trajectory(self._sampling.num_poses)


class PDMClosedAgent(_SensorlessAgent):
    """Privileged rule-based planner: PDM-Closed on the scene's GT boxes, map and route (the metric cache's
    reference for `metric`, whose scorer PDM-Closed uses to pick its proposal), resampled to the output sampling."""

    requires_scene = True
    agent_name = "pdm_closed"

    def __init__(self, trajectory_sampling: TrajectorySampling = DEFAULT_SAMPLING, metric: str = "v1.1") -> None:
        super().__init__(trajectory_sampling)
        self._metric = metric

    def compute_trajectory(self, agent_input: AgentInput, scene: Scene | None = None) -> Trajectory:
        scene = self._scene_or_error(scene)
        from navsim_io.pdm.world_builder import build_world  # map + planner code only when this agent is used

        world = build_world(scene, with_reference=True, metric=self._metric)
        return reference_trajectory(world.ego_state[:3], world.reference_poses, world.reference_times_s,
                                    self._sampling)


def reference_trajectory(ego_pose, reference_poses: np.ndarray, reference_times_s: np.ndarray,
                         sampling: TrajectorySampling) -> Trajectory:
    """Global reference poses at `reference_times_s` -> an ego-local Trajectory at `sampling`'s times."""
    from navsim_io.pdm.trajectory import interpolate_poses, pose_times_s

    times = pose_times_s(sampling.num_poses, sampling.interval_length)
    if times[-1] > reference_times_s[-1] + 1e-9:
        raise ValueError(f"reference covers {reference_times_s[-1]} s, {times[-1]} s requested")
    local = absolute_to_relative_se2(ego_pose, reference_poses)
    return Trajectory(interpolate_poses(reference_times_s, local[None], times)[0], sampling)


AGENT_FACTORIES: dict[str, Callable[..., Agent]] = {
    "constant_velocity": ConstantVelocityAgent,
    "stand_still": StandStillAgent,
    "human": HumanAgent,
    "pdm_closed": PDMClosedAgent,
}


def register_agent(name: str, factory: Callable[..., Agent]) -> None:
    """Hook for agents defined outside navsim_io (e.g. learned e2e agents built from a checkpoint)."""
    AGENT_FACTORIES[name] = factory


def build_agent(name: str, **kwargs) -> Agent:
    try:
        factory = AGENT_FACTORIES[name]
    except KeyError:
        raise ValueError(f"unknown agent '{name}' (known: {', '.join(sorted(AGENT_FACTORIES))})") from None
    return factory(**kwargs)
