"""Rectification: each tracked wall warped into its own fronto-parallel wall frame.

The wall frame (house plan): origin at a wall corner -- the bottom-left corner of the part of
the wall seen so far --, u along the wall, v up, n out of the wall into the room. Pixels are
``resolution_m`` squares; row 0 is the top (v = height), column 0 is u = 0. A rectified pixel
maps to the colour image by the plane-induced homography

    H = K [r1_c  r2_c  o_c] S

with ``[r1_c r2_c o_c]`` the wall axes u, v and origin in the colour camera (from the VIO
pose and the tracked plane) and ``S`` the pixel -> metres map of the wall grid; one
``cv2.warpPerspective`` per wall samples the image. So the same wall point lands on the same
pixel in successive frames, up to the pose and plane errors (measured by the planes bench).

Stability: the grid lives on the track's fixed anchor and only grows, in whole pixels (in
steps of ``grow_step_px``), so growing moves the reported origin by whole pixels and old
rectified images are re-placed exactly (``difference.place``). Anti-aliasing: when a wall pixel
covers several image pixels the image is taken from the pyramid level whose pixels are about
a wall pixel in size (``cv2.pyrDown``), so a wall pixel averages rather than aliases.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from perception.camera import PinholeCamera
from perception.geometry import se3, se3_inv
from perception.planes.options import RectifyOptions
from perception.planes.track import Track

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
BoolImage = NDArray[np.bool_]


@dataclass(frozen=True)
class WallGrid:
    """Pixel bounds of a wall frame on its anchor: columns ``[c0, c1)`` along u, rows
    ``[r0, r1)`` along v, in units of ``res`` metres."""

    c0: int
    c1: int
    r0: int
    r1: int
    res: float

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) of the rectified image."""
        return self.r1 - self.r0, self.c1 - self.c0

    def offset_in(self, bigger: WallGrid) -> tuple[int, int]:
        """(row, col) of this grid's pixel (0, 0) in ``bigger`` (rows count down from v max)."""
        return bigger.r1 - self.r1, self.c0 - bigger.c0


class ImagePyramid:
    """Lazily built pyrDown levels of one linear float image."""

    def __init__(self, image: F32, max_level: int = 3) -> None:
        self.levels = [image]
        self.max_level = max_level
        self.channels = image.shape[2] if image.ndim == 3 else 1

    def level(self, k: int) -> F32:
        """Level ``k`` (0 = full resolution), pixel i centred at full-res 2^k i."""
        k = min(k, self.max_level)
        while len(self.levels) <= k:
            self.levels.append(cv2.pyrDown(self.levels[-1]))
        return self.levels[k]


def world_from_plane(track: Track, grid: WallGrid) -> F64:
    """The wall frame: axes (u, v, n), origin at the grid's bottom-left corner."""
    ax = track.frame.axes
    origin = track.frame.anchor + grid.c0 * grid.res * ax[:, 0] + grid.r0 * grid.res * ax[:, 1]
    return se3(ax, origin)


def rect_to_plane(grid: WallGrid) -> F64:
    """3x3 map from rectified pixel (col, row, 1) to wall coordinates (u, v, 1) in metres."""
    rows, _ = grid.shape
    r = grid.res
    return np.array([[r, 0.0, 0.5 * r], [0.0, -r, (rows - 0.5) * r], [0.0, 0.0, 1.0]])


