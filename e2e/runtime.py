"""Where training runs and how its randomness is fixed: the device (`resolve_device`), torchrun's process group
(`dist_info`, `setup_distributed`, `init_runtime`), mixed precision (`amp_dtype`), deterministic kernels, seeding
(`derived_seed`, `seed_everything`, the DataLoader worker seed) and the exact validation shard of each DDP rank."""

from __future__ import annotations

import os
import random
from dataclasses import dataclass
from typing import Any, Iterator, Mapping

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import Sampler

from navsim_io.config import ConfigError


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def dist_info() -> DistInfo:
    """Rank / world size from torchrun's environment variables (single process when unset)."""
    return DistInfo(int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)),
                    int(os.environ.get("LOCAL_RANK", 0)))


def resolve_device(name: str = "auto", info: DistInfo | None = None) -> torch.device:
    """The one place that maps `device=auto|cpu|cuda|cuda:N` (and the DDP local rank) to a torch.device."""
    info = info or dist_info()
    name = str(name).lower()
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise RuntimeError(f"device={name} requested but torch.cuda.is_available() is False")
        if name == "cuda":
            name = f"cuda:{info.local_rank}"  # torchrun's LOCAL_RANK; 0 for a single process
        device = torch.device(name)
        torch.cuda.set_device(device)
        return device
    if name != "cpu":
        raise ConfigError(f"device must be auto, cpu, cuda or cuda:N, got '{name}'")
    return torch.device("cpu")


def setup_distributed(device: torch.device) -> DistInfo:
    """Join torchrun's process group (nccl on CUDA, gloo on CPU); a no-op for a single process."""
    info = dist_info()
    if info.enabled and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return info


def init_runtime(cfg: Mapping[str, Any]) -> tuple[torch.device, DistInfo]:
    """Determinism, device, process group and thread count from a resolved `train:` section (idempotent)."""
    configure_determinism(cfg["deterministic"])  # before CUDA initialises (cuBLAS workspace)
    device = resolve_device(cfg["device"], dist_info())
    info = setup_distributed(device)
    if cfg["threads"]:
        torch.set_num_threads(int(cfg["threads"]))
    return device, info


def amp_name(dtype: torch.dtype | None) -> str:
    """How a run records its precision ('bfloat16', 'float16', 'off'; checkpoint metadata, benchmarks)."""
    return str(dtype).replace("torch.", "") if dtype else "off"


def amp_dtype(amp: Any, device: torch.device) -> torch.dtype | None:
    """Autocast dtype for `train.amp` on this device; None = full precision (always on CPU)."""
    if device.type != "cuda" or amp in ("off", False, None):
        return None
    if amp == "auto":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return {"bf16": torch.bfloat16, "fp16": torch.float16}[amp]


def configure_determinism(enabled: bool) -> None:
    """Deterministic kernels where PyTorch has them (warn-only: e.g. grid_sample backward on CUDA has none)."""
    if enabled:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # needed by deterministic cuBLAS
    torch.use_deterministic_algorithms(enabled, warn_only=True)
    torch.backends.cudnn.deterministic = enabled
    torch.backends.cudnn.benchmark = not enabled


def to_device(batch: Any, device: torch.device) -> Any:
    """Move nested dicts/lists/tuples of tensors to `device`."""
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=device.type == "cuda")
    if isinstance(batch, Mapping):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(to_device(v, device) for v in batch)
    return batch


# ---------------------------------------------------------------------------------------------------- seeding


def derived_seed(*parts: int) -> int:
    """A well-mixed 63-bit seed from integers (so (seed, epoch, rank) streams never overlap)."""
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1, np.uint64)[0] >> np.uint64(1))


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch (all devices)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def worker_init(worker_id: int) -> None:
    """DataLoader workers: numpy / random from the worker's torch seed (itself derived from the loader generator)."""
    seed = torch.initial_seed()
    np.random.seed(seed % 2**32)
    random.seed(seed)


class ShardSampler(Sampler[int]):
    """Validation indices `rank::world_size`, unshuffled and unpadded, so summed losses are exact under DDP."""

    def __init__(self, length: int, info: DistInfo):
        self.indices = list(range(info.rank, length, info.world_size))

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)
