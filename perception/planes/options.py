"""Typed options of the relay-wall front-end (detection, tracking, rectification).

One pydantic model per stage, composed in :class:`PlanesOptions`; load a file with
``perception.config.load_config(path, PlanesOptions)`` (errors name the file and the field).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from perception.config import Options


class SgbmOptions(Options):
    """cv2.StereoSGBM on the rectified grey pair.

    ``scale`` < 1 runs SGBM on a down-sampled pair: at 0.5 it is ~6x faster than at full
    resolution with 1/8-pixel (full-resolution) disparity precision, which the plane fit
    averages over thousands of points anyway.
    """

    scale: float = Field(0.5, gt=0.1, le=1.0)
    num_disparities: int = Field(32, ge=16, multiple_of=16)
    block_size: int = Field(5, ge=1, le=21)
    uniqueness_ratio: int = Field(8, ge=0, le=100)
    speckle_window: int = Field(60, ge=0)
    speckle_range: int = Field(2, ge=0)
    disp12_max_diff: int = Field(1, ge=-1)
    #: SGBM disparities below this (full-resolution pixels) are treated as "too far".
    min_disparity_px: float = Field(0.5, ge=0.0)
    #: One-sigma disparity noise (full-resolution pixels) for the inlier tests (a start: the
    #: detector re-calibrates it from its residuals), and the floor it may not go below.
    sigma_disparity_px: float = Field(0.12, gt=0.0)
    min_sigma_disparity_px: float = Field(0.2, ge=0.0)
    median_filter: bool = True
    #: Mean |horizontal gradient| (grey levels per pixel, over a block) below which SGBM's
    #: disparity is dropped as smoothness fill; 0 keeps everything.
    min_texture: float = Field(0.0, ge=0.0)
    #: Sub-pixel refinement (1-D Lucas-Kanade) against SGBM pixel-locking; 0 disables. Off by
    #: default: it removes the bias on strongly textured walls (synthetic tests) but raised
    #: the disparity MAD from 0.07 to 0.5 px on the simulator's smooth, blurry walls.
    subpixel_iterations: int = Field(0, ge=0, le=10)
    subpixel_window: int = Field(7, ge=3)
    subpixel_blur_px: float = Field(1.0, gt=0.0)
    #: Mean squared horizontal gradient (grey levels^2 per pixel) a window needs.
    subpixel_min_gradient: float = Field(0.5, ge=0.0)


class DepthImageOptions(Options):
    """A RealSense-style depth image aligned to the colour camera (z-depth in metres)."""

    #: Noise model sigma(1/z) = sqrt(sigma_inv^2 + (relative / z)^2), 1/m (D435-like: 2 % of
    #: depth at 2 m); the detector re-calibrates it from its residuals.
    sigma_inverse_depth: float = Field(0.01, gt=0.0)
    relative: float = Field(0.01, ge=0.0)
    min_sigma_inverse_depth: float = Field(0.0, ge=0.0)
    #: Detection runs on the depth image resampled to this scale (masks stay full size).
    scale: float = Field(0.5, gt=0.1, le=1.0)
    min_depth_m: float = Field(0.1, gt=0.0)
    max_depth_m: float = Field(20.0, gt=0.0)


class RansacOptions(Options):
    """Gravity- and Manhattan-constrained multi-plane RANSAC."""

    manhattan: bool = True
    #: Planes found without the Manhattan constraint snap to an axis within this angle.
    manhattan_snap_deg: float = Field(6.0, ge=0.0, le=45.0)
    #: Vertical-surface test on point normals: |n . up| below sin(this).
    vertical_tolerance_deg: float = Field(25.0, gt=0.0, lt=90.0)
    #: A point supports a plane only if its local normal lies within this angle of the
    #: plane's. "auto": only with a depth image. Default "never": at D435-like noise the local
    #: normals of walls beyond ~4 m are too noisy to gate on (measured: a partition 6 m away
    #: lost its points to the gate and merged into the wall behind it).
    point_normals: Literal["auto", "always", "never"] = "never"
    normal_gate_deg: float = Field(35.0, gt=0.0, le=90.0)
    #: Inlier threshold in noise sigmas (inverse-depth residual).
    inlier_sigmas: float = Field(3.0, gt=0.0)
    #: Minimal samples drawn per frame, spread over the image (each gives 1-3 candidates).
    samples_per_round: int = Field(32, ge=4)
    #: ... and when the planes of the previous frame seed the candidates (tracked walls and
    #: the last floor/ceiling): drawn only from points no seed explains.
    seeded_samples: int = Field(12, ge=0)
    #: Candidates are refitted and selected on this many random points (final fit: all).
    score_points: int = Field(1200, ge=100)
    #: A plane must improve the fit of its points over their runner-up by this many squared
    #: sigmas per minimum-support point (the label cost of model selection).
    label_cost: float = Field(2.0, ge=0.0)
    max_planes: int = Field(10, ge=1)
    min_inlier_fraction: float = Field(0.02, gt=0.0, lt=1.0)
    #: Pixel stride of the points fed to RANSAC (on the depth image used).
    stride: int = Field(4, ge=1)
    #: The fit uses the box-smoothed (7 x 7) inverse depth; initial ratio of its noise to a
    #: pixel's (1/7 for white noise, ~0.55 measured for SGBM), then self-calibrated.
    smooth_noise_ratio: float = Field(0.3, gt=0.0, le=2.0)
    #: Horizontal planes (floor, ceiling) are fitted too: they compete for pixels, not output.
    horizontal_competitors: bool = True
    #: Merge two candidates whose predicted inverse depths differ by less than this many
    #: sigmas on average over their points (the data cannot tell them apart).
    merge_sigmas: float = Field(1.5, ge=0.0)
    #: ... and parallel candidates closer than this (m) are one wall.
    merge_offset_m: float = Field(0.2, ge=0.0)
    seed: int = 0


class MaskOptions(Options):
    """From plane hypotheses to clean pixel masks in the colour camera.

    Pixel sizes (``open_px``, ``close_px``) are at the mask resolution, ``scale`` times the
    colour camera's; ``smooth_px`` is at the depth image's resolution.
    """

    scale: float = Field(0.5, gt=0.1, le=1.0)
    inlier_sigmas: float = Field(3.0, gt=0.0)
    #: Residuals are box-filtered over this window (depth-image pixels) before labelling.
    smooth_px: int = Field(5, ge=1)
    open_px: int = Field(3, ge=1)
    close_px: int = Field(5, ge=1)
    #: Holes without depth inside a mask are filled up to this fraction of the image.
    max_hole_fraction: float = Field(0.05, ge=0.0, le=1.0)
    #: Minimum mask area (fraction of the colour image) and minimum wall area (m^2).
    min_area_fraction: float = Field(0.01, gt=0.0, lt=1.0)
    min_area_m2: float = Field(0.25, ge=0.0)
    max_range_m: float = Field(15.0, gt=0.0)
    #: Connected parts of one plane's mask further apart than this along the plane (m) are
    #: separate walls (two walls a few cm apart in depth, metres apart along the plane); closer
    #: parts are one wall cut by an occluder (furniture is narrower). The tracker's
    #: ``reacquire_gap_m`` is the same notion and has the same default.
    split_gap_m: float = Field(3.0, gt=0.0)


class DetectorOptions(Options):
    """Which detector and which depth source."""

    kind: Literal["ransac", "oracle"] = "ransac"
    #: "auto": the colour frame's depth image when present, else stereo SGBM.
    depth_source: Literal["auto", "stereo", "depth_image"] = "auto"
    sgbm: SgbmOptions = SgbmOptions()
    depth_image: DepthImageOptions = DepthImageOptions()
    ransac: RansacOptions = RansacOptions()
    masks: MaskOptions = MaskOptions()
    #: Oracle: report only ground-truth planes marked relay (walls, doors, facades).
    oracle_relay_only: bool = True
    #: Reject frames whose usable depth covers less than this fraction (flagged result).
    min_valid_depth_fraction: float = Field(0.05, ge=0.0, le=1.0)


class TrackerOptions(Options):
    """Persistent wall IDs across frames."""

    max_angle_deg: float = Field(10.0, gt=0.0, le=90.0)
    max_offset_m: float = Field(0.3, gt=0.0)
    #: Mask overlap (after the plane-induced warp) that confirms an association.
    min_overlap: float = Field(0.3, ge=0.0, le=1.0)
    #: A wall seen again within this in-plane gap of its known extent keeps its ID (m). Wide,
    #: because a drone that turns away and back often sees another stretch of a long wall: at
    #: 1.0 m, the default bench flight gave walls seen again 1.1 and 2.6 m from their known
    #: extent new IDs (id_consistency 0.93 with perfect masks). Walls further apart along one
    #: plane are distinct (``MaskOptions.split_gap_m``, the same notion, the same default).
    reacquire_gap_m: float = Field(3.0, ge=0.0)
    #: Unseen this long: out of the live set (dormant); unseen ``forget_after_s``: forgotten.
    drop_after_s: float = Field(3.0, gt=0.0)
    forget_after_s: float = Field(120.0, gt=0.0)
    #: Cap on the number of observations fused into a wall's plane (forgetting: VIO drifts).
    max_fused_observations: int = Field(30, ge=1)
    sift_fallback: bool = True
    sift_min_matches: int = Field(15, ge=4)
    sift_ratio: float = Field(0.75, gt=0.0, lt=1.0)


class RectifyOptions(Options):
    """Fronto-parallel wall frames at a fixed metric resolution."""

    resolution_m: float = Field(0.03, ge=0.005, le=0.2)
    #: The extent grows in steps of this many pixels (fewer re-allocations, same origin meaning).
    grow_step_px: int = Field(8, ge=1)
    max_size_m: tuple[float, float] = (20.0, 8.0)
    #: Image pixels whose viewing ray meets the wall more obliquely than this are not used.
    max_incidence_deg: float = Field(80.0, gt=0.0, lt=90.0)
    #: Low-pass the image (pyramid level) so a wall pixel averages, not aliases, image pixels.
    antialias: bool = True
    #: Erode the mask by this many (pyramid-level) pixels so no neighbour surface bleeds in.
    erode_px: int = Field(1, ge=0)
    #: Samples per wall pixel along each axis, averaged (a box filter of the wall pixel): the
    #: pyramid level alone leaves image pixels up to 2x finer than the sample spacing, and
    #: their aliasing makes a static wall's brightness depend on the viewpoint.
    supersample: int = Field(1, ge=1, le=4)


class RegistrationOptions(Options):
    """Each wall's view aligned to its running background before it is compared with it
    (``perception.planes.register``: the VIO pose's drift, measured on the wall's texture)."""

    enabled: bool = True
    #: Largest change of a wall's shift from its last one (rectified pixels) trusted: a
    #: step's drift; beyond it the view is left as rectified.
    max_shift_px: float = Field(4.0, gt=0.0)
    #: Smaller shifts are left alone: within ECC's own bias (its bilinear warp pulls a
    #: fractional shift up to ~0.05 px towards the half pixel), so exact poses stay exact.
    min_shift_px: float = Field(0.1, ge=0.0)
    #: Pixels the view and the background must share.
    min_pixels: int = Field(400, ge=16)
    #: Normalised correlation the aligned view must reach (below: too little texture).
    min_correlation: float = Field(0.8, ge=0.0, le=1.0)
    iterations: int = Field(30, ge=1)
    epsilon: float = Field(1e-4, gt=0.0)
    #: ECC's Gaussian pre-filter (odd size in pixels; 1: none).
    blur_px: int = Field(3, ge=1)

    @model_validator(mode="after")
    def _odd(self) -> RegistrationOptions:
        if self.min_shift_px >= self.max_shift_px:
            raise ValueError("min_shift_px must be below max_shift_px")
        if self.blur_px % 2 == 0:
            raise ValueError(f"blur_px must be odd (a Gaussian kernel's size), got "
                             f"{self.blur_px}")
        return self


class BackgroundOptions(Options):
    """The running background of each wall (``relative`` of the patches)."""

    #: Time constant (s) of the exponential forgetting: long enough that the person has
    #: walked about the room (the relative change then reads where they are against where
    #: they were), short enough to follow slow lighting changes.
    time_s: float = Field(10.0, gt=0.0)
    #: A pixel's background counts once its views weigh this much (fewer: relative 0).
    min_views: float = Field(2.0, gt=0.0)
    #: A wall unseen this long loses its background (s).
    forget_after_s: float = Field(120.0, gt=0.0)


class PlanesOptions(Options):
    """The whole relay-wall front-end."""

    detector: DetectorOptions = DetectorOptions()
    tracker: TrackerOptions = TrackerOptions()
    rectify: RectifyOptions = RectifyOptions()
    #: Each wall's running background, for the patches' ``relative`` change.
    background: BackgroundOptions = BackgroundOptions()
    #: Each view aligned to that background before it is compared with it.
    registration: RegistrationOptions = RegistrationOptions()
    #: How the colour frame's 8-bit values encode intensity: undone to linear [0, 1].
    input_encoding: Literal["srgb", "gamma", "linear"] = "srgb"
    gamma: float = Field(2.2, gt=0.0)
    #: Flat field: undo the colour camera's cos(theta)^p vignetting (a camera calibration;
    #: 0 = none). Without it a wall point's brightness changes by several percent as it moves
    #: across the image, far above the NLOS signal. The gain is normalised to 1 at the image
    #: corner, so intensities stay in [0, 1].
    vignetting_exponent: float = Field(0.0, ge=0.0)
    #: Stereo and colour frames further apart in time than this are an input error (s).
    max_sync_s: float = Field(0.02, ge=0.0)

    @model_validator(mode="after")
    def _check(self) -> PlanesOptions:
        if self.tracker.forget_after_s < self.tracker.drop_after_s:
            raise ValueError("tracker.forget_after_s must be at least tracker.drop_after_s")
        if self.detector.depth_image.max_depth_m <= self.detector.depth_image.min_depth_m:
            raise ValueError("detector.depth_image.max_depth_m must exceed min_depth_m")
        return self
