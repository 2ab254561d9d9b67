"""Score an agent over a split: per-token rows in NAVSIM's CSV format, failures reported, resumable, shardable.

What users trust a benchmark run for: every token either gets a score or a recorded
reason why not (a bad trajectory, a token missing from the cache, a corrupt cache file, an agent exception), and a
failed token is NaN and left out of the average exactly as NAVSIM's `run_pdm_score.py` does (`mean(skipna=True)`,
`valid = all(valid)`), never a silent 0. Rows are appended to a working CSV as they are scored, so a killed run
resumes where it stopped; `shard=(i, n)` evaluates every n-th token and `merge_shards` joins the shard outputs into
the same CSV an unsharded run writes. Every output carries a stamp (metric version, git commit, package versions,
resolved config) next to it.

A run holds a lock on what it writes (`OutputLock`: `<out>/.<stem>.lock`, an `flock`ed file naming pid, host and
start time), so a second run into the same output is refused instead of appending every row a second time; a
lock left by a run that died is taken over with a warning. The stamp's identity includes the digest of the
metric cache's sources (the hashed log and map files): rows scored before a log or map changed are rescored,
never resumed. Split tokens that are in no log (`not_found`) go into the failures CSV and the stamp's counts.

metric=v2 is NAVSIM's one-stage EPDMS (`run_pdm_score_one_stage.py`, docs/pdm_score.md): the two-frame
extended comfort (EC) compares the agent's simulated states of a frame with those of the frame ~0.5 s before it
in the same log, so it can only be computed once every token is scored. The working CSV therefore keeps each
row's single-frame result (EC NaN, score /14) plus its log name, start time and frame type, and the simulated
states are kept per token next to it (`<stem>.states/`); the final CSV is derived from them by pairing frames
(`adjacent_frames`) and injecting EC (`inject_two_frame_comfort`), after a whole run, a resume or a shard merge.
"""

from __future__ import annotations

import csv
import fcntl
import hashlib
import io
import json
import math
import multiprocessing
import os
import platform
import shutil
import socket
import subprocess
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from navsim_io.fileio import atomic_write, atomic_write_bytes
from navsim_io.pdm.comfort import EC_MAX_INTERVAL_S, two_frame_extended_comfort
from navsim_io.pdm.metric_cache import MetricCache, cache_version
from navsim_io.pdm.scorer import extended_score, score_and_simulate

METRIC_COLUMNS = {
    "v1.1": ("no_at_fault_collisions", "drivable_area_compliance", "ego_progress",
             "time_to_collision_within_bound", "comfort", "driving_direction_compliance", "score"),
    "v2": ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
           "traffic_light_compliance", "ego_progress", "time_to_collision_within_bound", "lane_keeping",
           "history_comfort", "two_frame_extended_comfort", "score"),
}
AVERAGE_TOKEN = {"v1.1": "average", "v2": "average_all_frames"}  # NAVSIM's summary row names
SHORT_NAMES = {"no_at_fault_collisions": "NC", "drivable_area_compliance": "DAC", "ego_progress": "EP",
               "time_to_collision_within_bound": "TTC", "comfort": "C", "driving_direction_compliance": "DDC",
               "traffic_light_compliance": "TLC", "lane_keeping": "LK", "history_comfort": "HC",
               "two_frame_extended_comfort": "EC", "score": "score"}
STAMP_PACKAGES = ("demo-e2e", "numpy", "scipy", "shapely")
# v2 rows also carry what NAVSIM's one-stage run pairs frames by (`infer_start_adjacent_mapping`).
FRAME_COLUMNS = ("log_name", "start_time", "frame_type")
EC_COLUMN = "two_frame_extended_comfort"
STATES_KEY = "ego_simulated_states"  # the agent's simulated (41, 11) states, carried from scoring to the store


class EvaluationError(RuntimeError):
    """A run that cannot proceed as asked (e.g. resuming into an output dir of a different run)."""


class TrajectoryError(ValueError):
    """An agent output that cannot be scored; the message says what is wrong with it."""


def metric_columns(metric: str) -> tuple[str, ...]:
    if metric not in METRIC_COLUMNS:
        raise ValueError(f"unknown metric '{metric}' (choose from {', '.join(METRIC_COLUMNS)})")
    return METRIC_COLUMNS[metric]


# ------------------------------------------------------------------------------------------------ one token


