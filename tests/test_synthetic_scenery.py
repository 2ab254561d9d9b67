"""Camera looks and roadside occluders of the synthetic world: byte-identical for 1 and 2 workers, parked trucks and
buildings where camera and LiDAR say they are, looks that change the image by the hand-computed amounts, the
occluded-lead rule on hand-built boxes, and a default-preset log byte-identical to the one generated before
looks and occluders existed."""

from __future__ import annotations

import hashlib
import json
from dataclasses import replace

import cv2
import numpy as np
import pytest
from shapely.geometry import Polygon
from shapely.ops import unary_union

from navsim_io.logs import read_log
from navsim_io.sensors import project_points, read_jpeg, read_pcd
from navsim_io.synthetic import generate_dataset, get_preset, presets
from navsim_io.synthetic.camera import CameraRenderer, camera_rig
from navsim_io.synthetic.ground import GRASS, GroundRaster
from navsim_io.synthetic.lidar import LIDAR_ORIGIN, LidarScanner, LidarSpec, ray_box_distance
from navsim_io.synthetic.looks import DAY, EXPOSURE_EV, LOOK_WEIGHTS, LOOKS, draw_look
from navsim_io.synthetic.occlusion import lead_hidden
from navsim_io.synthetic.roadside import TRUCK_SIZE, build_roadside
from navsim_io.synthetic.scenery import BoxPart, agent_parts, frame_parts
from navsim_io.synthetic.simulation import DT, STEPS_PER_FRAME, WARMUP_S, simulate_log
from navsim_io.synthetic.stats import dataset_statistics
from navsim_io.synthetic.town import build_town
from navsim_io.synthetic.writer import ROLES, _World, generate_log, log_jobs, token16
from test_synthetic import _tree_hashes

SEED = 2
SMALL = get_preset("tiny", train_logs=1, val_logs=0, test_logs=1, frames_per_log=14)
TRAIN_LOG = "synthetic-2_trainval_0000_las"  # has parked trucks beside its road (seed 2)
LOOK = {look.name: look for look in LOOKS}


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    root = tmp_path_factory.mktemp("scenery")
    meta = generate_dataset(root, SMALL, seed=SEED, workers=1, progress=False)
    return root, meta


def test_every_preset_turns_looks_and_occluders_on_and_the_dataclass_leaves_them_off():
    assert presets.SceneryConfig() == presets.SceneryConfig(looks=False, occluders=False)
    for name in ("tiny", "default", "large"):
        assert presets.PRESETS[name].scenery == presets.SceneryConfig(looks=True, occluders=True)


def test_looks_and_occluders_are_byte_identical_for_one_and_two_workers(small, tmp_path):
    root, meta = small
    generate_dataset(tmp_path, SMALL, seed=SEED, workers=2, progress=False)
    a, b = _tree_hashes(root), _tree_hashes(tmp_path)
    assert a.keys() == b.keys() and [k for k in a if a[k] != b[k]] == []
    # what the check covered: a drawn look with its own exposure per log, shares in the statistics
    assert {name: v["name"] for name, v in meta["looks"].items()} == {TRAIN_LOG: "fog",
                                                                      "synthetic-2_test_0000_las": "day"}
    assert all(v["exposure"] != 1.0 for v in meta["looks"].values())
    assert meta["statistics"]["navtrain"]["look"] == {"fog": 1.0}
    assert "occluded_lead" in meta["statistics"]["navtrain"]["share"]


def _ego_pose(frame: dict) -> np.ndarray:
    m = np.asarray(frame["ego2global"])
    return np.array([m[0, 3], m[1, 3], np.arctan2(m[1, 0], m[0, 0])])


