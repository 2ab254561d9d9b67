"""Dataset presets: how many logs, how long, which image and LiDAR resolution.

`tiny` is for tests (seconds), `default` is the embedded training / evaluation set of the main job (a few minutes
on 2 cores, a few hundred MB), `large` is for longer experiments. Only the three front cameras the agents use get
the full preset resolution; the other five are rendered small, which keeps the dataset small without dropping
any camera from the schema.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, is_dataclass, replace
from typing import Any, Callable, Mapping

from navsim_io.config import ConfigError, check_bool, check_float, check_int
from navsim_io.synthetic.lidar import LidarSpec
from navsim_io.synthetic.simulation import TrafficConfig

# One scene spans NUM_HISTORY + NUM_FUTURE = 4 + 10 frames of a log: a shorter log has no scene at all. (The writer
# owns those constants and imports this module, so the sum is repeated here; tests/test_synthetic_faults.py checks
# that the two agree.)
MIN_FRAMES_PER_LOG = 4 + 10


# ------------------------------------------------------------------------------------- validation: key -> rule
# Every size / count of a preset and of tools/make_synthetic.py is declared once, in the tables below; a rule is
# navsim_io.config's shared check (check_int / check_float: strings refused, an integral float accepted as its int)
# with this key's bounds, and true / false refused too (check_int alone takes them as 1 / 0). `apply_rules` runs a
# table and returns the normalised values; the first bad value raises ConfigError naming its (dotted) key.

Rule = Callable[[Any, str], Any]  # (value, name for the message) -> normalised value, or ConfigError


def int_rule(minimum: int | None = None, maximum: int | None = None, optional: bool = False,
             why: str = "") -> Rule:
    def rule(value: Any, name: str) -> int | None:
        if isinstance(value, bool):  # check_int would take true as 1 (bool is a numbers.Real)
            bounds = f" >= {minimum}" if maximum is None else f" in [{minimum}, {maximum}]"
            raise ConfigError(f"{name}{why} must be an integer{bounds if minimum is not None else ''}, got {value!r}")
        return check_int(value, name + why, minimum=minimum, maximum=maximum, optional=optional)
    return rule


def float_rule(minimum: float | None = None, maximum: float | None = None, exclusive_minimum: bool = False,
               below_maximum: bool = False, optional: bool = False) -> Rule:
    """A finite float in the bounds; `below_maximum` excludes the maximum itself (e.g. a dropout rate < 1);
    `optional` also takes None (a tool key left unset)."""
    def rule(value: Any, name: str) -> float | None:
        if optional and value is None:
            return None
        number = check_float(value, name, minimum=minimum, maximum=maximum, exclusive_minimum=exclusive_minimum)
        if below_maximum and number >= maximum:
            raise ConfigError(f"{name} must be a finite number below {maximum}, got {value!r}")
        return number
    return rule


def image_hw_rule(value: Any, name: str) -> tuple[int, int]:
    if not isinstance(value, (tuple, list)) or len(value) != 2:
        raise ConfigError(f"{name} must be a pair [height, width] of positive integers, got {value!r}")
    positive = int_rule(1)
    return positive(value[0], f"{name}[0] (height)"), positive(value[1], f"{name}[1] (width)")


FRAMES_WHY = f" (one scene is {MIN_FRAMES_PER_LOG} frames: 4 history + 10 future)"
PROBABILITY = float_rule(0.0, 1.0)

PRESET_RULES: dict[str, Rule] = {
    # a split may be empty (tools/bench_synthetic.py makes test logs only), the dataset may not: Preset.__post_init__
    "train_logs": int_rule(0),
    "val_logs": int_rule(0),
    "test_logs": int_rule(0),
    "frames_per_log": int_rule(MIN_FRAMES_PER_LOG, why=FRAMES_WHY),
    "front_hw": image_hw_rule,
    "other_hw": image_hw_rule,
    "jpeg_quality": int_rule(1, 100),
    "lidar.rings": int_rule(1),
    "lidar.azimuth_steps": int_rule(1),
    "lidar.min_elevation_deg": float_rule(-90.0, 90.0),
    "lidar.max_elevation_deg": float_rule(-90.0, 90.0),
    "lidar.max_range": float_rule(0.0, exclusive_minimum=True),
    "lidar.range_noise": float_rule(0.0),
    "lidar.dropout": float_rule(0.0, 1.0, below_maximum=True),
    "traffic.density": float_rule(0.0),
    "traffic.pedestrians": int_rule(0),
    "traffic.lead_prob": PROBABILITY,
    "traffic.lead_brake_prob": PROBABILITY,
    "traffic.brake_prob": PROBABILITY,
    "traffic.cut_in_prob": PROBABILITY,
    "traffic.jaywalker_prob": PROBABILITY,
    "traffic.start_stopped_prob": PROBABILITY,
}


def _lookup(values: Any, key: str) -> Any:
    for part in key.split("."):
        values = getattr(values, part) if is_dataclass(values) else values[part]
    return values


def apply_rules(values: Any, rules: Mapping[str, Rule], source: str = "") -> dict[str, Any]:
    """{key: normalised value} for every key of `rules` (dotted keys reach into mappings and dataclasses); the
    first value that breaks its rule raises ConfigError "<source>option '<key>' must be ..."."""
    return {key: rule(_lookup(values, key), f"{source}option '{key}'") for key, rule in rules.items()}


@dataclass(frozen=True)
class SceneryConfig:
    """Camera looks (looks.py: day, overcast, dusk, fog and a per-log exposure) and roadside occluders (roadside.py:
    buildings, walls, parked trucks). Off in the dataclass (then no draw is spent on them); every preset turns both
    on."""

    looks: bool = False
    occluders: bool = False


@dataclass(frozen=True)
class Preset:
    name: str
    train_logs: int
    test_logs: int
    frames_per_log: int
    front_hw: tuple[int, int]
    other_hw: tuple[int, int]
    lidar: LidarSpec
    traffic: TrafficConfig = field(default_factory=TrafficConfig)
    jpeg_quality: int = 88
    val_logs: int = 0  # held-out trainval logs of the navval split (filtered like navtest)
    scenery: SceneryConfig = field(default_factory=SceneryConfig)

    def __post_init__(self) -> None:
        """Every size and count is checked (and normalised, e.g. 30.0 -> 30) whenever a preset is built, also by
        `replace` / get_preset's overrides; ConfigError naming the field otherwise."""
        where = f"synthetic preset '{self.name}': "
        clean = apply_rules(self, PRESET_RULES, where)
        nested: dict[str, dict[str, Any]] = {}
        for key, value in clean.items():
            if "." in key:
                section, sub = key.split(".", 1)
                nested.setdefault(section, {})[sub] = value
            else:
                object.__setattr__(self, key, value)  # frozen: the dataclass idiom for __post_init__
        for section, values in nested.items():
            object.__setattr__(self, section, replace(getattr(self, section), **values))
        if self.train_logs + self.test_logs < 1:  # navval alone is no dataset
            raise ConfigError(f"{where}train_logs + test_logs must be at least 1, got {self.train_logs} + "
                              f"{self.test_logs} (the dataset would be empty)")
        if self.lidar.min_elevation_deg >= self.lidar.max_elevation_deg:
            raise ConfigError(f"{where}lidar.min_elevation_deg ({self.lidar.min_elevation_deg}) must be below "
                              f"lidar.max_elevation_deg ({self.lidar.max_elevation_deg})")


