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


def _interp_columns(values: np.ndarray, seen_times: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                    t: np.ndarray) -> np.ndarray:
    """np.interp of every track at once: values (F, N, D) at sighting times, lo/hi (K, N) the bracketing
    sightings of step times t (K,) (lo == hi at a sighting or at the last one): NumPy's arithmetic, same bits."""
    n = np.arange(values.shape[1])
    v_lo, v_hi = values[lo, n], values[hi, n]  # (K, N, D)
    x_lo, x_hi = seen_times[lo][..., None], seen_times[hi][..., None]
    exact = (x_lo == t[:, None, None]) | (lo == hi)[..., None]
    span = np.where(exact, 1.0, x_hi - x_lo)
    out = (v_hi - v_lo) / span * (t[:, None, None] - x_lo) + v_lo
    return np.where(exact, v_lo, out)


def _unwrap_sightings(heading: np.ndarray, seen: np.ndarray, last_seen: np.ndarray) -> np.ndarray:
    """np.unwrap of each track's headings over its own sightings (F, N), in place at the sighting frames.

    The same steps as np.unwrap on the compacted sequence: each sighting's difference to the previous sighting,
    its correction, and their running sum (the unseen frames add exact zeros to it).
    """
    previous = np.vstack([np.full((1, heading.shape[1]), -1), last_seen[:-1]])
    counted = seen & (previous >= 0)
    dd = np.where(counted, heading - np.take_along_axis(heading, np.maximum(previous, 0), axis=0), 0.0)
    ddmod = np.mod(dd + np.pi, 2.0 * np.pi) - np.pi
    ddmod = np.where((ddmod == -np.pi) & (dd > 0), np.pi, ddmod)
    correction = np.where(counted & (np.abs(dd) >= np.pi), ddmod - dd, 0.0)
    return heading + np.cumsum(correction, axis=0)


def interpolate_observation(agents: AgentTracks, horizon_s: float) -> Observation:
    """10 Hz observation over [0, horizon_s] from the 2 Hz sightings, as `_interpolate_gt_observation` does.

    All tracks at once: each step takes the last sighting at or before it and the next one after it (gaps are
    bridged linearly between sightings), exactly as `np.interp` over a track's own sightings would.
    """
    num_sightings = int(round(horizon_s / SIGHTING_INTERVAL_S)) + 1
    sighting_times = np.arange(num_sightings, dtype=float) * SIGHTING_INTERVAL_S
    step_times = np.arange(int(horizon_s / STEP_S) + 1, dtype=float) * STEP_S
    num_tracks = agents.num_tracks
    frames = min(num_sightings, agents.num_frames)
    if frames == 0 or num_tracks == 0:
        return Observation([], [], np.zeros((len(step_times), 0), bool), np.zeros((len(step_times), 0, 5)),
                           np.zeros((len(step_times), 0, 4, 2)), np.zeros(0, bool), np.zeros(0))
    seen = agents.present[:frames].astype(bool)
    keep = seen.any(axis=0)
    is_agent = np.array([t in AGENT_TYPES for t in agents.types], dtype=bool)
    frame_idx = np.arange(frames)
    # Last sighting at or before each frame (forward fill), first sighting after it (backward fill).
    last_seen = np.maximum.accumulate(np.where(seen, frame_idx[:, None], -1), axis=0)
    next_seen = np.minimum.accumulate(np.where(seen, frame_idx[:, None], frames)[::-1], axis=0)[::-1]
    first, last = next_seen[0], last_seen[-1]
    times = sighting_times[:frames]
    # Per step, the frame at or before it (by the same float comparison np.interp makes).
    step_frame = np.searchsorted(times, step_times, side="right") - 1
    valid_step = step_frame >= 0
    step_frame = np.clip(step_frame, 0, frames - 1)
    lo = last_seen[step_frame]  # (K, N), -1 before the first sighting
    after = np.minimum(step_frame + 1, frames - 1)
    hi = np.where((step_frame + 1 < frames)[:, None], next_seen[after], frames)
    hi = np.where(hi >= frames, lo, hi)  # past the last sighting: hold (only reached at the last one)
    single = seen.sum(axis=0) == 1
    inside = valid_step[:, None] & (lo >= 0) & (step_times[:, None] <= times[np.maximum(last, 0)][None])
    present = np.where(single[None], keep[None], inside & keep[None])
    lo, hi = np.where(single[None], first[None], np.maximum(lo, 0)), np.where(single[None], first[None], hi)
    lo, hi = np.where(present, lo, 0), np.where(present, hi, 0)

    boxes = np.zeros((len(step_times), num_tracks, 5))
    first_box = agents.boxes[np.minimum(first, frames - 1), np.arange(num_tracks)]  # size: first sighting
    unwrapped = _unwrap_sightings(agents.boxes[:frames, :, 2], seen, last_seen)
    vel = np.where(is_agent[None, :, None], agents.velocities[:frames], 0.0)
    values = np.concatenate([agents.boxes[:frames, :, :2], unwrapped[..., None], vel], axis=-1)  # (F, N, 5)
    interpolated = _interp_columns(values, times, lo, hi, step_times)
    boxes[..., :2] = interpolated[..., :2]
    boxes[..., 2] = wrap_angle(interpolated[..., 2])
    boxes[..., 3] = first_box[:, 3]
    boxes[..., 4] = first_box[:, 4]
    velocities = interpolated[..., 3:]
    boxes = np.where(single[None, :, None], first_box[None, :, :5], boxes)  # seen once: frozen, heading as logged
    boxes = np.where(present[..., None], boxes, 0.0)
    velocities = np.where(present[..., None], velocities, 0.0)

    first_step = np.argmax(present, axis=0)
    first_velocity = velocities[first_step, np.arange(num_tracks)]
    corners = box_corners(boxes[..., 0], boxes[..., 1], boxes[..., 2], boxes[..., 3], boxes[..., 4])
    obs = Observation(list(agents.tokens), list(agents.types), present, boxes, corners, is_agent,
                      np.hypot(first_velocity[:, 0], first_velocity[:, 1]))
    return obs.without(~keep)
