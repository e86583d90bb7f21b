"""Rigid-body quadrotor physics in NED / FRD (as PX4's SIH simulator models it).

State: position and velocity in the local NED frame (origin at home, on the floor), attitude
``q = ned_from_frd`` (scalar first), body rates in FRD, and the four rotor speeds.

Forces and torques:

- Each rotor's speed follows its command with a first-order lag (``motor_tau_s``), integrated
  exactly over a step; the command maps a normalised thrust ``u`` in [0, 1] to the rotor
  speed ``omega_max * sqrt(u)``, so at steady state the thrust ``k_f * omega^2`` is
  ``u * thrust_max`` (linear thrust in ``u``, PX4's THR_MDL_FAC = 0).
- Rotor thrust acts along -z of the body; rotor ``i`` at ``(x_i, y_i)`` gives the moments
  ``(-y_i T_i, x_i T_i)``; its drag torque is ``km_i T_i`` about z (``km > 0`` for a
  counter-clockwise rotor, as PX4's CA_ROTORn_KM).
- Linear drag ``-c_lin v`` and rotational drag ``-c_rot w``; gravity ``+g`` on NED z.
- Ground contact: the floor is ``z = 0``. A vehicle pressed onto it stays on it (no
  penetration, no bounce), Coulomb friction stops it sliding, and the landing gear holds it
  level (roll and pitch are removed, yaw is kept). It lifts off when thrust exceeds weight.
  The inertial readings of a step (``specific_force``, ``gyro_rate``) are its velocity and
  attitude changes over its duration, so integrating them gives back the motion, the stop
  at touch-down included (one 400 Hz step of ~30 g at 0.7 m/s).

The rotor layout is PX4's quadrotor X: 1 front right (CCW), 2 rear left (CCW), 3 front
left (CW), 4 rear right (CW). The default airframe is a 1.5 kg, 3DR Iris-sized quadrotor with
a thrust-to-weight ratio of 2, so it hovers at exactly half thrust (MPC_THR_HOVER = 0.5).

Integration is semi-implicit Euler (velocities first, then positions and the attitude by its
exponential map) at the vehicle's physics rate (400 Hz by default).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from flight.sitl import quat

F64 = NDArray[np.float64]

GRAVITY = 9.80665


@dataclass(frozen=True)
class QuadrotorModel:
    """Physical constants of the airframe (SI units)."""

    mass_kg: float = 1.5
    inertia_kgm2: tuple[float, float, float] = (0.029, 0.029, 0.055)
    arm_length_m: float = 0.25
    #: Maximum thrust of one rotor (N): twice the hover thrust of the default airframe.
    thrust_max_n: float = 2.0 * 1.5 * GRAVITY / 4.0
    omega_max_rad_s: float = 1100.0
    #: Rotor drag torque per thrust (m), PX4's CA_ROTORn_KM.
    km_m: float = 0.05
    motor_tau_s: float = 0.02
    drag_lin_n_per_m_s: float = 0.15
    drag_rot_nm_per_rad_s: float = 0.003
    ground_friction: float = 0.6

    @property
    def k_f(self) -> float:
        """Thrust coefficient (N s^2 / rad^2): thrust = k_f * omega^2."""
        return self.thrust_max_n / self.omega_max_rad_s**2

    @property
    def hover_thrust(self) -> float:
        """Normalised per-rotor command that carries the weight."""
        return self.mass_kg * GRAVITY / (4.0 * self.thrust_max_n)

    def rotor_positions(self) -> F64:
        """(4, 2) rotor positions (x forward, y right) in PX4's quad X order."""
        a = self.arm_length_m / math.sqrt(2.0)
        return np.array([[a, a], [-a, -a], [a, -a], [-a, a]])

    def rotor_km(self) -> F64:
        """(4,) signed drag-torque ratios: + for CCW rotors (1, 2), - for CW (3, 4)."""
        return np.array([self.km_m, self.km_m, -self.km_m, -self.km_m])

    def effectiveness(self) -> F64:
        """(4, 4) map from rotor thrusts (N) to [roll, pitch, yaw torque (N m), thrust (N)]."""
        pos = self.rotor_positions()
        return np.vstack([-pos[:, 1], pos[:, 0], self.rotor_km(), np.ones(4)])


@dataclass
class QuadrotorState:
    """The true state (NED / FRD), as float tuples (the inner loops' currency)."""

    position: quat.Vec3 = (0.0, 0.0, 0.0)
    velocity: quat.Vec3 = (0.0, 0.0, 0.0)
    q: quat.Quat = quat.IDENTITY
    rates: quat.Vec3 = (0.0, 0.0, 0.0)
    rotor_speed: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    #: Acceleration in NED (m/s^2) over the last step, gravity included.
    acceleration: quat.Vec3 = (0.0, 0.0, 0.0)
    #: Angular acceleration in FRD (rad/s^2) over the last step.
    angular_acceleration: quat.Vec3 = (0.0, 0.0, 0.0)
    #: Specific force in FRD (m/s^2) over the last step: what an accelerometer measures.
    specific_force: quat.Vec3 = (0.0, 0.0, -GRAVITY)
    #: Mean body rate in FRD (rad/s) over the last step: the attitude change over the step as
    #: a rate, what a gyro integrates. It equals ``rates`` in the air; when the landing gear
    #: levels the vehicle on touch-down, the gyro feels that rotation too.
    gyro_rate: quat.Vec3 = (0.0, 0.0, 0.0)
    on_ground: bool = True


