"""Checkpoint files: our format (`save_checkpoint` / `load_checkpoint`), weights from any of the formats agents
start from (`load_weights`: ours, NAVSIM's Lightning .ckpt, bare state dicts), and `CheckpointError`, which names
the file and what to do for every problem (missing, truncated, unsafe, mismatching, a failed save).

Every load uses `weights_only=True`: no code from a file runs. Saves are atomic and fsynced.
"""

from __future__ import annotations

import errno
import pickle
import re
from pathlib import Path
from typing import Any, Mapping

import torch
from torch import nn

from navsim_io.fileio import atomic_write

CHECKPOINT_FORMAT = "demo-e2e-checkpoint"
CHECKPOINT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or written: missing, truncated, not ours, unsafe, or a failed save. The
    message names the file and what to do about it."""


def _damaged_hint(path: Path) -> str:
    if path.name == "last.pt":
        return ("the run's resume point itself is damaged: delete it and rerun to retrain from scratch, or replace it "
                "with a good copy (best.pt or an epoch_NNN.pt of the same run) to resume from there")
    return ("re-create it: retrain, or resume the run that wrote it from its checkpoints/last.pt "
            "(train.resume=true), or copy it again if it was transferred")


def _torch_load(path: str | Path, map_location: str | torch.device = "cpu", key: str | None = None) -> Any:
    """torch.load(weights_only=True) with every failure turned into a CheckpointError naming `path`.

    `key` (optional) is the config key that named the file (e.g. train.init_checkpoint), prefixed to the messages.
    No code from the file runs: the weights-only unpickler refuses anything but tensors and plain containers.
    """
    path = Path(path)
    where = f"{key}: " if key else ""
    if not path.exists():
        raise CheckpointError(f"{where}checkpoint not found: {path}")
    if not path.is_file():
        raise CheckpointError(f"{where}checkpoint {path} is not a file")
    try:
        with open(path, "rb"):
            pass
    except OSError as exc:  # permissions and the like: the file is there but cannot be opened
        raise CheckpointError(f"{where}could not read checkpoint {path}: {exc.strerror or exc}") from None
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        if "Weights only load failed" not in str(exc):
            raise CheckpointError(_damaged_message(path, key)) from None
        found = re.search(r"GLOBAL (\S+)", str(exc))
        what = f" (it references {found.group(1)})" if found else ""
        raise CheckpointError(f"{where}checkpoint {path} contains objects other than tensors and plain containers"
                              f"{what} and was refused for safety; nothing from it was run. Use a checkpoint "
                              f"saved as plain state dicts (as e2e.checkpoints writes them)") from None
    except RuntimeError as exc:
        text = str(exc)
        if "device" in text.lower() and "weights_only" not in text:  # e.g. CUDA tensors on a CPU-only machine
            raise CheckpointError(f"{where}could not load checkpoint {path}: {text.splitlines()[0]}") from None
        raise CheckpointError(_damaged_message(path, key)) from None
    except Exception:  # a damaged file breaks torch's reader in many ways: EOFError, KeyError, IndexError,
        # UnicodeDecodeError, ValueError, OSError (seek past the end), besides miniz's RuntimeErrors
        raise CheckpointError(_damaged_message(path, key)) from None


def _damaged_message(path: Path, key: str | None) -> str:
    try:
        size = path.stat().st_size
    except OSError:
        size = "?"
    where = f"{key}: " if key else ""
    return (f"{where}checkpoint {path} is truncated or not a torch checkpoint (size {size} bytes); "
            f"{_damaged_hint(path)}")


def save_checkpoint(path: str | Path, state: Mapping[str, Any]) -> None:
    """torch.save, atomically and fsynced: readers never see a partial checkpoint, and a failed save (disk full)
    leaves the previous file at `path` as it was and raises CheckpointError."""
    path = Path(path)
    try:
        atomic_write(path, lambda handle: torch.save(dict(state), handle), fsync=True)
    except (OSError, RuntimeError) as exc:
        full = isinstance(exc, OSError) and exc.errno == errno.ENOSPC
        reason = "disk full" if full else "disk full?"
        detail = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc).splitlines()[0].strip()
        kept = "the previous checkpoint there is unchanged" if path.is_file() else "nothing was written there"
        raise CheckpointError(f"could not write checkpoint {path}: {reason} ({detail}); {kept}. Free space (or "
                              f"choose another exp_root) and rerun to resume from the last complete "
                              f"checkpoint") from None


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu",
                    key: str | None = None) -> dict[str, Any]:
    """Load one of our checkpoints with weights_only=True (no code from the file runs) and check its format.

    Every problem (missing, truncated, unsafe, another format) raises CheckpointError naming the file."""
    path = Path(path)
    state = _torch_load(path, map_location, key)
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a {CHECKPOINT_FORMAT} file (field 'format' is "
                              f"{state.get('format') if isinstance(state, dict) else type(state).__name__!r})")
    if state.get("format_version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format_version {state.get('format_version')} is not supported "
                              f"(this code reads {CHECKPOINT_VERSION})")
    if not isinstance(state.get("model"), Mapping):
        raise CheckpointError(f"{path}: {CHECKPOINT_FORMAT} file without model weights (no 'model' state dict)")
    return state


def extract_state_dict(state: Any, source: str = "checkpoint") -> dict[str, torch.Tensor]:
    """Model weights from our checkpoint ('model'), a Lightning/NAVSIM .ckpt ('state_dict', 'agent.' prefix
    stripped) or a bare state dict."""
    if isinstance(state, Mapping) and state.get("format") == CHECKPOINT_FORMAT:
        if not isinstance(state.get("model"), Mapping):
            raise CheckpointError(f"{source}: {CHECKPOINT_FORMAT} file without model weights (no 'model' state dict)")
        return dict(state["model"])
    if isinstance(state, Mapping) and isinstance(state.get("state_dict"), Mapping):
        weights = state["state_dict"]
        return {k[len("agent."):] if k.startswith("agent.") else k: v for k, v in weights.items()}
    if isinstance(state, Mapping) and state and all(isinstance(v, torch.Tensor) for v in state.values()):
        return dict(state)
    raise CheckpointError(f"{source}: holds no model weights (expected keys 'model' or 'state_dict', or a state "
                          f"dict)")


def load_weights(model: nn.Module, path: str | Path, strict: bool = True, key: str = "train.init_checkpoint",
                 strict_hint: str | None = "set train.init_checkpoint_strict=false to load the matching part",
                 ) -> tuple[list[str], list[str]]:
    """Load local pretrained weights into `model` (weights_only=True); never silently loads nothing.

    Returns (missing, unexpected) key lists. With `strict`, any mismatch is an error listing the keys; without it,
    mismatching keys (including shape mismatches) are skipped and reported, but zero matching keys is still an
    error (a failure seen in public NAVSIM agents: a checkpoint that was never actually loaded). `key` (the config
    key naming the file) and `strict_hint` (how to load a partial match) go into the CheckpointError messages.
    """
    path = Path(path)
    weights = extract_state_dict(_torch_load(path, "cpu", key), str(path))
    own = model.state_dict()
    shape_mismatch = [k for k, v in weights.items() if k in own and tuple(own[k].shape) != tuple(v.shape)]
    usable = {k: v for k, v in weights.items() if k in own and k not in shape_mismatch}
    missing = sorted(set(own) - set(usable))
    unexpected = sorted(set(weights) - set(own)) + sorted(shape_mismatch)
    if strict and (missing or unexpected):
        raise CheckpointError(f"{path}: weights do not match the model: {len(missing)} missing "
                              f"{missing[:8]}, {len(unexpected)} unexpected or wrong-shaped {unexpected[:8]}"
                              + (f" ({strict_hint})" if strict_hint else ""))
    if not usable:
        raise CheckpointError(f"{path}: no parameter name/shape matches the model; nothing would be loaded")
    model.load_state_dict(usable, strict=False)
    return missing, unexpected


def load_model_state(model: nn.Module, state: Mapping[str, Any], path: str | Path, key: str = "model") -> None:
    """Strictly load a checkpoint's model weights (``key``: ``model``, the deployed weights, or ``train_model``, the
    trained ones where they differ by a weight average); a mismatch names the file and the commit that wrote it."""
    if key not in state:
        raise CheckpointError(f"{path}: has no {key!r} weights (keys: {sorted(state)})")
    try:
        model.load_state_dict(state[key])
    except RuntimeError as exc:
        commit = (state.get("metadata") or {}).get("git_commit")
        raise CheckpointError(f"{path}: its weights do not fit {type(model).__name__} as built now (the code or "
                              f"the config changed since git commit {commit} wrote it): {exc}") from None
