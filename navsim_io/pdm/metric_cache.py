"""On-disk metric cache: one safe `.npz` file per token holding a `PDMWorld`.

NAVSIM stores LZMA pickles of nuPlan objects, which execute code on load, break across package versions and cannot
be inspected. Here every array of the world goes into an `.npz` (read with `allow_pickle=False`) and the rest of the
structure (scalars, strings, lists, nested dataclasses) into one JSON string stored alongside, so a file can never
run code and a stale or damaged file fails with a message that names it.

A file holds two npz members: the JSON header and one byte blob with every array. Layout:
`<root>/<log_name>/<token>.npz` plus `<root>/cache_info.json` (version, split, build config). The version
stamp combines a format number with a fingerprint of the `PDMWorld` schema, so any change to the world's fields
invalidates old caches automatically instead of mis-loading them.

Every entry also records what it was built from (`source`, see `file_identity` / `source_key`): the log pickle
(size, mtime_ns, SHA-256 of its bytes), the map file (the same), and the scene window (history / future frames).
The builder hashes each log and map once per build; an entry whose source no longer matches is rebuilt, and a
cache opened with the expected sources (`MetricCache(sources=...)`) refuses such an entry on load
(`MetricCacheStaleError`) instead of scoring against a world the data no longer describes.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import hashlib
import importlib
import io
import json
import math
import os
import re
import typing
import zipfile
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from navsim_io.fileio import atomic_write, atomic_write_bytes
from navsim_io.pdm.world import PDMWorld

CACHE_FORMAT = 3  # bump when the file layout or what the cache builder puts into a world changes
META_KEY = "__meta__"
BLOB_KEY = "__blob__"
INFO_FILE = "cache_info.json"
FAILURES_FILE = "build_failures.json"
# Only dataclasses/enums from these packages may be rebuilt from a cache file (no arbitrary imports).
_ALLOWED_MODULE_PREFIX = "navsim_io."


class MetricCacheError(RuntimeError):
    """A metric-cache file that cannot be used; the message names the file and token."""


class MetricCacheVersionError(MetricCacheError):
    """A cache written by a different version of the code: it must be rebuilt, never silently reused."""


class MetricCacheStaleError(MetricCacheVersionError):
    """An entry built from a log or map file (or scene window) that has changed since: rebuild, never reuse."""


class MetricCacheMetricError(MetricCacheVersionError):
    """A cache (or entry) of another metric version where this build would write: refused, never overwritten."""


class MetricCacheDatasetError(MetricCacheError):
    """An entry built from another dataset (same token name, different scene): never reused, never silently
    overwritten (the cache folder is shared by mistake); rebuild it explicitly."""


def _content_fields(cls: type) -> list[dataclasses.Field]:
    """The fields that make up a dataclass's content: constructor fields that take part in equality.

    Fields declared with `compare=False` (e.g. PDMWorld.cache: shapely trees and 10 Hz observations derived by
    the scorer) are derived state, rebuilt on demand, and are neither stored nor part of the schema.
    """
    return [f for f in dataclasses.fields(cls) if f.init and f.compare]


def _schema_fingerprint(cls: type, seen: set | None = None) -> str:
    """Field names and annotations (as written in the source, so stable across Python versions) of `cls` and of
    the dataclasses it nests."""
    seen = set() if seen is None else seen
    if cls in seen:
        return cls.__qualname__
    seen.add(cls)
    parts = []
    hints = typing.get_type_hints(cls)
    for f in _content_fields(cls):
        parts.append(f"{f.name}:{f.type if isinstance(f.type, str) else getattr(f.type, '__qualname__', f.type)}")
        for arg in _dataclasses_in_hint(hints.get(f.name)):
            parts.append(_schema_fingerprint(arg, seen))
    return f"{cls.__qualname__}({','.join(parts)})"


def _dataclasses_in_hint(hint) -> list[type]:
    found = []
    if dataclasses.is_dataclass(hint) and isinstance(hint, type):
        found.append(hint)
    for arg in typing.get_args(hint):
        found.extend(_dataclasses_in_hint(arg))
    return found


@functools.cache
def _schema_digest() -> str:
    return hashlib.sha1(_schema_fingerprint(PDMWorld).encode()).hexdigest()[:12]


def cache_version() -> str:
    """`<format>-<schema hash>`: changes whenever the file layout or the PDMWorld fields change."""
    return f"{CACHE_FORMAT}-{_schema_digest()}"


# ---------------------------------------------------------------------------------------------------------------
# Sources: what an entry was built from.

_HASH_CHUNK = 1 << 20


def file_identity(path: str | Path) -> dict:
    """A file's name, size, mtime_ns and the SHA-256 of its bytes (read once, in 1 MiB chunks).

    The hash decides whether an entry is current (a copied dataset with new mtimes stays valid; an edited log with
    the same size does not); size and mtime only help a person see what changed.
    """
    path = Path(path)
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        stat = os.fstat(fh.fileno())
        while chunk := fh.read(_HASH_CHUNK):
            digest.update(chunk)
    return {"file": str(path), "size": stat.st_size, "mtime_ns": stat.st_mtime_ns, "sha256": digest.hexdigest()}


def source_key(source: dict | None) -> str | None:
    """The part of a source stamp that decides reuse: the content hashes of log and map, the map name and the
    scene window; never paths or times (a dataset moved or copied elsewhere keeps its cache)."""
    if not source:
        return None
    log, map_file = source.get("log") or {}, source.get("map") or {}
    return json.dumps({"log": log.get("sha256"), "map": map_file.get("sha256"), "map_name": map_file.get("name"),
                       "scene": source.get("scene")}, sort_keys=True)


def describe_source_change(old: dict | None, new: dict) -> str:
    """What differs between the source an entry was built from (`old`) and the data now (`new`), in words."""
    if not old:
        return "the entry records no source (built before sources were stamped)"
    changes = []
    for part, what in (("log", "log file"), ("map", "map file")):
        before, after = old.get(part) or {}, new.get(part) or {}
        if before.get("sha256") != after.get("sha256") or before.get("name") != after.get("name"):
            name = after.get("file") or after.get("name") or before.get("file")
            if after.get("error"):
                changes.append(f"{what} {name} cannot be read now ({after['error']})")
            else:
                changes.append(f"{what} {name} changed (size {before.get('size')} -> {after.get('size')}, sha256 "
                               f"{str(before.get('sha256'))[:12]} -> {str(after.get('sha256'))[:12]})")
    if old.get("scene") != new.get("scene"):
        changes.append(f"scene window changed ({old.get('scene')} -> {new.get('scene')})")
    return "; ".join(changes) or "its source stamp differs"


def sources_digest(sources: dict[str, dict] | None) -> str | None:
    """One short id of a build's sources (log name -> source stamp); None when unknown."""
    if sources is None:
        return None
    text = "\n".join(f"{log}:{source_key(stamp)}" for log, stamp in sorted(sources.items()))
    return hashlib.sha1(text.encode()).hexdigest()[:16]