def check_trajectory(trajectory: Any) -> np.ndarray:
    """The agent's poses as float64 (N, 3) if they are scoreable, else `TrajectoryError` saying why."""
    poses = getattr(trajectory, "poses", None)
    if poses is None:
        raise TrajectoryError(f"agent returned a {type(trajectory).__name__}, not a Trajectory")
    poses = np.asarray(poses, dtype=np.float64)
    sampling = trajectory.trajectory_sampling
    if poses.ndim != 2 or poses.shape[1] != 3:
        raise TrajectoryError(f"poses have shape {poses.shape}, expected (N, 3)")
    if poses.shape[0] != sampling.num_poses:
        raise TrajectoryError(f"{poses.shape[0]} poses but the trajectory sampling says {sampling.num_poses}")
    bad = ~np.isfinite(poses)
    if bad.any():
        rows = sorted(set(np.nonzero(bad)[0].tolist()))
        raise TrajectoryError(f"poses contain NaN/inf at pose indices {rows}")
    return poses


def failed_row(token: str, metric: str, reason: str) -> dict:
    row = {"token": token, "valid": False, **{c: math.nan for c in metric_columns(metric)}, "error": reason}
    if metric == "v2":
        row.update(log_name="", start_time=math.nan, frame_type="")
    return row


def score_trajectory(world, trajectory, metric: str, log_name: str = "") -> dict:
    """One valid row: the agent's trajectory scored against its world (PDM-Closed scored jointly by the scorer).

    v2 rows also get the frame's log name, start time (s) and frame type, and the agent's simulated states under
    STATES_KEY, which the two-frame extended comfort needs later.
    """
    poses = check_trajectory(trajectory)
    results, states = score_and_simulate(world, poses[None], metric=metric,
                                         interval_s=float(trajectory.trajectory_sampling.interval_length))
    row = {"token": world.token, "valid": True, "error": ""}
    for column in metric_columns(metric):
        value = results[0].get(column, math.nan)
        row[column] = math.nan if value is None else float(value)
    if metric == "v2":
        row.update(log_name=log_name, start_time=world.timestamp_us * 1e-6,
                   frame_type="ORIGINAL" if world.is_original else "SYNTHETIC")
        row[STATES_KEY] = states[0]
    return row


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}".replace("\n", " ")


# ------------------------------------------------------------------------------------------------ CSV files


def _format(value: Any) -> str:
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, float):
        return "" if math.isnan(value) else repr(value)
    return str(value)


def _parse_row(raw: dict, metric: str) -> dict:
    row = {"token": raw["token"], "valid": raw["valid"] == "True", "error": raw.get("error", "")}
    for column in metric_columns(metric):
        text = raw.get(column, "")
        row[column] = float(text) if text not in ("", None) else math.nan
    if "start_time" in raw:  # a v2 working CSV
        row.update(log_name=raw["log_name"], frame_type=raw["frame_type"],
                   start_time=float(raw["start_time"]) if raw["start_time"] else math.nan)
    return row


def _write_csv(path: Path, lines: Iterable[list]) -> None:
    """A whole CSV via a temporary file + os.replace, so a kill never leaves a half-written file."""
    text = io.StringIO(newline="")
    csv.writer(text).writerows(lines)
    atomic_write_bytes(path, text.getvalue().encode())


