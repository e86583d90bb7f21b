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

Each sample is stamped at the end of its period (the time the sensor delivers it).
"""

from __future__ import annotations

from dataclasses import dataclass

from flight.sitl.dynamics import GRAVITY
from flight.sitl.quat import Vec3

#: Output rate of the IMU (Hz): HIGHRES_IMU's default stream rate.
IMU_RATE_HZ = 200.0


@dataclass(frozen=True)
class ImuSample:
    """One IMU output: the period's end (vehicle s), mean specific force (FRD, m/s^2) and
    mean body rate (FRD, rad/s)."""

    t: float
    accel: Vec3
    gyro: Vec3


class ImuSampler:
    """Averages the physics steps of each IMU period into one sample."""

    def __init__(self, steps_per_sample: int) -> None:
        if steps_per_sample < 1:
            raise ValueError(f"steps_per_sample must be >= 1, got {steps_per_sample}")
        self.steps_per_sample = int(steps_per_sample)
        #: The latest complete sample (before the first: at rest on level ground at t = 0).
        self.sample = ImuSample(0.0, (0.0, 0.0, -GRAVITY), (0.0, 0.0, 0.0))
        self._n = 0
        self._acc = [0.0, 0.0, 0.0]
        self._gyr = [0.0, 0.0, 0.0]

    def add(self, t: float, specific_force: Vec3, gyro_rate: Vec3) -> None:
        """Take one physics step's readings, ending at vehicle time ``t``."""
        acc, gyr = self._acc, self._gyr
        for i in range(3):
            acc[i] += specific_force[i]
            gyr[i] += gyro_rate[i]
        self._n += 1
        if self._n == self.steps_per_sample:
            k = 1.0 / self._n
            self.sample = ImuSample(t, (acc[0] * k, acc[1] * k, acc[2] * k),
                                    (gyr[0] * k, gyr[1] * k, gyr[2] * k))
            self._n = 0
            self._acc = [0.0, 0.0, 0.0]
            self._gyr = [0.0, 0.0, 0.0]