# ---------------------------------------------------------------------------------------------------------------
# Encoding: a JSON tree whose array / geometry leaves point into the npz.


class _Encoder:
    """Collects every array into one byte blob (8-byte aligned); the tree keeps [offset, dtype, shape].

    One npz member for all arrays instead of one per array: reading a member costs a zip lookup and a header
    parse, which dominated load time for worlds with dozens of small arrays. Geometries are WKB arrays listed in
    `geometries` (the tree keeps their index), so a load parses them all in one vectorized call.
    """

    def __init__(self) -> None:
        self.chunks: list[bytes] = []
        self.size = 0
        self.geometries: list[list] = []

    def _store(self, array: np.ndarray) -> list:
        array = np.ascontiguousarray(array)
        entry = [self.size, array.dtype.str, list(array.shape)]
        data = array.tobytes()
        padding = -len(data) % 8
        self.chunks.append(data + b"\0" * padding)
        self.size += len(data) + padding
        return entry

    def blob(self) -> np.ndarray:
        return np.frombuffer(b"".join(self.chunks), dtype=np.uint8)

    def encode(self, value: Any) -> Any:
        if value is None or isinstance(value, (bool, str)):
            return value
        if isinstance(value, enum.Enum):
            cls = type(value)
            return {"__enum__": f"{cls.__module__}:{cls.__qualname__}", "value": value.value}
        if isinstance(value, (int, np.integer)):
            return int(value)
        if isinstance(value, (float, np.floating)):
            return float(value)
        if isinstance(value, np.ndarray):
            if value.dtype == object:
                raise TypeError("object arrays cannot be stored in the metric cache")
            return {"__array__": self._store(value)}
        if isinstance(value, BaseGeometry):
            self.geometries.append(self._store(np.frombuffer(shapely.to_wkb(value), dtype=np.uint8)))
            return {"__geometry__": len(self.geometries) - 1}
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            cls = type(value)
            fields = {f.name: self.encode(getattr(value, f.name)) for f in _content_fields(cls)}
            return {"__dataclass__": f"{cls.__module__}:{cls.__qualname__}", "fields": fields}
        if isinstance(value, tuple):
            return {"__tuple__": [self.encode(v) for v in value]}
        if isinstance(value, list):
            return [self.encode(v) for v in value]
        if isinstance(value, dict):
            if all(isinstance(k, str) for k in value):
                if any(k.startswith("__") for k in value):
                    return {"__items__": [[k, self.encode(v)] for k, v in value.items()]}
                return {k: self.encode(v) for k, v in value.items()}
            return {"__items__": [[self.encode(k), self.encode(v)] for k, v in value.items()]}
        if isinstance(value, (set, frozenset)):
            return {"__set__": sorted((self.encode(v) for v in value), key=repr)}
        raise TypeError(f"cannot store a {type(value).__name__} in the metric cache")


