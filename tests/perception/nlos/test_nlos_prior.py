"""Centre-relative targets: the network predicts the person's offset from the hidden space's
centre in each plane's frame, reading that centre as an input (perception.nlos.normalise)."""

import numpy as np
import pytest
import torch
from nlos_helpers import tokens

from perception.errors import CheckpointError, InputError
from perception.geometry import se3
from perception.nlos.data import plane_targets
from perception.nlos.fused import FusedNlosNet
from perception.nlos.infer import NlosEstimator, convert_for_inference
from perception.nlos.model import NlosPatchNet
from perception.nlos.normalise import Normalisation, center_in_planes
from perception.nlos.options import InferOptions, preset
from perception.nlos.packing import pack, pack_groups
from perception.nlos.train import TrainOptions, train
from perception.types import PlanePatch

NORM = Normalisation((1.0, 2.0), 7.0, 0.8, relative_to_center=True)


def _wall(yaw, origin):
    u = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    v = np.array([0.0, 0.0, 1.0])
    return se3(np.stack([u, v, np.cross(u, v)], axis=1), np.asarray(origin, float))


def _patch(T, seed=0, rows=24, cols=40):
    rng = np.random.default_rng(seed)
    img = rng.uniform(0.2, 0.8, (rows, cols, 3)).astype(np.float32)
    return PlanePatch(plane_id=seed, t=0.0, image=img, diff=np.zeros_like(img),
                      valid=np.ones((rows, cols), bool), world_from_plane=T,
                      size_m=(cols * 0.05, rows * 0.05), size_px=(cols, rows))


def _prior_net(opts, jitter=True):
    net = NlosPatchNet(opts.net)
    if jitter:
        with torch.no_grad():
            for p in net.parameters():
                p.add_(0.05 * torch.randn_like(p))
            for stream in (net.mppt, net.dppt):  # keep the zero-initialised mean outputs
                stream.head[2].weight[:2].zero_()
                stream.head[2].bias[:2].zero_()
    return net


@pytest.fixture
def tiny_prior():
    return preset("tiny", net={"target": "center_offset"})


def test_centre_in_plane_frame_is_the_targets_frame():
    T = np.stack([_wall(0.3, (1.0, 5.0, 0.0)), _wall(-1.2, (-2.0, 3.0, 0.0))])
    c = center_in_planes(T, (2.5, 8.65))
    want, _ = plane_targets(T, np.array([2.5, 8.65, 1.3]), np.zeros(3))
    np.testing.assert_allclose(c, want, atol=1e-12)


def test_relative_normalisation_round_trips_and_old_configs_stay_absolute():
    x = np.array([[3.0, -1.0], [0.5, 4.0]])
    c = np.array([[1.0, 1.0], [-2.0, 0.0]])
    np.testing.assert_allclose(NORM.encode_position(x, c), (x - c) / 7.0)
    np.testing.assert_allclose(NORM.decode_position(NORM.encode_position(x, c), c), x)
    with pytest.raises(ValueError, match="centre"):
        NORM.encode_position(x)
    assert Normalisation.from_dict(NORM.to_dict()) == NORM
    old = {"position_offset": [1.0, 2.0], "position_scale": 7.0, "velocity_scale": 0.8}
    absolute = Normalisation.from_dict(old)
    assert not absolute.relative_to_center
    np.testing.assert_allclose(absolute.encode_position(x, c), (x - [1.0, 2.0]) / 7.0)
    with pytest.raises(CheckpointError, match="relative_to_center"):
        Normalisation.from_dict({**old, "relative_to_center": "yes"}, "ck.json")


def test_zero_output_is_exactly_the_room_centre_and_standing_still(tiny_prior):
    est = NlosEstimator.from_network(_prior_net(tiny_prior), tiny_prior, NORM,
                                     InferOptions(precision="fp32"), hidden_center=(2.5, 8.65))
    walls = [_wall(0.0, (-2.0, 6.0, 0.0)), _wall(np.pi / 2, (6.0, 7.0, 0.0))]
    out = est.estimate([_patch(T, seed=i) for i, T in enumerate(walls)])
    want = center_in_planes(np.stack(walls), (2.5, 8.65))
    np.testing.assert_allclose([e.position for e in out], want, atol=1e-6)
    np.testing.assert_allclose([e.velocity for e in out], 0.0, atol=1e-7)
    # Per-call centres (one per step) override the estimator's own.
    two = est.estimate_steps([[_patch(walls[0])], [_patch(walls[0])]],
                             hidden_center=np.array([[0.0, 0.0], [1.0, 9.0]]))
    np.testing.assert_allclose(two[1][0].position - two[0][0].position,
                               center_in_planes(walls[0], (1.0, 9.0))[0]
                               - center_in_planes(walls[0], (0.0, 0.0))[0], atol=1e-6)


