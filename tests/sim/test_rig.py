"""The sim rig composes scene, transport, person and pose source into SensorPackets."""

from dataclasses import dataclass

import numpy as np
import pytest
import trimesh

from perception.geometry import se3, so3_exp
from perception.types import ImuSample, SensorPacket
from sim.export import capsule_mesh
from sim.render import CameraOptions
from sim.rig import SimRig
from sim.scene import Box, Capsule, PersonPose, Rect, Scene
from sim.sensor import SensorOptions


def box_room() -> Scene:
    """A 6 x 6 x 3 m room (hall y < 4, walls all inward) with a light and a textured north wall."""
    rng = np.random.default_rng(0)
    tex = (0.8 + 0.4 * rng.random((30, 60))).astype(np.float32)
    r = [Rect("floor", "floor", [0, 0, 0], [1, 0, 0], [0, 1, 0], (6, 6), [0.4] * 3, plane_id=0),
         Rect("ceiling", "ceiling", [0, 6, 3], [1, 0, 0], [0, -1, 0], (6, 6), [0.8] * 3,
              plane_id=1),
         Rect("north", "wall", [0, 6, 0], [1, 0, 0], [0, 0, 1], (6, 3), [0.6] * 3, plane_id=2,
              relay=True, texture=tex),
         Rect("south", "wall", [6, 0, 0], [-1, 0, 0], [0, 0, 1], (6, 3), [0.6] * 3, plane_id=3),
         Rect("west", "wall", [0, 0, 0], [0, 1, 0], [0, 0, 1], (6, 3), [0.5] * 3, plane_id=4,
              relay=True),
         Rect("east", "wall", [6, 6, 0], [0, -1, 0], [0, 0, 1], (6, 3), [0.5] * 3, plane_id=5,
              relay=True),
         Rect("panel", "furniture", [2.5, 4.0, 0.0], [1, 0, 0], [0, 0, 1], (1.0, 2.0), [0.3] * 3,
              plane_id=6),
         Rect("light", "light", [2.5, 2.5, 2.99], [1, 0, 0], [0, -1, 0], (1.0, 1.0), [0.1] * 3,
              emission=[20.0] * 3)]
    return Scene("box", 0, r, Box([0, 0, 0], [6, 4, 3]), Box([0, 4, 0], [6, 6, 3]))


class StandInTransport:
    """Test stand-in: albedo x texture x constant irradiance, darkened near the person."""

    def __init__(self, scene: Scene, irradiance: float = 3.0) -> None:
        self.scene = scene
        self.background = {}
        for r in scene.rects:
            if r.is_emitter:
                continue
            tex = r.texture if r.texture is not None else np.ones((4, 4), np.float32)
            tex = tex if tex.ndim == 3 else tex[..., None]
            self.background[r.name] = (r.albedo * tex * irradiance / np.pi).astype(np.float32)

    def radiance(self, person: PersonPose) -> dict:
        # a uniform 3 % darkening: crude, but it makes "with" differ from "without"
        return {k: v * np.float32(0.97) for k, v in self.background.items()}

    def person_radiance(self, person: PersonPose) -> np.ndarray:
        return np.array([0.1, 0.2, 0.3])


@dataclass
class WalkingPerson:
    start: np.ndarray
    velocity: np.ndarray

    def pose(self, t: float) -> PersonPose:
        xy = self.start + t * self.velocity
        base = np.array([xy[0], xy[1], 0.0])
        parts = (Capsule(base + [0, 0, 0.25], base + [0, 0, 1.45], 0.18),
                 Capsule(base + [0, 0, 1.55], base + [0, 0, 1.7], 0.11))
        return PersonPose(parts, np.array([0.5, 0.4, 0.3]), xy, self.velocity)

    def mesh(self, t: float) -> trimesh.Trimesh:
        return trimesh.util.concatenate([capsule_mesh(p) for p in self.pose(t).parts])


class Spin:
    """Pose source: fixed position, yawing at ``rate`` rad/s (body x starts along +y)."""

    def __init__(self, eye=(3.0, 1.0, 1.5), rate: float = 0.0) -> None:
        self.eye, self.rate = np.array(eye), rate

    def state(self, t: float) -> np.ndarray:
        return se3(so3_exp([0, 0, np.pi / 2 + self.rate * t]), self.eye)


