"""Headless pyrender cameras: IDs, depth, wall coordinates, plane masks, radiance gathering."""

import subprocess
import sys

import numpy as np
import pytest
import trimesh

from perception.camera import PinholeCamera
from perception.geometry import look_at, se3, so3_exp, transform_points
from sim.errors import RenderError
from sim.render import (
    CV_FROM_GL,
    CameraOptions,
    PersonGeometry,
    RadianceAtlas,
    SceneRenderer,
    compose_luminance,
    compose_radiance,
    import_pyrender,
    luminance,
    opengl_from_opencv_pose,
)
from sim.scene import Box, Rect, Scene


def room() -> Scene:
    """A 4 x 5 x 3 m closed box, every rect facing inward, a free-standing panel inside."""
    r = [Rect("floor", "floor", [0, 0, 0], [1, 0, 0], [0, 1, 0], (4, 5), [0.5] * 3, plane_id=0),
         Rect("ceiling", "ceiling", [0, 5, 3], [1, 0, 0], [0, -1, 0], (4, 5), [0.8] * 3,
              plane_id=1),
         # the north wall (y = 5) split in two rects of one plane
         Rect("north_a", "wall", [0, 5, 0], [1, 0, 0], [0, 0, 1], (1.7, 3), [0.6] * 3,
              plane_id=2, relay=True),
         Rect("north_b", "wall", [1.7, 5, 0], [1, 0, 0], [0, 0, 1], (2.3, 3), [0.4] * 3,
              plane_id=2, relay=True),
         Rect("south", "wall", [4, 0, 0], [-1, 0, 0], [0, 0, 1], (4, 3), [0.6] * 3, plane_id=3),
         Rect("west", "wall", [0, 0, 0], [0, 1, 0], [0, 0, 1], (5, 3), [0.6] * 3, plane_id=4),
         Rect("east", "wall", [4, 5, 0], [0, -1, 0], [0, 0, 1], (5, 3), [0.6] * 3, plane_id=5),
         # a panel at y = 3.5 facing the camera side (-y), x in [2.5, 3.3], z in [0.2, 1.4]
         Rect("panel", "furniture", [2.5, 3.5, 0.2], [1, 0, 0], [0, 0, 1], (0.8, 1.2),
              [0.3] * 3),
         Rect("light", "light", [1.5, 2.0, 2.99], [1, 0, 0], [0, -1, 0], (1.0, 0.5), [0.1] * 3,
              emission=[5.0, 5.0, 5.0])]
    return Scene("box", 0, r, Box([0, 0, 0], [4, 5, 3]), Box([0, 5, 0], [4, 8, 3]))


def raycast_ids(scene: Scene, camera: PinholeCamera, world_from_cam: np.ndarray):
    """Brute-force reference: nearest front-facing rect hit by every pixel-centre ray, plus the
    distance (px) of the hit to the nearest rect edge, to forgive exact-edge pixels."""
    R, c = world_from_cam[:3, :3], world_from_cam[:3, 3]
    d = camera.rays() @ R.T
    best = np.full(d.shape[:2], np.inf)
    ids = np.full(d.shape[:2], -1)
    margin = np.full(d.shape[:2], np.inf)
    for i, r in enumerate(scene.rects):
        n = r.normal
        dn = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (n @ (r.origin - c)) / dn
        p = c + t[..., None] * d
        a, b = (p - r.origin) @ r.u, (p - r.origin) @ r.v
        w, h = r.size
        hit = (dn < 0) & (t > 0) & (a >= 0) & (a <= w) & (b >= 0) & (b <= h)
        closer = hit & (t < best)
        best[closer], ids[closer] = t[closer], i
        # edge distance in metres -> pixels (pixel footprint at depth t)
        edge = np.minimum.reduce([np.abs(a), np.abs(a - w), np.abs(b), np.abs(b - h)])
        px = edge / np.maximum(t, 1e-9) * camera.fx
        margin = np.where(np.isfinite(t) & (t > 0), np.minimum(margin, px), margin)
    return ids, best, margin


@pytest.fixture(scope="module")
def renderer():
    with SceneRenderer(room()) as r:
        yield r


