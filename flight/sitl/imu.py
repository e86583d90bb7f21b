"""The built-in vehicle's IMU: samples at 200 Hz, each the mean over its period.

A MEMS IMU does not read the specific force at one instant: its sensor runs at kHz and its
filter and decimation average the readings into each output sample (PX4 integrates them into
delta velocities and delta angles). This one averages the physics steps of each 5 ms period
(``physics_rate_hz`` is a multiple of 200, so a period is a whole number of steps), so that
the samples times their period integrate to the vehicle's true velocity and attitude change.
A point sample would not: the stop at touch-down lasts one 400 Hz step, so a 200 Hz point
sample saw it twice as long, or missed it, and the visual-inertial odometry fed with it went
on descending through the floor and diverged (measured: 0.46 m of error 0.8 s after
touch-down, then a re-initialisation, in every default flight).

A sample is the mean over the last period's steps, stamped at its last step (the time the
sensor delivers it): HIGHRES_IMU, read every 5 ms, then gets periods that tile the vehicle's
clock, and its stamps keep increasing however a stream's schedule falls on the steps.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from flight.sitl.dynamics import GRAVITY
from flight.sitl.quat import Vec3

#: Output rate of the IMU (Hz): HIGHRES_IMU's default stream rate.
IMU_RATE_HZ = 200.0


@dataclass(frozen=True)
class ImuSample:
    """One IMU output: its time (vehicle s), mean specific force (FRD, m/s^2) and mean body
    rate (FRD, rad/s) over the period ending then."""

    t: float
    accel: Vec3
    gyro: Vec3


class ImuSampler:
    """The mean of the last period's physics-step readings."""

    def __init__(self, steps_per_sample: int) -> None:
        if steps_per_sample < 1:
            raise ValueError(f"steps_per_sample must be >= 1, got {steps_per_sample}")
        self.steps_per_sample = int(steps_per_sample)
        self._steps: deque[tuple[Vec3, Vec3]] = deque(maxlen=self.steps_per_sample)
        self._t = 0.0
        # before the first step: at rest on level ground at t = 0
        self._sample: ImuSample | None = ImuSample(0.0, (0.0, 0.0, -GRAVITY), (0.0, 0.0, 0.0))

    def add(self, t: float, specific_force: Vec3, gyro_rate: Vec3) -> None:
        """Take one physics step's readings, ending at vehicle time ``t``."""
        self._steps.append((specific_force, gyro_rate))
        self._t = t
        self._sample = None  # built when read: steps outnumber reads

    @property
    def sample(self) -> ImuSample:
        """The mean over the last ``steps_per_sample`` steps (fewer at the very start)."""
        if self._sample is None:
            k = 1.0 / len(self._steps)
            acc = tuple(sum(f[i] for f, _ in self._steps) * k for i in range(3))
            gyr = tuple(sum(w[i] for _, w in self._steps) * k for i in range(3))
            self._sample = ImuSample(self._t, acc, gyr)  # type: ignore[arg-type]
        return self._sample
