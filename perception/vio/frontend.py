"""Stereo feature front-end (OpenCV): gridded Shi-Tomasi corners, KLT tracking with an IMU
rotation prior, left-right KLT stereo matching, two-point RANSAC, persistent feature IDs.

Choices (S-MSCKF's image processor, simplified):
- images are flat-fielded first (known lens vignetting, see ``_flat_field``): brightness
  constancy is what KLT assumes;
- KLT is given the images (OpenCV 5's Python binding no longer accepts pre-built pyramids,
  so each call builds its own: ~1 ms at 640 x 480);
- temporal KLT left(t-1) -> left(t) starts from the rotation-only prediction
  ``K R_cur_prev K^-1 x`` (gyro-integrated), so fast yaw does not break tracking; a
  forward-backward check drops drifting tracks;
- outliers of the temporal tracks are rejected by two-point RANSAC: with the rotation known,
  the epipolar constraint ``t . ((R x1) x x2) = 0`` is linear in the translation, so two
  correspondences give a hypothesis; all hypotheses are scored at once (vectorised);
- stereo: KLT left -> right seeded with the feature's last disparity, accepted only on the
  same row (rectified pair), within the disparity range and left-right consistent. A feature
  needs a stereo match in every frame (as in S-MSCKF), which gives it metric depth at once;
- new corners are Shi-Tomasi (local maxima of one ``cornerMinEigenVal`` map) with a quota
  per grid cell, masked around existing features, to keep the ~150-200 features spread over the image; but only corners above an
  *absolute* Shi-Tomasi score, and KLT drops tracks whose window lost its texture. On soft,
  low-contrast images (the simulator's walls) the per-cell relative quality otherwise accepts
  edge points and weak blobs, which slide along their edge frame after frame; such drift is
  coherent across features and the filter reads it as motion (measured on the 60 s bench
  flight, images flat-fielded: drift 0.20 % without the floors, 0.10 % with them).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import NDArray

from perception.camera import StereoRig
from perception.types import StereoFrame
from perception.vio.features import FeatureFrame
from perception.vio.options import FrontendOptions

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]


def two_point_ransac(x1: F64, x2: F64, R: F64, threshold: float, iterations: int,
                     rng: np.random.Generator) -> NDArray[np.bool_]:
    """Inliers of correspondences ``x1 -> x2`` (normalised, (N, 2)) under the known rotation
    ``R`` (x2 ~ R x1 + t); ``threshold`` is a point-to-epipolar-line distance (normalised)."""
    n = len(x1)
    if n < 6:
        return np.ones(n, bool)
    h1 = np.c_[x1, np.ones(n)] @ R.T
    h2 = np.c_[x2, np.ones(n)]
    a = np.cross(h1, h2)

    def distances(t: F64) -> F64:
        # Epipolar line l = t x (R x1) in image 2; distance of x2 to it.
        t = np.atleast_2d(t)
        line = np.cross(t[:, None, :], h1[None, :, :])
        num = np.abs(a @ t.T).T
        return num / np.maximum(np.linalg.norm(line[..., :2], axis=-1), 1e-12)

    i = rng.integers(0, n, iterations)
    j = (i + rng.integers(1, n, iterations)) % n
    t = np.cross(a[i], a[j])
    norm = np.linalg.norm(t, axis=1)
    t = t[norm > 1e-12] / norm[norm > 1e-12, None]
    if len(t) == 0:
        # All a_i parallel or zero: no measurable translation (pure rotation): keep all.
        return np.ones(n, bool)
    inl = distances(t) < threshold
    best = inl[np.argmax(inl.sum(1))]
    if best.sum() >= 3:
        # Refit on the inliers: t is the direction least aligned with their a_i.
        t_ref = np.linalg.svd(a[best])[2][-1]
        refined = distances(t_ref)[0] < threshold
        if refined.sum() >= best.sum():
            best = refined
    # Near-pure rotation: a_i ~ 0, every t fits; the rule above keeps everything then.
    return best


class StereoFrontend:
    """Tracks features through rectified stereo frames of one rig."""

    def __init__(self, rig: StereoRig, options: FrontendOptions | None = None,
                 seed: int = 0) -> None:
        self.rig = rig
        self.opt = options or FrontendOptions()
        cam = rig.left
        self.K = cam.K
        self.K_inv = np.linalg.inv(self.K)
        self.f = 0.5 * (cam.fx + cam.fy)
        self.size = (cam.width, cam.height)
        w = self.opt.klt_window_px
        self.win = (w, w)
        self.criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS,
                         self.opt.klt_iterations, 0.01)
        self.rng = np.random.default_rng(seed)
        self._k3 = np.ones((3, 3), np.uint8)
        # the pixels nearer than min_distance_px to a corner at the stencil's centre
        r = math.ceil(self.opt.min_distance_px)
        dy, dx = np.mgrid[-r:r + 1, -r:r + 1]
        self._disc = dx**2 + dy**2 < self.opt.min_distance_px**2
        self.gain = self._flat_field(cam, self.opt.vignetting_exponent, self.opt.encoding_gamma)
        self.reset()

    @staticmethod
    def _flat_field(cam, exponent: float, gamma: float) -> NDArray[np.float32] | None:
        """Per-pixel gain undoing a ``cos(theta)^p`` vignetting in gamma-encoded pixels.

        KLT assumes a point keeps its brightness; under vignetting a point darkens as it moves
        off-axis, and the tracker shifts to explain the change. The bias is coherent (every
        feature moving outward is pulled the same way) and reads as a rotation-rate error:
        on a simulated 60 s flight (cos^4 falloff) the gyro bias went 0.003-0.009 rad/s
        wrong and the drift was 1.1 %; with this correction, 0.1 %. Vignetting is
        multiplicative in linear light, so in encoded pixels the gain is ``cos^(-p / gamma)``.
        """
        if exponent <= 0:
            return None
        cos_theta = 1.0 / np.linalg.norm(cam.rays(), axis=-1)
        return (cos_theta ** (-exponent / gamma)).astype(np.float32)

    def _flatten(self, img: NDArray[np.uint8]) -> NDArray[np.uint8]:
        if self.gain is None:
            return img
        return cv2.multiply(img, self.gain, dtype=cv2.CV_8U)  # saturating

    def reset(self) -> None:
        """Forget all tracks (IDs keep increasing, so they stay unique over a run)."""
        self.prev_pyr: NDArray[np.uint8] | None = None
        self.pts = np.empty((0, 2), np.float32)
        self.ids = np.empty(0, np.int64)
        self.ages = np.empty(0, np.int64)
        self.disp = np.empty(0, np.float32)
        if not hasattr(self, "next_id"):
            self.next_id = 0

    # ------------------------------------------------------------------ helpers
    def _klt(self, img0: NDArray[np.uint8], img1: NDArray[np.uint8], p0: F32, guess: F32,
             levels: int) -> tuple[F32, NDArray]:
        p1, st, _ = cv2.calcOpticalFlowPyrLK(
            img0, img1, p0.reshape(-1, 1, 2), guess.reshape(-1, 1, 2).copy(),
            winSize=self.win, maxLevel=levels, criteria=self.criteria,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW, minEigThreshold=self.opt.klt_min_eigenvalue)
        return p1.reshape(-1, 2), st.reshape(-1).astype(bool)

    def _inside(self, p: F32, margin: float = 0.0) -> NDArray[np.bool_]:
        w, h = self.size
        return ((p[:, 0] >= margin) & (p[:, 1] >= margin) & (p[:, 0] <= w - 1 - margin)
                & (p[:, 1] <= h - 1 - margin))

    def _normalise(self, p: F32) -> F64:
        return (p.astype(float) - self.K[:2, 2]) / np.array([self.K[0, 0], self.K[1, 1]])

    def _stereo(self, pyr_l: NDArray[np.uint8], pyr_r: NDArray[np.uint8], pts: F32, disp0: F32
                ) -> tuple[F32, NDArray[np.bool_]]:
        """Match left points into the right image; returns right points and validity."""
        if len(pts) == 0:
            return pts.copy(), np.zeros(0, bool)
        o = self.opt
        guess = pts - np.c_[disp0, np.zeros_like(disp0)].astype(np.float32)
        pr, st = self._klt(pyr_l, pyr_r, pts, guess, o.stereo_levels)
        # The consistency check starts at the answer: a coarse pyramid is not needed.
        back, st2 = self._klt(pyr_r, pyr_l, pr, pts, 1)
        d = pts[:, 0] - pr[:, 0]
        ok = (st & st2 & self._inside(pr) & (np.abs(pr[:, 1] - pts[:, 1]) <= o.stereo_max_row_error_px)
              & (d >= o.stereo_min_disparity_px) & (d <= o.stereo_max_disparity_px)
              & (np.linalg.norm(back - pts, axis=1) <= 1.0))
        return pr, ok

    def _detect(self, img: NDArray[np.uint8], existing: F32, want: int) -> F32:
        """New Shi-Tomasi corners, spread over the grid, away from existing features.

        One corner-score map for the whole image (``cornerMinEigenVal``, the score of
        ``goodFeaturesToTrack``), its local maxima above the absolute floor and above 1 % of
        their grid cell's best (``goodFeaturesToTrack``'s relative rule, per cell), then a
        greedy pass in score order keeping the minimum distance and the per-cell quota:
        the work of one ``goodFeaturesToTrack`` per cell, done once.
        """
        o = self.opt
        w, h = self.size
        mask = np.zeros((h, w), np.uint8)
        b = o.border_px
        mask[b:h - b, b:w - b] = 255
        r = math.ceil(o.min_distance_px)
        for x, y in existing.astype(int):  # a few hundred small discs: cheap in C
            cv2.circle(mask, (int(x), int(y)), r, 0, -1)
        cells = o.grid_rows * o.grid_cols
        quota = math.ceil(o.max_features / cells)
        counts = np.bincount(self._cells(existing), minlength=cells)
        score = cv2.cornerMinEigenVal(img, 5, 3)
        peak = ((score >= cv2.dilate(score, self._k3)) & (mask > 0)
                & (score >= max(o.min_corner_eigenvalue, 1e-9)))
        ys, xs = np.nonzero(peak)
        if len(xs) == 0:
            return np.empty((0, 2), np.float32)
        sc = score[ys, xs]
        order = np.argsort(-sc, kind="stable")[:8 * o.max_features]
        pts = np.c_[xs[order], ys[order]].astype(np.float32)
        sc, cell = sc[order], self._cells(pts)
        best = np.zeros(cells, np.float32)
        np.maximum.at(best, cell, sc)
        ok = sc >= 0.01 * best[cell]
        pts, cell = pts[ok], cell[ok]
        # Greedy by score (sequential by nature): a taken corner blocks the pixels nearer
        # than the minimum distance in an occupancy image (a disc stencil, exact), so each
        # candidate is one lookup -- not the pairwise distance matrix of all candidates,
        # which cost ~20 ms per frame at 1,400 candidates (measured in the closed loop).
        blocked = np.zeros((h + 2 * r, w + 2 * r), bool)  # padded by r: no clipping
        disc = self._disc
        xy = pts.astype(np.int64)
        taken = []
        for i in range(len(pts)):
            if len(taken) >= want:
                break
            x, y = xy[i]
            if blocked[y + r, x + r] or counts[cell[i]] >= quota:
                continue
            taken.append(i)
            counts[cell[i]] += 1
            blocked[y:y + 2 * r + 1, x:x + 2 * r + 1] |= disc
        return pts[taken]

    def _cells(self, pts: F32) -> NDArray[np.int64]:
        """Grid cell index of points (N, 2)."""
        o = self.opt
        w, h = self.size
        if len(pts) == 0:
            return np.zeros(0, np.int64)
        row = np.minimum((pts[:, 1] * o.grid_rows / h).astype(np.int64), o.grid_rows - 1)
        col = np.minimum((pts[:, 0] * o.grid_cols / w).astype(np.int64), o.grid_cols - 1)
        return row * o.grid_cols + col

    # ------------------------------------------------------------------ one frame
    def process(self, frame: StereoFrame, R_cur_prev: F64 | None = None) -> FeatureFrame:
        """Track features into ``frame``; ``R_cur_prev`` rotates previous-camera vectors into
        the current left camera (the IMU prior), identity if unknown."""
        o = self.opt
        pyr_l, pyr_r = self._flatten(frame.left), self._flatten(frame.right)
        R = np.eye(3) if R_cur_prev is None else np.asarray(R_cur_prev, float)
        pts, ids, ages, disp = self.pts, self.ids, self.ages, self.disp
        if self.prev_pyr is not None and len(pts):
            Hh = self.K @ R @ self.K_inv
            ph = np.c_[pts, np.ones(len(pts))] @ Hh.T
            guess = (ph[:, :2] / ph[:, 2:3]).astype(np.float32)
            cur, st = self._klt(self.prev_pyr, pyr_l, pts, guess, o.klt_levels)
            ok = st & self._inside(cur)
            if o.max_fb_error_px > 0 and ok.any():
                back, st2 = self._klt(pyr_l, self.prev_pyr, cur, pts, 1)
                ok &= st2 & (np.linalg.norm(back - pts, axis=1) <= o.max_fb_error_px)
            if ok.sum() >= 6:
                inl = two_point_ransac(self._normalise(pts[ok]), self._normalise(cur[ok]), R,
                                       o.ransac_threshold_px / self.f, o.ransac_iterations,
                                       self.rng)
                idx = np.flatnonzero(ok)
                ok[idx[~inl]] = False
            pts, ids, ages, disp = cur[ok], ids[ok], ages[ok] + 1, disp[ok]
        else:
            pts, ids, ages, disp = (np.empty((0, 2), np.float32), np.empty(0, np.int64),
                                    np.empty(0, np.int64), np.empty(0, np.float32))
        want = o.max_features - len(pts)
        if want > 0:
            new = self._detect(pyr_l, pts, want)
            if len(new):
                d0 = float(np.median(disp)) if len(disp) else 0.0
                pts = np.vstack([pts, new])
                ids = np.r_[ids, np.arange(self.next_id, self.next_id + len(new))]
                ages = np.r_[ages, np.ones(len(new), np.int64)]
                disp = np.r_[disp, np.full(len(new), d0, np.float32)]
                self.next_id += len(new)
        right, ok = self._stereo(pyr_l, pyr_r, pts, disp)
        pts, ids, ages, right = pts[ok], ids[ok], ages[ok], right[ok]
        disp = (pts[:, 0] - right[:, 0]).astype(np.float32)
        self.prev_pyr, self.pts, self.ids, self.ages, self.disp = pyr_l, pts, ids, ages, disp
        return FeatureFrame(frame.t, ids.astype(np.int64), self._normalise(pts),
                            self._normalise(right), ages.astype(np.int64))
