"""Fixtures of the flight tests: free PX4 SITL instances and the built-in vehicle to fly.

Each test takes its own SITL instance (ports 14540+N / 14580+N / 18570+N), chosen free, so
tests can run in parallel (``pytest -n 2``) and beside other people's SITL runs.
"""

from __future__ import annotations

import fcntl
import math
import os
import random
import socket
import tempfile
from typing import Any

import numpy as np
import pytest

from flight.geofence import Geofence, Polygon
from flight.mission import DEFAULT_HOME, Mission, MissionItem, waypoint

#: Simulation speed of the flight tests (timeouts count vehicle time, so any speed works).
SPEED = 10.0
#: The four waypoints of the target flight (world ENU, m) at 3 m, facing the door wall (+y).
TARGET_WAYPOINTS = [(0.0, 2.0, 3.0), (4.0, 2.0, 3.0), (4.0, 4.0, 3.0), (0.0, 4.0, 3.0)]
HALL_FENCE = Geofence(polygons=(Polygon(np.array([[-3.0, -2.0], [7.0, -2.0], [7.0, 6.0],
                                                   [-3.0, 6.0]])),), max_altitude_m=3.4)


def _port_free(port: int) -> bool:
    for host in ("127.0.0.1", "0.0.0.0"):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind((host, port))
        except OSError:
            return False
        finally:
            s.close()
    return True


#: Instances the flight and missions tests draw from: 11-49 but 40. Their ports (14551-14589,
#: 14591-14629, 18581-18619) never meet another instance's in the range (no two are 40 apart:
#: such a pair shares a port, 14540 + 40 = 14580), PX4's default instance 0 (40 would), the
#: ground-station port 14550, or the SITL tests' instances 130-169.
FIRST, LAST = 11, 49
INSTANCES = [n for n in range(FIRST, LAST + 1) if n != 40]
_held: dict[int, Any] = {}  # instance -> its open lock file


def free_instance() -> int:
    """A SITL instance whose ports are free, reserved for this process until it exits.

    Each pytest-xdist worker draws from its own slice of the range; an exclusive lock file
    per instance keeps two processes (other workers, other runs) from taking the same one in
    the seconds between the port check and the vehicle binding its ports.
    """
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")[2:]
    index = int(worker) if worker.isdigit() else 0
    count = max(1, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
    span = max(1, len(INSTANCES) // count)
    mine = INSTANCES[index * span:(index + 1) * span]
    random.shuffle(mine)
    for n in mine:
        path = os.path.join(tempfile.gettempdir(), f"pathfinder-flight-{n}.lock")
        lock = open(path, "w")  # noqa: SIM115 - held open: the lock lasts the whole test
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            lock.close()
            continue
        if all(_port_free(base + n) for base in (14540, 14580, 18570)):
            _held[n] = lock
            return n
        lock.close()
    raise RuntimeError(f"no free SITL instance in {FIRST}-{LAST} (but 40)")


def release_instance(n: int) -> None:
    """Give instance ``n`` back (the others this process holds stay reserved: module-scoped
    vehicles of other tests may still fly on them)."""
    lock = _held.pop(n, None)
    if lock is not None:
        lock.close()


@pytest.fixture
def instance():
    """A free SITL instance for one test (released afterwards)."""
    n = free_instance()
    yield n
    release_instance(n)


def target_mission(takeoff_and_land: bool) -> Mission:
    """The 4-waypoint target mission at 3 m (with or without take-off and landing items)."""
    yaw = math.pi / 2
    items = [waypoint(p, yaw) for p in TARGET_WAYPOINTS]
    if takeoff_and_land:
        items = [MissionItem("takeoff", [0.0, 0.0, 3.0], yaw), *items,
                 MissionItem("land", [0.0, 0.0, 0.0], yaw)]
    return Mission(tuple(items), home=DEFAULT_HOME, geofence=HALL_FENCE, name="target")

#: The project's mission plans.
ROOT_PLANS = __import__("pathlib").Path(__file__).resolve().parents[2] / "missions" / "plans"