def make_rig(seed=0, pose=None, person=None, camera=None, sensor=None, imu=None) -> SimRig:
    scene = box_room()
    person = person or WalkingPerson(np.array([3.0, 5.0]), np.array([0.5, 0.0]))
    camera = camera or CameraOptions.model_validate(
        {"color": {"width": 96, "height": 72}, "stereo": {"width": 120, "height": 90}})
    return SimRig(scene, StandInTransport(scene), person, pose or Spin(), camera, sensor, seed,
                  imu=imu)


def test_packet_holds_stereo_color_depth_planes_and_truth():
    rig = make_rig()
    packet, truth = rig.packet(3)
    assert isinstance(packet, SensorPacket) and packet.t == pytest.approx(3 / 20)
    c, s = packet.color, packet.stereo
    assert c.image.shape == (72, 96, 3) and c.image.dtype == np.uint8
    assert s.left.shape == (90, 120) and s.right.shape == (90, 120)
    assert c.depth.shape == (72, 96) and c.plane_ids.shape == (72, 96)
    # planes: exactly the visible plane IDs, each with the scene's parameters
    assert set(c.planes) == set(np.unique(c.plane_ids[c.plane_ids >= 0]).tolist())
    assert 2 in c.planes and c.planes[2].relay
    np.testing.assert_allclose(c.planes[2].normal, [0, -1, 0])
    assert c.planes[2].offset == pytest.approx(-6.0)
    # ground truth: person X, V at t and the colour camera's pose from the mount
    np.testing.assert_allclose(truth.person_position, [3.0 + 0.5 * packet.t, 5.0])
    np.testing.assert_allclose(truth.person_velocity, [0.5, 0.0])
    np.testing.assert_allclose(truth.world_from_color, truth.world_from_body
                               @ rig.rig.body_from_color)
    d = truth.as_dict()
    assert len(d["world_from_left"]) == 4 and d["visible_planes"] == list(truth.visible_planes)
    # depth: the panel straight ahead of the colour camera (at y = 1) stands at y = 4
    assert c.depth[36, 48] == pytest.approx(3.0, abs=1e-4)


def test_frames_are_deterministic_for_a_seed_and_order_independent():
    a = make_rig(seed=5)
    first = [a.packet(k)[0].color.image for k in range(3)]
    b = make_rig(seed=5)
    b.packet(0)  # meter the exposure on frame 0 as a did, then render out of order
    assert np.array_equal(b.packet(2)[0].color.image, first[2])
    assert np.array_equal(b.packet(1)[0].stereo.left, a.packet(1)[0].stereo.left)
    c = make_rig(seed=6)
    c.packet(0)
    assert not np.array_equal(c.packet(2)[0].color.image, first[2])


def test_stereo_pair_disparity_matches_the_baseline():
    rig = make_rig()
    t = 0.0
    left, right = rig.view(t, "left"), rig.view(t, "right")
    cam = rig.stereo_camera
    panel = [r.name for r in rig.scene.rects].index("panel")
    row = cam.height // 2
    cols_l = np.flatnonzero(left.visibility.ids[row] == panel)
    cols_r = np.flatnonzero(right.visibility.ids[row] == panel)
    z = float(left.visibility.depth[row, cols_l].mean())
    disparity = cam.fx * rig.rig.baseline_m / z
    # the panel's left edge moves left by fx B / Z in the right image
    assert cols_l[0] - cols_r[0] == pytest.approx(disparity, abs=1.0)
    assert z == pytest.approx(3.0, abs=1e-4)


def test_rolling_shutter_rows_see_the_pose_at_their_own_time():
    opts = SensorOptions.model_validate({"color": {"rolling_shutter_row_s": 5e-4,
                                                   "rolling_shutter_bands": 72}})
    spin = Spin(rate=2.0)
    rig = make_rig(pose=spin, sensor=opts)
    packet, _ = rig.packet(0)
    global_rig = make_rig(pose=spin)
    cam = rig.color_camera
    for row in (0, 35, 71):
        tr = row * 5e-4
        ref = global_rig.renderer.visibility(cam, spin.state(tr) @ rig.rig.body_from_color)
        np.testing.assert_allclose(packet.color.depth[row], ref.depth[row], atol=1e-4)
    # and the skew is real: the last row differs from a global-shutter frame at t = 0
    g0 = global_rig.renderer.visibility(cam, spin.state(0.0) @ rig.rig.body_from_color)
    assert not np.allclose(packet.color.depth[71], g0.depth[71], atol=1e-3)


