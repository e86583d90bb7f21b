"""The Vehicle API over pymavlink: what MAVSDK lacks, plus a second, independent client.

It adds what MAVSDK 4.x does not offer: MAVLink 2 message signing (PX4 and MAVSDK have none),
raw ODOMETRY for external vision exactly as PX4's EKF2 reads it, 200 Hz HIGHRES_IMU with the
vehicle's time stamps, and a receive path hardened against malformed input.

Design choices (written down because the protocol leaves them open):

- The transport is our own small socket/serial layer rather than ``mavutil``'s connection
  classes: ``mavutil`` binds the MAVLink dialect and protocol version as process-wide globals
  (``MAVLINK20`` in the environment), which two clients with different signing setups in one
  process cannot share. We use the MAVLink 2 ``common`` dialect's parser directly.
- UDP is parsed per datagram: MAVLink never splits a frame across datagrams, so leftover bytes
  of a truncated frame are dropped at the datagram's end instead of swallowing the next,
  valid frame.
- Every handler runs inside a guard: a malformed or hostile frame is counted and dropped, and
  non-finite telemetry values never replace the last good state.
- Heartbeats go out at 2 Hz as a ground station (MAV_TYPE_GCS), so the vehicle's GCS-link-loss
  failsafe sees us; offboard setpoints are re-sent at ``offboard_rate_hz``.
"""

from __future__ import annotations

import logging
import math
import queue
import select
import socket
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike
from pymavlink.dialects.v20 import common as mavlink2
from scipy.spatial.transform import Rotation

from flight import frames
from flight.errors import LinkError, VehicleError
from flight.frames import GeodeticHome
from flight.links import Link, parse_link
from flight.mission import Mission
from flight.statustext import StatusTextAssembler
from flight.vehicle import (
    Battery,
    FlightMode,
    Home,
    ImuReading,
    MissionProgress,
    Vehicle,
    VehicleOptions,
    VehicleState,
    px4_mode,
    px4_mode_numbers,
    upper_triangle,
)

log = logging.getLogger(__name__)
M = mavlink2

_MAV_RESULT = {k: v.name for k, v in M.enums["MAV_RESULT"].items()}
_MISSION_RESULT = {k: v.name for k, v in M.enums["MAV_MISSION_RESULT"].items()}
_IN_AIR = {M.MAV_LANDED_STATE_IN_AIR, M.MAV_LANDED_STATE_TAKEOFF, M.MAV_LANDED_STATE_LANDING}


# ============================================================================== transport
class _Transport:
    """Bytes in and out over UDP, TCP or serial (one peer)."""

    datagram = False

    def confirm_peer(self) -> None:
        """The last bytes received held a valid frame of the vehicle (UDP uses it)."""

    def recv(self, timeout: float) -> bytes | None:
        raise NotImplementedError

    def send(self, data: bytes) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class _Udp(_Transport):
    datagram = True

    def __init__(self, link: Link) -> None:
        family = socket.AF_INET6 if ":" in (link.host or "") else socket.AF_INET
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.peer: Any = None
        try:
            if link.kind == "udpin":
                self.sock.bind((link.host, link.port))
            else:
                self.sock.bind(("", 0))
                self.peer = socket.getaddrinfo(link.host, link.port, family,
                                               socket.SOCK_DGRAM)[0][4]
        except OSError as err:
            self.sock.close()
            raise LinkError(f"{link.url}: cannot open UDP socket: {err}") from None
        self.fixed_peer = link.kind == "udpout"
        self.last_addr: Any = None

    def recv(self, timeout: float) -> bytes | None:
        r, _, _ = select.select([self.sock], [], [], timeout)
        if not r:
            return None
        try:
            data, addr = self.sock.recvfrom(65536)
        except OSError:
            return None
        if self.fixed_peer:
            return data if addr[:2] == self.peer[:2] else None
        self.last_addr = addr
        return data

    def confirm_peer(self) -> None:
        """udpin: reply to the address the vehicle's last valid frame came from (not to any
        datagram's sender, so stray or hostile traffic cannot divert our replies)."""
        if not self.fixed_peer and self.last_addr is not None:
            self.peer = self.last_addr

    def send(self, data: bytes) -> None:
        if self.peer is not None:
            try:
                self.sock.sendto(data, self.peer)
            except OSError as err:
                log.debug("UDP send failed: %s", err)

    def close(self) -> None:
        self.sock.close()