def _global_xy(ego_pose: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Global x, y of an ego-frame box centre."""
    c, s = np.cos(ego_pose[2]), np.sin(ego_pose[2])
    return ego_pose[:2] + np.array([c * box[0] - s * box[1], s * box[0] + c * box[1]])


def _first_hit(origin: np.ndarray, target: np.ndarray, solids: list[BoxPart]) -> int:
    """Index of the first solid on the straight line from `origin` to `target` (ego frame)."""
    ray = (target - origin) / np.linalg.norm(target - origin)
    return int(ray_box_distance(origin, ray[None], solids)[1][0])


FRONTMOST_MARGIN = 2  # px: pixels this close to the object's outline are left out (anti-aliasing, JPEG blocks)


def _frontmost(full: np.ndarray, without: np.ndarray, alone: np.ndarray, ground: np.ndarray) -> np.ndarray:
    """Pixels where the object is what the camera shows: the full render has the object's own colour there (as
    rendered alone) and differs from the render without it and from the bare ground, FRONTMOST_MARGIN px inside.

    Unlike a patch around the object's projected centre, these pixels leave out the outlines of whatever stands in
    front of it (a ray to the centre can pass just by a car's cabin whose edge the patch's pixels show)."""
    def differs(a, b, by):
        return np.abs(a.astype(int) - b).max(axis=-1) > by
    mask = ~differs(full, alone, 2) & differs(full, without, 40) & differs(full, ground, 40)
    k = 2 * FRONTMOST_MARGIN + 1
    return cv2.erode(mask.astype(np.uint8), np.ones((k, k), np.uint8), borderValue=0).astype(bool)


def test_parked_trucks_and_buildings_are_where_camera_and_lidar_see_them(small):
    """Every truck and building part within 35 m that a front camera shows: the JPEG on the pixels where it is
    frontmost (re-rendered as the writer renders the frame, with and without it) has the full render's colour,
    away from the render without it and from the bare ground; LiDAR points fall inside it where a ray from the
    LiDAR to its centre is clear."""
    root, _ = small
    town, _, renderers, _, roadside = _World.get("us-nv-las-vegas-strip", SEED, SMALL)
    look = draw_look(np.random.default_rng([SEED, ROLES["train"][2], 0]))  # the log's look (sensor stream)
    frames = read_log(root / "navsim_logs" / "trainval" / f"{TRAIN_LOG}.pkl")
    truck_tracks = {token16(SEED, TRAIN_LOG, "truck", k): k for k in range(len(roadside.bays))}
    seen = {"truck": 0, "building": 0}
    lidar_seen = {"truck": 0, "building": 0}
    for i, frame in enumerate(frames):
        pose, anns = _ego_pose(frame), frame["anns"]
        t = WARMUP_S + i * STEPS_PER_FRAME * DT  # the keyframe's time: the signal heads' colours
        boxes, names, tracks = anns["gt_boxes"], anns["gt_names"], anns["track_tokens"]
        scenery = roadside.parts_near(pose)
        solids = frame_parts(boxes, names, tracks, town, t, pose, detailed=False) + scenery
        # the writer's camera parts (frame_parts(...) + scenery), and the same without each object
        drawn = frame_parts(boxes, names, tracks, town, t, pose) + scenery
        objects = []
        for j, track in enumerate(tracks):
            if track in truck_tracks:
                rest = [k for k in range(len(tracks)) if k != j]
                without = frame_parts(boxes[rest], [names[k] for k in rest], [tracks[k] for k in rest], town, t,
                                      pose) + scenery
                objects.append((j, agent_parts(boxes[j], "vehicle", track), without, "truck"))
        first_scenery = len(solids) - len(scenery)
        objects += [(first_scenery + k, [p], drawn[:len(drawn) - len(scenery)] + scenery[:k] + scenery[k + 1:],
                     "building") for k, p in enumerate(scenery) if p.category == "building"]
        cloud = read_pcd(root / "sensor_blobs" / "trainval" / TRAIN_LOG / "MergedPointCloud" /
                         f"{frame['token']}.pcd")
        renders = {}
        for index, obj_parts, without_parts, kind in objects:
            solid = solids[index]
            if kind == "truck":
                k = truck_tracks[tracks[index]]
                assert names[index] == "vehicle" and np.allclose(anns["gt_velocity_3d"][index], 0.0)
                assert all(lo <= v <= hi for v, (lo, hi) in zip(boxes[index][3:6], TRUCK_SIZE))
                assert np.hypot(*(roadside.bays[k][:2] - _global_xy(pose, boxes[index]))) < 1e-6
            if np.hypot(*solid.center[:2]) > 35.0:
                continue
            for channel in ("CAM_L0", "CAM_F0", "CAM_R0"):
                renderer = renderers[channel]
                if channel not in renders:
                    renders[channel] = (renderer.render(pose, [], look), renderer.render(pose, drawn, look),
                                        read_jpeg(root / "sensor_blobs" / "trainval" / TRAIN_LOG / channel /
                                                  f"{frame['token']}.jpg").astype(int))
                ground, full, jpeg = renders[channel]
                alone = renderer.render(pose, obj_parts, look)
                if not np.any(alone != ground):
                    continue  # not in this camera's view
                without = renderer.render(pose, without_parts, look)
                mask = _frontmost(full, without, alone, ground)
                if mask.sum() < 9:
                    continue
                got = jpeg[mask]
                assert np.abs(got - full[mask]).mean(axis=0).max() < 12.0, (kind, channel, i)
                assert np.abs(got - without[mask]).mean(axis=0).max() > 25.0, (kind, channel, i)
                assert np.abs(got - ground[mask]).mean(axis=0).max() > 25.0, (kind, channel, i)
                seen[kind] += 1
            if solids[_first_hit(LIDAR_ORIGIN, solid.center, solids)] is solid:
                local = cloud[:3] - solid.center[:, None]
                c, s = np.cos(solid.yaw), np.sin(solid.yaw)
                along, across = c * local[0] + s * local[1], -s * local[0] + c * local[1]
                inside = (np.abs(along) < solid.size[0] / 2 + 0.1) & (np.abs(across) < solid.size[1] / 2 + 0.1) & \
                    (np.abs(local[2]) < solid.size[2] / 2 + 0.1)
                assert inside.sum() >= 3, kind
                lidar_seen[kind] += 1
    assert seen["truck"] >= 2 and seen["building"] >= 10, seen
    assert lidar_seen["truck"] >= 2 and lidar_seen["building"] >= 10, lidar_seen


def test_parked_trucks_leave_the_traffic_as_it_was():
    """Trucks come from their own stream and stand off the road: the ego and every other agent move exactly as
    without them (so turning occluders on changes the logs only by the trucks' boxes)."""
    town, _, _, _, roadside = _World.get("us-nv-las-vegas-strip", SEED, SMALL)
    trucks = tuple(roadside.park_trucks(np.random.default_rng(1), lambda kind, i: f"{kind}{i}"))
    assert trucks and all(t.category == "vehicle" and t.length > 7.0 for t in trucks)
    plain, parked = (simulate_log(town, np.random.default_rng([SEED, 0, 0]), 14, lambda kind, i: f"{kind}{i}",
                                  SMALL.traffic, extra) for extra in ((), trucks))
    for a, b in zip(plain.frames, parked.frames):
        assert np.array_equal(a.ego_pose, b.ego_pose)
        assert [r["track"] for r in b.agents if not r["track"].startswith("truck")] == [r["track"] for r in a.agents]
        assert all(np.array_equal(x["pose"], y["pose"]) for x, y in zip(a.agents, b.agents))


def test_roadside_stays_off_every_map_area():
    town = build_town("us-ma-boston", SEED)
    roadside = build_roadside(town, SEED)
    areas = unary_union([g.polygon for g in town.groups.values()] + [*town.walkways.values(),
                                                                     *town.intersections.values(),
                                                                     *town.crosswalks.values(),
                                                                     *town.carparks.values()])
    footprints = roadside.parts
    assert {p.category for p in footprints} == {"building", "wall"} and len(roadside.bays) > 0
    for p in footprints:
        c, s = np.cos(p.yaw), np.sin(p.yaw)
        hl, hw = p.size[0] / 2, p.size[1] / 2
        poly = Polygon([(p.center[0] + c * dx - s * dy, p.center[1] + s * dx + c * dy)
                        for dx, dy in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))])
        assert poly.distance(areas) >= 0.49
    assert build_roadside(town, SEED).bays.tolist() == roadside.bays.tolist()  # a function of (town, seed)