def test_missing_centre_is_a_clear_error_or_the_checkpoint_fallback(tiny_prior):
    net = _prior_net(tiny_prior)
    est = NlosEstimator.from_network(net, tiny_prior, NORM, InferOptions(precision="fp32"))
    wall = _wall(0.2, (0.0, 5.0, 0.0))
    with pytest.raises(InputError, match="hidden space's centre"):
        est.estimate([_patch(wall)])
    with pytest.raises(InputError, match="hidden_center"):
        est.set_hidden_center((1.0, float("nan")))
    est.config = {"prior": {"default_hidden_center": [2.5, 8.65]}}
    fallback = est.estimate([_patch(wall)])[0].position
    given = est.estimate([_patch(wall)], hidden_center=(2.5, 8.65))[0].position
    np.testing.assert_allclose(fallback, given)
    with pytest.raises(InputError, match="prior"):
        net.eval()(pack([tokens(tiny_prior, 16, 16)]))  # a batch without the prior


def test_prior_model_packed_equals_alone_and_fused_equals_separate(tiny_prior):
    net = _prior_net(tiny_prior).eval()
    with torch.no_grad():
        for stream in (net.mppt, net.dppt):
            stream.head[2].weight.add_(0.05 * torch.randn_like(stream.head[2].weight))
    planes = [tokens(tiny_prior, 16, 40, seed=1), tokens(tiny_prior, 32, 24, seed=2),
              tokens(tiny_prior, 24, 64, seed=3)]
    prior = torch.tensor([[0.1, -0.4], [0.7, 0.2], [-0.3, 0.5]])
    together = net(pack_groups([planes[:1], planes[1:]]).with_prior(prior))
    with torch.no_grad():
        for i, t in enumerate(planes):
            alone = net(pack([t]).with_prior(prior[i:i + 1]))
            torch.testing.assert_close(together.position[i], alone.position[0], atol=1e-5,
                                       rtol=1e-5)
        # The prior really enters: another centre, another output.
        moved = net(pack([planes[0]]).with_prior(prior[:1] + 0.5))
        assert not torch.allclose(moved.position[0], together.position[0], atol=1e-4)
    fused = convert_for_inference(net, "fp32", fused=True)
    assert isinstance(fused, FusedNlosNet)
    batch = pack_groups([planes[:1], planes[1:]]).with_prior(prior)
    with torch.no_grad():
        out = fused(batch)
    for name in ("position", "log_var_position", "velocity", "log_var_velocity"):
        torch.testing.assert_close(getattr(out, name), getattr(together, name), atol=1e-5,
                                   rtol=1e-5)


def test_centre_offset_training_beats_the_room_centre(synthetic_dataset, tmp_path):
    result = train(TrainOptions(data=synthetic_dataset, out=tmp_path / "run", preset="tiny",
                                epochs=3, batch_size=8, lr=3e-3, warmup_steps=5,
                                val_fraction=0.25, progress=False,
                                model={"net": {"target": "center_offset"},
                                       "loss": {"alpha": 0.0}}))
    assert result["rmse_position_m"] < 0.85 * result["baseline_center_position_m"]
    # Without the velocity loss the velocity stays exactly "standing still".
    assert result["rmse_velocity_mps"] == pytest.approx(result["baseline_zero_velocity_mps"],
                                                        rel=1e-9)
    est = NlosEstimator(tmp_path / "run" / "best.safetensors", InferOptions(precision="fp32"))
    assert est.norm.relative_to_center and est.needs_hidden_center
    # The synthetic episodes share one room: the checkpoint records it as the fallback.
    assert est.config["prior"]["default_hidden_center"] == pytest.approx([2.5, 8.65])
