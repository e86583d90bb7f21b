"""Rectified wall frames: the same wall point on the same pixel; difference images in linear
intensity; the frame's geometry as documented."""

import cv2
import numpy as np
from planes_synth import body_pose, hall_scene, make_rig, pose_estimate, render_frame, srgb_encode

from perception.planes.difference import decode_lut, place
from perception.planes.frontend import PlanesFrontend
from perception.planes.options import (
    DetectorOptions,
    PlanesOptions,
    RectifyOptions,
    RegistrationOptions,
)
from perception.types import ColorFrame

SCENE = hall_scene()
PLANES = SCENE.planes()
RIG = make_rig((160, 120), (320, 240))
RES = 0.03


def _frontend(res=RES, register=False):
    # Registration off by default here: these tests are of the rectifier's geometry, which
    # registration would otherwise correct (tests/perception/planes/test_planes_register.py).
    return PlanesFrontend(RIG, PlanesOptions(
        detector=DetectorOptions(kind="oracle"), rectify=RectifyOptions(resolution_m=res),
        registration=RegistrationOptions(enabled=register)))


def _door(result):
    return [p for p in result.patches if p.plane_id == _door_id(result)]


def _door_id(result):
    return next(p.plane_id for p in result.planes if p.detection.truth_id == 1)


def _shift(a, b, valid):
    """Sub-pixel translation between two rectified grey images over their common pixels
    (one Lucas-Kanade step: b(x) ~ a(x) + grad(a) . d; fine for |d| < 1 px on smooth content).
    """
    v = cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    gx = cv2.Sobel(a, cv2.CV_64F, 1, 0, ksize=3, scale=1 / 8)[v]
    gy = cv2.Sobel(a, cv2.CV_64F, 0, 1, ksize=3, scale=1 / 8)[v]
    e = (b.astype(np.float64) - a)[v]
    M = np.array([[gx @ gx, gx @ gy], [gx @ gy, gy @ gy]])
    return float(np.linalg.norm(np.linalg.solve(M, -np.array([gx @ e, gy @ e]))))


def _two_views(pose_error=None, register=False):
    fe = _frontend(register=register)
    poses = [body_pose(1.0, 2.0, 1.5, 92), body_pose(1.4, 2.4, 1.6, 84, 3, 2)]
    out = []
    for k, wb in enumerate(poses):
        # Smooth texture (<= 3 cycles/m, 0.09 cycles per wall pixel): finer detail makes the
        # phase correlation itself biased by interpolation, not by the geometry under test.
        f = render_frame(SCENE, RIG, wb, t=0.5 * k, planes=PLANES, noise=0.0, max_freq=3.0)
        est = wb if (pose_error is None or k == 0) else pose_error @ wb
        out.append(fe.process(f.color, None, pose_estimate(0.5 * k, est)))
    return out


def test_successive_rectified_frames_of_a_wall_are_pixel_aligned():
    _r0, r1 = _two_views()
    (patch,) = _door(r1)
    prev_img = patch.image - patch.diff  # the previous step, re-placed in this grid
    grey = [cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (prev_img, patch.image)]
    assert patch.valid.sum() > 5000
    assert _shift(grey[0], grey[1], patch.valid) < 0.15
    # Only the noise-free renderer's resampling differs: the difference is small.
    assert np.abs(patch.diff[patch.valid]).mean() < 0.1 * patch.image[patch.valid].mean()


def test_a_pose_error_shows_up_as_misalignment():
    from perception.geometry import se3, so3_exp

    err = se3(so3_exp([0, 0, np.radians(0.5)]))  # 0.5 deg of yaw: ~3.5 cm at 4 m
    _, r1 = _two_views(err)
    (patch,) = _door(r1)
    grey = [cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (patch.image - patch.diff, patch.image)]
    assert _shift(grey[0], grey[1], patch.valid) > 0.6


def test_patch_geometry_is_the_documented_wall_frame():
    _, r1 = _two_views()
    (patch,) = _door(r1)
    rows, cols = patch.valid.shape
    assert patch.image.shape == (rows, cols, 3) and patch.diff.shape == (rows, cols, 3)
    assert patch.size_px == (cols, rows)
    np.testing.assert_allclose(patch.size_m, (cols * RES, rows * RES))
    T = patch.world_from_plane
    np.testing.assert_allclose(T[:3, 1], [0, 0, 1], atol=1e-9)         # v up
    np.testing.assert_allclose(T[:3, 2], [0, -1, 0], atol=1e-6)        # n into the room
    assert abs(T[1, 3] - 6.0) < 1e-6                                   # origin on the wall
    # Row 0 is the top: a pixel's centre in the top row is at v = height - res/2.
    tp = next(p for p in r1.planes if p.plane_id == patch.plane_id)
    x = tp.image_from_rect @ np.array([cols / 2, 0.0, 1.0])
    from perception.planes.homography import ray_plane_points

    X, _ = ray_plane_points(RIG.color, r1_pose(), np.array([0, -1.0, 0]), -6.0,
                            (x[:2] / x[2])[None])
    v = (X[0] - T[:3, 3]) @ T[:3, 1]
    assert abs(v - (patch.size_m[1] - RES / 2)) < 1e-6


def r1_pose():
    return body_pose(1.4, 2.4, 1.6, 84, 3, 2) @ RIG.body_from_color


