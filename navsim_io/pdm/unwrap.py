"""np.unwrap's step for compiled kernels: the correction one heading difference adds to the running sum.

The observation and the pose interpolation unwrap short heading sequences inside numba loops; this is NumPy's
arithmetic (period 2 pi, discont pi, +pi kept at the ambiguous boundary), so their results are bit-identical to
`np.unwrap`.
"""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True)
def unwrap_correction(dd: float) -> float:
    """The term np.unwrap adds to the running correction for a difference `dd` to the previous angle."""
    if abs(dd) < math.pi:
        return 0.0
    ddmod = (dd + math.pi) % (2.0 * math.pi) - math.pi
    if ddmod == -math.pi and dd > 0:
        ddmod = math.pi
    return ddmod - dd
