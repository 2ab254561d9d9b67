"""Check a NAVSIM-format split before a long job does: logs, sensor files, maps and routes, per token
(`check_dataset`; the command is tools/check_dataset.py, whose help lists the options).

For every scene token of the split it checks that each required sensor file exists and parses (JPEG decodes, PCD
header and point block are valid, at most `max_nonfinite_lidar` of a cloud's points have a NaN/inf value), that the
scene's map resolves and that its route roadblock ids exist in that map. It also reports logs listed by the split
that are missing or unreadable (the log reader's checks: schema, finite numbers, increasing timestamps), a log whose
frame tokens already appear in another log of the folder, and split tokens found in no log: one report row per
token (and per bad log).
"""

from __future__ import annotations

import csv
from collections import Counter
from pathlib import Path

import numpy as np

from navsim_io.logs import CAMERA_CHANNELS, LogFormatError, read_log, register_tokens
from navsim_io.paths import DatasetPaths
from navsim_io.scene import SceneFilter, SensorConfig, filter_scenes
from navsim_io.sensors import read_jpeg, read_pcd
from navsim_io.splits import read_split

# The options `check_dataset` reads, with the command's defaults.
DEFAULTS = {
    "data_root": None,  # dataset root (navsim_logs/, sensor_blobs/); default $OPENSCENE_DATA_ROOT or the synthetic set
    "maps_root": None,  # nuPlan maps root; default $NUPLAN_MAPS_ROOT or <data_root>/maps (skipped if absent)
    "splits_dir": None,  # train_test_split folder; default <data_root>/splits
    "exp_root": None,  # where the default report goes; default $NAVSIM_EXP_ROOT or <repo>/exp
    "split": "navtest",  # train_test_split name (<splits_dir>/<split>.yaml)
    "data_split": None,  # instead of a split: check every window (frame_interval 1, no route filter) of this folder
    "sensors": "cam_f0,cam_l0,cam_r0,lidar_pc",  # comma list of SensorConfig names, 'all' or 'none'
    "frames": "current",  # which frames of each window need them: current | history | all
    "parse": True,  # also decode every file (false: existence only, much faster)
    "max_tokens": 0,  # check only the first N tokens (0 = all)
    "max_nonfinite_lidar": 0.001,  # a point cloud with a larger fraction of points with NaN/inf is corrupt
    "report": None,  # CSV path; default <exp_root>/check_dataset/<split>.csv
    "shard": [0, 1],  # --shard i/n: check every n-th token starting at i
}
SENSOR_NAMES = [c.lower() for c in CAMERA_CHANNELS] + ["lidar_pc"]
REPORT_COLUMNS = ["token", "log_name", "status", "missing_files", "corrupt_files", "problems"]
OPTION_CHECKS = {"parse": "bool", "max_tokens": "non_negative_int", "max_nonfinite_lidar": "fraction"}



def _sensor_list(text) -> list[str]:
    text = "" if text is None else str(text).strip()
    if text == "all":
        return list(SENSOR_NAMES)
    names = [s.strip() for s in text.split(",") if s.strip() and s.strip() != "none"]
    unknown = [s for s in names if s not in SENSOR_NAMES]
    if unknown:
        raise ValueError(f"unknown sensor(s) {unknown}; choose from {SENSOR_NAMES}, 'all' or 'none'")
    return names


def _frame_indices(frames: str, scene_filter: SceneFilter) -> list[int]:
    h = scene_filter.num_history_frames
    choices = {"current": [h - 1], "history": list(range(h)), "all": list(range(scene_filter.num_frames))}
    if frames not in choices:
        raise ValueError(f"frames={frames} must be one of {sorted(choices)}")
    return choices[frames]