class RowLog:
    """The working CSV of a run: one line per finished token, flushed at once, read back to resume."""

    def __init__(self, path: Path, metric: str) -> None:
        self.path = Path(path)
        self.metric = metric
        self.header = ["token", "valid", *metric_columns(metric), *(FRAME_COLUMNS if metric == "v2" else ()), "error"]

    def read(self) -> dict[str, dict]:
        """Finished rows by token; a line cut short by a kill is dropped (and the file rewritten without it)."""
        if not self.path.is_file():
            return {}
        with open(self.path, newline="") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if header != self.header:
                raise EvaluationError(f"{self.path}: columns {header} do not match a metric={self.metric} run; "
                                      f"use another out= directory")
            complete, rows = True, {}
            for values in reader:
                if len(values) != len(self.header):
                    complete = False
                    continue
                row = _parse_row(dict(zip(self.header, values)), self.metric)
                rows[row["token"]] = row
        if not complete:
            self._rewrite(rows.values())
        return rows

    def _rewrite(self, rows: Iterable[dict]) -> None:
        _write_csv(self.path, [self.header, *([_format(row[c]) for c in self.header] for row in rows)])

    def reset(self, rows: Iterable[dict]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._rewrite(rows)

    def append(self, row: dict) -> None:
        with open(self.path, "a", newline="") as fh:
            csv.writer(fh).writerow([_format(row[c]) for c in self.header])
            fh.flush()
            os.fsync(fh.fileno())


class StateStore:
    """The agent's simulated states per token of a v2 run (`<dir>/<token>.npy`, written atomically).

    Two-frame extended comfort pairs a frame with its predecessor only after both are scored, possibly in another
    process, another shard or before an interruption, so the states must outlive the scoring process.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def _path(self, token: str) -> Path:
        return self.root / f"{token}.npy"

    def save(self, token: str, states: np.ndarray) -> None:
        atomic_write(self._path(token), lambda fh: np.save(fh, np.asarray(states, dtype=np.float64),
                                                            allow_pickle=False))

    def __contains__(self, token: str) -> bool:
        return self._path(token).is_file()

    def load(self, token: str) -> np.ndarray | None:
        """The token's states, or None if absent or unreadable (its EC is then NaN)."""
        try:
            return np.load(self._path(token), allow_pickle=False)
        except (OSError, ValueError):
            return None


def adjacent_frames(rows: Sequence[dict]) -> dict[str, str]:
    """now token -> previous token, as NAVSIM's `infer_start_adjacent_mapping`: per log, the valid ORIGINAL rows
    sorted by start time, each paired with its predecessor when |dt| <= 0.55 s (the first frame of every
    contiguous run has none, and neither has a frame after a failed one)."""
    logs: dict[str, list[dict]] = {}
    for row in rows:
        if row["valid"] and row.get("frame_type") == "ORIGINAL":
            logs.setdefault(row["log_name"], []).append(row)
    mapping = {}
    for frames in logs.values():
        frames = sorted(frames, key=lambda r: r["start_time"])
        for previous, current in zip(frames, frames[1:]):
            if abs(current["start_time"] - previous["start_time"]) <= EC_MAX_INTERVAL_S:
                mapping[current["token"]] = previous["token"]
    return mapping


def inject_two_frame_comfort(rows: Sequence[dict], load_states) -> list[dict]:
    """The v2 rows with EC and the final score: NAVSIM's `create_scene_aggregators` + `compute_final_scores`.

    A paired frame gets EC from its own and its predecessor's simulated states (`load_states(token)`) and the
    score prod * (5EP + 5TTC + 2LK + 2HC + 2EC) / 16; an unpaired one keeps EC = NaN and the /14 score. EC is not
    human-filtered. NAVSIM aborts the run on a pair with dt outside (0, 0.55) s (e.g. duplicated start times);
    such a pair, or one whose states are missing, gets EC = NaN here. The input rows are not modified.
    """
    by_token = {r["token"]: r for r in rows}
    mapping = adjacent_frames(rows)
    out = []
    for row in rows:
        row = dict(row)
        if row["valid"]:
            row[EC_COLUMN] = math.nan
            previous = mapping.get(row["token"])
            if previous is not None:
                interval = row["start_time"] - by_token[previous]["start_time"]
                current_states, previous_states = load_states(row["token"]), load_states(previous)
                if current_states is not None and previous_states is not None and \
                        0.0 < interval < EC_MAX_INTERVAL_S:
                    row[EC_COLUMN] = float(two_frame_extended_comfort(current_states, previous_states, interval)[0])
            sub = {c: np.array([row[c]]) for c in metric_columns("v2")}
            row["score"] = float(extended_score(sub, sub[EC_COLUMN])[0])
        out.append(row)
    return out


def average_row(rows: Sequence[dict], metric: str) -> dict:
    """NAVSIM's summary row: column-wise mean skipping NaN (failed tokens), valid = all rows valid."""
    out = {"token": AVERAGE_TOKEN[metric], "valid": bool(rows) and all(r["valid"] for r in rows)}
    for column in metric_columns(metric):
        values = np.array([r[column] for r in rows], dtype=np.float64)
        finite = values[~np.isnan(values)]
        out[column] = float(finite.mean()) if finite.size else math.nan
    return out


def write_score_csv(path: Path, rows: Sequence[dict], metric: str) -> dict:
    """The NAVSIM-format CSV (pandas-style leading index column, `average` row last); returns the average."""
    rows = sorted(rows, key=lambda r: r["token"])
    avg = average_row(rows, metric)
    columns = ["token", "valid", *metric_columns(metric)]
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ([index, *(_format(row[c]) for c in columns)] for index, row in enumerate([*rows, avg]))
    _write_csv(path, [["", *columns], *lines])
    return avg


def read_score_csv(path: str | Path, metric: str) -> tuple[list[dict], dict]:
    """Token rows and the average row of a CSV written by `write_score_csv` (or by NAVSIM)."""
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        parsed = [_parse_row(raw, metric) for raw in reader]
    if not parsed or parsed[-1]["token"] != AVERAGE_TOKEN[metric]:
        raise EvaluationError(f"{path}: last row is not '{AVERAGE_TOKEN[metric]}'; not a finished score CSV")
    return parsed[:-1], parsed[-1]


def write_failures(path: Path, rows: Sequence[dict], not_found: Mapping[str, str] | None = None) -> None:
    """token, reason of every failed row and of every split token that is in no log (`not_found`)."""
    failed = [(r["token"], r["error"]) for r in rows if not r["valid"]]
    failed += [(token, reason) for token, reason in (not_found or {}).items()]
    _write_csv(path, [["token", "error"], *(list(item) for item in sorted(failed))])


# ------------------------------------------------------------------------------------------------ stamps


def git_commit(repo_dir: str | Path | None = None) -> str:
    """`<sha>` or `<sha>-dirty`; 'unknown' outside a git checkout."""
    repo_dir = Path(repo_dir or Path(__file__).resolve().parents[2])
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo_dir, capture_output=True, text=True,
                             timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=repo_dir,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return f"{sha}-dirty" if dirty else sha
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def package_versions(extra: Sequence[str] = ()) -> dict:
    """Python and the installed versions of STAMP_PACKAGES (+ `extra`), read from package metadata."""
    versions = {"python": platform.python_version()}
    for name in (*STAMP_PACKAGES, *extra):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def run_stamp(metric: str, config: dict | None = None, **extra) -> dict:
    return {"metric": metric, "metric_cache_version": cache_version(), "git_commit": git_commit(),
            "packages": package_versions(), "config": config or {}, **extra}


# ------------------------------------------------------------------------------------------------ output locks


class OutputLockedError(EvaluationError):
    """Another run is writing the same output; the message names the lock file and the pid holding it."""


LOCK_SUFFIX = ".lock"
_HELD_LOCKS: dict[str, list] = {}  # lock path -> [fd, depth, thread id] of the locks this process holds
_HELD_GUARD = threading.Lock()


def lock_path(out_dir: str | Path, stem: str) -> Path:
    """`<out_dir>/.<stem>.lock` (hidden: the stale-result cleanup's `pdm_score*` / `shard_*` globs never see it)."""
    return Path(out_dir) / f".{stem}{LOCK_SUFFIX}"


def _read_holder(fd: int) -> dict:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        text = os.read(fd, 65536).decode(errors="replace")
        return json.loads(text) if text.strip() else {}
    except (OSError, ValueError):
        return {}


def _pid_alive(pid) -> bool | None:
    """Whether `pid` runs on this host (None when it cannot be told)."""
    if not isinstance(pid, int) or pid <= 0:
        return None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, owned by someone else
        return True
    except OSError:
        return None
    return True


def _holder_text(holder: dict) -> str:
    if not holder:
        return "a process that has not written its pid yet"
    text = f"pid {holder.get('pid')} on host {holder.get('host')} (started {holder.get('started')})"
    if holder.get("host") == socket.gethostname() and _pid_alive(holder.get("pid")) is False:
        text += "; that pid is not running, so one of its worker processes still holds the lock"
    return text


class OutputLock:
    """Exclusive right to write the outputs `<stem>.*` of `out_dir`, for one process at a time.

    `fcntl.flock` on `.<stem>.lock`, which holds the owner's pid, host and start time for the message a second
    run gets; the kernel drops the lock when its process dies, and a file left by a dead run is taken over with a
    warning naming it. Re-entrant in the thread that holds it (the CLI locks around its stale-result cleanup and
    the evaluation, which locks again); another thread or process gets `OutputLockedError`.
    """

    def __init__(self, out_dir: str | Path, stem: str) -> None:
        self.path = lock_path(out_dir, stem)

    def __enter__(self) -> "OutputLock":
        self.acquire()
        return self

    def __exit__(self, *exc_info) -> None:
        self.release()

    def _key(self) -> str:
        return str(self.path.resolve())

    def acquire(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        key = self._key()
        with _HELD_GUARD:
            held = _HELD_LOCKS.get(key)
            if held is not None:
                if held[2] != threading.get_ident():
                    raise OutputLockedError(f"{self.path.parent} is being written by another thread of this "
                                            f"process (lock file {self.path}, pid {os.getpid()})")
                held[1] += 1
                return
            fd = self._lock_file()
            _HELD_LOCKS[key] = [fd, 1, threading.get_ident()]

    def _lock_file(self) -> int:
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                holder = _read_holder(fd)
                os.close(fd)
                raise OutputLockedError(
                    f"{self.path.parent} is being written by another evaluation: lock file {self.path} is held by "
                    f"{_holder_text(holder)}. Wait for it to finish or use another out= directory; two runs "
                    f"into one output would mix their rows") from None
            try:  # a holder that just finished unlinked the file we opened: lock the new one instead
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        previous = _read_holder(fd)
        if previous:
            print(f"warning: taking over the stale lock {self.path} of pid {previous.get('pid')} on host "
                  f"{previous.get('host')} (started {previous.get('started')}), which is no longer running; "
                  f"its outputs are resumed or redone as usual", file=sys.stderr, flush=True)
        holder = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%d %H:%M:%S"),
                  "argv": sys.argv}
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, json.dumps(holder).encode())
        os.fsync(fd)
        return fd

    def release(self) -> None:
        key = self._key()
        with _HELD_GUARD:
            held = _HELD_LOCKS.get(key)
            if held is None:
                return
            held[1] -= 1
            if held[1] > 0:
                return
            del _HELD_LOCKS[key]
            try:
                self.path.unlink(missing_ok=True)  # while still locked: a waiting opener re-checks the inode
            finally:
                os.close(held[0])