def test_opengl_pose_flips_y_and_z_only():
    T = look_at([1, 2, 1.5], [1, 5, 1.5])
    G = opengl_from_opencv_pose(T)
    np.testing.assert_allclose(G[:3, 3], T[:3, 3])
    # A point 2 m ahead of the OpenCV camera lies at z = -2 in the OpenGL camera frame.
    p_world = transform_points(T, [0.3, -0.2, 2.0])
    p_gl = transform_points(np.linalg.inv(G), p_world)
    np.testing.assert_allclose(p_gl, [0.3, 0.2, -2.0], atol=1e-12)
    np.testing.assert_allclose(CV_FROM_GL @ CV_FROM_GL, np.eye(4))


@pytest.mark.parametrize("pose", [
    look_at([2.0, 0.6, 1.4], [2.2, 5.0, 1.5]),
    # an arbitrary 6-DoF pose: yawed, pitched up and rolled, off-centre
    look_at([0.8, 1.0, 1.0], [3.5, 4.5, 2.2]) @ se3(so3_exp([0.0, 0.0, 0.35])),
    look_at([3.2, 4.0, 2.0], [0.5, 0.5, 0.3]) @ se3(so3_exp([0.1, -0.2, -0.6])),
])
def test_ids_and_depth_match_a_brute_force_ray_cast(renderer, pose):
    camera = PinholeCamera.from_fov(97, 61, 69, 42)  # odd sizes: integer principal point
    vis = renderer.visibility(camera, pose)
    ref_ids, ref_t, margin = raycast_ids(renderer.scene, camera, pose)
    exact = margin > 0.05  # pixel centres within 0.05 px of an edge may go either way
    assert exact.mean() > 0.9
    np.testing.assert_array_equal(vis.ids[exact], ref_ids[exact])
    hit = exact & (ref_ids >= 0)
    # z-depth = ray parameter for rays with z = 1
    np.testing.assert_allclose(vis.depth[hit], ref_t[hit], rtol=1e-5, atol=1e-5)
    # and it agrees with pyrender's own (24-bit) depth buffer
    _, gl_depth = renderer.render_ids(camera, pose)
    np.testing.assert_allclose(gl_depth[hit], vis.depth[hit], atol=2e-3)


def test_any_thread_renders_after_another_did(renderer):
    """EGL binds a context to the thread that made it current: a render on a second thread
    (the closed loop's render thread) after one on this thread, and concurrent ones, must
    still work and give the same pixels."""
    from concurrent.futures import ThreadPoolExecutor

    camera = PinholeCamera.from_fov(97, 61, 69, 42)
    pose = look_at([2.0, 0.6, 1.4], [2.2, 5.0, 1.5])
    here = renderer.render_ids(camera, pose)[0]
    with ThreadPoolExecutor(2) as pool:
        there = [f.result()[0] for f in
                 [pool.submit(renderer.render_ids, camera, pose) for _ in range(6)]]
    again = renderer.render_ids(camera, pose)[0]
    assert (here >= 0).mean() > 0.5
    for ids in [*there, again]:
        np.testing.assert_array_equal(ids, here)


def test_wall_coordinates_and_plane_masks(renderer):
    camera = PinholeCamera.from_fov(81, 61, 69, 42)
    pose = look_at([1.7, 1.0, 1.5], [1.7, 5.0, 1.5])  # facing the split north wall
    vis = renderer.visibility(camera, pose)
    rects = renderer.scene.rects
    # The optical axis hits pixel (cx, cy) = (40, 30): the seam of north_a / north_b at z=1.5.
    assert vis.depth[30, 40] == pytest.approx(4.0, abs=1e-5)  # fronto-parallel: z-depth = 4 m
    p = transform_points(pose, camera.rays() * vis.depth[..., None])
    planes = renderer.scene.planes()
    for i, r in enumerate(rects):
        m = vis.ids == i
        if not m.any():
            continue
        np.testing.assert_allclose(p[m] @ r.normal, r.normal @ r.origin, atol=1e-4)
        np.testing.assert_allclose(vis.a[m], (p[m] - r.origin) @ r.u, atol=1e-4)
        np.testing.assert_allclose(vis.b[m], (p[m] - r.origin) @ r.v, atol=1e-4)
        assert np.all(vis.plane_ids[m] == r.plane_id)
        if r.plane_id >= 0:
            pl = planes[r.plane_id]
            np.testing.assert_allclose(p[m] @ pl.normal, pl.offset, atol=1e-4)
    # The split wall is one plane mask covering both rects.
    both = (vis.ids == 2) | (vis.ids == 3)
    assert both.any() and np.array_equal(vis.plane_ids == 2, both)
    assert np.all(vis.depth[vis.ids >= 0] > 0)