class _Tcp(_Transport):
    def __init__(self, link: Link, timeout: float) -> None:
        self.link = link
        self.conn: socket.socket | None = None
        self.server: socket.socket | None = None
        try:
            if link.kind == "tcpout":
                self.conn = socket.create_connection((link.host, link.port), timeout=timeout)
                self.conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            else:
                self.server = socket.create_server((link.host, link.port))
        except OSError as err:
            raise LinkError(f"{link.url}: cannot open TCP connection: {err}") from None

    def recv(self, timeout: float) -> bytes | None:
        if self.conn is None:
            assert self.server is not None
            r, _, _ = select.select([self.server], [], [], timeout)
            if r:
                self.conn, _ = self.server.accept()
            return None
        r, _, _ = select.select([self.conn], [], [], timeout)
        if not r:
            return None
        try:
            data = self.conn.recv(65536)
        except OSError:
            data = b""
        if not data:
            self.conn.close()
            self.conn = None
            if self.server is None:
                raise LinkError(f"{self.link.url}: TCP connection closed by the vehicle")
        return data or None

    def send(self, data: bytes) -> None:
        if self.conn is not None:
            try:
                self.conn.sendall(data)
            except OSError as err:
                log.debug("TCP send failed: %s", err)

    def close(self) -> None:
        for s in (self.conn, self.server):
            if s is not None:
                s.close()


class _Serial(_Transport):
    def __init__(self, link: Link) -> None:
        try:
            import serial  # pyserial
        except ImportError:
            raise LinkError(f"{link.url}: serial links need pyserial "
                            "(pip install pyserial)") from None
        try:
            self.port = serial.Serial(link.device, link.baud, timeout=0)
        except (serial.SerialException, OSError) as err:
            raise LinkError(f"{link.url}: cannot open serial port: {err}") from None

    def recv(self, timeout: float) -> bytes | None:
        r, _, _ = select.select([self.port.fileno()], [], [], timeout)
        return self.port.read(4096) or None if r else None

    def send(self, data: bytes) -> None:
        self.port.write(data)

    def close(self) -> None:
        self.port.close()


def open_transport(link: Link, timeout: float) -> _Transport:
    """Open the byte transport of a link."""
    if link.kind in ("udpin", "udpout"):
        return _Udp(link)
    if link.kind in ("tcpout", "tcpin"):
        return _Tcp(link, timeout)
    return _Serial(link)


class _Writer:
    """File-like adaptor so ``MAVLink.send`` writes through our transport, under a lock."""

    def __init__(self) -> None:
        self.transport: _Transport | None = None

    def write(self, data: bytes) -> None:
        if self.transport is not None:
            self.transport.send(bytes(data))