def test_lidar_ray_towards_a_building_hits_it_at_the_hand_computed_range():
    building = BoxPart(np.array([20.0, 6.0, 5.0]), np.array([6.0, 8.0, 10.0]), 0.0, (150, 150, 150), "building")
    spec = LidarSpec(rings=3, azimuth_steps=360, min_elevation_deg=-10.0, max_elevation_deg=10.0, range_noise=0.0,
                     dropout=0.0)
    ground = GroundRaster(np.full((10, 10), GRASS, dtype=np.uint8), -1000.0, -1000.0, 1.0)
    points = LidarScanner(spec, ground).scan(np.zeros(3), [building], np.random.default_rng(0))
    # the horizontal beam at azimuth atan2(6, 18.5) from the LiDAR (x 1.5, z 1.9) meets the near face x = 17
    azimuth = np.degrees(np.arctan2(points[1] - LIDAR_ORIGIN[1], points[0] - LIDAR_ORIGIN[0]))
    beam = points[:, (points[4] == 1) & (np.abs(azimuth - 18.0) < 0.01)]
    assert beam.shape[1] == 1
    assert beam[0, 0] == pytest.approx(17.0) and beam[1, 0] == pytest.approx(15.5 * np.tan(np.radians(18.0)))
    assert np.hypot(beam[0, 0] - 1.5, beam[1, 0]) == pytest.approx(15.5 / np.cos(np.radians(18.0)))
    assert 0.85 * 40.0 <= beam[3, 0] <= 1.15 * 40.0  # building intensity, +-15 % per point


