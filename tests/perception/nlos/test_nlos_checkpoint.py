"""Checkpoints round-trip; corrupted or foreign files give CheckpointError naming the file."""

import json

import numpy as np
import pytest
import torch
from nlos_helpers import plane, tokens
from safetensors.torch import save_file

from perception.errors import CheckpointError, InputError
from perception.nlos.checkpoint import load_model, read_checkpoint, save_checkpoint
from perception.nlos.infer import NlosEstimator
from perception.nlos.model import NlosPatchNet
from perception.nlos.normalise import Normalisation
from perception.nlos.options import InferOptions
from perception.nlos.packing import pack
from perception.types import PlanePatch

NORM = Normalisation((1.0, -2.0), 7.0, 0.8)


@pytest.fixture
def saved(tmp_path, tiny):
    net = NlosPatchNet(tiny.net).eval()
    path = save_checkpoint(tmp_path / "m.safetensors", net, {
        "options": tiny.model_dump(mode="json"), "normalisation": NORM.to_dict()})
    return path, net


def _patch(rows, cols, plane_id, seed=0, t=1.5):
    image, diff, valid = plane(rows, cols, seed)
    return PlanePatch(plane_id=plane_id, t=t, image=image, diff=diff, valid=valid,
                      world_from_plane=np.eye(4), size_m=(cols * 0.05, rows * 0.05),
                      size_px=(cols, rows))


def test_round_trip_gives_the_same_outputs(saved, tiny):
    path, net = saved
    loaded, opts, norm, _ = load_model(path)
    batch = pack([tokens(tiny, 24, 40)])
    with torch.no_grad():
        torch.testing.assert_close(loaded(batch).position, net(batch).position, rtol=0, atol=0)
    assert opts == tiny and norm == NORM
    assert json.loads(path.with_suffix(".json").read_text())["options"]["preset"] == "tiny"
    assert not list(path.parent.glob(".*.tmp"))  # nothing half-written left behind


def test_flipped_bit_in_the_weights_is_detected(saved):
    path, _ = saved
    data = bytearray(path.read_bytes())
    data[-10] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=rf"{path.name}: checksum mismatch"):
        load_model(path)


@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty"])
def test_unreadable_files(saved, damage):
    path, _ = saved
    data = path.read_bytes()
    path.write_bytes({"truncate": data[: len(data) // 2], "garbage": b"\x07" * 64,
                      "empty": b""}[damage])
    with pytest.raises(CheckpointError, match=path.name):
        load_model(path)


def test_foreign_safetensors_file(tmp_path):
    path = tmp_path / "other.safetensors"
    save_file({"w": torch.zeros(3)}, str(path), metadata={"format": "pt"})
    with pytest.raises(CheckpointError, match=r"other.safetensors: not a PathFinder NLOS"):
        read_checkpoint(path)


def test_weights_of_another_shape(tmp_path, tiny):
    small = NlosPatchNet(tiny.net.model_copy(update={"dim": 16, "head_hidden": 16}))
    path = save_checkpoint(tmp_path / "x.safetensors", small, {
        "options": tiny.model_dump(mode="json"), "normalisation": NORM.to_dict()})
    with pytest.raises(CheckpointError, match="x.safetensors: weights do not fit"):
        load_model(path)


def test_missing_file_and_bad_config(tmp_path, tiny):
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_model(tmp_path / "nope.safetensors")
    path = save_checkpoint(tmp_path / "c.safetensors", NlosPatchNet(tiny.net),
                           {"options": {**tiny.model_dump(mode="json"), "bogus": 1},
                            "normalisation": NORM.to_dict()})
    with pytest.raises(CheckpointError, match="field 'options.bogus'"):
        load_model(path)


def test_estimator_returns_si_estimates_per_plane(saved, tiny):
    path, net = saved
    est = NlosEstimator(path, InferOptions(precision="fp32"))
    patches = [_patch(24, 40, 5), _patch(16, 16, 9, seed=1)]
    out = est.estimate(patches)
    assert [e.plane_id for e in out] == [5, 9]
    assert out[0].t == 1.5 and out[0].area_px == 24 * 40
    raw = net(pack([est.tokens(p) for p in patches]))
    np.testing.assert_allclose(out[1].position, NORM.decode_position(
        raw.position[1].detach().numpy()), rtol=1e-5)
    np.testing.assert_allclose(out[1].log_var_velocity,
                               raw.log_var_velocity[1].detach().numpy() + 2 * np.log(0.8),
                               rtol=1e-5)


def test_estimator_batches_several_steps_like_single_steps(saved):
    path, _ = saved
    est = NlosEstimator(path, InferOptions(precision="fp32"))
    steps = [[_patch(24, 40, 1, seed=s), _patch(16, 24, 2, seed=s + 10)] for s in range(3)]
    together = est.estimate_steps(steps)
    for step, got in zip(steps, together, strict=True):
        for a, b in zip(est.estimate(step), got, strict=True):
            np.testing.assert_allclose(a.position, b.position, atol=1e-5)
            np.testing.assert_allclose(a.velocity, b.velocity, atol=1e-5)


def test_reduced_precisions_stay_close_to_fp32(saved):
    path, _ = saved
    patches = [_patch(24, 40, 1), _patch(32, 16, 2, seed=3)]
    ref = NlosEstimator(path, InferOptions(precision="fp32")).estimate(patches)
    # measured on this net: bf16 within 5 mm, int8 within 25 mm of outputs of ~3.5 m
    for precision, tolerance_m in (("bf16", 0.02), ("int8", 0.08)):
        got = NlosEstimator(path, InferOptions(precision=precision)).estimate(patches)
        gap = max(np.abs(a.position - b.position).max() for a, b in zip(ref, got, strict=True))
        assert 1e-6 < gap < tolerance_m, (precision, gap)  # reduced, and close


def test_estimator_bad_input(saved):
    path, _ = saved
    est = NlosEstimator(path, InferOptions(precision="fp32"))
    with pytest.raises(InputError, match="empty"):
        est.estimate([])
    tiny_plane = _patch(4, 40, 3)
    assert not est.usable(tiny_plane) and est.usable(_patch(8, 8, 4))
    with pytest.raises(InputError, match="plane 3: 4x40 px is smaller than one 8x8 patch"):
        est.estimate([_patch(16, 16, 1), tiny_plane])
