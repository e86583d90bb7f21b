"""From fitted planes to clean pixel masks in the colour camera.

Every plane (walls and the horizontal competitors) scores every depth pixel by its normalised
inverse-depth residual, box-averaged (squared, clipped, ignoring pixels without depth) to beat
per-pixel noise. The score maps are carried into the colour camera by each plane's own
plane-induced homography (exact for points on that plane, which are the only ones it claims),
and each colour pixel goes to the plane with the lowest score below the inlier threshold: that
is the edge refinement by depth residual -- where two planes meet, the pixel goes to the one
its depth fits. Masks are then cleaned: opening (speckle), closing restricted to unclaimed
pixels, filling of enclosed holes that have no depth (textureless patches where SGBM failed),
connected components below the minimum area dropped, and a minimum metric area. Finally a
plane's mask is split into separate walls where its connected parts lie more than
``split_gap_m`` apart along the plane: a depth sensor cannot tell two parallel walls a few
centimetres apart (a partition in front of a wall, seen metres away along it), their extents can.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from perception.camera import PinholeCamera
from perception.geometry import se3_inv
from perception.planes.depth import DepthObservation
from perception.planes.homography import (
    inverse_depth_image,
    plane_homography,
    plane_in_frame,
    ray_plane_points,
    wall_axes,
)
from perception.planes.options import MaskOptions
from perception.planes.ransac import PlaneFit

F64 = NDArray[np.float64]
BoolImage = NDArray[np.bool_]

#: Score of a pixel without depth, and of one the plane cannot be seen at.
NO_DEPTH = 1.0e3
UNSEEN = 1.0e5


def _kernel(size: int) -> NDArray[np.uint8]:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))


def plane_scores(obs: DepthObservation, planes: list[PlaneFit], opts: MaskOptions
                 ) -> list[NDArray[np.float32]]:
    """Per plane, the box-averaged squared normalised residual on the depth image."""
    rho = obs.inv_depth
    valid = np.isfinite(rho)
    r0 = np.where(valid, rho, 0).astype(np.float32)
    # 1/sigma, 0 where there is no depth: those pixels then add a zero residual.
    inv_sigma = np.where(valid, 1.0 / obs.sigma(r0), 0).astype(np.float32)
    k = (opts.smooth_px, opts.smooth_px)
    count = cv2.boxFilter(valid.astype(np.float32), -1, k, normalize=False)
    empty = count < 0.5
    inv_count = (1.0 / np.maximum(count, 0.5)).astype(np.float32)
    clip = np.float32((opts.inlier_sigmas + 1.0) ** 2)
    out = []
    r2 = np.empty_like(r0)
    for p in planes:
        n_o, d_o = plane_in_frame(p.normal, p.offset, obs.world_from_cam)
        pred = inverse_depth_image(obs.cam, n_o, d_o)
        # In place: one pass per operation over the image (this runs for every plane).
        np.subtract(r0, pred, out=r2)
        r2 *= inv_sigma
        np.square(r2, out=r2)
        np.minimum(r2, clip, out=r2)
        s = cv2.boxFilter(r2, -1, k, normalize=False)
        s *= inv_count
        s[empty] = NO_DEPTH
        s[pred <= 0] = UNSEEN  # the plane is behind the depth camera there
        out.append(s)
    return out


def to_camera(score: NDArray[np.float32], plane: PlaneFit, obs: DepthObservation,
              cam: PinholeCamera, world_from_cam: F64, max_range_m: float
              ) -> NDArray[np.float32]:
    """A plane's score map resampled in camera ``cam`` through that plane's homography;
    UNSEEN where the plane is behind ``cam`` or beyond ``max_range_m``."""
    n_c, d_c = plane_in_frame(plane.normal, plane.offset, world_from_cam)
    same = (obs.cam == cam) and np.allclose(obs.world_from_cam, world_from_cam, atol=1e-9)
    if same:
        warped = score.copy()
    else:
        obs_from_cam = se3_inv(obs.world_from_cam) @ world_from_cam
        H = plane_homography(cam, obs.cam, obs_from_cam, n_c, d_c)
        warped = cv2.warpPerspective(score, H, (cam.width, cam.height),
                                     flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=UNSEEN)
    # Rays meeting the plane behind the camera (the homography folds them in) or too far
    # for its depth to claim pixels.
    unseen = inverse_depth_image(cam, n_c, d_c) <= np.float32(1.0 / max_range_m)
    np.putmask(warped, unseen, np.float32(UNSEEN))
    return warped


def label_image(scores: list[NDArray[np.float32]], opts: MaskOptions) -> NDArray[np.int32]:
    """Per colour pixel the index of the best-fitting plane, -1 where none fits."""
    # A running minimum: numpy's argmin over a stacked first axis is ~10x slower.
    lowest = np.full(scores[0].shape, np.float32(opts.inlier_sigmas ** 2))
    best = np.full(scores[0].shape, -1, np.int32)
    for k, s in enumerate(scores):
        better = s < lowest
        best[better] = k
        np.minimum(lowest, s, out=lowest)
    return best


def clean_mask(label: NDArray[np.int32], k: int, score: NDArray[np.float32],
               opts: MaskOptions) -> BoolImage:
    """Morphological clean-up, hole filling and small-component removal of plane ``k``."""
    h, w = label.shape
    mask = label == k
    out = np.zeros((h, w), bool)
    box = _padded_box(mask, opts.close_px + opts.open_px + 2)
    if box is None:
        return out
    # Everything below runs on the mask's bounding box padded by more than the closing's
    # reach: closing cannot grow a mask beyond its box, and a non-mask region touches the
    # crop's edge exactly when it touches the image's, so the result is the full image's.
    y0, y1, x0, x1 = box
    lab = label[y0:y1, x0:x1]
    m = mask[y0:y1, x0:x1].astype(np.uint8)
    free = (lab == -1) | (lab == k)
    m = cv2.morphologyEx(m, cv2.MORPH_OPEN, _kernel(opts.open_px))
    closed = cv2.morphologyEx(m, cv2.MORPH_CLOSE, _kernel(opts.close_px))
    m = (closed.astype(bool) & free).astype(np.uint8)
    # Holes: connected regions of "not this plane" that do not touch the border, filled
    # only where the plane has no depth to contradict it (SGBM holes), not occluders.
    # (Areas by bincount: OpenCV's per-component statistics cost more than the labelling.)
    n, holes = cv2.connectedComponents(1 - m, connectivity=4)
    if n > 1:
        s = score[y0:y1, x0:x1]
        no_depth = (s >= 0.5 * NO_DEPTH) & (s < 0.5 * UNSEEN) & (lab == -1)
        area = np.bincount(holes.ravel(), minlength=n)
        nd = np.bincount(holes[no_depth], minlength=n)
        fill = (area <= opts.max_hole_fraction * h * w) & (nd >= 0.8 * area)
        fill[0] = False  # component 0 is the mask itself
        for edge in (holes[0], holes[-1], holes[:, 0], holes[:, -1]):
            fill[edge] = False
        if fill.any():
            m |= fill[holes].astype(np.uint8)
    n, comp = cv2.connectedComponents(m, connectivity=8)
    keep = np.bincount(comp.ravel(), minlength=n) >= opts.min_area_fraction * h * w
    keep[0] = False
    out[y0:y1, x0:x1] = m.astype(bool) if keep[1:].all() else keep[comp]
    return out


def _padded_box(mask: BoolImage, pad: int) -> tuple[int, int, int, int] | None:
    """Rows [y0, y1) and columns [x0, x1) of the mask's bounding box grown by ``pad``
    (clipped to the image), None for an empty mask."""
    x, y, bw, bh = cv2.boundingRect(mask.view(np.uint8))
    if bw == 0 or bh == 0:
        return None
    h, w = mask.shape
    return max(y - pad, 0), min(y + bh + pad, h), max(x - pad, 0), min(x + bw + pad, w)


def metric_area(mask: BoolImage, plane: PlaneFit, color: PinholeCamera, world_from_color: F64
                ) -> float:
    """Area (m^2) of the plane covered by the mask's pixels."""
    n_c, d_c = plane_in_frame(plane.normal, plane.offset, world_from_color)
    step = 4  # every 16th pixel is plenty for a 0.25 m^2 threshold
    vv, uu = np.nonzero(mask[::step, ::step])
    if len(uu) == 0:
        return 0.0
    vv, uu = vv * step, uu * step
    x = (uu - color.cx) / color.fx
    y = (vv - color.cy) / color.fy
    r = np.stack([x, y, np.ones_like(x)], -1)
    rho = (r @ n_c) / d_c
    rho = np.maximum(rho, 1e-6)
    # A pixel's footprint on the plane: z^2 |r| / (fx fy |cos|) with cos = (n . r) / |r|.
    return float(step * step * np.sum(np.linalg.norm(r, axis=1)
                                      / (color.fx * color.fy * rho ** 3 * abs(d_c))))


