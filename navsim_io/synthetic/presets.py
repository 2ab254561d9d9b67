"""Dataset presets: how many logs, how long, which image and LiDAR resolution.

`tiny` is for tests (seconds), `default` is the embedded training / evaluation set of the main job (a few minutes
on 2 cores, a few hundred MB), `large` is for longer experiments. Only the three front cameras the agents use get
the full preset resolution; the other five are rendered small, which keeps the dataset small without dropping
any camera from the schema.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from navsim_io.synthetic.lidar import LidarSpec
from navsim_io.synthetic.simulation import TrafficConfig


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


PRESETS = {
    "tiny": Preset("tiny", 1, 1, 30, (144, 256), (36, 64), LidarSpec(rings=16, azimuth_steps=360, max_range=60.0),
                   TrafficConfig(pedestrians=40)),
    "default": Preset("default", 40, 12, 40, (270, 480), (90, 160), LidarSpec(rings=16, azimuth_steps=400,
                                                                              max_range=64.0)),
    "large": Preset("large", 160, 40, 60, (360, 640), (144, 256), LidarSpec(rings=32, azimuth_steps=1024)),
}


def get_preset(name: str, **overrides) -> Preset:
    """A preset by name, optionally with fields replaced (e.g. train_logs=3)."""
    if name not in PRESETS:
        raise ValueError(f"unknown synthetic preset {name!r}; choose one of {sorted(PRESETS)}")
    return replace(PRESETS[name], **overrides) if overrides else PRESETS[name]
