"""MAVLink 2 over UDP for the built-in vehicle: links, streams and the microservices.

Links (:mod:`flight.sitl.options` gives the ports): each is a UDP socket bound on 127.0.0.1
with its own pymavlink parser/encoder (sequence numbers, signing state) and its own stream
rates. A link sends to its default peer (the PX4 client port) and to every loopback address
that sent it a valid MAVLink frame in the last :data:`PEER_TIMEOUT_S` seconds. Datagrams from
anywhere else are dropped. The ground-station link sends only its heartbeat until a ground
station answers (QGroundControl does at once); then it streams as PX4's "normal" profile.

Microservices (PX4's behaviour; the vehicle is system ``system_id``, component 1):

- heartbeat and PX4 flight modes; SYS_STATUS health bits (see :mod:`flight.sitl.streams`);
- command protocol: COMMAND_LONG and COMMAND_INT, each answered by one COMMAND_ACK (to the
  sender) with ACCEPTED, TEMPORARILY_REJECTED (not now: wrong state), DENIED (invalid
  parameters: NaN where a value is needed, any infinity, out of range; or pre-arm failure),
  UNSUPPORTED (unknown command) or FAILED. Commands for another system or component are
  ignored, as the MAVLink routing rules say;
- mission protocol (:mod:`flight.sitl.mission_protocol`), MISSION_SET_CURRENT,
  MISSION_CURRENT and MISSION_ITEM_REACHED on every link;
- parameter protocol (:mod:`flight.sitl.params`): PARAM_REQUEST_LIST (sent in bursts of
  :data:`PARAM_BURST` per tick), PARAM_REQUEST_READ (by name or index), PARAM_SET (answered
  with PARAM_VALUE on every link);
- offboard: SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT, SET_ATTITUDE_TARGET
  (:mod:`flight.sitl.offboard`); external vision: ODOMETRY, VISION_POSITION_ESTIMATE;
- SET_MESSAGE_INTERVAL / GET_MESSAGE_INTERVAL / REQUEST_MESSAGE, TIMESYNC (answered on the
  vehicle clock, in ns), PING;
- MAVLink 2 signing (:mod:`flight.signing`): with a key, every outgoing frame is signed and
  every incoming frame that is unsigned or wrongly signed is dropped, except RADIO_STATUS.
  SETUP_SIGNING is obeyed only when itself correctly signed (a key holder may rotate or, with
  an all-zero key, disable the key; the key file is rewritten, mode 0600). PX4 and MAVSDK do
  not implement signing: a signed vehicle is for pymavlink clients (``flight.signing``).

Every datagram is parsed and handled inside a ``try``: a malformed or hostile frame (bad
CRC, truncated, random bytes, NaN or huge fields) is counted in SYS_STATUS.errors_comm and
dropped, and the vehicle keeps flying, heartbeating and answering.
"""

from __future__ import annotations

import logging
import math
import select
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from flight import signing
from flight.errors import LinkError
from flight.sitl import autopilot as apmod
from flight.sitl import mission_runner as mr
from flight.sitl import quat, streams
from flight.sitl.autopilot import Autopilot
from flight.sitl.mission_protocol import MissionProtocol, item_from_message
from flight.sitl.offboard import SetpointError, decode_attitude, decode_local
from flight.sitl.options import LOOPBACK
from flight.sitl.params import (
    MAV_PARAM_TYPE_REAL32,
    ParamError,
    ParamStore,
    decode_param_value,
    encode_param_value,
)
from flight.statustext import statustext_chunks

log = logging.getLogger(__name__)

COMPONENT_ID = 1  # MAV_COMP_ID_AUTOPILOT1
PEER_TIMEOUT_S = 10.0
MAX_PEERS = 4
PARAM_BURST = 20
MAV_TYPE_GCS = 6
MSG_RADIO_STATUS = 109
#: Outgoing datagrams are sent one message each (as PX4 and MAVSDK do).
RECV_BUFFER = 65535
INT_PARAM_TYPES = frozenset({1, 2, 3, 4, 5, 6})  # MAV_PARAM_TYPE UINT8 .. INT32
#: ODOMETRY frames taken as external vision: LOCAL_NED (1), LOCAL_FRD (20) as PX4 EKF2, and
#: the deprecated MOCAP_NED (14, what MAVSDK's Mocap plugin sends), VISION_NED (16) and
#: ESTIM_NED (18), which older PX4 accepted as NED.
VISION_FRAMES = frozenset({1, 20, 14, 16, 18})


