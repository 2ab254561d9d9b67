"""PDM-Closed's proposal unroll compiled: IDM along each lateral path with the leading-object search.

The unroll is sequential in time (each step's leader depends on the last step's progress), so NumPy pays its
per-call overhead 50 times per proposal batch; here the whole loop runs in one numba call. It reproduces the
NumPy/GEOS version decision for decision (the leader refreshed at even steps only, the leader array shared by the
proposals of a path within a step, nearest object by footprint-polygon distance, first of equals); the
footprint-to-object distance is computed here instead of by GEOS, equal to it to rounding (~1e-15 m).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from navsim_io.pdm import ego, idm

_HALF_LENGTH, _HALF_WIDTH, _TO_CENTER = ego.HALF_LENGTH, ego.HALF_WIDTH, ego.REAR_AXLE_TO_CENTER
_IDLE_REAR_LENGTH = ego.LENGTH / 2.0
_COMFORT_TERM = idm._COMFORT_TERM


@njit(cache=True)
def _point_segment_distance(px, py, ax, ay, bx, by) -> float:
    """GEOS's point-to-segment distance (projection parameter, then the perpendicular via a cross product)."""
    if ax == bx and ay == by:
        return math.hypot(px - ax, py - ay)
    len2 = (bx - ax) * (bx - ax) + (by - ay) * (by - ay)
    r = ((px - ax) * (bx - ax) + (py - ay) * (by - ay)) / len2
    if r <= 0.0:
        return math.hypot(px - ax, py - ay)
    if r >= 1.0:
        return math.hypot(px - bx, py - by)
    s = ((ay - py) * (bx - ax) - (ax - px) * (by - ay)) / len2
    return abs(s) * math.sqrt(len2)


@njit(cache=True)
def _orientation(ax, ay, bx, by, cx, cy) -> int:
    value = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
    return 1 if value > 0.0 else (-1 if value < 0.0 else 0)


@njit(cache=True)
def _on_segment(ax, ay, bx, by, px, py) -> bool:
    return min(ax, bx) <= px <= max(ax, bx) and min(ay, by) <= py <= max(ay, by)


@njit(cache=True)
def _segments_touch(ax, ay, bx, by, cx, cy, dx, dy) -> bool:
    o1, o2 = _orientation(ax, ay, bx, by, cx, cy), _orientation(ax, ay, bx, by, dx, dy)
    o3, o4 = _orientation(cx, cy, dx, dy, ax, ay), _orientation(cx, cy, dx, dy, bx, by)
    if o1 != o2 and o3 != o4:
        return True
    return ((o1 == 0 and _on_segment(ax, ay, bx, by, cx, cy)) or (o2 == 0 and _on_segment(ax, ay, bx, by, dx, dy))
            or (o3 == 0 and _on_segment(cx, cy, dx, dy, ax, ay))
            or (o4 == 0 and _on_segment(cx, cy, dx, dy, bx, by)))


@njit(cache=True)
def _inside_ring(px, py, ring) -> bool:
    """Even-odd rule for a ring given without its closing vertex."""
    inside = False
    n = ring.shape[0]
    j = n - 1
    for i in range(n):
        xi, yi, xj, yj = ring[i, 0], ring[i, 1], ring[j, 0], ring[j, 1]
        if (yi > py) != (yj > py) and px < (xj - xi) * (py - yi) / (yj - yi) + xi:
            inside = not inside
        j = i
    return inside


@njit(cache=True)
def polygon_distance(a, b) -> float:
    """Distance between two simple polygons (rings without closing vertex): 0 if they touch or one holds the
    other, else the smallest vertex-to-edge distance (GEOS `distance` for polygons without holes)."""
    na, nb = a.shape[0], b.shape[0]
    for i in range(na):
        i2 = (i + 1) % na
        for j in range(nb):
            j2 = (j + 1) % nb
            if _segments_touch(a[i, 0], a[i, 1], a[i2, 0], a[i2, 1], b[j, 0], b[j, 1], b[j2, 0], b[j2, 1]):
                return 0.0
    if _inside_ring(a[0, 0], a[0, 1], b) or _inside_ring(b[0, 0], b[0, 1], a):
        return 0.0
    best = np.inf
    for i in range(na):
        for j in range(nb):
            j2 = (j + 1) % nb
            d = _point_segment_distance(a[i, 0], a[i, 1], b[j, 0], b[j, 1], b[j2, 0], b[j2, 1])
            best = min(best, d)
    for j in range(nb):
        for i in range(na):
            i2 = (i + 1) % na
            d = _point_segment_distance(b[j, 0], b[j, 1], a[i, 0], a[i, 1], a[i2, 0], a[i2, 1])
            best = min(best, d)
    return best


@njit(cache=True)
def _footprint(x, y, heading, out) -> None:
    """Ego corners FL, RL, RR, FR of a rear-axle pose (geometry.box_corners' arithmetic)."""
    c, s = math.cos(heading), math.sin(heading)
    cx, cy = x + _TO_CENTER * c, y + _TO_CENTER * s
    signs = ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0))
    for k in range(4):
        lx, ly = signs[k][0] * _HALF_LENGTH, signs[k][1] * _HALF_WIDTH
        out[k, 0] = cx + c * lx - s * ly
        out[k, 1] = cy + s * lx + c * ly


