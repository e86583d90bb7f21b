"""The full-frame baselines' networks: shapes, causality, independence, checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from perception.baselines.checkpoint import load_baseline, save_baseline
from perception.baselines.factory import build_baseline
from perception.baselines.infer import finite_difference_velocity, predict_normalised
from perception.baselines.options import LEARNED, BaselineNetOptions
from perception.errors import CheckpointError, InputError

SMALL = {"input_size": (16, 16), "width": 4, "hidden": 16}


@pytest.mark.parametrize("name", LEARNED)
def test_output_shape_and_eval_determinism(name):
    net = build_baseline(BaselineNetOptions(name=name, **SMALL)).eval()
    x = torch.rand(2, 5, 3, 16, 16)
    y = net(x)
    assert y.shape == (2, 5, 2) and torch.isfinite(y).all()
    assert torch.equal(y, net(x))  # dropout and batch norm are off in eval mode


@pytest.mark.parametrize("name", ["tancik2018", "he2022"])
def test_per_frame_models_read_each_frame_alone(name):
    net = build_baseline(BaselineNetOptions(name=name, **SMALL)).eval()
    x = torch.rand(1, 4, 3, 16, 16)
    alone = net(x[:, 2:3])[0, 0]
    assert torch.allclose(net(x)[0, 2], alone, atol=1e-6)


def test_pacnet_is_causal_and_uses_the_past():
    torch.manual_seed(0)
    net = build_baseline(BaselineNetOptions(name="pacnet2023", **SMALL)).eval()
    x = torch.rand(1, 6, 3, 16, 16)
    y = net(x)
    later = x.clone()
    later[:, 4:] = torch.rand(1, 2, 3, 16, 16)
    y2 = net(later)
    # the future does not change the past ...
    assert torch.allclose(y[:, :4], y2[:, :4], atol=1e-6)
    assert not torch.allclose(y[:, 4:], y2[:, 4:])
    # ... and the past changes the present (the recurrent state carries it)
    earlier = x.clone()
    earlier[:, 0] = torch.rand(3, 16, 16)
    assert not torch.allclose(net(earlier)[:, 3], y[:, 3])


def test_checkpoint_round_trip_and_damage(tmp_path):
    net = build_baseline(BaselineNetOptions(name="he2022", **SMALL))
    with torch.no_grad():
        net.in_mean.fill_(0.3)
    path = save_baseline(tmp_path / "he.safetensors", net, {"note": "test"})
    back, config = load_baseline(path)
    assert config["note"] == "test" and config["model"]["name"] == "he2022"
    x = np.random.default_rng(0).random((3, 16, 16, 3), dtype=np.float32)
    assert np.allclose(predict_normalised(back, x), predict_normalised(net.eval(), x))
    raw = bytearray(path.read_bytes())
    raw[-5] ^= 0xFF  # flip a bit in the weights
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="checksum"):
        load_baseline(bad)
    foreign = tmp_path / "foreign.safetensors"
    foreign.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable"):
        load_baseline(foreign)
    with pytest.raises(CheckpointError, match="no such"):
        load_baseline(tmp_path / "missing.safetensors")


def test_wrong_frames_are_refused():
    net = build_baseline(BaselineNetOptions(name="tancik2018", **SMALL))
    with pytest.raises(InputError, match="model reads"):
        predict_normalised(net, np.zeros((2, 32, 32, 3), np.float32))
    with pytest.raises(InputError, match="S > 0"):
        predict_normalised(net, np.zeros((0, 16, 16, 3), np.float32))


def test_input_size_must_fit_the_pooling():
    with pytest.raises(ValueError, match="multiples of 16"):
        BaselineNetOptions(name="he2022", input_size=(20, 16))


def test_finite_difference_velocity_is_exact_for_uniform_motion():
    t = np.arange(6) * 0.5
    p = np.stack([1.0 + 0.8 * t, 2.0 - 0.3 * t], 1)
    assert np.allclose(finite_difference_velocity(t, p), [[0.8, -0.3]] * 6)


@pytest.mark.parametrize("name", LEARNED)
def test_zeroed_output_is_the_room_centre_and_still_learns(name):
    torch.manual_seed(0)
    net = build_baseline(BaselineNetOptions(name=name, **SMALL))
    net.zero_output()
    x = torch.rand(2, 3, 3, 16, 16)
    assert torch.equal(net.eval()(x), torch.zeros(2, 3, 2))  # decodes to the room centre
    net.train()
    opt = torch.optim.SGD(net.parameters(), lr=0.1)
    torch.nn.functional.mse_loss(net(x), torch.full((2, 3, 2), 0.3)).backward()
    opt.step()
    y = net.eval()(x)
    assert (y > 0).all() and not torch.allclose(y[0], y[1])  # moves, and reads the frames


def test_shipped_weights_load_and_read_the_data_sets_frames():
    from missions.evaluate.runner import DEFAULT_BASELINE_DIR

    total = 0
    for name in LEARNED:
        path = DEFAULT_BASELINE_DIR / f"{name}.safetensors"
        net, config = load_baseline(path)  # format, version and checksum verified
        total += path.stat().st_size
        assert config["model"]["name"] == name and net.opts.input_size == (64, 64)
        # trained with the centre-offset target: a validation RMSE below the room centre's
        m = config["metrics"]
        assert m["val_rmse_x_m"] < m["val_centre_rmse_x_m"]
        flat = np.full((3, 64, 64, 3), 0.4, np.float32)
        y = predict_normalised(net, flat)
        assert y.shape == (3, 2) and np.isfinite(y).all()
        # the weights read the frames: a brighter patch on the left moves the output
        lit = flat.copy()
        lit[:, 16:48, :24] += 0.2
        assert np.abs(predict_normalised(net, lit) - y).max() > 1e-4
    assert total < 10e6  # shipped small
