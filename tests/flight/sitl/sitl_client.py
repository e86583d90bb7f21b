"""A small pymavlink client for the SITL tests: every timeout counts *vehicle* seconds."""

from __future__ import annotations

import os
import random
import socket

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from flight import signing
from flight.sitl import SitlVehicle
from flight.statustext import StatusTextAssembler

#: High-rate streams a test usually does not need (saves CPU on a shared machine).
NOISY = (mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, mavlink.MAVLINK_MSG_ID_ATTITUDE,
         mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, mavlink.MAVLINK_MSG_ID_ODOMETRY,
         mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED)


def _port_free(port: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", port))
    except OSError:
        return False
    finally:
        s.close()
    return True


def free_instance() -> int:
    """A SITL instance in 130-169 whose ports are free now.

    Instances 130-169 use ports (14670-14709, 14710-14749, 18700-18739) that no other
    instance of the range, none in 0-89 (where the flight and missions tests take theirs)
    and none of PX4's defaults use: the range is 40 wide, since instances 40 apart share a
    port (14540 + 40 = 14580; 130-199 let a vehicle's API port be another worker's client
    port). Each pytest-xdist worker draws from its own part of the range, so parallel
    workers never pick the same instance.
    """
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")[2:]
    index = int(worker) if worker.isdigit() else 0
    count = max(1, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
    span = max(1, 40 // count)
    candidates = list(range(130 + index * span, 130 + (index + 1) * span))
    random.shuffle(candidates)
    for n in candidates:
        if all(_port_free(base + n) for base in (14540, 14580, 18570)):
            return n
    raise RuntimeError("no free SITL instance in 130-169")


class Client:
    """A ground-station-like pymavlink endpoint on the API or GCS link of a vehicle."""

    def __init__(self, vehicle: SitlVehicle, link: str = "api", key: bytes | None = None,
                 source_system: int = 255, source_component: int = 190) -> None:
        self.vehicle = vehicle
        ports = vehicle.ports
        if link == "api":  # as MAVSDK / PX4 clients: listen where the vehicle sends
            url = f"udpin:127.0.0.1:{ports.api_remote}"
        else:  # reply-to-sender: talk to the vehicle's GCS port from our own port
            url = f"udpout:127.0.0.1:{ports.gcs_local}"
        self.conn = mavutil.mavlink_connection(url, source_system=source_system,
                                               source_component=source_component,
                                               dialect="common")
        self.mav = self.conn.mav
        # A test that does not read for a while must not lose what arrives meanwhile.
        self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        if key is not None:
            signing.enable_signing(self.conn, key, link_id=7)
        self.target = (vehicle.options.system_id, 1)
        if link == "api":
            self.conn.wait_heartbeat(timeout=10)  # learn the vehicle's address first
        else:
            self.heartbeat()

    def close(self) -> None:
        """Close the socket."""
        self.conn.close()

    def heartbeat(self) -> None:
        """Send a GCS heartbeat."""
        self.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def recv(self, kind: str | list[str], timeout: float = 5.0, cond=None):
        """The next message of ``kind`` satisfying ``cond``, within ``timeout`` vehicle s.

        What has already arrived is always read, even past the deadline: a test thread that
        a busy host starved must not miss a message that came in time."""
        end = self.vehicle.clock() + timeout
        while self.vehicle.clock() < end:
            m = self.conn.recv_match(type=kind, blocking=True, timeout=0.05)
            if m is not None and (cond is None or cond(m)):
                return m
        while True:  # past the deadline: search the whole backlog before giving up
            m = self.conn.recv_match(type=kind, blocking=False)
            if m is None:
                return None
            if cond is None or cond(m):
                return m

    def recv_text(self, cond, timeout: float = 5.0) -> str | None:
        """The next whole STATUSTEXT text (its MAVLink 2 chunks put together) satisfying
        ``cond``, within ``timeout`` vehicle s."""
        texts = StatusTextAssembler()
        end = self.vehicle.clock() + timeout
        while True:
            left = end - self.vehicle.clock()
            m = self.recv("STATUSTEXT", max(left, 0.0))
            if m is None:
                return None
            for _, text in texts.add(m.severity, m.text, m.id, m.chunk_seq):
                if cond(text):
                    return text

    def collect(self, kind: str | list[str], duration: float) -> list:
        """All messages of ``kind`` over ``duration`` vehicle seconds."""
        end = self.vehicle.clock() + duration
        out = []
        while self.vehicle.clock() < end:
            m = self.conn.recv_match(type=kind, blocking=True, timeout=0.05)
            if m is not None:
                out.append(m)
        return out

    def drain(self) -> None:
        """Discard what has arrived."""
        while self.conn.recv_match(blocking=False) is not None:
            pass

    def command(self, cmd: int, *params: float, timeout: float = 3.0,
                target: tuple[int, int] | None = None) -> int | None:
        """COMMAND_LONG; the COMMAND_ACK result, or None if none came."""
        p = list(params) + [0.0] * (7 - len(params))
        ts, tc = target or self.target
        self.mav.command_long_send(ts, tc, cmd, 0, *p)
        ack = self.recv("COMMAND_ACK", timeout, lambda m: m.command == cmd)
        return None if ack is None else ack.result

    def command_int(self, cmd: int, frame: int, params: tuple[float, float, float, float],
                    x: int, y: int, z: float, timeout: float = 3.0) -> int | None:
        """COMMAND_INT; the COMMAND_ACK result, or None."""
        self.mav.command_int_send(*self.target, frame, cmd, 0, 0, *params, x, y, z)
        ack = self.recv("COMMAND_ACK", timeout, lambda m: m.command == cmd)
        return None if ack is None else ack.result

    def quiet(self) -> None:
        """Switch the high-rate streams off on this link."""
        for msg_id in NOISY:
            assert self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, -1) == 0

    def set_param(self, name: str, value: float, int_type: bool = False):
        """PARAM_SET (cast encoding for integers); the echoed PARAM_VALUE."""
        ptype = mavlink.MAV_PARAM_TYPE_INT32 if int_type else mavlink.MAV_PARAM_TYPE_REAL32
        self.mav.param_set_send(*self.target, name.encode(), float(value), ptype)
        return self.recv("PARAM_VALUE", 3.0, lambda m: m.param_id == name)

    def mode(self, main: int, sub: int = 0) -> int | None:
        """DO_SET_MODE with a PX4 custom mode."""
        return self.command(mavlink.MAV_CMD_DO_SET_MODE,
                            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)

    def upload(self, items: list, mission_type: int = 0, timeout: float = 10.0):
        """Upload MISSION_ITEM_INT messages; the final MISSION_ACK (or None)."""
        self.drain()
        self.mav.mission_count_send(*self.target, len(items), mission_type)
        while True:
            m = self.recv(["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], timeout)
            if m is None or m.get_type() == "MISSION_ACK":
                return m
            it = items[m.seq]
            self.mav.send(it)


def item(seq: int, command: int, x: int = 0, y: int = 0, z: float = 0.0,
         params: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0), frame: int = 6,
         mission_type: int = 0, target: tuple[int, int] = (1, 1), autocontinue: int = 1):
    """A MISSION_ITEM_INT message (frame 6: GLOBAL_RELATIVE_ALT_INT)."""
    return mavlink.MAVLink_mission_item_int_message(
        target[0], target[1], seq, frame, command, 0, autocontinue, *params, x, y, z,
        mission_type)