class _MapChecker:
    """Resolves each map once, validates its layers (MapAPI.check_layers) and checks route roadblock ids against
    roadblocks and roadblock connectors."""

    def __init__(self, maps_root: Path):
        from navsim_io.maps import SemanticMapLayer, get_map_api

        self.maps_root = maps_root
        self._get_map_api = get_map_api
        self._layers = (SemanticMapLayer.ROADBLOCK, SemanticMapLayer.ROADBLOCK_CONNECTOR)
        self._maps: dict[str, object] = {}
        self._errors: dict[str, str] = {}

    def problems(self, map_name: str, roadblock_ids: list[str]) -> tuple[list[str], list[str]]:
        """(map problems, route problems) of one scene."""
        if map_name not in self._maps and map_name not in self._errors:
            try:
                map_api = self._get_map_api(self.maps_root, map_name)
                # layers load lazily: read the scoring layers (and any other present) now, so that a missing or
                # mislabelled layer is found here, not deep inside a later job (a stand-in map may lack the check)
                bad = [str(error) for error in getattr(map_api, "check_layers", list)()]
            except Exception as exc:  # any failure to open a map is a finding to report, not a crash
                self._errors[map_name] = f"map '{map_name}' does not load from {self.maps_root}: {exc}"
            else:
                self._maps[map_name] = map_api
                if bad:
                    self._errors[map_name] = f"map '{map_name}' has bad layers: " + " ; ".join(bad)
        if map_name in self._errors:
            return [self._errors[map_name]], []
        map_api = self._maps[map_name]
        missing = [r for r in roadblock_ids
                   if all(map_api.get_map_object(r, layer) is None for layer in self._layers)]
        if missing:
            return [], [f"route roadblock ids not in map '{map_name}': {missing}"]
        return [], []


def _check_file(path: Path, parse: bool, max_nonfinite: float = DEFAULTS["max_nonfinite_lidar"]
                ) -> tuple[str, str] | None:
    """(kind, message) of a problem with one sensor file, or None; a point cloud whose share of points with a
    non-finite value exceeds `max_nonfinite` is corrupt."""
    if not path.is_file():
        return "missing", f"missing {path}"
    if parse:
        try:
            if path.suffix != ".pcd":
                read_jpeg(path)
                return None
            points = read_pcd(path)
        except Exception as exc:  # report every unreadable blob with its reason
            return "corrupt", f"corrupt {path}: {exc}"
        bad = int(np.count_nonzero(~np.isfinite(points).all(axis=0))) if points.size else 0
        if bad > max_nonfinite * points.shape[1]:
            return "corrupt", (f"corrupt {path}: {bad} of {points.shape[1]} points ({bad / points.shape[1]:.1%}) "
                               f"have non-finite values, more than max_nonfinite_lidar={max_nonfinite:g}")
    return None


