"""The sensor model: camera equation, photon transfer, vignetting, exposure, encoding."""

import math

import numpy as np
import pytest

from perception.camera import PinholeCamera
from perception.config import load_config
from perception.errors import ConfigError
from sim.sensor import (
    LIGHT_SPEED,
    PLANCK,
    SensorModel,
    SensorModelOptions,
    SensorOptions,
    decode,
    encode,
)

CAM = PinholeCamera.from_fov(64, 48, 69, 42)


def flat(level: float, channels: int = 3, cam: PinholeCamera = CAM) -> np.ndarray:
    return np.full((cam.height, cam.width, channels), level, dtype=np.float32)


def test_camera_equation_sets_the_electron_count():
    o = SensorModelOptions(native_width_px=64, pixel_pitch_um=2.0, f_number=2.8, qe=0.5,
                           wavelengths_nm=(600.0, 500.0, 400.0), vignetting_exponent=0,
                           auto_exposure="off", exposure_s=0.02, dark_current_e_s=0)
    s = SensorModel(o, CAM)
    # e = QE * (pi L / 4N^2) * A * t / (h c / lambda)
    want = [0.5 * math.pi / (4 * 2.8 ** 2) * (2e-6) ** 2 * 0.02 / (PLANCK * LIGHT_SPEED / lam)
            for lam in (600e-9, 500e-9, 400e-9)]
    e = s.mean_electrons(flat(1.0))
    np.testing.assert_allclose(e[0, 0], want, rtol=1e-5)
    # Rendering at half the native width: each pixel gathers 4 native pixels' light and wells.
    s2 = SensorModel(o.model_copy(update={"native_width_px": 128}), CAM)
    np.testing.assert_allclose(s2.mean_electrons(flat(1.0))[0, 0], 4 * np.array(want), rtol=1e-5)
    assert s2.full_well == pytest.approx(4 * o.full_well_e)
    assert s2.read_sigma == pytest.approx(2 * o.read_noise_e)


@pytest.mark.parametrize("mode", ["gaussian", "poisson"])
def test_photon_transfer_curve_has_the_conversion_gain_slope(mode):
    # Linear encoding, no read/dark noise: var(DN) = (255 g / FW) * mean(DN) + 1/12 (rounding).
    cam = PinholeCamera.from_fov(200, 200, 60)
    o = SensorModelOptions(shot_noise=mode, read_noise_e=0, dark_current_e_s=0, full_well_e=2000,
                           native_width_px=200, vignetting_exponent=0, encoding="linear",
                           auto_exposure="off", gain=1.0)
    s = SensorModel(o, cam, channels=1)
    rng = np.random.default_rng(3)
    k = 255 / s.full_well
    means, variances = [], []
    for level in (0.1, 0.3, 0.6):
        s.exposure_s = level * s.full_well / float(s.mean_electrons(flat(1.0, 1, cam), 1.0)[0, 0, 0])
        img = s.capture(flat(1.0, 1, cam), rng).astype(float)
        means.append(img.mean())
        variances.append(img.var())
        assert img.mean() == pytest.approx(255 * level, abs=0.6)
    slope = np.polyfit(means, variances, 1)[0]
    assert slope == pytest.approx(k, rel=0.08)


def test_read_noise_sets_the_dark_floor():
    cam = PinholeCamera.from_fov(200, 200, 60)
    o = SensorModelOptions(read_noise_e=20, dark_current_e_s=0, full_well_e=2550,
                           native_width_px=200, encoding="linear", auto_exposure="off",
                           vignetting_exponent=0)
    s = SensorModel(o, cam, channels=1)
    # 20 e- of read noise on a 2550 e- scale is 2 DN; on a 100 DN pedestal nothing clips.
    s.exposure_s = 1000.0 / float(s.mean_electrons(flat(1.0, 1, cam), 1.0)[0, 0, 0])  # 1000 e-
    o_shot = SensorModel(o.model_copy(update={"read_noise_e": 0.0}), cam, channels=1)
    o_shot.exposure_s = s.exposure_s
    with_read = s.capture(flat(1.0, 1, cam), np.random.default_rng(1)).astype(float).var()
    shot_only = o_shot.capture(flat(1.0, 1, cam), np.random.default_rng(1)).astype(float).var()
    assert with_read - shot_only == pytest.approx(4.0, rel=0.1)


def test_vignetting_follows_cos_power_of_the_off_axis_angle():
    for p in (4.0, 2.0, 0.0):
        o = SensorModelOptions(vignetting_exponent=p, auto_exposure="off", dark_current_e_s=0)
        s = SensorModel(o, CAM)
        e = s.mean_electrons(flat(1.0))[..., 1]
        ray = CAM.rays()[0, 0]
        cos_theta = 1 / np.linalg.norm(ray)
        centre = s.mean_electrons(flat(1.0))[..., 1].max()
        assert e[0, 0] / centre == pytest.approx(cos_theta ** p, rel=1e-3)


