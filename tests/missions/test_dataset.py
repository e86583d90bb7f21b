"""``pathfinder dataset generate``: seeded episodes, crash + resume, Ray on loopback, bad input.

Everything runs the real simulator, plane front-end and HDF5 writer on a tiny scene (a 4 m
hall, 64 x 48 colour frames, a coarse light transport, 3 steps per episode).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from missions.cli.main import main
from missions.dataset import (
    DatasetGenerationError,
    GenerateOptions,
    episode_bytes,
    episode_seed,
    generate,
    load_base_scenario,
    scene_seed,
)

ROOT = Path(__file__).resolve().parents[2]
PYTHON = sys.executable

TINY_SCENARIO = """
name = "tiny"
duration = 4.0
[world]
camera_space = { lo = [0.0, 0.0, 0.0], hi = [4.0, 4.0, 2.6] }
hidden_space = { lo = [0.0, 4.15, 0.0], hi = [4.0, 7.15, 2.6] }
opening = { lo = 1.4, hi = 2.6, height = 2.1 }
[world.lights]
camera_grid = [1, 1]
hidden_grid = [1, 1]
[world.partitions]
count = [0, 0]
[world.furniture]
camera_count = [0, 0]
hidden_count = [0, 1]
[trajectory]
margin_m = 0.5
control_points = 3
[path]
min_walk_s = 4.0
[transport]
patch_size = 0.8
perturbation_patch_size = 1.0
relay_texel = 0.15
relay_sample = 0.3
relay_indirect = 0.5
other_texel = 0.5
map_size = 8
field_spacing = 0.5
"""

EPISODES = 3


@pytest.fixture(scope="module")
def config(tmp_path_factory) -> Path:
    """A generator config file (TOML) for the tiny scene: 3 steps, one room for 3 episodes."""
    d = tmp_path_factory.mktemp("dataset-config")
    (d / "tiny.toml").write_text(TINY_SCENARIO)
    cfg = d / "generate.toml"
    cfg.write_text(f'scenario = "{d / "tiny.toml"}"\nseed = 11\nsteps = 3\nwidth = 64\n'
                   'height = 48\nresolution_m = 0.08\nmin_plane_px = 8\n'
                   'episodes_per_scene = 3\nsignal_probes = 1\n'
                   '[motion]\nrandom = 1.0\nfast_yaw = 0.0\nsweep_x = 1.0\nsweep_y = 0.0\n')
    return cfg


@pytest.fixture(scope="module")
def options(config) -> GenerateOptions:
    from perception.config import load_config

    return load_config(config, GenerateOptions)


@pytest.fixture(scope="module")
def serial(options, tmp_path_factory) -> Path:
    """The reference: 3 episodes generated in this process."""
    out = tmp_path_factory.mktemp("serial")
    summary = generate(options, EPISODES, out, progress=False)
    assert summary["generated"] == EPISODES and summary["backend"] == "serial"
    return out


def checksums(root: Path) -> dict[int, str]:
    m = json.loads((root / "manifest.json").read_text())
    return {int(e["index"]): e["sha256"] for e in m["episodes"]}


def test_manifest_records_scenario_seed_code_version_and_checksums(serial, options):
    m = json.loads((serial / "manifest.json").read_text())
    assert m["scenario"] == "tiny" and m["seed"] == 11
    assert m["code_version"].startswith(("git:", "pkg:"))
    assert m["config"]["steps"] == 3 and m["config"]["planes"] == "oracle"
    assert len(m["config"]["scenario_sha256"]) == 64
    assert sorted(checksums(serial)) == list(range(EPISODES))
    from perception.nlos.data import verify_dataset

    verify_dataset(serial)  # every file matches its sha256


def test_episode_holds_kept_frames_ground_truth_and_differences(serial, options):
    base = load_base_scenario(options)
    every = round(options.step_s * base.camera.rate_hz)  # 10 frames of 20 Hz: 2 Hz steps
    hidden = base.world.hidden_space
    motions = set()
    checked = 0
    signals = []
    for i in range(EPISODES):
        with h5py.File(serial / f"episodes/ep-{i:06d}.h5", "r") as f:
            meta = json.loads(f.attrs["meta"])
            motions.add(meta["motion"])
            assert f.attrs["plane_source"] == "oracle"
            assert meta["frame_every"] == every and meta["pose_noise"] == "none"
            assert meta["episode_seed"] == episode_seed(options, i, meta["attempt"])
            assert meta["scene_seed"] == scene_seed(options, 0)  # one room for all three
            t = f["steps/t"][:]
            # step s is kept frame s+1 (frame 0 only seeds the differences)
            np.testing.assert_allclose(t, (np.arange(1, 4) * every) / base.camera.rate_hz)
            X = f["steps/person_position"][:]
            assert np.all((X[:, 0] > hidden.lo[0]) & (X[:, 0] < hidden.hi[0]))
            assert np.all((X[:, 1] > hidden.lo[1]) & (X[:, 1] < hidden.hi[1]))
            assert f["steps/plane_count"][:].max() <= options.max_planes
            np.testing.assert_allclose(f.attrs["room_center"],
                                       [(hidden.lo[0] + hidden.hi[0]) / 2,
                                        (hidden.lo[1] + hidden.hi[1]) / 2])
            # a wall kept at consecutive steps on an unchanged grid: diff = image(s) - image(s-1)
            g = f["planes"]
            step, pid, shape = g["step"][:], g["plane_id"][:], g["shape"][:]
            for a in range(len(step)):
                for b in range(len(step)):
                    if step[b] == step[a] + 1 and pid[b] == pid[a] and \
                            np.array_equal(shape[a], shape[b]) and np.array_equal(
                                g["world_from_plane"][a], g["world_from_plane"][b]):
                        r, c = shape[b]
                        v = g["valid"][b][:r, :c].astype(bool)
                        d = g["image"][b][:r, :c].astype(np.float32) - \
                            g["image"][a][:r, :c].astype(np.float32)
                        # float16 storage: agree to its rounding of the two images
                        np.testing.assert_allclose(g["diff"][b][:r, :c][v], d[v], atol=2e-3)
                        checked += 1
            signals.append(meta["signal_relative"])
    assert motions <= {"random", "sweep_x"}
    # the signal probe (signal_probes = 1) measured the person's change of the walls: small
    # but not nothing (None only where the probed step had no wall)
    assert any(v is not None for v in signals)
    assert all(v is None or 0 < v < 0.2 for v in signals), signals
    assert checked > 0


def test_any_episode_regenerates_identically_from_seed_and_index(serial, options):
    # episode 2 alone, in a fresh scene cache, gives the same file bytes
    entry, _ = _alone(options, 2)
    assert entry["sha256"] == checksums(serial)[2]
    # another data set seed changes the room and the episodes
    other = options.model_copy(update={"seed": 12})
    assert scene_seed(other, 0) != scene_seed(options, 0)
    assert episode_seed(other, 2) != episode_seed(options, 2)


def _alone(options, index):
    from missions import dataset as ds

    saved = ds._CACHE
    ds._CACHE = ds._SceneCache()
    try:
        return episode_bytes(options, index)
    finally:
        ds._CACHE = saved


def test_killed_run_resumes_to_the_uninterrupted_result(serial, config, tmp_path):
    out = tmp_path / "killed"
    cmd = [PYTHON, "-m", "missions.cli.main", "dataset", "generate", "--episodes",
           str(EPISODES), "--out", str(out), "--config", str(config), "--no-progress"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    first = out / "episodes" / "ep-000000.h5"
    deadline = time.monotonic() + 120
    while not first.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)  # a crash: no clean-up, no final manifest
    proc.wait()
    assert first.exists(), proc.stderr.read().decode()[-2000:]
    assert len(list(out.glob("episodes/ep-*.h5"))) < EPISODES  # really interrupted
    # resume with the same command: the missing episodes are made, the finished one kept
    assert main(cmd[3:]) == 0
    assert checksums(out) == checksums(serial)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def ray_head(monkeypatch):
    """A Ray head on 127.0.0.1 in its own process group (stopped by its group id after),
    with a token of its own that this test's driver presents (Ray's token authentication).
    Ray is in the ``dev`` extra the tests install: a missing Ray fails here, not skips."""
    import secrets

    import ray  # noqa: F401

    ray_bin = Path(PYTHON).with_name("ray")
    port = _free_port()
    temp = tempfile.mkdtemp(prefix="pfray", dir="/tmp")  # short: Unix socket path limits
    token = secrets.token_hex(32)
    monkeypatch.setenv("RAY_AUTH_TOKEN", token)
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "RAY_AUTH_TOKEN": token}
    proc = subprocess.Popen(
        [str(ray_bin), "start", "--head", "--block", "--node-ip-address=127.0.0.1",
         f"--port={port}", "--num-cpus=2", "--include-dashboard=false",
         "--disable-usage-stats", f"--temp-dir={temp}",
         f"--ray-client-server-port={_free_port()}", f"--min-worker-port={_free_port()}",
         "--max-worker-port=0"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    address = f"127.0.0.1:{port}"
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                break
        assert proc.poll() is None, "ray start exited"
        time.sleep(0.2)
    try:
        yield address
    finally:
        # SIGINT: `ray start --block` tears its node down on it in ~3 s (on SIGTERM it
        # keeps waiting, and the group took the full 30 s here before SIGKILL).
        os.killpg(proc.pid, signal.SIGINT)  # the group this fixture started, by its id
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        shutil.rmtree(temp, ignore_errors=True)


def test_ray_head_on_loopback_generates_the_serial_data_set(serial, options, ray_head,
                                                            tmp_path):
    import ray
    from ray._private import services

    out = tmp_path / "ray"
    summary = generate(options, EPISODES, out, ray_address=ray_head, progress=False)
    assert summary["backend"] == "ray" and summary["generated"] == EPISODES
    assert not ray.is_initialized()  # the driver let go of the cluster
    assert checksums(out) == checksums(serial)
    # Ray kept 127.0.0.1 (it swaps loopback for the machine's network address otherwise)
    assert services.resolve_ip_for_localhost("127.0.0.1") == "127.0.0.1"


@pytest.mark.parametrize("address, loopback", [
    ("127.0.0.1:6379", True), ("localhost:6379", True), ("ray://127.0.0.1:10001", True),
    ("[::1]:6379", True), ("10.0.0.5:6379", False), ("head.example:6379", False),
])
def test_a_ray_address_on_this_machines_loopback_is_recognised(address, loopback):
    from missions.dataset import _is_loopback

    assert _is_loopback(address) is loopback


@pytest.mark.parametrize("argv, message", [
    (["--episodes", "0"], "--episodes must be at least 1"),
    (["--episodes", "1", "--scenario", "no-such-scenario"], "no such scenario"),
    (["--episodes", "1", "--steps", "0"], "steps"),
])
def test_bad_arguments_exit_2_with_a_message(argv, message, tmp_path, capsys):
    code = main(["dataset", "generate", "--out", str(tmp_path / "x"), "--no-progress", *argv])
    assert code == 2
    assert message in capsys.readouterr().err


def test_resuming_with_other_options_is_refused(serial, options, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(serial, out)
    with pytest.raises(DatasetGenerationError, match="another generator config"):
        generate(options.model_copy(update={"steps": 4}), EPISODES, out, progress=False)
    with pytest.raises(DatasetGenerationError, match="seed"):
        generate(options.model_copy(update={"seed": 5}), EPISODES, out, progress=False)
    with pytest.raises(DatasetGenerationError, match="rectify_supersample"):
        generate(options.model_copy(update={"rectify_supersample": 2}), EPISODES, out,
                 progress=False)
    # a data set written before an option existed resumes with that option's default
    manifest = out / "manifest.json"
    doc = json.loads(manifest.read_text())
    del doc["config"]["rectify_supersample"]
    # ... except where older data sets were made otherwise: before wall registration existed
    # they were made without it, and a resume with it would mix the two
    del doc["config"]["register_walls"]
    manifest.write_text(json.dumps(doc))
    with pytest.raises(DatasetGenerationError, match="register_walls"):
        generate(options, EPISODES, out, progress=False)
    doc["config"]["register_walls"] = True
    manifest.write_text(json.dumps(doc))
    # a damaged episode file is detected and regenerated on resume
    victim = out / "episodes" / "ep-000001.h5"
    victim.write_bytes(victim.read_bytes()[:-100])
    summary = generate(options, EPISODES, out, progress=False)
    assert summary["generated"] == 1
    assert checksums(out) == checksums(serial)


def test_network_dataset_reads_the_generated_episodes(serial):
    import h5py

    from perception.nlos.data import NlosStepDataset, collate, normalisation_from
    from perception.nlos.options import preset

    opts = preset("tiny")
    ds = NlosStepDataset(serial, opts.net, planes_per_step=3)
    # one item per step with a plane, over all episodes (the files' documented layout)
    truth = {}
    for f in sorted((serial / "episodes").glob("ep-*.h5")):
        with h5py.File(f, "r") as h:
            index = int(f.stem.split("-")[1])
            truth[index] = (h["steps/plane_count"][:], h["steps/person_position"][:])
    assert len(ds) == sum(int((count > 0).sum()) for count, _ in truth.values()) > 0
    # each plane's target (u along the wall, n off it) is the person's floor point
    for i in range(len(ds)):
        episode, step, _ = ds.items[i]
        sample = ds[i]
        for plane, (u, n) in zip(ds.read_planes(i), sample.position):
            T = np.asarray(plane.world_from_plane)
            floor = T[:3, 3] + u * T[:3, 0] + n * T[:3, 2]
            np.testing.assert_allclose(floor[:2], truth[episode][1][step][:2], atol=1e-4)
    norm = normalisation_from(ds)
    batch = collate([ds[i] for i in range(len(ds))], norm, 256)
    assert batch.num_steps == len(ds)
    np.testing.assert_allclose(norm.decode_position(batch.position.numpy()),
                               np.concatenate([ds[i].position for i in range(len(ds))]),
                               atol=1e-4)
    ds.close()


def _children(pid: int) -> set[int]:
    """Live processes whose parent is ``pid`` (from /proc)."""
    kids = set()
    for status in Path("/proc").glob("[0-9]*/status"):
        try:
            fields = dict(line.split(":\t", 1) for line in status.read_text().splitlines()
                          if ":\t" in line)
        except OSError:
            continue
        if fields.get("PPid", "").strip() == str(pid) and \
                not fields.get("State", "").startswith("Z"):
            kids.add(int(status.parent.name))
    return kids


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text().split("State:\t", 1)[1][0]
    except (OSError, IndexError):
        return False
    return state != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_pool_workers_die_with_a_killed_generator(config, tmp_path):
    # one scene group of 40 episodes: a worker alone would render for a minute after the kill
    long_group = tmp_path / "long.toml"
    long_group.write_text(config.read_text().replace("episodes_per_scene = 3",
                                                     "episodes_per_scene = 40"))
    out = tmp_path / "orphans"
    cmd = [PYTHON, "-m", "missions.cli.main", "dataset", "generate", "--episodes", "40",
           "--out", str(out), "--config", str(long_group), "--no-progress",
           "--backend", "pool", "--workers", "2"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    kids: set[int] = set()
    while time.monotonic() < deadline and proc.poll() is None and not kids:
        kids = _children(proc.pid)
        time.sleep(0.05)
    time.sleep(3.0)  # the worker is rendering by now
    assert proc.poll() is None and kids, proc.stderr.read().decode()[-2000:]
    kids |= _children(proc.pid)
    proc.send_signal(signal.SIGKILL)  # no clean-up runs in the parent
    proc.wait()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(_alive(k) for k in kids):
        time.sleep(0.1)
    left = [k for k in kids if _alive(k)]
    for k in left:
        os.kill(k, signal.SIGKILL)
    assert not left, f"pool processes outlived the generator: {left}"


def test_a_ray_cluster_that_is_not_there_leaves_no_data_set(config, tmp_path, capsys):
    import ray

    new, empty = tmp_path / "new", tmp_path / "empty"
    empty.mkdir()
    for out in (new, empty):
        code = main(["dataset", "generate", "--out", str(out), "--episodes", "1", "--ray",
                     "garbage", "--config", str(config), "--no-progress"])
        assert code == 2
        assert "cannot connect to the Ray cluster at garbage" in capsys.readouterr().err
    assert not new.exists() and list(empty.iterdir()) == []  # no manifest of 0 episodes
    assert not ray.is_initialized()


def test_an_output_that_is_no_data_set_directory_is_refused(config, tmp_path, capsys):
    afile, other = tmp_path / "afile", tmp_path / "other"
    afile.write_text("x\n")
    other.mkdir()
    (other / "notes.txt").write_text("mine\n")
    for out, why in ((afile, "exists and is not a directory"),
                     (afile / "sub", f"cannot be created, {afile} is not a directory"),
                     (other, "is not empty and holds no data set (no manifest.json)")):
        code = main(["dataset", "generate", "--out", str(out), "--episodes", "1",
                     "--config", str(config), "--no-progress"])
        assert code == 2
        err = capsys.readouterr().err
        assert f"--out {out}: {why}" in err and "Traceback" not in err
    assert afile.read_text() == "x\n" and [p.name for p in other.iterdir()] == ["notes.txt"]


def test_info_names_a_missing_damaged_or_foreign_episode_file(serial, tmp_path, capsys):
    assert main(["dataset", "info", str(serial)]) == 0
    assert json.loads(capsys.readouterr().out)["episodes"] == EPISODES
    victim = Path("episodes") / "ep-000001.h5"
    damage = {"missing": lambda p: p.unlink(),
              "truncated": lambda p: p.write_bytes(p.read_bytes()[:1000]),
              "text": lambda p: p.write_text("not HDF5\n")}
    for name, spoil in damage.items():
        out = tmp_path / name
        shutil.copytree(serial, out)
        spoil(out / victim)
        assert main(["dataset", "info", str(out)]) == 2
        err = capsys.readouterr().err
        assert str(out / victim) in err and "Traceback" not in err
        assert ("listed in the manifest but missing" if name == "missing" else
                "checksum mismatch") in err
        # without the checksums, reading the file fails: named too
        assert main(["dataset", "info", "--no-verify", str(out)]) == 2
        err = capsys.readouterr().err
        assert f"{out / victim}: not a readable episode file" in err and "Traceback" not in err
    # a complete HDF5 file that is not the one the manifest lists
    out = tmp_path / "swapped"
    shutil.copytree(serial, out)
    shutil.copy(out / "episodes" / "ep-000000.h5", out / victim)
    assert main(["dataset", "info", str(out)]) == 2
    assert f"{out / victim}: checksum mismatch" in capsys.readouterr().err
