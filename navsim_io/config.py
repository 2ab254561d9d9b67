"""YAML configs with dotted `key=value` overrides, shared by every tool.

One parser for all commands so that `python tools/X.py key=value ...` behaves the same everywhere: values are parsed
as YAML scalars (so `lr=1e-4`, `latent=true`, `tokens=[a,b]` work), an unknown key is an error that names it, and the
resolved config can be printed and saved next to every output.
"""

from __future__ import annotations

import copy
import re
import sys
from pathlib import Path
from typing import Any, Mapping

import yaml


class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads `1e-4` as a float (YAML 1.1 would keep it a string)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


class ConfigError(ValueError):
    """A config file or override that cannot be applied; the message names the key or file."""


def parse_value(text: str) -> Any:
    """Parse an override value as a YAML scalar/flow value; fall back to the raw string."""
    try:
        return yaml.load(text, Loader=_Loader) if text != "" else ""
    except yaml.YAMLError:
        return text


def read_yaml(path: str | Path) -> dict:
    """Read a YAML mapping; `base: other.yaml` (relative to the file) is merged underneath it."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = yaml.load(path.read_text(), Loader=_Loader) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: invalid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping, got {type(data).__name__}")
    base = data.pop("base", None)
    if base is not None:
        data = merge(read_yaml(path.parent / base), data, strict=False, source=str(path))
    return data


def merge(base: Mapping, update: Mapping, strict: bool = True, source: str = "override", _prefix: str = "") -> dict:
    """Recursively merge `update` into a copy of `base`; with `strict`, keys absent from `base` are errors."""
    out = copy.deepcopy(dict(base))
    for key, value in update.items():
        dotted = f"{_prefix}{key}"
        if key not in out:
            if strict:
                raise ConfigError(f"{source}: unknown config key '{dotted}' (known: {', '.join(sorted(out)) or 'none'})")
            out[key] = copy.deepcopy(value)
        elif isinstance(out[key], dict) and isinstance(value, Mapping):
            out[key] = merge(out[key], value, strict, source, _prefix=dotted + ".")
        else:
            out[key] = copy.deepcopy(value)
    return out


def apply_overrides(config: Mapping, overrides: list[str]) -> dict:
    """Apply `a.b.c=value` strings; every key must already exist in `config`."""
    out = copy.deepcopy(dict(config))
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override '{item}' is not of the form key=value")
        dotted, raw = item.split("=", 1)
        keys = dotted.strip().split(".")
        node = out
        for depth, key in enumerate(keys[:-1]):
            child = node.get(key) if isinstance(node, dict) else None
            if not isinstance(child, dict):
                where = ".".join(keys[: depth + 1])
                raise ConfigError(f"unknown config key '{dotted}': '{where}' is not a section")
            node = child
        if keys[-1] not in node:
            known = ", ".join(sorted(node))
            raise ConfigError(f"unknown config key '{dotted}' (known at this level: {known})")
        node[keys[-1]] = parse_value(raw)
    return out


def load_config(source: str | Path | Mapping, overrides: list[str] | None = None) -> dict:
    """A config from a YAML path or a dict, with `key=value` overrides applied strictly."""
    config = read_yaml(source) if isinstance(source, (str, Path)) else copy.deepcopy(dict(source))
    return apply_overrides(config, list(overrides or []))


def dump_config(config: Mapping) -> str:
    """The resolved config as YAML text, for printing and for saving next to outputs."""
    return yaml.safe_dump(dict(config), sort_keys=False)


def parse_shard(text: str) -> tuple[int, int]:
    """Parse `i/n` (0-based i) into (i, n)."""
    try:
        index, count = (int(v) for v in text.split("/"))
    except ValueError:
        raise ConfigError(f"--shard must look like i/n (e.g. 0/4), got '{text}'") from None
    if count < 1 or not 0 <= index < count:
        raise ConfigError(f"--shard {text}: need 0 <= i < n")
    return index, count


def parse_tool_args(argv: list[str] | None, defaults: Mapping, description: str) -> dict:
    """Parse a tool's command line: `--help`, `config=<yaml>`, `key=value` overrides and `--shard i/n`.

    `defaults` is the tool's full config (every accepted key). A `config=` YAML is merged on top of it strictly,
    then the overrides. The returned dict gets `shard = [i, n]` when that key exists in `defaults`.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(arg in ("-h", "--help") for arg in argv):
        print(description.strip())
        print("\nUsage: key=value overrides (dotted keys for nested sections); config=<yaml> loads a file first.")
        print("Defaults:\n" + dump_config(defaults))
        raise SystemExit(0)
    shard = None
    rest: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg == "--shard":
            if i + 1 >= len(argv):
                raise ConfigError("--shard needs a value i/n")
            shard = parse_shard(argv[i + 1])
            i += 2
            continue
        if arg.startswith("--shard="):
            shard = parse_shard(arg.split("=", 1)[1])
        elif arg.startswith("-"):
            raise ConfigError(f"unknown option '{arg}' (use key=value overrides; see --help)")
        else:
            rest.append(arg)
        i += 1
    config = copy.deepcopy(dict(defaults))
    overrides = []
    for item in rest:
        if item.startswith("config="):
            config = merge(config, read_yaml(item.split("=", 1)[1]), strict=True, source=item.split("=", 1)[1])
        else:
            overrides.append(item)
    config = apply_overrides(config, overrides)
    if shard is not None:
        if "shard" not in config:
            raise ConfigError("this tool does not take --shard")
        config["shard"] = list(shard)
    return config
