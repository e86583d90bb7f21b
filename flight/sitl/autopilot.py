"""The autopilot: commander (arming, modes, land detector, failsafes) over physics and control.

One :meth:`Autopilot.step` is one physics step (1 / physics rate). Every ``outer_div`` steps
(the position-loop rate, 100 Hz) the commander runs its checks, the current mode produces a
setpoint and the position loop runs; the attitude, rate and mixer loops and the physics run
every step. All times are the vehicle's clock (``Autopilot.t``, seconds since boot).

Modes (PX4 names, :mod:`flight.sitl.modes`): HOLD (AUTO.LOITER, the boot mode), TAKEOFF,
LAND, RTL, MISSION and OFFBOARD. The modes that need an RC (MANUAL, POSCTL, ...) are refused.

Arming (PX4 commander): refused with MAV_RESULT_DENIED and a STATUSTEXT "Arming denied: ..."
while a pre-arm check fails (an injected sensor failure, CAL_*_ID = 0, battery at or below
BAT_CRIT_THR, the vehicle outside the geofence when GF_ACTION is set, MISSION mode without a
mission, OFFBOARD without setpoints); PX4 answers TEMPORARILY_REJECTED there, which MAVSDK
reports the same way. A forced arm (param2 = 21196) skips them. Home is set where the vehicle
arms. Disarming in the air is refused unless forced. Auto-disarm: COM_DISARM_LAND after a
landing, COM_DISARM_PRFLT if armed without taking off. After a disarm, LAND, RTL and TAKEOFF
fall back to HOLD (a finished mission restarts from its first item).

Land detector: landed after LNDMC_TRIG_TIME of ground contact with the thrust below hover
(or a descent commanded); takeoff when armed, landed and the mode's setpoint is more than
0.3 m above the vehicle (the integrators start from zero, as PX4's takeoff state machine).

Failsafes (PX4's failsafe framework: a failsafe first holds for COM_FAIL_ACT_T, then acts;
changing mode during the hold takes over; in the air only, a landed vehicle is disarmed for
Land, Return and Terminate instead):

- offboard loss: OFFBOARD and no valid setpoint for COM_OF_LOSS_T -> COM_OBL_RC_ACT
  (0-2, RC modes, are Return here: there is no RC);
- data link loss: no message from a ground station (a HEARTBEAT of type GCS, then any message
  from it) for COM_DL_LOSS_T -> NAV_DLL_ACT (0: only a warning); only once a GCS was heard;
- geofence: outside the uploaded fence or the GF_MAX_* limits -> GF_ACTION, immediately;
- battery: below BAT_LOW_THR / BAT_CRIT_THR / BAT_EMERGEN_THR -> COM_LOW_BAT_ACT (emergency
  landing immediately);
- position loss (a GPS failure in the air) -> Land, immediately.

For in-process users and tests the autopilot keeps exact vehicle-time logs: ``mode_log``
(every mode change), ``arm_log`` (arm / disarm and why), ``failsafe_log``
(:class:`FailsafeEvent`: time, reason, action, position) and ``reached_log``
(MISSION_ITEM_REACHED).

External vision (ODOMETRY, VISION_POSITION_ESTIMATE): this vehicle's "EKF" is the simulator's
truth; vision is not fused. Each valid sample is recorded with its innovation (measured minus
estimated position, NED) and marks MAV_SYS_STATUS_SENSOR_VISION_POSITION present and healthy
for one second.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from flight.frames import GeodeticHome
from flight.sitl import quat
from flight.sitl.battery import Battery
from flight.sitl.controller import CascadeController, PositionSetpoint
from flight.sitl.dynamics import GRAVITY, Quadrotor, QuadrotorModel, QuadrotorState
from flight.sitl.imu import IMU_RATE_HZ, ImuSampler
from flight.sitl.mission_runner import (
    MISSION_TYPE_MISSION,
    MISSION_TYPE_RALLY,
    Frame,
    MissionRunner,
    MissionStore,
)
from flight.sitl.modes import UNAVAILABLE_MODES, FlightMode, mode_from_px4
from flight.sitl.navigator import Navigator
from flight.sitl.offboard import OffboardTarget
from flight.sitl.params import ParamStore

F64 = NDArray[np.float64]

# MAV_RESULT
ACCEPTED = 0
TEMPORARILY_REJECTED = 1
DENIED = 2
UNSUPPORTED = 3
FAILED = 4

# MAV_LANDED_STATE
LANDED_ON_GROUND = 1
LANDED_IN_AIR = 2
LANDED_TAKEOFF = 3
LANDED_LANDING = 4

# MAV_SEVERITY
SEV_EMERGENCY = 0
SEV_CRITICAL = 2
SEV_WARNING = 4
SEV_NOTICE = 5
SEV_INFO = 6
#: Longest STATUSTEXT queued (characters; sent in 50-byte MAVLink 2 chunks).
MAX_STATUSTEXT = 500

#: PX4's magic number for a forced arm / disarm (param2 of MAV_CMD_COMPONENT_ARM_DISARM).
FORCE_MAGIC = 21196

#: Failure units of MAV_CMD_INJECT_FAILURE that this vehicle simulates.
FAILURE_UNITS = {0: "gyro", 1: "accel", 2: "mag", 3: "baro", 4: "gps"}

_OBL_ACTIONS = {0: "rtl", 1: "rtl", 2: "rtl", 3: "rtl", 4: "land", 5: "hold",
                6: "terminate", 7: "disarm"}
_DLL_ACTIONS = {1: "hold", 2: "rtl", 3: "land", 5: "terminate", 6: "disarm"}
_GF_ACTIONS = {1: "warn", 2: "hold", 3: "rtl", 4: "terminate", 5: "land"}
_ACTION_MODES = {"hold": FlightMode.HOLD, "rtl": FlightMode.RTL, "land": FlightMode.LAND}


@dataclass(frozen=True)
class FailsafeEvent:
    """A failsafe as it triggered: vehicle time, reason, action, position (NED)."""

    t: float
    reason: str
    action: str
    position_ned: F64


@dataclass(frozen=True)
class VisionSample:
    """An external-vision measurement as received, with its innovation (NED, m)."""

    t: float
    time_usec: int
    source: str
    position_ned: F64
    q: tuple[float, float, float, float] | None
    innovation_ned: F64


class Autopilot:
    """Physics, control and the commander of the built-in vehicle."""

    def __init__(self, params: ParamStore, origin: GeodeticHome,
                 model: QuadrotorModel | None = None, physics_rate_hz: float = 400.0,
                 outer_rate_hz: float = 100.0) -> None:
        self.params = params
        self.origin = origin
        self.model = model or QuadrotorModel()
        self.quad = Quadrotor(self.model)
        self.ctrl = CascadeController(params, self.model)
        self.dt = 1.0 / physics_rate_hz
        self.outer_div = max(1, round(physics_rate_hz / outer_rate_hz))
        self.dt_outer = self.dt * self.outer_div
        self.t = 0.0
        self._step_i = 0
        #: The IMU (HIGHRES_IMU reads its latest sample).
        self.imu = ImuSampler(max(1, round(physics_rate_hz / IMU_RATE_HZ)))
        self.nav = Navigator(params, np.zeros(3), 0.0)
        self.missions = MissionStore()
        self.runner = MissionRunner(params)
        self.battery = Battery(params)
        self.mode = FlightMode.HOLD
        #: Every mode change: (vehicle time, mode).
        self.mode_log: list[tuple[float, FlightMode]] = [(0.0, FlightMode.HOLD)]
        self.armed = False
        #: Every arm and disarm: (vehicle time, armed, why).
        self.arm_log: list[tuple[float, bool, str]] = []
        self.landed = True
        self.took_off = False
        self.t_armed = 0.0
        self.t_landed = 0.0
        self._contact_t = 0.0
        self.home_ned = np.zeros(3)
        self.home_geo = (origin.lat_deg, origin.lon_deg, origin.alt_m)
        self.home_version = 0
        self.failures: set[str] = set()
        self.statustexts: list[tuple[int, str]] = []
        self.mission_events: list[tuple] = []
        #: Every MISSION_ITEM_REACHED: (vehicle time, seq).
        self.reached_log: list[tuple[float, int]] = []
        self.offboard: OffboardTarget | None = None
        self.offboard_t = -math.inf
        self.offboard_rejected = 0
        self.gcs_seen = False
        self.gcs_t = -math.inf
        self.datalink_lost = False
        self.pending: tuple[str, float, str] | None = None
        self.failsafe_reason: str | None = None
        self.fence_breached = False
        self.failsafe_log: list[FailsafeEvent] = []
        self.battery_level = 0  # 0 ok, 1 low, 2 critical, 3 emergency
        self.vision: VisionSample | None = None
        self.vision_count = 0
        self.vision_rejected = 0
        self.motor_command: list[float] = [0.0] * 4
        self._takeoff_target: F64 | None = None
        self._rtl_phase = ""
        self._rtl_until = math.inf
        self._rtl_home = np.zeros(3)
        self._rtl_alt_down = 0.0
        self._takeoff_phase = ""
        self._takeoff_yaw = math.nan
        self._land_pending = False
        self._params_version = -1

    # ================================================================== state access
    @property
    def state(self) -> QuadrotorState:
        """The true physical state (NED / FRD)."""
        return self.quad.state

    def position(self) -> F64:
        """Position NED (m)."""
        return np.array(self.quad.state.position)

    def yaw(self) -> float:
        """Heading (rad, NED)."""
        return quat.yaw_of(self.quad.state.q)

    def landed_state(self) -> int:
        """MAV_LANDED_STATE as EXTENDED_SYS_STATE reports it."""
        if self.landed:
            return LANDED_ON_GROUND
        if self.nav.kind == "land":
            return LANDED_LANDING
        if self.mode is FlightMode.TAKEOFF:
            return LANDED_TAKEOFF
        return LANDED_IN_AIR

    def frame(self) -> Frame:
        """The mission coordinate anchors."""
        return Frame(self.origin, self.home_ned, self.home_geo[2])

    def say(self, severity: int, text: str) -> None:
        """Queue a STATUSTEXT (a long one goes out in MAVLink 2 chunks)."""
        self.statustexts.append((severity, text[:MAX_STATUSTEXT]))

    # ================================================================== main loop
    def step(self) -> None:
        """Advance the vehicle by one physics step."""
        if self._step_i % self.outer_div == 0:
            self._outer()
        s = self.quad.state
        if not self.armed:
            cmd = [0.0, 0.0, 0.0, 0.0]
        elif self.landed:
            cmd = self.ctrl.idle_output()
        else:
            cmd = self.ctrl.inner(s.q, s.rates, s.angular_acceleration, self.dt)
        self.motor_command = cmd
        self.quad.step(cmd, self.dt)
        thrust_ratio = sum(self.quad.rotor_thrusts()) / (self.model.mass_kg * GRAVITY)
        self.battery.step(thrust_ratio, self.armed, self.dt)
        self._step_i += 1
        self.t = self._step_i * self.dt
        self.imu.add(self.t, s.specific_force, s.gyro_rate)

    def _outer(self) -> None:
        if self.params_version_changed():
            self.ctrl.configure()
        self._land_detector()
        self._auto_disarm()
        self._failsafes()
        sp = self._mode_setpoint()
        s = self.quad.state
        if sp is None or not self.armed:
            return
        if self.landed:
            if self._climb_requested(sp):
                self.landed = False
                self.took_off = True
                self._contact_t = 0.0
                self.ctrl.reset()
            else:
                return
        if isinstance(sp, PositionSetpoint):
            self.ctrl.outer(sp, s.position, s.velocity, s.acceleration, s.q, self.dt_outer)
        else:
            self.ctrl.attitude(sp)

    def params_version_changed(self) -> bool:
        """Whether a parameter changed since the controllers last read them."""
        v = getattr(self.params, "version", 0)
        if v != self._params_version:
            self._params_version = v
            return True
        return False

    def _climb_requested(self, sp) -> bool:
        z = self.quad.state.position[2]
        if isinstance(sp, PositionSetpoint):
            if self.mode is FlightMode.OFFBOARD:
                pz, vz = sp.position[2], sp.velocity[2]
                return (math.isfinite(pz) and pz < z - 0.3) or (math.isfinite(vz) and vz < -0.3)
            return self.nav.climb_requested(np.array(self.quad.state.position))
        return sp.thrust > self.params["MPC_THR_HOVER"]  # attitude offboard

    # ================================================================== land detector
    def _land_detector(self) -> None:
        s = self.quad.state
        if self.landed:
            return
        if not self.armed:
            if s.on_ground:
                self._set_landed()
            return
        low_thrust = self.ctrl.thrust_sp < 0.9 * self.params["MPC_THR_HOVER"] \
            or self.nav.kind == "land"
        slow = math.hypot(*s.velocity) < 0.5
        if s.on_ground and low_thrust and slow:
            self._contact_t += self.dt_outer
            if self._contact_t >= self.params["LNDMC_TRIG_TIME"]:
                self._set_landed()
        else:
            self._contact_t = 0.0

    def _set_landed(self) -> None:
        self.landed = True
        self.t_landed = self.t
        self._contact_t = 0.0
        self.ctrl.reset()
        self.nav.reset(self.position(), self.yaw())
        self.say(SEV_INFO, "Landing detected")

    def _auto_disarm(self) -> None:
        if not (self.armed and self.landed):
            return
        if self.took_off:
            limit, since = self.params["COM_DISARM_LAND"], self.t_landed
        else:
            limit, since = self.params["COM_DISARM_PRFLT"], self.t_armed
        if limit >= 0 and self.t - since >= limit:
            self._disarm("auto disarm")

    # ================================================================== arming
    def prearm_failures(self) -> list[str]:
        """Reasons the vehicle may not arm now (empty: armable)."""
        p = self.params
        out = []
        names = {"gyro": "Gyro", "accel": "Accel", "mag": "Compass", "baro": "Baro"}
        for unit, label in names.items():
            if unit in self.failures:
                out.append(f"{label} sensor failure")
        if "gps" in self.failures:
            out.append("No valid global position (GPS)")
        for param, label in (("CAL_GYRO0_ID", "Gyro"), ("CAL_ACC0_ID", "Accel"),
                             ("CAL_MAG0_ID", "Compass")):
            if p[param] == 0:
                out.append(f"{label} not calibrated")
        if self.battery.remaining <= p["BAT_CRIT_THR"]:
            out.append("Battery critically low")
        if p["GF_ACTION"] != 0 and self._fence_violation() is not None:
            out.append("Vehicle outside geofence")
        if self.mode is FlightMode.MISSION and not self.runner.valid:
            out.append("No valid mission")
        if self.mode is FlightMode.OFFBOARD and not self.offboard_fresh():
            out.append("No offboard setpoints")
        return out

    def arm(self, force: bool = False) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM with param1 = 1."""
        if self.armed:
            return ACCEPTED
        failures = [] if force else self.prearm_failures()
        if failures:
            for reason in failures[:3]:
                self.say(SEV_CRITICAL, f"Arming denied: {reason}")
            return DENIED
        self.armed = True
        self.arm_log.append((self.t, True, "forced" if force else "command"))
        self.took_off = False
        self.t_armed = self.t
        if self.landed:
            self._set_home_here()
            self.nav.reset(self.position(), self.yaw())
            self.ctrl.reset()
        if self.mode is FlightMode.TAKEOFF:
            self._start_takeoff()
        if self.mode is FlightMode.MISSION:
            self.runner.enter()
        self.say(SEV_INFO, "Armed" + (" (forced)" if force else ""))
        return ACCEPTED

    def disarm(self, force: bool = False) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM with param1 = 0."""
        if not self.armed:
            return ACCEPTED
        if not self.landed and not force:
            self.say(SEV_CRITICAL, "Disarming denied: not landed")
            return TEMPORARILY_REJECTED
        self._disarm("forced" if not self.landed else "command")
        return ACCEPTED

    def _disarm(self, why: str) -> None:
        self.armed = False
        self.arm_log.append((self.t, False, why))
        self.pending = None
        self.ctrl.reset()
        self.say(SEV_INFO, f"Disarmed ({why})")
        if self.mode in (FlightMode.LAND, FlightMode.RTL, FlightMode.TAKEOFF):
            self._mode_to(FlightMode.HOLD)
        if self.landed:
            self.runner.reset_after_landing()

    def _set_home_here(self) -> None:
        self.home_ned = self.position()
        self.home_geo = self.origin.geodetic_from_ned(self.home_ned)
        self.home_version += 1

    def set_home(self, lat: float, lon: float, alt: float) -> int:
        """MAV_CMD_DO_SET_HOME with a given position."""
        if not all(math.isfinite(v) for v in (lat, lon, alt)) or abs(lat) > 90 or abs(lon) > 180:
            return DENIED
        ned = self.origin.ned_from_geodetic(lat, lon, alt)
        if math.hypot(ned[0], ned[1]) > 10_000:
            return DENIED
        self.home_ned = ned
        self.home_geo = (lat, lon, alt)
        self.home_version += 1
        return ACCEPTED

    def set_home_current(self) -> int:
        """MAV_CMD_DO_SET_HOME with param1 = 1."""
        self._set_home_here()
        return ACCEPTED

    # ================================================================== modes
    def set_mode_px4(self, main_mode: int, sub_mode: int) -> int:
        """MAV_CMD_DO_SET_MODE with PX4 custom main / sub mode."""
        mode = mode_from_px4(main_mode, sub_mode)
        if mode is None:
            name = UNAVAILABLE_MODES.get(main_mode)
            if name is not None:
                self.say(SEV_CRITICAL, f"Mode {name} not available (no RC)")
                return TEMPORARILY_REJECTED
            return DENIED
        return self.set_mode(mode)

    def set_mode(self, mode: FlightMode, external: bool = True) -> int:
        """Switch mode if it can be flown now; ``external``: a user request (takes over)."""
        if mode is FlightMode.OFFBOARD and not self.offboard_fresh():
            self.say(SEV_CRITICAL, "Offboard not available: no setpoints")
            return TEMPORARILY_REJECTED
        if mode is FlightMode.MISSION and not self.runner.valid:
            self.say(SEV_CRITICAL, "Mission not available: no valid mission")
            return TEMPORARILY_REJECTED
        if external:
            self.pending = None
            self.failsafe_reason = None
        self._enter(mode)
        return ACCEPTED

    def _mode_to(self, mode: FlightMode) -> None:
        if mode is not self.mode:
            self.mode_log.append((self.t, mode))
            if len(self.mode_log) > 1000:
                del self.mode_log[:500]
        self.mode = mode

    def _enter(self, mode: FlightMode) -> None:
        previous = self.mode
        self._mode_to(mode)
        airborne = self.armed and not self.landed
        if previous is FlightMode.OFFBOARD and mode is not FlightMode.OFFBOARD and airborne:
            # The client's setpoints, not the navigator, flew the vehicle: take over from
            # where it actually is (PX4's Hold holds at the current position).
            self.nav.take_over(self.position(), np.array(self.quad.state.velocity), self.yaw())
        if mode is FlightMode.HOLD:
            if airborne:
                self.nav.hold()
        elif mode is FlightMode.TAKEOFF:
            self._takeoff_target = None
            self._start_takeoff()
        elif mode is FlightMode.LAND:
            self._land_pending = False
            if airborne:
                self.nav.land()
        elif mode is FlightMode.RTL:
            self._start_rtl()
        elif mode is FlightMode.MISSION:
            self.runner.enter()
        elif mode is FlightMode.OFFBOARD:
            pass
        if previous is not mode:
            self.say(SEV_INFO, f"Mode {mode.name}")

    def offboard_fresh(self) -> bool:
        """Whether a valid offboard setpoint arrived within COM_OF_LOSS_T."""
        return self.offboard is not None and \
            self.t - self.offboard_t <= self.params["COM_OF_LOSS_T"]

    # ---------------------------------------------------------------- takeoff
    def takeoff(self, alt_amsl: float = math.nan, lat: float = math.nan, lon: float = math.nan,
                yaw_deg: float = math.nan) -> int:
        """MAV_CMD_NAV_TAKEOFF (NaN: MIS_TAKEOFF_ALT above home, here)."""
        if "gps" in self.failures:
            return TEMPORARILY_REJECTED
        pos = self.position()
        if math.isfinite(alt_amsl):
            down = -(alt_amsl - self.origin.alt_m)
        else:
            down = self.home_ned[2] - self.params["MIS_TAKEOFF_ALT"]
        if down > pos[2] - 0.1 and self.landed:
            return DENIED  # not above the ground
        target = np.array([pos[0], pos[1], down])
        if math.isfinite(lat) and math.isfinite(lon):
            ne = self.origin.ned_from_geodetic(lat, lon, self.origin.alt_m)
            if math.hypot(ne[0] - pos[0], ne[1] - pos[1]) > 10_000:
                return DENIED
            target[:2] = ne[:2]
        self._takeoff_target = target
        self._takeoff_yaw = math.radians(yaw_deg) if math.isfinite(yaw_deg) else math.nan
        self.pending = None
        self.failsafe_reason = None
        self._mode_to(FlightMode.TAKEOFF)
        self.say(SEV_INFO, "Mode TAKEOFF")
        self._start_takeoff()
        return ACCEPTED

    def _start_takeoff(self) -> None:
        pos = self.position()
        if self._takeoff_target is None:
            self._takeoff_target = np.array([pos[0], pos[1],
                                             self.home_ned[2] - self.params["MIS_TAKEOFF_ALT"]])
            self._takeoff_yaw = math.nan
        if self.armed:
            # Climb vertically; the horizontal part (if any) follows once at altitude.
            up = np.array([pos[0], pos[1], self._takeoff_target[2]])
            self.nav.fly_to(up, self._takeoff_yaw, takeoff=True)
            self._takeoff_phase = "climb"

    def _takeoff_update(self) -> None:
        if not self.armed or self.landed or self._takeoff_target is None:
            return
        pos = self.position()
        r_z = self.params["NAV_MC_ALT_RAD"]
        if self._takeoff_phase == "climb" and self.nav.reached(pos, math.inf, r_z):
            d = self._takeoff_target[:2] - pos[:2]
            if math.hypot(d[0], d[1]) > self.params["NAV_ACC_RAD"]:
                self.nav.fly_to(self._takeoff_target, self._takeoff_yaw)
                self._takeoff_phase = "move"
            else:
                self._takeoff_done()
        elif self._takeoff_phase == "move" and self.nav.reached(pos, self.params["NAV_ACC_RAD"],
                                                                r_z):
            self._takeoff_done()

    def _takeoff_done(self) -> None:
        self._takeoff_target = None
        self.say(SEV_INFO, "Takeoff complete")
        self._enter(FlightMode.HOLD)

    # ---------------------------------------------------------------- land, RTL, goto
    def land(self, lat: float = math.nan, lon: float = math.nan) -> int:
        """MAV_CMD_NAV_LAND (NaN position: here; else fly there first, then land)."""
        self.pending = None
        self.failsafe_reason = None
        self._enter(FlightMode.LAND)
        if math.isfinite(lat) and math.isfinite(lon) and self.armed and not self.landed:
            ne = self.origin.ned_from_geodetic(lat, lon, self.origin.alt_m)
            if math.hypot(*(ne[:2] - self.position()[:2])) > 10_000:
                return DENIED
            self.nav.fly_to(np.array([ne[0], ne[1], self.position()[2]]))
            self._land_pending = True
        return ACCEPTED

    def rtl(self) -> int:
        """MAV_CMD_NAV_RETURN_TO_LAUNCH."""
        return self.set_mode(FlightMode.RTL)

    def _start_rtl(self) -> None:
        self._rtl_phase = ""
        if not self.armed or self.landed:
            return
        p = self.params
        pos = self.position()
        # PX4 RTL_TYPE 0: the closest of home and the rally points.
        candidates = [self.home_ned.copy()]
        for it in self.missions.items(MISSION_TYPE_RALLY):
            ned = self.origin.ned_from_geodetic(it.lat_deg, it.lon_deg, self.origin.alt_m)
            candidates.append(np.array([ned[0], ned[1], self.home_ned[2]]))
        self._rtl_home = min(candidates, key=lambda c: math.hypot(*(c[:2] - pos[:2])))
        return_down = min(pos[2], self._rtl_home[2] - p["RTL_RETURN_ALT"])
        self._rtl_alt_down = return_down
        self.nav.fly_to(np.array([pos[0], pos[1], return_down]))
        self._rtl_phase = "climb"

    def _rtl_update(self) -> None:
        if not self._rtl_phase or not self.armed or self.landed:
            return
        p = self.params
        pos = self.position()
        if self._rtl_phase == "climb" and self.nav.leg_done:
            self.nav.fly_to(np.array([self._rtl_home[0], self._rtl_home[1],
                                      self._rtl_alt_down]))
            self._rtl_phase = "return"
        elif self._rtl_phase == "return" and self.nav.leg_done:
            descend = self._rtl_home[2] - p["RTL_DESCEND_ALT"]
            if pos[2] < descend - 0.1:
                self.nav.fly_to(np.array([self._rtl_home[0], self._rtl_home[1], descend]))
            self._rtl_phase = "descend"
        elif self._rtl_phase == "descend" and self.nav.leg_done:
            delay = p["RTL_LAND_DELAY"]
            self._rtl_until = math.inf if delay < 0 else self.t + delay
            self._rtl_phase = "loiter"
        elif self._rtl_phase == "loiter" and self.t >= self._rtl_until:
            self.nav.land()
            self._rtl_phase = "land"

    def reposition(self, lat: float, lon: float, alt_amsl: float, yaw: float,
                   speed: float) -> int:
        """MAV_CMD_DO_REPOSITION: go there and hold (HOLD mode), as PX4.

        ``yaw`` is param4 in radians (MAVLink common.xml units="rad"; MAVSDK's goto_location
        converts its degrees to radians), NaN keeps the current heading mode.
        """
        if not (self.armed and not self.landed):
            self.say(SEV_WARNING, "Reposition rejected: not flying")
            return TEMPORARILY_REJECTED
        pos = self.position()
        target = pos.copy()
        if math.isfinite(lat) and math.isfinite(lon):
            ne = self.origin.ned_from_geodetic(lat, lon, self.origin.alt_m)
            if math.hypot(ne[0] - pos[0], ne[1] - pos[1]) > 10_000:
                return DENIED
            target[:2] = ne[:2]
        if math.isfinite(alt_amsl):
            target[2] = -(alt_amsl - self.origin.alt_m)
        if speed > 0:
            self.nav.speed_override = min(speed, self.params["MPC_XY_VEL_MAX"])
        self.pending = None
        self.failsafe_reason = None
        if self.mode is not FlightMode.HOLD:
            self._mode_to(FlightMode.HOLD)
            self.say(SEV_INFO, "Mode HOLD")
        self.nav.fly_to(target, quat.wrap_pi(yaw) if math.isfinite(yaw) else math.nan)
        return ACCEPTED

    def change_speed(self, speed_type: int, speed: float) -> int:
        """MAV_CMD_DO_CHANGE_SPEED (types 0, 1: horizontal; -1 no change, -2 default)."""
        if speed_type not in (0, 1, 2, 3):
            return DENIED
        if speed_type in (2, 3):
            return UNSUPPORTED
        if speed == -2:
            self.nav.speed_override = None
        elif speed > 0:
            self.nav.speed_override = min(speed, self.params["MPC_XY_VEL_MAX"])
        elif speed != -1:
            return DENIED
        return ACCEPTED

    def mission_start(self, first: int, last: int) -> int:
        """MAV_CMD_MISSION_START: fly the mission from ``first`` (PX4 ignores ``last``)."""
        if not self.runner.valid:
            self.say(SEV_CRITICAL, "Mission start denied: no valid mission")
            return DENIED
        if first > 0 and not self.runner.set_current(first):
            return DENIED
        if self.runner.complete:
            self.runner.set_current(0)
        return self.set_mode(FlightMode.MISSION)

    def set_mission_current(self, seq: int) -> bool:
        """MISSION_SET_CURRENT / MAV_CMD_DO_SET_MISSION_CURRENT."""
        ok = self.runner.set_current(seq)
        if ok and self.mode is FlightMode.MISSION:
            self.runner.enter()
        return ok

    def pause_continue(self, resume: bool) -> int:
        """MAV_CMD_DO_PAUSE_CONTINUE: 0 hold, 1 continue the mission."""
        if resume:
            if not self.runner.valid:
                return DENIED
            if self.mode is not FlightMode.MISSION:
                return self.set_mode(FlightMode.MISSION)
            self.runner.resume()
            return ACCEPTED
        return self.set_mode(FlightMode.HOLD)

    def terminate(self) -> int:
        """MAV_CMD_DO_FLIGHTTERMINATION: motors off, wherever the vehicle is."""
        if self.armed:
            self.say(SEV_EMERGENCY, "Flight termination")
            self._disarm("terminated")
        return ACCEPTED

    def mission_uploaded(self, mission_type: int) -> None:
        """A plan of ``mission_type`` was replaced (restart the mission, recheck the fence)."""
        if mission_type == MISSION_TYPE_MISSION:
            self.runner.load(self.missions.items(MISSION_TYPE_MISSION))
            if self.mode is FlightMode.MISSION:
                if self.runner.valid:
                    self.runner.enter()
                else:
                    self._enter(FlightMode.HOLD)

    # ================================================================== inputs
    def offboard_setpoint(self, target: OffboardTarget) -> None:
        """A valid offboard setpoint arrived."""
        self.offboard = target
        self.offboard_t = self.t

    def gcs_message(self, heartbeat: bool) -> None:
        """A message from a ground station arrived (``heartbeat``: a GCS HEARTBEAT)."""
        if heartbeat:
            self.gcs_seen = True
        if self.gcs_seen:
            self.gcs_t = self.t
            if self.datalink_lost:
                self.datalink_lost = False
                self.say(SEV_INFO, "Data link regained")

    def vision_measurement(self, source: str, time_usec: int, position_ned: F64,
                           q: tuple[float, float, float, float] | None) -> None:
        """Record an external-vision position (NED) and its innovation."""
        self.vision = VisionSample(self.t, time_usec, source, np.asarray(position_ned),
                                   q, np.asarray(position_ned) - self.position())
        self.vision_count += 1

    def battery_warning(self) -> int:
        """0 ok, 1 low, 2 critical, 3 emergency: the charge against the BAT_*_THR levels."""
        p, rem = self.params, self.battery.remaining
        if rem <= p["BAT_EMERGEN_THR"]:
            return 3
        if rem <= p["BAT_CRIT_THR"]:
            return 2
        return 1 if rem <= p["BAT_LOW_THR"] else 0

    def vision_fresh(self) -> bool:
        """Whether a vision sample arrived within the last second."""
        return self.vision is not None and self.t - self.vision.t <= 1.0

    def inject_failure(self, unit: str, failed: bool) -> None:
        """Fail (or restore) a simulated sensor: gyro, accel, mag, baro or gps."""
        if unit not in FAILURE_UNITS.values():
            raise ValueError(f"unknown sensor {unit!r}; one of {sorted(FAILURE_UNITS.values())}")
        if failed:
            if unit not in self.failures:
                self.say(SEV_CRITICAL, f"Sensor failure: {unit}")
            self.failures.add(unit)
        else:
            self.failures.discard(unit)

    # ================================================================== failsafes
    def _fence_violation(self) -> str | None:
        p = self.params
        pos = self.position()
        rel = pos - self.home_ned
        return self.missions.geofence.violation(
            float(pos[0]), float(pos[1]), float(-rel[2]),
            max_hor_dist=p["GF_MAX_HOR_DIST"], max_ver_dist=p["GF_MAX_VER_DIST"]) \
            if (not self.missions.geofence.empty or p["GF_MAX_HOR_DIST"] > 0
                or p["GF_MAX_VER_DIST"] > 0) else None

    def _failsafe(self, reason: str, action: str, immediate: bool = False) -> None:
        """Start a failsafe: hold for COM_FAIL_ACT_T (unless ``immediate``), then act."""
        self.say(SEV_CRITICAL, f"Failsafe: {reason}")
        self.failsafe_log.append(FailsafeEvent(self.t, reason, action, self.position()))
        if action == "warn" or not self.armed:
            return
        if self.landed:
            if action in ("rtl", "land", "terminate", "disarm"):
                self._disarm(f"failsafe: {reason}")
            return
        self.failsafe_reason = reason
        delay = self.params["COM_FAIL_ACT_T"]
        if immediate or action == "hold" or delay <= 0:
            self._act(action)
            self.pending = None
        else:
            self._enter(FlightMode.HOLD)
            self.pending = (action, self.t + delay, reason)

    def _act(self, action: str) -> None:
        if action in ("terminate", "disarm"):
            self.terminate()
        else:
            self._enter(_ACTION_MODES[action])
            self.say(SEV_WARNING, f"Failsafe action: {action.upper()}")

    def _failsafes(self) -> None:
        p = self.params
        if self.pending is not None and self.t >= self.pending[1]:
            action = self.pending[0]
            self.pending = None
            self._act(action)
        # Offboard loss.
        if self.mode is FlightMode.OFFBOARD and self.armed and not self.offboard_fresh():
            self.offboard = None
            self._failsafe("offboard signal lost",
                           _OBL_ACTIONS.get(int(p["COM_OBL_RC_ACT"]), "rtl"))
            if self.mode is FlightMode.OFFBOARD:  # not armed or landed: leave it anyway
                self._enter(FlightMode.HOLD)
        # Data link loss.
        if self.gcs_seen and not self.datalink_lost and self.t - self.gcs_t > p["COM_DL_LOSS_T"]:
            self.datalink_lost = True
            action = _DLL_ACTIONS.get(int(p["NAV_DLL_ACT"]), "warn")
            self._failsafe("data link lost", action if self.armed else "warn")
        # Geofence.
        if self.armed and not self.landed and p["GF_ACTION"] != 0:
            why = self._fence_violation()
            if why is not None and not self.fence_breached:
                self.fence_breached = True
                self._failsafe(f"geofence breach: {why}", _GF_ACTIONS[int(p["GF_ACTION"])],
                               immediate=True)
            elif why is None:
                self.fence_breached = False
        # Battery.
        rem = self.battery.remaining
        level = self.battery_warning()
        if level > self.battery_level:
            self.battery_level = level
            act = int(p["COM_LOW_BAT_ACT"])
            name = {1: "low", 2: "critical", 3: "emergency"}[level]
            action = "warn"
            if act == 1 and level >= 1:
                action = "rtl"
            elif act == 2 and level >= 2:
                action = "land"
            elif act == 3 and level == 2:
                action = "rtl"
            elif act == 3 and level == 3:
                action = "land"
            if action == "rtl" and self.mode is FlightMode.RTL:
                action = "warn"
            self._failsafe(f"battery {name} ({rem * 100:.0f}%)", action,
                           immediate=(level == 3))
        elif level < self.battery_level:
            self.battery_level = level
        # Position loss in the air.
        if "gps" in self.failures and self.armed and not self.landed \
                and self.mode is not FlightMode.LAND:
            self._failsafe("position lost (GPS)", "land", immediate=True)

    # ================================================================== setpoints
    def _mode_setpoint(self):
        """The current mode's setpoint (None: nothing to fly)."""
        mode = self.mode
        if mode is FlightMode.OFFBOARD:
            if self.offboard is None:
                return None
            return self.offboard.position or self.offboard.attitude
        if self.armed and not self.landed:
            if mode is FlightMode.TAKEOFF:
                self._takeoff_update()
            elif mode is FlightMode.RTL:
                self._rtl_update()
            elif mode is FlightMode.LAND and self._land_pending and self.nav.leg_done:
                self._land_pending = False
                self.nav.land()
        if mode is FlightMode.MISSION and self.armed:
            self.runner.update(self.t, self.nav, self.position(), self.landed, self.frame())
        self._mission_events()
        if not self.armed:
            return None
        return self.nav.update(self.dt_outer, self.yaw())

    def _mission_events(self) -> None:
        for ev in self.runner.events:
            if ev[0] == "rtl":
                self._enter(FlightMode.RTL)
            elif ev[0] == "complete":
                self.say(SEV_INFO, "Mission finished")
                self.mission_events.append(ev)
            else:
                if ev[0] == "reached":
                    self.reached_log.append((self.t, ev[1]))
                self.mission_events.append(ev)
        self.runner.events.clear()