def test_back_faces_are_culled(renderer):
    # Behind the panel (its back faces +y): looking -y from y = 4.5 we see through it to the
    # south wall, as the one-sided scene model says.
    camera = PinholeCamera.from_fov(41, 41, 40)
    pose = look_at([2.9, 4.5, 0.8], [2.9, 0.0, 0.8])
    vis = renderer.visibility(camera, pose)
    names = [r.name for r in renderer.scene.rects]
    assert vis.ids[20, 20] == names.index("south")
    assert vis.depth[20, 20] == pytest.approx(4.5, abs=1e-4)


def test_person_mesh_is_rendered_with_depth_and_occluded_by_walls(renderer):
    camera = PinholeCamera.from_fov(81, 61, 69, 42)
    pose = look_at([2.0, 0.5, 1.0], [2.0, 5.0, 1.0])
    box = trimesh.creation.box(extents=[0.4, 0.3, 1.7])
    box.apply_translation([2.0, 2.5, 0.85])  # dead ahead: only its front face (y = 2.35) shows
    vis = renderer.visibility(camera, pose, person=box)
    person = vis.ids == renderer.person_id
    assert person.sum() > 20
    np.testing.assert_allclose(vis.depth[person], 1.85, atol=2e-3)
    assert np.all(vis.plane_ids[person] == -1)
    atlas = RadianceAtlas(renderer.scene.rects, {})
    img = compose_radiance(vis, atlas, person_radiance=np.array([0.2, 0.3, 0.4]))
    np.testing.assert_allclose(img[person], np.tile([0.2, 0.3, 0.4], (person.sum(), 1)),
                               rtol=1e-6)
    # The same person behind the north wall (in the hidden room) is invisible.
    hidden = box.copy()
    hidden.apply_translation([0.0, 4.0, 0.0])
    vis2 = renderer.visibility(camera, pose, person=hidden)
    assert not np.any(vis2.ids == renderer.person_id)
    # ...and removing it leaves no trace.
    vis3 = renderer.visibility(camera, pose)
    assert not np.any(vis3.ids == renderer.person_id)


def test_person_geometry_builds_the_mesh_only_when_it_may_be_seen(renderer):
    camera = PinholeCamera.from_fov(81, 61, 69, 42)
    pose = look_at([2.0, 0.5, 1.0], [2.0, 5.0, 1.0])
    calls = []

    def geometry(offset_y):
        box = trimesh.creation.box(extents=[0.4, 0.3, 1.7])
        box.apply_translation([2.0, 2.5 + offset_y, 0.85])

        def make():
            calls.append(offset_y)
            return box
        return PersonGeometry(box.bounds[None], make)

    hidden = renderer.visibility(camera, pose, person=geometry(4.0))  # behind the north wall
    assert calls == [] and not np.any(hidden.ids == renderer.person_id)
    # just behind the panel (x 2.5..3.3, y = 3.5, z < 1.4): the head shows above it
    seen = renderer.visibility(camera, pose, person=geometry(1.3))
    assert calls == [1.3] and np.any(seen.ids == renderer.person_id)
    direct = renderer.visibility(camera, pose, person=geometry(1.3).mesh())
    np.testing.assert_array_equal(seen.ids, direct.ids)


