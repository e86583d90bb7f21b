"""Which planes the network reads: the walls nearest the hidden space first.

The paper feeds its network "the three largest planes", in scenes where every relay wall
faces the hidden person. In PathFinder's occluded scenes most of the camera's walls do not:
the hall's walls see the hidden room only through an opening, and the person changes them by
~1e-4 of their brightness, while the hidden room's own walls (seen through that opening, often
small in the image) change by ~1e-2 (the data set generator's per-plane probes,
``meta.signal_relative_by_plane``, on the default scenario). Ranking by size alone fed the
network the hall's walls in most steps. So planes are ranked by what their signal scales with:

1. walls that face the hidden space's centre (its floor point lies in front of them) before
   walls that turn their back on it (the wall between the spaces, seen from the hall);
2. then by the horizontal distance from that centre to the middle of the plane's grid (the
   person's effect on a wall falls off with the inverse square of the distance);
3. ties by valid pixels, larger first.

The same order serves training (``NlosStepDataset``), the generator's stored planes and the
closed loop (``PerceptionPipeline``), so the network reads at run time what it learned on.
Without a hidden-space centre the order is the paper's: largest first.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray


def plane_order(world_from_plane: ArrayLike, size_m: ArrayLike, valid_px: ArrayLike,
                hidden_center: Sequence[float] | None) -> NDArray[np.int64]:
    """Indices of planes (P, 4, 4 poses; P, 2 sizes; P valid pixels) in reading order."""
    T = np.asarray(world_from_plane, float).reshape(-1, 4, 4)
    size = np.asarray(size_m, float).reshape(-1, 2)
    px = np.asarray(valid_px, float).reshape(-1)
    if len(T) != len(size) or len(T) != len(px):
        raise ValueError(f"plane_order: {len(T)} poses, {len(size)} sizes, {len(px)} counts")
    if hidden_center is None:
        return np.lexsort((np.arange(len(px)), -px))
    c = np.asarray(hidden_center, float)[:2]
    # Middle of the plane's grid: origin (bottom-left) plus half the width along u.
    mid = T[:, :2, 3] + 0.5 * size[:, :1] * T[:, :2, 0]
    facing = np.einsum("pi,pi->p", T[:, :2, 2], c - T[:, :2, 3]) > 0.0
    dist = np.linalg.norm(mid - c, axis=1)
    return np.lexsort((np.arange(len(px)), -px, dist, ~facing))