def split_walls(mask: BoolImage, plane: PlaneFit, cam: PinholeCamera, world_from_cam: F64,
                gap_m: float, min_px: int) -> list[BoolImage]:
    """One plane's mask as separate walls: its connected parts (of at least ``min_px``
    pixels), grouped while their extents along the plane (horizontal axis) overlap or lie
    within ``gap_m`` of each other."""
    n, comp = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    if n <= 2:
        return [mask]
    u_axis = wall_axes(plane.normal)[:, 0]
    step = 2
    sub = comp[::step, ::step]
    vv, uu = np.nonzero(sub)
    pts, z = ray_plane_points(cam, world_from_cam, plane.normal, plane.offset,
                              np.stack([uu * step, vv * step], -1))
    u = pts @ u_axis
    lab = sub[vv, uu]
    ok = z > 0
    parts = []
    for k in range(1, n):
        sel = ok & (lab == k)
        if np.count_nonzero(comp == k) < min_px or not sel.any():
            continue
        parts.append((float(u[sel].min()), float(u[sel].max()), k))
    if len(parts) <= 1:
        return [mask]
    parts.sort()
    groups: list[list[int]] = [[parts[0][2]]]
    hi = parts[0][1]
    for lo_k, hi_k, k in parts[1:]:
        if lo_k > hi + gap_m:
            groups.append([k])
        else:
            groups[-1].append(k)
        hi = max(hi, hi_k)
    if len(groups) == 1:
        return [mask]
    return [np.isin(comp, g) for g in groups]


