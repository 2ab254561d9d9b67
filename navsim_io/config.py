"""YAML configs with dotted `key=value` overrides, shared by every tool.

One parser for all commands so that `python tools/X.py key=value ...` behaves the same everywhere: values are parsed
as YAML scalars (so `lr=1e-4`, `latent=true`, `tokens=[a,b]` work), an unknown key is an error that names it, and the
resolved config can be printed and saved next to every output.

Two more things every tool and reader of the project shares:

* `load_yaml` is the one place a YAML file is parsed (tool configs here, NAVSIM split files in `navsim_io.splits`):
  plain YAML only (a tag such as `!!python/object/apply:` is refused, never executed), no repeated keys, and every
  problem is reported with the file and line.
* `validate_options` (a declarative spec: key -> positive_int, fraction, bool, ...) checks the sizes,
  counts, fractions and flags of a tool's config, so that `workers=four` or `batch_size=0` is refused with the key
  named, once, instead of each tool hand-rolling checks or failing somewhere later.
"""

from __future__ import annotations

import copy
import math
import numbers
import re
import sys
from collections.abc import Collection, Mapping
from pathlib import Path
from typing import Any

import yaml


class _Loader(getattr(yaml, "CSafeLoader", yaml.SafeLoader)):
    """Safe loader (libyaml when available) that also reads `1e-4` as a float (YAML 1.1 would keep it a string)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)
_TAG_PREFIX = "tag:yaml.org,2002:"
_STR_TAG = _TAG_PREFIX + "str"
_MERGE_TAG = _TAG_PREFIX + "merge"  # `<<: *anchor`; resolved by the constructor, allowed as a key only
_SAFE_TAGS = frozenset(tag for tag in _Loader.yaml_constructors if tag is not None)


class ConfigError(ValueError):
    """A config file or override that cannot be applied; the message names the key or file."""


# ----------------------------------------------------------------------------------------------------- YAML files

def _line(mark) -> str:
    return f" at line {mark.line + 1}" if mark is not None else ""


def _check_nodes(path, root, error: type[Exception]) -> None:
    """Refuse unknown or unsafe tags and repeated mapping keys anywhere in a composed document.

    Iterative and visiting each node once, so aliases (even recursive ones) cost nothing extra; plain scalars in
    lists (token lists of 100k entries) are checked without being pushed.
    """
    seen: set[int] = set()
    stack = [root]
    while stack:
        node = stack.pop()
        if id(node) in seen:
            continue
        seen.add(id(node))
        if node.tag not in _SAFE_TAGS:
            tag = "!!" + node.tag[len(_TAG_PREFIX):] if node.tag.startswith(_TAG_PREFIX) else node.tag
            raise error(f"{path}: YAML tag '{tag}'{_line(node.start_mark)} is not allowed (only plain YAML is "
                        "read: mappings, lists, strings, numbers, booleans, null; tags are never constructed)")
        if isinstance(node, yaml.MappingNode):
            first: dict[tuple[str, str], Any] = {}
            for key, value in node.value:
                if isinstance(key, yaml.ScalarNode):
                    if key.tag == _MERGE_TAG:
                        stack.append(value)
                        continue
                    earlier = first.setdefault((key.tag, key.value), key.start_mark)
                    if earlier is not key.start_mark:
                        raise error(f"{path}: key '{key.value}'{_line(key.start_mark)} is repeated (first at line "
                                    f"{earlier.line + 1}); YAML would silently keep only the last value")
                stack.append(key)
                stack.append(value)
        elif isinstance(node, yaml.SequenceNode):
            stack.extend(child for child in node.value
                         if type(child) is not yaml.ScalarNode or child.tag not in _SAFE_TAGS)


def _yaml_error_message(path, exc: yaml.YAMLError) -> str:
    if not isinstance(exc, yaml.MarkedYAMLError):
        return f"{path}: not valid YAML ({exc})"
    problem = ", ".join(p for p in (exc.context, exc.problem) if p)
    return f"{path}: not valid YAML{_line(exc.problem_mark or exc.context_mark)} ({problem})"


def load_yaml(path: str | Path, *, error: type[Exception] = ConfigError, raw_string_lists: Collection[str] = (),
              with_lines: bool = False):
    """Parse one YAML file safely; every YAML file the project reads goes through here.

    Refused, as `error` (a ValueError subclass; ConfigError by default) whose message starts with "<path>: " and
    gives the line: invalid YAML, tags outside plain YAML (`!!python/...` and other custom tags: never
    constructed), repeated keys, unreadable or non-UTF-8 files. A missing file raises FileNotFoundError naming it.

    raw_string_lists: top-level keys whose list items are kept as their raw scalar text (a hex token made only of
    digits, or digits and one 'e', must not turn into a number).
    with_lines: also return {top-level key: 1-based line}, for messages about a key's value (empty unless the
    document is a mapping).
    Returns the document (None for an empty file), or (document, lines) with `with_lines`.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: YAML file does not exist") from None
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not a UTF-8 text file (byte {exc.start}: {exc.reason}); is it really YAML?") from None
    except OSError as exc:
        raise error(f"{path}: cannot read ({exc.strerror or exc})") from None
    loader = _Loader(text)
    try:
        root = loader.get_single_node()
        lines: dict = {}
        raw: dict = {}
        if root is not None:
            _check_nodes(path, root, error)
            if isinstance(root, yaml.MappingNode):
                for index, (key, value) in enumerate(root.value):
                    if isinstance(key, yaml.ScalarNode):
                        lines[key.value] = key.start_mark.line + 1
                        if (key.value in raw_string_lists and isinstance(value, yaml.SequenceNode)
                                and all(type(item) is yaml.ScalarNode for item in value.value)):
                            # the text itself (tags were checked above); the constructor gets an empty list, which
                            # also skips constructing 100k token strings one by one
                            raw[key.value] = [item.value for item in value.value]
                            root.value[index] = (key, yaml.SequenceNode(_TAG_PREFIX + "seq", [], value.start_mark,
                                                                        value.end_mark))
        data = loader.construct_document(root) if root is not None else None
        if raw:
            data.update(raw)
    except yaml.YAMLError as exc:
        raise error(_yaml_error_message(path, exc)) from None
    finally:
        loader.dispose()
    return (data, lines) if with_lines else data


