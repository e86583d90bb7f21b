"""Vehicle connection URLs: parse, validate and translate them for MAVSDK and pymavlink.

One URL syntax for the whole of PathFinder, MAVSDK's (v2 and later):

- ``udpin://HOST:PORT``   listen on a local UDP port (what PX4 SITL's API link expects:
  ``udpin://127.0.0.1:14540`` on this machine, ``0.0.0.0`` for every interface); replies go
  to whoever sent to us.
- ``udpout://HOST:PORT``  send to a remote UDP port (and receive its replies).
- ``tcp://HOST:PORT`` / ``tcpout://HOST:PORT``  connect to a TCP server (e.g. a telemetry
  radio bridge); ``tcpin://HOST:PORT`` listens for one.
- ``serial:///dev/ttyACM0:57600``  a serial port and its baud rate.
- ``udp://HOST:PORT``  the deprecated MAVSDK spelling of ``udpin://`` (MAVSDK still accepts
  it with that meaning, so we do too).

PX4 SITL instance ``N`` uses API port ``14540 + N``; :func:`api_url` builds that URL (on
loopback: ``udpin://127.0.0.1:14540``).
"""

from __future__ import annotations

import ipaddress
import re
from dataclasses import dataclass
from typing import Literal

from flight.errors import LinkError

Kind = Literal["udpin", "udpout", "tcpout", "tcpin", "serial"]

#: PX4 SITL's offboard/API port for instance 0 (the vehicle sends its API link here).
PX4_API_PORT = 14540
#: PX4 SITL's local port for instance 0 (where the vehicle listens for the API link).
PX4_LOCAL_PORT = 14580

_SCHEMES: dict[str, Kind] = {
    "udpin": "udpin",
    "udp": "udpin",
    "udpout": "udpout",
    "tcp": "tcpout",
    "tcpout": "tcpout",
    "tcpin": "tcpin",
    "serial": "serial",
}
_SUPPORTED = "udpin://HOST:PORT, udpout://HOST:PORT, udp://HOST:PORT, tcp://HOST:PORT, " \
             "tcpin://HOST:PORT, serial:///dev/DEVICE:BAUD"
_HOSTNAME = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
                       r"(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")


@dataclass(frozen=True)
class Link:
    """A validated connection URL."""

    url: str
    kind: Kind
    host: str | None = None
    port: int | None = None
    device: str | None = None
    baud: int | None = None

    def mavsdk_url(self) -> str:
        """The URL in MAVSDK 4.x syntax."""
        if self.kind == "serial":
            return f"serial://{self.device}:{self.baud}"
        return f"{self.kind}://{self.host}:{self.port}"

    def pymavlink_device(self) -> tuple[str, dict[str, int]]:
        """``(device, extra kwargs)`` for ``pymavlink.mavutil.mavlink_connection``."""
        if self.kind == "serial":
            return str(self.device), {"baud": int(self.baud or 0)}
        prefix = {"udpin": "udpin", "udpout": "udpout", "tcpout": "tcp", "tcpin": "tcpin"}
        return f"{prefix[self.kind]}:{self.host}:{self.port}", {}

    def __str__(self) -> str:
        return self.url


def parse_link(url: str) -> Link:
    """Parse and validate a connection URL; raise ``LinkError`` naming it on any mistake."""
    if not isinstance(url, str) or not url.strip():
        raise LinkError(f"empty connection URL (use one of: {_SUPPORTED})")
    url = url.strip()
    scheme, sep, rest = url.partition("://")
    if not sep:
        raise LinkError(f"connection URL '{url}' has no scheme (use one of: {_SUPPORTED})")
    kind = _SCHEMES.get(scheme.lower())
    if kind is None:
        raise LinkError(f"connection URL '{url}': unknown scheme '{scheme}' "
                        f"(use one of: {_SUPPORTED})")
    if kind == "serial":
        return _parse_serial(url, rest)
    host, port = _parse_host_port(url, rest)
    if kind in ("udpout", "tcpout") and host in ("0.0.0.0", "::"):
        raise LinkError(f"connection URL '{url}': {kind} needs a remote address, "
                        f"not the wildcard '{host}'")
    return Link(url=url, kind=kind, host=host, port=port)


def api_url(instance: int = 0, host: str = "127.0.0.1") -> str:
    """The URL a client listens on for PX4 SITL instance ``instance`` (``udpin``, 14540+N).

    On loopback by default: a SITL on this machine (ours or PX4's) sends there, and a
    listener on every interface would answer whoever on the network sends to it. Pass
    ``host="0.0.0.0"`` for a simulator in a container or on another machine."""
    if not (0 <= instance <= 99):
        raise LinkError(f"SITL instance must be in 0..99, got {instance}")
    return f"udpin://{host}:{PX4_API_PORT + instance}"


def _parse_host_port(url: str, rest: str) -> tuple[str, int]:
    if rest.startswith("["):  # IPv6 literal: [::1]:14540
        host, sep, port_text = rest[1:].partition("]:")
        if not sep:
            raise LinkError(f"connection URL '{url}': expected [IPv6]:PORT")
    else:
        host, sep, port_text = rest.rpartition(":")
        if not sep:
            raise LinkError(f"connection URL '{url}': missing ':PORT' (e.g. {url}:14540)")
    if host == "":
        host = "0.0.0.0"  # MAVSDK's legacy "udp://:14540" means listen on all interfaces
    if "/" in port_text or "/" in host:
        raise LinkError(f"connection URL '{url}': unexpected path in HOST:PORT")
    if not port_text.isdigit():
        raise LinkError(f"connection URL '{url}': port '{port_text}' is not a number")
    port = int(port_text)
    if not (1 <= port <= 65535):
        raise LinkError(f"connection URL '{url}': port {port} out of range 1..65535")
    try:
        ipaddress.ip_address(host)
    except ValueError:
        if not _HOSTNAME.match(host):
            raise LinkError(f"connection URL '{url}': '{host}' is not an IP address "
                            "or host name") from None
    return host, port


def _parse_serial(url: str, rest: str) -> Link:
    device, sep, baud_text = rest.rpartition(":")
    if not sep or not device:
        raise LinkError(f"connection URL '{url}': expected serial:///dev/DEVICE:BAUD "
                        "(e.g. serial:///dev/ttyACM0:57600)")
    if not device.startswith("/") and not re.match(r"^COM\d+$", device):
        raise LinkError(f"connection URL '{url}': serial device '{device}' must be an "
                        "absolute path such as /dev/ttyACM0")
    if not baud_text.isdigit() or not (300 <= int(baud_text) <= 12_000_000):
        raise LinkError(f"connection URL '{url}': baud rate '{baud_text}' must be an "
                        "integer in 300..12000000 (e.g. 57600, 921600)")
    return Link(url=url, kind="serial", device=device, baud=int(baud_text))
