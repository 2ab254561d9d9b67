"""Lighting and weather looks of the synthetic cameras: sky, sun, haze, colour temperature and exposure.

A look is what a camera sees differently on a grey, a foggy or a low-sun day while the world itself stays the same:
the camera renderer reads it (camera.py), LiDAR does not (it sees geometry, not light). `DAY` is the look every log
had before looks existed, with exactly those constants, so a dataset with looks off renders as it always did.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class Look:
    """One camera look. Haze: a surface at distance d keeps exp(-d / haze_distance) of its colour and takes the rest
    from `haze_rgb` (contrast falls with distance); then every pixel is multiplied by `exposure` x `tint` (white
    balance: a warm tint raises red and lowers blue). Faces are shaded `ambient` + (1 - ambient) x cos(sun)."""

    name: str
    exposure: float
    tint: tuple[float, float, float]
    haze_rgb: tuple[float, float, float]
    haze_distance: float
    sky_top: tuple[float, float, float]
    sky_horizon: tuple[float, float, float]
    sun: tuple[float, float, float]   # direction towards the sun (ego frame; normalised by `sun_direction`)
    ambient: float

    @property
    def gain(self) -> np.ndarray:
        """(3,) per-channel factor applied to the finished image."""
        return self.exposure * np.asarray(self.tint, dtype=np.float64)

    @property
    def neutral(self) -> bool:
        """True when the gain is exactly 1: the image is left untouched (no rounding pass)."""
        return bool(np.all(self.gain == 1.0))

    def sun_direction(self) -> np.ndarray:
        sun = np.asarray(self.sun, dtype=np.float64)
        return sun / np.linalg.norm(sun)


DAY = Look("day", 1.0, (1.0, 1.0, 1.0), (178, 188, 196), 160.0, (96, 144, 206), (196, 210, 224),
           (0.35, 0.45, 0.82), 0.5)
LOOKS = (
    DAY,
    # flat grey light from above, a little cool, greyer sky and haze nearer
    Look("overcast", 0.88, (0.97, 1.0, 1.05), (170, 174, 180), 110.0, (150, 156, 164), (188, 191, 196),
         (0.2, 0.2, 0.96), 0.72),
    # low sun from the side: warm white balance, darker overall, long faces in shade, orange horizon
    Look("dusk", 0.75, (1.15, 0.96, 0.72), (206, 160, 128), 130.0, (78, 92, 150), (236, 170, 118),
         (0.85, -0.35, 0.2), 0.32),
    # fog: contrast halves every 28 m (haze distance 40 m), the sky is the fog itself
    Look("fog", 1.0, (1.0, 1.0, 1.0), (196, 198, 200), 40.0, (196, 198, 200), (196, 198, 200),
         (0.2, 0.3, 0.93), 0.7),
)
LOOK_WEIGHTS = (0.4, 0.2, 0.2, 0.2)
EXPOSURE_EV = 0.5  # a log's exposure varies by up to this many stops (factor 2^±0.5) around its look's


def draw_look(rng: np.random.Generator) -> Look:
    """A log's look and exposure: two draws from the log's sensor stream (only made when looks are on)."""
    look = LOOKS[int(rng.choice(len(LOOKS), p=LOOK_WEIGHTS))]
    return replace(look, exposure=look.exposure * float(2.0 ** rng.uniform(-EXPOSURE_EV, EXPOSURE_EV)))


def apply_gain(image: np.ndarray, look: Look) -> np.ndarray:
    """The image after exposure and white balance (rounded, clipped to 0-255); unchanged for a neutral look."""
    if look.neutral:
        return image
    return np.minimum(image * look.gain + 0.5, 255.0).astype(np.uint8)
