"""Each relay wall's running background, and a step's relative change against it.

The hidden person changes a relay wall's brightness by ~1e-3 to 1e-2 of itself; the wall's own
albedo texture and its lighting vary across it by tens of percent. A causal per-pixel mean of
the wall's past views, in its rectified frame, is that static scene:

    B_t = sum_k w_k I_k / sum_k w_k  over earlier views k,  w_k = exp(-(t - t_k) / time_s),
    relative_t = I_t / B_t - 1       where the pixel has at least ``min_views`` of weight.

``relative`` keeps the person's effect (against their recent mean) and divides the texture and
the lighting out: background subtraction as in passive NLOS imaging (Bouman et al. 2017,
"Turning corners into cameras"), causal so that it runs live. It is our addition to the
paper, whose MPP-T reads raw planes and was trained and tested in one room each; to read an
unseen room, the network needs the room divided out (measured: a linear probe on 25 cm cells
of the doorway's relay wall reads the person's position 10 % better than the mean position
from this causal ``relative``). A wall's background outlives its
leaving the view (the scene is static); walls unseen for ``forget_after_s`` are dropped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from perception.planes.difference import place
from perception.planes.options import BackgroundOptions
from perception.planes.rectify import WallGrid

F32 = NDArray[np.float32]


@dataclass
class _Wall:
    acc: F32  # (rows, cols, C + 1): weighted sum of intensities, then the sum of weights
    grid: WallGrid
    t: float


class WallBackgrounds:
    """Per wall ID, the running background in the wall's (growing) rectified grid."""

    def __init__(self, options: BackgroundOptions | None = None) -> None:
        self.options = options or BackgroundOptions()
        self._walls: dict[int, _Wall] = {}

    def __len__(self) -> int:
        return len(self._walls)

    def __contains__(self, plane_id: object) -> bool:
        return plane_id in self._walls

    def relative(self, plane_id: int, t: float, image: F32, valid: NDArray[np.bool_],
                 grid: WallGrid) -> F32:
        """``image / background - 1`` against the wall's earlier views (0 where it has too
        little background or ``valid`` is False); then folds ``image`` into the background."""
        o = self.options
        wall = self._walls.get(plane_id)
        rel = np.zeros(image.shape, np.float32)
        if wall is None:
            acc = np.zeros(image.shape[:2] + (image.shape[2] + 1,), np.float32)
        else:
            acc = _on_grid(wall, grid)
            total, weight = acc[..., :-1], acc[..., -1]
            ok = valid & (weight >= o.min_views) & (total > 0).all(-1)
            rel[ok] = image[ok] * weight[ok, None] / total[ok] - 1.0
            acc = acc * np.float32(math.exp(-max(t - wall.t, 0.0) / o.time_s))
        acc[..., :-1] += image * valid[..., None]
        acc[..., -1] += valid
        self._walls[plane_id] = _Wall(acc, grid, float(t))
        return rel

    def mean(self, plane_id: int, grid: WallGrid) -> tuple[F32, NDArray[np.bool_]] | None:
        """The wall's background on ``grid`` and where it has any view (registration's
        reference: one view is enough to align to); None before the wall's first view."""
        wall = self._walls.get(plane_id)
        if wall is None:
            return None
        acc = _on_grid(wall, grid)
        weight = acc[..., -1]
        seen = weight > 0
        out = np.zeros(acc.shape[:2] + (acc.shape[2] - 1,), np.float32)
        out[seen] = acc[seen, :-1] / weight[seen, None]
        return out, seen

    def covered(self, plane_id: int, grid: WallGrid) -> NDArray[np.bool_]:
        """Which pixels of ``grid`` have a background now (at least ``min_views`` of weight;
        the decay to the next view's time not applied): where ``relative`` would be defined."""
        wall = self._walls.get(plane_id)
        if wall is None:
            return np.zeros(grid.shape, bool)
        acc = _on_grid(wall, grid)
        return (acc[..., -1] >= self.options.min_views) & (acc[..., :-1] > 0).all(-1)

    def prune(self, t: float) -> None:
        """Drop the backgrounds of walls unseen for ``forget_after_s``."""
        limit = self.options.forget_after_s
        self._walls = {k: w for k, w in self._walls.items() if t - w.t <= limit}


def _on_grid(wall: _Wall, grid: WallGrid) -> F32:
    """The wall's accumulator on ``grid``: when the wall's frame grew, old pixels keep their
    place (``difference.place``)."""
    if wall.grid == grid:
        return wall.acc
    acc, _ = place(wall.acc, wall.acc[..., -1] > 0, wall.grid.offset_in(grid), grid.shape)
    return acc