def test_the_stereo_pair_alone_is_the_empty_rooms_packets_pair_rolling_shutter_too():
    opts = SensorOptions.model_validate({"stereo": {"rolling_shutter_row_s": 2e-4,
                                                    "rolling_shutter_bands": 8}})
    spin = Spin(rate=2.0)
    for sensor in (None, opts):
        rig = make_rig(pose=spin, sensor=sensor)
        packet, _ = rig.packet(3, stereo=True, with_person=False)
        pair = rig.stereo_frame(3)
        assert pair.t == packet.stereo.t
        np.testing.assert_array_equal(pair.left, packet.stereo.left)
        np.testing.assert_array_equal(pair.right, packet.stereo.right)
    # the skew is real: the rolling-shutter pair differs from the global one
    assert not np.array_equal(pair.left, make_rig(pose=spin).stereo_frame(3).left)


def test_imu_samples_cover_the_time_between_packets():
    calls = []

    def imu(t0: float, t1: float):
        calls.append((t0, t1))
        ts = np.arange(np.floor(t0 * 200) + 1, np.floor(t1 * 200 + 1e-9) + 1) / 200
        return [ImuSample(float(x), np.array([0, 0, 9.81]), np.zeros(3)) for x in ts]

    rig = make_rig(imu=imu)
    packets = [p for p, _ in rig.run(3)]
    assert [len(p.imu) for p in packets] == [10, 10, 10]
    assert calls[1][0] == pytest.approx(calls[0][1]) and calls[2][0] == pytest.approx(calls[1][1])
    for p in packets:
        assert all(s.t <= p.t + 1e-12 for s in p.imu)


def test_episode_exposure_is_fixed_and_person_changes_only_the_radiance():
    rig = make_rig()
    truths = [t for _, t in rig.run(3)]
    assert len({t.exposure_s["color"] for t in truths}) == 1
    with_p = rig.view(0.0, "color", with_person=True).radiance
    without = rig.view(0.0, "color", with_person=False).radiance
    wall = rig.view(0.0).visibility.ids == 2
    np.testing.assert_allclose(with_p[wall], 0.97 * without[wall], rtol=1e-5)


def test_person_in_view_shows_the_person_radiance():
    person = WalkingPerson(np.array([3.0, 3.0]), np.array([0.0, 0.0]))
    rig = make_rig(person=person)
    view = rig.view(0.0)
    m = view.visibility.ids == rig.renderer.person_id
    assert m.sum() > 50
    np.testing.assert_allclose(view.radiance[m][0], [0.1, 0.2, 0.3], rtol=1e-6)
    assert np.all(view.visibility.plane_ids[m] == -1)


def test_static_truth_describes_cameras_and_planes():
    rig = make_rig()
    st = rig.static_truth()
    assert st["color"]["intrinsics"]["width"] == 96
    assert st["stereo"]["baseline_m"] == pytest.approx(0.05)
    assert st["planes"]["2"]["normal"] == [0.0, -1.0, 0.0]
    assert st["color"]["sensor"]["encoding"] == "srgb"


# ----------------------------------------------------------------------------- real transport
SMALL = {
    "name": "nlos-test", "seed": 3, "duration": 2.0,
    "world": {"camera_space": {"lo": [0, 0, 0], "hi": [4, 4, 2.6]},
              "hidden_space": {"lo": [0, 4.15, 0], "hi": [4, 7.15, 2.6]},
              "opening": {"lo": 1.4, "hi": 2.6, "height": 2.1}, "door_leaf": "none",
              "lights": {"camera_grid": [1, 1], "hidden_grid": [1, 1]},
              "partitions": {"count": [0, 0]},
              # a facade 2.1 m in front of the doorway: its +y face sees into the hidden room
              "fixed_partitions": [{"lo": [0.9, 1.8, 0.0], "hi": [3.1, 1.9, 2.2],
                                    "texture": "plaster"}],
              "furniture": {"camera_count": [0, 0], "hidden_count": [0, 0]}},
    "trajectory": {"pattern": "static"},
}


#: A coarse light transport: fast enough to build in a test.
COARSE = {"patch_size": 0.6, "relay_texel": 0.1, "relay_sample": 0.2, "relay_indirect": 0.4,
          "map_size": 12}