def mask_camera(color: PinholeCamera, scale: float) -> PinholeCamera:
    """The camera masks are computed in: the colour camera at ``scale``."""
    if scale == 1.0:
        return color
    return color.scaled(max(8, round(color.width * scale)),
                        max(8, round(color.height * scale)))


def plane_masks(obs: DepthObservation, planes: list[PlaneFit], color: PinholeCamera,
                world_from_color: F64, opts: MaskOptions
                ) -> list[tuple[PlaneFit, BoolImage]]:
    """Clean colour-camera masks of the vertical planes (horizontal ones only compete).

    Labelling and clean-up run at ``opts.scale`` of the colour resolution (4x cheaper at 0.5;
    the nearest-neighbour up-sampling costs < 1 % IoU on walls of a few 10^4 pixels).
    """
    if not planes:
        return []
    cam = mask_camera(color, opts.scale)
    scores = [to_camera(s, p, obs, cam, world_from_color, opts.max_range_m)
              for s, p in zip(plane_scores(obs, planes, opts), planes)]
    label = label_image(scores, opts)
    out = []
    for k, p in enumerate(planes):
        if p.kind != "vertical":
            continue
        whole = clean_mask(label, k, scores[k], opts)
        if not whole.any():
            continue
        min_px = int(opts.min_area_fraction * cam.width * cam.height)
        for mask in split_walls(whole, p, cam, world_from_color, opts.split_gap_m, min_px):
            if metric_area(mask, p, cam, world_from_color) < opts.min_area_m2:
                continue
            if cam is not color:
                mask = cv2.resize(mask.astype(np.uint8), (color.width, color.height),
                                  interpolation=cv2.INTER_NEAREST).astype(bool)
            out.append((p, mask))
    return out
