"""``pathfinder mission check FILE`` and ``pathfinder mission fly FILE [--connect URL]``.

``check`` validates a QGroundControl ``.plan`` or a PathFinder ``.toml``/``.yaml`` mission
(unknown commands, NaNs, missing fields, positions or legs outside the geofence) and prints a
summary; a bad file exits 2 with one line naming the file, the item and the field.

``fly`` uploads the mission and flies it through the Vehicle API, printing progress. Without
``--connect`` it starts the built-in SITL vehicle in this process (``--speed K`` times real
time, PX4 SITL ports of ``--instance N``) and connects to it as PX4 users do
(``udpin://127.0.0.1:14540+N``); with ``--connect URL`` it flies whatever vehicle is there:
PX4 SITL (``udpin://127.0.0.1:14540``), a real PX4 over a telemetry radio
(``serial:///dev/ttyUSB0:57600``) or a companion link. ``--json`` prints one JSON object
with the flight's figures (waypoint misses, corridor deviation, vehicle and wall time).
"""

from __future__ import annotations

import argparse
import json
import math
from typing import Any, Self


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``mission check`` and ``mission fly``."""
    parser = sub.add_parser("mission", help="validate or fly a waypoint mission (.plan/.toml/.yaml)")
    cmds = parser.add_subparsers(dest="mission_command", metavar="ACTION", required=True)

    check = cmds.add_parser("check", help="validate a mission file and print a summary")
    check.add_argument("file", help="QGroundControl .plan, or PathFinder .toml/.yaml mission")
    _common(check)
    check.add_argument("--json", action="store_true", help="print one JSON object")
    check.set_defaults(func=_check)

    fly = cmds.add_parser("fly", help="upload and fly a mission (built-in SITL by default)")
    fly.add_argument("file", help="QGroundControl .plan, or PathFinder .toml/.yaml mission")
    _common(fly)
    fly.add_argument("--connect", metavar="URL", default=None,
                     help="vehicle link (udpin://127.0.0.1:14540, tcp://HOST:PORT, "
                          "serial:///dev/ttyACM0:57600); default: start the built-in SITL")
    fly.add_argument("--speed", type=float, default=1.0,
                     help="built-in SITL speed-up factor (default 1: real time)")
    fly.add_argument("--instance", type=int, default=0,
                     help="built-in SITL instance N (ports 14540+N / 14580+N, as PX4)")
    fly.add_argument("--backend", choices=("mavsdk", "pymavlink"), default="mavsdk",
                     help="Vehicle API implementation (default mavsdk; signing needs pymavlink)")
    fly.add_argument("--signing-key", metavar="FILE", default=None,
                     help="MAVLink 2 signing key file (0600); implies --backend pymavlink")
    fly.add_argument("--connect-timeout", type=float, default=15.0, metavar="S",
                     help="wall seconds to wait for the vehicle's heartbeat (default 15)")
    fly.add_argument("--timeout", type=float, default=900.0,
                     help="vehicle seconds the mission may take (default 900)")
    fly.add_argument("--json", action="store_true", help="print one JSON object of figures")
    fly.set_defaults(func=_fly)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--max-altitude", type=float, default=None, metavar="M",
                   help="geofence altitude limit above home if the file sets none (m)")


def _check_max_altitude(args: argparse.Namespace) -> None:
    from flight.errors import FlightError

    m = args.max_altitude
    if m is not None and not (math.isfinite(m) and m > 0):
        raise FlightError(f"--max-altitude must be a finite number > 0 (m), got {m}")


def _summary(mission: Any) -> dict[str, Any]:
    import numpy as np

    kinds: dict[str, int] = {}
    for it in mission.items:
        kinds[it.kind] = kinds.get(it.kind, 0) + 1
    pts = mission.positions()
    length = float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1))) if len(pts) > 1 else 0.0
    fence = mission.geofence
    return {
        "file": mission.source, "valid": True, "items": len(mission.items), "kinds": kinds,
        "path_length_m": round(length, 3),
        "home": None if mission.home is None else [mission.home.lat_deg, mission.home.lon_deg,
                                                   mission.home.alt_m],
        "geofence_polygons": len(fence.polygons), "geofence_circles": len(fence.circles),
        "geofence_max_altitude_m": fence.max_altitude_m,
    }


def _check(args: argparse.Namespace) -> int:
    from flight.mission import load_mission

    _check_max_altitude(args)
    mission = load_mission(args.file, max_altitude_m=args.max_altitude)
    s = _summary(mission)
    if args.json:
        print(json.dumps(s))
        return 0
    kinds = ", ".join(f"{n} {k}" for k, n in s["kinds"].items())
    fence = (f"{s['geofence_polygons']} polygon(s), {s['geofence_circles']} circle(s), "
             f"max altitude {s['geofence_max_altitude_m'] or '-'} m")
    print(f"{args.file}: OK: {s['items']} items ({kinds}), path {s['path_length_m']:.2f} m, "
          f"geofence {fence}")
    return 0


def _fly(args: argparse.Namespace) -> int:
    from flight.errors import FlightError
    from flight.links import api_url
    from flight.mission import load_mission
    from flight.mission_controller import ControllerOptions, MissionController, flight_metrics
    from flight.vehicle import connect_vehicle

    _check_max_altitude(args)
    for flag, value in (("--speed", args.speed), ("--connect-timeout", args.connect_timeout),
                        ("--timeout", args.timeout)):
        # A negative or NaN wait is "wait forever" to MAVSDK: refuse it rather than hang.
        if not (math.isfinite(value) and value > 0):
            raise FlightError(f"{flag} must be a finite number > 0, got {value}")
    mission = load_mission(args.file, max_altitude_m=args.max_altitude)
    backend = "pymavlink" if args.signing_key else args.backend
    sitl = None
    url = args.connect
    if args.signing_key:
        from flight.signing import load_key

        # Checked here, not only in the SITL child, so a bad key file is reported by name
        # rather than as the child failing to start.
        load_key(args.signing_key)
    if url is None:
        sitl = _start_builtin_sitl(args)
        url = api_url(args.instance)
    kwargs = {"signing_key_file": args.signing_key} if args.signing_key else {}
    try:
        vehicle = connect_vehicle(url, backend, timeout=args.connect_timeout, **kwargs)
        try:
            vehicle.wait_ready(timeout=60.0)
            start = vehicle.latest().position.copy()

            def show(ev: Any) -> None:
                if args.json:
                    return
                where = "" if ev.position is None else \
                    " at ({:.2f}, {:.2f}, {:.2f})".format(*ev.position)
                idx = f" item {ev.index}" if ev.index >= 0 else ""
                print(f"t={ev.t:8.2f} s  {ev.kind}{idx} {ev.message}{where}", flush=True)

            ctl = MissionController(vehicle, mission, on_progress=show,
                                    options=ControllerOptions(mission_timeout_s=args.timeout))
            report = ctl.fly()
        finally:
            vehicle.close()
    finally:
        if sitl is not None:
            sitl.stop()
    figures: dict[str, Any] = {"file": args.file, "url": url, "backend": backend,
                               "speed": args.speed if sitl is not None else None}
    figures.update({k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                    for k, v in flight_metrics(report, start).items()})
    figures["finished"] = bool(report.finished)
    figures["reached"] = [r.index for r in report.reached]
    if args.json:
        print(json.dumps(figures))
    else:
        def m(key: str) -> str:
            v = figures.get(key)
            return "-" if v is None else f"{v:.2f} m"
        print(f"{'finished' if report.finished else 'NOT finished'}: "
              f"{len(report.reached)} items reached in {report.duration_s:.1f} s vehicle time "
              f"({report.wall_s:.1f} s wall); largest waypoint miss {m('max_waypoint_miss_m')}, "
              f"corridor deviation {m('max_corridor_deviation_m')}")
    return 0 if report.finished else 1


def _start_builtin_sitl(args: argparse.Namespace) -> Any:
    """Start the built-in SITL vehicle (PX4 SITL ports of ``--instance``) in a child process."""
    options: dict[str, Any] = {"speed": args.speed, "instance": args.instance}
    if args.signing_key:
        options["signing_key"] = args.signing_key
    return SitlProcess(options, flags={"speed": "--speed", "instance": "--instance",
                                       "signing_key": "--signing-key"}).start()


class SitlProcess:
    """The built-in SITL vehicle in a child process.

    A process of its own, rather than a thread here: its physics loop would otherwise compete
    with MAVSDK's Python callbacks for the interpreter lock, and MAVSDK drops callbacks
    (e.g. HIGHRES_IMU samples) that are not consumed in time. It is also how PX4 SITL runs.
    A plain ``python -c`` child (not ``multiprocessing``), so the caller's script needs no
    ``if __name__ == "__main__"`` guard; it stops when its stdin closes.
    """

    def __init__(self, options: dict[str, Any], flags: dict[str, str] | None = None) -> None:
        self.options = {k: (str(v) if k == "signing_key" else v) for k, v in options.items()}
        #: Command-line flag of each option, to name it in an error (else the field's name).
        self.flags = dict(flags or {})
        self._proc: Any = None

    def start(self, timeout: float = 60.0) -> SitlProcess:
        """Start the vehicle and wait (wall seconds) until its links are open."""
        import subprocess
        import sys
        import threading

        import pydantic

        from flight.errors import FlightError
        from flight.sitl import SitlOptions
        from perception.config import field_errors

        try:
            SitlOptions(**self.options)  # validate here, where the error can be reported
        except pydantic.ValidationError as err:
            raise FlightError(field_errors(err, self._name)) from None
        self._proc = subprocess.Popen(
            [sys.executable, "-c", _SITL_CHILD, json.dumps(self.options)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line: list[str] = []
        reader = threading.Thread(target=lambda: line.append(self._proc.stdout.readline()),
                                  daemon=True)
        reader.start()
        reader.join(timeout)
        if not line or line[0].strip() != "ready":
            err = ""
            if line and not line[0]:
                # End of its output: the child is exiting; wait for it so its error is read
                # rather than reported as a timeout.
                try:
                    self._proc.wait(timeout=10.0)
                except subprocess.TimeoutExpired:
                    pass
            if self._proc.poll() is not None:
                err = (self._proc.stderr.read() or "").strip().splitlines()[-1:] or [""]
                err = err[0]
            self.stop()
            raise FlightError(f"the built-in SITL vehicle failed to start: {err or 'timeout'}")
        return self

    def _name(self, loc: tuple[Any, ...]) -> str:
        field = ".".join(str(p) for p in loc) or "options"
        return self.flags.get(field, f"built-in SITL option '{field}'")

    def stop(self) -> None:
        """Stop the vehicle process (idempotent)."""
        import subprocess

        if self._proc is None:
            return
        try:
            self._proc.stdin.close()
            self._proc.wait(timeout=5.0)
        except (OSError, subprocess.TimeoutExpired):
            self._proc.terminate()
            try:
                self._proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
        for f in (self._proc.stdout, self._proc.stderr):
            if f is not None:
                f.close()
        self._proc = None

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


#: The child process: run the SITL vehicle until stdin closes.
_SITL_CHILD = """
import json, sys
from flight.sitl import SitlOptions, SitlVehicle
with SitlVehicle(SitlOptions(**json.loads(sys.argv[1]))):
    print("ready", flush=True)
    sys.stdin.read()
"""