#: Hovering 1.7 m in front of SMALL's facade, looking at it (body x along -y), door behind.
FACING_FACADE = se3(so3_exp([0, 0, -np.pi / 2]), [2.0, 3.6, 1.4])


class Standing:
    """The real articulated person (its capsules at t = 0), standing still at ``xy``."""

    def __init__(self, person, xy) -> None:
        p = person.pose(0.0)
        d = np.r_[np.asarray(xy, float) - p.position, 0.0]
        self.p = PersonPose(tuple(Capsule(c.a + d, c.b + d, c.radius) for c in p.parts),
                            p.albedo, np.asarray(xy, float), np.zeros(2))

    def pose(self, t: float) -> PersonPose:
        return self.p

    def mesh(self, t: float) -> trimesh.Trimesh:
        return trimesh.util.concatenate([capsule_mesh(c) for c in self.p.parts])


@pytest.fixture(scope="module")
def small_world():
    from sim.scenario import Scenario
    from sim.trajectory import StaticPose
    from sim.transport import LightTransport, TransportOptions
    from sim.world import build_scene

    scenario = Scenario.model_validate(SMALL)
    scene = build_scene(scenario)
    transport = LightTransport(scene, TransportOptions(**COARSE))
    pose = StaticPose(FACING_FACADE)
    rig = SimRig.from_scenario(scenario, pose_source=pose, transport=transport)
    return rig, rig.person


def test_person_near_a_relay_wall_stands_above_the_8bit_noise_floor(small_world):
    rig, real = small_world
    rig.person = Standing(real, [2.0, 4.7])  # 2.8 m behind the facade, seen through the door
    wall = [r.name for r in rig.scene.rects].index("facade.0.+y")

    def frames(with_person: bool, first: int) -> np.ndarray:
        # one episode: the exposure metered on its first frame stays fixed (auto-exposure
        # re-metered per set would normalise the person's darkening away)
        return np.mean([rig.packet(first + k, stereo=False, with_person=with_person)[0]
                        .color.image.astype(float) for k in range(4)], axis=0)

    rig.reset()
    ids = rig.view(0.0).visibility.ids
    m = ids == wall
    assert m.mean() > 0.5 and not np.any(ids == rig.renderer.person_id)  # hidden from view
    with_p, without_a, without_b = frames(True, 0), frames(False, 10), frames(False, 20)
    signal = (with_p - without_a)[m]
    noise = (without_b - without_a)[m] / np.sqrt(2)  # per-pixel noise of a 4-frame mean
    # the person darkens the wall (hides the lit room behind them): a few % of the background
    assert signal.mean() < 0
    assert abs(signal.mean()) > 3 * noise.std()
    # the noise-free radiance agrees: 1-5 % of the wall's brightness
    w, wo = rig.view(0.0).radiance, rig.view(0.0, with_person=False).radiance
    rel = np.abs(w - wo)[m].mean() / wo[m].mean()
    assert 0.005 < rel < 0.08
    # deterministic for a seed
    assert np.array_equal(frames(True, 0), with_p)


def test_signal_falls_off_with_the_persons_distance(small_world):
    rig, real = small_world
    wall = [r.name for r in rig.scene.rects].index("facade.0.+y")
    rel = []
    for xy in ([2.0, 4.7], [2.0, 6.0]):
        rig.person = Standing(real, xy)
        w, wo = rig.view(0.0), rig.view(0.0, with_person=False)
        m = w.visibility.ids == wall
        rel.append(np.abs(w.radiance - wo.radiance)[m].mean() / wo.radiance[m].mean())
    assert rel[0] > 1.5 * rel[1] > 0


def test_real_rig_packets_carry_imu_and_a_d435i_stereo_pair(small_world):
    rig, real = small_world
    rig.person = real
    packet, truth = rig.packet(2)
    assert packet.stereo.left.shape == (480, 640)
    assert len(packet.imu) == 10  # 200 Hz between two 20 Hz frames
    assert all(rig.frame_time(1) < s.t <= packet.t for s in packet.imu)
    np.testing.assert_allclose(truth.world_from_body[:3, 3], [2.0, 3.6, 1.4])
    # a level body at rest: the accelerometer reads +g on body z
    assert np.mean([s.accel[2] for s in packet.imu]) == pytest.approx(9.81, abs=0.1)


