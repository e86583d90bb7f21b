"""``pathfinder sim render|export``, ``pathfinder demo`` and ``pathfinder bench sim``."""

import csv
import json

import cv2
import numpy as np
import pytest

from missions.cli.main import main

SCENARIO = """
name = "cli-small"
seed = 2
duration = 1.0

[world]
camera_space = { lo = [0.0, 0.0, 0.0], hi = [4.0, 4.0, 2.6] }
hidden_space = { lo = [0.0, 4.15, 0.0], hi = [4.0, 7.15, 2.6] }
opening = { lo = 1.4, hi = 2.6, height = 2.1 }
door_leaf = "none"
fixed_partitions = [{ lo = [0.9, 1.8, 0.0], hi = [3.1, 1.9, 2.2], texture = "bricks" }]

[world.lights]
camera_grid = [1, 1]
hidden_grid = [1, 1]

[world.partitions]
count = [0, 0]

[world.furniture]
camera_count = [0, 0]
hidden_count = [0, 0]

[trajectory]
pattern = "static"
origin = [2.0, 3.0, 1.4]

[camera]
rate_hz = 10.0
color = { width = 64, height = 48 }
stereo = { width = 80, height = 60 }

[transport]
patch_size = 0.8
relay_texel = 0.1
relay_sample = 0.2
relay_indirect = 0.5
map_size = 8
"""


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    path = tmp_path_factory.mktemp("scn") / "small.toml"
    path.write_text(SCENARIO)
    return path


@pytest.fixture(scope="module")
def rendered(scenario, tmp_path_factory):
    out = tmp_path_factory.mktemp("render") / "run"
    assert main(["sim", "render", "--scenario", str(scenario), "--frames", "3",
                 "--out", str(out)]) == 0
    return out, json.loads((out / "truth.json").read_text())


def test_render_writes_frames_and_ground_truth(rendered):
    out, truth = rendered
    assert len(truth["frames"]) == 3
    for sub in ("color", "depth", "planes", "left", "right"):
        assert sorted(p.name for p in (out / sub).iterdir()) == [
            "000000.png", "000001.png", "000002.png"]
    color = cv2.imread(str(out / "color" / "000001.png"), cv2.IMREAD_UNCHANGED)
    left = cv2.imread(str(out / "left" / "000001.png"), cv2.IMREAD_UNCHANGED)
    assert color.shape == (48, 64, 3) and color.dtype == np.uint8
    assert left.shape == (60, 80) and left.dtype == np.uint8
    f = truth["frames"][1]
    assert f["t"] == pytest.approx(0.1) and len(f["person_position"]) == 2
    assert len(f["person_velocity"]) == 2 and np.array(f["world_from_color"]).shape == (4, 4)
    st = truth["static"]
    assert st["color"]["intrinsics"]["width"] == 64 and st["stereo"]["baseline_m"] == 0.05
    assert st["color"]["sensor"]["encoding"] == "srgb"
    # IMU: 200 Hz from t = 0 (the clock's start) to the last frame at 0.2 s, no gaps
    with open(out / "imu.csv") as fh:
        t = np.array([float(r["t"]) for r in csv.DictReader(fh)])
    np.testing.assert_allclose(t, np.arange(41) / 200.0, atol=1e-9)


def test_depth_and_plane_images_agree_with_the_plane_parameters(rendered):
    out, truth = rendered
    st, f = truth["static"], truth["frames"][2]
    K = st["color"]["intrinsics"]
    depth = cv2.imread(str(out / "depth" / "000002.png"), cv2.IMREAD_UNCHANGED) / 1000.0
    pid = cv2.imread(str(out / "planes" / "000002.png"), cv2.IMREAD_UNCHANGED).astype(int) - 1
    assert set(np.unique(pid[pid >= 0])) == set(f["visible_planes"])
    v, u = np.mgrid[0:K["height"], 0:K["width"]]
    rays = np.stack([(u - K["cx"]) / K["fx"], (v - K["cy"]) / K["fy"], np.ones(u.shape)], -1)
    T = np.array(f["world_from_color"])
    p = (rays * depth[..., None]) @ T[:3, :3].T + T[:3, 3]
    for plane in f["visible_planes"]:
        pl = st["planes"][str(plane)]
        m = pid == plane
        # millimetre depth: points lie on their plane n.x = d to within ~mm / cos
        assert np.median(np.abs(p[m] @ np.array(pl["normal"]) - pl["offset"])) < 2e-3


def test_export_writes_the_path_tracer_scene(scenario, tmp_path):
    out = tmp_path / "exp"
    assert main(["sim", "export", "--scenario", str(scenario), "--time", "0.5",
                 "--width", "32", "--height", "24", "--out", str(out)]) == 0
    doc = json.loads((out / "scene.json").read_text())
    assert doc["camera"]["width"] == 32 and doc["camera"]["convention"] == "opencv"
    assert len(doc["person"]) == 15 and doc["lights"]
    for o in doc["objects"] + doc["lights"]:
        assert (out / o["mesh"]).stat().st_size > 0
    assert np.load(out / "radiance_with_person.npy").shape == (24, 32, 3)