def test_radiance_texels_are_gathered_bilinearly_with_row_zero_on_top(renderer):
    scene = renderer.scene
    camera = PinholeCamera.from_fov(81, 61, 69, 42)
    pose = look_at([2.0, 1.5, 1.5], [2.0, 5.0, 1.5])
    vis = renderer.visibility(camera, pose)
    textures = {}
    for r in scene.rects:
        rows, cols = max(2, int(r.size[1] / 0.05)), max(2, int(r.size[0] / 0.05))
        j = (np.arange(cols) + 0.5) * r.size[0] / cols     # texel centre a
        i = r.size[1] - (np.arange(rows) + 0.5) * r.size[1] / rows   # texel centre b
        a, b = np.meshgrid(j, i)
        textures[r.name] = np.stack([a, b, np.ones_like(a)], -1).astype(np.float32)
    atlas = RadianceAtlas(scene.rects, textures)
    img = compose_radiance(vis, atlas, None)
    # A texture linear in (a, b) is reproduced exactly inside the texel-centre hull.
    for k, r in enumerate(scene.rects):
        m = (vis.ids == k) & (vis.a > 0.05) & (vis.a < r.size[0] - 0.05) \
            & (vis.b > 0.05) & (vis.b < r.size[1] - 0.05)
        if m.sum() == 0:
            continue
        np.testing.assert_allclose(img[m][:, 0], vis.a[m], atol=1e-4)
        np.testing.assert_allclose(img[m][:, 1], vis.b[m], atol=1e-4)
    # A rect without a texture shows its emission (the light) or nothing.
    atlas0 = RadianceAtlas(scene.rects, {})
    up = look_at([2.0, 2.25, 1.0], [2.0, 2.25, 3.0], up=(0, 1, 0))
    vis_up = renderer.visibility(camera, up)
    img0 = compose_radiance(vis_up, atlas0, None)
    light = vis_up.ids == [r.name for r in scene.rects].index("light")
    assert light.any()
    np.testing.assert_allclose(img0[light], 5.0)
    assert np.all(img0[~light] == 0)
    grey = luminance(img0)
    np.testing.assert_allclose(grey[light], 5.0, rtol=1e-5)


def test_default_cameras_are_the_d435i_like_ones():
    opts = CameraOptions()
    color, stereo = opts.color_camera(), opts.stereo_camera()
    assert (color.width, color.height) == (256, 256)
    assert color.hfov_deg == pytest.approx(69) and color.vfov_deg == pytest.approx(42)
    assert stereo.hfov_deg == pytest.approx(87) and stereo.vfov_deg == pytest.approx(58)
    rig = opts.rig()
    # the right camera sits 5 cm to the right (body -y) of the left one, both looking forward
    right_in_body = rig.body_from_right[:3, 3] - rig.body_from_left[:3, 3]
    np.testing.assert_allclose(right_in_body, [0, -0.05, 0], atol=1e-12)
    np.testing.assert_allclose(rig.body_from_color[:3, :3] @ [0, 0, 1], [1, 0, 0])


def test_camera_options_are_validated():
    with pytest.raises(ValueError, match="zfar_m"):
        CameraOptions(znear_m=2.0, zfar_m=1.0)
    with pytest.raises(ValueError, match="hfov_deg"):
        CameraOptions.model_validate({"color": {"hfov_deg": 200}})
    with pytest.raises(ValueError, match="extra"):
        CameraOptions.model_validate({"colour": {}})


def test_non_egl_platform_is_refused_with_what_to_do():
    code = ("from sim.render import import_pyrender\n"
            "from sim.errors import RenderError\n"
            "try:\n    import_pyrender()\nexcept RenderError as e:\n    print('ERR', e)\n")
    env = {"PYOPENGL_PLATFORM": "osmesa", "PATH": "/usr/bin:/bin"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         cwd=str(__import__("pathlib").Path(__file__).parents[2]), check=True)
    assert "ERR" in out.stdout and "EGL" in out.stdout and "unset" in out.stdout


def test_missing_egl_names_the_packages(monkeypatch):
    import importlib

    real = importlib.import_module

    def broken(name, *a, **k):
        if name == "pyrender":
            raise ImportError("Unable to load EGL library")
        return real(name, *a, **k)

    monkeypatch.setattr(importlib, "import_module", broken)
    with pytest.raises(RenderError, match="libegl1"):
        import_pyrender()