class WallRectifier:
    """Grids per wall (growing only) and the warp of a frame into them."""

    def __init__(self, color: PinholeCamera, options: RectifyOptions | None = None) -> None:
        self.color = color
        self.options = options or RectifyOptions()
        self.grids: dict[int, WallGrid] = {}

    def update_grid(self, track: Track) -> WallGrid:
        """The wall's grid, grown (in whole steps, within the size cap) to its known extent."""
        o = self.options
        res = o.resolution_m
        u0, u1, v0, v1 = track.frame.extent
        need = (int(np.floor(u0 / res)), int(np.ceil(u1 / res)),
                int(np.floor(v0 / res)), int(np.ceil(v1 / res)))
        max_c = max(1, round(o.max_size_m[0] / res))
        max_r = max(1, round(o.max_size_m[1] / res))
        g = self.grids.get(track.plane_id)
        if g is None:
            c0, c1, r0, r1 = need
            c1, r1 = max(c1, c0 + 1), max(r1, r0 + 1)
            # Over-size at first sight: keep the middle.
            if c1 - c0 > max_c:
                c0 = (c0 + c1) // 2 - max_c // 2
                c1 = c0 + max_c
            if r1 - r0 > max_r:
                r0 = (r0 + r1) // 2 - max_r // 2
                r1 = r0 + max_r
        else:
            step = o.grow_step_px
            c0, c1, r0, r1 = g.c0, g.c1, g.r0, g.r1
            if need[0] < c0:
                c0 = max(c0 - step * -(-(c0 - need[0]) // step), c1 - max_c)
            if need[1] > c1:
                c1 = min(c1 + step * -(-(need[1] - c1) // step), c0 + max_c)
            if need[2] < r0:
                r0 = max(r0 - step * -(-(r0 - need[2]) // step), r1 - max_r)
            if need[3] > r1:
                r1 = min(r1 + step * -(-(need[3] - r1) // step), r0 + max_r)
        grid = WallGrid(c0, c1, r0, r1, res)
        self.grids[track.plane_id] = grid
        return grid

    def homography(self, track: Track, grid: WallGrid, world_from_color: F64,
                   shift_px: tuple[float, float] = (0.0, 0.0)) -> F64:
        """3x3 map from rectified pixels to colour-image pixels (full resolution)."""
        M = se3_inv(world_from_color) @ world_from_plane(track, grid)
        A = M[:3][:, [0, 1, 3]]
        return self.color.K @ A @ rect_to_plane(grid) @ _shift(shift_px)

    def rectify(self, track: Track, grid: WallGrid, mask: BoolImage, pyramid: ImagePyramid,
                world_from_color: F64, shift_px: tuple[float, float] = (0.0, 0.0)
                ) -> tuple[F32, BoolImage]:
        """The wall's rectified linear image (rows, cols, 3; zero off the mask) and which of
        its pixels the frame sees on the wall. ``shift_px`` (col, row) samples each wall pixel
        that far along the grid (a registration's correction of the pose)."""
        o = self.options
        rows, cols = grid.shape
        image = np.zeros((rows, cols, pyramid.channels), np.float32)
        valid = np.zeros((rows, cols), bool)
        M = se3_inv(world_from_color) @ world_from_plane(track, grid)
        A = M[:3][:, [0, 1, 3]] @ rect_to_plane(grid) @ _shift(shift_px)  # rect px -> camera
        H = self.color.K @ A
        box = _mask_box(mask)
        region = _rect_region(H, A, box, rows, cols) if box is not None else None
        if region is None:
            return image, valid
        # Only the part of the grid the mask can land on is computed and warped (the wall's
        # grid grows with everything seen so far; one view sees a fraction of it).
        r0, r1, c0, c1 = region
        jj = np.arange(c0, c1, dtype=np.float32)[None, :]
        ii = np.arange(r0, r1, dtype=np.float32)[:, None]
        A32 = A.astype(np.float32)
        x = A32[0, 0] * jj + A32[0, 1] * ii + A32[0, 2]
        y = A32[1, 0] * jj + A32[1, 1] * ii + A32[1, 2]
        z = A32[2, 0] * jj + A32[2, 1] * ii + A32[2, 2]
        n_c = M[:3, 2].astype(np.float32)
        dot = np.abs(n_c[0] * x + n_c[1] * y + n_c[2] * z)
        dist2 = x * x + y * y + z * z
        cos_max = np.float32(np.cos(np.radians(o.max_incidence_deg)))
        seen = (z > 1e-3) & (dot * dot > cos_max * cos_max * dist2)
        ss = o.supersample
        level = self._level(z[seen]) if o.antialias else 0
        erode = o.erode_px * (2 ** level)
        # The mask is cropped to its box (grown by the erosion's reach, so eroding the crop is
        # eroding the image) and the sub-grid sampled through H composed with both offsets.
        y0, y1, x0, x1 = box
        pad = erode + 1
        y0, x0 = max(y0 - pad, 0), max(x0 - pad, 0)
        y1, x1 = min(y1 + pad, mask.shape[0]), min(x1 + pad, mask.shape[1])
        mask_u8 = mask[y0:y1, x0:x1].astype(np.uint8)
        if erode > 0:
            mask_u8 = cv2.erode(mask_u8, cv2.getStructuringElement(
                cv2.MORPH_ELLIPSE, (2 * erode + 1, 2 * erode + 1)))
        size = (c1 - c0, r1 - r0)
        T = np.array([[1.0, 0, c0], [0, 1.0, r0], [0, 0, 1.0]])  # sub-grid -> grid pixels
        crop = np.array([[1.0, 0, -x0], [0, 1.0, -y0], [0, 0, 1.0]])  # image -> crop pixels
        warped_mask = cv2.warpPerspective(mask_u8, crop @ H @ T, size,
                                          flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        sub_valid = seen & warped_mask.astype(bool)
        if not sub_valid.any():
            return image, valid
        s = 2.0 ** -level
        P = np.array([[s, 0, 0], [0, s, 0], [0, 0, 1.0]])  # full-res -> level pixels
        # ss x ss samples per wall pixel, at the centres of its sub-pixels, then their mean: a
        # box filter of the wall pixel on top of the level's blur (a finer level instead, as
        # sharp as the samples, measured a smaller change of a static textured wall between
        # views but is more sensitive to misalignment, which real poses have)
        half = 0.5 / ss - 0.5
        S = np.array([[1.0 / ss, 0, half], [0, 1.0 / ss, half], [0, 0, 1.0]])
        # (replicated border: a wall pixel at the image's edge samples past the last pixel
        # centre, and a constant 0 there would darken it)
        img = cv2.warpPerspective(pyramid.level(level), P @ H @ T @ S,
                                  (size[0] * ss, size[1] * ss),
                                  flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                  borderMode=cv2.BORDER_REPLICATE)
        img = img.reshape(r1 - r0, ss, c1 - c0, ss, -1).mean(axis=(1, 3), dtype=np.float32)
        img[~sub_valid] = 0
        image[r0:r1, c0:c1] = img
        valid[r0:r1, c0:c1] = sub_valid
        return image, valid

    def _level(self, z_seen: NDArray) -> int:
        """Pyramid level at which an image pixel is about as big as a wall pixel."""
        if len(z_seen) == 0:
            return 0
        # Image pixels per wall pixel along each axis ~ f res / z (times a foreshortening
        # factor); the median over the visible part decides, conservatively (the larger
        # pixels are the oblique ones, which the level must not over-blur). ~4000 samples
        # are plenty for a median.
        f = np.sqrt(self.color.fx * self.color.fy)
        z_med = float(np.median(z_seen[::max(1, len(z_seen) // 4000)]))
        ratio = f * self.options.resolution_m / z_med
        return int(np.clip(np.floor(np.log2(max(ratio, 1.0))), 0, 3))


def _shift(shift_px: tuple[float, float]) -> F64:
    """3x3 translation of rectified pixels by (col, row)."""
    return np.array([[1.0, 0.0, shift_px[0]], [0.0, 1.0, shift_px[1]], [0.0, 0.0, 1.0]])


def _mask_box(mask: BoolImage) -> tuple[int, int, int, int] | None:
    """Rows [y0, y1) and columns [x0, x1) of the mask's bounding box; None when empty."""
    rows = np.flatnonzero(mask.any(axis=1))
    if len(rows) == 0:
        return None
    cols = np.flatnonzero(mask[rows[0]:rows[-1] + 1].any(axis=0))
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


def _rect_region(H: F64, A: F64, box: tuple[int, int, int, int], rows: int, cols: int
                 ) -> tuple[int, int, int, int] | None:
    """Rows [r0, r1) and columns [c0, c1) of the grid whose pixels can sample the image box.

    The box's corners are taken back to the wall by H^-1 where the wall is in front of the
    camera along their rays; a box corner whose ray misses the wall (the wall seen obliquely,
    its horizon inside the box) leaves the whole grid in play.
    """
    y0, y1, x0, x1 = box
    # Pixel squares: centres x0 .. x1 - 1 cover [x0 - 0.5, x1 - 0.5].
    corners = np.array([[x0 - 0.5, x0 - 0.5, x1 - 0.5, x1 - 0.5],
                        [y0 - 0.5, y1 - 0.5, y0 - 0.5, y1 - 0.5], [1.0, 1.0, 1.0, 1.0]])
    try:
        q = np.linalg.solve(H, corners)
    except np.linalg.LinAlgError:
        return 0, rows, 0, cols
    with np.errstate(divide="ignore", invalid="ignore"):
        rc = q[:2] / q[2]
    z = A[2] @ np.vstack([rc, np.ones(4)])
    if not (np.all(np.isfinite(rc)) and np.all(z > 0)):
        return 0, rows, 0, cols
    c0 = max(int(np.floor(rc[0].min())) - 1, 0)
    c1 = min(int(np.ceil(rc[0].max())) + 2, cols)
    r0 = max(int(np.floor(rc[1].min())) - 1, 0)
    r1 = min(int(np.ceil(rc[1].max())) + 2, rows)
    if c1 <= c0 or r1 <= r0:
        return None
    return r0, r1, c0, c1
