"""Depth for plane detection: stereo SGBM disparity or a depth image, as inverse depth.

Both sources become one :class:`DepthObservation`: an inverse-depth image (1/m, NaN where
there is no measurement) in the camera that measured it, with a noise model. Inverse depth is
the natural unit: stereo noise is constant in disparity, hence in inverse depth, and a plane's
inverse depth is affine in the pixel (see ``homography``), so plane tests are linear.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from perception.camera import PinholeCamera, StereoRig
from perception.errors import InputError
from perception.planes.options import DepthImageOptions, SgbmOptions

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


@dataclass(frozen=True)
class DepthObservation:
    """Inverse depth ``inv_depth`` (H, W; NaN = none) seen by ``cam`` at ``world_from_cam``.

    One-sigma noise: ``sigma(rho) = max(sqrt(sigma0^2 + (relative * rho)^2), floor)`` in 1/m;
    ``floor`` is what the source can resolve at all, whatever its residuals claim (SGBM on
    weak texture makes flat "terraces" of constant disparity whose scatter is tiny while they
    sit fractions of a pixel off the true plane).
    """

    cam: PinholeCamera
    world_from_cam: F64
    inv_depth: F32
    sigma0: float
    relative: float
    source: str
    floor: float = 0.0

    def sigma(self, rho: NDArray) -> NDArray:
        """Noise (1/m) of inverse depths ``rho``."""
        return np.maximum(np.sqrt(self.sigma0 ** 2 + (self.relative * rho) ** 2), self.floor)

    @property
    def valid(self) -> NDArray[np.bool_]:
        """Pixels with a measurement."""
        return np.isfinite(self.inv_depth)

    def valid_fraction(self) -> float:
        """Fraction of pixels with a measurement."""
        return float(np.count_nonzero(self.valid)) / self.inv_depth.size


class StereoDepth:
    """SGBM on the rectified grey pair, at ``options.scale`` of the stereo resolution.

    OpenCV's SGBM needs images wider than its disparity range (narrower ones fail an
    assertion, and at exactly one pixel less it crashes the process: measured with
    OpenCV 5.1), so the working resolution adapts to small images: when the scaled width
    cannot hold ``num_disparities`` plus a block, SGBM runs at full resolution, and if that
    is still too narrow, with the largest multiple of 16 disparities that fits (a 64 x 48
    pair: full resolution, 32 disparities, i.e. depths down to ~5 cm). Below 16 disparities
    plus a block there is no stereo depth: ``observe`` raises ``InputError``.
    """

    def __init__(self, rig: StereoRig, options: SgbmOptions) -> None:
        self.rig = rig
        self.options = options
        bs = options.block_size
        full_w, full_h = rig.left.width, rig.left.height
        w = max(16, round(full_w * options.scale))
        h = max(16, round(full_h * options.scale))
        num = options.num_disparities
        if w < num + bs + 1 or w > full_w:
            w, h = full_w, full_h
        # Largest multiple of 16 (at most the configured range) that leaves room for a block.
        num = min(num, 16 * ((w - bs - 1) // 16))
        #: Why stereo depth is impossible at this size (None: it is possible).
        self.unusable: str | None = None
        if num < 16:
            self.unusable = (f"{full_w}x{full_h} stereo images are too narrow for SGBM (at least "
                             f"{16 + bs + 1} pixels wide with block_size {bs})")
            num = 16
        self.num_disparities = num
        self.cam = rig.left.scaled(w, h)
        self._sgbm = cv2.StereoSGBM_create(
            minDisparity=0, numDisparities=num, blockSize=bs,
            P1=8 * bs * bs, P2=32 * bs * bs, disp12MaxDiff=options.disp12_max_diff,
            uniquenessRatio=options.uniqueness_ratio, speckleWindowSize=options.speckle_window,
            speckleRange=options.speckle_range, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
        # Inverse depth = disparity / (f b), both at the working resolution.
        self._fb = self.cam.fx * rig.baseline_m
        self._min_disp = options.min_disparity_px * self.cam.fx / rig.left.fx
        self._u = np.tile(np.arange(w, dtype=np.float32), (h, 1))
        self._v = np.tile(np.arange(h, dtype=np.float32)[:, None], (1, w))

    def observe(self, left: NDArray[np.uint8], right: NDArray[np.uint8],
                world_from_body: F64) -> DepthObservation:
        """Inverse depth in the (scaled) left camera from one rectified pair."""
        if self.unusable is not None:
            raise InputError(f"stereo.left: {self.unusable}")
        size = (self.cam.width, self.cam.height)
        if size != (left.shape[1], left.shape[0]):
            left = cv2.resize(left, size, interpolation=cv2.INTER_AREA)
            right = cv2.resize(right, size, interpolation=cv2.INTER_AREA)
        try:
            disp16 = self._sgbm.compute(left, right)  # int16, 1/16 px; invalid < 0
        except cv2.error as e:  # sizes are checked above: this is a safety net
            raise InputError(f"stereo: SGBM failed on {left.shape[1]}x{left.shape[0]} images: "
                             f"{str(e).strip().splitlines()[-1]}") from e
        disp16 = np.maximum(disp16, 0).astype(np.uint16)
        if self.options.median_filter:
            # A 3x3 median removes SGBM's isolated outliers; holes (0) stay holes.
            disp16 = cv2.medianBlur(disp16, 3)
        disp = disp16.astype(np.float32) * np.float32(1 / 16)
        disp[disp <= 0] = np.nan
        if self.options.min_texture > 0:
            # SGBM's smoothness term fills textureless walls with flat disparity terraces,
            # fractions of a pixel off the truth: keep only windows with horizontal texture.
            gx = np.abs(cv2.Sobel(left, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8))
            bs = self.options.block_size
            texture = cv2.boxFilter(gx, -1, (bs, bs))
            disp[texture < self.options.min_texture] = np.nan
        if self.options.subpixel_iterations:
            disp = self._refine(left, right, disp)
        disp[~(disp > max(self._min_disp, 1 / 16))] = np.nan
        to_work = self.cam.fx / self.rig.left.fx  # full-resolution px -> working px
        sigma_disp = self.options.sigma_disparity_px * to_work
        floor = self.options.min_sigma_disparity_px * to_work
        return DepthObservation(self.cam, world_from_body @ self.rig.body_from_left,
                                disp / np.float32(self._fb), sigma_disp / self._fb, 0.0,
                                "stereo", floor / self._fb)


    def _refine(self, left: NDArray[np.uint8], right: NDArray[np.uint8], disp: F32) -> F32:
        """Sub-pixel disparity by a few Gauss-Newton steps of windowed 1-D image alignment.

        SGBM's parabola fit "pixel-locks" (measured: biases of +-0.2 px that flip sign with the
        fractional disparity), which at the 1-5 px disparities of walls a few metres from a
        5 cm baseline tilts fitted planes toward fronto-parallel. Lucas-Kanade along the
        epipolar line on slightly blurred images (linear interpolation of a sharp image
        pixel-locks too) removes it: measured bias <= 0.02 px, MAD ~0.03 px at half resolution
        on textured synthetic walls. Windows without enough gradient keep SGBM's value (on the
        simulator's smooth plaster walls refining them made it worse, measured).
        """
        o = self.options
        blur = o.subpixel_blur_px
        L = cv2.GaussianBlur(left.astype(np.float32), (0, 0), blur)
        R = cv2.GaussianBlur(right.astype(np.float32), (0, 0), blur)
        Rx = cv2.Sobel(R, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8)
        win = (o.subpixel_window, o.subpixel_window)
        valid = np.isfinite(disp)
        d0 = np.where(valid, disp, 0).astype(np.float32)
        d = d0.copy()
        den = None
        for _ in range(o.subpixel_iterations):
            xs = self._u - d
            Rw = cv2.remap(R, xs, self._v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            G = cv2.remap(Rx, xs, self._v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            num = cv2.boxFilter(G * (L - Rw), -1, win, normalize=False)
            den = cv2.boxFilter(G * G, -1, win, normalize=False)
            # residual L - R(x - d) has Jacobian +G in d: the Gauss-Newton step is -num/den.
            d -= np.clip(num / np.maximum(den, 1e-6), -0.5, 0.5)
        # Where the window has too little gradient (smooth walls: SGBM's smoothness term
        # filled them) or the refinement wandered off, SGBM's own value stays.
        ok = valid & (np.abs(d - d0) <= 1.0)
        if den is not None:
            ok &= den >= o.subpixel_min_gradient * o.subpixel_window ** 2
        d = np.where(ok, d, disp)
        return d


def depth_image_observation(depth: NDArray, cam: PinholeCamera, world_from_cam: F64,
                            options: DepthImageOptions) -> DepthObservation:
    """Inverse depth from a z-depth image in metres (NaN, inf or 0: no measurement),
    subsampled to about ``options.scale``."""
    z = np.asarray(depth, dtype=np.float32)
    step = max(1, round(1.0 / options.scale))
    if step > 1 and min(z.shape[:2]) <= step // 2:
        step = 1  # too small to subsample (a 1-pixel image keeps its pixel)
    if step > 1:
        # Every step-th pixel (from the middle of each block), with the camera that sees
        # exactly those pixels: no mixing across depth edges, no half-pixel shift.
        o = step // 2
        z = z[o::step, o::step]
        cam = PinholeCamera(z.shape[1], z.shape[0], cam.fx / step, cam.fy / step,
                            (cam.cx - o) / step, (cam.cy - o) / step)
    with np.errstate(divide="ignore", invalid="ignore"):
        ok = np.isfinite(z) & (z >= options.min_depth_m) & (z <= options.max_depth_m)
        rho = np.where(ok, 1.0 / np.where(ok, z, 1.0), np.nan).astype(np.float32)
    return DepthObservation(cam, world_from_cam, rho, options.sigma_inverse_depth,
                            options.relative, "depth_image", options.min_sigma_inverse_depth)


def smooth_inverse_depth(obs: DepthObservation, window: int = 7
                         ) -> tuple[F32, NDArray[np.bool_]]:
    """Box mean of the measured inverse depth over ``window`` (NaN-aware) and where at least
    60 % of the window had measurements (NaN elsewhere)."""
    rho = obs.inv_depth
    valid = np.isfinite(rho)
    r0 = np.where(valid, rho, 0).astype(np.float32)
    k = (window, window)
    num = cv2.boxFilter(r0, -1, k, normalize=False)
    den = cv2.boxFilter(valid.astype(np.float32), -1, k, normalize=False)
    full = den >= 0.6 * window * window
    with np.errstate(divide="ignore", invalid="ignore"):
        smooth = np.where(full, num / den, np.nan).astype(np.float32)
    return smooth, full


def local_normals(obs: DepthObservation, smooth: F32, full: NDArray[np.bool_]
                  ) -> tuple[F32, NDArray[np.bool_]]:
    """Per-pixel unit normals (H, W, 3) in the observation camera (toward the camera) from
    the smoothed inverse depth, and where they are defined.

    Locally ``rho = a u + b v + c`` is a plane ``q = n / d`` with ``q^T = (a, b, c) K``, and
    ``n = -q / |q|`` since the camera is in front. Only worth it for precise depth: with a 5 cm
    stereo baseline the local gradient drowns in disparity noise (median errors of 30-60 deg
    measured on textured synthetic walls), so the stereo detector does not use them.
    """
    sm = np.where(full, smooth, 0).astype(np.float32)
    gu = cv2.Sobel(sm, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8)
    gv = cv2.Sobel(sm, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8)
    # Sobel mixes in the zeros outside `full`: require the 3x3 neighbourhood to be full too.
    ok = cv2.erode(full.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    h, wd = sm.shape
    u = np.arange(wd, dtype=np.float32)[None, :]
    v = np.arange(h, dtype=np.float32)[:, None]
    c = sm - gu * u - gv * v
    K = obs.cam.K.astype(np.float32)
    # q = (a, b, c) K, row-vector times matrix, per pixel.
    q = np.stack([gu * K[0, 0], gv * K[1, 1], gu * K[0, 2] + gv * K[1, 2] + c], -1)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        n = -q / norm
    ok &= norm[..., 0] > 0
    return n.astype(np.float32), ok