# Sizes (docs/synthetic_world.md has the measured scene counts and times): navtest keeps roughly a third of a test
# log's windows (near-static and constant-velocity-solved scenes go, then the command mix is matched to navtrain's),
# so the default's 64 test logs give >= 500 navtest scenes from >= 30 logs; navval is the same filter on 16 held-out
# trainval logs (model choices are made there, never on navtest).
# The traffic of the default and large worlds: cutters in 40 % of the logs, MOBIL lane changes of all traffic and a
# jaywalker in 10 % of the logs; with cutters at 0.3 the default navtest had 4.6 % cut-in scenes, at 0.4 every
# scenario kind (cut-in, occluded lead, junction turn, lane change, ...) is >= 5 % (docs/synthetic_world.md,
# 'Measured').
HARDER_TRAFFIC = TrafficConfig(cut_in_prob=0.4, lane_changes=True, jaywalker_prob=0.1)
SCENERY_ON = SceneryConfig(looks=True, occluders=True)  # every preset has the looks and the occluders
PRESETS = {
    "tiny": Preset("tiny", 1, 1, 30, (144, 256), (36, 64), LidarSpec(rings=16, azimuth_steps=360, max_range=60.0),
                   TrafficConfig(pedestrians=40, lane_changes=True, cut_in_prob=0.6, jaywalker_prob=1.0), val_logs=1,
                   scenery=SCENERY_ON),
    "default": Preset("default", 48, 64, 40, (270, 480), (90, 160), LidarSpec(rings=16, azimuth_steps=400,
                                                                              max_range=64.0),
                      HARDER_TRAFFIC, val_logs=16, scenery=SCENERY_ON),
    "large": Preset("large", 160, 120, 60, (360, 640), (144, 256), LidarSpec(rings=32, azimuth_steps=1024),
                    HARDER_TRAFFIC, val_logs=40, scenery=SCENERY_ON),
}