def locks_held_by_others(out_dir: str | Path) -> list[tuple[Path, str]]:
    """(lock file, holder) of every output lock in `out_dir` held by another process (or thread) right now."""
    out_dir = Path(out_dir)
    busy = []
    for path in sorted(out_dir.glob(f".*{LOCK_SUFFIX}")) if out_dir.is_dir() else []:
        with _HELD_GUARD:
            held = _HELD_LOCKS.get(str(path.resolve()))
        if held is not None:
            if held[2] != threading.get_ident():
                busy.append((path, f"another thread of this process (pid {os.getpid()})"))
            continue
        try:
            fd = os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
        except FileNotFoundError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            busy.append((path, _holder_text(_read_holder(fd))))
        finally:
            os.close(fd)
    return busy


# ------------------------------------------------------------------------------------------------ the run


def shard_tokens(tokens: Sequence[str], shard: tuple[int, int] | None) -> list[str]:
    """Every n-th token starting at i: shards are disjoint, cover the split and balance across logs."""
    if shard is None:
        return list(tokens)
    index, count = shard
    if count < 1 or not 0 <= index < count:
        raise ValueError(f"shard {index}/{count}: need 0 <= i < n")
    return list(tokens)[index::count]


def output_stem(shard: tuple[int, int] | None) -> str:
    return "pdm_score" if shard is None else f"shard_{shard[0]}_of_{shard[1]}"