def parse_value(text: str) -> Any:
    """Parse an override value as a YAML scalar/flow value; fall back to the raw string.

    A value with a YAML tag outside plain YAML (e.g. `!!python/name:os.system`) is refused rather than kept as text.
    """
    if text == "":
        return ""
    try:
        return yaml.load(text, Loader=_Loader)
    except yaml.constructor.ConstructorError as exc:
        raise ConfigError(f"value '{text}': {exc.problem} (only plain YAML values are accepted)") from None
    except yaml.YAMLError:
        return text


def read_yaml(path: str | Path, _chain: tuple[Path, ...] = ()) -> dict:
    """Read a YAML mapping; `base: other.yaml` (relative to the file) is merged underneath it."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}" + (f" (the 'base' of {_chain[-1]})" if _chain else ""))
    resolved = path.resolve()
    if resolved in _chain:
        raise ConfigError(f"{_chain[-1]}: 'base' chain loops back to {path} "
                          f"({' -> '.join(str(p) for p in (*_chain, resolved))})")
    data = load_yaml(path)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping, got {type(data).__name__}")
    base = data.pop("base", None)
    if base is not None:
        if not isinstance(base, str):
            raise ConfigError(f"{path}: 'base' must be a file name (str), got {type(base).__name__} {base!r}")
        data = merge(read_yaml(path.parent / base, (*_chain, resolved)), data, strict=False, source=str(path))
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
        try:
            node[keys[-1]] = parse_value(raw)
        except ConfigError as exc:
            raise ConfigError(f"override '{dotted}': {exc}") from None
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


def parse_tool_args(argv: list[str] | None, defaults: Mapping, description: str,
                    checks: Mapping[str, str] | None = None) -> dict:
    """Parse a tool's command line: `--help`, `config=<yaml>`, `key=value` overrides and `--shard i/n`.

    `defaults` is the tool's full config (every accepted key). A `config=` YAML is merged on top of it strictly,
    then the overrides. The returned dict gets `shard = [i, n]` when that key exists in `defaults`.
    `checks` declares the kinds of keys ({"workers": "positive_int", "max_scenes": "positive_int?"}, see
    `validate_options`); they are validated, and normalised, on the resolved config.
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
    if checks:
        validate_options(config, checks)
    return config


# ----------------------------------------------------------------------------------------------------- option checks
# One implementation of "this key is a size / count / fraction / flag" for every tool. A check returns the value
# normalised (an integral float such as 1e4 becomes the int 10000, an int given for a float becomes a float) and
# `validate_options` writes it back into the config, so the tool reads a clean value.

def _shown(value) -> str:
    text = repr(value)
    return f"{type(value).__name__} {text[:60] + '...' if len(text) > 60 else text}"


def _range_text(minimum, maximum, exclusive_minimum: bool) -> str:
    if minimum is not None and maximum is not None:
        return f"in {'(' if exclusive_minimum else '['}{minimum}, {maximum}]"
    if minimum is not None:
        return f"{'>' if exclusive_minimum else '>='} {minimum}"
    return f"<= {maximum}" if maximum is not None else ""


