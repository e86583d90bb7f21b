"""Training: it learns a planted signal, resumes exactly, runs under torchrun, fails clearly."""

import csv
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from safetensors.torch import load_file

from missions.cli.main import main
from perception.nlos.checkpoint import read_checkpoint
from perception.nlos.data import DatasetWriter, NlosStepDataset
from perception.nlos.infer import NlosEstimator
from perception.nlos.options import InferOptions, preset
from perception.nlos.synthetic import synthetic_episode
from perception.nlos.train import TrainError, TrainOptions, train

REPO = Path(__file__).resolve().parents[3]


def _rows(run, kind):
    with open(run / "metrics.csv") as f:
        return [r for r in csv.DictReader(f) if r["kind"] == kind]


@pytest.fixture
def small_dataset(tmp_path):
    root = tmp_path / "data"
    with DatasetWriter(root, scenario="synthetic", seed=1) as w:
        for i in range(8):
            w.write(synthetic_episode(i, 1, steps=3, planes=2, px_per_m=6.0))
    return root


def test_training_learns_the_planted_signal(synthetic_dataset, tmp_path):
    run = tmp_path / "run"
    result = train(TrainOptions(data=synthetic_dataset, out=run, preset="tiny", epochs=3,
                                batch_size=8, lr=3e-3, warmup_steps=5, val_fraction=0.25,
                                log_every=3, progress=False))
    losses = [float(r["loss"]) for r in _rows(run, "train")]
    assert np.mean(losses[-4:]) < 0.8 * np.mean(losses[:4])
    # Validation (held-out episodes) beats predicting the training mean, in metres.
    assert result["rmse_position_m"] < 0.85 * result["baseline_mean_position_m"]
    val = _rows(run, "val")
    assert len(val) == 3 and float(val[-1]["rmse_position_m"]) == pytest.approx(
        result["rmse_position_m"], rel=1e-4)
    # The best checkpoint carries the normalisation and predicts in metres.
    _, config = read_checkpoint(run / "best.safetensors")
    assert config["normalisation"]["position_scale"] == 7.0
    # On the held-out episodes the estimator's world-frame metres reproduce the validation
    # figure (a normalised or mis-scaled output would be off by the room's 7 m).
    est = NlosEstimator(run / "best.safetensors", InferOptions(precision="fp32"))
    episodes = json.loads((run / "run.json").read_text())["episodes"]["val"]
    ds = NlosStepDataset(synthetic_dataset, est.opts.net, episodes=episodes, verify=False)
    got = np.concatenate([[e.position for e in est.estimate(ds.read_planes(i))]
                          for i in range(len(ds))])
    want, _ = ds.targets()
    rmse = float(np.sqrt(np.mean(np.sum((got - want) ** 2, 1))))
    assert rmse == pytest.approx(result["rmse_position_m"], rel=1e-3)


