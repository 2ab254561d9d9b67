"""Benchmark the maps package: write/open a grid town and time MapAPI queries (median latencies).

    python tools/bench_maps.py                 # 7x7 grid of 4-way intersections: 336 lanes, 568 connectors
    python tools/bench_maps.py grid=10 queries=2000

The town is built with `navsim_io.maps.writer` (so it passes every writer rule): a grid of intersections
`spacing` metres apart joined by two-lane one-way roads in both directions; at every intersection each incoming
lane continues straight, the left lane also turns left, the right lane also turns right. Queries are made at
random points of the town (seeded), after one warm-up pass that builds the STRtrees and object caches.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import LineString, box

from demo_cli import run_command
from navsim_io.config import parse_tool_args
from navsim_io.maps import SemanticMapLayer, get_map_api
from navsim_io.maps.writer import write_maps_root

DEFAULTS = {"grid": 7, "spacing": 120.0, "queries": 1000, "seed": 0, "out": None}
LANE_WIDTH, HALF_SQUARE = 4.0, 12.0
L = SemanticMapLayer
# Unit direction of travel for each road direction, and the left normal.
DIRECTIONS = {"E": (1, 0), "W": (-1, 0), "N": (0, 1), "S": (0, -1)}


def _curve(p0, p1, p2, n: int = 9) -> LineString:
    t = np.linspace(0, 1, n)[:, None]
    p0, p1, p2 = map(np.asarray, (p0, p1, p2))
    return LineString((1 - t) ** 2 * p0 + 2 * (1 - t) * t * p1 + t**2 * p2)


class _Town:
    """Collects writer records; fids are handed out here so that references are known when records are made."""

    def __init__(self):
        self.layers: dict[str, list[dict]] = {}
        self._next = 1

    def add(self, layer: str, **record) -> int:
        record.setdefault("fid", self._next)
        self._next = max(self._next, record["fid"]) + 1
        self.layers.setdefault(layer, []).append(record)
        return record["fid"]

    def lane_like(self, layer: str, line: LineString, **columns) -> int:
        """A lane or connector with its boundaries, baseline path and (for connectors) polygon."""
        left = self.add("boundaries", geometry=line.offset_curve(LANE_WIDTH / 2))
        right = self.add("boundaries", geometry=line.offset_curve(-LANE_WIDTH / 2))
        polygon = line.buffer(LANE_WIDTH / 2, cap_style="flat")
        if layer == "lanes_polygons":
            fid = self.add(layer, geometry=polygon, left_boundary_fid=left, right_boundary_fid=right, **columns)
            self.add("baseline_paths", lane_fid=fid, geometry=line)
        else:
            fid = self.add(layer, **columns)
            self.add("gen_lane_connectors_scaled_width_polygons", lane_connector_fid=fid, left_boundary_fid=left,
                     right_boundary_fid=right, geometry=polygon)
            self.add("baseline_paths", lane_connector_fid=fid, geometry=line)
        return fid


def build_grid_town(grid: int, spacing: float) -> dict[str, list[dict]]:
    town = _Town()
    centers = {(i, j): np.array([i * spacing, j * spacing]) for i in range(grid) for j in range(grid)}
    intersections = {key: town.add("intersections", geometry=box(*(c - HALF_SQUARE), *(c + HALF_SQUARE)))
                     for key, c in centers.items()}
    # road (from intersection, direction) -> (lane group fid, [lane fids left..right], [lane lines])
    roads = {}
    for (i, j), center in centers.items():
        for name, (dx, dy) in DIRECTIONS.items():
            if (i + dx, j + dy) not in centers:
                continue
            forward, left = np.array([dx, dy], float), np.array([-dy, dx], float)
            start, end = center + forward * HALF_SQUARE, center + forward * (spacing - HALF_SQUARE)
            lines = [LineString([start - left * offset, end - left * offset]) for offset in (2.0, 6.0)]
            group = town.add("lane_groups_polygons", geometry=shapely.union_all(
                [line.buffer(LANE_WIDTH / 2, cap_style="flat") for line in lines]).envelope)
            lanes = [town.lane_like("lanes_polygons", line, lane_group_fid=group, lane_index=index,
                                    speed_limit_mps=13.41) for index, line in enumerate(lines)]
            town.add("walkways", geometry=LineString([start + left * 1, end + left * 1]).buffer(1.0, cap_style="flat"))
            roads[((i, j), name)] = (group, lanes, lines)
    turns = {"E": ("N", "S"), "W": ("S", "N"), "N": ("W", "E"), "S": ("E", "W")}  # (left, right) exits
    for (key, name), (group, lanes, lines) in roads.items():
        dx, dy = DIRECTIONS[name]
        node = (key[0] + dx, key[1] + dy)  # the intersection this road runs into
        exits = [(name, (0, 1), (0, 1)), (turns[name][0], (0,), (0,)), (turns[name][1], (1,), (1,))]
        for exit_name, from_lanes, to_lanes in exits:
            if (node, exit_name) not in roads:
                continue
            to_group, to_lane_fids, to_lines = roads[(node, exit_name)]
            members = []
            for a, b in zip(from_lanes, to_lanes):
                p0, p2 = np.asarray(lines[a].coords[-1]), np.asarray(to_lines[b].coords[0])
                corner = p0 + np.array([dx, dy]) * abs(np.dot(p2 - p0, [dx, dy]))
                line = LineString([p0, p2]) if exit_name == name else _curve(p0, corner, p2)
                members.append((line, lanes[a], to_lane_fids[b]))
            square = box(*(centers[node] - HALF_SQUARE), *(centers[node] + HALF_SQUARE))
            area = shapely.union_all([m[0].buffer(LANE_WIDTH / 2) for m in members]).convex_hull.intersection(square)
            connector_group = town.add("lane_group_connectors", geometry=area, from_lane_group_fid=group,
                                       to_lane_group_fid=to_group, intersection_fid=intersections[node])
            for line, exit_lane, entry_lane in members:
                town.lane_like("lane_connectors", line, exit_lane_fid=exit_lane, entry_lane_fid=entry_lane,
                               lane_group_connector_fid=connector_group, speed_limit_mps=8.0)
    return town.layers


def _median_us(function, points) -> float:
    times = []
    for point in points:
        start = time.perf_counter()
        function(point)
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e6


def run(options: dict, root: Path) -> dict:
    start = time.perf_counter()
    layers = build_grid_town(options["grid"], options["spacing"])
    built = time.perf_counter() - start
    start = time.perf_counter()
    write_maps_root(root, {"us-nv-las-vegas-strip": layers})
    written = time.perf_counter() - start
    start = time.perf_counter()
    api = get_map_api(root, "us-nv-las-vegas-strip")
    extent = (options["grid"] - 1) * options["spacing"]
    points = np.random.default_rng(options["seed"]).uniform(0, extent, size=(options["queries"], 2))
    bev = [L.LANE, L.LANE_CONNECTOR, L.INTERSECTION, L.WALKWAYS]
    api.get_proximal_map_objects(points[0], 32.0, bev + [L.ROADBLOCK, L.ROADBLOCK_CONNECTOR, L.CARPARK_AREA])
    first_query = time.perf_counter() - start
    for point in points:  # warm-up: object caches, lazily read relation columns
        api.get_drivable_area_map(point, 100.0)
        api.get_proximal_map_objects(point, 32.0, bev)
    counts = [sum(map(len, api.get_proximal_map_objects(p, 32.0, bev).values())) for p in points[:100]]
    return {
        "lanes": len(layers["lanes_polygons"]), "lane_connectors": len(layers["lane_connectors"]),
        "build_s": built, "write_s": written, "open_and_first_query_s": first_query,
        "objects_per_bev_query": statistics.mean(counts),
        "proximal_bev_r32_us": _median_us(lambda p: api.get_proximal_map_objects(p, 32.0, bev), points),
        "proximal_roadblocks_r1_us": _median_us(
            lambda p: api.get_proximal_map_objects(p, 1.0, [L.ROADBLOCK, L.ROADBLOCK_CONNECTOR]), points),
        "drivable_area_map_r100_us": _median_us(lambda p: api.get_drivable_area_map(p, 100.0), points),
        "is_in_layer_lane_us": _median_us(lambda p: api.is_in_layer(p, L.LANE), points),
    }


def main(argv=None) -> int:
    return run_command(lambda: print_results(argv), on_interrupt="rerun the same command")


def print_results(argv) -> int:
    options = parse_tool_args(argv, DEFAULTS, __doc__)
    if options["out"]:
        results = run(options, Path(options["out"]))
    else:
        with tempfile.TemporaryDirectory() as folder:
            results = run(options, Path(folder))
    for key, value in results.items():
        print(f"{key:>28}: {value:.3f}" if isinstance(value, float) else f"{key:>28}: {value}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
