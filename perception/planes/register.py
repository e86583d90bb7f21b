"""Registration: a wall's rectified view aligned to the wall's running background.

A wall is rectified with the VIO pose, which drifts: centimetres over the background's
10 s memory (the data set generator's VIO-like model: 0.1 deg and 5 mm + 1 % of the distance
flown per 0.5 s step). A wall pixel then shows a neighbour of the wall point the background
holds there, and a textured wall's relative change becomes its texture's gradient times the
misalignment. Measured with ``pathfinder bench signal --episodes 96`` (the shipped model's
training scenario, 25 cm cells), the empty room's change as the camera moves is 1.10 % with
exact poses and 2.95 % with VIO-like ones (the person's signal: 0.44 %); registered, 1.47 %.

The wall's own texture measures that misalignment better than the pose does. The view is
registered to the background by an in-plane translation (enhanced correlation coefficient,
Evangelidis & Psarakis 2008, through ``cv2.findTransformECCWithMask``: zero-mean normalised,
so a change of exposure or light does not pull it; over the pixels valid in both), and the
front-end rectifies again with the shift folded into the homography, so the wall is sampled
once. Choices:

- a translation only: a pose error of a few centimetres or tenths of a degree moves a wall
  seen from metres away almost rigidly in its own plane; rotation and scale are second order;
- the hidden person's change (smooth, a fraction of a percent) barely pulls an alignment
  driven by the texture's edges (tens of percent);
- shifts below ``min_shift_px`` (0.1) are left alone: ECC's own bias is up to ~0.05 px, and
  exact poses should stay exact;
- no shift is applied when it cannot be trusted: too few common pixels, a correlation below
  ``min_correlation`` after alignment (a bare wall: nothing to align on), a shift that moved
  more than ``max_shift_px`` from where the search started (the wall's last shift: a jump,
  not a drift), or ECC not converging.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from perception.planes.options import RegistrationOptions

F32 = NDArray[np.float32]
BoolImage = NDArray[np.bool_]


@dataclass(frozen=True)
class Registration:
    """The view's shift against its reference, in rectified pixels (col, row): the view's
    content at ``grid + shift`` is the reference's at ``grid``; and the correlation after."""

    shift_px: tuple[float, float]
    correlation: float


def register(image: F32, valid: BoolImage, reference: F32, ref_valid: BoolImage,
             options: RegistrationOptions | None = None,
             initial: tuple[float, float] = (0.0, 0.0)) -> Registration | None:
    """The translation that aligns ``image`` to ``reference`` (same grid; colour or grey),
    or None when it cannot be trusted (see the module's notes). ``initial``: where the search
    starts (the wall's last shift: the drift is continuous, so only its change is sought)."""
    o = options or RegistrationOptions()
    both = valid & ref_valid
    if int(both.sum()) < o.min_pixels:
        return None
    # Work on the common pixels' box, grown by the largest shift allowed.
    rows = np.flatnonzero(both.any(axis=1))
    cols = np.flatnonzero(both.any(axis=0))
    m = int(np.ceil(o.max_shift_px + np.hypot(*initial))) + 1
    r0, r1 = max(rows[0] - m, 0), min(rows[-1] + 1 + m, both.shape[0])
    c0, c1 = max(cols[0] - m, 0), min(cols[-1] + 1 + m, both.shape[1])
    cur = _grey(image[r0:r1, c0:c1], valid[r0:r1, c0:c1])
    ref = _grey(reference[r0:r1, c0:c1], ref_valid[r0:r1, c0:c1])
    warp = np.array([[1.0, 0.0, initial[0]], [0.0, 1.0, initial[1]]], np.float32)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, o.iterations, o.epsilon)
    try:
        corr, warp = cv2.findTransformECCWithMask(
            ref, cur, _inner(ref_valid[r0:r1, c0:c1], o.blur_px),
            _inner(valid[r0:r1, c0:c1], o.blur_px), warp, cv2.MOTION_TRANSLATION, criteria,
            o.blur_px)
    except cv2.error:  # ECC raises when it does not converge (uncorrelated views)
        return None
    dx, dy = float(warp[0, 2]), float(warp[1, 2])
    # the step's change is bounded, not the total: the drift against the wall's first views
    # (which its background is locked to) is a random walk that grows without bound
    if not (np.isfinite(corr) and corr >= o.min_correlation
            and np.hypot(dx - initial[0], dy - initial[1]) <= o.max_shift_px):
        return None
    return Registration((dx, dy), float(corr))


def trusted_shift(reg: Registration | None, options: RegistrationOptions) -> tuple[float, float
                                                                                  ] | None:
    """The shift to apply, or None when there is none or it is below ``min_shift_px``."""
    if reg is None or np.hypot(*reg.shift_px) < options.min_shift_px:
        return None
    return reg.shift_px


def _inner(valid: BoolImage, blur_px: int) -> NDArray[np.uint8]:
    """The mask less the band that the pre-filter and the bilinear warp mix with the fill or
    with what lies past the image's edge (measured on a synthetic shift: with that band the
    aligned correlation was 0.95 and the shift 0.06 px off; without it 0.9998 and 0.04 px)."""
    k = 2 * (blur_px // 2 + 1) + 1
    kernel = np.ones((k, k), np.uint8)
    return cv2.erode(valid.astype(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT,
                     borderValue=0)


def _grey(image: F32, valid: BoolImage) -> F32:
    """Grey intensities with the invalid pixels set to the valid mean (the ECC's Gaussian
    pre-filter then makes no edge of the mask's border)."""
    g = image.mean(axis=-1, dtype=np.float32) if image.ndim == 3 else image.astype(np.float32)
    g = np.ascontiguousarray(g)
    if valid.any():
        g[~valid] = g[valid].mean()
    return g


def shift_stats(shifts: Sequence[float]) -> tuple[float, float] | None:
    """Of wall views' registration shifts (their lengths in px; 0: the view was not moved):
    the fraction that was moved and the RMS shift over all of them; None for no views."""
    if len(shifts) == 0:
        return None
    a = np.asarray(shifts, float)
    return float(np.mean(a > 0)), float(np.sqrt(np.mean(a * a)))
