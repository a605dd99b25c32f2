"""Project world points onto the sagittal plane (x, z).

After the strip crop every point is within a few centimetres of the foot's sagittal plane, so the
paper drops y: the projection is orthographic along world y.
"""

from __future__ import annotations

import numpy as np


def project_sagittal(points_world: np.ndarray) -> np.ndarray:
    """(N, 3) world points to (N, 2) sagittal (x, z), metres, float64.

    Examples
    --------
    >>> project_sagittal(np.array([[0.5, 0.02, 0.08]])).tolist()
    [[0.5, 0.08]]
    """
    p = np.asarray(points_world)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points_world: expected shape (N, 3), got {p.shape}")
    return np.ascontiguousarray(p[:, (0, 2)], dtype=np.float64)
