"""PDMWorld: everything the PDM scorer needs about one scene, independent of the proposals being scored.

It is the content of one metric-cache entry (NAVSIM's `MetricCache`), kept as plain numpy arrays plus shapely
polygons, all in the GLOBAL map frame. Builders (the metric cache from real/synthetic scenes, the scenario JSON
loader) fill it; `navsim_io.pdm.scorer.score_proposals` consumes it. GT agents are stored at their 2 Hz sightings
(nominal times 0, 0.5, ... s); the 10 Hz occupancy of each metric version (5 s horizon in v1.1, 4 s in v2) is
derived from them by `navsim_io.pdm.observation`, because the two versions' interpolations differ (an object seen
at 4.0 s and 4.5 s spans 0.5 s in v1.1 but is a single sighting, present at every step, in v2).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely

# Object categories of the scenario format / OpenScene annotations. The first three (plus "ego") are nuPlan
# AGENT_TYPES: they carry a velocity and an at-fault collision with them scores 0 instead of 0.5.
AGENT_TYPES = ("vehicle", "pedestrian", "bicycle", "ego")
STATIC_TYPES = ("traffic_cone", "barrier", "czone_sign", "generic_object")
OBJECT_TYPES = AGENT_TYPES + STATIC_TYPES

# Map layers a PDMWorld polygon can belong to (NAVSIM's PDMDrivableMap keeps exactly these).
DRIVABLE_LAYERS = ("roadblock", "intersection", "carpark_area")
LANE_LAYERS = ("lane", "lane_connector")
MAP_LAYERS = DRIVABLE_LAYERS + LANE_LAYERS

# Index of the 11-entry state vector (NAVSIM's StateIndex).
STATE_X, STATE_Y, STATE_HEADING = 0, 1, 2
STATE_VX, STATE_VY, STATE_AX, STATE_AY = 3, 4, 5, 6
STATE_STEERING, STATE_STEERING_RATE, STATE_YAW_RATE, STATE_YAW_ACC = 7, 8, 9, 10
STATE_SIZE = 11


@dataclass
class AgentTracks:
    """Ground-truth boxes at the 2 Hz sightings t = 0, 0.5, ... s (frames current .. current + 10).

    `boxes[k, n]` = (x, y, heading, length, width, height) of the box CENTRE in the global frame at sighting k,
    `velocities[k, n]` = global (vx, vy) (zero for static types), `present[k, n]` whether track n is annotated in
    frame k. Frames are at the NOMINAL times `0.5 * k`, as NAVSIM's metric cache does (real timestamps unused).
    """

    tokens: list[str]
    types: list[str]
    boxes: np.ndarray  # (K, N, 6) float64
    velocities: np.ndarray  # (K, N, 2) float64
    present: np.ndarray  # (K, N) bool

    @property
    def num_frames(self) -> int:
        return int(self.present.shape[0])

    @property
    def num_tracks(self) -> int:
        return len(self.tokens)

    @staticmethod
    def empty(num_frames: int = 11) -> "AgentTracks":
        return AgentTracks([], [], np.zeros((num_frames, 0, 6)), np.zeros((num_frames, 0, 2)),
                           np.zeros((num_frames, 0), dtype=bool))


@dataclass
class MapPolygon:
    """One polygon of NAVSIM's drivable-area map: `layer` is one of MAP_LAYERS, `id` the map object id."""

    id: str
    layer: str
    polygon: shapely.Polygon


@dataclass
class PDMWorld:
    """One scene's scoring input (global frame; see the module docstring).

    ego_state: (11,) StateIndex vector at t = 0: rear-axle x, y, heading; rear-axle velocity and acceleration in
        the BODY frame; steering, steering rate, yaw rate, yaw acceleration (0 in NAVSIM).
    agents: GT boxes at 2 Hz (`AgentTracks`), at least the frames that the v1.1 horizon (5 s) needs when present.
    map_polygons: roadblock / intersection / carpark_area polygons (the drivable area) and lane / lane_connector
        polygons (multiple-lanes, driving-direction and red-light checks), those within NAVSIM's 200 m square.
    centerline: (M, 3) x, y, heading: PDM-Closed's route centerline; progress and lane keeping are measured on it.
    route_lane_ids: ids of the on-route lanes and lane connectors (driving-direction compliance).
    speed_limit_mps: the starting lane's speed limit (None -> PDM-Closed uses 15 m/s).
    red_light_ids: per 2 Hz frame (t = 0, 0.5, ...), the ids of RED on-route lane connectors. Scoring (v2) takes
        each polygon from `map_polygons`; PDM-Closed uses frame 0 for its whole horizon. A builder from real data
        lists only connectors of the scene's (uncorrected) route, as NAVSIM's cache does.
    reference_poses / reference_times_s: PDM-Closed's trajectory in the global frame (rear axle) at relative
        times starting with 0 (51 poses at 0.1 s in NAVSIM's cache). None -> scoring runs PDM-Closed itself.
    human_poses / human_interval_s: the logged ego future, EGO-LOCAL (like a proposal), for the v2 human filter;
        None marks a SYNTHETIC scene (filter off).
    history_times_s / history_states: logged ego states before t = 0 (e.g. t = -1.5, -1.0, -0.5) as (H,) and
        (H, 11) StateIndex vectors (global pose, body-frame velocity/acceleration) for v2 history comfort; the
        current state is appended by the scorer.
    """

    token: str
    ego_state: np.ndarray
    timestamp_us: int
    agents: AgentTracks
    map_polygons: list[MapPolygon]
    centerline: np.ndarray
    route_lane_ids: list[str]
    speed_limit_mps: float | None = None
    red_light_ids: list[list[str]] = field(default_factory=list)
    reference_poses: np.ndarray | None = None
    reference_times_s: np.ndarray | None = None
    human_poses: np.ndarray | None = None
    human_interval_s: float = 0.5
    history_times_s: np.ndarray | None = None
    history_states: np.ndarray | None = None
    # Derived data (shapely trees, 10 Hz observations) cached per world by the scorer; never serialised.
    cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.ego_state = np.asarray(self.ego_state, dtype=np.float64)
        if self.ego_state.shape != (STATE_SIZE,):
            raise ValueError(f"token {self.token}: field ego_state must have shape (11,), got {self.ego_state.shape}")
        self.centerline = np.asarray(self.centerline, dtype=np.float64)
        if self.centerline.ndim != 2 or self.centerline.shape[1] != 3 or len(self.centerline) < 2:
            raise ValueError(f"token {self.token}: field centerline must have shape (M>=2, 3), "
                             f"got {self.centerline.shape}")
        for poly in self.map_polygons:
            if poly.layer not in MAP_LAYERS:
                raise ValueError(f"token {self.token}: map polygon {poly.id!r} has unknown layer {poly.layer!r}")
        for t in self.agents.types:
            if t not in OBJECT_TYPES:
                raise ValueError(f"token {self.token}: agent type {t!r} is not one of {OBJECT_TYPES}")
        if (self.reference_poses is None) != (self.reference_times_s is None):
            raise ValueError(f"token {self.token}: reference_poses and reference_times_s go together")

    @property
    def is_original(self) -> bool:
        """NAVSIM's scene type: ORIGINAL scenes carry a human trajectory and get the v2 human filter."""
        return self.human_poses is not None
