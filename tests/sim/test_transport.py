"""NLOS light transport: background textures and the hidden person's effect on them."""

import numpy as np
import pytest

from perception.config import validate
from perception.errors import ConfigError
from sim.radiosity import cell_centres
from sim.reference import COARSE, corridor_and_room, standing_person
from sim.scene import Box, Capsule, PersonPose, Rect, Scene
from sim.transport import LightTransport, TransportOptions, octahedral_grid
from tests.sim.test_radiosity import inward_box

X, Y, Z = np.eye(3)
FAST = COARSE


def sphere_person(centre, radius, albedo):
    c = np.asarray(centre, float)
    return PersonPose((Capsule(c, c, radius),), np.array([albedo] * 3), c[:2], np.zeros(2))


@pytest.fixture(scope="module")
def furnace():
    rho, E = 0.6, 1.0
    rects = inward_box([0, 0, 0], [3, 3, 3], albedo=rho, emission=E)
    rects[4] = Rect("y0", "wall", [3, 0, 0], -X, Z, (3, 3), [rho] * 3, [E] * 3, relay=True)
    box = Box([0, 0, 0], [3, 3, 3])
    scene = Scene("furnace", 0, rects, box, box)
    return LightTransport(scene, TransportOptions(**FAST)), np.pi * E / (1 - rho)  # B


def test_options_are_validated_with_the_field_named():
    with pytest.raises(ConfigError, match="transport.patch_size"):
        validate({"transport": {"patch_size": -1}}, _Wrapper, "s.toml")
    with pytest.raises(ConfigError, match="nonsense"):
        validate({"transport": {"nonsense": 1}}, _Wrapper, "s.toml")


class _Wrapper(TransportOptions.__base__):
    transport: TransportOptions = TransportOptions()


def test_texel_grids_and_background_textures(furnace):
    lt, B = furnace
    for r in lt.scene.rects:
        g = lt.grids[r.name]
        tex = lt.background[r.name]
        assert tex.shape == (g.rows, g.cols, 3) and tex.dtype == np.float32
        assert not tex.flags.writeable
        a, b = g.centres()
        ea, _ = cell_centres(r, g.rows, g.cols)
        np.testing.assert_allclose(a, ea)
        assert b[0, 0] > b[-1, 0]  # row 0 at the top
        # Furnace: every surface shows the same radiance B / pi.
        np.testing.assert_allclose(tex, B / np.pi, rtol=0.03)
    assert lt.grids["y0"].texel[0] == pytest.approx(0.1)
    assert lt.radiance(None)["y0"] is lt.background["y0"]


def test_octahedral_map_covers_the_sphere():
    dirs, omega = octahedral_grid(16)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0)
    assert omega.sum() == pytest.approx(4 * np.pi)
    assert omega.min() > 0.3 * omega.mean()


def test_person_in_a_uniform_field_reflects_albedo_times_the_field(furnace):
    lt, B = furnace
    L0 = B / np.pi
    p = sphere_person([1.5, 1.5, 1.5], 0.2, 0.35)
    np.testing.assert_allclose(lt.person_radiance(p), 0.35 * L0, rtol=0.02)


def test_direct_effect_is_solid_angle_times_radiance_difference(furnace):
    lt, B = furnace
    L0 = B / np.pi
    r, d = 0.1, 1.2
    p = sphere_person([1.5, 1.5, 1.5], r, 0.3)
    x = np.array([[1.5, 1.5 - d, 1.5], [1.5 - d * 0.6, 1.5 - d * 0.8, 1.5]])
    dH = lt.direct_irradiance(x, [[0, 1, 0], [0, 1, 0]], p)
    cos = np.array([1.0, 0.8])
    expect = np.pi * r * r * cos / d**2 * (0.3 - 1.0) * L0
    np.testing.assert_allclose(dH[:, 0], expect, rtol=0.02)


def test_a_black_person_absorbs_what_the_room_loses(furnace):
    lt, B = furnace
    L0 = B / np.pi
    r = 0.25
    p = sphere_person([1.5, 1.4, 1.2], r, 0.0)
    dH, _ = lt.perturbation(p)
    P = lt.coarse
    lost = -(P.area[:, None] * (1 - P.albedo) * dH).sum(axis=0)
    absorbed = 4 * np.pi * r * r * np.pi * L0  # sphere area x irradiance of the field
    np.testing.assert_allclose(lost, absorbed, rtol=0.05)
    assert np.all(dH <= 1e-9)
    rad = lt.radiance(p)
    assert np.all(rad["y0"] <= lt.background["y0"] + 1e-7)