@dataclass
class EvaluationResult:
    rows: list[dict]
    average: dict
    csv_path: Path
    failures_path: Path
    stamp_path: Path
    metric: str
    seconds: float = 0.0
    resumed: int = 0
    counts: dict = field(default_factory=dict)
    not_found: dict = field(default_factory=dict)  # split tokens in no log -> reason (not in `rows`)

    @property
    def failed(self) -> list[dict]:
        return [r for r in self.rows if not r["valid"]]


def process_pool_context():
    """fork while the parent is plain numpy (fast start); spawn once torch is loaded, so that workers never
    inherit a GPU context, a large model or torch's threads."""
    return multiprocessing.get_context("spawn" if "torch" in sys.modules else "fork")


# Worker side of the process pool: the cache is opened once per worker process.
_WORKER: dict = {}


def _init_worker(cache_root: str, rebuild_hint: str, cache_metric: str | None, cache_dataset: str | None,
                 metric: str, sources: dict | None = None) -> None:
    _WORKER["cache"] = MetricCache(cache_root, rebuild_hint, cache_metric, cache_dataset, sources)
    _WORKER["metric"] = metric


def _score_in_worker(token: str, trajectory) -> dict:
    return score_token(_WORKER["cache"], token, trajectory, _WORKER["metric"])


def score_token(cache: MetricCache, token: str, trajectory, metric: str) -> dict:
    """Load the token's world and score the trajectory; any failure becomes an invalid row with its reason."""
    try:
        world = cache.load(token)
    except KeyError as exc:
        return failed_row(token, metric, f"missing from metric cache: {exc.args[0]}")
    except Exception as exc:  # version mismatch, corrupt file: reported per token, the run goes on
        return failed_row(token, metric, _describe(exc))
    try:
        return score_trajectory(world, trajectory, metric, cache.log_name(token))
    except TrajectoryError as exc:
        return failed_row(token, metric, f"invalid trajectory: {exc}")
    except Exception as exc:
        return failed_row(token, metric, f"scoring failed: {_describe(exc)}")


def run_agent(agent, scene_source, token: str, metric: str):
    """NAVSIM's call `compute_trajectory(agent_input[, scene])` (privileged agents also get the scene).

    Returns (trajectory, None) or (None, failed row) naming whether the inputs or the agent failed.
    """
    privileged = getattr(agent, "requires_scene", False)
    try:
        agent_input = scene_source.get_agent_input_from_token(token)
        scene = scene_source.get_scene_from_token(token) if privileged else None
    except Exception as exc:
        return None, failed_row(token, metric, f"could not load the agent input: {_describe(exc)}")
    try:
        trajectory = agent.compute_trajectory(agent_input, scene) if privileged else \
            agent.compute_trajectory(agent_input)
    except Exception as exc:
        return None, failed_row(token, metric, f"agent failed: {_describe(exc)}")
    return trajectory, None