def check_dataset(options: dict) -> tuple[list[dict], dict]:
    """Check one split; returns (report rows, summary counts)."""
    paths = DatasetPaths.resolve(split="", data_root=options["data_root"], maps_root=options["maps_root"],
                                 exp_root=options["exp_root"], splits_dir=options["splits_dir"])
    if options["data_split"]:
        data_split = str(options["data_split"])
        scene_filter = SceneFilter(frame_interval=1, has_route=False)
    else:
        data_split, scene_filter = read_split(paths.splits_dir, str(options["split"]))
    log_dir, blobs = paths.for_split(data_split).navsim_logs, paths.for_split(data_split).sensor_blobs
    if not log_dir.is_dir():
        raise FileNotFoundError(f"log folder {log_dir} does not exist (wrong data_root or data_split?)")
    sensors = _sensor_list(options["sensors"])
    indices = _frame_indices(str(options["frames"]), scene_filter)
    maps = None
    map_note = f"maps: skipped (no maps root at {paths.maps_root})"
    if options["maps_root"] or paths.maps_root.is_dir():
        maps, map_note = _MapChecker(paths.maps_root), f"maps: {paths.maps_root}"

    rows: list[dict] = []
    logs: dict[str, list[dict]] = {}
    token_files: dict[str, str] = {}  # frame token -> log file, to find a token in two logs
    wanted = None if scene_filter.log_names is None else set(scene_filter.log_names)
    for path in sorted(log_dir.glob("*.pkl")):
        if wanted is not None and path.stem not in wanted:
            continue
        try:
            frames = read_log(path)
            register_tokens(token_files, frames, path)  # DuplicateTokenError: this log repeats an earlier one's
        except (LogFormatError, OSError) as exc:
            rows.append({"token": "", "log_name": path.stem, "status": "bad_log", "problems": str(exc)})
        else:
            logs[path.stem] = frames
    for name in sorted((wanted or set()) - set(logs) - {r["log_name"] for r in rows}):
        rows.append({"token": "", "log_name": name, "status": "missing_log",
                     "problems": f"log {log_dir / (name + '.pkl')} listed by the split does not exist"})
    windows = filter_scenes(logs, scene_filter)
    if scene_filter.tokens is not None and scene_filter.max_scenes is None:
        for token in sorted(set(scene_filter.tokens) - set(windows)):
            rows.append({"token": token, "log_name": "", "status": "missing_token",
                         "problems": "split token is the current frame of no scene window in the logs"})

    tokens = list(windows)
    shard_index, shard_count = options["shard"]
    tokens = tokens[shard_index::shard_count]
    if options["max_tokens"]:
        tokens = tokens[: options["max_tokens"]]
    config = SensorConfig.build_no_sensors()
    for name in sensors:
        setattr(config, name, indices)
    for token in tokens:
        log_name, start = windows[token]
        window = logs[log_name][start: start + scene_filter.num_frames]
        found: Counter = Counter()
        problems: list[str] = []
        for i in indices:
            frame = window[i]
            for name in config.get_sensors_at_iteration(i):
                relative = frame["lidar_path"] if name == "lidar_pc" else frame["cams"][name.upper()]["data_path"]
                problem = _check_file(blobs / relative, options["parse"], options["max_nonfinite_lidar"])
                if problem:
                    found[problem[0]] += 1
                    problems.append(f"frame {i} {name}: {problem[1]}")
        status = (["missing_sensor"] if found["missing"] else []) + (["corrupt_sensor"] if found["corrupt"] else [])
        if maps is not None:
            current = window[scene_filter.num_history_frames - 1]
            map_problems, route_problems = maps.problems(current["map_location"], current["roadblock_ids"])
            status += (["map"] if map_problems else []) + (["route"] if route_problems else [])
            problems += map_problems + route_problems
        rows.append({"token": token, "log_name": log_name, "status": ",".join(status) or "ok",
                     "missing_files": found["missing"], "corrupt_files": found["corrupt"],
                     "problems": " | ".join(problems)})
    summary = {
        "split": options["data_split"] or options["split"], "data_split": data_split, "log_dir": str(log_dir),
        "sensors": sensors, "frames": options["frames"], "tokens": len(tokens), "map_note": map_note,
        "ok": sum(r["status"] == "ok" for r in rows),
        **{key: sum(key in r["status"].split(",") for r in rows)
           for key in ("missing_sensor", "corrupt_sensor", "map", "route", "bad_log", "missing_log",
                       "missing_token")},
        "missing_files": sum(r.get("missing_files", 0) for r in rows),
        "corrupt_files": sum(r.get("corrupt_files", 0) for r in rows),
    }
    return rows, summary


def write_report(path: Path, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=REPORT_COLUMNS)
        writer.writeheader()
        for row in rows:
            writer.writerow({"missing_files": 0, "corrupt_files": 0, **row})


def default_report_path(options: dict, summary: dict) -> Path:
    """`<exp_root>/check_dataset/<split>[_shard<i>of<n>].csv`."""
    exp_root = DatasetPaths.resolve(split="", exp_root=options["exp_root"]).exp_root
    index, count = options["shard"]
    suffix = f"_shard{index}of{count}" if count > 1 else ""
    return exp_root / "check_dataset" / f"{summary['split']}{suffix}.csv"