def preset_name_rule(value: Any, name: str) -> str:
    if not isinstance(value, str) or value not in PRESETS:
        raise ConfigError(f"{name} must be one of the synthetic presets {', '.join(sorted(PRESETS))}, "
                          f"got {value!r}")
    return value


def out_rule(value: Any, name: str) -> str | None:
    if value is not None and (not isinstance(value, str) or not value.strip()):
        raise ConfigError(f"{name} must be a directory path (or null for the default data dir), got {value!r}")
    return value


# tools/make_synthetic.py's keys. Its logs overrides must be positive: every consumer reads navtrain and navtest.
TOOL_RULES: dict[str, Rule] = {
    "preset": preset_name_rule,
    "seed": int_rule(0),
    "workers": int_rule(1),
    "out": out_rule,
    "train_logs": int_rule(1, optional=True),
    "val_logs": int_rule(0, optional=True),
    "test_logs": int_rule(1, optional=True),
    "frames_per_log": int_rule(MIN_FRAMES_PER_LOG, optional=True, why=FRAMES_WHY),
    "looks": lambda value, name: check_bool(value, name, optional=True),
    "occluders": lambda value, name: check_bool(value, name, optional=True),
    "cut_ins": float_rule(0.0, 1.0, optional=True),
    "lane_changes": lambda value, name: check_bool(value, name, optional=True),
    "jaywalkers": float_rule(0.0, 1.0, optional=True),
}
# make_synthetic's traffic switches -> TrafficConfig fields
TRAFFIC_SWITCHES = {"cut_ins": "cut_in_prob", "lane_changes": "lane_changes", "jaywalkers": "jaywalker_prob"}


def get_preset(name: str, /, **overrides) -> Preset:
    """A preset by name, optionally with fields replaced (e.g. train_logs=3); ConfigError (a ValueError) for an
    unknown name, an unknown field or a value that breaks PRESET_RULES, naming it."""
    if not isinstance(name, str) or name not in PRESETS:
        raise ConfigError(f"unknown synthetic preset {name!r}; choose one of {', '.join(sorted(PRESETS))}")
    known = [f.name for f in fields(Preset) if f.name != "name"]  # a preset keeps its name
    unknown = sorted(set(overrides) - set(known))
    if unknown:
        raise ConfigError(f"synthetic preset '{name}': unknown field(s) {unknown} (known: {', '.join(known)})")
    return replace(PRESETS[name], **overrides) if overrides else PRESETS[name]


def tool_preset(cfg: dict[str, Any]) -> Preset:
    """The preset tools/make_synthetic.py asks for: its keys checked against TOOL_RULES (and written back into `cfg`
    normalised), then the logs / frames / scenery / traffic overrides applied (the result is checked against
    PRESET_RULES)."""
    cfg.update(apply_rules(cfg, TOOL_RULES))
    overrides = {k: cfg[k] for k in ("train_logs", "val_logs", "test_logs", "frames_per_log") if cfg[k] is not None}
    switches = {k: cfg[k] for k in ("looks", "occluders") if cfg[k] is not None}
    if switches:
        overrides["scenery"] = replace(PRESETS[cfg["preset"]].scenery, **switches)
    traffic = {field: cfg[key] for key, field in TRAFFIC_SWITCHES.items() if cfg[key] is not None}
    if traffic:
        overrides["traffic"] = replace(PRESETS[cfg["preset"]].traffic, **traffic)
    return get_preset(cfg["preset"], **overrides)
