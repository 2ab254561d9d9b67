"""What stands beside the roads of a town: buildings, walls and the bays where trucks park.

Placed once per town, from the town's own stream (seed, location, 11), so no log spends a draw on the layout; a
log only draws which bays hold a truck (`park_trucks`, from a stream of its own: writer.py). Everything sits behind
the sidewalks: no footprint comes within `CLEARANCE` of a roadblock, junction, crosswalk, sidewalk or car park, so
the drivable area is unchanged and nobody drives or walks into them. Buildings are rows of blocks of about a car's
size (4-7 m frontage): the camera paints box parts in order of their centre distance, which is right for parts of
that size, so a long facade is several parts rather than one. Buildings and walls are scenery, not annotated (real
NAVSIM annotates traffic participants and small static objects only); a parked truck is a static "vehicle" agent,
annotated like the parked cars.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from shapely.geometry import Polygon
from shapely.ops import unary_union
from shapely.prepared import prep

from navsim_io.geometry import absolute_to_relative_se2, box_corners
from navsim_io.synthetic import polyline as pl
from navsim_io.synthetic.scenery import BoxPart
from navsim_io.synthetic.town import LOCATIONS, SIDEWALK_GAP, SIDEWALK_WIDTH, Town
from navsim_io.synthetic.traffic import StaticObject

CLEARANCE = 0.5            # m between a footprint and any map area
BAY_SETBACK = 1.0          # m from the sidewalk's outer edge to a parked truck's side
END_MARGIN = 20.0          # m: no truck bay this close to a lane's ends (junction turns stay clear)
TRUCK_SIZE = ((7.5, 9.5), (2.4, 2.55), (3.2, 3.8))  # length, width, height ranges
TRUCK_PROB = 0.5           # share of bays holding a truck in a log
PARTS_RADIUS = 100.0       # m: roadside parts the sensors of a frame are given
# What follows a stretch of roadside, with its weight: a building (2-4 blocks), a wall, a truck bay, open ground.
KINDS = ("building", "wall", "bay", "gap")
KIND_WEIGHTS = (0.5, 0.15, 0.15, 0.2)
BUILDING_RGB = ((168, 92, 74), (190, 180, 160), (140, 140, 145), (205, 200, 190), (110, 95, 85), (150, 162, 175))
WALL_RGB = (150, 146, 138)


@dataclass
class Roadside:
    """Buildings and walls as global-frame box parts (the sensors' geometry) and the truck bays (x, y, heading)."""

    parts: list[BoxPart]
    bays: np.ndarray

    def __post_init__(self):
        self.xy = np.array([p.center[:2] for p in self.parts]).reshape(-1, 2)

    def parts_near(self, ego_pose: np.ndarray, radius: float = PARTS_RADIUS) -> list[BoxPart]:
        """The parts within `radius` of the ego, in its frame (what camera and LiDAR add to a frame's parts)."""
        near = np.nonzero(np.sum((self.xy - ego_pose[:2]) ** 2, axis=1) < radius * radius)[0]
        if len(near) == 0:
            return []
        local = absolute_to_relative_se2(ego_pose, np.array([[*self.parts[i].center[:2], self.parts[i].yaw]
                                                             for i in near]))
        return [BoxPart(np.array([x, y, self.parts[i].center[2]]), self.parts[i].size, float(yaw),
                        self.parts[i].rgb, self.parts[i].category) for i, (x, y, yaw) in zip(near, local)]

    def park_trucks(self, rng: np.random.Generator, token) -> list[StaticObject]:
        """The log's parked trucks: each bay holds one with probability TRUCK_PROB."""
        trucks = []
        for k, (x, y, heading) in enumerate(self.bays):
            if rng.random() < TRUCK_PROB:
                ln, wd, ht = (float(rng.uniform(lo, hi)) for lo, hi in TRUCK_SIZE)
                trucks.append(StaticObject(token("truck", k), "vehicle", np.array([x, y, heading]), ln, wd, ht))
        return trucks


class _Lot:
    """Where footprints may go: off every map area, inside the town's bounds, clear of what is already placed."""

    def __init__(self, town: Town):
        areas = [g.polygon for g in town.groups.values()] + [*town.intersections.values(),
                                                              *town.crosswalks.values(), *town.walkways.values(),
                                                              *town.carparks.values()]
        self.forbidden = prep(unary_union(areas).buffer(CLEARANCE))
        x0, y0, x1, y1 = town.bounds
        self.inside = prep(Polygon([(x0, y0), (x1, y0), (x1, y1), (x0, y1)]))
        self.placed: list[tuple[np.ndarray, float, Polygon]] = []

    def take(self, poly: Polygon) -> bool:
        """Reserve `poly` if it is free (touching an earlier footprint is allowed, overlapping is not)."""
        centre = np.array(poly.centroid.coords[0])
        reach = float(np.sqrt(poly.area)) * 1.5
        core = poly.buffer(-0.02)
        if self.forbidden.intersects(poly) or not self.inside.contains(poly) or any(
                np.hypot(*(c - centre)) < reach + r and core.intersects(p) for c, r, p in self.placed):
            return False
        self.placed.append((centre, reach, poly))
        return True

    def place(self, lane, s_mid: float, lateral: float, length: float, width: float) -> tuple | None:
        """(x, y, heading) of a footprint centred `lateral` m right of `lane`'s centre at arc length `s_mid`,
        aligned with the lane, if it is free (then reserved); None otherwise."""
        x, y, h = pl.pose_at(lane.centerline, lane.s, np.array([s_mid]))[0]
        x, y = x + np.sin(h) * lateral, y - np.cos(h) * lateral
        return (float(x), float(y), float(h)) if self.take(Polygon(box_corners(x, y, h, length, width))) else None


def build_roadside(town: Town, seed: int) -> Roadside:
    """Walk the right-hand side of every roadblock (so both sides of each road) and fill it with buildings, walls,
    truck bays and open ground, keeping what fits the lot."""
    rng = np.random.default_rng([seed, LOCATIONS.index(town.location), 11])
    lot = _Lot(town)
    parts: list[BoxPart] = []
    bays: list[tuple[float, float, float]] = []
    kerb_to_lot = SIDEWALK_GAP + SIDEWALK_WIDTH  # from the outer lane edge to the sidewalk's outer edge
    for gid in sorted(town.groups):
        group = town.groups[gid]
        if group.is_connector:
            continue
        lane = town.lanes[group.lanes[-1]]  # rightmost lane
        s = float(rng.uniform(2.0, 8.0))
        while s < lane.length - 2.0:
            kind = KINDS[int(rng.choice(len(KINDS), p=KIND_WEIGHTS))]
            edge = lane.width / 2 + kerb_to_lot
            if kind == "building":
                depth, height = float(rng.uniform(6.0, 10.0)), float(rng.uniform(5.0, 16.0))
                setback, rgb = float(rng.uniform(1.0, 4.0)), BUILDING_RGB[int(rng.integers(len(BUILDING_RGB)))]
                for _ in range(int(rng.integers(2, 5))):
                    front, ht = float(rng.uniform(4.0, 7.0)), height * float(rng.uniform(0.85, 1.15))
                    pose = lot.place(lane, s + front / 2, edge + setback + depth / 2, front, depth)
                    if pose is not None:
                        parts.append(BoxPart(np.array([pose[0], pose[1], ht / 2]), np.array([front, depth, ht]),
                                             pose[2], rgb, "building"))
                    s += front
            elif kind == "wall":
                height, setback = float(rng.uniform(1.8, 2.6)), float(rng.uniform(0.4, 1.0))
                for _ in range(int(rng.integers(2, 5))):
                    pose = lot.place(lane, s + 2.5, edge + setback + 0.15, 5.0, 0.3)
                    if pose is not None:
                        parts.append(BoxPart(np.array([pose[0], pose[1], height / 2]),
                                             np.array([5.0, 0.3, height]), pose[2], WALL_RGB, "wall"))
                    s += 5.0
            elif kind == "bay" and END_MARGIN <= s <= lane.length - END_MARGIN - 11.0:
                pose = lot.place(lane, s + 5.5, edge + BAY_SETBACK + 1.4, 11.0, 2.8)
                if pose is not None:
                    bays.append(pose)
                s += 11.0
            s += float(rng.uniform(3.0, 12.0) if kind in ("gap", "bay") else rng.uniform(0.5, 3.0))
    return Roadside(parts, np.array(bays).reshape(-1, 3))