@pytest.fixture(scope="module")
def corridor():
    return LightTransport(corridor_and_room(), TransportOptions(**FAST))


def test_light_crosses_only_the_doorway(corridor):
    lt = corridor
    # The hall's floor under the doorway sees the room's light; a closed wall lets none.
    closed = LightTransport(corridor_and_room(door=False), TransportOptions(**FAST))
    P = lt.patches
    hall = P.centre[:, 1] < 4.0
    room = P.centre[:, 1] > 4.1
    assert lt.form_factors[np.ix_(hall, room)].sum() > 0
    Pc = closed.patches
    assert closed.form_factors[np.ix_(Pc.centre[:, 1] < 4.0, Pc.centre[:, 1] > 4.1)].max() == 0
    # With no door, a person in the room changes nothing in the hall.
    p = standing_person(2.0, 6.0)
    rad = closed.radiance(p)
    for name in ("hall.x0", "hall.x1", "hall.y0", "hall.floor"):
        np.testing.assert_array_equal(rad[name], closed.background[name])


def test_person_behind_the_doorway_darkens_the_hall_walls(corridor):
    lt = corridor
    p = standing_person(2.0, 4.8)
    rad = lt.radiance(p)
    rel = {n: float((rad[n] - lt.background[n]).mean() / lt.background[n].mean())
           for n in ("hall.x0", "hall.x1", "hall.y0")}
    assert all(v < 0 for v in rel.values()), rel
    # The side walls see the person through the doorway only in part: a non-uniform change
    # on top of the near-uniform darkening (the strongest texel over twice the weakest).
    d = (rad["hall.x1"] - lt.background["hall.x1"])[..., 0]
    assert d.min() < 2 * d.max() < 0


def test_full_global_illumination_exceeds_one_bounce(corridor):
    lt = corridor
    one = LightTransport(lt.scene, TransportOptions(**FAST, perturbation_bounces=1))
    p = standing_person(2.0, 6.0)
    full = np.abs(lt.radiance(p)["hall.y0"] - lt.background["hall.y0"]).mean()
    first = np.abs(one.radiance(p)["hall.y0"] - one.background["hall.y0"]).mean()
    assert full > 1.2 * first > 0


def test_a_cylinder_lit_from_the_side_and_from_above():
    # A vertical Lambertian limb under one distant light of irradiance E (normal incidence):
    # seen from the light its side shows rho E / 4, seen from behind it is dark, and lit
    # from straight above its side is dark (a sphere model would show ~0.2 rho E there).
    from sim.transport import person_elements, radiance_coefficients
    rho, E = 0.5, 2.0
    p = PersonPose((Capsule(np.zeros(3), np.array([0, 0, 1.0]), 0.1),), np.full(3, rho),
                   np.zeros(2), np.zeros(2))
    el = person_elements(p, 2.0)
    for w, view, expect in (([1, 0, 0], [1, 0, 0], rho * E / 4), ([1, 0, 0], [-1, 0, 0], 0.0),
                            ([0, 0, 1], [1, 0, 0], 0.0)):
        W = np.full((1, 1, 3), E)
        D = np.array(w, float)[None, None]
        _, side = radiance_coefficients(W, D, el)
        v = np.array(view, float)
        x, y = v @ el.e1[0], v @ el.e2[0]
        r = np.hypot(x, y)
        c, s = x / r, y / r
        L = side[0, 0] + side[0, 1] * c + side[0, 2] * s + side[0, 3] * (c * c - s * s) + \
            side[0, 4] * 2 * c * s
        np.testing.assert_allclose(max(L[0], 0.0), expect, atol=0.01 * rho * E)


@pytest.fixture(scope="module")
def dark_room():
    """A black closed room with one small ceiling light (only the light's own light)."""
    rects = inward_box([0, 0, 0], [4, 4, 3], albedo=0.0)
    rects[4] = Rect("y0", "wall", [4, 0, 0], -X, Z, (4, 3), [0.0] * 3, relay=True)
    rects.append(Rect("light", "light", [1.8, 1.8, 2.999], Y, X, (0.4, 0.4), [0.0] * 3,
                      [20.0] * 3))
    box = Box([0, 0, 0], [4, 4, 3])
    return LightTransport(Scene("dark", 0, rects, box, box), TransportOptions(**FAST))


