"""Training the learned baselines: on a planted signal they beat a constant answer."""

from __future__ import annotations

import json
import math

import pytest

from missions.cli.main import main
from perception.baselines.checkpoint import load_baseline
from perception.baselines.frames import load_frame_episodes
from perception.baselines.options import BaselineTrainOptions
from perception.baselines.train import BaselineTrainError, episode_rmse, train_baseline
from perception.nlos.data import DatasetError

SMALL = {"input_size": (16, 16), "width": 4, "hidden": 16, "dropout": 0.0}


def test_learned_baseline_beats_the_room_centre_on_a_planted_signal(frames_dataset, tmp_path):
    run = tmp_path / "he2022"
    result = train_baseline(BaselineTrainOptions(
        name="he2022", data=frames_dataset, out=run, epochs=8, batch_size=8, lr=3e-3,
        val_fraction=0.25, progress=False, model=SMALL))
    # the frames show where the person is: the network must do better than the room centre,
    # the best constant answer (the synthetic people walk all over the room)
    assert result["val_rmse_x_m"] < 0.7 * result["val_centre_rmse_x_m"]
    net, config = load_baseline(run / "best.safetensors")
    assert config["model"]["name"] == "he2022"
    info = json.loads((run / "run.json").read_text())
    val = load_frame_episodes(frames_dataset, (16, 16), info["episodes"]["val"])
    rmse, _ = episode_rmse(net, val)
    assert math.isclose(rmse, result["best_val_rmse_x_m"], rel_tol=1e-5)
    assert (run / "metrics.csv").read_text().count("\n") == 8 + 1


def test_pacnet_trains_on_sequences_with_its_velocity_loss(frames_dataset, tmp_path):
    run = tmp_path / "pacnet"
    train_baseline(BaselineTrainOptions(
        name="pacnet2023", data=frames_dataset, out=run, epochs=4, batch_size=8, lr=3e-3,
        seq_len=4, val_fraction=0.25, progress=False, model=SMALL))
    info = json.loads((run / "run.json").read_text())
    assert info["window"] == 4 and info["windows"] == 6 * 5  # 12 steps, stride 2
    rows = (run / "metrics.csv").read_text().splitlines()[1:]
    losses = [float(r.split(",")[1]) for r in rows]
    assert losses[-1] < losses[0]


def test_an_existing_run_is_not_overwritten(frames_dataset, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "keep.txt").write_text("x")
    with pytest.raises(BaselineTrainError, match="already holds a run"):
        train_baseline(BaselineTrainOptions(name="he2022", data=frames_dataset, out=run,
                                            progress=False, model=SMALL))


def test_a_data_set_without_frames_is_refused(tmp_path):
    from baseline_helpers import write_dataset

    data = write_dataset(tmp_path / "noframes", episodes=2, steps=4, frames=False)
    with pytest.raises(DatasetError, match="no full frames"):
        train_baseline(BaselineTrainOptions(name="he2022", data=data, out=tmp_path / "r",
                                            progress=False, model=SMALL))


def test_cli_errors_exit_2(frames_dataset, tmp_path, capsys):
    assert main(["train-baseline", "background_centroid"]) == 2
    assert "not learned" in capsys.readouterr().err
    assert main(["train-baseline", "he2022", "--data", str(tmp_path / "none"), "--out",
                 str(tmp_path / "r")]) == 2
    assert "no such data set" in capsys.readouterr().err
    assert main(["train-baseline", "tancik2018", "--data", str(frames_dataset), "--out",
                 str(tmp_path / "r"), "--epochs", "0"]) == 2
    assert "--epochs must be at least 1" in capsys.readouterr().err
    assert main(["train-baseline", "tancik2018", "--data", str(frames_dataset), "--out",
                 str(tmp_path / "r"), "--input-size", "20"]) == 2
    assert "multiples of 16" in capsys.readouterr().err


@pytest.mark.parametrize("flags, needle", [
    (["--dropout", "2"], "train-baseline he2022: --dropout: Input should be less than 1"),
    (["--lr", "-1"], "train-baseline he2022: --lr: Input should be greater than 0"),
    (["--val-fraction", "2"], "--val-fraction: Input should be less than 1"),
    (["--weight-decay", "-1"], "--weight-decay: Input should be greater than or equal to 0"),
    (["--seed", "-1"], "--seed must be >= 0, got -1"),
])
def test_cli_bad_options_are_one_line_naming_the_flag(frames_dataset, tmp_path, capsys, flags,
                                                       needle):
    run = tmp_path / "r"
    assert main(["train-baseline", "he2022", "--data", str(frames_dataset), "--out", str(run),
                 *flags]) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1, err
    assert "pydantic.dev" not in err and "Traceback" not in err
    assert not run.exists()