def test_signal_is_linear_in_radiance_and_saturates_at_full_well():
    o = SensorModelOptions(auto_exposure="off", dark_current_e_s=0, vignetting_exponent=0)
    s = SensorModel(o, CAM)
    a, b = s.signal(flat(0.01)), s.signal(flat(0.02))
    np.testing.assert_allclose(b, 2 * a, rtol=1e-5)
    bright = s.capture(flat(1e6), np.random.default_rng(0))
    assert np.all(bright == 255)
    dark = s.capture(flat(0.0), np.random.default_rng(0))
    assert dark.mean() < 3


def test_auto_exposure_modes():
    o = SensorModelOptions(auto_exposure="episode", ae_target=0.2, vignetting_exponent=0,
                           dark_current_e_s=0)
    s = SensorModel(o, CAM)
    t1 = s.expose(flat(0.05))
    assert float(s.signal(flat(0.05)).mean()) == pytest.approx(0.2, rel=1e-4)
    # Fixed for the episode: a brighter scene does not move the exposure.
    assert s.expose(flat(0.5)) == t1
    s.start_episode()
    assert s.expose(flat(0.5)) == pytest.approx(t1 / 10, rel=1e-5)
    per_frame = SensorModel(o.model_copy(update={"auto_exposure": "frame"}), CAM)
    per_frame.expose(flat(0.05))
    assert per_frame.expose(flat(0.5)) == pytest.approx(t1 / 10, rel=1e-5)
    fixed = SensorModel(o.model_copy(update={"auto_exposure": "off", "exposure_s": 0.003}), CAM)
    assert fixed.expose(flat(0.5)) == 0.003
    # Metering clamps to the allowed range (a black scene gets the longest exposure).
    assert s.metered_exposure(flat(0.0)) == o.max_exposure_s


def test_an_adopted_exposure_is_kept_for_the_episode():
    o = SensorModelOptions(auto_exposure="episode", ae_target=0.2, vignetting_exponent=0,
                           dark_current_e_s=0)
    metering, follower = SensorModel(o, CAM), SensorModel(o, CAM)
    t1 = metering.expose(flat(0.05))
    assert metering.metered and not follower.metered
    follower.adopt_exposure(metering.exposure_s, metering.metered)
    assert follower.expose(flat(0.5)) == t1  # metered elsewhere: not metered again
    follower.start_episode()
    assert not follower.metered and follower.expose(flat(0.5)) == pytest.approx(t1 / 10,
                                                                                 rel=1e-5)
    with pytest.raises(ValueError, match="exposure_s"):
        follower.adopt_exposure(0.0, True)


def test_capture_is_deterministic_for_a_seed():
    s = SensorModel(SensorModelOptions(), CAM)
    s.expose(flat(0.1))
    a = s.capture(flat(0.1), np.random.default_rng(7))
    b = s.capture(flat(0.1), np.random.default_rng(7))
    c = s.capture(flat(0.1), np.random.default_rng(8))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert a.dtype == np.uint8 and a.shape == (48, 64, 3)


@pytest.mark.parametrize("enc", ["srgb", "gamma", "linear"])
def test_encoding_round_trips_and_the_lookup_table_matches_the_formula(enc):
    x = np.linspace(0, 1, 1001)
    np.testing.assert_allclose(decode(encode(x, enc, 2.4), enc, 2.4), x, atol=1e-9)
    o = SensorModelOptions(encoding=enc, gamma=2.4, auto_exposure="off", shot_noise="off",
                           read_noise_e=0, dark_current_e_s=0, vignetting_exponent=0)
    s = SensorModel(o, CAM)
    lin = s.signal(flat(0.02))
    stored = s.quantise(flat(0.02))
    np.testing.assert_allclose(stored, np.round(255 * encode(lin, enc, 2.4)), atol=1)
    # and the stored code linearises back to within half a code step
    back = s.linearise(stored)
    step = decode(np.clip(stored / 255 + 0.5 / 255, 0, 1), enc, 2.4) - back
    assert np.all(np.abs(back - lin) <= step + 1e-6)


def test_srgb_is_the_iec_curve():
    assert encode(np.array(0.0031308), "srgb") == pytest.approx(0.04045, abs=1e-5)
    assert encode(np.array(0.18), "srgb") == pytest.approx(0.4614, abs=1e-4)


def test_options_are_validated_with_file_and_field(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text("[color]\nqe = 1.5\n")
    with pytest.raises(ConfigError, match=r"s\.toml: field 'color\.qe'"):
        load_config(f, SensorOptions)
    f.write_text("[stereo]\nexposure = 0.1\n")
    with pytest.raises(ConfigError, match="stereo.exposure"):
        load_config(f, SensorOptions)
    with pytest.raises(ValueError, match="max_exposure_s"):
        SensorModelOptions(min_exposure_s=0.1, max_exposure_s=0.01)
    # D435i-like defaults: the stereo pair is the larger-pixel global-shutter sensor.
    d = SensorOptions()
    assert d.stereo.pixel_pitch_um > d.color.pixel_pitch_um
    assert d.stereo.rolling_shutter_row_s == 0 and d.color.auto_exposure == "episode"


def test_rolling_shutter_row_times():
    s = SensorModel(SensorModelOptions(rolling_shutter_row_s=1e-4), CAM)
    np.testing.assert_allclose(s.row_times()[[0, 1, 47]], [0, 1e-4, 47e-4])
    assert not SensorModel(SensorModelOptions(), CAM).row_times().any()