def test_frames_read_the_transports_textures_of_the_rects_in_view_only(small_world):
    from sim.render import RadianceAtlas, compose_radiance

    rig, real = small_world
    rig.person = Standing(real, [2.0, 4.7])
    t = 0.0
    view = rig.view(t)
    seen = rig.visible_rects(view.visibility)
    person = rig.person.pose(t)
    full = rig.transport.radiance_flat(person, relay=rig.relay_names(view.visibility))
    part = rig.transport.radiance_flat(person, relay=rig.relay_names(view.visibility),
                                       rects=seen)
    for k in range(len(rig.scene.rects)):
        sl = slice(int(rig.transport.texel_offset[k]), int(rig.transport.texel_offset[k + 1]))
        want = full[sl] if k in seen else rig.transport.background_flat[sl]
        np.testing.assert_array_equal(part[sl], want)
    assert not np.array_equal(part, full)  # rects out of view: the person's effect skipped
    # the frame's pixels are those of every texture composed rect by rect
    textures = rig.transport.radiance(person, relay=rig.relay_names(view.visibility))
    ref = compose_radiance(view.visibility, RadianceAtlas(rig.scene.rects, textures,
                                                          dict(rig.detail)),
                           None, rig.scene.ambient)
    np.testing.assert_array_equal(view.radiance, ref)
    grey = compose_radiance(view.visibility, RadianceAtlas(rig.scene.rects, textures,
                                                           dict(rig.detail)),
                            None, rig.scene.ambient, grey=True)
    np.testing.assert_allclose(grey[..., 0], ref @ np.array([0.2126, 0.7152, 0.0722]),
                               rtol=1e-5, atol=1e-6)


def test_a_lazy_transport_is_built_on_first_use_and_lights_the_scene_as_an_eager_one(
        monkeypatch):
    # the parent rig of a render process with the fixed planner renders no frames: it must
    # not pay for the light transport, while a rig that does use it sees the same light
    import sim.transport
    from sim.scenario import Scenario
    from sim.trajectory import StaticPose

    scenario = Scenario.model_validate({**SMALL, "transport": COARSE})
    eager = SimRig.from_scenario(scenario, pose_source=StaticPose(FACING_FACADE))
    built = []

    class Counted(sim.transport.LightTransport):
        def __init__(self, *args, **kwargs) -> None:
            built.append(args[0].name)
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(sim.transport, "LightTransport", Counted)
    lazy = SimRig.from_scenario(scenario, pose_source=StaticPose(FACING_FACADE),
                                lazy_transport=True)
    try:
        # what needs no light: the scene, its planes, the poses, the sensors, the truth
        assert sorted(lazy.planes) == sorted(eager.planes)
        np.testing.assert_array_equal(lazy.camera_poses(0.5)["color"],
                                      eager.camera_poses(0.5)["color"])
        lazy.reset()
        assert lazy.static_truth() == eager.static_truth()
        assert not lazy.transport_loaded and built == []
        # the first frame builds it, once; its pixels are the eager rig's
        lazy.reset()
        eager.reset()
        packet, truth = lazy.packet(3, stereo=False)
        want, want_truth = eager.packet(3, stereo=False)
        assert lazy.transport_loaded and built == [scenario.name]
        np.testing.assert_array_equal(packet.color.image, want.color.image)
        assert truth.exposure_s == want_truth.exposure_s
        # the planner's use: the same textures, from the same (single) transport
        person = lazy.person.pose(0.5)
        relay = [r.name for r in lazy.scene.rects if r.relay]
        np.testing.assert_array_equal(lazy.transport.radiance_flat(person, relay=relay),
                                      eager.transport.radiance_flat(person, relay=relay))
        assert lazy.detail.keys() == eager.detail.keys() and lazy.layout is not None
        assert built == [scenario.name]
    finally:
        lazy.close()
        eager.close()


def test_a_transport_builder_is_told_from_a_transport():
    scene = box_room()
    person = WalkingPerson(np.array([3.0, 5.0]), np.array([0.5, 0.0]))
    given = StandInTransport(scene)
    assert SimRig(scene, given, person, Spin()).transport is given
    rig = SimRig(scene, lambda: given, person, Spin())
    assert not rig.transport_loaded
    assert rig.transport is given and rig.transport_loaded