@pytest.mark.parametrize("argv, message", [
    (["sim", "render", "--frames", "30"], "duration"),
    (["sim", "render", "--frames", "0"], "--frames"),
    (["sim", "export", "--time", "5"], "--time"),
    (["sim", "render", "--frames", "1", "--t0", "nan"], "--t0 must be a finite number"),
])
def test_user_errors_exit_2_and_write_nothing(scenario, tmp_path, capsys, argv, message):
    out = tmp_path / "never"
    argv = argv[:2] + ["--scenario", str(scenario), "--out", str(out)] + argv[2:]
    assert main(argv) == 2
    assert message in capsys.readouterr().err
    assert not out.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("argv, message", [
    (["sim", "crb", "--t0", "nan", "--frames", "1"], "--t0 must be a finite number"),
    (["sim", "crb", "--step-s", "nan", "--frames", "2"], "--step-s must be a finite number"),
    (["demo", "--camera", "0", "2", "1.5", "nan"], "--camera X Y Z YAW_DEG must be finite"),
    (["demo", "--distance", "nan"], "--distance must be a finite number"),
])
def test_nan_arguments_exit_2_naming_the_option(scenario, tmp_path, capsys, argv, message):
    out = tmp_path / "never"
    if argv[0] == "demo":
        argv = [*argv, "--out", str(out)]
    assert main([*argv, "--scenario", str(scenario)]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("argv", [
    ["sim", "render", "--frames", "1"], ["demo"], ["bench", "sim", "--frames", "1"]])
def test_a_binary_scenario_file_is_named(tmp_path, capsys, argv):
    bad = tmp_path / "bin.toml"
    bad.write_bytes(b"\xff\xfe\x00\x81 binary")
    out = [] if argv[0] == "bench" else ["--out", str(tmp_path / "o")]
    assert main([*argv, "--scenario", str(bad), *out]) == 2
    assert f"{bad}: not a UTF-8 text file" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_bad_scenario_field_names_file_and_field(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[camera]\ncolor = { width = -3 }\n')
    assert main(["sim", "render", "--scenario", str(bad), "--frames", "1",
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "camera.color.width" in err
    assert not (tmp_path / "o").exists()


def test_bench_sim_prints_the_figures(scenario, capsys):
    assert main(["bench", "sim", "--json", "--scenario", str(scenario), "--frames", "4",
                 "--warmup", "1", "--width", "48", "--height", "32"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["width"] == 48 and result["height"] == 32
    assert result["frames_per_s"] > 0 and result["cpu_s_per_frame"] > 0
    assert 0 < result["nlos_signal_relative"] < 0.2
    # No flight space: relay walls only in the hall, as in round 1.
    assert result["hidden_relay_pixels_per_frame"] == 0
    assert result["nlos_signal_relative_camera"] == result["nlos_signal_relative"]


def test_bench_sim_splits_the_signal_and_takes_a_pose_and_a_standing_person(tmp_path,
                                                                              capsys):
    # A wider hidden room behind an opening at its east end, and a flight space in the
    # hall's west part: the person walks out of its sight in the room's west part.
    text = (SCENARIO.replace("hi = [4.0, 7.15, 2.6] }", "hi = [7.0, 7.15, 2.6] }")
            .replace("opening = { lo = 1.4, hi = 2.6, height = 2.1 }",
                     "opening = { lo = 3.0, hi = 4.0, height = 2.1 }\n"
                     "flight_space = { lo = [0.5, 0.5, 0.5], hi = [3.0, 2.6, 2.0] }")
            .replace("fixed_partitions = [", "# fixed_partitions = ["))
    path = tmp_path / "flight.toml"
    path.write_text(text)
    argv = ["bench", "sim", "--json", "--scenario", str(path), "--frames", "2", "--warmup",
            "0", "--width", "48", "--height", "32", "--camera", "3.0", "2.5", "1.4", "90"]
    assert main(argv + ["--person-at", "3.5", "5.6"]) == 0
    seen = json.loads(capsys.readouterr().out)
    assert seen["person_pixels"] > 0  # in line with the opening
    # The hidden room's walls seen through the opening are relay walls too.
    assert seen["hidden_relay_pixels_per_frame"] > 0 and seen["camera_relay_pixels_per_frame"] > 0
    assert main(argv + ["--person-at", "1.2", "5.6", "45"]) == 0
    hid = json.loads(capsys.readouterr().out)
    assert hid["person_pixels"] == 0
    assert 0 < hid["nlos_signal_relative_camera"] < hid["nlos_signal_relative_hidden"] < 0.2
    total = hid["relay_pixels_per_frame"]
    assert total == hid["hidden_relay_pixels_per_frame"] + hid["camera_relay_pixels_per_frame"]
    assert main(argv + ["--person-at", "2.0", "2.0"]) == 2
    assert "not inside the hidden space" in capsys.readouterr().err


def test_demo_writes_images_plan_and_summary(scenario, tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--scenario", str(scenario), "--frames", "2", "--out", str(out)]) == 0
    names = {p.name for p in out.iterdir()}
    assert {"frames", "difference", "montage.png", "floorplan.png", "summary.json",
            "summary.md"} <= names
    s = json.loads((out / "summary.json").read_text())
    assert len(s["frames"]) == 2 and s["camera"]["relay_wall"].startswith(("facade", "camera"))
    assert all(f["person_pixels"] == 0 for f in s["frames"])  # the person stays hidden
    assert s["nlos_signal_relative_max"] > 0
    img = cv2.imread(str(out / "frames" / "frame_000.png"))
    assert img.shape[:2] == (48, 64)
    assert "NLOS signal" in (out / "summary.md").read_text()
