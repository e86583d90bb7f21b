"""The built-in vehicle's IMU: its samples integrate to the true motion, touch-down included."""

import math

import numpy as np
import pytest

from flight.sitl import quat
from flight.sitl.dynamics import GRAVITY, Quadrotor, QuadrotorModel, QuadrotorState
from flight.sitl.imu import ImuSampler

DT = 1.0 / 400.0
STEPS = 2  # 400 Hz physics, 200 Hz IMU


def landing(tilt_rad: float = 0.05) -> Quadrotor:
    """A vehicle 1 cm above the floor, sinking at 0.7 m/s, tilted, rotors idle."""
    q = quat.from_euler(tilt_rad, -0.5 * tilt_rad, 0.3)
    state = QuadrotorState(position=(0.0, 0.0, -0.01), velocity=(0.2, 0.0, 0.7), q=q,
                           on_ground=False)
    return Quadrotor(QuadrotorModel(), state)


def fly(quad: Quadrotor, sampler: ImuSampler, seconds: float, thrust: float
        ) -> tuple[list, list]:
    """Step the vehicle, reading the IMU every period as HIGHRES_IMU does; (the samples,
    the attitude at each sample's time)."""
    samples, attitudes = [], []
    for i in range(1, round(seconds / DT) + 1):
        quad.step([thrust] * 4, DT)
        sampler.add(i * DT, quad.state.specific_force, quad.state.gyro_rate)
        if i % STEPS == 0:
            samples.append(sampler.sample)
            attitudes.append(quad.state.q)
    return samples, attitudes


def test_a_sample_is_the_mean_of_the_last_periods_steps_stamped_at_its_last():
    sampler = ImuSampler(STEPS)
    assert sampler.sample.accel == (0.0, 0.0, -GRAVITY)  # at rest before the first step
    sampler.add(DT, (1.0, 2.0, 3.0), (0.1, 0.0, 0.0))
    assert sampler.sample.t == DT and sampler.sample.accel == pytest.approx((1.0, 2.0, 3.0))
    sampler.add(2 * DT, (3.0, 0.0, -1.0), (0.3, 0.0, 0.2))
    assert sampler.sample.t == 2 * DT
    assert sampler.sample.accel == pytest.approx((2.0, 1.0, 1.0))
    assert sampler.sample.gyro == pytest.approx((0.2, 0.0, 0.1))
    sampler.add(3 * DT, (5.0, 0.0, 0.0), (0.0, 0.0, 0.0))  # the oldest step drops out
    assert sampler.sample.t == 3 * DT and sampler.sample.accel == pytest.approx((4.0, 0.0, -0.5))
    with pytest.raises(ValueError, match="steps_per_sample"):
        ImuSampler(0)


def test_accelerometer_integrates_to_the_velocity_change_through_touch_down():
    quad = landing()
    v0 = np.array(quad.state.velocity)
    samples, attitudes = fly(quad, ImuSampler(STEPS), 0.2, 0.05)
    assert quad.state.on_ground and quad.state.velocity[2] == 0.0
    # NED velocity change = sum over samples of (R acc + g) * period
    dv = sum(np.array(quat.rotate(q, s.accel)) + [0.0, 0.0, GRAVITY]
             for s, q in zip(samples, attitudes)) * (STEPS * DT)
    true = np.array(quad.state.velocity) - v0
    assert abs(true[2]) > 0.69  # it stopped: the stop is in the integral
    np.testing.assert_allclose(dv, true, atol=0.01)
    # the stop lasts one physics step: a 200 Hz point sample would double it or miss it
    peak = max(abs(s.accel[2]) for s in samples)
    assert 0.7 / (STEPS * DT) * 0.8 < peak < 0.7 / DT


def test_gyro_integrates_to_the_attitude_change_when_the_gear_levels_the_vehicle():
    quad = landing(tilt_rad=0.08)
    q0 = quad.state.q
    samples, _ = fly(quad, ImuSampler(STEPS), 0.1, 0.05)
    q = q0
    for s in samples:
        for _ in range(STEPS):  # the mean rate held over each of the period's steps
            q = quat.mul(q, quat.from_axis_angle(*(w * DT for w in s.gyro)))
    level = quat.to_euler(quad.state.q)
    assert abs(level[0]) < 1e-12 and abs(level[1]) < 1e-12  # the gear levelled it
    err = quat.to_axis_angle(quat.mul(quat.conj(q), quad.state.q))
    assert math.sqrt(sum(e * e for e in err)) < 2e-3  # of a 0.09 rad levelling


def test_to_axis_angle_inverts_from_axis_angle():
    for v in [(0.0, 0.0, 0.0), (1e-9, 0.0, 0.0), (0.3, -0.2, 0.1), (0.0, 3.1, 0.0)]:
        assert quat.to_axis_angle(quat.from_axis_angle(*v)) == pytest.approx(v, abs=1e-12)
    q = quat.from_axis_angle(0.1, 0.2, 0.3)
    assert quat.to_axis_angle(tuple(-c for c in q)) == pytest.approx((0.1, 0.2, 0.3))
