"""Leaderboard submission pickles in NAVSIM v1.1's format, validated before they are written.

NAVSIM's leaderboard unpickles `{"team_name", "authors", "email", "institution", "country / region",
"predictions": [{token: Trajectory}]}` with NAVSIM installed, so the pickle must name NAVSIM's classes
(`navsim.common.dataclasses.Trajectory`, nuPlan's `TrajectorySampling`) and numpy's pre-2.0 module path, not ours:
a pickle naming `navsim_io.scene.Trajectory` would fail on the server with no traceback shown to the user
(navsim#199). Everything is checked here first (metadata, every token of the split present and no other, finite
(8, 3) poses at 0.5 s), so a submission that leaves this module is one the server can score.

`load_submission` reads such a pickle back without NAVSIM and without trusting it: a restricted unpickler admits
only the handful of classes a submission contains.
"""

from __future__ import annotations

import copyreg
import math
import pickle
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from navsim_io.scene import Trajectory, TrajectorySampling
from navsim_io.fileio import atomic_write_bytes
from navsim_io.pickles import PortablePickler, portable_dumps

try:  # numpy >= 2 moved the array pickling helper; our submissions name the numpy-1 path, NAVSIM's may name either
    from numpy._core.multiarray import _reconstruct as _np_reconstruct
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core.multiarray import _reconstruct as _np_reconstruct

NAVSIM_TRAJECTORY = ("navsim.common.dataclasses", "Trajectory")
NUPLAN_SAMPLING = ("nuplan.planning.simulation.trajectory.trajectory_sampling", "TrajectorySampling")
METADATA_KEYS = ("team_name", "authors", "email", "institution", "country / region")
LEADERBOARD_NUM_POSES = 8
LEADERBOARD_INTERVAL_S = 0.5
_EMAIL = re.compile(r"^[^@\s]+@[^@\s]+\.[^@\s]+$")


class SubmissionError(ValueError):
    """A submission that the leaderboard would reject; the message lists every problem found."""


@dataclass
class SubmissionInfo:
    team_name: str
    authors: list[str]
    email: str
    institution: str
    country: str

    def as_dict(self) -> dict:
        return {"team_name": self.team_name, "authors": list(self.authors), "email": self.email,
                "institution": self.institution, "country / region": self.country}


def _trajectory_problems(token: str, trajectory: Any) -> list[str]:
    if not isinstance(trajectory, Trajectory):
        return [f"token {token}: prediction is a {type(trajectory).__name__}, not a Trajectory"]
    poses = np.asarray(trajectory.poses)
    problems = []
    if poses.shape != (LEADERBOARD_NUM_POSES, 3):
        problems.append(f"token {token}: poses have shape {poses.shape}, the leaderboard needs "
                        f"({LEADERBOARD_NUM_POSES}, 3)")
    elif not np.all(np.isfinite(poses)):
        problems.append(f"token {token}: poses contain NaN or inf")
    sampling = trajectory.trajectory_sampling
    if sampling.num_poses != LEADERBOARD_NUM_POSES or not math.isclose(sampling.interval_length,
                                                                       LEADERBOARD_INTERVAL_S):
        problems.append(f"token {token}: trajectory_sampling is {sampling.num_poses} poses at "
                        f"{sampling.interval_length} s, the leaderboard needs {LEADERBOARD_NUM_POSES} at "
                        f"{LEADERBOARD_INTERVAL_S} s")
    return problems


def validate_submission(info: SubmissionInfo, predictions: Mapping[str, Any], split_tokens: Iterable[str]) -> None:
    """Raise `SubmissionError` listing every problem: metadata, token coverage and each trajectory."""
    problems = []
    for key, value in (("team_name", info.team_name), ("email", info.email), ("institution", info.institution),
                       ("country / region", info.country)):
        if not isinstance(value, str) or not value.strip():
            problems.append(f"'{key}' must be a non-empty string")
    if not info.authors or not all(isinstance(a, str) and a.strip() for a in info.authors):
        problems.append("'authors' must be a non-empty list of names")
    if isinstance(info.email, str) and info.email.strip() and not _EMAIL.match(info.email.strip()):
        problems.append(f"'email' {info.email!r} is not an e-mail address")
    expected = list(split_tokens)
    missing = [t for t in expected if t not in predictions]
    extra = sorted(set(predictions) - set(expected))
    if missing:
        problems.append(f"{len(missing)} of {len(expected)} split tokens have no prediction "
                        f"(first: {', '.join(missing[:5])})")
    if extra:
        problems.append(f"{len(extra)} predictions are for tokens outside the split (first: {', '.join(extra[:5])})")
    for token in expected:
        if token in predictions:
            problems.extend(_trajectory_problems(token, predictions[token]))
    if problems:
        shown = problems[:20] + ([f"... and {len(problems) - 20} more"] if len(problems) > 20 else [])
        raise SubmissionError("invalid submission:\n  " + "\n  ".join(shown))