@dataclass
class LinkStats:
    """Counters of one link."""

    datagrams: int = 0
    messages: int = 0
    bad_frames: int = 0
    rejected_signature: int = 0
    handler_errors: int = 0
    dropped_foreign: int = 0
    sent: int = 0


@dataclass
class Command:
    """A COMMAND_LONG or COMMAND_INT, normalised (``lat``/``lon`` in degrees, NaN if absent)."""

    command: int
    params: tuple[float, float, float, float, float, float, float]
    frame: int
    is_int: bool
    lat: float
    lon: float
    alt: float


class Link:
    """One UDP MAVLink endpoint: socket, parser/encoder, peers, stream schedule."""

    def __init__(self, name: str, local_port: int, remote_port: int, rates: dict[int, float],
                 system_id: int, link_id: int, stream_unheard: bool = True) -> None:
        self.name = name
        self.stream_unheard = stream_unheard
        self.local = (LOOPBACK, local_port)
        self.default_peer = (LOOPBACK, remote_port)
        self.peers: dict[tuple[str, int], float] = {}
        self.mav = mavlink.MAVLink(self, system_id, COMPONENT_ID)
        self.mav.robust_parsing = True
        self.link_id = link_id
        self.sock: socket.socket | None = None
        self.stats = LinkStats()
        self.default_rates = dict(rates)
        self.intervals: dict[int, float] = {k: 1.0 / v for k, v in rates.items() if v > 0}
        self.next_due: dict[int, float] = {k: 0.0 for k in self.intervals}
        self.earliest = 0.0
        self.param_queue: list[int] = []

    def open(self) -> None:
        """Bind the socket (LinkError if the port is taken)."""
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(self.local)
        except OSError as err:
            s.close()
            raise LinkError(f"{self.name} link: cannot bind UDP {self.local[0]}:{self.local[1]}"
                            f" ({err.strerror}); is another vehicle running on this "
                            f"instance?") from None
        s.setblocking(False)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock = s

    def close(self) -> None:
        """Close the socket."""
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    # pymavlink calls write() with each packed frame.
    def write(self, buf: bytes) -> None:
        """Send one frame to every peer (errors on a dead peer are ignored)."""
        if self.sock is None:
            return
        now = time.monotonic()
        targets = [self.default_peer] + [a for a, t in self.peers.items()
                                         if now - t < PEER_TIMEOUT_S and a != self.default_peer]
        for addr in targets:
            try:
                self.sock.sendto(buf, addr)
            except OSError:
                pass  # nobody listening (ICMP unreachable) or a full buffer: UDP drops it
        self.stats.sent += 1

    def send(self, msg: mavlink.MAVLink_message) -> None:
        """Encode (and sign, if enabled) and send a message."""
        self.mav.send(msg)

    def note_peer(self, addr: tuple[str, int]) -> None:
        """Remember a loopback sender (at most MAX_PEERS, the most recent)."""
        self.peers[addr] = time.monotonic()
        if len(self.peers) > MAX_PEERS:
            oldest = min(self.peers, key=self.peers.get)  # type: ignore[arg-type]
            del self.peers[oldest]

    def heard(self) -> bool:
        """Whether a peer sent a valid frame within PEER_TIMEOUT_S."""
        now = time.monotonic()
        return any(now - t < PEER_TIMEOUT_S for t in self.peers.values())

    def set_interval(self, msg_id: int, interval_s: float | None, now: float) -> None:
        """Stream ``msg_id`` every ``interval_s`` vehicle seconds (None: stop)."""
        if interval_s is None:
            self.intervals.pop(msg_id, None)
            self.next_due.pop(msg_id, None)
        else:
            self.intervals[msg_id] = interval_s
            self.next_due[msg_id] = now
        self.earliest = min(self.next_due.values(), default=math.inf)


