"""NAVSIM's split YAMLs, read and written without Hydra.

A split is two files in NAVSIM's `train_test_split` config folder (docs/data_format.md, 'Split YAMLs'):

    <splits_dir>/<name>.yaml                 defaults: [scene_filter: <filter name>], data_split: <log folder>
    <splits_dir>/scene_filter/<name>.yaml    _target_: navsim.common.dataclasses.SceneFilter, _convert_: 'all', fields

so NAVSIM's own folder (`navsim/planning/script/config/common/train_test_split`) can be passed as `splits_dir`, and
what we write is instantiable by NAVSIM. Token and log-name lists are read as raw strings: a hex token made only of
digits (or of digits and one 'e') must not turn into a number. Files are parsed by `navsim_io.config.load_yaml`
(plain YAML only, repeated keys refused, errors with file and line); every SceneFilter field is type-checked by
`SceneFilter` itself and a bad one is reported with the filter file, the field and its line.
"""

from __future__ import annotations

import re
from dataclasses import fields
from pathlib import Path

import yaml

from navsim_io.config import load_yaml
from navsim_io.fileio import atomic_write_bytes
from navsim_io.scene import SceneFilter

SCENE_FILTER_TARGET = "navsim.common.dataclasses.SceneFilter"
_STRING_LISTS = {"log_names", "tokens", "synthetic_scene_tokens", "reactive_synthetic_initial_tokens",
                 "non_reactive_synthetic_initial_tokens"}
_FILTER_FIELDS = {f.name for f in fields(SceneFilter)}
# NAVSIM v1.1's SceneFilter lacks these; write them only when set so v1.1 can still instantiate our files.
_V2_FIELDS = ("include_synthetic_scenes", "all_mapping", "synthetic_scene_tokens",
              "reactive_synthetic_initial_tokens", "non_reactive_synthetic_initial_tokens")
_INTERPOLATION = re.compile(r"^\$\{train_test_split\.(\w+)\}$")


class _Quoted(str):
    """A string always written quoted, so Hydra/OmegaConf never reads a token like 1234e567 as a number."""


class _Dumper(yaml.SafeDumper):
    pass


_Dumper.add_representer(_Quoted, lambda dumper, v: dumper.represent_scalar("tag:yaml.org,2002:str", str(v), style="'"))


class SplitFormatError(ValueError):
    """A split YAML that is not NAVSIM's format; the message names the file and the key."""


def _load_mapping(path: Path) -> tuple[dict, dict[str, int]]:
    """YAML mapping whose string-list fields keep their raw scalar text, and the line of each top-level key."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: split file does not exist")
    data, lines = load_yaml(path, error=SplitFormatError, raw_string_lists=_STRING_LISTS, with_lines=True)
    if not isinstance(data, dict):
        raise SplitFormatError(f"{path}: expected a YAML mapping at top level")
    for key in _STRING_LISTS & data.keys():
        value = data[key]
        if isinstance(value, list):
            bad = next((i for i, item in enumerate(value) if not isinstance(item, str)), None)
            if bad is not None:
                raise SplitFormatError(f"{path}: key '{key}' (line {lines.get(key, '?')}) must be a list of strings; "
                                       f"entry {bad} is {type(value[bad]).__name__} {value[bad]!r}")
    return data, lines


def _filter_name(path: Path, split_yaml: dict) -> str:
    defaults = split_yaml.get("defaults") or []
    for entry in defaults if isinstance(defaults, list) else []:
        if isinstance(entry, dict) and "scene_filter" in entry:
            name = entry["scene_filter"]
            if not isinstance(name, str) or not name:
                raise SplitFormatError(f"{path}: key 'defaults' entry 'scene_filter' must be a file name (str), "
                                       f"got {type(name).__name__} {name!r}")
            return name
    raise SplitFormatError(f"{path}: key 'defaults' must contain '- scene_filter: <name>'")


def read_split(splits_dir, name: str) -> tuple[str, SceneFilter]:
    """(data_split, SceneFilter) of split `name`; `data_split` is the folder under navsim_logs/ and sensor_blobs/."""
    splits_dir = Path(splits_dir)
    split_path = splits_dir / f"{name}.yaml"
    if not split_path.is_file():
        known = sorted(p.stem for p in splits_dir.glob("*.yaml"))
        raise FileNotFoundError(f"{split_path}: split file does not exist (splits in {splits_dir}: "
                                f"{', '.join(known) or 'none'})")
    split_yaml, _ = _load_mapping(split_path)
    if "data_split" not in split_yaml or not isinstance(split_yaml["data_split"], str):
        raise SplitFormatError(f"{split_path}: key 'data_split' (a string) is missing")
    filter_path = splits_dir / "scene_filter" / f"{_filter_name(split_path, split_yaml)}.yaml"
    raw, lines = _load_mapping(filter_path)
    target = raw.pop("_target_", None)
    raw.pop("_convert_", None)
    if target is None or not str(target).endswith("SceneFilter"):
        raise SplitFormatError(f"{filter_path}: key '_target_' must be {SCENE_FILTER_TARGET}, got {target!r}")
    kwargs = {}
    for key, value in raw.items():
        if key not in _FILTER_FIELDS:
            raise SplitFormatError(f"{filter_path}: unknown SceneFilter field '{key}' (line {lines.get(key, '?')}; "
                                   f"known: {', '.join(sorted(_FILTER_FIELDS))})")
        match = _INTERPOLATION.match(value) if isinstance(value, str) else None
        if match:  # NAVSIM v2 filters point at lists stored in the split file
            if match.group(1) not in split_yaml:
                raise SplitFormatError(f"{filter_path}: key '{key}' refers to train_test_split.{match.group(1)}, "
                                       f"which {split_path} does not define")
            value = split_yaml[match.group(1)]
        elif isinstance(value, str) and value.startswith("${"):
            raise SplitFormatError(f"{filter_path}: key '{key}' uses an unsupported interpolation {value}")
        kwargs[key] = value
    try:
        scene_filter = SceneFilter(**kwargs)
    except (TypeError, ValueError) as exc:
        field = getattr(exc, "field", None)
        where = f" at line {lines[field]}, field '{field}'" if field in lines else ""
        raise SplitFormatError(f"{filter_path}: invalid SceneFilter ({exc}){where}") from None
    return split_yaml["data_split"], scene_filter


def write_split(splits_dir, name: str, data_split: str, scene_filter: SceneFilter) -> None:
    """Write `<name>.yaml` and `scene_filter/<name>.yaml` in NAVSIM's format (atomically)."""
    splits_dir = Path(splits_dir)
    split_text = yaml.safe_dump({"defaults": [{"scene_filter": name}], "data_split": data_split},
                                sort_keys=False)
    body = {"_target_": SCENE_FILTER_TARGET, "_convert_": "all"}
    for f in fields(SceneFilter):
        value = getattr(scene_filter, f.name)
        if f.name in _V2_FIELDS and value == f.default:
            continue
        if f.name in _STRING_LISTS and value is not None:
            value = [_Quoted(v) for v in value]
        body[f.name] = value
    filter_text = yaml.dump(body, Dumper=_Dumper, sort_keys=False, default_flow_style=False)
    atomic_write_bytes(splits_dir / "scene_filter" / f"{name}.yaml", filter_text.encode())
    atomic_write_bytes(splits_dir / f"{name}.yaml", split_text.encode())