class Quadrotor:
    """Integrates a :class:`QuadrotorState` under rotor commands."""

    def __init__(self, model: QuadrotorModel | None = None,
                 state: QuadrotorState | None = None) -> None:
        self.model = model or QuadrotorModel()
        self.state = state or QuadrotorState()
        m = self.model
        self._J = tuple(float(j) for j in m.inertia_kgm2)
        self._pos = [tuple(r) for r in m.rotor_positions().tolist()]
        self._km = m.rotor_km().tolist()
        self._kf = m.k_f
        self._lag_dt = -1.0
        self._lag = 0.0

    def rotor_thrusts(self) -> F64:
        """(4,) current rotor thrusts (N)."""
        return self._kf * np.asarray(self.state.rotor_speed) ** 2

    def hover_rotor_speed(self) -> float:
        """Rotor speed (rad/s) whose thrust carries a quarter of the weight."""
        return self.model.omega_max_rad_s * math.sqrt(self.model.hover_thrust)

    def step(self, command: Sequence[float], dt: float) -> None:
        """Advance by ``dt`` seconds with normalised rotor commands (4) in [0, 1]."""
        m, s = self.model, self.state
        if dt != self._lag_dt:
            self._lag_dt, self._lag = dt, 1.0 - math.exp(-dt / m.motor_tau_s)
        lag, kf, w_max = self._lag, self._kf, m.omega_max_rad_s
        omega = []
        for c, w in zip(command, s.rotor_speed):
            c = 0.0 if math.isnan(c) else min(max(c, 0.0), 1.0)
            # First-order rotor lag, exact for a command held over the step.
            omega.append(w + (w_max * math.sqrt(c) - w) * lag)
        thrusts = [kf * w * w for w in omega]
        total = sum(thrusts)
        tx = ty = tz = 0.0
        for (rx, ry), km, t in zip(self._pos, self._km, thrusts):
            tx -= ry * t
            ty += rx * t
            tz += km * t
        zx, zy, zz = quat.dcm_z(s.q)
        vx, vy, vz = s.velocity
        cd, mass = m.drag_lin_n_per_m_s, m.mass_kg
        ax = (-zx * total - cd * vx) / mass
        ay = (-zy * total - cd * vy) / mass
        az = (-zz * total - cd * vz) / mass + GRAVITY

        # Rotational dynamics: J w' = tau - w x J w - c_rot w.
        wx, wy, wz = s.rates
        jx, jy, jz = self._J
        cr = m.drag_rot_nm_per_rad_s
        hx, hy, hz = jx * wx, jy * wy, jz * wz
        dwx = (tx - (wy * hz - wz * hy) - cr * wx) / jx
        dwy = (ty - (wz * hx - wx * hz) - cr * wy) / jy
        dwz = (tz - (wx * hy - wy * hx) - cr * wz) / jz
        nvx, nvy, nvz = vx + ax * dt, vy + ay * dt, vz + az * dt
        nwx, nwy, nwz = wx + dwx * dt, wy + dwy * dt, wz + dwz * dt

        q = s.q
        px, py, pz = s.position
        on_ground = pz >= 0.0 and nvz >= 0.0
        if on_ground:
            # The floor carries what thrust does not: no vertical motion, no tipping.
            pressed = max(az, 0.0)
            nvz = 0.0
            speed = math.hypot(nvx, nvy)
            dv = m.ground_friction * pressed * dt
            if speed <= dv:
                nvx = nvy = 0.0
            else:
                nvx, nvy = nvx * (1.0 - dv / speed), nvy * (1.0 - dv / speed)
            q = quat.from_yaw(quat.yaw_of(q))
            nwx = nwy = 0.0
            nwz *= max(0.0, 1.0 - 20.0 * dt)  # the gear's friction stops yawing
            ax, ay, az = (nvx - vx) / dt, (nvy - vy) / dt, (nvz - vz) / dt
        px, py, pz = px + nvx * dt, py + nvy * dt, pz + nvz * dt
        if on_ground:
            pz = 0.0
        q = quat.normalized(quat.mul(q, quat.from_axis_angle(nwx * dt, nwy * dt, nwz * dt)))
        if on_ground:
            dx, dy, dz = quat.to_axis_angle(quat.mul(quat.conj(s.q), q))
            s.gyro_rate = (dx / dt, dy / dt, dz / dt)
        else:
            s.gyro_rate = (nwx, nwy, nwz)
        s.position = (px, py, pz)
        s.velocity = (nvx, nvy, nvz)
        s.rates = (nwx, nwy, nwz)
        s.angular_acceleration = ((nwx - wx) / dt, (nwy - wy) / dt, (nwz - wz) / dt)
        s.q = q
        s.rotor_speed = tuple(omega)  # type: ignore[assignment]
        s.acceleration = (ax, ay, az)
        s.on_ground = on_ground
        # An accelerometer measures everything but gravity, in the body frame.
        s.specific_force = quat.rotate_inv(q, (ax, ay, az - GRAVITY))
