"""Registration of a wall's view to its background: a known shift recovered, untrustworthy
views left alone, and the front-end's difference images aligned despite a pose error."""

import cv2
import numpy as np
import pytest
from planes_synth import body_pose, pose_estimate, render_frame
from pydantic import ValidationError
from test_planes_rectify import PLANES, RIG, SCENE, _door, _shift, _two_views

from perception.geometry import se3, so3_exp
from perception.planes.options import RegistrationOptions
from perception.planes.register import register, shift_stats


def _texture(shape=(90, 140), seed=0) -> np.ndarray:
    """A smooth random texture (wall-like: blobs of a few pixels), values about 0.2-0.6."""
    rng = np.random.default_rng(seed)
    g = cv2.GaussianBlur(rng.random(shape).astype(np.float32), (0, 0), 2.0)
    return 0.4 + (g - g.mean()) / g.std() * 0.08


def _shifted(image: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """``out(x) = image(x + d)``: the content at grid + d brought to grid."""
    M = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]], np.float32)
    return cv2.warpAffine(image, M, image.shape[::-1], flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REFLECT)


@pytest.mark.parametrize("dx, dy", [(0.4, -0.3), (-1.7, 1.2), (2.5, 0.0)])
def test_a_known_sub_pixel_shift_is_recovered(dx, dy):
    ref = _texture()
    view = _shifted(ref, -dx, -dy)          # view(x) = ref(x - d): view(x + d) = ref(x)
    valid = np.ones(ref.shape, bool)
    valid[:, :10] = False                   # the view sees less of the wall than the reference
    reg = register(view, valid, ref, np.ones(ref.shape, bool))
    assert reg is not None and reg.correlation > 0.99
    # (ECC warps bilinearly, which pulls a fractional shift by up to ~0.05 px towards the half
    # pixel: against the 1-2 px a VIO pose error makes, negligible)
    np.testing.assert_allclose(reg.shift_px, (dx, dy), atol=0.06)


def test_a_gain_change_does_not_pull_the_alignment():
    # a brighter light (+5 %) and the person's smooth shading (0.5 % ramp): the shift stays 0
    ref = _texture(seed=1)
    ramp = np.linspace(0.0, 0.005, ref.shape[1], dtype=np.float32)[None, :]
    view = ref * 1.05 * (1 + ramp)
    reg = register(view, np.ones(ref.shape, bool), ref, np.ones(ref.shape, bool))
    assert reg is not None
    assert np.hypot(*reg.shift_px) < 0.02


def test_a_bare_wall_is_not_registered():
    # sensor noise on a uniform wall: no texture to align on, the correlation stays low
    rng = np.random.default_rng(2)
    ref = 0.4 + rng.normal(0, 1e-3, (90, 140)).astype(np.float32)
    view = 0.4 + rng.normal(0, 1e-3, (90, 140)).astype(np.float32)
    ok = np.ones(ref.shape, bool)
    assert register(view, ok, ref, ok) is None


def test_too_little_overlap_or_too_large_a_shift_is_refused():
    ref = _texture(seed=3)
    ok = np.ones(ref.shape, bool)
    few = np.zeros(ref.shape, bool)
    few[:10, :10] = True                    # 100 common pixels < min_pixels
    assert register(ref, few, ref, ok) is None
    view = _shifted(ref, -2.5, 0.0)
    assert register(view, ok, ref, ok, RegistrationOptions(max_shift_px=1.0)) is None


def test_the_bound_is_on_the_steps_change_not_on_the_drift_so_far():
    # 10 px of drift in all: refused from a cold start (max 4), found from the last shift
    ref = _texture(seed=4)
    ok = np.ones(ref.shape, bool)
    view = _shifted(ref, -10.0, 0.0)
    o = RegistrationOptions(max_shift_px=4.0)
    assert register(view, ok, ref, ok, o) is None
    reg = register(view, ok, ref, ok, o, initial=(9.0, 0.5))
    assert reg is not None
    np.testing.assert_allclose(reg.shift_px, (10.0, 0.0), atol=0.06)


def test_an_even_blur_kernel_is_a_named_error():
    with pytest.raises(ValidationError, match="blur_px"):
        RegistrationOptions(blur_px=4)


def test_the_front_end_aligns_a_view_whose_pose_is_off():
    # 0.5 deg of yaw error on the second view: ~1.7 wall pixels of misalignment unregistered
    # (test_planes_rectify), and with registration the two steps line up again
    err = se3(so3_exp([0, 0, np.radians(0.5)]))
    results = {reg: _two_views(err, register=reg)[1] for reg in (False, True)}
    change = {}
    for reg, r1 in results.items():
        (patch,) = _door(r1)
        grey = [cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (patch.image - patch.diff,
                                                                patch.image)]
        change[reg] = (_shift(grey[0], grey[1], patch.valid),
                       np.abs(patch.diff[patch.valid]).mean() / patch.image[patch.valid].mean())
        plane = next(p for p in r1.planes if p.plane_id == patch.plane_id)
        assert (plane.shift_px != (0.0, 0.0)) == reg
    assert change[False][0] > 0.6 and change[True][0] < 0.15
    assert change[True][1] < 0.25 * change[False][1]


def test_another_image_is_rectified_with_the_steps_registration():
    from perception.planes.frontend import PlanesFrontend
    from perception.planes.options import DetectorOptions, PlanesOptions, RectifyOptions

    fe = PlanesFrontend(RIG, PlanesOptions(detector=DetectorOptions(kind="oracle"),
                                           rectify=RectifyOptions(resolution_m=0.03)))
    err = se3(so3_exp([0, 0, np.radians(0.5)]))
    poses = [body_pose(1.0, 2.0, 1.5, 92), body_pose(1.4, 2.4, 1.6, 84, 3, 2)]
    for k, wb in enumerate(poses):
        f = render_frame(SCENE, RIG, wb, t=0.5 * k, planes=PLANES, noise=0.0, max_freq=3.0)
        pose = pose_estimate(0.5 * k, wb if k == 0 else err @ wb)
        result = fe.process(f.color, None, pose)
    (patch,) = _door(result)
    again = fe.rectify_onto(result, fe.linearise(f.color.image), pose)[patch.plane_id]
    np.testing.assert_array_equal(again[1], patch.valid | (again[1] & ~patch.valid))
    np.testing.assert_allclose(again[0][patch.valid], patch.image[patch.valid], atol=1e-6)


def test_shift_stats_count_the_moved_views_and_the_rms_over_all():
    assert shift_stats([]) is None
    fraction, rms = shift_stats([0.0, 3.0, 4.0, 0.0])
    assert fraction == 0.5 and rms == np.sqrt(25 / 4)