@njit(cache=True)
def _path_pose(distance, xp, fp, out) -> None:
    """(x, y, unwrapped heading) at arc length `distance` clipped to [1e-5, length] (np.interp per column)."""
    n = xp.shape[0]
    x = min(max(distance, 1e-5), xp[n - 1])
    lo, hi = 0, n
    while lo < hi:
        mid = (lo + hi) // 2
        if xp[mid] <= x:
            lo = mid + 1
        else:
            hi = mid
    j = lo - 1
    for c in range(3):
        if j < 0:
            out[c] = fp[0, c]
        elif j >= n - 1 or xp[j] == x:
            out[c] = fp[j, c]
        else:
            slope = (fp[j + 1, c] - fp[j, c]) / (xp[j + 1] - xp[j])
            value = slope * (x - xp[j]) + fp[j, c]
            if math.isnan(value):
                value = slope * (x - xp[j + 1]) + fp[j + 1, c]
                if math.isnan(value) and fp[j, c] == fp[j + 1, c]:
                    value = fp[j, c]
            out[c] = value


@njit(cache=True)
def interpolate_path_poses(distances, path_index, progress, poses, out) -> None:
    """out[i] = pose of path path_index[i] at arc length distances[i] (heading unwrapped)."""
    for i in range(distances.shape[0]):
        _path_pose(distances[i], progress[path_index[i]], poses[path_index[i]], out[i])


@njit(cache=True)
def unroll(first_step, last_step, rows, path_of, target_of, progress, velocity, states, leading,
           hit_ptr, hit_object, hit_progress, path_length, poly_xy, poly_ptr, num_tokens, is_agent, speed,
           heading, progress_table, pose_table, update_rate, dt) -> None:
    """IDM steps first_step .. last_step - 1 of the proposals `rows` (grouped by path, path order kept).

    Every `update_rate`-th step refreshes the leader of each row from its previous state: the corridor objects
    of its path in forecast map step // 2 (CSR `hit_ptr[path, map]` into hit_object / hit_progress) whose
    centroid lies ahead; the nearest by polygon distance sets (progress + distance, its speed along the ego
    heading if it is an agent, 0 if static; a red light leaves the shared speed as it was). Other steps copy.
    """
    footprint = np.empty((4, 2))
    pose = np.empty(3)
    shared = np.zeros(3)
    for t in range(first_step, last_step):
        refresh = t % update_rate == 0
        m = t // 2
        previous_path = -1
        for r in rows:
            if not refresh:
                leading[r, t, :] = leading[r, t - 1, :]
                continue
            path = path_of[r]
            if path != previous_path:
                shared[:] = 0.0  # the leader list of a path, shared by its proposals within this step
                previous_path = path
            a, b = hit_ptr[path, m], hit_ptr[path, m + 1]
            if a == b:  # nothing in the corridor: follow the path end
                leading[r, t, 0] = path_length[path]
                leading[r, t, 1] = 0.0
                leading[r, t, 2] = _IDLE_REAR_LENGTH
                continue
            current = progress[r, t - 1]
            _footprint(states[r, t - 1, 0], states[r, t - 1, 1], states[r, t - 1, 2], footprint)
            best, best_object = np.inf, -1
            for k in range(a, b):
                if hit_progress[k] > current:
                    obj = hit_object[k]
                    d = polygon_distance(footprint, poly_xy[m, poly_ptr[obj]:poly_ptr[obj + 1]])
                    if d < best:
                        best, best_object = d, obj
            if best_object >= 0:
                shared[0] = current + best
                if best_object < num_tokens:
                    if is_agent[best_object]:
                        relative = heading[best_object] - states[r, t - 1, 2]
                        relative = math.atan2(math.sin(relative), math.cos(relative))
                        shared[1] = speed[best_object] * math.cos(relative)
                    else:
                        shared[1] = 0.0
            else:
                shared[0] = path_length[path]
                shared[2] = _IDLE_REAR_LENGTH
            leading[r, t, :] = shared
        for r in rows:
            v = velocity[r, t - 1]
            s_star = (idm.MIN_GAP_TO_LEAD_AGENT + v * idm.HEADWAY_TIME
                      + v * (v - leading[r, t, 1]) / _COMFORT_TERM)
            gap = max(leading[r, t, 0] - progress[r, t - 1] - leading[r, t, 2], idm.MIN_GAP_TO_LEAD_AGENT)
            ratio = s_star / gap  # C pow for the exponent 10, as NumPy's power; x * x for the square, as NumPy's
            accel = idm.ACCEL_MAX * (1.0 - math.pow(v / target_of[r], idm.ACCELERATION_EXPONENT) - ratio * ratio)
            accel = min(max(accel, -idm.DECEL_MAX), idm.ACCEL_MAX)
            progress[r, t] = progress[r, t - 1] + dt * v
            velocity[r, t] = v + dt * accel
            _path_pose(progress[r, t], progress_table[path_of[r]], pose_table[path_of[r]], pose)
            states[r, t, 0] = pose[0]
            states[r, t, 1] = pose[1]
            states[r, t, 2] = math.atan2(math.sin(pose[2]), math.cos(pose[2]))

