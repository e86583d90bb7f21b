"""The relay walls' error budget (missions/signal_budget.py) and ``pathfinder bench signal``, on
the tiny scene of the data-set tests."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from missions.bench.signal import Sample, _previous
from missions.cli.main import main
from missions.signal_budget import CellBudget, cell_means, ridge_probe, world_cells
from perception.planes.rectify import WallGrid

TINY = re.search(r'TINY_SCENARIO = """(.*?)"""',
                 (Path(__file__).resolve().parent / "test_dataset.py").read_text(),
                 re.DOTALL).group(1)


def test_cells_are_pieces_of_the_wall_whatever_the_grid():
    # the wall's brightness is its anchor cell's index: two grids of the same wall (one grown
    # by 3 columns to the left and 2 rows at the top) must give the same cell values
    def wall(grid: WallGrid) -> np.ndarray:
        rows, cols = grid.shape
        v = grid.r1 - 1 - np.arange(rows)
        u = grid.c0 + np.arange(cols)
        return (np.floor_divide(v, 4)[:, None] * 100 + np.floor_divide(u, 4)[None, :]
                ).astype(np.float32)

    small = WallGrid(c0=0, c1=16, r0=0, r1=12, res=0.05)
    big = WallGrid(c0=-3, c1=16, r0=0, r1=14, res=0.05)
    out = {}
    for g in (small, big):
        m, cv, cu = cell_means(wall(g), np.ones(g.shape, bool), g, 4, 1.0)
        assert np.array_equal(m, cv * 100.0 + cu)  # each cell is exactly one anchor cell
        out[g] = set(zip(cv.tolist(), cu.tolist()))
    assert out[small] <= out[big]
    # partial cells: the grown grid's extra columns -3..-1 cover 3/4 of cell -1
    _, _, cu = cell_means(wall(big), np.ones(big.shape, bool), big, 4, 0.7)
    assert -1 in cu.tolist()
    _, _, cu = cell_means(wall(big), np.ones(big.shape, bool), big, 4, 0.8)
    assert -1 not in cu.tolist()
    valid = np.ones(small.shape, bool)
    valid[:, :2] = False  # half of the first column of cells
    _, _, cu = cell_means(wall(small), valid, small, 4, 0.8)
    assert 0 not in cu.tolist() and 1 in cu.tolist()


def _budget(tmp_path: Path, pattern: str, steps: int = 6, supersample: int = 1) -> dict:
    from perception.planes.frontend import PlanesFrontend
    from perception.planes.options import DetectorOptions, PlanesOptions
    from perception.types import PoseEstimate
    from sim.rig import SimRig
    from sim.scenario import load_scenario

    (tmp_path / "tiny.toml").write_text(TINY.replace("[trajectory]\n",
                                                     f'[trajectory]\npattern = "{pattern}"\n'))
    sc = load_scenario(str(tmp_path / "tiny.toml"))
    d = sc.model_dump()
    d["camera"]["color"].update(width=64, height=48)
    rig = SimRig.from_scenario(sc.model_validate(d))
    col = rig.sensor_options.color
    fe = PlanesFrontend(rig.rig, PlanesOptions(
        detector=DetectorOptions(kind="oracle", depth_source="depth_image"),
        rectify={"resolution_m": 0.08, "supersample": supersample}, input_encoding=col.encoding, gamma=col.gamma,
        vignetting_exponent=col.vignetting_exponent))
    budget = CellBudget(cell_m=0.16, min_cover=0.5)
    budget.begin(fe)
    try:
        for k in range(steps):
            packet, truth = rig.packet(k * 5, stereo=False)
            pose = PoseEstimate(packet.t, truth.world_from_body, np.zeros(3), np.eye(6) * 1e-6)
            budget.add(rig.color_sensor, fe, fe.process(packet.color, None, pose), pose,
                       rig.view(packet.t, "color", with_person=True),
                       rig.view(packet.t, "color", with_person=False))
    finally:
        rig.close()
    budget.commit()
    return budget.summary()


def test_a_still_camera_sees_no_nuisance_but_the_sensor_noise(tmp_path):
    s = _budget(tmp_path, "static")
    assert s["cells"] > 0 and s["episodes"] == 1
    # the same noise-free empty room from the same pose: its change is nothing at all
    assert s["nuisance_rms"] < 1e-6
    # the noisy frames differ from the noise-free room by the sensor noise, the person moves
    assert s["sensor_rms"] > 1e-4 and s["signal_rms"] > 0
    assert s["snr_known_room"] == pytest.approx(s["signal_rms"] / s["sensor_rms"])


def test_a_moving_camera_resamples_the_walls(tmp_path):
    s = _budget(tmp_path, "sweep_x")
    assert s["cells"] > 0 and s["nuisance_rms"] > 1e-4


def test_the_budget_needs_begin_and_sane_cells():
    with pytest.raises(RuntimeError, match="before begin"):
        CellBudget().add(None, None, None, None, None, None)
    with pytest.raises(ValueError, match="cell_m"):
        CellBudget(cell_m=0.0)
    assert CellBudget().summary()["signal_rms"] is None  # no cells yet


def _tiny_config(tmp_path: Path) -> Path:
    """Generator options for 6 steps of the tiny scene at 64 x 48."""
    (tmp_path / "tiny.toml").write_text(TINY)
    cfg = tmp_path / "gen.toml"
    cfg.write_text(f'scenario = "{tmp_path / "tiny.toml"}"\nsteps = 6\nwidth = 64\n'
                   'height = 48\nresolution_m = 0.08\nmin_plane_px = 8\n')
    return cfg


def test_bench_signal(tmp_path, capsys):
    cfg = _tiny_config(tmp_path)
    assert main(["bench", "signal", "--json", "--config", str(cfg), "--episodes", "1",
                 "--cell-m", "0.16"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["episodes"] == 1 and len(doc["per_episode"]) == 1
    assert doc["per_episode"][0]["cells"] == doc["cells"] > 0
    assert doc["steps"] == 6 and doc["seed"] == 2000
    assert main(["bench", "signal", "--config", str(cfg), "--episodes", "0"]) == 2
    assert "--episodes must be at least 1" in capsys.readouterr().err
    assert main(["bench", "signal", "--config", str(cfg), "--episodes", "3", "--probe"]) == 2
    assert "--probe needs at least 5 episodes" in capsys.readouterr().err


def test_bench_signal_probe(tmp_path, capsys):
    cfg = _tiny_config(tmp_path)
    # 9 steps: the walls' backgrounds form by 2.5 s, so each episode probes 3-4 steps in a row
    assert main(["bench", "signal", "--json", "--config", str(cfg), "--episodes", "7",
                 "--steps", "9", "--cell-m", "0.16", "--probe"]) == 0
    probe = json.loads(capsys.readouterr().out)["probe"]
    assert 5 <= probe["episodes"] <= 7 and probe["samples"] > 5 and probe["cells"] > 0
    for key in ("known_room_rmse_m", "clean_causal_rmse_m", "pipeline_rmse_m", "mean_rmse_m",
                "known_room_velocity_rmse_m_s", "pipeline_velocity_rmse_m_s",
                "mean_velocity_rmse_m_s", "zero_velocity_rmse_m_s"):
        assert np.isfinite(probe[key]) and probe[key] > 0
    assert 0 < probe["velocity_samples"] < probe["samples"]  # an episode's first has none


def test_the_velocity_probe_pairs_a_step_with_its_episodes_step_before():
    def at(episode, t):
        return Sample(episode, t, {}, (0, 0), (0, 0))

    # episode 0: steps at 0, 0.5, 1.0, then a gap (2.0: no step before it); episode 1 at 1.5
    samples = [at(0, 1.0), at(1, 1.5), at(0, 0.0), at(0, 0.5), at(0, 2.0), at(1, 2.0)]
    assert _previous(samples) == [3, None, None, 2, None, 1]


def test_world_cells_are_the_same_piece_of_the_building_in_any_wall_frame():
    # a wall in the plane y = 6 (u along +x, v up, n = -y) whose brightness is a function of
    # the world cell; two wall frames of it whose origins differ by whole pixels (another
    # anchor, as in another episode) give the same cells with the same means
    res, cell = 0.05, 0.25

    def frame(x0: float, z0: float) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # columns u, v, n
        T[:3, 3] = [x0, 6.0, z0]
        return T

    def image(T: np.ndarray, rows: int = 30, cols: int = 40) -> np.ndarray:
        r, c = np.mgrid[:rows, :cols]
        x = T[0, 3] + (c + 0.5) * res
        z = T[2, 3] + (rows - r - 0.5) * res
        return (np.floor(x / cell) * 10 + np.floor(z / cell)).astype(np.float32)

    cells = []
    for T in (frame(1.0, 0.0), frame(1.5, 0.25)):
        img = image(T)
        cells.append(world_cells(img, np.ones(img.shape, bool), T, res, cell, 1.0))
    common = set(cells[0]) & set(cells[1])
    assert len(common) >= 12
    for k in common:
        normal, offset, iu, iz = k
        assert (normal, offset) == (1, 60)       # the y axis, at 6.0 m (in dm)
        assert cells[0][k] == cells[1][k] == iu * 10 + iz


def test_the_ridge_probe_reads_an_informative_feature_and_not_noise():
    rng = np.random.default_rng(0)
    groups = np.repeat(np.arange(20), 15)
    Y = rng.normal(0, 1.0, (300, 2))
    informative = np.c_[Y @ rng.normal(0, 1, (2, 8)), rng.normal(0, 1, (300, 4))]
    informative[:, :8] += rng.normal(0, 0.3, (300, 8))
    good = ridge_probe(informative, Y, groups)
    assert good["rmse"] < 0.3 * good["mean_rmse"]
    noise = ridge_probe(rng.normal(0, 1, (300, 12)), Y, groups)
    assert noise["rmse"] > 0.95 * noise["mean_rmse"]
    with pytest.raises(ValueError, match="at least 5 episodes"):
        ridge_probe(informative[:30], Y[:30], groups[:30])


def test_the_ridge_probe_solves_wide_features_in_dual_form_with_the_same_answer():
    # Zero columns leave a ridge solution unchanged, but turn 300 x 12 (primal) into
    # 300 x 512 (more features than training rows: the dual form).
    rng = np.random.default_rng(1)
    groups = np.repeat(np.arange(20), 15)
    Y = rng.normal(0, 1.0, (300, 2))
    X = Y @ rng.normal(0, 1, (2, 12)) + rng.normal(0, 0.5, (300, 12))
    narrow = ridge_probe(X, Y, groups)
    wide = ridge_probe(np.c_[X, np.zeros((300, 500))], Y, groups)
    for lam, rmse in narrow["by_lambda"].items():
        assert wide["by_lambda"][lam] == pytest.approx(rmse, rel=1e-6)
