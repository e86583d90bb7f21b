"""Reference scenes of the light-transport checks, shared by the tests, ``pathfinder bench
transport`` and ``scripts/check_pathtracer.py``.

``corridor_and_room`` is the corridor-and-room scene that the path-tracer figures of the
transport's documentation describe (walls of albedo 0.6, one ceiling panel per space);
``standing_person`` a person of four capsules (torso, head, legs) standing at (x, y);
``COARSE`` transport options that keep a scene's set-up to about a second (tests, cold-compile
timing).
"""

from __future__ import annotations

import numpy as np

from sim.scene import Box, Capsule, PersonPose, Rect, Scene

X, Y, Z = np.eye(3)

#: Coarse transport options (texels and patches of decimetres): fast set-up, same physics.
COARSE = {"patch_size": 0.5, "perturbation_patch_size": 0.5, "relay_texel": 0.1,
          "relay_sample": 0.2, "relay_indirect": 0.4, "other_texel": 0.5, "map_size": 16}


def standing_person(x: float, y: float, albedo: float = 0.5) -> PersonPose:
    """Four capsules (torso, head, two legs) of a person standing at (x, y)."""
    def cap(a, b, r):
        return Capsule(np.array(a, float), np.array(b, float), r)
    parts = (cap([x, y, 0.95], [x, y, 1.4], 0.16), cap([x, y, 1.52], [x, y, 1.64], 0.11),
             cap([x - 0.1, y, 0.9], [x - 0.1, y, 0.07], 0.065),
             cap([x + 0.1, y, 0.9], [x + 0.1, y, 0.07], 0.065))
    return PersonPose(parts, np.array([albedo] * 3), np.array([x, y]), np.zeros(2))


def corridor_and_room(door: bool = True) -> Scene:
    """A hall y in [0, 4] and a room y in [4.1, 8] (x in [0, 4], z in [0, 2.5]) joined by a
    doorway x in [1.5, 2.5], z < 2; walls albedo 0.6, one ceiling panel in each space."""
    a = [0.6] * 3
    r = []
    for tag, y0, y1 in (("hall", 0.0, 4.0), ("room", 4.1, 8.0)):
        d = y1 - y0
        r += [Rect(f"{tag}.floor", "floor", [0, y0, 0], X, Y, (4, d), a),
              Rect(f"{tag}.ceiling", "ceiling", [0, y0, 2.5], Y, X, (d, 4), a),
              Rect(f"{tag}.x0", "wall", [0, y0, 0], Y, Z, (d, 2.5), a, relay=tag == "hall"),
              Rect(f"{tag}.x1", "wall", [4, y1, 0], -Y, Z, (d, 2.5), a, relay=tag == "hall"),
              Rect(f"{tag}.light", "light", [1.7, y0 + d / 2 - 0.3, 2.499], Y, X, (0.6, 0.6),
                   [0.8] * 3, [10.0] * 3)]
    r += [Rect("hall.y0", "wall", [4, 0, 0], -X, Z, (4, 2.5), a, relay=True),
          Rect("room.y1", "wall", [0, 8, 0], X, Z, (4, 2.5), a)]
    # The wall between: faces on y = 4 (towards the hall) and y = 4.1 (towards the room).
    for tag, y, u in (("hall", 4.0, X), ("room", 4.1, -X)):
        def x0(lo, hi, u=u):
            return lo if u[0] > 0 else hi
        if door:
            r += [Rect(f"{tag}.door.l", "wall", [x0(0, 1.5), y, 0], u, Z, (1.5, 2.5), a),
                  Rect(f"{tag}.door.r", "wall", [x0(2.5, 4), y, 0], u, Z, (1.5, 2.5), a),
                  Rect(f"{tag}.door.top", "wall", [x0(1.5, 2.5), y, 2.0], u, Z, (1.0, 0.5), a)]
        else:
            r.append(Rect(f"{tag}.door.wall", "wall", [x0(0, 4), y, 0], u, Z, (4, 2.5), a))
    if door:
        r += [Rect("jamb.l", "wall", [1.5, 4.0, 0], Y, Z, (0.1, 2.0), a),
              Rect("jamb.r", "wall", [2.5, 4.1, 0], -Y, Z, (0.1, 2.0), a),
              Rect("jamb.top", "wall", [1.5, 4.0, 2.0], X, Y, (1.0, 0.1), a)]
    return Scene("corridor", 0, r, Box([0, 0, 0], [4, 4, 2.5]), Box([0, 4.1, 0], [4, 8, 2.5]),
                 [Box([1.5, 4.0, 0], [2.5, 4.1, 2.0])] if door else [])
