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
from numba import njit

from navsim_io.geometry import wrap_angle
from navsim_io.pdm.corners import box_points
from navsim_io.pdm.unwrap import unwrap_correction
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


@njit(cache=True)
def _interp(v_lo: float, v_hi: float, x_lo: float, x_hi: float, t: float, exact: bool) -> float:
    """np.interp's arithmetic between two sightings (the left value at a sighting itself)."""
    return v_lo if exact else (v_hi - v_lo) / (x_hi - x_lo) * (t - x_lo) + v_lo


@njit(cache=True)
def _interpolate_tracks(boxes, velocities, seen, is_agent, sighting_times, step_times):
    """Present (K, N), boxes (K, N, 5) and first-appearance velocity (N, 2) of tracks seen at least once.

    Per step, the last sighting at or before it and the next one after it, as `np.interp` over the track's own
    sightings picks them; the heading is np.unwrap'ped over the sightings and left unwrapped here (a track seen
    once keeps its logged heading).
    """
    frames, num_tracks = seen.shape
    num_steps = step_times.shape[0]
    present = np.zeros((num_steps, num_tracks), np.bool_)
    out = np.zeros((num_steps, num_tracks, 5))
    first_velocity = np.zeros((num_tracks, 2))
    step_frame = np.searchsorted(sighting_times, step_times, side="right") - 1  # the frame at or before a step
    last_seen, next_seen = np.empty(frames, np.int64), np.empty(frames + 1, np.int64)
    values = np.empty((frames, 5))  # x, y, unwrapped heading, vx, vy
    for n in range(num_tracks):
        previous, correction, count = -1, 0.0, 0
        for f in range(frames):
            if seen[f, n]:
                if previous >= 0:
                    correction += unwrap_correction(boxes[f, n, 2] - boxes[previous, n, 2])
                previous, count = f, count + 1
            last_seen[f] = previous
            values[f, 0], values[f, 1], values[f, 2] = boxes[f, n, 0], boxes[f, n, 1], boxes[f, n, 2] + correction
            values[f, 3] = velocities[f, n, 0] if is_agent[n] else 0.0
            values[f, 4] = velocities[f, n, 1] if is_agent[n] else 0.0
        next_seen[frames] = frames
        for f in range(frames - 1, -1, -1):
            next_seen[f] = f if seen[f, n] else next_seen[f + 1]
        first, last = next_seen[0], last_seen[frames - 1]
        found_first = False
        for k in range(num_steps):
            t, sf = step_times[k], step_frame[k]
            if count == 1:  # seen once: present and frozen at every step
                lo = hi = first
            else:
                lo = last_seen[sf] if sf >= 0 else -1
                hi = next_seen[sf + 1] if sf + 1 < frames else frames
                if hi >= frames:  # past the last sighting: hold (only reached at the last one)
                    hi = lo
                if sf < 0 or lo < 0 or not t <= sighting_times[last]:
                    continue
            present[k, n] = True
            exact = sighting_times[lo] == t or lo == hi
            if count == 1:
                out[k, n] = boxes[first, n, :5]
            else:
                for d in range(3):
                    out[k, n, d] = _interp(values[lo, d], values[hi, d], sighting_times[lo], sighting_times[hi],
                                           t, exact)
                out[k, n, 3], out[k, n, 4] = boxes[first, n, 3], boxes[first, n, 4]
            if not found_first:
                found_first = True
                for d in range(2):
                    first_velocity[n, d] = _interp(values[lo, 3 + d], values[hi, 3 + d], sighting_times[lo],
                                                   sighting_times[hi], t, exact)
    return present, out, first_velocity


def interpolate_observation(agents: AgentTracks, horizon_s: float) -> Observation:
    """10 Hz observation over [0, horizon_s] from the 2 Hz sightings, as `_interpolate_gt_observation` does.

    Tracks never seen within the horizon are dropped; the interpolation is compiled, the trigonometry (heading
    wrap, corners) stays NumPy's.
    """
    num_sightings = int(round(horizon_s / SIGHTING_INTERVAL_S)) + 1
    sighting_times = np.arange(num_sightings, dtype=float) * SIGHTING_INTERVAL_S
    step_times = np.arange(int(horizon_s / STEP_S) + 1, dtype=float) * STEP_S
    frames = min(num_sightings, agents.num_frames)
    seen = agents.present[:frames].astype(bool)
    kept = np.flatnonzero(seen.any(axis=0))
    is_agent = np.array([agents.types[n] in AGENT_TYPES for n in kept], dtype=bool)
    present, boxes, first_velocity = _interpolate_tracks(
        np.ascontiguousarray(agents.boxes[:frames, kept], dtype=np.float64),
        np.ascontiguousarray(agents.velocities[:frames, kept], dtype=np.float64), np.ascontiguousarray(seen[:, kept]),
        is_agent, sighting_times[:frames], step_times)
    multi = seen[:, kept].sum(axis=0) > 1
    boxes[:, multi, 2] = wrap_angle(boxes[:, multi, 2])
    corners = box_points(boxes[..., 0], boxes[..., 1], np.cos(boxes[..., 2]), np.sin(boxes[..., 2]), boxes[..., 3],
                         boxes[..., 4])
    return Observation([agents.tokens[n] for n in kept], [agents.types[n] for n in kept], present, boxes, corners,
                       is_agent, np.hypot(first_velocity[:, 0], first_velocity[:, 1]))