class _NavsimPickler(PortablePickler):
    """Writes NAVSIM's / nuPlan's class paths for our objects (and numpy-1 paths for arrays)."""

    aliases = {Trajectory: NAVSIM_TRAJECTORY, TrajectorySampling: NUPLAN_SAMPLING}

    def reducer_override(self, obj):
        if isinstance(obj, Trajectory):
            state = {"poses": np.asarray(obj.poses, dtype=np.float32),
                     "trajectory_sampling": obj.trajectory_sampling}
            return copyreg.__newobj__, (Trajectory,), state
        if isinstance(obj, TrajectorySampling):
            state = {"num_poses": int(obj.num_poses), "time_horizon": float(obj.time_horizon),
                     "interval_length": float(obj.interval_length)}
            return copyreg.__newobj__, (TrajectorySampling,), state
        return NotImplemented


def dumps_submission(info: SubmissionInfo, predictions: Mapping[str, Trajectory]) -> bytes:
    payload = {**info.as_dict(), "predictions": [dict(predictions)]}
    return portable_dumps(payload, _NavsimPickler)


def write_submission(path: str | Path, info: SubmissionInfo, predictions: Mapping[str, Trajectory],
                     split_tokens: Iterable[str]) -> Path:
    """Validate, then write atomically; nothing is written if anything is wrong."""
    split_tokens = list(split_tokens)
    validate_submission(info, predictions, split_tokens)
    data = dumps_submission(info, {t: predictions[t] for t in split_tokens})
    path = Path(path)
    atomic_write_bytes(path, data)
    return path


class _Stored:
    """Stand-in for a pickled NAVSIM/nuPlan object: records its state, runs no code."""

    def __setstate__(self, state):
        if not isinstance(state, dict):
            raise pickle.UnpicklingError("unexpected object state in submission")
        self.__dict__.update(state)


class _StoredTrajectory(_Stored):
    pass


class _StoredSampling(_Stored):
    pass


class _SubmissionUnpickler(pickle.Unpickler):
    _ALLOWED = {
        NAVSIM_TRAJECTORY: _StoredTrajectory,
        NUPLAN_SAMPLING: _StoredSampling,
        ("navsim_io.scene", "Trajectory"): _StoredTrajectory,
        ("navsim_io.scene", "TrajectorySampling"): _StoredSampling,
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
        ("numpy.core.multiarray", "_reconstruct"): _np_reconstruct,
        ("numpy._core.multiarray", "_reconstruct"): _np_reconstruct,
    }

    def find_class(self, module, name):
        try:
            return self._ALLOWED[(module, name)]
        except KeyError:
            raise pickle.UnpicklingError(f"submission pickle refers to '{module}.{name}', which a submission "
                                         f"never contains; refusing to load it") from None


def _to_trajectory(token: str, stored: Any) -> Trajectory:
    if not isinstance(stored, _StoredTrajectory) or not isinstance(getattr(stored, "trajectory_sampling", None),
                                                                   _StoredSampling):
        raise SubmissionError(f"token {token}: prediction is not a Trajectory")
    s = stored.trajectory_sampling.__dict__
    sampling = TrajectorySampling(num_poses=s.get("num_poses"), time_horizon=s.get("time_horizon"),
                                  interval_length=s.get("interval_length"))
    return Trajectory(np.asarray(stored.poses, dtype=np.float32), sampling)


def load_submission(path: str | Path) -> tuple[SubmissionInfo, dict[str, Trajectory]]:
    """Read a submission pickle (ours or NAVSIM's) safely; raises `SubmissionError` naming what is wrong."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            payload = _SubmissionUnpickler(fh).load()
    except (pickle.UnpicklingError, EOFError, ValueError) as exc:
        raise SubmissionError(f"{path}: not a readable submission pickle: {exc}") from exc
    if not isinstance(payload, dict):
        raise SubmissionError(f"{path}: top level is a {type(payload).__name__}, expected a dict")
    absent = [k for k in (*METADATA_KEYS, "predictions") if k not in payload]
    if absent:
        raise SubmissionError(f"{path}: missing keys {absent}")
    raw = payload["predictions"]
    if isinstance(raw, list) and len(raw) == 1 and isinstance(raw[0], dict):
        raw = raw[0]
    if not isinstance(raw, dict):
        raise SubmissionError(f"{path}: 'predictions' must be [{{token: Trajectory}}]")
    authors = payload["authors"]
    info = SubmissionInfo(team_name=payload["team_name"],
                          authors=[authors] if isinstance(authors, str) else list(authors),
                          email=payload["email"], institution=payload["institution"],
                          country=payload["country / region"])
    return info, {str(t): _to_trajectory(str(t), v) for t, v in raw.items()}