# ============================================================================== vehicle
class MavlinkVehicle(Vehicle):
    """A Vehicle over pymavlink (MAVLink 2, common dialect), optionally signed."""

    def __init__(self, options: VehicleOptions | None = None, *,
                 signing_key: bytes | None = None, signing_key_file: str | Path | None = None,
                 system_id: int = 255, component_id: int = 190, link_id: int = 0) -> None:
        super().__init__(options)
        if signing_key_file is not None or signing_key is not None:
            from flight import signing  # key files and signing state, shared with the SITL
        if signing_key_file is not None:
            signing_key = signing.load_key(signing_key_file)
        self._writer = _Writer()
        self.mav = M.MAVLink(self._writer, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        if signing_key is not None:
            # Sign everything we send; drop unsigned or wrongly signed frames (RADIO_STATUS
            # excepted, as the specification allows).
            signing.enable_signing(self.mav, signing_key, link_id=link_id)
        self.signed = signing_key is not None
        self._transport: _Transport | None = None
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._waiters: list[tuple[Callable[[Any], bool], queue.Queue]] = []
        self._wlock = threading.Lock()
        self.target_system = 0
        self.target_component = 0
        # Telemetry pieces, combined into a VehicleState on every LOCAL_POSITION_NED.
        self._armed = False
        self._mode = FlightMode.UNKNOWN
        self._in_air = False
        self._battery: Battery | None = None
        self._health_ok = False
        self._q_ned_frd: np.ndarray | None = None
        self._rates_frd = np.zeros(3)
        self._mission_current = -1
        self._mission_total = 0
        self._mission_state = 0
        self._mission_reached: list[int] = []
        self._texts = StatusTextAssembler()
        self._uploaded_count = 0
        self._setpoint: tuple[int, list[float]] | None = None
        self._offboard_thread: threading.Thread | None = None
        self._offboard_on = threading.Event()
        #: Counters of the receive path (for diagnostics and the robustness test).
        self.stats = {"datagrams": 0, "frames": 0, "bad": 0, "handler_errors": 0,
                      "rejected_values": 0}

    # ================================================================ connection
    def connect(self, url: str, timeout: float = 10.0) -> None:
        link = parse_link(url)
        self.url = link.url
        self._transport = open_transport(link, timeout)
        self._writer.transport = self._transport
        self._spawn(self._rx_loop, "mavlink-rx")
        self._spawn(self._heartbeat_loop, "mavlink-heartbeat")
        deadline = time.monotonic() + timeout
        while self.target_system == 0:
            if time.monotonic() > deadline:
                self.close()
                raise LinkError(f"connect: no autopilot heartbeat on {url} within {timeout:g} s"
                                + (" (is the vehicle's signing key the same?)"
                                   if self.signed else ""))
            time.sleep(0.02)
        if self.options.imu_rate_hz > 0:
            try:
                self.set_message_interval(M.MAVLINK_MSG_ID_HIGHRES_IMU, self.options.imu_rate_hz)
            except VehicleError as err:
                log.warning("vehicle refused a %g Hz HIGHRES_IMU stream: %s",
                            self.options.imu_rate_hz, err)
        for name in self.options.quiet_streams:
            # not waited for: a vehicle that keeps a stream only costs parsing (and an
            # unanswered request would cost the retries' seconds at every connect)
            self.stop_message(getattr(M, f"MAVLINK_MSG_ID_{name}"), wait=False)

    def close(self) -> None:
        self._offboard_on.clear()
        self._stop.set()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        self._threads.clear()
        if self._transport is not None:
            self._transport.close()
            self._transport = None
            self._writer.transport = None

    def _spawn(self, target: Callable[[], None], name: str) -> threading.Thread:
        t = threading.Thread(target=target, name=name, daemon=True)
        t.start()
        self._threads.append(t)
        return t

    def _flags(self) -> tuple[FlightMode, bool, bool]:
        return self._mode, self._armed, self._in_air

    def _armable(self) -> bool:
        return self._health_ok and self._q_ned_frd is not None

    # ================================================================ sending
    def send(self, msg: Any) -> None:
        """Send one MAVLink message (signed if signing is set up)."""
        with self._send_lock:
            self.mav.send(msg)

    def _heartbeat_loop(self) -> None:
        while not self._stop.wait(0.5):
            try:
                self.send(self.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID,
                                                    0, 0, M.MAV_STATE_ACTIVE))
            except Exception:
                log.exception("heartbeat send failed")

    # ================================================================ receiving
    def _rx_loop(self) -> None:
        while not self._stop.is_set():
            transport = self._transport
            if transport is None:
                return
            try:
                data = transport.recv(0.05)
            except LinkError as err:
                log.error("%s", err)
                return
            except (OSError, ValueError):
                if self._stop.is_set():
                    return
                continue
            if data and self.receive_bytes(data, datagram=transport.datagram):
                transport.confirm_peer()

    def receive_bytes(self, data: bytes, datagram: bool = True) -> bool:
        """Feed raw bytes from the link into the parser and handle every frame (never raises);
        True if a frame of the vehicle was among them."""
        self.stats["datagrams"] += 1
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - robust_parsing catches most; count what slips by
            self.stats["bad"] += 1
            msgs = []
        if datagram:
            self._reset_parser()
        from_vehicle = False
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                self.stats["bad"] += 1
                continue
            self.stats["frames"] += 1
            try:
                from_vehicle |= self._dispatch(msg)
            except Exception:
                self.stats["handler_errors"] += 1
                log.debug("handler failed for %s", msg.get_type(), exc_info=True)
        return from_vehicle

    def _reset_parser(self) -> None:
        mav = self.mav
        if mav.buf_len() > 0:
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = M.HEADER_LEN_V1 + 2

    def _dispatch(self, msg: Any) -> bool:
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        kind = msg.get_type()
        if self.target_system == 0:
            if (kind == "HEARTBEAT" and msg.autopilot != M.MAV_AUTOPILOT_INVALID
                    and msg.type != M.MAV_TYPE_GCS):
                self.target_system, self.target_component = src_sys, src_comp
            else:
                return False
        if src_sys != self.target_system or src_comp != self.target_component:
            return False
        with self._wlock:
            waiters = list(self._waiters)
        for pred, q in waiters:
            try:
                if pred(msg):
                    q.put(msg)
            except Exception:
                log.debug("waiter predicate failed on %s", kind, exc_info=True)
        handler = self._HANDLERS.get(kind)
        if handler is not None:
            handler(self, msg)
        else:
            self._hub.touch()
        return True

    def _expect(self, pred: Callable[[Any], bool]) -> queue.Queue:
        q: queue.Queue = queue.Queue()
        with self._wlock:
            self._waiters.append((pred, q))
        return q

    def _unexpect(self, q: queue.Queue) -> None:
        with self._wlock:
            self._waiters = [w for w in self._waiters if w[1] is not q]

    # ---------------------------------------------------------------- handlers
    def _finite(self, *values: float) -> bool:
        ok = all(math.isfinite(v) for v in values)
        if not ok:
            self.stats["rejected_values"] += 1
        return ok

    def _on_heartbeat(self, m: Any) -> None:
        self._hub.touch()
        self._armed = bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        if m.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self._mode = px4_mode(int(m.custom_mode))

    def _on_sys_status(self, m: Any) -> None:
        self._hub.touch()
        prearm = M.MAV_SYS_STATUS_PREARM_CHECK
        if m.onboard_control_sensors_present & prearm:
            self._health_ok = bool(m.onboard_control_sensors_health & prearm)
        else:
            enabled = m.onboard_control_sensors_enabled
            self._health_ok = (m.onboard_control_sensors_health & enabled) == enabled
        volt = m.voltage_battery / 1000.0 if m.voltage_battery != 0xFFFF else math.nan
        rem = m.battery_remaining / 100.0 if 0 <= m.battery_remaining <= 100 else math.nan
        cur = m.current_battery / 100.0 if m.current_battery >= 0 else math.nan
        self._battery = Battery(volt, rem, cur)

    def _on_extended_sys_state(self, m: Any) -> None:
        self._hub.touch()
        self._in_air = m.landed_state in _IN_AIR

    def _on_home(self, m: Any) -> None:
        self._hub.touch()
        lat, lon, alt = m.latitude / 1e7, m.longitude / 1e7, m.altitude / 1000.0
        if not (self._finite(m.x, m.y, m.z) and -90 <= lat <= 90 and -180 <= lon <= 180):
            return
        try:
            geo = GeodeticHome(lat, lon, alt)
        except ValueError:
            self.stats["rejected_values"] += 1
            return
        self._hub.publish("home", Home(geo, frames.ned_to_enu([m.x, m.y, m.z])))

    def _on_attitude_quaternion(self, m: Any) -> None:
        t = m.time_boot_ms / 1000.0
        q = np.array([m.q1, m.q2, m.q3, m.q4], dtype=float)
        n = float(np.linalg.norm(q))
        if not (self._finite(*q, m.rollspeed, m.pitchspeed, m.yawspeed) and 0.5 < n < 1.5):
            return
        self._hub.touch(t)
        self._q_ned_frd = q / n
        self._rates_frd = np.array([m.rollspeed, m.pitchspeed, m.yawspeed])

    def _on_local_position(self, m: Any) -> None:
        t = m.time_boot_ms / 1000.0
        if not self._finite(m.x, m.y, m.z, m.vx, m.vy, m.vz):
            return
        self._hub.touch(t)
        if self._q_ned_frd is None:
            return
        q_world_flu = frames.quat_ned_frd_to_world_flu(self._q_ned_frd)
        T = np.eye(4)
        T[:3, :3] = frames.quat_to_rot(q_world_flu)
        T[:3, 3] = frames.ned_to_enu([m.x, m.y, m.z])
        self._hub.publish("state", VehicleState(
            t=t, world_from_body=T, velocity=frames.ned_to_enu([m.vx, m.vy, m.vz]),
            angular_velocity=frames.frd_to_flu(self._rates_frd),
            q_world_flu=q_world_flu, armed=self._armed,
            in_air=self._in_air, mode=self._mode, battery=self._battery, home=self.home()))

    def _on_highres_imu(self, m: Any) -> None:
        t = m.time_usec / 1e6
        acc, gyro = (m.xacc, m.yacc, m.zacc), (m.xgyro, m.ygyro, m.zgyro)
        if not self._finite(*acc, *gyro):
            return
        self._hub.touch(t)
        self._hub.publish("imu", ImuReading(t, frames.frd_to_flu(acc), frames.frd_to_flu(gyro)))

    def _on_mission_current(self, m: Any) -> None:
        self._hub.touch()
        self._mission_current = int(m.seq)
        total = getattr(m, "total", 0)
        if total and total != 0xFFFF:
            self._mission_total = int(total)
        self._mission_state = int(getattr(m, "mission_state", 0))

    def _on_mission_item_reached(self, m: Any) -> None:
        self._hub.touch()
        seq = int(m.seq)
        total = self._mission_total or self._uploaded_count
        # Only items of the mission we know of (a hostile or stale frame cannot grow this).
        if seq < total and seq not in self._mission_reached:
            self._mission_reached.append(seq)

    def _on_statustext(self, m: Any) -> None:
        self._hub.touch()
        for _, text in self._texts.add(int(m.severity), str(m.text), int(getattr(m, "id", 0)),
                                       int(getattr(m, "chunk_seq", 0))):
            log.info("vehicle: %s", text)

    _HANDLERS: ClassVar[dict[str, Callable[[MavlinkVehicle, Any], None]]] = {
        "HEARTBEAT": _on_heartbeat,
        "SYS_STATUS": _on_sys_status,
        "EXTENDED_SYS_STATE": _on_extended_sys_state,
        "HOME_POSITION": _on_home,
        "ATTITUDE_QUATERNION": _on_attitude_quaternion,
        "LOCAL_POSITION_NED": _on_local_position,
        "HIGHRES_IMU": _on_highres_imu,
        "MISSION_CURRENT": _on_mission_current,
        "MISSION_ITEM_REACHED": _on_mission_item_reached,
        "STATUSTEXT": _on_statustext,
    }

    # ================================================================ commands
    def command_long(self, command: int, params: list[float] | tuple[float, ...],
                     name: str | None = None, wait: bool = True) -> None:
        """Send COMMAND_LONG and wait for an accepting COMMAND_ACK (retries like MAVSDK);
        with ``wait=False``, send it once and do not wait for its COMMAND_ACK."""
        p = list(params) + [0.0] * (7 - len(params))

        def encode(conf: int) -> Any:
            return self.mav.command_long_encode(self.target_system, self.target_component,
                                                command, conf, *p)

        if not wait:
            self.send(encode(0))
            return
        self._command(command, name or _cmd_name(command), encode)

    def command_int(self, command: int, frame: int, params: list[float], x: int, y: int,
                    z: float, name: str | None = None) -> None:
        """Send COMMAND_INT and wait for an accepting COMMAND_ACK."""
        p = list(params) + [0.0] * (4 - len(params))
        self._command(command, name or _cmd_name(command),
                      lambda conf: self.mav.command_int_encode(
                          self.target_system, self.target_component, frame, command, 0, 0,
                          *p, x, y, z))

    def _command(self, command: int, name: str, encode: Callable[[int], Any]) -> None:
        q = self._expect(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command)
        try:
            for attempt in range(self.options.command_retries + 1):
                self.send(encode(attempt))
                deadline = time.monotonic() + self.options.command_timeout_s
                while True:
                    try:
                        ack = q.get(timeout=max(0.0, deadline - time.monotonic()))
                    except queue.Empty:
                        break
                    if ack.result == M.MAV_RESULT_IN_PROGRESS:
                        deadline = time.monotonic() + 3 * self.options.command_timeout_s
                        continue
                    if ack.result == M.MAV_RESULT_ACCEPTED:
                        return
                    raise VehicleError(f"{name}: refused by the vehicle at {self.url}: "
                                       f"{_MAV_RESULT.get(ack.result, ack.result)}")
            raise LinkError(f"{name}: no COMMAND_ACK from {self.url} after "
                            f"{self.options.command_retries + 1} tries")
        finally:
            self._unexpect(q)

    def set_message_interval(self, message_id: int, rate_hz: float) -> None:
        """Ask the vehicle to stream a message at ``rate_hz`` (MAV_CMD_SET_MESSAGE_INTERVAL)."""
        self.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL, [message_id, 1e6 / rate_hz],
                          f"set_message_interval({message_id}, {rate_hz:g} Hz)")

    def stop_message(self, message_id: int, wait: bool = True) -> None:
        """Ask the vehicle to stop streaming a message on this link (interval -1); with
        ``wait=False``, send the request once and do not wait for its COMMAND_ACK."""
        self.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL, [message_id, -1.0],
                          f"stop_message({message_id})", wait=wait)

    def arm(self) -> None:
        self.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, [1.0], "arm")
        self.wait_until(lambda: self._armed or None, 5.0, "arm")

    def disarm(self) -> None:
        self.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, [0.0], "disarm")
        self.wait_until(lambda: (not self._armed) or None, 5.0, "disarm")

    def set_mode(self, mode: FlightMode) -> None:
        main, sub = px4_mode_numbers(mode)
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
            M.MAV_MODE_FLAG_SAFETY_ARMED if self._armed else 0)
        self.command_long(M.MAV_CMD_DO_SET_MODE, [base, main, sub], f"set_mode({mode.value})")
        self.wait_until(lambda: self._mode is mode or None, 5.0, f"set_mode({mode.value})")

    def _home_amsl(self) -> float:
        h = self.home()
        if h is None:
            raise VehicleError(f"the vehicle at {self.url} has not reported a home position")
        return h.origin().alt_m

    def _takeoff(self, altitude_m: float) -> None:
        nan = math.nan
        self.command_long(M.MAV_CMD_NAV_TAKEOFF,
                          [nan, 0, 0, nan, nan, nan, self._home_amsl() + altitude_m],
                          f"takeoff({altitude_m:g} m)")

    def _goto(self, position: np.ndarray, yaw: float | None) -> None:
        h = self.home()
        if h is None:
            raise VehicleError(f"goto: the vehicle at {self.url} has no home position")
        lat, lon, alt = h.origin().geodetic_from_world(position)
        yaw_ned = math.nan if yaw is None else frames.yaw_world_to_ned(yaw)
        self.command_int(M.MAV_CMD_DO_REPOSITION, M.MAV_FRAME_GLOBAL,
                         [-1.0, M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0.0, yaw_ned],
                         round(lat * 1e7), round(lon * 1e7), alt,
                         f"goto({np.round(position, 2).tolist()})")

    def hold(self) -> None:
        self.set_mode(FlightMode.HOLD)

    def _land(self) -> None:
        nan = math.nan
        self.command_long(M.MAV_CMD_NAV_LAND, [0, 0, 0, nan, nan, nan, nan], "land")

    def rtl(self) -> None:
        self.command_long(M.MAV_CMD_NAV_RETURN_TO_LAUNCH, [], "rtl")

    # ---------------------------------------------------------------- parameters
    def get_param(self, name: str, timeout: float = 2.0) -> float:
        """Read a parameter (PX4 encodes integers bytewise in the float field)."""
        m = self._param_request(name, None, timeout)
        return _param_decode(m.param_value, m.param_type)

    def set_param(self, name: str, value: float, timeout: float = 2.0) -> None:
        """Set a parameter, in the vehicle's own type for it, and wait for the echo."""
        current = self._param_request(name, None, timeout)
        m = self._param_request(name, (value, current.param_type), timeout)
        got = _param_decode(m.param_value, m.param_type)
        if not math.isclose(float(got), float(value), rel_tol=1e-6, abs_tol=1e-6):
            raise VehicleError(f"set_param({name}={value}): the vehicle at {self.url} "
                               f"kept {got}")

    def _param_request(self, name: str, set_to: tuple[float | int, int] | None,
                       timeout: float) -> Any:
        pid = name.encode("ascii")
        if len(pid) > 16:
            raise VehicleError(f"parameter name '{name}' is longer than 16 characters")
        q = self._expect(lambda m: m.get_type() == "PARAM_VALUE"
                         and m.param_id.rstrip("\x00") == name)
        try:
            for _ in range(self.options.command_retries + 1):
                if set_to is None:
                    self.send(self.mav.param_request_read_encode(
                        self.target_system, self.target_component, pid, -1))
                else:
                    value, ptype = set_to
                    self.send(self.mav.param_set_encode(
                        self.target_system, self.target_component, pid,
                        _param_encode(value, ptype), ptype))
                try:
                    return q.get(timeout=timeout / (self.options.command_retries + 1))
                except queue.Empty:
                    continue
            raise LinkError(f"param {name}: no PARAM_VALUE from {self.url}")
        finally:
            self._unexpect(q)

    # ================================================================ offboard
    def set_position_setpoint(self, position: ArrayLike, yaw: float | None = None) -> None:
        p = frames.enu_to_ned(np.asarray(position, dtype=float).reshape(3))
        _require_finite(p, "position setpoint")
        # type_mask: ignore velocity (8|16|32), acceleration (64|128|256) and yaw rate (2048);
        # yaw (1024) too when none is given.
        mask = 0b1001_1111_1000 | (0 if yaw is not None else 0b0100_0000_0000)
        yaw_ned = 0.0 if yaw is None else frames.yaw_world_to_ned(yaw)
        self._setpoint = (mask, [*p, 0, 0, 0, 0, 0, 0, yaw_ned, 0.0])
        self._send_setpoint()

    def set_velocity_setpoint(self, velocity: ArrayLike, yaw: float | None = None,
                              yaw_rate: float | None = None) -> None:
        v = frames.enu_to_ned(np.asarray(velocity, dtype=float).reshape(3))
        _require_finite(v, "velocity setpoint")
        mask = 0b0000_0001_1100_0111  # ignore position (1|2|4) and acceleration
        if yaw is None:
            mask |= 0b0100_0000_0000
        if yaw_rate is None:
            mask |= 0b1000_0000_0000
        yaw_ned = 0.0 if yaw is None else frames.yaw_world_to_ned(yaw)
        # World yaw rate is counter-clockwise about up; NED yaw rate is clockwise about down.
        rate_ned = 0.0 if yaw_rate is None else -yaw_rate
        self._setpoint = (mask, [0, 0, 0, *v, 0, 0, 0, yaw_ned, rate_ned])
        self._send_setpoint()

    def _send_setpoint(self) -> None:
        if self._setpoint is None or self.target_system == 0:
            return
        mask, vals = self._setpoint
        t_ms = int(self.vehicle_time * 1000) if math.isfinite(self.vehicle_time) else 0
        self.send(self.mav.set_position_target_local_ned_encode(
            t_ms & 0xFFFFFFFF, self.target_system, self.target_component,
            M.MAV_FRAME_LOCAL_NED, mask, *[float(x) for x in vals]))

    def _offboard_loop(self) -> None:
        period = 1.0 / self.options.offboard_rate_hz
        while self._offboard_on.is_set() and not self._stop.is_set():
            try:
                self._send_setpoint()
            except Exception:
                log.exception("offboard setpoint send failed")
            time.sleep(period)

    def offboard_start(self) -> None:
        if self._setpoint is None:
            s = self.latest()
            if s is None:
                raise VehicleError("offboard_start: no telemetry yet to hold position at")
            self.set_position_setpoint(s.position, s.yaw)
        self._offboard_on.set()
        if self._offboard_thread is None or not self._offboard_thread.is_alive():
            self._offboard_thread = self._spawn(self._offboard_loop, "mavlink-offboard")
        # PX4 accepts OFFBOARD only once setpoints are flowing.
        time.sleep(3.0 / self.options.offboard_rate_hz)
        try:
            self.set_mode(FlightMode.OFFBOARD)
        except BaseException:
            self._offboard_on.clear()
            raise

    def offboard_stop(self) -> None:
        try:
            if self._mode is FlightMode.OFFBOARD:
                self.set_mode(FlightMode.HOLD)
        finally:
            self._offboard_on.clear()
            self._setpoint = None

    # ================================================================ missions
    def upload_mission(self, mission: Mission, current: int = 0) -> None:
        h = self.home()
        items = mission.to_mavlink(h.origin() if h else None, current=current)
        self._upload(items)
        self._uploaded_count = len(items)
        self._mission_total = len(items)
        self._mission_reached = []

    def _upload_fence_items(self, items: list[Any]) -> None:
        self._upload(items, mission_type=M.MAV_MISSION_TYPE_FENCE)

    def _upload(self, items: list[Any], mission_type: int = 0) -> None:
        n = len(items)
        q = self._expect(lambda m: m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST",
                                                    "MISSION_ACK")
                         and getattr(m, "mission_type", 0) == mission_type)
        timeout = max(1.5, 2 * self.options.command_timeout_s)
        try:
            started = False
            tries = 0
            self.send(self.mav.mission_count_encode(self.target_system, self.target_component,
                                                    n, mission_type))
            while True:
                try:
                    m = q.get(timeout=timeout)
                except queue.Empty:
                    tries += 1
                    if tries > self.options.command_retries:
                        raise LinkError(f"upload_mission: {self.url} stopped answering "
                                        f"({'mid-transfer' if started else 'no request'})")
                    if not started:
                        self.send(self.mav.mission_count_encode(
                            self.target_system, self.target_component, n, mission_type))
                    continue
                if m.get_type() == "MISSION_ACK":
                    if m.type == M.MAV_MISSION_ACCEPTED and (started or n == 0):
                        return
                    if m.type == M.MAV_MISSION_ACCEPTED:
                        continue  # a stale ack from an earlier transaction
                    raise VehicleError(f"upload_mission: refused by the vehicle at {self.url}: "
                                       f"{_MISSION_RESULT.get(m.type, m.type)}")
                seq = int(m.seq)
                if not 0 <= seq < n:
                    continue
                started = True
                it = items[seq]
                self.send(self.mav.mission_item_int_encode(
                    self.target_system, self.target_component, it.seq, it.frame, it.command,
                    it.current, it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                    it.x, it.y, it.z, mission_type))
        finally:
            self._unexpect(q)

    def start_mission(self) -> None:
        self.set_mode(FlightMode.MISSION)

    def clear_mission(self) -> None:
        q = self._expect(lambda m: m.get_type() == "MISSION_ACK")
        try:
            for _ in range(self.options.command_retries + 1):
                self.send(self.mav.mission_clear_all_encode(self.target_system,
                                                            self.target_component, 0))
                try:
                    m = q.get(timeout=self.options.command_timeout_s)
                except queue.Empty:
                    continue
                if m.type != M.MAV_MISSION_ACCEPTED:
                    raise VehicleError(f"clear_mission: refused by {self.url}: "
                                       f"{_MISSION_RESULT.get(m.type, m.type)}")
                self._uploaded_count = self._mission_total = 0
                self._mission_reached = []
                return
            raise LinkError(f"clear_mission: no MISSION_ACK from {self.url}")
        finally:
            self._unexpect(q)

    def set_current_mission_item(self, index: int) -> None:
        self.command_long(M.MAV_CMD_DO_SET_MISSION_CURRENT, [float(index)],
                          f"set_current_mission_item({index})")
        self.wait_until(lambda: self._mission_current == index or None, 5.0,
                        f"set_current_mission_item({index})")

    def mission_progress(self) -> MissionProgress:
        total = self._mission_total or self._uploaded_count
        reached = tuple(self._mission_reached)
        finished = total > 0 and ((total - 1) in reached
                                  or self._mission_state == M.MISSION_STATE_COMPLETE)
        return MissionProgress(self._mission_current, total, reached, finished)

    # ================================================================ external vision
    def send_vision_odometry(self, world_from_body: ArrayLike, velocity: ArrayLike,
                             covariance: ArrayLike | None, t: float,
                             velocity_covariance: ArrayLike | None = None,
                             reset_counter: int = 0, quality: int = 100) -> None:
        msg = self.mav.odometry_encode(*vision_odometry_fields(
            world_from_body, velocity, covariance, t, velocity_covariance, reset_counter,
            quality))
        self.send(msg)


