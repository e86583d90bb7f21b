"""``pathfinder eval`` end to end on a tiny held-out synthetic data set, and its CLI errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from missions.cli.main import main
from missions.evaluate import schema

REQUIRED = ("ours", "ours_one_plane", "ours_no_velocity", "ours_no_optimisation",
            "ours_paper_fusion", "tancik2018", "he2022", "pacnet2023", "background_centroid")


@pytest.fixture(scope="module")
def result(trained, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval-out")
    code = main(["eval", "--data", str(trained["held"]), "--checkpoint", str(trained["ckpt"]),
                 "--checkpoint-no-velocity", str(trained["ckpt"]), "--baseline-dir",
                 str(trained["weights"]), "--out", str(out), "--json", "--max-planes", "4",
                 "--no-progress"])
    assert code == 0
    return json.loads((out / "results.json").read_text()), out


def test_json_follows_the_issue_schema(result):
    doc, _ = result
    schema.validate(doc)
    for name in REQUIRED:
        assert name in doc["methods"]
        m = doc["methods"][name]
        assert set(m) >= {"rmse_x_mm", "rmse_v_mm_s"}
    for name in ("ours", "ours_one_plane", "ours_no_velocity", "ours_no_optimisation",
                 "ours_paper_fusion", "he2022", "pacnet2023", "background_centroid"):
        stat = doc["methods"][name]["rmse_x_mm"]
        assert stat["n"] == 4 and stat["mean"] > 0 and stat["std"] >= 0
    # no weights were given for Tancik 2018: the entry says so instead of inventing figures
    t = doc["methods"]["tancik2018"]
    assert t["rmse_x_mm"] is None and "train-baseline tancik2018" in t["status"]
    assert doc["crb_x_mm"] is None and doc["crb"]["errors"]  # synthetic: no simulator to rebuild
    assert "trained without the velocity loss" in doc["methods"]["ours_no_velocity"]["label"]


def test_figures_are_consistent(result):
    doc, _ = result
    m = doc["methods"]
    # mean +- std over trials of the per-trial RMSEs
    per = np.array(m["ours"]["per_trial_rmse_x_mm"])
    assert m["ours"]["rmse_x_mm"]["mean"] == pytest.approx(per.mean(), abs=1e-3)
    assert m["ours"]["rmse_x_mm"]["std"] == pytest.approx(per.std(ddof=1), abs=1e-3)
    # the RMSE of a trial can never be below its mean ATE
    assert m["ours"]["rmse_x_mm"]["mean"] >= m["ours"]["ate_mm"]["mean"] - 1e-6
    # one plane fused is the planes study's k = 1; all planes (3 stored) is k >= 3
    assert doc["planes"]["1"]["rmse_x_mm"]["mean"] == pytest.approx(
        m["ours_one_plane"]["rmse_x_mm"]["mean"])
    assert doc["planes"]["4"]["rmse_x_mm"]["mean"] == pytest.approx(m["ours"]["rmse_x_mm"]["mean"])
    assert doc["planes"]["3"]["mean_planes_used"] == pytest.approx(3.0)
    # motion subsets partition the trials (the fixture cycles through the four)
    assert sum(v["trials"] for v in doc["motion"].values()) == 4
    assert doc["motion"]["sweep_x"]["trials"] == 1
    t = doc["targets"]
    assert t["best_baseline"] in schema.BASELINES
    assert t["best_baseline_over_ours"] == pytest.approx(
        t["best_baseline_rmse_x_mm"] / m["ours"]["rmse_x_mm"]["mean"])
    assert set(t["ablations"]) >= {"all_planes_better_than_one",
                                   "with_velocity_better_than_without",
                                   "fusion_better_than_averaging"}


def test_outputs_tables_and_plots(result):
    _, out = result
    md = (out / "tables.md").read_text()
    assert "| Baselines | PAC-Net (Wang et al. 2023) |" in md
    assert "All planes" in md and "w/o optimisation" in md and "CRB_x (mm)" in md
    assert "Translation (x)" in md and "| 4 |" in md
    for name in ("trajectories", "comparison", "ate_over_time", "ate_boxplot", "planes"):
        png = out / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_markdown_is_printed_without_json(trained, capsys):
    assert main(["eval", "--data", str(trained["held"]), "--checkpoint", str(trained["ckpt"]),
                 "--baseline-dir", str(trained["weights"]), "--max-episodes", "1",
                 "--max-planes", "2", "--crb-frames", "0", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert text.startswith("## Table 1") and "fusion without the velocity stream" in text


def test_cli_errors_exit_2_with_a_message(trained, tmp_path, capsys):
    base = ["eval", "--checkpoint", str(trained["ckpt"]), "--no-progress"]
    assert main([*base, "--data", str(tmp_path / "none")]) == 2
    assert "no such data set" in capsys.readouterr().err
    assert main([*base, "--data", str(trained["held"]), "--baseline", "bogus"]) == 2
    assert "NAME=CKPT" in capsys.readouterr().err
    assert main([*base, "--data", str(trained["held"]), "--baseline", "resnet=x.st"]) == 2
    assert "unknown baseline" in capsys.readouterr().err
    assert main([*base, "--data", str(trained["held"]), "--crb-resolution", "big"]) == 2
    assert "WxH" in capsys.readouterr().err
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"garbage")
    assert main(["eval", "--data", str(trained["held"]), "--checkpoint", str(bad)]) == 2
    assert "bad.safetensors" in capsys.readouterr().err
    assert main(["eval", "--data", str(trained["train"]), "--checkpoint", str(tmp_path / "x"),
                 "--max-planes", "0"]) == 2
    assert "--max-planes must be at least 1" in capsys.readouterr().err


def test_paths_the_user_gave_must_exist(trained, tmp_path, capsys):
    base = ["eval", "--data", str(trained["held"]), "--checkpoint", str(trained["ckpt"]),
            "--no-progress"]
    missing = tmp_path / "nonexist.safetensors"
    assert main([*base, "--baseline", f"he2022={missing}"]) == 2
    assert f"--baseline he2022={missing}: no such weights file" in capsys.readouterr().err
    assert main([*base, "--baseline-dir", str(tmp_path / "nodir")]) == 2
    assert f"--baseline-dir {tmp_path / 'nodir'}: no such directory" in capsys.readouterr().err
    afile = tmp_path / "afile"
    afile.write_text("x\n")
    for out, why in ((afile, "exists and is not a directory"),
                     (afile / "sub", f"cannot be created, {afile} is not a directory")):
        assert main([*base, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert f"--out {out}: {why}" in err and "Traceback" not in err
    assert afile.read_text() == "x\n"
