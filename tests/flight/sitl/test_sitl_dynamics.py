"""Physical facts of the quadrotor model: hover, free fall, motor lag, moments, ground."""

import math

import numpy as np
import pytest

from flight.sitl import quat
from flight.sitl.dynamics import GRAVITY, Quadrotor, QuadrotorModel, QuadrotorState

DT = 1.0 / 400.0


def airborne(model: QuadrotorModel | None = None, rotor: float = 0.0,
             height: float = 50.0) -> Quadrotor:
    quad = Quadrotor(model, QuadrotorState(position=(0.0, 0.0, -height), on_ground=False))
    quad.state.rotor_speed = (rotor,) * 4
    return quad


def test_hover_thrust_equals_weight():
    quad = airborne()
    m = quad.model
    assert m.hover_thrust == pytest.approx(0.5)
    quad.state.rotor_speed = (quad.hover_rotor_speed(),) * 4
    assert quad.rotor_thrusts().sum() == pytest.approx(m.mass_kg * GRAVITY, rel=1e-12)
    for _ in range(400):
        quad.step([m.hover_thrust] * 4, DT)
    s = quad.state
    assert abs(s.position[2] + 50.0) < 1e-6
    assert np.abs(s.acceleration).max() < 1e-6
    # At hover the accelerometer feels exactly one g, upward (-z in FRD).
    np.testing.assert_allclose(s.specific_force, [0.0, 0.0, -GRAVITY], atol=1e-6)


def test_free_fall_follows_half_g_t_squared():
    quad = airborne(QuadrotorModel(drag_lin_n_per_m_s=0.0))
    t = 2.0
    for _ in range(int(t / DT)):
        quad.step([0.0] * 4, DT)
    fall = quad.state.position[2] + 50.0
    assert fall == pytest.approx(0.5 * GRAVITY * t * t, rel=2e-3)
    assert quad.state.velocity[2] == pytest.approx(GRAVITY * t, rel=1e-9)
    np.testing.assert_allclose(quad.state.specific_force, 0.0, atol=1e-9)  # weightless


def test_linear_drag_gives_terminal_velocity():
    model = QuadrotorModel(drag_lin_n_per_m_s=1.5)
    quad = airborne(model, height=1000.0)
    for _ in range(int(15.0 / DT)):
        quad.step([0.0] * 4, DT)
    assert quad.state.velocity[2] == pytest.approx(model.mass_kg * GRAVITY / 1.5, rel=1e-3)


def test_motor_lag_time_constant():
    quad = airborne()
    tau = quad.model.motor_tau_s
    for _ in range(round(tau / DT)):
        quad.step([1.0] * 4, DT)
    frac = quad.state.rotor_speed[0] / quad.model.omega_max_rad_s
    assert frac == pytest.approx(1.0 - math.exp(-1.0), abs=1e-3)
    for _ in range(round(4 * tau / DT)):
        quad.step([1.0] * 4, DT)
    assert quad.state.rotor_speed[0] / quad.model.omega_max_rad_s > 0.99


@pytest.mark.parametrize(
    ("extra", "axis", "sign"),
    [
        ((0, 1, 1, 0), 0, +1),   # left rotors (2 rear-left, 3 front-left) harder: roll right
        ((1, 0, 1, 0), 1, +1),   # front rotors (1, 3) harder: nose up
        ((1, 1, 0, 0), 2, +1),   # counter-clockwise rotors (1, 2) harder: yaw clockwise
    ],
)
def test_rotor_moments_have_px4_signs(extra, axis, sign):
    quad = airborne()
    hover = quad.model.hover_thrust
    quad.state.rotor_speed = (quad.hover_rotor_speed(),) * 4
    cmd = [hover + 0.05 * e for e in extra]
    for _ in range(40):
        quad.step(cmd, DT)
    rates = quad.state.rates
    assert sign * rates[axis] > 0.05
    others = [abs(rates[i]) for i in range(3) if i != axis]
    assert max(others) < 0.05 * abs(rates[axis]) + 1e-9


def test_rest_on_the_floor_and_lift_off():
    quad = Quadrotor()
    for _ in range(400):
        quad.step([0.3] * 4, DT)  # below hover: pressed onto the floor
    s = quad.state
    assert s.on_ground and s.position[2] == 0.0 and s.velocity == (0.0, 0.0, 0.0)
    np.testing.assert_allclose(s.specific_force, [0.0, 0.0, -GRAVITY], atol=1e-9)
    for _ in range(400):
        quad.step([0.7] * 4, DT)  # above hover: climbs
    assert not quad.state.on_ground and quad.state.position[2] < -0.5


def test_ground_keeps_the_vehicle_level_and_stops_sliding():
    q = quat.from_euler(0.2, -0.1, 1.0)
    quad = Quadrotor(state=QuadrotorState(velocity=(1.0, 0.0, 0.5), q=q, on_ground=True))
    for _ in range(800):
        quad.step([0.0] * 4, DT)
    roll, pitch, yaw = quat.to_euler(quad.state.q)
    assert abs(roll) < 1e-9 and abs(pitch) < 1e-9 and yaw == pytest.approx(1.0)
    assert quad.state.velocity == (0.0, 0.0, 0.0)


def test_nan_command_is_motor_off():
    # a NaN command steps exactly like a zero command (motors off), on any rotor mix
    quad, off = airborne(rotor=500.0), airborne(rotor=500.0)
    for _ in range(20):
        quad.step([math.nan, 0.6, math.nan, 0.6], DT)
        off.step([0.0, 0.6, 0.0, 0.6], DT)
    assert quad.state.rotor_speed == pytest.approx(off.state.rotor_speed, abs=1e-12)
    assert quad.state.rotor_speed[0] < 500.0 and quad.state.rotor_speed[1] > 500.0
    assert quad.state.position == pytest.approx(off.state.position, abs=1e-12)
