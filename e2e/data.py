"""Feature/target cache on disk and the Datasets that read it (NAVSIM's dataset.py, in a safe file format).

Layout: `<cache_path>/<log_name>/<token>/<builder unique name>.<settings hash>.safetensors`, one file per builder
as NAVSIM (which writes gzip pickles; we write safetensors, which cannot run code on load), named by a hash of the
builder's settings (`cache_key()`) that the file also records: a changed builder config writes its own files next
to the old ones, so two experiments with different settings can share one cache, even at the same time, without
rebuilding each other's entries; a file whose recorded hash disagrees with its name is refused by the readers.
Tensors are stored narrowed when that is lossless (camera pixels k/255 as uint8, labels as uint8) so the cache is
~4x smaller and reads faster; readers restore the exact original dtype and values.
"""

from __future__ import annotations

import hashlib
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import torch
from torch.utils.data import DataLoader
from safetensors import SafetensorError, safe_open
from safetensors.torch import save
from tqdm import tqdm

from e2e.features import AbstractFeatureBuilder, AbstractTargetBuilder
from e2e.runtime import to_device
from navsim_io.dataset import dataset_id
from navsim_io.fileio import atomic_write_bytes
from navsim_io.parallel import pool_context
from navsim_io.paths import DatasetPaths

CACHE_FORMAT_VERSION = "1"
SUFFIX = ".safetensors"


class FeatureCacheError(RuntimeError):
    """A cache entry that is missing, stale (built with other settings) or unreadable; names token and file."""


def builder_hash(builder: AbstractFeatureBuilder | AbstractTargetBuilder) -> str:
    """Stable hash of a builder's name, settings and the cache format."""
    payload = {"format": CACHE_FORMAT_VERSION, "builder": builder.get_unique_name(), "class": type(builder).__name__,
               "config": builder.cache_key()}
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]