def test_fine_texture_detail_restores_the_albedo_texture_over_coarse_texels():
    from dataclasses import dataclass as _dc

    from sim.radiosity import texture_mean
    from sim.render import Visibility, detail_textures

    @_dc
    class Grid:
        rows: int
        cols: int

    rng = np.random.default_rng(0)
    fine = (0.7 + 0.6 * rng.random((40, 80))).astype(np.float32)  # 2.5 cm texels on 2 x 1 m
    wall = Rect("w", "wall", [0, 0, 0], [1, 0, 0], [0, 0, 1], (2.0, 1.0), [0.5, 0.4, 0.3],
                texture=fine)
    grid = Grid(5, 10)  # the transport's 20 cm texels
    irradiance = 3.0
    coarse = (wall.albedo * texture_mean(wall, grid.rows, grid.cols) * irradiance / np.pi)
    detail = detail_textures([wall], {"w": grid})
    # every fine texel centre, away from the clamped border
    a = (np.arange(80) + 0.5) * 2.0 / 80
    b = 1.0 - (np.arange(40) + 0.5) * 1.0 / 40
    A, B = np.meshgrid(a, b)
    inner = (A > 0.1) & (A < 1.9) & (B > 0.1) & (B < 0.9)
    vis = Visibility(np.zeros(A.shape, np.int32), np.ones(A.shape, np.float32),
                     A.astype(np.float32), B.astype(np.float32), np.zeros(A.shape, np.int32))
    with_detail = compose_radiance(vis, RadianceAtlas([wall], {"w": coarse}, detail), None)
    want = wall.albedo * fine[..., None] * irradiance / np.pi
    np.testing.assert_allclose(with_detail[inner], want[inner], rtol=1e-4)
    # without detail the coarse texels blur it; the detail has mean ~1 (the signal's scale)
    plain = compose_radiance(vis, RadianceAtlas([wall], {"w": coarse}), None)
    assert np.abs(plain[inner] - want[inner]).max() > 0.05 * want.max()
    assert detail[0][0].mean() == pytest.approx(1.0, abs=0.02)


def _detailed_wall(seed: int, fine_shape: tuple[int, int], size: tuple[float, float],
                   grid_shape: tuple[int, int]):
    """A wall with a fine random colour texture over the transport's coarser texels (lit by
    a uniform irradiance of 3 W/m^2): (wall, its atlas with detail, the smooth scale
    albedo x H / pi (3,), the fine texture (rows, cols, 3))."""
    from dataclasses import dataclass as _dc

    from sim.radiosity import texture_mean
    from sim.render import detail_textures

    @_dc
    class Grid:
        rows: int
        cols: int

    rng = np.random.default_rng(seed)
    fine = (0.5 + rng.random(fine_shape + (3,))).astype(np.float32)
    wall = Rect("w", "wall", [0, 0, 0], [1, 0, 0], [0, 0, 1], size, [0.5, 0.4, 0.3],
                texture=fine)
    grid = Grid(*grid_shape)
    coarse = wall.albedo * texture_mean(wall, grid.rows, grid.cols) * 3.0 / np.pi
    atlas = RadianceAtlas([wall], {"w": coarse}, detail_textures([wall], {"w": grid}))
    return wall, atlas, wall.albedo * 3.0 / np.pi, fine


def _wall_points(a: np.ndarray, b: np.ndarray, k: int = 0):
    from sim.render import Visibility

    A, B = np.meshgrid(a, b)
    return A, B, Visibility(np.full(A.shape, k, np.int32), np.ones(A.shape, np.float32),
                            A.astype(np.float32), B.astype(np.float32),
                            np.zeros(A.shape, np.int32))


def test_baked_luminance_is_the_grey_composition_at_texel_centres_and_close_between():
    _, atlas, scale, fine = _detailed_wall(2, (40, 80), (2.0, 1.0), (5, 10))
    lum = np.array([0.2126, 0.7152, 0.0722])
    # at every fine texel centre (footprint level 0), away from the clamped border: exact
    A, B, vis = _wall_points((np.arange(80) + 0.5) * 2.0 / 80, 1.0 - (np.arange(40) + 0.5) / 40)
    inner = (A > 0.1) & (A < 1.9) & (B > 0.1) & (B < 0.9)
    got = compose_luminance(vis, atlas)[..., 0]
    want = (scale * fine) @ lum
    np.testing.assert_allclose(got[inner], want[inner], rtol=1e-4)
    np.testing.assert_allclose(got, compose_radiance(vis, atlas, None, grey=True)[..., 0],
                               rtol=1e-4)
    # between the centres the two interpolate different fields (the product's, the factors'):
    # close, but not the same
    _, _, vis = _wall_points(np.linspace(0.11, 1.89, 97), np.linspace(0.11, 0.89, 53))
    got = compose_luminance(vis, atlas)[..., 0]
    ref = compose_radiance(vis, atlas, None, grey=True)[..., 0]
    rel = np.abs(got - ref) / ref
    assert rel.mean() < 0.01 and rel.max() < 0.05 and rel.max() > 0
    # pixels that miss every rect show the background's luminance; the person has no place
    # in an empty room
    _, _, sky = _wall_points(np.array([0.5, 1.0]), np.array([0.5]), k=-1)
    np.testing.assert_allclose(compose_luminance(sky, atlas, np.array([1.0, 2.0, 4.0])),
                               1.0 * 0.2126 + 2.0 * 0.7152 + 4.0 * 0.0722, rtol=1e-6)
    _, _, person = _wall_points(np.array([0.5]), np.array([0.5]), k=1)
    with pytest.raises(ValueError, match="person"):
        compose_luminance(person, atlas)