def test_a_black_sphere_before_a_light_hides_its_solid_angle(dark_room):
    lt = dark_room
    # Receiver on the floor under the light's centre, a sphere on the line between: it hides
    # pi r^2 / d^2 of the light (smaller than the light's disk), times the light's radiance.
    r, d = 0.05, 1.0
    p = sphere_person([2.0, 2.0, d], r, 0.0)
    dH = lt.direct_irradiance([[2.0, 2.0, 0.0]], [[0, 0, 1]], p)
    np.testing.assert_allclose(dH[0], -20.0 * np.pi * r * r / d ** 2, rtol=0.03)
    # Off the line of sight it hides nothing.
    off = lt.direct_irradiance([[0.5, 2.0, 0.0]], [[0, 0, 1]], p)
    np.testing.assert_allclose(off[0], 0.0, atol=1e-9)


def test_a_black_sphere_removes_exactly_the_power_it_intercepts(dark_room):
    lt = dark_room
    r, c = 0.15, np.array([2.0, 2.0, 1.5])
    dH, _ = lt.perturbation(sphere_person(c, r, 0.0))
    P = lt.coarse
    lost = -(P.area[:, None] * dH).sum(axis=0)
    light = lt.scene.rects[-1]
    omega = rad_solid_angle(c, light.corners)
    np.testing.assert_allclose(lost, np.pi * r * r * 20.0 * omega, rtol=0.02)
    # ... and it falls on the floor under the light.
    floor = P.of_rect(0)
    np.testing.assert_allclose(-(P.area[floor, None] * dH[floor]).sum(axis=0), lost,
                               rtol=1e-6)


def rad_solid_angle(x, quad):
    from sim.radiosity import solid_angle_quads
    return float(solid_angle_quads(np.asarray(x)[None], np.asarray(quad)[None])[0, 0])


def test_overlapping_body_parts_hide_the_background_once(dark_room):
    lt = dark_room
    c = np.array([2.0, 2.0, 1.0])
    one = PersonPose((Capsule(c, c, 0.05),), np.zeros(3), c[:2], np.zeros(2))
    two = PersonPose((Capsule(c, c, 0.05), Capsule(c, c, 0.05)), np.zeros(3), c[:2],
                     np.zeros(2))
    x, n = [[2.0, 2.0, 0.0]], [[0, 0, 1]]
    np.testing.assert_allclose(lt.direct_irradiance(x, n, two), lt.direct_irradiance(x, n, one),
                               rtol=0.03)


def test_threads_evaluate_frames_of_one_transport_at_once(corridor):
    """The render thread and the planner share the transport: frames evaluated at the same
    time give what they give one after the other (a reference frame refines its occluder
    lists to the person's bounds; kept on the transport, they leaked into the other frame's
    kernels)."""
    from concurrent.futures import ThreadPoolExecutor

    lt = corridor
    calls = [(standing_person(2.0, 6.0), True), (standing_person(1.4, 5.0), False),
             (standing_person(2.6, 5.5), True), (standing_person(1.0, 6.2), False)] * 3
    alone = [lt.radiance_flat(p, reference=r) for p, r in calls]
    with ThreadPoolExecutor(4) as pool:
        together = list(pool.map(lambda c: lt.radiance_flat(c[0], reference=c[1]), calls))
    for a, b in zip(alone, together, strict=True):
        np.testing.assert_array_equal(a, b)


def test_fast_model_agrees_with_the_reference_model(corridor):
    lt = corridor
    bg = lt.background_flat
    walls = [lt.index[n] for n in ("hall.x0", "hall.x1", "hall.y0")]
    sl = np.concatenate([np.arange(lt.texel_offset[k], lt.texel_offset[k + 1]) for k in walls])
    for p in (standing_person(2.0, 6.0), standing_person(1.4, 5.0)):
        fast = lt.radiance_flat(p)[sl] - bg[sl]
        ref = lt.radiance_flat(p, reference=True)[sl] - bg[sl]
        assert np.linalg.norm(fast - ref) < 0.25 * np.linalg.norm(ref)
        assert fast.mean() < 0 and ref.mean() < 0