def evaluate(agent, tokens: Sequence[str], scene_source, cache: MetricCache, out_dir: str | Path,
             metric: str = "v1.1", workers: int = 1, shard: tuple[int, int] | None = None,
             config: dict | None = None, retry_failed: bool = False, progress: bool = True,
             not_found: Mapping[str, str] | None = None) -> EvaluationResult:
    """Evaluate `agent` on `tokens` (or this shard of them) and write the CSV, failures list and stamp.

    Agent inference runs in this process (a learned agent keeps its one GPU); scoring runs in `workers` processes.
    Tokens already in the working CSV of `out_dir` are not redone (failed ones too, unless `retry_failed`), unless
    the metric cache's sources changed since they were scored. The outputs are locked while the run writes them
    (`OutputLockedError` for a second run). `not_found`: split tokens that are in no log (token -> reason), written
    to the failures CSV and counted in the stamp; they have no row in the score CSV.
    """
    metric_columns(metric)
    if cache.metric not in (None, metric):
        raise EvaluationError(f"metric cache {cache.root} holds metric={cache.metric} references; "
                              f"metric={metric} needs its own cache")
    with OutputLock(out_dir, output_stem(shard)):
        return _evaluate(agent, tokens, scene_source, cache, Path(out_dir), metric, workers, shard, config,
                         retry_failed, progress, dict(not_found or {}))


def _same_identity(previous: dict, identity: dict, ignore: tuple[str, ...] = ()) -> bool:
    keys = (set(previous) | set(identity)) - set(ignore)
    return all(previous.get(k) == identity.get(k) for k in keys)


def _evaluate(agent, tokens: Sequence[str], scene_source, cache: MetricCache, out_dir: Path, metric: str,
              workers: int, shard: tuple[int, int] | None, config: dict | None, retry_failed: bool, progress: bool,
              not_found: dict[str, str]) -> EvaluationResult:
    unique = list(dict.fromkeys(tokens))
    if len(unique) != len(tokens):
        print(f"warning: {len(tokens) - len(unique)} repeated tokens in the token list; each token is scored once",
              file=sys.stderr, flush=True)
    tokens = unique
    stem = output_stem(shard)
    stamp_path = out_dir / f"{stem}.json"
    identity = {"agent": agent.name(), "metric": metric, "metric_cache_version": cache_version(),
                "tokens": _tokens_digest(tokens), "shard": list(shard) if shard else None,
                "sources": cache.sources_digest()}
    rescore = False
    if stamp_path.is_file():
        previous = json.loads(stamp_path.read_text()).get("identity", {})
        if previous and not _same_identity(previous, identity):
            if not _same_identity(previous, identity, ignore=("sources",)):
                raise EvaluationError(f"{out_dir} holds a different run ({previous}); this run is {identity}. "
                                      f"Use another out= directory (or delete that one) instead of mixing results")
            rescore = True  # same run, but a log or map file changed since its rows were scored
    out_dir.mkdir(parents=True, exist_ok=True)
    stamp = run_stamp(metric, config, identity=identity, started=time.strftime("%Y-%m-%d %H:%M:%S"))
    atomic_write_bytes(stamp_path, json.dumps(stamp, indent=1, default=str).encode())

    todo_all = shard_tokens(tokens, shard)
    log = RowLog(out_dir / f"{stem}.rows.csv", metric)
    store = StateStore(out_dir / f"{stem}.states") if metric == "v2" else None
    wanted = set(todo_all)
    done = {t: r for t, r in log.read().items() if t in wanted}
    if rescore and done:
        print(f"{out_dir}: the metric cache's sources (log and map files) changed since its {len(done)} rows were "
              f"scored; rescoring every token instead of resuming", flush=True)
        done = {}
        if store is not None:
            shutil.rmtree(store.root, ignore_errors=True)
    if retry_failed:
        done = {t: r for t, r in done.items() if r["valid"]}
    if store is not None:  # a scored v2 row is only complete with its simulated states
        done = {t: r for t, r in done.items() if not r["valid"] or t in store}
    log.reset(done.values())
    resumed = len(done)
    todo = [t for t in todo_all if t not in done]
    rows = dict(done)

    def record(row: dict) -> None:
        states = row.pop(STATES_KEY, None)
        if states is not None:  # states first: a row in the working CSV implies its states on disk
            store.save(row["token"], states)
        rows[row["token"]] = row
        log.append(row)

    bar = _progress_bar(len(todo_all), resumed, f"{agent.name()} {metric}", progress)
    start = time.perf_counter()
    agent.initialize()
    pool = ProcessPoolExecutor(workers, mp_context=process_pool_context(), initializer=_init_worker,
                               initargs=(str(cache.root), cache.rebuild_hint, cache.metric, cache.dataset, metric,
                                         cache.sources)) \
        if workers > 1 else None
    pending: dict[Future, str] = {}
    try:
        for token in todo:
            trajectory, failure = run_agent(agent, scene_source, token, metric)
            if failure is not None:
                record(failure)
                bar.update(1)
                continue
            if pool is None:
                record(score_token(cache, token, trajectory, metric))
                bar.update(1)
                continue
            pending[pool.submit(_score_in_worker, token, trajectory)] = token
            while len(pending) >= 2 * workers:
                _drain(pending, record, bar, metric)
        while pending:
            _drain(pending, record, bar, metric)
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        bar.close()
    seconds = time.perf_counter() - start

    final_rows = [rows[t] for t in todo_all]
    if store is not None:
        final_rows = inject_two_frame_comfort(final_rows, store.load)
    csv_path = out_dir / f"{stem}.csv"
    failures_path = out_dir / f"{stem}.failures.csv"
    avg = write_score_csv(csv_path, final_rows, metric)
    not_found = {t: reason for t, reason in not_found.items() if t not in rows}
    write_failures(failures_path, final_rows, not_found)
    counts = {"tokens": len(final_rows), "valid": sum(r["valid"] for r in final_rows),
              "failed": sum(not r["valid"] for r in final_rows), "resumed": resumed}
    if not_found:
        counts["not_found"] = len(not_found)
    stamp.update(finished=time.strftime("%Y-%m-%d %H:%M:%S"), seconds=round(seconds, 3), counts=counts,
                 average={c: avg[c] for c in metric_columns(metric)})
    if not_found:
        stamp["not_found"] = not_found
    atomic_write_bytes(stamp_path, json.dumps(stamp, indent=1, default=str).encode())
    return EvaluationResult(final_rows, avg, csv_path, failures_path, stamp_path, metric, seconds, resumed, counts,
                            not_found)