def test_baked_luminance_keeps_the_footprint_filtering():
    """A distant wall (8 fine texels per pixel) through the baked luminance: the same area
    means as the grey composition reads, not a point sample's full contrast."""
    _, atlas, scale, fine = _detailed_wall(3, (128, 256), (2.56, 1.28), (64, 128))
    A, B, vis = _wall_points(np.arange(0.32, 2.24, 0.08), np.arange(0.32, 0.96, 0.08))
    got = compose_luminance(vis, atlas)[..., 0]
    ref = compose_radiance(vis, atlas, None, grey=True)[..., 0]
    lum = (scale * fine) @ np.array([0.2126, 0.7152, 0.0722])
    point = lum[np.round((1.28 - B) / 0.01).astype(int), np.round(A / 0.01).astype(int)]
    assert np.sqrt(np.mean((got - ref) ** 2)) < 0.2 * np.sqrt(np.mean((point - ref) ** 2))


def test_texture_filtered_to_the_pixel_footprint_keeps_the_area_mean():
    """A camera pixel integrates the wall over its footprint: at 8 texels of a fine random
    texture per pixel (4 of the transport's), each pixel shows about the footprint's mean, as
    GL's trilinear filtering would -- a point sample would show the texture's full contrast
    (the aliasing that made a distant wall's brightness jump by ~5 % between viewpoints)."""
    from dataclasses import dataclass as _dc

    from sim.radiosity import texture_mean
    from sim.render import Visibility, detail_textures

    @_dc
    class Grid:
        rows: int
        cols: int

    rng = np.random.default_rng(1)
    fine = (0.5 + rng.random((128, 256))).astype(np.float32)  # 1 cm texels on 2.56 x 1.28 m
    wall = Rect("w", "wall", [0, 0, 0], [1, 0, 0], [0, 0, 1], (2.56, 1.28), [0.5, 0.5, 0.5],
                texture=fine)
    grid = Grid(64, 128)  # the transport's 2 cm texels
    irradiance = 3.0
    coarse = wall.albedo * texture_mean(wall, grid.rows, grid.cols) * irradiance / np.pi
    detail = detail_textures([wall], {"w": grid})
    step = 0.08  # pixel footprint: 8 fine texels
    a = np.arange(0.32, 2.24, step)
    b = np.arange(0.32, 0.96, step)
    A, B = np.meshgrid(a, b)
    vis = Visibility(np.zeros(A.shape, np.int32), np.ones(A.shape, np.float32),
                     A.astype(np.float32), B.astype(np.float32), np.zeros(A.shape, np.int32))
    img = compose_radiance(vis, RadianceAtlas([wall], {"w": coarse}, detail), None)[..., 0]
    scale = wall.albedo[0] * irradiance / np.pi
    # the footprint's mean: the 8 x 8 fine texels centred on each pixel's wall point
    cols = np.round(A / 0.01).astype(int)
    rows = np.round((1.28 - B) / 0.01).astype(int)
    box = np.array([[fine[r - 4:r + 4, c - 4:c + 4].mean() for r, c in zip(rr, cc)]
                    for rr, cc in zip(rows, cols)]) * scale
    point = fine[rows, cols] * scale
    filtered_err = np.sqrt(np.mean((img - box) ** 2))
    point_err = np.sqrt(np.mean((point - box) ** 2))
    assert filtered_err < 0.35 * point_err
    assert abs(img.mean() / box.mean() - 1) < 0.01  # the filter keeps the mean