class MavlinkServer:
    """Serves the autopilot over its links; call :meth:`poll` and :meth:`tick` from one thread."""

    def __init__(self, ap: Autopilot, params: ParamStore, system_id: int, instance: int,
                 api_ports: tuple[int, int], gcs_ports: tuple[int, int] | None,
                 imu_noise: bool = True, seed: int = 0,
                 signing_key: bytes | None = None, key_path: Path | None = None) -> None:
        self.ap = ap
        self.params = params
        self._statustext_id = 0  # of the last chunked STATUSTEXT (1..65535, then around)
        self.system_id = system_id
        self.telemetry = streams.Telemetry(ap, instance, imu_noise, seed)
        self.links = [Link("API", api_ports[0], api_ports[1], streams.API_RATES, system_id, 0)]
        if gcs_ports is not None:
            # Until a ground station answers, its link carries only the heartbeat: that is
            # all QGroundControl needs to find the vehicle (it answers with its own), and
            # it saves encoding a second set of streams nobody reads.
            self.links.append(Link("GCS", gcs_ports[0], gcs_ports[1], streams.GCS_RATES,
                                   system_id, 1, stream_unheard=False))
        self.protocols = {id(link): MissionProtocol(
            ap.missions, ap.origin, ap.mission_uploaded, ap.say,
            lambda: ap.runner.current) for link in self.links}
        self.key_path = key_path
        self.signing_key: bytes | None = None
        if signing_key is not None:
            self.set_signing_key(signing_key)
        self.gcs_peers: set[tuple[int, int]] = set()
        self._home_version = ap.home_version
        self._handlers: dict[str, Callable] = {
            "HEARTBEAT": self._on_heartbeat, "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int, "PARAM_REQUEST_LIST": self._on_param_list,
            "PARAM_REQUEST_READ": self._on_param_read, "PARAM_SET": self._on_param_set,
            "MISSION_COUNT": self._on_mission_count, "MISSION_ITEM_INT": self._on_mission_item,
            "MISSION_ITEM": self._on_mission_item, "MISSION_REQUEST_LIST": self._on_request_list,
            "MISSION_REQUEST_INT": self._on_mission_request,
            "MISSION_REQUEST": self._on_mission_request,
            "MISSION_CLEAR_ALL": self._on_clear_all, "MISSION_SET_CURRENT": self._on_set_current,
            "MISSION_WRITE_PARTIAL_LIST": self._on_partial,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_target_local,
            "SET_POSITION_TARGET_GLOBAL_INT": self._on_target_global,
            "SET_ATTITUDE_TARGET": self._on_attitude_target, "ODOMETRY": self._on_odometry,
            "VISION_POSITION_ESTIMATE": self._on_vision_position, "TIMESYNC": self._on_timesync,
            "PING": self._on_ping, "SETUP_SIGNING": self._on_setup_signing,
        }
        self._last_reject_say = -math.inf
        self._after_ack: Callable[[], None] | None = None  # a reply sent after the ACK

    # ================================================================== sockets
    def open(self) -> None:
        """Bind every link (closing those already bound if one fails)."""
        try:
            for link in self.links:
                link.open()
        except LinkError:
            self.close()
            raise

    def close(self) -> None:
        """Close every link."""
        for link in self.links:
            link.close()

    def set_signing_key(self, key: bytes | None) -> None:
        """Sign every link with ``key`` (None: stop signing)."""
        self.signing_key = key
        for link in self.links:
            if key is None:
                signing.disable_signing(link.mav)
            else:
                signing.enable_signing(link.mav, key, link_id=link.link_id)

    def poll(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` wall seconds for datagrams and handle all that arrived."""
        socks = [link.sock for link in self.links if link.sock is not None]
        if not socks:
            time.sleep(max(0.0, timeout_s))
            return
        try:
            ready, _, _ = select.select(socks, [], [], max(0.0, timeout_s))
        except (OSError, ValueError):
            return
        for link in self.links:
            if link.sock in ready:
                self._drain(link)
        for link in self.links:
            self.protocols[id(link)].poll(link.send)

    def _drain(self, link: Link, budget: int = 500) -> None:
        for _ in range(budget):
            try:
                data, addr = link.sock.recvfrom(RECV_BUFFER)  # type: ignore[union-attr]
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return  # e.g. ECONNREFUSED reported for an earlier send
            if not addr[0].startswith("127."):
                link.stats.dropped_foreign += 1
                continue
            self.feed(link, data, addr)

    def feed(self, link: Link, data: bytes, addr: tuple[str, int] | None = None) -> None:
        """Parse and handle one datagram as if received on ``link`` (also used in-process)."""
        link.stats.datagrams += 1
        try:
            msgs = link.mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - a hostile frame must never stop the vehicle
            link.stats.bad_frames += 1
            self.telemetry.comm_errors += 1
            link.mav.buf = bytearray()
            link.mav.buf_index = 0
            return
        good = False
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                reason = getattr(msg, "reason", "")
                if "signature" in str(reason):
                    link.stats.rejected_signature += 1
                else:
                    link.stats.bad_frames += 1
                    self.telemetry.comm_errors += 1
                continue
            good = True
            link.stats.messages += 1
            try:
                self._dispatch(link, msg)
            except Exception:
                link.stats.handler_errors += 1
                log.debug("handler error for %s", msg.get_type(), exc_info=True)
        if good and addr is not None:
            link.note_peer(addr)

    # ================================================================== streams
    def tick(self) -> None:
        """Send the streams that are due at the vehicle's time, and queued events."""
        t = self.ap.t
        ap = self.ap
        if ap.statustexts:
            for severity, text in ap.statustexts:
                self._statustext_id = self._statustext_id % 65535 + 1
                for ident, seq, chunk in statustext_chunks(text, self._statustext_id):
                    self._send_all(mavlink.MAVLink_statustext_message(severity, chunk, ident,
                                                                      seq))
            ap.statustexts.clear()
        if ap.mission_events:
            for ev in ap.mission_events:
                if ev[0] == "reached":
                    self._send_all(mavlink.MAVLink_mission_item_reached_message(ev[1]))
                self._send_all(self.telemetry.mission_current())
            ap.mission_events.clear()
        if ap.home_version != self._home_version:
            self._home_version = ap.home_version
            self._send_all(self.telemetry.home_position())
        for link in self.links:
            if t + 1e-9 < link.earliest:
                continue
            quiet = not link.stream_unheard and not link.heard()
            for msg_id, due in list(link.next_due.items()):
                if t + 1e-9 >= due:
                    if not quiet or msg_id == streams.MSG_HEARTBEAT:
                        msg = self.telemetry.build(msg_id)
                        if msg is not None:
                            link.send(msg)
                    interval = link.intervals[msg_id]
                    nxt = due + interval
                    link.next_due[msg_id] = nxt if nxt > t else t + interval
            link.earliest = min(link.next_due.values(), default=math.inf)
            if link.param_queue:
                for index in link.param_queue[:PARAM_BURST]:
                    link.send(self._param_value(self.params.name_at(index)))
                del link.param_queue[:PARAM_BURST]

    def _send_all(self, msg: mavlink.MAVLink_message) -> None:
        for link in self.links:
            link.send(msg)

    # ================================================================== dispatch
    def _targets_us(self, msg: mavlink.MAVLink_message) -> bool:
        sys_id = getattr(msg, "target_system", 0)
        comp_id = getattr(msg, "target_component", 0)
        return sys_id in (0, self.system_id) and comp_id in (0, COMPONENT_ID)

    def _dispatch(self, link: Link, msg: mavlink.MAVLink_message) -> None:
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src[0] == self.system_id and src[1] == COMPONENT_ID:
            return  # our own frame echoed back
        if src in self.gcs_peers:
            self.ap.gcs_message(heartbeat=False)
        handler = self._handlers.get(msg.get_type())
        if handler is not None:
            handler(link, msg, src)

    def _on_heartbeat(self, link: Link, msg, src) -> None:
        if msg.type == MAV_TYPE_GCS:
            self.gcs_peers.add(src)
            self.ap.gcs_message(heartbeat=True)

    def _on_ping(self, link: Link, msg, src) -> None:
        if msg.target_system == 0 and msg.target_component == 0:
            link.send(mavlink.MAVLink_ping_message(msg.time_usec, msg.seq, src[0], src[1]))

    def _on_timesync(self, link: Link, msg, src) -> None:
        if msg.tc1 == 0:
            link.send(mavlink.MAVLink_timesync_message(int(self.ap.t * 1e9), msg.ts1))

    # ================================================================== commands
    def _on_command_long(self, link: Link, msg, src) -> None:
        if not self._targets_us(msg):
            return
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        cmd = Command(msg.command, p, mavlink.MAV_FRAME_GLOBAL, False, p[4], p[5], p[6])
        self._run_command(link, cmd, src)

    def _on_command_int(self, link: Link, msg, src) -> None:
        if not self._targets_us(msg):
            return
        p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        global_frame = msg.frame in mr.GLOBAL_FRAMES
        lat = msg.x * 1e-7 if global_frame and (msg.x or msg.y) else math.nan
        lon = msg.y * 1e-7 if global_frame and (msg.x or msg.y) else math.nan
        alt = msg.z
        if global_frame and msg.frame not in mr.AMSL_FRAMES and math.isfinite(alt):
            alt = alt + self.ap.home_geo[2]  # above home -> AMSL
        cmd = Command(msg.command, p, msg.frame, True, lat, lon, alt)
        self._run_command(link, cmd, src)

    def _run_command(self, link: Link, cmd: Command, src: tuple[int, int]) -> None:
        self._after_ack = None
        try:
            result = self._execute(link, cmd)
        except (ValueError, OverflowError):
            result = apmod.DENIED  # e.g. int() of NaN or of an absurd number
        except Exception:
            log.warning("command %d failed", cmd.command, exc_info=True)
            result = apmod.FAILED
        link.send(mavlink.MAVLink_command_ack_message(cmd.command, result, 0, 0, src[0], src[1]))
        after, self._after_ack = self._after_ack, None
        if after is not None and result == apmod.ACCEPTED:
            after()

    def _execute(self, link: Link, c: Command) -> int:
        ap = self.ap
        p = c.params
        # Infinity is never a valid parameter; NaN means "unset" where MAVLink allows it.
        if any(math.isinf(v) for v in p):
            return apmod.DENIED
        n = c.command
        if n == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            force = p[1] == apmod.FORCE_MAGIC
            if p[0] == 1.0:
                return ap.arm(force)
            if p[0] == 0.0:
                return ap.disarm(force)
            return apmod.DENIED
        if n == mavlink.MAV_CMD_NAV_TAKEOFF:
            return ap.takeoff(c.alt, c.lat, c.lon, p[3])
        if n == mavlink.MAV_CMD_NAV_LAND:
            return ap.land(c.lat, c.lon)
        if n == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return ap.rtl()
        if n == mavlink.MAV_CMD_NAV_LOITER_UNLIM:
            return ap.set_mode(apmod.FlightMode.HOLD)
        if n == mavlink.MAV_CMD_DO_SET_MODE:
            if not all(math.isfinite(v) for v in p[:3]):
                return apmod.DENIED
            if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return apmod.DENIED  # only PX4 custom modes are meaningful here
            return ap.set_mode_px4(int(p[1]), int(p[2]))
        if n == mavlink.MAV_CMD_MISSION_START:
            first = int(p[0]) if math.isfinite(p[0]) else 0
            last = int(p[1]) if math.isfinite(p[1]) else -1
            return ap.mission_start(first, last)
        if n == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            if not math.isfinite(p[0]):
                return apmod.DENIED
            seq = int(p[0])
            if seq == -1:
                return apmod.ACCEPTED
            return apmod.ACCEPTED if ap.set_mission_current(seq) else apmod.DENIED
        if n == mavlink.MAV_CMD_DO_REPOSITION:
            speed = p[0] if math.isfinite(p[0]) else -1.0
            return ap.reposition(c.lat, c.lon, c.alt, p[3], speed)
        if n == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            if not (math.isfinite(p[0]) and math.isfinite(p[1])):
                return apmod.DENIED
            return ap.change_speed(int(p[0]), float(p[1]))
        if n == mavlink.MAV_CMD_DO_SET_HOME:
            if p[0] == 1.0:
                return ap.set_home_current()
            return ap.set_home(c.lat, c.lon, c.alt)
        if n == mavlink.MAV_CMD_DO_PAUSE_CONTINUE:
            if p[0] not in (0.0, 1.0):
                return apmod.DENIED
            return ap.pause_continue(p[0] == 1.0)
        if n == mavlink.MAV_CMD_DO_FLIGHTTERMINATION:
            if not math.isfinite(p[0]):
                return apmod.DENIED
            return ap.terminate() if p[0] > 0.5 else apmod.ACCEPTED
        if n == mavlink.MAV_CMD_CONDITION_YAW:
            if not math.isfinite(p[0]):
                return apmod.DENIED
            if not ap.armed or ap.landed:
                return apmod.TEMPORARILY_REJECTED
            yaw = math.radians(p[0])
            if p[3] == 1.0:  # relative; param3 -1 counter-clockwise
                yaw = ap.yaw() + (-yaw if p[2] == -1.0 else yaw)
            ap.nav.set_yaw(quat.wrap_pi(yaw))
            return apmod.ACCEPTED
        if n == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(link, p[0], p[1])
        if n == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            if not math.isfinite(p[0]):
                return apmod.DENIED
            msg_id = int(p[0])
            interval = link.intervals.get(msg_id)
            us = -1 if interval is None else int(interval * 1e6)
            if msg_id not in self.telemetry.known:
                us = 0
            self._after_ack = lambda: link.send(
                mavlink.MAVLink_message_interval_message(msg_id, us))
            return apmod.ACCEPTED
        if n == mavlink.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(link, p[0])
        if n == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._after_ack = lambda: link.send(self.telemetry.autopilot_version())
            return apmod.ACCEPTED
        if n == mavlink.MAV_CMD_GET_HOME_POSITION:
            self._after_ack = lambda: link.send(self.telemetry.home_position())
            return apmod.ACCEPTED
        if n == mavlink.MAV_CMD_RUN_PREARM_CHECKS:
            failures = ap.prearm_failures()
            for reason in failures[:3]:
                ap.say(apmod.SEV_CRITICAL, f"Preflight Fail: {reason}")
            if not failures:
                ap.say(apmod.SEV_INFO, "Preflight checks passed")
            return apmod.ACCEPTED
        if n == mavlink.MAV_CMD_INJECT_FAILURE:
            return self._inject_failure(p)
        return apmod.UNSUPPORTED

    def _set_interval(self, link: Link, msg_id_f: float, interval_us: float) -> int:
        if not (math.isfinite(msg_id_f) and math.isfinite(interval_us)):
            return apmod.DENIED
        msg_id = int(msg_id_f)
        if msg_id not in self.telemetry.known or msg_id == streams.MSG_AUTOPILOT_VERSION:
            return apmod.DENIED
        if interval_us == -1:
            if msg_id == streams.MSG_HEARTBEAT:
                return apmod.DENIED  # the heartbeat cannot be switched off
            link.set_interval(msg_id, None, self.ap.t)
            return apmod.ACCEPTED
        if interval_us == 0:
            rate = link.default_rates.get(msg_id)
            link.set_interval(msg_id, 1.0 / rate if rate else None, self.ap.t)
            return apmod.ACCEPTED
        if interval_us < 0:
            return apmod.DENIED
        interval = max(interval_us * 1e-6, 1.0 / streams.MAX_RATE_HZ)
        if msg_id == streams.MSG_HEARTBEAT:
            interval = min(interval, 1.0)
        link.set_interval(msg_id, interval, self.ap.t)
        return apmod.ACCEPTED

    def _request_message(self, link: Link, msg_id_f: float) -> int:
        if not math.isfinite(msg_id_f):
            return apmod.DENIED
        msg_id = int(msg_id_f)
        if msg_id not in self.telemetry.known:
            return apmod.UNSUPPORTED
        self._after_ack = lambda: link.send(self.telemetry.build(msg_id))
        return apmod.ACCEPTED

    def _inject_failure(self, p: tuple[float, ...]) -> int:
        if self.params["SYS_FAILURE_EN"] != 1:
            self.ap.say(apmod.SEV_WARNING, "Failure injection disabled (SYS_FAILURE_EN)")
            return apmod.DENIED
        if not (math.isfinite(p[0]) and math.isfinite(p[1])):
            return apmod.DENIED
        unit = apmod.FAILURE_UNITS.get(int(p[0]))
        kind = int(p[1])
        if unit is None or kind not in (0, 1):  # FAILURE_TYPE_OK, FAILURE_TYPE_OFF
            return apmod.UNSUPPORTED
        self.ap.inject_failure(unit, kind == 1)
        return apmod.ACCEPTED

    # ================================================================== parameters
    def _param_value(self, name: str) -> mavlink.MAVLink_message:
        spec = self.params.spec(name)
        return mavlink.MAVLink_param_value_message(
            name.encode(), encode_param_value(self.params[name], spec.mav_type), spec.mav_type,
            len(self.params), self.params.index(name))

    @staticmethod
    def _param_name(raw) -> str:
        if isinstance(raw, bytes):
            raw = raw.decode("ascii", errors="replace")
        return str(raw).split("\x00", 1)[0][:16]

    def _on_param_list(self, link: Link, msg, src) -> None:
        if self._targets_us(msg):
            link.param_queue = list(range(len(self.params)))

    def _on_param_read(self, link: Link, msg, src) -> None:
        if not self._targets_us(msg):
            return
        if msg.param_index >= 0:
            if msg.param_index < len(self.params):
                link.send(self._param_value(self.params.name_at(msg.param_index)))
            return
        name = self._param_name(msg.param_id)
        if name in self.params:
            link.send(self._param_value(name))

    def _on_param_set(self, link: Link, msg, src) -> None:
        if not self._targets_us(msg):
            return
        name = self._param_name(msg.param_id)
        if name not in self.params:
            self.ap.say(apmod.SEV_WARNING, f"Unknown parameter {name}")
            return
        spec = self.params.spec(name)
        ok_type = (msg.param_type in INT_PARAM_TYPES) if spec.is_int \
            else msg.param_type == MAV_PARAM_TYPE_REAL32
        try:
            if not ok_type:
                raise ParamError(f"{name}: wrong type {msg.param_type}")
            value = decode_param_value(float(msg.param_value), spec.mav_type
                                       if spec.is_int else MAV_PARAM_TYPE_REAL32)
            self.params.set(name, value)
        except ParamError as err:
            self.ap.say(apmod.SEV_WARNING, f"Param rejected: {err}")
        self._send_all(self._param_value(name))

    # ================================================================== missions
    def _on_mission_count(self, link: Link, msg, src) -> None:
        if self._targets_us(msg):
            self.protocols[id(link)].on_count(msg, src, link.send)

    def _on_mission_item(self, link: Link, msg, src) -> None:
        if self._targets_us(msg):
            item = item_from_message(msg, as_int=msg.get_type() == "MISSION_ITEM_INT")
            self.protocols[id(link)].on_item(item, src, link.send)

    def _on_request_list(self, link: Link, msg, src) -> None:
        if self._targets_us(msg):
            self.protocols[id(link)].on_request_list(msg, src, link.send)

    def _on_mission_request(self, link: Link, msg, src) -> None:
        if self._targets_us(msg):
            self.protocols[id(link)].on_request(msg, src, link.send,
                                                as_int=msg.get_type() == "MISSION_REQUEST_INT")

    def _on_clear_all(self, link: Link, msg, src) -> None:
        if self._targets_us(msg):
            self.protocols[id(link)].on_clear_all(msg, src, link.send)

    def _on_set_current(self, link: Link, msg, src) -> None:
        if not self._targets_us(msg):
            return
        if self.ap.set_mission_current(int(msg.seq)):
            self._send_all(self.telemetry.mission_current())
        else:
            self.ap.say(apmod.SEV_WARNING, f"Mission item {msg.seq} does not exist")

    def _on_partial(self, link: Link, msg, src) -> None:
        if self._targets_us(msg):
            link.send(mavlink.MAVLink_mission_ack_message(src[0], src[1], mr.UNSUPPORTED,
                                                          msg.mission_type))

    # ================================================================== offboard, vision
    def _reject_setpoint(self, err: Exception) -> None:
        self.ap.offboard_rejected += 1
        if self.ap.t - self._last_reject_say > 1.0:  # at most one STATUSTEXT a second
            self._last_reject_say = self.ap.t
            self.ap.say(apmod.SEV_WARNING, f"Offboard setpoint rejected: {err}")

    def _on_target_local(self, link: Link, msg, src) -> None:
        if not self._targets_us(msg):
            return
        try:
            target = decode_local(
                msg.coordinate_frame, msg.type_mask, (msg.x, msg.y, msg.z),
                (msg.vx, msg.vy, msg.vz), (msg.afx, msg.afy, msg.afz), msg.yaw, msg.yaw_rate,
                self.ap.position(), self.ap.yaw())
        except SetpointError as err:
            self._reject_setpoint(err)
            return
        self.ap.offboard_setpoint(target)

    def _on_target_global(self, link: Link, msg, src) -> None:
        if not self._targets_us(msg):
            return
        try:
            mask = msg.type_mask
            pos = (math.nan, math.nan, math.nan)
            if not mask & 7:
                if msg.coordinate_frame not in (mavlink.MAV_FRAME_GLOBAL_INT,
                                                mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
                    raise SetpointError(f"frame {msg.coordinate_frame} is not supported")
                if not math.isfinite(msg.alt):
                    raise SetpointError(f"altitude is {msg.alt}")
                alt = msg.alt if msg.coordinate_frame == mavlink.MAV_FRAME_GLOBAL_INT \
                    else msg.alt + self.ap.home_geo[2]
                ned = self.ap.origin.ned_from_geodetic(msg.lat_int * 1e-7, msg.lon_int * 1e-7,
                                                       alt)
                if math.hypot(ned[0], ned[1]) > mr.MAX_DISTANCE_M:
                    raise SetpointError("position too far from home")
                pos = (float(ned[0]), float(ned[1]), float(ned[2]))
            target = decode_local(
                1, mask, pos, (msg.vx, msg.vy, msg.vz), (msg.afx, msg.afy, msg.afz),
                msg.yaw, msg.yaw_rate, self.ap.position(), self.ap.yaw())
        except SetpointError as err:
            self._reject_setpoint(err)
            return
        self.ap.offboard_setpoint(target)

    def _on_attitude_target(self, link: Link, msg, src) -> None:
        if not self._targets_us(msg):
            return
        try:
            target = decode_attitude(msg.type_mask, tuple(msg.q),
                                     (msg.body_roll_rate, msg.body_pitch_rate,
                                      msg.body_yaw_rate), msg.thrust)
        except SetpointError as err:
            self._reject_setpoint(err)
            return
        self.ap.offboard_setpoint(target)

    def _on_odometry(self, link: Link, msg, src) -> None:
        if msg.frame_id not in VISION_FRAMES:
            self.ap.vision_rejected += 1
            return
        pos = (msg.x, msg.y, msg.z)
        q = tuple(msg.q)
        if not all(math.isfinite(v) for v in pos):
            self.ap.vision_rejected += 1
            return
        q_ok = all(math.isfinite(v) for v in q) and sum(v * v for v in q) > 0.5
        self.ap.vision_measurement("ODOMETRY", int(msg.time_usec), pos,
                                   q if q_ok else None)  # type: ignore[arg-type]

    def _on_vision_position(self, link: Link, msg, src) -> None:
        pos = (msg.x, msg.y, msg.z)
        if not all(math.isfinite(v) for v in pos):
            self.ap.vision_rejected += 1
            return
        angles = (msg.roll, msg.pitch, msg.yaw)
        q = quat.from_euler(*angles) if all(math.isfinite(a) for a in angles) else None
        self.ap.vision_measurement("VISION_POSITION_ESTIMATE", int(msg.usec), pos, q)

    # ================================================================== signing
    def _on_setup_signing(self, link: Link, msg, src) -> None:
        if not self._targets_us(msg):
            return
        if self.signing_key is None or not getattr(msg, "_signed", False):
            self.ap.say(apmod.SEV_WARNING, "SETUP_SIGNING refused: the link is not signed")
            return
        key = bytes(msg.secret_key)
        if len(key) != signing.KEY_LEN:
            return
        if not any(key):
            self.set_signing_key(None)
            self.ap.say(apmod.SEV_WARNING, "Signing disabled by SETUP_SIGNING")
            return
        if self.key_path is not None:
            signing.replace_key(self.key_path, key)
        self.set_signing_key(key)
        for lk in self.links:
            lk.mav.signing.timestamp = max(lk.mav.signing.timestamp, int(msg.initial_timestamp))
        self.ap.say(apmod.SEV_INFO, "Signing key replaced")
