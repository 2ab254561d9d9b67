"""The 10 Hz ground-truth observation that NAVSIM's metric cache builds from the 2 Hz annotations (docs/pdm_score.md).

Quirks kept on purpose, because they change scores: frames get nominal times 0.5*k; an object is interpolated
only between its first and last sighting (never extrapolated, gaps bridged linearly); an object seen in a single
2 Hz frame is present, frozen, at EVERY 10 Hz step; box size comes from the first sighting; heading is unwrapped
over the sightings, interpolated and wrapped back; the object's "unique" state (used to decide whether it is
stopped) is its first appearance in the 10 Hz sequence.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from navsim_io.geometry import box_corners, wrap_angle
from navsim_io.pdm.world import AGENT_TYPES, AgentTracks

SIGHTING_INTERVAL_S = 0.5
STEP_S = 0.1


@dataclass
class Observation:
    """Boxes of every track at 10 Hz steps t = 0.1*k (k = 0..T-1), global frame."""

    tokens: list[str]
    types: list[str]
    present: np.ndarray  # (T, N) bool
    boxes: np.ndarray  # (T, N, 5) x, y, heading, length, width (box centre)
    corners: np.ndarray  # (T, N, 4, 2) FL, RL, RR, FR
    is_agent: np.ndarray  # (N,) bool: nuPlan AGENT_TYPES (carry velocity; NC value 0 instead of 0.5)
    first_speed: np.ndarray  # (N,) speed at first 10 Hz appearance ("stopped track" test)

    @property
    def num_steps(self) -> int:
        return int(self.present.shape[0])

    def without(self, drop: np.ndarray) -> "Observation":
        """The observation minus the tracks flagged in `drop` (N,)."""
        keep = ~np.asarray(drop, dtype=bool)
        return Observation([t for t, k in zip(self.tokens, keep) if k], [t for t, k in zip(self.types, keep) if k],
                           self.present[:, keep], self.boxes[:, keep], self.corners[:, keep], self.is_agent[keep],
                           self.first_speed[keep])


def interpolate_observation(agents: AgentTracks, horizon_s: float) -> Observation:
    """10 Hz observation over [0, horizon_s] from the 2 Hz sightings, as `_interpolate_gt_observation` does."""
    num_sightings = int(round(horizon_s / SIGHTING_INTERVAL_S)) + 1
    sighting_times = np.arange(num_sightings, dtype=float) * SIGHTING_INTERVAL_S
    step_times = np.arange(int(horizon_s / STEP_S) + 1, dtype=float) * STEP_S
    num_steps, num_tracks = len(step_times), agents.num_tracks
    frames = min(num_sightings, agents.num_frames)

    present = np.zeros((num_steps, num_tracks), dtype=bool)
    boxes = np.zeros((num_steps, num_tracks, 5))
    velocities = np.zeros((num_steps, num_tracks, 2))
    is_agent = np.array([t in AGENT_TYPES for t in agents.types], dtype=bool)
    keep = np.zeros(num_tracks, dtype=bool)
    for n in range(num_tracks):
        seen = np.flatnonzero(agents.present[:frames, n])
        if len(seen) == 0:
            continue
        keep[n] = True
        first = agents.boxes[seen[0], n]
        length, width = first[3], first[4]
        velocity = agents.velocities[seen, n] if is_agent[n] else np.zeros((len(seen), 2))
        if len(seen) == 1:
            present[:, n] = True
            boxes[:, n] = [first[0], first[1], first[2], length, width]
            velocities[:, n] = velocity[0]
            continue
        times = sighting_times[seen]
        inside = (step_times >= times[0]) & (step_times <= times[-1])
        t = step_times[inside]
        heading = np.unwrap(agents.boxes[seen, n, 2])
        present[inside, n] = True
        boxes[inside, n, 0] = np.interp(t, times, agents.boxes[seen, n, 0])
        boxes[inside, n, 1] = np.interp(t, times, agents.boxes[seen, n, 1])
        boxes[inside, n, 2] = wrap_angle(np.interp(t, times, heading))
        boxes[inside, n, 3] = length
        boxes[inside, n, 4] = width
        velocities[inside, n, 0] = np.interp(t, times, velocity[:, 0])
        velocities[inside, n, 1] = np.interp(t, times, velocity[:, 1])

    first_step = np.argmax(present, axis=0)
    first_velocity = velocities[first_step, np.arange(num_tracks)]
    corners = box_corners(boxes[..., 0], boxes[..., 1], boxes[..., 2], boxes[..., 3], boxes[..., 4])
    obs = Observation(list(agents.tokens), list(agents.types), present, boxes, corners, is_agent,
                      np.hypot(first_velocity[:, 0], first_velocity[:, 1]))
    return obs.without(~keep)