def test_difference_image_is_linear_intensity_change():
    fe = _frontend()
    wb = body_pose(1.0, 2.0, 1.5, 90)
    f = render_frame(SCENE, RIG, wb, planes=PLANES, noise=0.0)
    lin = decode_lut("srgb")[f.color.image]
    brighter = lin.copy()
    brighter[f.color.plane_ids == 1] *= 1.1  # the wall reflects 10 % more light
    c1 = ColorFrame(0.05, srgb_encode(brighter), None, f.color.plane_ids, f.color.planes)
    fe.process(f.color, None, pose_estimate(0.0, wb))
    (patch,) = _door(fe.process(c1, None, pose_estimate(0.05, wb)))
    prev = patch.image - patch.diff
    ratio = patch.diff[patch.valid].sum() / prev[patch.valid].sum()
    assert abs(ratio - 0.1) < 0.005


def test_flat_field_removes_vignetting_from_difference_images():
    poses = [body_pose(1.0, 2.0, 1.5, 95), body_pose(1.2, 2.2, 1.5, 85)]
    frames = [render_frame(SCENE, RIG, wb, t=0.5 * k, planes=PLANES, noise=0.0, max_freq=3.0,
                           vignetting=4.0) for k, wb in enumerate(poses)]
    rel = {}
    for p in (0.0, 4.0):
        fe = PlanesFrontend(RIG, PlanesOptions(detector=DetectorOptions(kind="oracle"),
                                               vignetting_exponent=p))
        for k, (f, wb) in enumerate(zip(frames, poses)):
            r = fe.process(f.color, None, pose_estimate(0.5 * k, wb))
        (patch,) = _door(r)
        rel[p] = np.abs(patch.diff[patch.valid]).mean() / patch.image[patch.valid].mean()
    # The wall turns 10 deg in the image: cos^4 falloff changes its pixels' brightness by
    # several percent unless the flat field is undone.
    assert rel[0.0] > 0.02 and rel[4.0] < 0.3 * rel[0.0]


def test_decoding_curves_and_grid_placement():
    srgb = decode_lut("srgb")
    assert np.isclose(srgb[128], 0.2158605, atol=1e-6) and srgb[0] == 0 and srgb[255] == 1
    assert np.isclose(decode_lut("gamma", 2.2)[128], (128 / 255) ** 2.2)
    assert np.isclose(decode_lut("linear")[51], 0.2)
    img = np.arange(6, dtype=np.float32).reshape(2, 3, 1)
    out, ok = place(img, np.ones((2, 3), bool), (1, 2), (4, 6))
    assert out[1, 2, 0] == 0 and out[2, 4, 0] == 5 and ok.sum() == 6 and not ok[0].any()


def _view_change(supersample: int, max_freq: float, noise: float = 1.0) -> float:
    """Block-RMS (5 x 5 wall pixels) of a static, noise-free wall's relative change between
    two views from different distances: what the rectification itself makes of the motion."""
    fe = PlanesFrontend(RIG, PlanesOptions(detector=DetectorOptions(kind="oracle"),
                                           rectify=RectifyOptions(resolution_m=RES,
                                                                  supersample=supersample)))
    poses = [body_pose(1.0, 2.0, 1.5, 92), body_pose(1.3, 2.6, 1.5, 88)]
    for k, wb in enumerate(poses):
        f = render_frame(SCENE, RIG, wb, t=0.5 * k, planes=PLANES, noise=noise, seed=k,
                         max_freq=max_freq)
        result = fe.process(f.color, None, pose_estimate(0.5 * k, wb))
    (patch,) = _door(result)
    grey, diff = patch.image.mean(-1), patch.diff.mean(-1)
    rows, cols = (np.array(grey.shape) // 5) * 5
    inner = cv2.erode(patch.valid.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    v = inner[:rows, :cols].reshape(rows // 5, 5, cols // 5, 5).all(axis=(1, 3))

    def blocks(a):
        return a[:rows, :cols].reshape(rows // 5, 5, cols // 5, 5).mean(axis=(1, 3))[v]

    prev = blocks(grey) - blocks(diff)
    return float(np.sqrt(np.mean((blocks(diff) / prev) ** 2)))


def test_supersampling_keeps_a_textured_walls_brightness_when_the_camera_moves():
    # A fine texture (up to 14 cycles/m, near the 3 cm wall grid's Nyquist of 16.7): sampling
    # it once per wall pixel aliases, and the aliases move with the viewpoint (measured: 0.79 %
    # block RMS with one sample, 0.57 % with 2 x 2).
    assert _view_change(2, 14.0) < 0.8 * _view_change(1, 14.0)


def test_a_supersampled_rectification_keeps_a_uniform_wall_uniform():
    wb = body_pose(1.0, 2.0, 1.5, 92)
    f = render_frame(SCENE, RIG, wb, planes=PLANES, noise=0.0)
    for ss in (1, 2, 3):
        fe = PlanesFrontend(RIG, PlanesOptions(detector=DetectorOptions(kind="oracle"),
                                               rectify=RectifyOptions(resolution_m=RES,
                                                                      supersample=ss)))
        pose = pose_estimate(0.0, wb)
        result = fe.process(f.color, None, pose)
        flat = np.full(f.color.image.shape, 0.37, np.float32)
        out = fe.rectify_onto(result, flat, pose)
        assert out and all(v.any() for _, v in out.values())
        for image, valid in out.values():
            np.testing.assert_allclose(image[valid], 0.37, rtol=1e-6)
            assert not image[~valid].any()