def _tokens_digest(tokens: Sequence[str]) -> str:
    """Identifies the token list of a run, so a resume or merge never mixes two splits."""
    return hashlib.sha1("\n".join(tokens).encode()).hexdigest()[:16]


def _drain(pending: dict, record, bar, metric: str) -> None:
    """Wait for at least one scoring job and record what finished."""
    finished, _ = wait(list(pending), return_when=FIRST_COMPLETED)
    for future in finished:
        token = pending.pop(future)
        try:
            row = future.result()
        except Exception as exc:  # a worker that died (e.g. out of memory) fails only its token
            row = failed_row(token, metric, f"scoring worker failed: {_describe(exc)}")
        record(row)
        bar.update(1)


def _progress_bar(total: int, initial: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="token", disable=not enabled, dynamic_ncols=True)


# ------------------------------------------------------------------------------------------------ shards


def merge_shards(out_dir: str | Path, metric: str | None = None) -> EvaluationResult:
    """Join `shard_<i>_of_<n>.csv` files into `pdm_score.csv`; refuses missing, overlapping or mixed shards, and
    shards still being written."""
    out_dir = Path(out_dir)
    with OutputLock(out_dir, output_stem(None)):
        return _merge_shards(out_dir, metric)


def _merge_shards(out_dir: Path, metric: str | None) -> EvaluationResult:
    stamps = sorted(out_dir.glob("shard_*_of_*.json"))
    if not stamps:
        raise EvaluationError(f"no shard outputs (shard_<i>_of_<n>.json) in {out_dir}")
    busy = [(path, holder) for path, holder in locks_held_by_others(out_dir) if path.name.startswith(".shard_")]
    if busy:
        path, holder = busy[0]
        raise OutputLockedError(f"{out_dir}: a shard is still being written (lock file {path} is held by {holder}); "
                                f"merge after every shard has finished")
    identities, commits, not_found = [], set(), {}
    for path in stamps:
        stamp = json.loads(path.read_text())
        if "finished" not in stamp:
            raise EvaluationError(f"{path}: shard did not finish; rerun it (it resumes) before merging")
        identities.append(stamp["identity"])
        commits.add(stamp.get("git_commit", "unknown"))
        not_found.update(stamp.get("not_found") or {})
    counts = {tuple(i["shard"])[1] for i in identities}
    if len(counts) != 1:
        raise EvaluationError(f"{out_dir}: shards of different splittings {sorted(counts)}")
    count = counts.pop()
    present = sorted(i["shard"][0] for i in identities)
    if present != list(range(count)):
        missing = sorted(set(range(count)) - set(present))
        raise EvaluationError(f"{out_dir}: shard(s) {missing} of {count} missing; run them before merging")
    keys = {(i["agent"], i["metric"], i["metric_cache_version"], i["tokens"], i.get("sources")) for i in identities}
    if len(keys) != 1:
        raise EvaluationError(f"{out_dir}: shards come from different runs {sorted(keys, key=str)} (agent, metric, "
                              f"cache version, tokens, data sources); rerun the odd ones")
    agent_name, shard_metric, cache_version_used, tokens_digest, sources = keys.pop()
    if metric is not None and metric != shard_metric:
        raise EvaluationError(f"{out_dir}: shards were scored with metric={shard_metric}, not {metric}")
    rows: dict[str, dict] = {}
    shard_of: dict[str, str] = {}
    for index in range(count):
        stem = output_stem((index, count))
        # The working CSV: the shard's rows with their errors, and for v2 before EC, which pairs frames across
        # shards (every n-th token: a frame's predecessor is in another shard).
        for token, row in RowLog(out_dir / f"{stem}.rows.csv", shard_metric).read().items():
            if token in rows:
                raise EvaluationError(f"token {token} appears in more than one shard")
            rows[token] = row
            shard_of[token] = stem
    merged = list(rows.values())
    if shard_metric == "v2":
        stores = {stem: StateStore(out_dir / f"{stem}.states") for stem in set(shard_of.values())}
        merged = inject_two_frame_comfort(merged, lambda token: stores[shard_of[token]].load(token))
    csv_path = out_dir / "pdm_score.csv"
    failures_path = out_dir / "pdm_score.failures.csv"
    stamp_path = out_dir / "pdm_score.json"
    avg = write_score_csv(csv_path, merged, shard_metric)
    not_found = {t: reason for t, reason in not_found.items() if t not in rows}
    write_failures(failures_path, merged, not_found)
    counts = {"tokens": len(merged), "valid": sum(r["valid"] for r in merged),
              "failed": sum(not r["valid"] for r in merged), "shards": count}
    extra = {"not_found": not_found} if not_found else {}
    if not_found:
        counts["not_found"] = len(not_found)
    stamp = run_stamp(shard_metric, {}, identity={"agent": agent_name, "metric": shard_metric,
                                                  "metric_cache_version": cache_version_used,
                                                  "tokens": tokens_digest, "shard": None, "sources": sources},
                      merged_from=[p.name for p in stamps], shard_git_commits=sorted(commits), counts=counts,
                      average={c: avg[c] for c in metric_columns(shard_metric)},
                      finished=time.strftime("%Y-%m-%d %H:%M:%S"), **extra)
    atomic_write_bytes(stamp_path, json.dumps(stamp, indent=1, default=str).encode())
    return EvaluationResult(sorted(merged, key=lambda r: r["token"]), avg, csv_path, failures_path, stamp_path,
                            shard_metric, counts=counts, not_found=not_found)


