"""The evaluation on the real simulator: data sets with frames, rebuilt rigs, the CRB column
and ``pathfinder sim crb`` -- all on a tiny scene (4 m hall, 64 x 48 frames, coarse transport)."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import h5py
import numpy as np
import pytest

from missions.cli.main import main
from missions.dataset import GenerateOptions, render_episode
from missions.evaluate.framegen import generate_with_frames, render_with_frames
from missions.evaluate.rigs import EpisodeRebuildError, RigBuilder, check_truth
from perception.nlos.data import read_manifest

TINY = re.search(r'TINY_SCENARIO = """(.*?)"""',
                 (Path(__file__).resolve().parents[1] / "test_dataset.py").read_text(),
                 re.DOTALL).group(1)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiny-sim")
    (d / "tiny.toml").write_text(TINY)
    opts = GenerateOptions(scenario=str(d / "tiny.toml"), seed=11, steps=3, width=64, height=48,
                           resolution_m=0.08, min_plane_px=8, episodes_per_scene=2,
                           signal_probes=0)
    generate_with_frames(opts, 2, d / "data", (16, 16), progress=False)
    return {"dir": d, "opts": opts, "data": d / "data"}


@pytest.mark.parametrize("flags, needle", [
    (["--episodes", "0"], "--episodes must be at least 1, got 0"),
    (["--max-planes", "0"], "--max-planes: Input should be greater than or equal to 1"),
    (["--seed", "-1"], "--seed: Input should be greater than or equal to 0"),
    (["--episodes-per-scene", "0"], "--episodes-per-scene: Input should be greater than"),
])
def test_frames_command_bad_options_exit_2_and_write_nothing(tiny, tmp_path, capsys, flags,
                                                             needle):
    out = tmp_path / "frames"
    assert main(["train-baseline", "frames", "--like", str(tiny["data"]), "--out", str(out),
                 "--no-progress", *flags]) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not out.exists()


def test_frames_command_names_a_like_data_set_without_episodes(tiny, tmp_path, capsys):
    empty = tmp_path / "noeps"
    empty.mkdir()
    manifest = json.loads((tiny["data"] / "manifest.json").read_text())
    (empty / "manifest.json").write_text(json.dumps({**manifest, "episodes": []}))
    out = tmp_path / "frames"
    assert main(["train-baseline", "frames", "--like", str(empty), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"--like {empty}: the data set has no episodes" in err and "--episodes must" not in err
    assert not out.exists()


def test_frames_come_with_the_generators_own_planes(tiny):
    mine = render_with_frames(tiny["opts"], 1, (16, 16))
    theirs = render_episode(tiny["opts"], 1)
    assert len(mine.steps) == len(theirs.steps) == 3
    for a, b in zip(mine.steps, theirs.steps):
        assert a.t == b.t and np.array_equal(a.person_position, b.person_position)
        assert [p.plane_id for p in a.planes] == [p.plane_id for p in b.planes]
        for p, q in zip(a.planes, b.planes):
            assert np.array_equal(p.image, q.image) and np.array_equal(p.diff, q.diff)
        assert a.frame.shape == (16, 16, 3) and a.frame.dtype == np.float16
        assert 0.0 <= float(a.frame.min()) and float(a.frame.max()) <= 1.0
    with h5py.File(tiny["data"] / "episodes" / "ep-000001.h5", "r") as f:
        assert np.array_equal(f["steps/frame"][:], np.stack([s.frame for s in mine.steps]))
    assert read_manifest(tiny["data"])["config"]["frames"] == [16, 16]


def test_rebuilt_rig_walks_the_stored_trajectory(tiny):
    m = read_manifest(tiny["data"])
    builder = RigBuilder(m["config"])
    with h5py.File(tiny["data"] / "episodes" / "ep-000000.h5", "r") as f:
        meta = json.loads(f.attrs["meta"])
        t, X = f["steps/t"][:], f["steps/person_position"][:]
        cam = f["steps/world_from_camera"][:]
    rig = builder.rig(0, meta)
    check_truth(rig, t, X, 0, cam)
    assert np.allclose(rig.camera_poses(float(t[1]))["color"], cam[1], atol=1e-9)
    with pytest.raises(EpisodeRebuildError, match="off the stored trajectory"):
        check_truth(rig, t, X + np.array([0.5, 0.0, 0.0]), 0)
    with pytest.raises(EpisodeRebuildError, match="camera"):
        check_truth(rig, t, X, 0, cam + 0.01)
    # the manifest carries the resolved scenario: the file may change afterwards
    (tiny["dir"] / "tiny.toml").write_text(TINY.replace("duration = 4.0", "duration = 5.0"))
    try:
        check_truth(RigBuilder(m["config"]).rig(0, meta), t, X, 0, cam)
    finally:
        (tiny["dir"] / "tiny.toml").write_text(TINY)
    with pytest.raises(EpisodeRebuildError, match="not written by missions.dataset"):
        RigBuilder({"generator": "elsewhere"})


def test_eval_reports_the_crb_beside_the_rmse(tiny, trained, tmp_path):
    out = tmp_path / "out"
    assert main(["eval", "--data", str(tiny["data"]), "--checkpoint", str(trained["ckpt"]),
                 "--baseline-dir", str(trained["weights"]), "--crb-frames", "2",
                 "--crb-resolution", "32x24", "--max-planes", "2", "--out", str(out),
                 "--json", "--no-progress"]) == 0
    doc = json.loads((out / "results.json").read_text())
    crb = doc["crb_x_mm"]
    assert crb["n"] == 2 and crb["mean"] > 0
    per = [v for v in doc["crb"]["per_trial_mm"].values()]
    assert len(per) == 2 and crb["mean"] == pytest.approx(np.mean(per))
    # the Bayesian bound with the room prior is tighter than the frame-wise bound
    assert doc["bcrb_x_mm"]["mean"] < crb["mean"]
    # velocity: the frames after a trial's first step have a pair; the room's velocity prior
    # bounds the Bayesian bound from above (a pair can only add information)
    v, bv = doc["crb_v_mm_s"], doc["bcrb_v_mm_s"]
    assert v["n"] == 2 and bv["n"] == 2 and bv["mean"] < v["mean"]
    prior_rms = 1000 * math.hypot(*doc["crb"]["velocity_prior_std_m_s"])
    assert bv["mean"] <= prior_rms * (1 + 1e-9)
    assert "velocity_bcrb_over_standing_still" in doc["targets"]
    assert doc["targets"]["ours_over_crb"] == pytest.approx(
        doc["methods"]["ours"]["rmse_x_mm"]["mean"] / crb["mean"])
    # the full-frame baseline ran on the rendered frames
    assert doc["methods"]["he2022"]["rmse_x_mm"]["n"] == 2


def test_crb_command(tiny, capsys):
    scen = str(tiny["dir"] / "tiny.toml")
    assert main(["sim", "crb", "--scenario", scen, "--frames", "2", "--step-s", "1.0",
                 "--resolution", "32x24", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    frames = doc["frames"]
    assert [f["t"] for f in frames] == [0.0, 1.0]
    for f in frames:
        F = np.array(f["fim"])
        assert np.allclose(F, F.T) and f["pixels"] > 0
        assert f["crb_mm"] == pytest.approx(1000 * math.sqrt(np.trace(np.linalg.inv(F))))
    rms = math.sqrt(np.mean([f["crb_mm"] ** 2 for f in frames]))
    assert doc["trial"]["crb_mm"] == pytest.approx(rms)
    # the two-frame velocity bound: the two position bounds in quadrature over the 1 s step
    assert doc["trial"]["velocity_crb_mm_s"] == pytest.approx(
        math.hypot(frames[0]["crb_mm"], frames[1]["crb_mm"]) / 1.0)
    assert doc["trial"]["static_crb_mm"] < min(f["crb_mm"] for f in frames)
    assert main(["sim", "crb", "--scenario", scen, "--frames", "1", "--resolution", "32x24"]) == 0
    assert "trial: CRB" in capsys.readouterr().out
    assert main(["sim", "crb", "--scenario", scen, "--frames", "0"]) == 2
    assert "--frames must be at least 1" in capsys.readouterr().err
    assert main(["sim", "crb", "--scenario", scen, "--frames", "100"]) == 2
    assert "field 'duration'" in capsys.readouterr().err
    assert main(["sim", "crb", "--scenario", scen, "--frames", "2", "--resolution", "wide"]) == 2
    assert "--resolution" in capsys.readouterr().err


def test_the_bound_at_replayed_camera_poses_is_the_rigs_own(tiny):
    from missions.evaluate.crb import trial_bound
    from missions.evaluate.rigs import camera_error

    m = read_manifest(tiny["data"])
    with h5py.File(tiny["data"] / "episodes" / "ep-000001.h5", "r") as f:
        meta = json.loads(f.attrs["meta"])
        t, cam = f["steps/t"][:], f["steps/world_from_camera"][:]
    rig = RigBuilder(m["config"]).rig(1, meta)
    assert camera_error(rig, t, cam) < 1e-9
    assert camera_error(rig, t, cam + 0.01) == pytest.approx(0.01)
    times = [0.0, float(t[-1])]
    own = trial_bound(rig, 1, times, (32, 24))
    poses = [rig.camera_poses(x)["color"] for x in times]
    replayed = trial_bound(rig, 1, times, (32, 24), poses=poses)
    assert math.isfinite(own.crb_m) and replayed.crb_m == pytest.approx(own.crb_m, rel=1e-9)
    # another viewpoint is another bound: the poses are really used
    moved = [p.copy() for p in poses]
    for p in moved:
        p[:3, 3] += p[:3, :3] @ np.array([0.0, 0.0, -0.5])  # 0.5 m back along the view axis
    assert trial_bound(rig, 1, times, (32, 24), poses=moved).crb_m != pytest.approx(own.crb_m)
    with pytest.raises(ValueError, match="poses for"):
        trial_bound(rig, 1, times, (32, 24), poses=poses[:1])


def test_a_frame_rendered_at_the_stored_pose_reproduces_the_stored_frame(tiny):
    from missions.evaluate.rigs import MIN_FRAME_AGREEMENT, frame_agreement

    m = read_manifest(tiny["data"])
    with h5py.File(tiny["data"] / "episodes" / "ep-000000.h5", "r") as f:
        meta = json.loads(f.attrs["meta"])
        t, cam = f["steps/t"][:], f["steps/world_from_camera"][:]
        frames = f["steps/frame"][:].astype(np.float32)
    rig = RigBuilder(m["config"]).rig(0, meta)
    own = rig.camera_poses(float(t[1]))
    assert frame_agreement(rig, float(t[1]), cam[1], frames[1]) >= MIN_FRAME_AGREEMENT
    turned = cam[1].copy()
    c, s = np.cos(0.6), np.sin(0.6)
    turned[:3, :3] = turned[:3, :3] @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # yaw away
    assert frame_agreement(rig, float(t[1]), turned, frames[1]) < MIN_FRAME_AGREEMENT
    assert np.array_equal(rig.camera_poses(float(t[1]))["color"], own["color"])  # the rig's camera is restored


def test_the_velocity_bound_reuses_a_bound_frame_as_the_step_before(tiny, monkeypatch):
    from missions.evaluate import crb as crb_mod
    from sim.crb import velocity_bound_sq

    m = read_manifest(tiny["data"])
    with h5py.File(tiny["data"] / "episodes" / "ep-000001.h5", "r") as f:
        meta = json.loads(f.attrs["meta"])
        t = f["steps/t"][:]
    rig = RigBuilder(m["config"]).rig(1, meta)
    times = [float(t[0]), float(t[1])]
    calls = []
    frame = crb_mod._frame
    monkeypatch.setattr(crb_mod, "_frame", lambda *a: calls.append(a[1]) or frame(*a))
    b = crb_mod.trial_bound(rig, 1, times, (32, 24), prev=[None, (times[0], None)])
    # the metering frame at t = 0 and the two bound frames; the step before t1 is t0's
    assert calls == [0.0, *times]
    dt = times[1] - times[0]
    assert b.crb_v_mps == pytest.approx(math.sqrt(velocity_bound_sq(b.fims[1], b.fims[0], dt)))
