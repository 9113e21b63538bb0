"""Safety geometry: footprint overlap of two vehicles in the plane (collisions).

Safety (6) is the distance between vehicle centres in the plane, ``||x_i - x_j|| > delta``
(docs/design.md, note 7).  Because delta = 1.8 m alone lets car bodies overlap, a *collision* is
reported separately: the two oriented rectangles (length x width) intersect.  The test is the
separating-axis theorem on the four edge normals; a cheap centre-distance rejection comes
first, so the test costs almost nothing for vehicles far apart.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def rectangles_overlap(x1: float, y1: float, th1: float, x2: float, y2: float, th2: float,
                       half_length: float, half_width: float) -> bool:
    """True if two equal oriented rectangles (centres [m], headings [rad]) intersect."""
    dx, dy = x2 - x1, y2 - y1
    if dx * dx + dy * dy > 4.0 * (half_length * half_length + half_width * half_width):
        return False
    c1, s1, c2, s2 = np.cos(th1), np.sin(th1), np.cos(th2), np.sin(th2)
    # axes: heading and normal of each rectangle
    axes = ((c1, s1), (-s1, c1), (c2, s2), (-s2, c2))
    for ax, ay in axes:
        # projection radius of each rectangle onto the axis
        r1 = half_length * abs(c1 * ax + s1 * ay) + half_width * abs(-s1 * ax + c1 * ay)
        r2 = half_length * abs(c2 * ax + s2 * ay) + half_width * abs(-s2 * ax + c2 * ay)
        if abs(dx * ax + dy * ay) > r1 + r2:
            return False
    return True


@njit(cache=True)
def overlap_matrix(poses: np.ndarray, present: np.ndarray, half_length: float,
                   half_width: float) -> np.ndarray:
    """(n, n) bool: which pairs of present vehicles overlap; ``poses`` is (n, 3)."""
    n = poses.shape[0]
    out = np.zeros((n, n), dtype=np.bool_)
    for i in range(n):
        if not present[i]:
            continue
        for j in range(i + 1, n):
            if present[j] and rectangles_overlap(poses[i, 0], poses[i, 1], poses[i, 2],
                                                 poses[j, 0], poses[j, 1], poses[j, 2],
                                                 half_length, half_width):
                out[i, j] = out[j, i] = True
    return out
