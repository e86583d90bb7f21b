"""Telemetry messages of the built-in vehicle, built from the autopilot's state.

Every time stamp is on the vehicle clock (``time_boot_ms`` / ``time_usec`` since boot), so the
streams stay consistent at any ``--speed``. Positions, velocities and the attitude are the
simulator's truth (this vehicle's "EKF"); HIGHRES_IMU is the true specific force (FRD, m/s^2)
and body rate (rad/s), each the mean over its 5 ms period (``flight.sitl.imu``), plus white
noise if enabled (accelerometer 0.02 m/s^2, gyro 0.002 rad/s, magnetometer 0.002 gauss,
barometer 0.01 hPa, one sigma per sample), with the Earth's field at home (a dipole-free
constant field: 0.216 gauss north, 0.007 east, 0.426 down) and the ISA pressure at the
vehicle's altitude.

Default rates (Hz) follow PX4's "onboard" profile on the API link and its "normal" profile on
the ground-station link, except HIGHRES_IMU at 200 Hz on the API link (PathFinder's VIO uses
it). SET_MESSAGE_INTERVAL changes them per link, up to :data:`MAX_RATE_HZ`.
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flight.sitl import quat
from flight.sitl.autopilot import Autopilot
from flight.sitl.modes import base_mode

MSG_HEARTBEAT = 0
MSG_SYS_STATUS = 1
MSG_SYSTEM_TIME = 2
MSG_GPS_RAW_INT = 24
MSG_GPS_GLOBAL_ORIGIN = 49
MSG_ATTITUDE = 30
MSG_ATTITUDE_QUATERNION = 31
MSG_LOCAL_POSITION_NED = 32
MSG_GLOBAL_POSITION_INT = 33
MSG_MISSION_CURRENT = 42
MSG_VFR_HUD = 74
MSG_HIGHRES_IMU = 105
MSG_ALTITUDE = 141
MSG_BATTERY_STATUS = 147
MSG_AUTOPILOT_VERSION = 148
MSG_HOME_POSITION = 242
MSG_EXTENDED_SYS_STATE = 245
MSG_ODOMETRY = 331

#: Highest stream rate SET_MESSAGE_INTERVAL may ask for (Hz, vehicle time).
MAX_RATE_HZ = 400.0

#: API (offboard) link default rates, Hz.
API_RATES: dict[int, float] = {
    MSG_HEARTBEAT: 1.0, MSG_SYS_STATUS: 5.0, MSG_SYSTEM_TIME: 1.0, MSG_GPS_RAW_INT: 5.0,
    MSG_ATTITUDE: 50.0, MSG_ATTITUDE_QUATERNION: 50.0, MSG_LOCAL_POSITION_NED: 30.0,
    MSG_GLOBAL_POSITION_INT: 50.0, MSG_MISSION_CURRENT: 1.0, MSG_VFR_HUD: 4.0,
    MSG_HIGHRES_IMU: 200.0, MSG_ALTITUDE: 10.0, MSG_BATTERY_STATUS: 1.0,
    MSG_HOME_POSITION: 0.5, MSG_EXTENDED_SYS_STATE: 5.0, MSG_ODOMETRY: 30.0,
}
#: Ground-station link default rates, Hz.
GCS_RATES: dict[int, float] = {
    MSG_HEARTBEAT: 1.0, MSG_SYS_STATUS: 1.0, MSG_SYSTEM_TIME: 1.0, MSG_GPS_RAW_INT: 1.0,
    MSG_ATTITUDE: 10.0, MSG_ATTITUDE_QUATERNION: 10.0, MSG_LOCAL_POSITION_NED: 5.0,
    MSG_GLOBAL_POSITION_INT: 5.0, MSG_MISSION_CURRENT: 1.0, MSG_VFR_HUD: 4.0,
    MSG_ALTITUDE: 1.0, MSG_BATTERY_STATUS: 0.5, MSG_HOME_POSITION: 0.5,
    MSG_EXTENDED_SYS_STATE: 1.0,
}

# MAV_SYS_STATUS_SENSOR bits
S_GYRO, S_ACCEL, S_MAG, S_BARO, S_GPS = 1, 2, 4, 8, 32
S_VISION = 128
S_RATE_CTRL, S_ATT_CTRL, S_YAW_CTRL, S_Z_CTRL, S_XY_CTRL = 1024, 2048, 4096, 8192, 16384
S_MOTORS = 32768
S_AHRS = 0x200000
S_BATTERY = 0x2000000
S_PREARM = 0x10000000
PRESENT = (S_GYRO | S_ACCEL | S_MAG | S_BARO | S_GPS | S_RATE_CTRL | S_ATT_CTRL | S_YAW_CTRL
           | S_Z_CTRL | S_XY_CTRL | S_MOTORS | S_AHRS | S_BATTERY | S_PREARM)

#: AUTOPILOT_VERSION.capabilities (MAV_PROTOCOL_CAPABILITY), as PX4 advertises them.
CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY)
#: Reported as PX4 v1.15.0 release (major << 24 | minor << 16 | patch << 8 | 0xFF).
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 0xFF

EARTH_FIELD_NED_GAUSS = (0.216, 0.007, 0.426)


def pressure_hpa(alt_amsl_m: float) -> float:
    """ISA static pressure at an altitude (hPa)."""
    return 1013.25 * (1.0 - 2.25577e-5 * alt_amsl_m) ** 5.25588


class Telemetry:
    """Builds each stream's message from the autopilot (call on the vehicle's thread)."""

    def __init__(self, ap: Autopilot, instance: int = 0, imu_noise: bool = True,
                 seed: int = 0) -> None:
        self.ap = ap
        self.instance = instance
        self.imu_noise = imu_noise
        self.rng = np.random.default_rng(seed)
        self.comm_errors = 0
        self.uid = 0x5046_0000_0000_0000 + instance  # "PF" + instance: MAVSDK keys on it
        self._geo_step = -1
        self._geo_cache = (0.0, 0.0, 0.0)
        self._builders = {
            MSG_HEARTBEAT: self.heartbeat, MSG_SYS_STATUS: self.sys_status,
            MSG_SYSTEM_TIME: self.system_time, MSG_GPS_RAW_INT: self.gps_raw_int,
            MSG_ATTITUDE: self.attitude, MSG_ATTITUDE_QUATERNION: self.attitude_quaternion,
            MSG_LOCAL_POSITION_NED: self.local_position_ned,
            MSG_GLOBAL_POSITION_INT: self.global_position_int,
            MSG_MISSION_CURRENT: self.mission_current, MSG_VFR_HUD: self.vfr_hud,
            MSG_HIGHRES_IMU: self.highres_imu, MSG_ALTITUDE: self.altitude,
            MSG_BATTERY_STATUS: self.battery_status,
            MSG_AUTOPILOT_VERSION: self.autopilot_version,
            MSG_HOME_POSITION: self.home_position,
            MSG_EXTENDED_SYS_STATE: self.extended_sys_state, MSG_ODOMETRY: self.odometry,
            MSG_GPS_GLOBAL_ORIGIN: self.gps_global_origin,
        }

    @property
    def known(self) -> frozenset[int]:
        """Message IDs this vehicle can send on request or as a stream."""
        return frozenset(self._builders)

    def build(self, msg_id: int) -> mavlink.MAVLink_message | None:
        """The message ``msg_id`` now, or None if the vehicle does not produce it."""
        builder = self._builders.get(msg_id)
        return builder() if builder is not None else None

    # ------------------------------------------------------------------ helpers
    def _ms(self) -> int:
        return int(self.ap.t * 1000.0) & 0xFFFFFFFF

    def _us(self) -> int:
        return round(self.ap.t * 1e6)

    def _geo(self) -> tuple[float, float, float]:
        """Geodetic position, computed once per physics step (several streams need it)."""
        step = self.ap._step_i
        if self._geo_step != step:
            self._geo_step = step
            self._geo_cache = self.ap.origin.geodetic_from_ned(self.ap.state.position)
        return self._geo_cache

    # ------------------------------------------------------------------ messages
    def heartbeat(self) -> mavlink.MAVLink_message:
        """HEARTBEAT: quadrotor, PX4, PX4 custom mode."""
        ap = self.ap
        if ap.armed and (ap.failsafe_reason is not None or ap.pending is not None):
            status = mavlink.MAV_STATE_CRITICAL
        elif ap.armed:
            status = mavlink.MAV_STATE_ACTIVE
        else:
            status = mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
            base_mode(ap.mode, ap.armed), ap.mode.custom_mode, status, 3)

    def sensor_health(self) -> tuple[int, int, int]:
        """SYS_STATUS (present, enabled, health) bitmasks."""
        ap, p = self.ap, self.ap.params
        present = PRESENT | (S_VISION if ap.vision_fresh() else 0)
        health = present
        failed = {"gyro": S_GYRO, "accel": S_ACCEL, "mag": S_MAG, "baro": S_BARO,
                  "gps": S_GPS}
        for unit, bit in failed.items():
            if unit in ap.failures:
                health &= ~bit
        # MAVSDK reads the calibration state from these bits (PX4 does the same).
        for name, bit in (("CAL_GYRO0_ID", S_GYRO), ("CAL_ACC0_ID", S_ACCEL),
                          ("CAL_MAG0_ID", S_MAG)):
            if p[name] == 0:
                health &= ~bit
        if "gyro" in ap.failures or "accel" in ap.failures:
            health &= ~S_AHRS
        if ap.battery_warning() >= 2:
            health &= ~S_BATTERY
        if ap.prearm_failures():
            health &= ~S_PREARM
        return present, present, health

    def sys_status(self) -> mavlink.MAVLink_message:
        """SYS_STATUS: sensor bits, battery, communication errors."""
        present, enabled, health = self.sensor_health()
        b = self.ap.battery.reading()
        return mavlink.MAVLink_sys_status_message(
            present, enabled, health, 250, int(max(0.0, min(b.voltage_v * 1000, 65534))),
            int(min(b.current_a * 100, 32767)), round(b.remaining * 100), 0,
            min(self.comm_errors, 65535), 0, 0, 0, 0, 0, 0, 0)

    def system_time(self) -> mavlink.MAVLink_message:
        """SYSTEM_TIME: no UTC source (0), boot time on the vehicle clock."""
        return mavlink.MAVLink_system_time_message(0, self._ms())

    def gps_raw_int(self) -> mavlink.MAVLink_message:
        """GPS_RAW_INT: a 3D fix at the true position (no fix while the GPS is failed)."""
        lat, lon, alt = self._geo()
        vn, ve, _ = self.ap.state.velocity
        failed = "gps" in self.ap.failures
        cog = (math.degrees(math.atan2(ve, vn)) % 360.0) * 100 if math.hypot(vn, ve) > 0.1 \
            else 65535
        return mavlink.MAVLink_gps_raw_int_message(
            self._us(), 1 if failed else 3, 0 if failed else round(lat * 1e7),
            0 if failed else round(lon * 1e7), round(alt * 1000), 80, 120,
            int(math.hypot(vn, ve) * 100), int(cog), 0 if failed else 12,
            round(alt * 1000), 500, 800, 200, 0, 0)

    def attitude(self) -> mavlink.MAVLink_message:
        """ATTITUDE: Euler angles (rad) and body rates (rad/s)."""
        s = self.ap.state
        r, p, y = quat.to_euler(s.q)
        return mavlink.MAVLink_attitude_message(self._ms(), r, p, y, *s.rates)

    def attitude_quaternion(self) -> mavlink.MAVLink_message:
        """ATTITUDE_QUATERNION: NED-from-FRD quaternion and body rates."""
        s = self.ap.state
        return mavlink.MAVLink_attitude_quaternion_message(self._ms(), *s.q, *s.rates,
                                                           [0.0, 0.0, 0.0, 0.0])

    def local_position_ned(self) -> mavlink.MAVLink_message:
        """LOCAL_POSITION_NED: position and velocity in the local NED frame."""
        s = self.ap.state
        return mavlink.MAVLink_local_position_ned_message(self._ms(), *s.position, *s.velocity)

    def global_position_int(self) -> mavlink.MAVLink_message:
        """GLOBAL_POSITION_INT: geodetic position, altitude above home, velocity, heading."""
        s = self.ap.state
        lat, lon, alt = self._geo()
        rel = self.ap.home_ned[2] - s.position[2]
        hdg = round(math.degrees(quat.yaw_of(s.q)) % 360.0 * 100) % 36000
        vn, ve, vd = s.velocity
        return mavlink.MAVLink_global_position_int_message(
            self._ms(), round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
            round(rel * 1000), int(vn * 100), int(ve * 100), int(vd * 100), hdg)

    def mission_current(self) -> mavlink.MAVLink_message:
        """MISSION_CURRENT: current item, count, mission state and mode."""
        ap = self.ap
        n = len(ap.runner.items)
        in_mission = ap.mode.name == "MISSION"
        return mavlink.MAVLink_mission_current_message(
            ap.runner.current if n else 0, n if n else 65535,
            ap.runner.state(in_mission), 1 if in_mission else 2)

    def vfr_hud(self) -> mavlink.MAVLink_message:
        """VFR_HUD: ground speed, heading, throttle, altitude, climb rate."""
        s = self.ap.state
        _, _, alt = self._geo()
        hdg = int(math.degrees(quat.yaw_of(s.q)) % 360.0)
        thr = round(min(max(self.ap.ctrl.thrust_sp if self.ap.armed else 0.0, 0), 1) * 100)
        gs = math.hypot(s.velocity[0], s.velocity[1])
        return mavlink.MAVLink_vfr_hud_message(gs, gs, hdg, thr, alt, -s.velocity[2])

    def highres_imu(self) -> mavlink.MAVLink_message:
        """HIGHRES_IMU: the IMU's latest sample (its period's mean specific force, FRD,
        m/s^2, and body rate, rad/s, stamped at the period's end), field, pressure."""
        s = self.ap.state
        sample = self.ap.imu.sample
        acc, gyr = list(sample.accel), list(sample.gyro)
        mag = list(quat.rotate_inv(s.q, EARTH_FIELD_NED_GAUSS))
        _, _, alt = self._geo()
        press = pressure_hpa(alt)
        if self.imu_noise:
            n = self.rng.standard_normal(10)
            acc = [a + 0.02 * e for a, e in zip(acc, n[0:3])]
            gyr = [g + 0.002 * e for g, e in zip(gyr, n[3:6])]
            mag = [m + 0.002 * e for m, e in zip(mag, n[6:9])]
            press += 0.01 * n[9]
        return mavlink.MAVLink_highres_imu_message(
            round(sample.t * 1e6), *acc, *gyr, *mag, press, 0.0, alt, 25.0, 0x1FFF, 0)

    def altitude(self) -> mavlink.MAVLink_message:
        """ALTITUDE: monotonic, AMSL, local, relative (terrain unknown: NaN)."""
        s = self.ap.state
        _, _, alt = self._geo()
        rel = self.ap.home_ned[2] - s.position[2]
        return mavlink.MAVLink_altitude_message(self._us(), alt, alt, -s.position[2], rel,
                                                math.nan, -s.position[2])

    def battery_status(self) -> mavlink.MAVLink_message:
        """BATTERY_STATUS: pack voltage (first cell field, as PX4), current, charge."""
        ap = self.ap
        b = ap.battery.reading()
        voltages = [int(min(b.voltage_v * 1000, 65534))] + [65535] * 9
        state = {0: mavlink.MAV_BATTERY_CHARGE_STATE_OK, 1: mavlink.MAV_BATTERY_CHARGE_STATE_LOW,
                 2: mavlink.MAV_BATTERY_CHARGE_STATE_CRITICAL,
                 3: mavlink.MAV_BATTERY_CHARGE_STATE_EMERGENCY}[ap.battery_warning()]
        drain = ap.params["SIM_BAT_DRAIN"]
        time_left = int(b.remaining * drain) if ap.armed else 0
        return mavlink.MAVLink_battery_status_message(
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767, voltages,
            int(min(b.current_a * 100, 32767)), int(b.consumed_mah),
            int(b.consumed_mah * b.voltage_v * 36 / 1000), round(b.remaining * 100),
            time_left, state, [0, 0, 0, 0], 0, 0)

    def autopilot_version(self) -> mavlink.MAVLink_message:
        """AUTOPILOT_VERSION: PX4-like capabilities and version, a per-instance uid."""
        return mavlink.MAVLink_autopilot_version_message(
            CAPABILITIES, FLIGHT_SW_VERSION, FLIGHT_SW_VERSION, 0, 0, b"pathfnd\x00",
            b"\x00" * 8, b"\x00" * 8, 0, 0, self.uid, [0] * 18)

    def home_position(self) -> mavlink.MAVLink_message:
        """HOME_POSITION: geodetic and local home."""
        ap = self.ap
        lat, lon, alt = ap.home_geo
        x, y, z = (float(v) for v in ap.home_ned)
        return mavlink.MAVLink_home_position_message(
            round(lat * 1e7), round(lon * 1e7), round(alt * 1000), x, y, z,
            [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self._us())

    def gps_global_origin(self) -> mavlink.MAVLink_message:
        """GPS_GLOBAL_ORIGIN: the local frame's origin (the configured home)."""
        o = self.ap.origin
        return mavlink.MAVLink_gps_global_origin_message(
            round(o.lat_deg * 1e7), round(o.lon_deg * 1e7), round(o.alt_m * 1000), self._us())

    def extended_sys_state(self) -> mavlink.MAVLink_message:
        """EXTENDED_SYS_STATE: no VTOL, the landed state."""
        return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED,
                                                          self.ap.landed_state())

    def odometry(self) -> mavlink.MAVLink_message:
        """ODOMETRY: pose in LOCAL_NED, velocity and rates in BODY_FRD."""
        s = self.ap.state
        v_body = quat.rotate_inv(s.q, s.velocity)
        cov = [math.nan] + [0.0] * 20  # NaN first: covariance unknown (MAVLink convention)
        return mavlink.MAVLink_odometry_message(
            self._us(), mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD, *s.position,
            list(s.q), *v_body, *s.rates, cov, cov, 0, mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT,
            100)
