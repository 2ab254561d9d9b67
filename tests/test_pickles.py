"""The pickles we write for the NAVSIM ecosystem (logs, submissions) load under numpy 1.x and 2.x.

numpy 1.x (the official devkit pins 1.23) has no `numpy._core` and no `numpy.dtypes`; a pickle that names either
fails there with ModuleNotFoundError. The audit reads every global a pickle refers to from its opcodes.
"""

import pickle

import numpy as np

from navsim_io.logs import read_log, write_log
from navsim_io.pdm.submission import SubmissionInfo, dumps_submission, load_submission, write_submission
from navsim_io.pickles import pickle_globals, portable_dumps
from navsim_io.scene import Trajectory, TrajectorySampling

from io_fixtures import build_log_frames

# Modules a numpy-1.23 + NAVSIM installation can import, per package.
NUMPY1_MODULES = {"numpy", "numpy.core.multiarray", "numpy.core.numeric"}
OTHER_ALLOWED = {"builtins", "copyreg", "_codecs", "collections", "navsim.common.dataclasses",
                 "nuplan.planning.simulation.trajectory.trajectory_sampling"}


def _numpy1_problems(data: bytes) -> list[str]:
    return [f"{m}.{n}" for m, n in sorted(pickle_globals(data))
            if not (m in NUMPY1_MODULES or m in OTHER_ALLOWED)]


def test_audit_flags_a_numpy2_pickle():
    """The check can fail: numpy 2's own pickles name numpy._core (a module numpy 1.x lacks)."""
    plain = pickle.dumps({"a": np.zeros(3), "s": np.float64(2.0)}, protocol=4)
    assert any(p.startswith("numpy._core") for p in _numpy1_problems(plain))
    assert _numpy1_problems(portable_dumps({"a": np.zeros(3), "s": np.float64(2.0)})) == []


def test_portable_pickle_round_trips_every_dtype():
    values = {"f4": np.arange(6, dtype=np.float32).reshape(2, 3), "f8": np.float64(1.25), "i8": np.int64(-3),
              "b": np.array([True, False]), "u": np.array(["CAM_F0", "x"]), "empty": np.zeros((0,), np.float64),
              "nested": [{"q": np.array([1.0, 0.0, 0.0, 0.0])}, (1, "two", None)]}
    back = pickle.loads(portable_dumps(values))
    assert back.keys() == values.keys()
    for key in ("f4", "b", "u", "empty"):
        assert back[key].dtype == values[key].dtype
        np.testing.assert_array_equal(back[key], values[key])
    assert type(back["f8"]) is np.float64 and back["f8"] == 1.25
    assert type(back["i8"]) is np.int64 and back["i8"] == -3
    np.testing.assert_array_equal(back["nested"][0]["q"], values["nested"][0]["q"])
    assert back["nested"][1] == (1, "two", None)


def test_written_log_names_only_numpy1_modules_and_reads_back(tmp_path):
    frames = build_log_frames("log_a", 5)
    path = tmp_path / "log_a.pkl"
    write_log(path, frames)
    data = path.read_bytes()
    assert _numpy1_problems(data) == []
    assert data[:2] == b"\x80\x04"  # protocol 4
    back = read_log(path)
    assert len(back) == len(frames)
    for ours, theirs in zip(back, frames):
        assert ours["token"] == theirs["token"]
        np.testing.assert_array_equal(ours["ego2global"], theirs["ego2global"])
        np.testing.assert_array_equal(ours["anns"]["gt_boxes"][:, :6], theirs["anns"]["gt_boxes"][:, :6])
    # A plain unpickler (what NAVSIM does) reads back exactly what was written.
    plain = pickle.loads(data)
    for ours, theirs in zip(plain, frames):
        np.testing.assert_array_equal(ours["anns"]["gt_boxes"], theirs["anns"]["gt_boxes"])
        np.testing.assert_array_equal(ours["ego_dynamic_state"], theirs["ego_dynamic_state"])


def test_submission_names_navsim_classes_and_numpy1_modules(tmp_path):
    info = SubmissionInfo("team", ["a"], "a@b.org", "inst", "DE")
    sampling = TrajectorySampling(num_poses=8, interval_length=0.5)
    predictions = {"tok1": Trajectory(np.zeros((8, 3), np.float32), sampling)}
    data = dumps_submission(info, predictions)
    assert _numpy1_problems(data) == []
    assert ("navsim.common.dataclasses", "Trajectory") in pickle_globals(data)
    path = write_submission(tmp_path / "sub.pkl", info, predictions, ["tok1"])
    _, back = load_submission(path)
    np.testing.assert_array_equal(back["tok1"].poses, predictions["tok1"].poses)