def check_int(value, name: str, *, minimum: int | None = None, maximum: int | None = None,
              optional: bool = False) -> int | None:
    """`value` as an int within [minimum, maximum], else ConfigError naming `name` (None passes if `optional`)."""
    if value is None and optional:
        return None
    number = None
    # numpy integers count; an integral float (1e4 from YAML) becomes an int; bool is an Integral but not a count
    if not isinstance(value, bool) and isinstance(value, numbers.Real) and math.isfinite(value) and (
            isinstance(value, numbers.Integral) or float(value).is_integer()):
        number = int(value)
    bounds = _range_text(minimum, maximum, False)
    want = f"an integer{' ' + bounds if bounds else ''}{' or null' if optional else ''}"
    if number is None or (minimum is not None and number < minimum) or (maximum is not None and number > maximum):
        raise ConfigError(f"{name} must be {want}, got {_shown(value)}")
    return number


def check_float(value, name: str, *, minimum: float | None = None, maximum: float | None = None,
                exclusive_minimum: bool = False, optional: bool = False) -> float | None:
    """`value` as a finite float within the bounds, else ConfigError naming `name` (None passes if `optional`)."""
    if value is None and optional:
        return None
    number = None
    if isinstance(value, numbers.Real) and not isinstance(value, bool):  # numpy scalars too
        try:
            number = float(value)
        except OverflowError:  # an int beyond float range
            number = None
    bounds = _range_text(minimum, maximum, exclusive_minimum)
    want = f"a finite number{' ' + bounds if bounds else ''}{' or null' if optional else ''}"
    if (number is None or not math.isfinite(number)
            or (minimum is not None and (number <= minimum if exclusive_minimum else number < minimum))
            or (maximum is not None and number > maximum)):
        raise ConfigError(f"{name} must be {want}, got {_shown(value)}")
    return number


def check_bool(value, name: str, *, optional: bool = False) -> bool | None:
    """`value` if it is true/false (not 1/0, not a string), else ConfigError naming `name`."""
    if value is None and optional:
        return None
    if isinstance(value, bool) or (type(value).__module__ == "numpy" and type(value).__name__ in ("bool", "bool_")):
        return bool(value)
    raise ConfigError(f"{name} must be true or false{' or null' if optional else ''}, got {_shown(value)}")


OPTION_KINDS = {
    "positive_int": lambda v, name, optional: check_int(v, name, minimum=1, optional=optional),
    "non_negative_int": lambda v, name, optional: check_int(v, name, minimum=0, optional=optional),
    "positive_float": lambda v, name, optional: check_float(v, name, minimum=0, exclusive_minimum=True,
                                                            optional=optional),
    "non_negative_float": lambda v, name, optional: check_float(v, name, minimum=0, optional=optional),
    "fraction": lambda v, name, optional: check_float(v, name, minimum=0, maximum=1, optional=optional),
    "bool": lambda v, name, optional: check_bool(v, name, optional=optional),
}


def _slot(config: Mapping, key: str) -> tuple[dict, str]:
    """The dict holding dotted `key` and the last key component; ConfigError if the key does not exist."""
    node, parts = config, key.split(".")
    for depth, part in enumerate(parts[:-1]):
        node = node.get(part) if isinstance(node, Mapping) else None
        if not isinstance(node, dict):
            raise ConfigError(f"unknown config key '{key}': '{'.'.join(parts[:depth + 1])}' is not a section")
    if not isinstance(node, dict) or parts[-1] not in node:
        raise ConfigError(f"unknown config key '{key}'")
    return node, parts[-1]


def _require(config, key, kind: str, optional: bool, source: str | None):
    node, last = _slot(config, key)
    name = f"{source + ': ' if source else ''}option '{key}'"
    node[last] = OPTION_KINDS[kind](node[last], name, optional)
    return node[last]


def validate_options(config: Mapping, spec: Mapping[str, str], source: str | None = None) -> Mapping:
    """Check (and normalise in place) every key of `spec` in `config`; returns `config`.

    `spec` maps a dotted key to a kind of OPTION_KINDS: positive_int, non_negative_int, positive_float,
    non_negative_float, fraction (a float in [0, 1]) or bool; a trailing '?' also accepts null (None), e.g.
    {"workers": "positive_int", "train.batch_size": "positive_int", "max_scenes": "positive_int?"}.
    The first bad key raises ConfigError: "option 'workers' must be an integer >= 1, got str 'four'".
    """
    for key, kind in spec.items():
        optional = kind.endswith("?")
        base = kind[:-1] if optional else kind
        if base not in OPTION_KINDS:
            raise ValueError(f"validate_options: unknown kind '{kind}' for '{key}' (known: {sorted(OPTION_KINDS)})")
        _require(config, key, base, optional, source)
    return config
