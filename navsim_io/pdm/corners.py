"""Oriented-box corners for the scorer's hot path: `geometry.box_corners`' arithmetic, compiled.

The scorer builds corners of every ego state and every observed box per scene; for those small arrays NumPy's
per-call overhead dominated. The caller computes cos/sin of the headings with NumPy (the same calls as
`box_corners`), so the points are bit-identical to it.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _write_points(cx, cy, cos_h, sin_h, length, width, out) -> None:
    """out[i, :4] = FL, RL, RR, FR of box i (flat (n,) inputs); out[i, 4], if out has 5 points, its centre."""
    for i in range(cx.shape[0]):
        hl, hw = length[i] / 2.0, width[i] / 2.0
        for k, (lx, ly) in enumerate(((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))):
            out[i, k, 0] = cx[i] + cos_h[i] * lx - sin_h[i] * ly
            out[i, k, 1] = cy[i] + sin_h[i] * lx + cos_h[i] * ly
        if out.shape[1] == 5:
            out[i, 4, 0], out[i, 4, 1] = cx[i], cy[i]


def box_points(cx, cy, cos_h, sin_h, length, width, with_centre: bool = False) -> np.ndarray:
    """(..., 4, 2) corners FL, RL, RR, FR of boxes centred at (cx, cy) with heading cos/sin, length and width, all
    float64 arrays of one shape (...), plus the centre as a fifth point if `with_centre`."""
    out = np.empty(cx.shape + (5 if with_centre else 4, 2))
    _write_points(*(v.reshape(-1) for v in (cx, cy, cos_h, sin_h, length, width)), out.reshape(-1, *out.shape[-2:]))
    return out
