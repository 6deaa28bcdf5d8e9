"""The coarse search's rotations: the Euler grid and its distinct rotations.

With angles ``k * 45 deg`` the 512 Euler triples hold only 208 distinct rotations (gimbal lock
at pitch ``+-90 deg`` folds 128 triples into 16; ``(r, p, y) = (r + 180, 180 - p, y + 180)``
pairs up the other 384). Scoring each distinct rotation once keeps duplicates out of the top k;
``grid_to_distinct`` maps every triple back.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def euler_grid(steps: int = 8) -> np.ndarray:
    """``(steps^3, 3)`` radians ``(roll, pitch, yaw)``, each ``k * 2 pi / steps``, roll slowest."""
    ang = np.arange(steps) * (2.0 * np.pi / steps)
    return np.stack(np.meshgrid(ang, ang, ang, indexing="ij"), axis=-1).reshape(-1, 3)


def distinct_grid_rotations(
    steps: int = 8,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The distinct rotations of the Euler grid.

    Returns:
        ``(euler (G^3, 3), rotations (R, 3, 3), grid_to_distinct (G^3,), first_grid_index (R,))``;
        ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (scipy's extrinsic ``"xyz"``); distinct rotations are
        numbered in the order of their first grid triple.
    """
    euler = euler_grid(steps)
    mats = Rotation.from_euler("xyz", euler).as_matrix()
    keys = np.round(mats.reshape(len(mats), 9), 6) + 0.0  # + 0.0 folds -0.0 into 0.0
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    # renumber the unique rows by first occurrence in the grid
    order = np.argsort(first, kind="stable")
    renum = np.empty_like(order)
    renum[order] = np.arange(len(order))
    first_sorted = first[order]
    return euler, mats[first_sorted], renum[inverse], first_sorted