# ------------------------------------------------------------------------------------------------- tensor codec
def _encode(tensors: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Narrow dtypes where exactly invertible; returns (stored tensors, {key: "codec:original dtype"})."""
    stored, codecs = {}, {}
    for key, value in tensors.items():
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"builder output '{key}' is a {type(value).__name__}, not a tensor")
        value = value.detach().cpu().contiguous()
        codec = "raw"
        if value.dtype == torch.float32 and value.numel():
            as_u8 = torch.round(value * 255.0).clamp(0, 255).to(torch.uint8)
            if torch.equal(as_u8.float() / 255.0, value):
                value, codec = as_u8, "div255"
        elif value.dtype in (torch.int64, torch.int32) and value.numel():
            if int(value.min()) >= 0 and int(value.max()) <= 255:
                value, codec = value.to(torch.uint8), "int"
        stored[key] = value
        codecs[key] = f"{codec}:{str(tensors[key].dtype).removeprefix('torch.')}"
    return stored, codecs


def _decode(value: torch.Tensor, codec: str) -> torch.Tensor:
    kind, dtype = codec.split(":")
    if kind == "div255":
        return value.float() / 255.0
    if kind == "int":
        return value.to(getattr(torch, dtype))
    return value


def write_entry(path: Path, tensors: dict[str, torch.Tensor], digest: str) -> None:
    """Write one builder's tensors atomically (temporary file + rename)."""
    stored, codecs = _encode(tensors)
    atomic_write_bytes(path, save(stored, metadata={"builder_hash": digest, "codecs": json.dumps(codecs)}))


def entry_hash(path: Path) -> str | None:
    """The builder hash recorded in a cache file, or None if it is missing or unreadable."""
    try:
        with safe_open(str(path), framework="pt") as handle:
            return (handle.metadata() or {}).get("builder_hash")
    except (OSError, ValueError, RuntimeError, SafetensorError):
        return None


def read_entry(path: Path, digest: str) -> dict[str, torch.Tensor]:
    """Read one builder's tensors; a missing, stale or corrupt file is a FeatureCacheError naming it."""
    try:
        with safe_open(str(path), framework="pt") as handle:
            metadata = handle.metadata() or {}
            if metadata.get("builder_hash") != digest:
                raise FeatureCacheError(f"{path}: stale cache entry (built with builder hash "
                                        f"{metadata.get('builder_hash')}, current {digest}); rebuild the cache")
            codecs = json.loads(metadata["codecs"])
            return {k: _decode(handle.get_tensor(k), codecs[k]) for k in handle.keys()}
    except FeatureCacheError:
        raise
    except FileNotFoundError:
        raise FeatureCacheError(f"{path}: cache entry missing; build the cache first") from None
    except (OSError, ValueError, RuntimeError, KeyError, SafetensorError) as exc:
        raise FeatureCacheError(f"{path}: unreadable cache entry ({exc}); delete it and rebuild") from None


def feature_cache_root(paths: DatasetPaths) -> Path:
    """Default training feature cache of a dataset (the builders' settings key entries inside it)."""
    return paths.exp_root / "training_cache" / dataset_id(paths.data_root)


# ---------------------------------------------------------------------------------------------------- building
def _builders(feature_builders, target_builders) -> list:
    builders = list(feature_builders) + list(target_builders)
    names = [b.get_unique_name() for b in builders]
    if len(set(names)) != len(names):
        raise ValueError(f"builders must have distinct unique names, got {names}")
    return builders


def entry_dir(cache_path: Path, log_name: str, token: str) -> Path:
    return Path(cache_path) / log_name / token


def entry_file(directory: Path, name: str, digest: str) -> Path:
    """The file of one builder (unique name, settings hash) in a token's entry directory."""
    return Path(directory) / f"{name}.{digest}{SUFFIX}"


def is_cached(directory: Path, builders: Sequence, digests: Sequence[str]) -> bool:
    """All builder files of a token present and built with the current settings."""
    return all(entry_hash(entry_file(directory, b.get_unique_name(), d)) == d for b, d in zip(builders, digests))


def compute_entry(scene_loader, token: str, feature_builders, target_builders) -> dict[str, dict[str, torch.Tensor]]:
    """{builder name: tensors} of one token, as NAVSIM: features from scene.get_agent_input(), targets from scene."""
    try:
        scene = scene_loader.get_scene_from_token(token)
        agent_input = scene.get_agent_input()
        out = {b.get_unique_name(): b.compute_features(agent_input) for b in feature_builders}
        out.update({b.get_unique_name(): b.compute_targets(scene) for b in target_builders})
        return out
    except FeatureCacheError:
        raise
    except Exception as exc:  # noqa: BLE001 - re-raised with the token that failed
        raise FeatureCacheError(f"token {token}: feature/target computation failed: "
                                f"{type(exc).__name__}: {exc}") from exc


def _cache_tokens(scene_loader, tokens_with_logs, feature_builders, target_builders, cache_path, force) -> int:
    builders = _builders(feature_builders, target_builders)
    digests = [builder_hash(b) for b in builders]
    written = 0
    for log_name, token in tokens_with_logs:
        directory = entry_dir(cache_path, log_name, token)
        if not force and is_cached(directory, builders, digests):
            continue
        computed = compute_entry(scene_loader, token, feature_builders, target_builders)
        for builder, digest in zip(builders, digests):
            write_entry(entry_file(directory, builder.get_unique_name(), digest), computed[builder.get_unique_name()],
                        digest)
        written += 1
    return written


_WORKER_STATE: dict = {}


def _worker_run(chunk) -> int:
    torch.set_num_threads(1)
    s = _WORKER_STATE
    return _cache_tokens(s["loader"], chunk, s["features"], s["targets"], s["cache_path"], s["force"])


def _chunks(items: list, size: int) -> Iterable[list]:
    for start in range(0, len(items), size):
        yield items[start: start + size]


def build_feature_cache(scene_loader, feature_builders, target_builders, cache_path, workers: int = 1,
                        force: bool = False, progress: bool = True, chunk_size: int = 8) -> dict[str, int]:
    """Compute and write every missing or stale token of `scene_loader`; returns {"tokens", "written", "reused"}.

    `workers` > 1 uses a fork-based process pool (each worker inherits the loader, so logs are read once).
    """
    cache_path = Path(cache_path)
    cache_path.mkdir(parents=True, exist_ok=True)
    items = [(log, token) for log, tokens in scene_loader.get_tokens_list_per_log().items() for token in tokens]
    bar = tqdm(total=len(items), desc="feature cache", unit="token", disable=not progress)
    written = 0
    if workers <= 1 or len(items) <= chunk_size:
        for chunk in _chunks(items, chunk_size):
            written += _cache_tokens(scene_loader, chunk, feature_builders, target_builders, cache_path, force)
            bar.update(len(chunk))
    else:
        _WORKER_STATE.update(loader=scene_loader, features=list(feature_builders), targets=list(target_builders),
                             cache_path=cache_path, force=force)
        try:
            context = pool_context(inherit=True)  # the workers read the loader from _WORKER_STATE
            chunks = list(_chunks(items, chunk_size))
            with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
                for chunk, count in zip(chunks, pool.map(_worker_run, chunks)):
                    written += count
                    bar.update(len(chunk))
        finally:
            _WORKER_STATE.clear()
    bar.close()
    return {"tokens": len(items), "written": written, "reused": len(items) - written}


# ---------------------------------------------------------------------------------------------------- datasets
class _CacheReader(torch.utils.data.Dataset):
    """Reads (features, targets) of listed (log_name, token) entries from the cache."""

    def __init__(self, cache_path, feature_builders, target_builders, entries: list[tuple[str, str]]):
        self._cache_path = Path(cache_path)
        self._features = [(b.get_unique_name(), builder_hash(b)) for b in feature_builders]
        self._targets = [(b.get_unique_name(), builder_hash(b)) for b in target_builders]
        _builders(feature_builders, target_builders)
        self._entries = entries

    @property
    def tokens(self) -> list[str]:
        return [token for _, token in self._entries]

    def __len__(self) -> int:
        return len(self._entries)

    def _read(self, directory: Path, builders) -> dict[str, torch.Tensor]:
        out: dict[str, torch.Tensor] = {}
        for name, digest in builders:
            out.update(read_entry(entry_file(directory, name, digest), digest))
        return out

    def __getitem__(self, index: int) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        log_name, token = self._entries[index]
        directory = entry_dir(self._cache_path, log_name, token)
        return self._read(directory, self._features), self._read(directory, self._targets)


class Dataset(_CacheReader):
    """NAVSIM's Dataset: caches the scene loader's missing tokens on construction, then reads the cache.

    Without `cache_path`, features and targets are computed on the fly from the loader (slow; for debugging).
    """

    def __init__(self, scene_loader, feature_builders, target_builders, cache_path=None,
                 force_cache_computation: bool = False, workers: int = 1, progress: bool = True):
        self._scene_loader = scene_loader
        self._feature_builders = list(feature_builders)
        self._target_builders = list(target_builders)
        entries = [(log, t) for log, tokens in scene_loader.get_tokens_list_per_log().items() for t in tokens]
        super().__init__(cache_path or ".", feature_builders, target_builders, entries)
        self._on_the_fly = cache_path is None
        if not self._on_the_fly:
            build_feature_cache(scene_loader, feature_builders, target_builders, cache_path, workers=workers,
                                force=force_cache_computation, progress=progress)

    def __getitem__(self, index: int):
        if not self._on_the_fly:
            return super().__getitem__(index)
        computed = compute_entry(self._scene_loader, self._entries[index][1], self._feature_builders,
                                 self._target_builders)
        features = {k: v for b in self._feature_builders for k, v in computed[b.get_unique_name()].items()}
        targets = {k: v for b in self._target_builders for k, v in computed[b.get_unique_name()].items()}
        return features, targets


class CacheOnlyDataset(_CacheReader):
    """NAVSIM's CacheOnlyDataset: reads an existing cache without logs or sensors.

    Keeps tokens whose every builder file is present and current; `log_names` / `tokens` restrict the selection.
    With `strict`, a token present for some builders but missing or stale for others is an error (a half-built or
    outdated cache) instead of being skipped.
    """

    def __init__(self, cache_path, feature_builders, target_builders, log_names: Sequence[str] | None = None,
                 tokens: Sequence[str] | None = None, strict: bool = True):
        cache_path = Path(cache_path)
        if not cache_path.is_dir():
            raise FeatureCacheError(f"{cache_path}: feature cache directory does not exist")
        builders = _builders(feature_builders, target_builders)
        digests = [builder_hash(b) for b in builders]
        wanted_logs = None if log_names is None else set(log_names)
        wanted_tokens = None if tokens is None else set(tokens)
        entries, bad = [], []
        for log_dir in sorted(p for p in cache_path.iterdir() if p.is_dir()):
            if wanted_logs is not None and log_dir.name not in wanted_logs:
                continue
            for token_dir in sorted(p for p in log_dir.iterdir() if p.is_dir()):
                if wanted_tokens is not None and token_dir.name not in wanted_tokens:
                    continue
                if is_cached(token_dir, builders, digests):
                    entries.append((log_dir.name, token_dir.name))
                else:
                    bad.append(str(token_dir))
        if strict and bad:
            raise FeatureCacheError(f"{cache_path}: {len(bad)} cache entries are incomplete or stale for builders "
                                    f"{[b.get_unique_name() for b in builders]} (first: {bad[0]}); rebuild the cache")
        if wanted_tokens is not None:
            missing = wanted_tokens - {t for _, t in entries}
            if missing and strict:
                raise FeatureCacheError(f"{cache_path}: {len(missing)} requested tokens are not cached "
                                        f"(e.g. {sorted(missing)[0]})")
        super().__init__(cache_path, feature_builders, target_builders, entries)


def collate(batch: Sequence[tuple[dict, dict]]) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """Stack samples' feature and target dicts key by key; mismatched keys or shapes are a clear error."""
    if not batch:
        raise ValueError("collate: empty batch")

    def stack(dicts: list[dict], what: str) -> dict[str, torch.Tensor]:
        keys = set(dicts[0])
        for d in dicts[1:]:
            if set(d) != keys:
                raise ValueError(f"collate: {what} keys differ within the batch: {sorted(keys)} vs {sorted(d)}")
        out = {}
        for key in sorted(keys):
            shapes = {tuple(d[key].shape) for d in dicts}
            if len(shapes) != 1:
                raise ValueError(f"collate: {what} '{key}' has different shapes in the batch: {sorted(shapes)}")
            out[key] = torch.stack([d[key] for d in dicts])
        return out

    return stack([b[0] for b in batch], "feature"), stack([b[1] for b in batch], "target")


def predict_batches(agent, dataset, batch_size: int = 16) -> Iterator[tuple[dict, dict]]:
    """(agent outputs, targets) of every batch of ``dataset`` in order, the agent in eval mode on its own device,
    without gradients: the inference pass of validation scoring, mode diagnostics and the PDM-head refit."""
    device = next(agent.parameters()).device
    agent.eval()
    with torch.no_grad():
        for features, targets in DataLoader(dataset, batch_size=batch_size, shuffle=False, collate_fn=collate):
            yield agent(to_device(features, device)), targets
