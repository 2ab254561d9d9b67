import io
import pickle

import numpy as np
import pytest

from navsim_io.pdm.submission import (SubmissionError, SubmissionInfo, dumps_submission, load_submission,
                                      validate_submission, write_submission)
from navsim_io.scene import Trajectory, TrajectorySampling
from tests.eval_world_fixtures import straight_trajectory

INFO = SubmissionInfo("team", ["Ada Lovelace", "Alan Turing"], "team@example.org", "Uni", "UK")
TOKENS = ["0123456789abcdef", "fedcba9876543210", "00000000000000e1"]


def _predictions():
    return {t: straight_trajectory(2.0 + i) for i, t in enumerate(TOKENS)}


def _globals(data: bytes) -> set[str]:
    """Every module.name a pickle stream refers to (recorded by an unpickler that builds inert stand-ins)."""
    seen = set()

    class Recorder(pickle.Unpickler):
        def find_class(self, module, name):
            seen.add(f"{module}.{name}")
            if module.startswith("numpy"):
                return super().find_class(module, name)
            return type(name, (), {"__setstate__": lambda self, state: self.__dict__.update(state)})

    Recorder(io.BytesIO(data)).load()
    return seen


def test_written_pickle_has_navsim_layout_and_class_paths(tmp_path):
    path = write_submission(tmp_path / "sub.pkl", INFO, _predictions(), TOKENS)
    data = path.read_bytes()
    assert _globals(data) <= {"navsim.common.dataclasses.Trajectory",
                              "nuplan.planning.simulation.trajectory.trajectory_sampling.TrajectorySampling",
                              "numpy.core.multiarray._reconstruct", "numpy.ndarray", "numpy.dtype"}
    assert "navsim.common.dataclasses.Trajectory" in _globals(data)
    info, predictions = load_submission(path)
    assert info == INFO
    assert list(predictions) == TOKENS
    for i, token in enumerate(TOKENS):
        poses = predictions[token].poses
        assert poses.dtype == np.float32 and poses.shape == (8, 3)
        np.testing.assert_allclose(poses, straight_trajectory(2.0 + i).poses, rtol=1e-6)
        assert predictions[token].trajectory_sampling.num_poses == 8


def test_pickle_loads_as_plain_objects_in_a_navsim_like_environment(tmp_path, monkeypatch):
    """Stand-in modules with NAVSIM's paths: the stream must unpickle into them with the right fields."""
    import sys
    import types

    class FakeTrajectory:
        pass

    class FakeSampling:
        pass

    for name, attr, cls in (("navsim.common.dataclasses", "Trajectory", FakeTrajectory),
                            ("nuplan.planning.simulation.trajectory.trajectory_sampling", "TrajectorySampling",
                             FakeSampling)):
        parts = name.split(".")
        for i in range(1, len(parts) + 1):
            monkeypatch.setitem(sys.modules, ".".join(parts[:i]),
                                sys.modules.get(".".join(parts[:i])) or types.ModuleType(".".join(parts[:i])))
        setattr(sys.modules[name], attr, cls)
    payload = pickle.loads(dumps_submission(INFO, _predictions()))
    assert payload["country / region"] == "UK" and payload["authors"] == ["Ada Lovelace", "Alan Turing"]
    assert isinstance(payload["predictions"], list) and len(payload["predictions"]) == 1
    traj = payload["predictions"][0][TOKENS[0]]
    assert isinstance(traj, FakeTrajectory) and isinstance(traj.trajectory_sampling, FakeSampling)
    assert vars(traj.trajectory_sampling) == {"num_poses": 8, "time_horizon": 4.0, "interval_length": 0.5}
    assert traj.poses.shape == (8, 3)


def _bad_trajectory(poses, sampling=TrajectorySampling(time_horizon=4, interval_length=0.5)):
    traj = object.__new__(Trajectory)  # bypass the constructor check, as a buggy agent's object might
    traj.poses, traj.trajectory_sampling = poses, sampling
    return traj


def test_validation_lists_every_problem_and_writes_nothing(tmp_path):
    predictions = _predictions()
    del predictions[TOKENS[1]]
    predictions["not_in_split"] = straight_trajectory(1.0)
    nan_poses = straight_trajectory(1.0).poses.copy()
    nan_poses[3, 1] = np.nan
    predictions[TOKENS[0]] = _bad_trajectory(nan_poses)
    predictions[TOKENS[2]] = Trajectory(np.zeros((10, 3)), TrajectorySampling(num_poses=10, interval_length=0.1))
    info = SubmissionInfo("", [], "no-at-sign", "Uni", "UK")
    with pytest.raises(SubmissionError) as err:
        write_submission(tmp_path / "sub.pkl", info, predictions, TOKENS)
    text = str(err.value)
    for expected in ("'team_name' must be a non-empty string", "'authors'", "'email' 'no-at-sign'",
                     "1 of 3 split tokens have no prediction (first: fedcba9876543210)",
                     "1 predictions are for tokens outside the split (first: not_in_split)",
                     f"token {TOKENS[0]}: poses contain NaN or inf",
                     f"token {TOKENS[2]}: poses have shape (10, 3)", "10 poses at 0.1 s"):
        assert expected in text, expected
    assert not (tmp_path / "sub.pkl").exists()


def test_non_trajectory_prediction_is_rejected():
    predictions = _predictions()
    predictions[TOKENS[0]] = np.zeros((8, 3))
    with pytest.raises(SubmissionError, match="not a Trajectory"):
        validate_submission(INFO, predictions, TOKENS)


def test_loader_refuses_foreign_classes(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("this must never run",))

    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"team_name": Evil()}))
    with pytest.raises(SubmissionError, match="builtins.print"):
        load_submission(path)
    path.write_bytes(pickle.dumps({"team_name": "t"}))
    with pytest.raises(SubmissionError, match="missing keys"):
        load_submission(path)