@functools.lru_cache(maxsize=None)
def _allowed_class(path: str) -> type:
    module_name, _, qualname = path.partition(":")
    if not module_name.startswith(_ALLOWED_MODULE_PREFIX):
        raise ValueError(f"class '{path}' is outside navsim_io and may not be loaded from a cache")
    obj: Any = importlib.import_module(module_name)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    if not isinstance(obj, type) or not (dataclasses.is_dataclass(obj) or issubclass(obj, enum.Enum)):
        raise ValueError(f"'{path}' is not a dataclass or enum")
    return obj


def _decode(node: Any, blob: np.ndarray, geometries: np.ndarray) -> Any:
    if isinstance(node, list):
        return [_decode(v, blob, geometries) for v in node]
    if not isinstance(node, dict):
        return node
    if "__array__" in node:
        return _array(blob, node["__array__"])
    if "__geometry__" in node:
        return geometries[node["__geometry__"]]
    if "__dataclass__" in node:
        cls = _allowed_class(node["__dataclass__"])
        return cls(**{k: _decode(v, blob, geometries) for k, v in node["fields"].items()})
    if "__enum__" in node:
        return _allowed_class(node["__enum__"])(node["value"])
    if "__tuple__" in node:
        return tuple(_decode(v, blob, geometries) for v in node["__tuple__"])
    if "__set__" in node:
        return set(_decode(v, blob, geometries) for v in node["__set__"])
    if "__items__" in node:
        return {_hashable(_decode(k, blob, geometries)): _decode(v, blob, geometries) for k, v in node["__items__"]}
    return {k: _decode(v, blob, geometries) for k, v in node.items()}


def _decode_world(meta: dict, blob: np.ndarray) -> Any:
    """The tree of `meta['world']` rebuilt, its geometries parsed from WKB in one call."""
    wkb = np.array([_array(blob, entry).tobytes() for entry in meta["geometries"]], dtype=object)
    return _decode(meta["world"], blob, shapely.from_wkb(wkb))


def _array(blob: np.ndarray, entry: list) -> np.ndarray:
    """A view into the blob (which the reader owns, writable: every array of a world shares its buffer)."""
    offset, dtype, shape = entry
    dtype = np.dtype(dtype)
    count = math.prod(shape)
    if dtype.hasobject or offset < 0 or offset + count * dtype.itemsize > blob.size:
        raise ValueError(f"array entry {entry} does not fit the data blob of {blob.size} bytes")
    return np.frombuffer(blob, dtype=dtype, count=count, offset=offset).reshape(shape)


def _hashable(key: Any) -> Any:
    return tuple(key) if isinstance(key, list) else key


# ---------------------------------------------------------------------------------------------------------------
# Files


def save_world(path: str | Path, world: PDMWorld, log_name: str = "", metric: str = "v1.1",
               dataset: str | None = None, source: dict | None = None) -> Path:
    """Write one world atomically (temp file + rename), so an interrupted build never leaves a half file.

    `metric` records which PDM-Closed the reference came from: NAVSIM's v1.1 and v2 caches differ (the planner
    selects its proposal with that version's scorer), so a cache serves one metric. `dataset` records the dataset
    id (navsim_io.dataset.dataset_id) the scene came from, checked on load. `source` records the log / map files
    and scene window the world was built from (see `source_key`), checked by the builder and on load.
    """
    path = Path(path)
    encoder = _Encoder()
    tree = encoder.encode(world)
    meta = {"version": cache_version(), "metric": metric, "dataset": dataset, "token": world.token,
            "log_name": log_name, "source": source, "world": tree, "geometries": encoder.geometries}
    arrays = {META_KEY: np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), BLOB_KEY: encoder.blob()}
    atomic_write(path, lambda fh: np.savez(fh, **arrays))
    return path


# The .npy header numpy writes for a 1-D uint8 array (format 1.0: magic, version, header length, padded dict).
_BYTES_HEADER = re.compile(rb"\{'descr': '\|u1', 'fortran_order': False, 'shape': \((\d+),\), \} *\n")