# ------------------------------------------------------------------------------------------------------------ looks

def _render(look, parts, channel="CAM_F0"):
    calib, hw = camera_rig((144, 256), (36, 64))[channel]
    ground = GroundRaster(np.full((10, 10), GRASS, dtype=np.uint8), -1000.0, -1000.0, 1.0)
    return CameraRenderer(calib, hw, ground).render(np.zeros(3), parts, look), calib, hw


def _pixel(image, calib, hw, point):
    uv, valid = project_points(np.asarray(point, dtype=float)[None], calib, hw)
    assert valid[0]
    u, v = np.round(uv[0]).astype(int)
    return image[v, u].astype(float)


def _panel(x: float, y: float, rgb) -> BoxPart:
    """A 2 m cube-ish panel facing the camera, its centre at the camera's height (only its -x face is seen)."""
    return BoxPart(np.array([x, y, 1.52]), np.array([0.5, 2.0, 2.0]), 0.0, rgb, "building")


def test_fog_lowers_the_contrast_of_far_pixels_by_the_hand_computed_factor():
    fog = replace(LOOK["fog"], exposure=1.0)
    near, far = 10.0, 60.0
    # white and black panels side by side, the near pair wide apart so that the far pair shows between them
    parts = [_panel(near, 3.0, (250, 250, 250)), _panel(near, -3.0, (10, 10, 10)),
             _panel(far, 2.0, (250, 250, 250)), _panel(far, -2.0, (10, 10, 10))]
    image, calib, hw = _render(fog, parts)
    origin = calib.sensor2lidar_translation
    contrast = {}
    for x, y in ((near, 3.0), (far, 2.0)):
        white = _pixel(image, calib, hw, (x - 0.25, y, 1.52))
        black = _pixel(image, calib, hw, (x - 0.25, -y, 1.52))
        contrast[x] = float(np.mean(white - black))
        d = np.linalg.norm(np.array([x, y, 1.52]) - origin)  # haze uses the part centre's distance
        keep = np.exp(-d / fog.haze_distance)
        # the seen face (normal -x) gets no sun: shade = ambient; colour = shade x rgb x keep + haze x (1 - keep)
        assert white - black == pytest.approx(np.full(3, 240 * fog.ambient * keep), abs=1.5)
        assert white == pytest.approx(250 * fog.ambient * keep + np.array(fog.haze_rgb) * (1 - keep), abs=1.0)
    assert contrast[far] < 0.35 * contrast[near]  # exp(-(58.4 - 8.8) / 40) = 0.29


def test_dusk_shifts_the_colour_warm_and_exposure_scales_brightness():
    grey = [_panel(8.0, 0.0, (128, 128, 128))]
    dusk = replace(LOOK["dusk"], exposure=1.0)
    day, calib, hw = _render(DAY, grey)
    warm, _, _ = _render(dusk, grey)
    point = (7.75, 0.0, 1.52)
    d = np.linalg.norm(np.array([8.0, 0.0, 1.52]) - calib.sensor2lidar_translation)
    keep = np.exp(-d / dusk.haze_distance)
    expected = (128 * dusk.ambient * keep + np.array(dusk.haze_rgb) * (1 - keep)) * np.array(dusk.tint)
    assert _pixel(warm, calib, hw, point) == pytest.approx(np.round(expected), abs=1.0)
    day_mean, warm_mean = day.reshape(-1, 3).mean(axis=0), warm.reshape(-1, 3).mean(axis=0)
    assert warm_mean[0] / warm_mean[2] > 1.3 * day_mean[0] / day_mean[2]  # red over blue, the whole image
    # exposure: every pixel times the factor (rounded, clipped at 255)
    darker, _, _ = _render(replace(DAY, exposure=0.5), grey)
    assert np.array_equal(darker, np.minimum(day * 0.5 + 0.5, 255).astype(np.uint8))
    brighter, _, _ = _render(replace(DAY, exposure=1.6), grey)
    assert np.array_equal(brighter, np.minimum(day * 1.6 + 0.5, 255).astype(np.uint8))