# ------------------------------------------------------------------------------------------------ summary


def summary_table(results: dict[str, EvaluationResult]) -> str:
    """NAVSIM Table-1 style text: one line per agent, sub-scores and score x100, valid/failed counts."""
    if not results:
        return ""
    metric = next(iter(results.values())).metric
    columns = [c for c in metric_columns(metric) if c != "score"] + ["score"]
    head = f"{'agent':<20}" + "".join(f"{SHORT_NAMES[c]:>8}" for c in columns) + f"{'valid':>8}{'failed':>8}"
    lines = [f"metric={metric}", head, "-" * len(head)]
    for name, result in results.items():
        cells = "".join(f"{'nan' if math.isnan(result.average[c]) else f'{100 * result.average[c]:.1f}':>8}"
                        for c in columns)
        valid = sum(r["valid"] for r in result.rows)
        lines.append(f"{name:<20}{cells}{valid:>8}{len(result.rows) - valid:>8}")
    for name, result in results.items():
        for row in result.failed[:5]:
            lines.append(f"  failed [{name}] {row['token']}: {row['error']}")
        if len(result.failed) > 5:
            lines.append(f"  ... {len(result.failed) - 5} more failures in {result.failures_path}")
        if result.not_found:
            lines.append(f"  not found [{name}] {len(result.not_found)} split tokens are in no scene of the logs "
                         f"(not scored, not in the average; listed in {result.failures_path})")
    return "\n".join(lines)
