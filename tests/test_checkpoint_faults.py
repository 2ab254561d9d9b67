"""Checkpoint faults: every bad file (truncated, empty, not torch, unsafe pickle, another format) and every failed
save (disk full) gives one exception type, CheckpointError, whose message names the file and what to do, never
torch's advice to load with weights_only=False; no code from a checkpoint ever runs; a failed save leaves the
previous checkpoint as it was."""

from __future__ import annotations

import errno
import os
import pickle
from pathlib import Path

import pytest
import torch
from torch import nn
from torch.utils.data import Dataset

from e2e.agents import EgoStatusMLPAgent, agent_from_checkpoint, load_if_given
from e2e.checkpoints import (CHECKPOINT_FORMAT, CHECKPOINT_VERSION, CheckpointError, load_checkpoint, load_weights,
                             save_checkpoint)
from e2e.experiment import Experiment
from e2e.training import fit

REPO = Path(__file__).resolve().parents[1]
MARKER_NAME = "code_ran.txt"  # what the malicious checkpoints would write, if any code from them ran
FORBIDDEN = ("weights_only", "Weights only", "add_safe_globals", "PytorchStreamReader", "miniz")


class _WritesMarker:
    """Unpickling this calls open(marker, 'w'): a file that must never appear."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _agent() -> EgoStatusMLPAgent:
    torch.manual_seed(0)
    return EgoStatusMLPAgent({"hidden_layer_dim": 8})


def _state(model: nn.Module, /, **extra) -> dict:
    return {"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, "agent": model.name(),
            "agent_config": {"agent": model.name(), **model.config}, "model": model.state_dict(), "epoch": 0,
            "step": 1, **extra}


def _good_bytes(tmp_path: Path) -> bytes:
    path = tmp_path / "good.pt"
    save_checkpoint(path, _state(_agent()))
    return path.read_bytes()


# ------------------------------------------------------------------------------------ bad files: what is on disk
# name -> writer(path, good checkpoint bytes, marker path); every one fails in every reader below.

def _write(data: bytes):
    return lambda path, good, marker: path.write_bytes(data)


def _cut(fraction: float):
    return lambda path, good, marker: path.write_bytes(good[: int(len(good) * fraction)])


def _malicious_top(path, good, marker):
    torch.save({"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, "payload": _WritesMarker(marker)},
               path)


def _malicious_in_model(path, good, marker):
    state = _state(_agent())
    state["model"] = {**state["model"], "_mlp.0.weight": _WritesMarker(marker)}
    torch.save(state, path)


def _plain_pickle_with_code(path, good, marker):  # not even torch's format: a bare pickle stream
    path.write_bytes(pickle.dumps({"model": _WritesMarker(marker)}))


def _directory(path, good, marker):
    path.mkdir()


BAD_FILES = {
    # name: (writer, message fragments)
    "empty": (_write(b""), ["is truncated or not a torch checkpoint", "(size 0 bytes)"]),
    "cut_in_half": (_cut(0.5), ["is truncated or not a torch checkpoint", "bytes)"]),
    "last_bytes_missing": (_cut(0.98), ["is truncated or not a torch checkpoint"]),
    "first_ten_bytes": (lambda p, g, m: p.write_bytes(g[:10]), ["is truncated or not a torch checkpoint",
                                                                 "(size 10 bytes)"]),
    "text_file": (_write(b"these are not the weights\n"), ["is truncated or not a torch checkpoint"]),
    "zeros": (_write(bytes(4096)), ["is truncated or not a torch checkpoint", "(size 4096 bytes)"]),
    "malicious_reduce": (_malicious_top, ["contains objects other than tensors and plain containers",
                                          "refused for safety", "(it references io.open)"]),
    "malicious_reduce_in_weights": (_malicious_in_model, ["contains objects other than tensors", "refused for safety"]),
    "plain_pickle_with_code": (_plain_pickle_with_code, ["refused for safety"]),
    "missing": (lambda p, g, m: None, ["checkpoint not found"]),
    "a_directory": (_directory, ["is not a file"]),
}


def _reader_load_checkpoint(path):
    load_checkpoint(path)


def _reader_load_weights(path):
    load_weights(_agent(), path)


def _reader_load_if_given(path):  # an agent's initialize() with checkpoint_path set (NAVSIM-style loading)
    load_if_given(_agent(), str(path))


def _reader_agent_initialize(path):
    EgoStatusMLPAgent({"hidden_layer_dim": 8, "checkpoint_path": str(path)}).initialize()


def _reader_agent_from_checkpoint(path):
    agent_from_checkpoint(path)


READERS = {
    "load_checkpoint": (_reader_load_checkpoint, None),
    "load_weights": (_reader_load_weights, "train.init_checkpoint: "),
    "load_if_given": (_reader_load_if_given, "checkpoint_path: "),
    "agent.initialize": (_reader_agent_initialize, "checkpoint_path: "),
    "agent_from_checkpoint": (_reader_agent_from_checkpoint, None),
}


@pytest.mark.parametrize("reader", sorted(READERS))
@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_checkpoint_file_is_a_checkpoint_error_naming_it(tmp_path, case, reader):
    write, fragments = BAD_FILES[case]
    read, key_prefix = READERS[reader]
    good = _good_bytes(tmp_path)
    marker = tmp_path / MARKER_NAME
    path = tmp_path / "bad.pt"
    write(path, good, marker)
    with pytest.raises(CheckpointError) as info:
        read(path)
    message = str(info.value)
    assert str(path) in message
    for fragment in fragments:
        assert fragment in message, message
    for forbidden in FORBIDDEN:
        assert forbidden not in message, message
    if key_prefix:
        assert message.startswith(key_prefix), message
    error = info.value  # torch's own error (and its advice) is not chained into the traceback either
    assert error.__cause__ is None and (error.__context__ is None or error.__suppress_context__)
    assert not marker.exists(), "code from the checkpoint ran"


def test_every_cut_and_damage_of_a_real_checkpoint_is_a_checkpoint_error(tmp_path):
    """Not a table: every 61st cut point of a real checkpoint, and bytes overwritten at many places; each either
    still loads (damage inside tensor data, which torch does not checksum) or is a CheckpointError."""
    good = _good_bytes(tmp_path)
    path = tmp_path / "damaged.pt"
    variants = [good[:n] for n in range(0, len(good), 61)]
    for offset in range(0, len(good), max(1, len(good) // 150)):
        damaged = bytearray(good)
        damaged[offset:offset + 3] = b"\xff\x00\x85"
        variants.append(bytes(damaged))
    refused = 0
    for data in variants:
        path.write_bytes(data)
        try:
            load_checkpoint(path)
        except CheckpointError as exc:
            refused += 1
            assert str(path) in str(exc) and not any(f in str(exc) for f in FORBIDDEN), str(exc)
    assert refused > len(variants) // 2


# -------------------------------------------------------------------------- files that are torch but not ours

def _ours_without(key):
    def write(path):
        state = _state(_agent())
        del state[key]
        save_checkpoint(path, state)
    return write


NOT_OURS = {
    "other_format": (lambda p: save_checkpoint(p, {"format": "other", "model": {}}), "not a demo-e2e-checkpoint file"),
    "bare_tensor": (lambda p: torch.save(torch.zeros(3), p), "not a demo-e2e-checkpoint file"),
    "future_version": (lambda p: save_checkpoint(p, _state(_agent(), format_version=99)),
                       "format_version 99 is not supported"),
    "no_model": (_ours_without("model"), "without model weights"),
    "model_not_a_dict": (lambda p: save_checkpoint(p, _state(_agent(), model=[1, 2])), "without model weights"),
    "unregistered_agent": (lambda p: save_checkpoint(p, _state(_agent(), agent="nobody",
                                                              agent_config={"agent": "nobody"})),
                           "agent 'nobody' is not registered"),
}


@pytest.mark.parametrize("case", sorted(NOT_OURS))
def test_torch_file_of_another_format_is_a_checkpoint_error(tmp_path, case):
    write, fragment = NOT_OURS[case]
    path = tmp_path / "other.pt"
    write(path)
    with pytest.raises(CheckpointError, match=fragment) as info:
        agent_from_checkpoint(path)
    assert str(path) in str(info.value)


def test_weights_that_do_not_fit_are_a_checkpoint_error(tmp_path):
    path = tmp_path / "wide.pt"
    save_checkpoint(path, _state(EgoStatusMLPAgent({"hidden_layer_dim": 16})))
    with pytest.raises(CheckpointError, match="1[0-9]* missing|wrong-shaped") as info:
        load_if_given(_agent(), str(path))
    assert "init_checkpoint_strict" not in str(info.value)  # that hint is for train.init_checkpoint only
    with pytest.raises(CheckpointError, match="init_checkpoint_strict=false"):
        load_weights(_agent(), path)


def test_damaged_last_pt_says_how_to_recover(tmp_path):
    path = tmp_path / "checkpoints" / "last.pt"
    save_checkpoint(path, _state(_agent()))
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    assert "(size 100 bytes)" in str(info.value) and "best.pt" in str(info.value)
    other = tmp_path / "export.pt"
    other.write_bytes(b"")
    with pytest.raises(CheckpointError, match=r"retrain, or resume .*last\.pt"):
        load_checkpoint(other)


def test_eval_cli_reports_a_bad_checkpoint_as_a_usage_error(tmp_path):
    from e2e.agent_factory import make_agent
    from navsim_io.config import ConfigError

    bad = tmp_path / "bad.pt"
    bad.write_bytes(_good_bytes(tmp_path)[:-40])
    with pytest.raises(ConfigError, match="is truncated or not a torch checkpoint"):
        make_agent("ego_mlp", str(bad))


# ----------------------------------------------------------------------------------------- saving: disk full

def _enospc_after_some_bytes(obj, handle, *args, **kwargs):  # a partial write, then the disk is full
    handle.write(b"PK\x03\x04" + bytes(100))
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def _torch_enforce_fail(obj, handle, *args, **kwargs):  # what torch itself raises when its writer comes up short
    handle.write(b"PK\x03\x04")
    raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 64 vs 0")


def _fsync_enospc(fd):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def _replace_quota(src, dst):
    raise OSError(errno.EDQUOT, os.strerror(errno.EDQUOT))


SAVE_FAULTS = {
    # name: (object, attribute, replacement, message fragments)
    "write_enospc": (torch, "save", _enospc_after_some_bytes, ["disk full (No space left on device)"]),
    "torch_enforce_fail": (torch, "save", _torch_enforce_fail, ["disk full?", "unexpected pos"]),
    "fsync_enospc": (os, "fsync", _fsync_enospc, ["disk full (No space left on device)"]),
    "replace_quota": (os, "replace", _replace_quota, ["disk full?", "quota"]),
}


@pytest.mark.parametrize("case", sorted(SAVE_FAULTS))
def test_failed_save_keeps_the_previous_checkpoint(tmp_path, monkeypatch, case):
    target, attribute, replacement, fragments = SAVE_FAULTS[case]
    path = tmp_path / "checkpoints" / "last.pt"
    previous = _state(_agent(), epoch=3)
    save_checkpoint(path, previous)
    before = path.read_bytes()
    monkeypatch.setattr(target, attribute, replacement)
    with pytest.raises(CheckpointError) as info:
        save_checkpoint(path, _state(_agent(), epoch=4))
    monkeypatch.undo()
    message = str(info.value)
    assert message.startswith(f"could not write checkpoint {path}: disk full"), message
    for fragment in fragments:
        assert fragment in message, message
    assert "previous checkpoint there is unchanged" in message
    assert path.read_bytes() == before and load_checkpoint(path)["epoch"] == 3
    assert sorted(p.name for p in path.parent.iterdir()) == ["last.pt"]  # no temporary file left behind


def test_failed_first_save_writes_nothing(tmp_path, monkeypatch):
    path = tmp_path / "best.pt"
    monkeypatch.setattr(torch, "save", _enospc_after_some_bytes)
    with pytest.raises(CheckpointError, match="nothing was written there"):
        save_checkpoint(path, _state(_agent()))
    assert list(tmp_path.iterdir()) == []


def test_interrupted_save_is_not_swallowed(tmp_path, monkeypatch):
    def interrupted(obj, handle, *args, **kwargs):
        raise KeyboardInterrupt

    path = tmp_path / "last.pt"
    monkeypatch.setattr(torch, "save", interrupted)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, _state(_agent()))
    assert list(tmp_path.iterdir()) == []


# -------------------------------------------------------------------------------- through the training loop

class _Pairs(Dataset):
    def __init__(self, n: int = 8):
        g = torch.Generator().manual_seed(0)
        self.x = torch.randn(n, 8, generator=g)

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        return {"ego_status": self.x[i]}, {"trajectory": torch.zeros(8, 3)}


def _config(**train):
    base = {"epochs": 1, "batch_size": 4, "seed": 0, "device": "cpu", "threads": 1, "log_every": 1,
            "resume": "auto"}
    return {"agent": {"agent": "ego_mlp", "hidden_layer_dim": 8}, "train": {**base, **train}}


def test_fit_disk_full_then_resume_from_the_intact_last_pt(tmp_path, monkeypatch):
    exp = Experiment(tmp_path / "run")
    fit(_agent(), _Pairs(), None, exp, _config(epochs=1))
    before = exp.last_checkpoint.read_bytes()
    monkeypatch.setattr(torch, "save", _enospc_after_some_bytes)
    with pytest.raises(CheckpointError, match="could not write checkpoint .*last.pt: disk full"):
        fit(_agent(), _Pairs(), None, exp, _config(epochs=2))
    monkeypatch.undo()
    assert exp.last_checkpoint.read_bytes() == before
    result = fit(_agent(), _Pairs(), None, exp, _config(epochs=2))
    assert result.resumed_from_epoch == 1 and load_checkpoint(exp.last_checkpoint)["epoch"] == 1


def test_fit_refuses_a_truncated_last_pt_with_the_recovery_hint(tmp_path):
    exp = Experiment(tmp_path / "run")
    fit(_agent(), _Pairs(), None, exp, _config(epochs=1))
    exp.last_checkpoint.write_bytes(exp.last_checkpoint.read_bytes()[:-64])
    with pytest.raises(CheckpointError, match=r"last\.pt is truncated or not a torch checkpoint .*delete it"):
        fit(_agent(), _Pairs(), None, exp, _config(epochs=2))