def _bytes_member(archive: zipfile.ZipFile, name: str) -> np.ndarray:
    """A member of the npz as a (possibly read-only) array. The header numpy writes for our byte arrays is read
    without numpy's generic header parser (an `ast.literal_eval` per member, a third of a small entry's load time);
    any other valid .npy member is read by numpy."""
    raw = archive.read(f"{name}.npy")
    if raw[:8] == b"\x93NUMPY\x01\x00":
        end = 10 + int.from_bytes(raw[8:10], "little")
        match = _BYTES_HEADER.fullmatch(raw, 10, end)
        if match is not None and int(match.group(1)) == len(raw) - end:
            return np.frombuffer(raw, dtype=np.uint8, offset=end)
    return np.lib.format.read_array(io.BytesIO(raw), allow_pickle=False)


def _read(path: Path, with_blob: bool) -> tuple[dict, np.ndarray | None]:
    try:
        with zipfile.ZipFile(path) as archive:
            meta = json.loads(_bytes_member(archive, META_KEY).tobytes().decode())
            return meta, (_bytes_member(archive, BLOB_KEY).copy() if with_blob else None)
    except FileNotFoundError:
        raise
    except Exception as exc:  # zip, json and key errors all mean the same thing to the user
        raise MetricCacheError(f"metric cache file {path} is corrupt or unreadable ({type(exc).__name__}: {exc}); "
                               f"delete it and rebuild the cache") from exc


def read_meta(path: str | Path) -> dict:
    """The JSON header of a cache file (version, metric, token, log name, world tree); raises on damage."""
    return _read(Path(path), with_blob=False)[0]


def check_dataset(path: Path, meta: dict, dataset: str | None, rebuild_hint: str = "") -> None:
    """Raise `MetricCacheDatasetError` if the entry was built from a dataset other than `dataset` (None: any)."""
    if dataset is not None and meta.get("dataset") != dataset:
        hint = rebuild_hint or "rebuild the metric cache with force_cache=true"
        raise MetricCacheDatasetError(
            f"metric cache file {path} (token {meta.get('token')}) was built from dataset {meta.get('dataset')}, "
            f"not {dataset}: token names repeat across datasets, the scenes do not. Use this dataset's own cache "
            f"(leave metric_cache= unset) or rebuild this one: {hint}")


def check_source(path: Path, meta: dict, source: dict | None, rebuild_hint: str = "") -> None:
    """Raise `MetricCacheStaleError` if the entry was built from other data than `source` (None: no check)."""
    if source is not None and source_key(meta.get("source")) != source_key(source):
        hint = rebuild_hint or "rebuild the metric cache (python tools/eval_navsim.py mode=cache ...)"
        raise MetricCacheStaleError(
            f"metric cache file {path} (token {meta.get('token')}) is stale: "
            f"{describe_source_change(meta.get('source'), source)} since it was built. Rebuild it: {hint}")


def load_world(path: str | Path, rebuild_hint: str = "", metric: str | None = None,
               dataset: str | None = None, source: dict | None = None) -> PDMWorld:
    """Read one world; a version (or metric) mismatch raises `MetricCacheVersionError` with the fix, an entry of
    another dataset `MetricCacheDatasetError`, an entry built from other log / map contents than `source`
    `MetricCacheStaleError`."""
    path = Path(path)
    meta, blob = _read(path, with_blob=True)
    expected = cache_version()
    hint = rebuild_hint or "rebuild the metric cache with force_cache=true"
    check_dataset(path, meta, dataset, rebuild_hint)
    if meta.get("version") != expected:
        raise MetricCacheVersionError(
            f"metric cache file {path} (token {meta.get('token')}) has version {meta.get('version')}, but this code "
            f"reads version {expected}. Rebuild the cache: {hint}")
    if metric is not None and meta.get("metric") != metric:
        raise MetricCacheVersionError(
            f"metric cache file {path} (token {meta.get('token')}) was built for metric={meta.get('metric')}, not "
            f"metric={metric} (PDM-Closed's reference differs between versions). Use that metric's cache: {hint}")
    check_source(path, meta, source, rebuild_hint)
    try:
        world = _decode_world(meta, blob)
    except Exception as exc:
        raise MetricCacheError(f"metric cache file {path} (token {meta.get('token')}) is corrupt: "
                               f"{type(exc).__name__}: {exc}; delete it and rebuild the cache") from exc
    if not isinstance(world, PDMWorld):
        raise MetricCacheError(f"metric cache file {path} does not hold a PDMWorld")
    return world