def test_look_draw_spends_two_sensor_draws():
    rng = np.random.default_rng(5)
    look = draw_look(rng)
    reference = np.random.default_rng(5)
    index = int(reference.choice(len(LOOKS), p=LOOK_WEIGHTS))
    factor = 2.0 ** reference.uniform(-EXPOSURE_EV, EXPOSURE_EV)
    assert look.name == LOOKS[index].name and look.exposure == pytest.approx(LOOKS[index].exposure * factor)
    assert rng.random() == reference.random()  # the stream goes on from the same place


# ---------------------------------------------------------------------------------------------------- occluded lead

def test_lead_hidden_when_most_sight_lines_are_cut():
    """Lead 20 m ahead; its sight points are its centre and (20 +- 1.8, +-0.76) at z 0.8. A post at x = 10 covering
    y in [0.2, 2.0] cuts the two lines to the y = +0.76 corners (they pass x = 10 at y = 0.76 x 8.5 / 16.7..20.3 =
    0.32..0.39); widened down to y = -0.5 it also cuts the centre line: 3 of 5."""
    lead = BoxPart(np.array([20.0, 0.0, 0.8]), np.array([4.5, 1.9, 1.6]), 0.0, (0, 0, 0), "vehicle")
    post = BoxPart(np.array([10.0, 1.1, 1.75]), np.array([1.0, 1.8, 3.5]), 0.0, (0, 0, 0), "building")
    wide = BoxPart(np.array([10.0, 0.75, 1.75]), np.array([1.0, 2.5, 3.5]), 0.0, (0, 0, 0), "building")
    assert not lead_hidden([lead, post], 0)
    assert lead_hidden([post, wide, lead], 2)
    aside = BoxPart(np.array([10.0, 5.0, 1.75]), np.array([1.0, 2.5, 3.5]), 0.0, (0, 0, 0), "building")
    assert not lead_hidden([aside, lead], 1)


@pytest.mark.parametrize("kind", ["occluded_lead", "jaywalker"])
def test_frame_kind_share_counts_current_frame_and_four_seconds(kind):
    def frame(k, flagged):
        return {"token": f"t{k}", "pose": [float(k), 0.0, 0.0], "velocity": [2.0, 0.0], "command": 1,
                "speed": 2.0, "lead_track": None, "lead_speed": None, "lead_stopped": False, "red_light": False,
                "turn": "", "lane_change": False, "cut_in": False, "occluded_lead": False, "jaywalker": False,
                kind: flagged, "look": "dusk"}
    frames = [frame(k, k == 12) for k in range(20)]
    windows = [{"log_name": "a", "token": frames[c]["token"], "current": frames[c], "future": frames[c + 1: c + 9]}
               for c in range(3, 11)]  # current frames 3..10: frame 12 is within 4 s of currents 4..10
    stats = dataset_statistics(windows)
    assert stats["share"][kind] == pytest.approx(7 / 8, abs=1e-4)
    assert all(v == 0 for k, v in stats["share"].items() if k in ("occluded_lead", "jaywalker") and k != kind)
    assert stats["look"] == {"dusk": 1.0}


# ----------------------------------------------------------------------------------- default: pinned as measured

# sha256 over {path: sha256} of one default-preset log (test index 0, 14 frames, seed 0: pickle, 8 x 14 JPEGs,
# 14 PCDs) as the generator writes it since the wide bends and the harder default traffic (commit 3166283), the
# generator of the default dataset the docs' benchmark numbers were measured on: a change that breaks this test
# changes that dataset, and those numbers must be measured again.
DEFAULT_LOG_DIGEST = "258018dfd2af9a13fa946125c7310936cd6ea81d5f94f9cee308603befbbbfe9"


def test_default_preset_log_is_byte_identical_to_the_measured_one(tmp_path):
    preset = get_preset("default", train_logs=1, val_logs=0, test_logs=1, frames_per_log=14)
    job = next(j for j in log_jobs(tmp_path, preset, 0) if j.role == "test")
    generate_log(job)
    digest = hashlib.sha256(json.dumps(_tree_hashes(tmp_path), sort_keys=True).encode()).hexdigest()
    assert digest == DEFAULT_LOG_DIGEST