def vision_odometry_fields(world_from_body: ArrayLike, velocity: ArrayLike,
                           covariance: ArrayLike | None, t: float,
                           velocity_covariance: ArrayLike | None = None,
                           reset_counter: int = 0, quality: int = 100) -> tuple:
    """ODOMETRY fields for EKF2: LOCAL_FRD pose, BODY_FRD velocity, URT covariances, VIO."""
    T = np.asarray(world_from_body, dtype=float)
    v = np.asarray(velocity, dtype=float).reshape(3)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.all(np.isfinite(v)):
        raise VehicleError("send_vision_odometry: pose must be a finite 4x4 and velocity a "
                           "finite 3-vector")
    if not math.isfinite(t) or t < 0:
        raise VehicleError(f"send_vision_odometry: time {t} must be finite and >= 0")
    if not 0 <= reset_counter <= 255 or not -1 <= quality <= 100:
        raise VehicleError("send_vision_odometry: reset_counter in 0..255, quality in -1..100")
    for name, c, n in (("covariance", covariance, 6), ("velocity_covariance",
                                                       velocity_covariance, 3)):
        if c is not None and np.shape(c) != (n, n):
            raise VehicleError(f"send_vision_odometry: {name} must be {n}x{n}, "
                               f"got shape {np.shape(c)}")
    R = T[:3, :3]
    p = frames.enu_to_ned(T[:3, 3])
    x, y, z, w = Rotation.from_matrix(frames.rot_world_flu_to_ned_frd(R)).as_quat()
    q = [w, x, y, z] if w >= 0 else [-w, -x, -y, -z]
    v_frd = frames.velocity_world_to_frd(R, v)
    pose_cov = upper_triangle(None if covariance is None
                              else frames.pose_covariance_world_flu_to_ned_frd(covariance))
    if velocity_covariance is None:
        vel_cov = upper_triangle(None)
    else:
        c = np.full((6, 6), math.nan)
        c[:3, :3] = frames.covariance_world_to_frd(R, velocity_covariance)
        c[:3, 3:] = c[3:, :3] = 0.0
        vel_cov = upper_triangle(c)
    nan = math.nan
    return (round(t * 1e6), M.MAV_FRAME_LOCAL_FRD, M.MAV_FRAME_BODY_FRD,
            float(p[0]), float(p[1]), float(p[2]), [float(a) for a in q],
            float(v_frd[0]), float(v_frd[1]), float(v_frd[2]), nan, nan, nan,
            pose_cov, vel_cov, int(reset_counter), M.MAV_ESTIMATOR_TYPE_VIO, int(quality))


def _cmd_name(command: int) -> str:
    e = M.enums["MAV_CMD"].get(command)
    return e.name if e is not None else f"command {command}"


def _param_encode(value: float, ptype: int) -> float:
    if ptype in (M.MAV_PARAM_TYPE_REAL32, M.MAV_PARAM_TYPE_REAL64):
        return float(value)
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def _param_decode(raw: float, ptype: int) -> float | int:
    if ptype in (M.MAV_PARAM_TYPE_REAL32, M.MAV_PARAM_TYPE_REAL64):
        return float(raw)
    return struct.unpack("<i", struct.pack("<f", raw))[0]


def _require_finite(v: np.ndarray, what: str) -> None:
    if not np.all(np.isfinite(v)):
        raise VehicleError(f"{what} must be finite, got {v.tolist()}")

