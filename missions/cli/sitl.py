"""``pathfinder sitl``: run the built-in SITL multirotor on PX4 SITL's UDP ports.

Runs until interrupted (SIGINT or SIGTERM: exits 0 after closing its sockets). Prints one
``ready`` line when its links are open, so a parent process can wait for it. Options come from
``--config FILE`` (TOML/YAML with the fields of ``flight.sitl.SitlOptions``) and flags, the
flags winning.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``sitl`` command."""
    p = sub.add_parser(
        "sitl", help="run the built-in SITL multirotor (MAVLink on PX4 SITL's ports)",
        description="Run the built-in multirotor. Clients connect as to PX4 SITL: MAVSDK "
                    "udpin://127.0.0.1:14540, pymavlink udpin:127.0.0.1:14540 (plus the "
                    "instance); "
                    "a ground station listens on 14550.")
    p.add_argument("--speed", type=float, default=None,
                   help="simulation speed: K times faster than real time (default 1)")
    p.add_argument("--home", default=None, metavar="LAT,LON,ALT",
                   help="home latitude, longitude (deg) and altitude (m AMSL) "
                        "(default 47.397742,8.545594,488.0)")
    p.add_argument("--instance", type=int, default=None,
                   help="PX4 instance N: ports 14540+N / 14580+N / 18570+N (default 0)")
    p.add_argument("--sysid", type=int, default=None, help="MAVLink system ID (default 1)")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="sign MAVLink 2 with the key in FILE (64 hex digits, mode 0600); "
                        "unsigned messages are then dropped. PX4 and MAVSDK do not sign: "
                        "only pymavlink clients (flight.signing) can talk to a signed vehicle")
    p.add_argument("--create-signing-key", default=None, metavar="FILE",
                   help="write a new random signing key to FILE (mode 0600) and exit")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="set a parameter at boot (repeatable), e.g. --param NAV_DLL_ACT=2")
    p.add_argument("--no-imu-noise", action="store_true", help="noise-free HIGHRES_IMU")
    p.add_argument("--no-gcs-link", action="store_true", help="serve only the API link")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="options file (TOML/YAML, fields of flight.sitl.SitlOptions)")
    p.set_defaults(func=run)


def _options(args: argparse.Namespace) -> Any:
    from flight.errors import FlightError
    from flight.sitl.options import SitlOptions, parse_home
    from perception.config import read_mapping, validate

    data: dict[str, Any] = read_mapping(args.config) if args.config else {}
    source = args.config or "command line"
    if args.speed is not None:
        data["speed"] = args.speed
    if args.home is not None:
        try:
            data["home"] = parse_home(args.home)
        except ValueError as err:
            raise FlightError(str(err)) from None
    if args.instance is not None:
        data["instance"] = args.instance
    if args.sysid is not None:
        data["system_id"] = args.sysid
    if args.signing_key is not None:
        data["signing_key"] = args.signing_key
    if args.no_imu_noise:
        data["imu_noise"] = False
    if args.no_gcs_link:
        data["gcs_link"] = False
    if args.param:
        params = dict(data.get("params", {}))
        for item in args.param:
            name, sep, value = item.partition("=")
            try:
                if not sep:
                    raise ValueError
                params[name.strip()] = float(value)
            except ValueError:
                raise FlightError(f"--param must be NAME=NUMBER, got {item!r}") from None
        data["params"] = params
    return validate(data, SitlOptions, source)


def run(args: argparse.Namespace) -> int:
    """Run the vehicle until SIGINT / SIGTERM (or just write a signing key)."""
    if args.create_signing_key:
        from flight.signing import create_key

        create_key(args.create_signing_key)
        print(f"pathfinder sitl: wrote a new signing key to {args.create_signing_key} (0600)")
        return 0
    from flight.sitl.vehicle import SitlVehicle

    options = _options(args)
    vehicle = SitlVehicle(options)
    stop = threading.Event()

    def _stop(signum: int, _frame: object) -> None:
        stop.set()

    def _ready() -> None:
        p = vehicle.ports
        lat, lon, alt = options.home
        gcs = f", GCS link udp 127.0.0.1:{p.gcs_local} -> :{p.gcs_remote}" \
            if options.gcs_link else ""
        signed = ", signed" if options.signing_key else ""
        print(f"pathfinder sitl: ready: instance {options.instance}, sysid "
              f"{options.system_id}, API link udp 127.0.0.1:{p.api_local} -> :{p.api_remote}"
              f"{gcs}, home {lat:.7f},{lon:.7f},{alt:.1f}, speed {options.speed:g}{signed}",
              flush=True)

    previous = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        vehicle.run(stop, on_ready=_ready)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    print("pathfinder sitl: stopped", file=sys.stderr, flush=True)
    return 0