def test_resume_continues_exactly_like_an_uninterrupted_run(small_dataset, tmp_path):
    common = {"data": small_dataset, "preset": "tiny", "epochs": 2, "batch_size": 4,
              "lr": 1e-3, "warmup_steps": 2, "val_fraction": 0.25, "progress": False,
              "checkpoint_every": 100, "model": {"net": {"token_dropout": 0.3}}}
    straight = tmp_path / "a"
    train(TrainOptions(out=straight, **common))
    interrupted = tmp_path / "b"
    first = train(TrainOptions(out=interrupted, stop_after=3, **common))
    assert first["stopped_at_step"] == 3
    assert (interrupted / "checkpoints" / "step-0000003.safetensors").is_file()
    with pytest.raises(TrainError, match="already holds a run"):
        train(TrainOptions(out=interrupted, **common))
    train(TrainOptions(out=interrupted, resume=True, **common))
    a = load_file(str(straight / "last.safetensors"))
    b = load_file(str(interrupted / "last.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k].numpy(), b[k].numpy(), err_msg=k)
    assert [r["loss"] for r in _rows(straight, "train")] == \
        [r["loss"] for r in _rows(interrupted, "train")]


def test_cli_reports_user_errors_without_traceback(tmp_path, small_dataset, capsys):
    assert main(["train", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "r")]) == 2
    assert "no manifest.json" in capsys.readouterr().err
    assert main(["train", "--data", str(small_dataset), "--out", str(tmp_path / "r"),
                 "--resume"]) == 2
    assert "nothing to resume" in capsys.readouterr().err
    assert main(["train", "--data", str(small_dataset), "--out", str(tmp_path / "r"),
                 "--preset", "huge"]) == 2
    assert "unknown NLOS preset 'huge'" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("epochs = 'many'\n")
    assert main(["train", "--data", str(small_dataset), "--out", str(tmp_path / "r"),
                 "--config", str(bad)]) == 2
    assert "bad.toml: field 'epochs'" in capsys.readouterr().err


@pytest.mark.parametrize("flags, needle", [
    (["--threads", "-1"], "--threads must be at least 1, got -1"),
    (["--threads", "0"], "--threads must be at least 1"),
    (["--device", "foo"], "device must be one of auto, cpu, cuda or cuda:N, got 'foo'"),
    (["--seed", "-1"], "field 'seed': Input should be greater than or equal to 0"),
])
def test_cli_bad_options_exit_2_and_create_nothing(tmp_path, small_dataset, capsys, flags,
                                                    needle):
    run = tmp_path / "r"
    assert main(["train", "--data", str(small_dataset), "--out", str(run), *flags]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not run.exists()


def test_data_errors_leave_no_run_directory(tmp_path, small_dataset, capsys):
    run = tmp_path / "r"
    assert main(["train", "--data", str(tmp_path / "none"), "--out", str(run)]) == 2
    assert "no manifest.json" in capsys.readouterr().err
    binary = tmp_path / "binary"
    binary.mkdir()
    (binary / "manifest.json").write_bytes(b"\xff\xfe\x81 binary")
    assert main(["train", "--data", str(binary), "--out", str(run)]) == 2
    assert "not a UTF-8 text file" in capsys.readouterr().err
    # A damaged episode: found while the data set is read, still before the run directory.
    victim = min(small_dataset.glob("episodes/*.h5"))
    victim.write_bytes(victim.read_bytes()[:-10] + b"0123456789")
    assert main(["train", "--data", str(small_dataset), "--out", str(run)]) == 2
    assert "checksum mismatch" in capsys.readouterr().err
    assert not run.exists()
    # an --out that is a file is named, and left as it was
    afile = tmp_path / "afile"
    afile.write_text("mine")
    assert main(["train", "--data", str(tmp_path / "none"), "--out", str(afile)]) == 2
    assert main(["train", "--data", str(binary), "--out", str(afile)]) == 2
    capsys.readouterr()
    assert main(["train", "--data", str(small_dataset), "--out", str(afile),
                 "--no-verify"]) == 2
    assert f"--out {afile}: exists and is not a directory" in capsys.readouterr().err
    assert afile.read_text() == "mine"


def test_cli_trains_and_writes_run_files(tmp_path, small_dataset, capsys):
    run = tmp_path / "run"
    assert main(["train", "--data", str(small_dataset), "--out", str(run), "--preset", "tiny",
                 "--epochs", "1", "--batch-size", "4", "--no-progress", "--seed", "3"]) == 0
    assert '"rmse_position_m"' in capsys.readouterr().out
    for name in ("run.json", "metrics.csv", "last.safetensors", "best.safetensors",
                 "last.json", "trainer.pt"):
        assert (run / name).is_file(), name


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_ddp_under_torchrun_without_code_change(tmp_path, small_dataset):
    run = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MASTER_ADDR": "127.0.0.1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1",
           "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), "-m", "missions.cli.main", "train",
           "--data", str(small_dataset), "--out", str(run), "--preset", "tiny",
           "--epochs", "1", "--batch-size", "4", "--no-progress", "--device", "cpu"]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=240,
                          check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (run / "last.safetensors").is_file()
    val = _rows(run, "val")
    assert len(val) == 1  # rank 0 alone writes
    # Validation sums over both ranks' shards: every held-out plane counted once.
    episodes = json.loads((run / "run.json").read_text())["episodes"]["val"]
    ds = NlosStepDataset(small_dataset, preset("tiny").net, episodes=episodes, verify=False)
    assert int(val[0]["planes"]) == sum(len(ds[i].planes) for i in range(len(ds)))