class MetricCache:
    """A cache directory: token -> file lookup, version, metric, dataset and source checks and the cache's info stamp.

    `sources` (log name -> source stamp, set by the builder from the data it just hashed) makes every load and
    `is_current` also check that an entry was built from the log and map files as they are now.
    """

    def __init__(self, root: str | Path, rebuild_hint: str = "", metric: str | None = None,
                 dataset: str | None = None, sources: dict[str, dict] | None = None) -> None:
        self.root = Path(root)
        self.rebuild_hint = rebuild_hint
        self.metric = metric  # None: accept entries of any metric
        self.dataset = dataset  # None: accept entries of any dataset
        self.sources = sources  # None: do not check what entries were built from
        self._paths: dict[str, Path] | None = None

    def path_for(self, log_name: str, token: str) -> Path:
        return self.root / log_name / f"{token}.npz"

    @property
    def paths(self) -> dict[str, Path]:
        """token -> file for every entry on disk (scanned once; call `refresh()` after writing)."""
        if self._paths is None:
            self._paths = {p.stem: p for p in sorted(self.root.glob("*/*.npz"))} if self.root.is_dir() else {}
        return self._paths

    def refresh(self) -> None:
        self._paths = None

    @property
    def tokens(self) -> list[str]:
        return list(self.paths)

    def __contains__(self, token: str) -> bool:
        return token in self.paths

    def log_name(self, token: str) -> str:
        """The log a cached token belongs to (its entry's folder); frames are paired per log for v2 EC."""
        return self.paths[token].parent.name

    def expected_source(self, token: str) -> dict | None:
        """The source stamp the entry of `token` must carry now (None when the sources are unknown)."""
        if self.sources is None or token not in self.paths:
            return None
        return self.sources.get(self.log_name(token))

    def sources_digest(self) -> str | None:
        return sources_digest(self.sources)

    def load(self, token: str) -> PDMWorld:
        """The world of `token`; a missing token is a `KeyError` naming the cache directory."""
        if token not in self.paths:
            cause = self.build_failures().get(token)
            if cause:
                raise KeyError(f"token {token} is not in the metric cache {self.root}: its build failed ({cause})")
            raise KeyError(f"token {token} is not in the metric cache {self.root}; build it first "
                           f"({self.rebuild_hint or 'see tools/eval_navsim.py --help'})")
        return load_world(self.paths[token], self.rebuild_hint, self.metric, self.dataset,
                          self.expected_source(token))

    def problem(self, token: str) -> str | None:
        """Why the entry of `token` must be (re)built, or None if it is current: 'absent', 'unreadable',
        'version', 'metric' (an entry of the other metric version) or 'source' (its log / map changed).

        An entry of another dataset raises `MetricCacheDatasetError`: it is not stale but foreign, and replacing
        it silently would break the other dataset's evaluations (force a rebuild to replace it).
        """
        if token not in self.paths:
            return "absent"
        try:
            meta = read_meta(self.paths[token])
        except MetricCacheError:
            return "unreadable"
        check_dataset(self.paths[token], meta, self.dataset, self.rebuild_hint)
        if meta.get("version") != cache_version():
            return "version"
        if self.metric is not None and meta.get("metric") != self.metric:
            return "metric"
        expected = self.expected_source(token)
        if expected is not None and source_key(meta.get("source")) != source_key(expected):
            return "source"
        return None

    def is_current(self, token: str) -> bool:
        """True if the entry exists, is readable, has this code's version and metric and (when the sources are
        known) was built from the log and map files as they are now: a build may skip it."""
        return self.problem(token) is None

    def info(self) -> dict:
        path = self.root / INFO_FILE
        return json.loads(path.read_text()) if path.is_file() else {}

    def build_failures(self) -> dict[str, str]:
        """token -> why its entry could not be built (so a missing entry is reported with its cause)."""
        path = self.root / FAILURES_FILE
        return json.loads(path.read_text()) if path.is_file() else {}

    def record_build_failures(self, failed: dict[str, str], attempted: Iterable[str]) -> None:
        """Keep failures of tokens not attempted now, replace those of attempted tokens with this build's."""
        attempted = set(attempted)
        merged = {t: e for t, e in self.build_failures().items() if t not in attempted}
        merged.update(failed)
        self.root.mkdir(parents=True, exist_ok=True)
        text = json.dumps(merged, indent=1, sort_keys=True)
        atomic_write_bytes(self.root / FAILURES_FILE, text.encode())

    def write_info(self, info: dict) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        text = json.dumps({"version": cache_version(), **info}, indent=1, default=str)
        atomic_write_bytes(self.root / INFO_FILE, text.encode())


