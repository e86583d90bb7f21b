"""The data set format: round trip, targets in the plane frame, resume, checksums, split."""

import dataclasses
import json
from functools import partial

import h5py
import numpy as np
import pytest
import torch

from perception.geometry import se3, yaw_pitch_roll_to_rot
from perception.nlos.data import (
    DatasetError,
    DatasetWriter,
    EpisodeRecord,
    NlosStepDataset,
    StepRecord,
    collate,
    normalisation_from,
    plane_targets,
    read_manifest,
    split_episodes,
    verify_dataset,
    write_episode_file,
)
from perception.nlos.synthetic import synthetic_episode
from perception.types import PlanePatch


def _episode(index, sizes, seed=0):
    rng = np.random.default_rng(index)
    steps = []
    for s in range(2):
        planes = []
        for k, (r, c) in enumerate(sizes):
            valid = np.ones((r, c), bool)
            valid[: r // 3] = False
            planes.append(PlanePatch(
                plane_id=k, t=s * 0.5, image=rng.random((r, c, 3), dtype=np.float32),
                diff=rng.normal(0, 1e-3, (r, c, 3)).astype(np.float32), valid=valid,
                world_from_plane=se3(np.eye(3), [k, 0, 0]), size_m=(c / 10, r / 10),
                size_px=(c, r)))
        steps.append(StepRecord(s * 0.5, planes, np.array([1.0, 2.0, 0.9]),
                                np.array([0.5, 0.0, 0.0]), se3(np.eye(3), [0, 0, 1.5])))
    return EpisodeRecord(index, seed, "unit", steps, room_size_m=5.0, room_center=(2.0, 3.0))


def test_round_trip_of_planes_and_ground_truth(tmp_path, tiny):
    ep = _episode(0, [(20, 30), (40, 24), (16, 16), (9, 60)])
    with DatasetWriter(tmp_path, scenario="unit", seed=0) as w:
        w.write(ep)
    m = read_manifest(tmp_path)
    assert m["scenario"] == "unit" and m["seed"] == 0 and m["code_version"]
    assert m["episodes"][0]["steps"] == 2 and m["episodes"][0]["planes"] == 8
    ds = NlosStepDataset(tmp_path, tiny.net, planes_per_step=3, plane_order="largest")
    assert len(ds) == 2
    got = ds.read_planes(0)
    # The paper's order, the three largest by valid pixels: (40, 24), (20, 30), (9, 60); not
    # the 16x16 (perception.nlos.selection's own tests cover the hidden-first order).
    assert [p.plane_id for p in got] == [1, 0, 3]
    src = ep.steps[0].planes[1]
    np.testing.assert_array_equal(got[0].image, src.image)
    np.testing.assert_array_equal(got[0].diff, src.diff)
    np.testing.assert_array_equal(got[0].valid, src.valid)
    assert got[0].size_m == src.size_m and got[0].size_px == src.size_px
    with h5py.File(tmp_path / m["episodes"][0]["file"]) as f:
        assert f["planes/image"].compression == "gzip"
        assert f["planes/image"].chunks[0] == 1
        np.testing.assert_allclose(f["steps/world_from_camera"][1], ep.steps[1].world_from_camera)
        assert f.attrs["room_size_m"] == 5.0


def test_targets_are_in_the_plane_frame_on_the_floor():
    # A wall along +x at y = 6 facing -y (u = x, v = z, n = -y), corner at x = -1.
    R = np.stack([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]], axis=1)
    T = se3(R, [-1.0, 6.0, 0.0])
    pos, vel = plane_targets(T, [2.0, 8.0, 1.7], [0.5, 1.0, 0.3])
    np.testing.assert_allclose(pos, [[3.0, -2.0]])
    np.testing.assert_allclose(vel, [[0.5, -1.0]])
    # A rotated wall: the distance to the floor point is preserved.
    T2 = se3(yaw_pitch_roll_to_rot(0.7) @ R, [0.3, 5.0, 0.0])
    p2, _ = plane_targets(T2, [2.0, 8.0, 1.7], np.zeros(3))
    assert np.isclose(np.hypot(*p2[0]), np.linalg.norm([2.0 - 0.3, 8.0 - 5.0]))


def test_resume_skips_finished_episodes_and_redoes_damaged_ones(tmp_path):
    with DatasetWriter(tmp_path, scenario="unit", seed=3) as w:
        for i in range(3):
            w.write(_episode(i, [(16, 16)], seed=3))
    # Episode 5 was written by a worker (or just before a crash) but is not in the manifest.
    write_episode_file(tmp_path / "episodes" / "ep-000005.h5", _episode(5, [(16, 16)], seed=3))
    (tmp_path / "episodes" / ".ep-000003.h5.abc.tmp").write_bytes(b"half")  # a crash
    with open(tmp_path / "episodes" / "ep-000001.h5", "r+b") as f:  # bit rot
        f.seek(-5, 2)
        f.write(b"XXXXX")
    again = DatasetWriter(tmp_path, scenario="unit", seed=3)
    assert again.pending(range(7)) == [1, 3, 4, 6]
    assert not list((tmp_path / "episodes").glob(".*.tmp"))
    assert [e["index"] for e in read_manifest(tmp_path)["episodes"]] == [0, 2, 5]
    with pytest.raises(DatasetError, match="scenario 'unit' seed 3"):
        DatasetWriter(tmp_path, scenario="unit", seed=4)


def test_checksum_failure_is_a_clear_error(tmp_path, tiny):
    with DatasetWriter(tmp_path, scenario="unit", seed=0) as w:
        w.write(_episode(0, [(16, 16)]))
        w.write(_episode(1, [(16, 16)]))
    path = tmp_path / "episodes" / "ep-000001.h5"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=r"ep-000001.h5: checksum mismatch"):
        verify_dataset(tmp_path)
    with pytest.raises(DatasetError, match="checksum mismatch"):
        NlosStepDataset(tmp_path, tiny.net)
    path.unlink()
    with pytest.raises(DatasetError, match="missing"):
        verify_dataset(tmp_path)


def test_not_a_dataset(tmp_path, tiny):
    with pytest.raises(DatasetError, match="no manifest.json"):
        NlosStepDataset(tmp_path, tiny.net)
    (tmp_path / "manifest.json").write_text(json.dumps({"format": "x"}))
    with pytest.raises(DatasetError, match="not a PathFinder NLOS data set"):
        read_manifest(tmp_path)
    (tmp_path / "manifest.json").write_bytes(b"\xff\xfe\x81 binary")
    with pytest.raises(DatasetError, match="manifest.json: unreadable manifest "
                                           r"\(not a UTF-8 text file\)"):
        read_manifest(tmp_path)


def test_episode_split_is_disjoint_and_deterministic():
    train, val = split_episodes(range(20), 0.2, seed=5)
    assert len(val) == 4 and not set(train) & set(val) and set(train) | set(val) == set(range(20))
    assert (train, val) == split_episodes(list(reversed(range(20))), 0.2, seed=5)
    assert split_episodes(range(20), 0.2, seed=6) != (train, val)
    assert len(split_episodes([0, 1], 0.01)[1]) == 1  # at least one validation episode


def test_dataset_streams_through_a_dataloader_with_workers(synthetic_dataset, tiny):
    ds = NlosStepDataset(synthetic_dataset, tiny.net, episodes=range(8), verify=False)
    norm = normalisation_from(ds)
    loader = torch.utils.data.DataLoader(
        ds, batch_size=4, num_workers=2, collate_fn=partial(collate, norm=norm, max_tokens=128))
    batches = list(loader)
    assert sum(b.num_steps for b in batches) == len(ds) == 8 * 3
    b = batches[0]
    assert b.packed.shape[1] <= 128 and b.position.shape == (b.packed.num_planes, 2)
    pos, _ = ds.targets()
    # Normalised by the room size after removing the mean.
    assert norm.position_scale == 7.0
    np.testing.assert_allclose(norm.position_offset, pos.mean(0), rtol=1e-6)


def test_synthetic_episodes_are_deterministic():
    a, b = synthetic_episode(3, 1, steps=2), synthetic_episode(3, 1, steps=2)
    np.testing.assert_array_equal(a.steps[1].planes[0].image, b.steps[1].planes[0].image)
    c = synthetic_episode(4, 1, steps=2)
    assert not np.array_equal(a.steps[1].planes[0].image, c.steps[1].planes[0].image)


def test_relative_change_round_trips_and_feeds_a_relative_model(tmp_path, tiny):
    ep = _episode(0, [(40, 40), (36, 48)])
    rng = np.random.default_rng(5)
    for s in ep.steps:
        s.planes[:] = [dataclasses.replace(p, relative=rng.normal(0, 1e-2, p.image.shape)
                                           .astype(np.float32)) for p in s.planes]
    with DatasetWriter(tmp_path, scenario="unit", seed=0) as w:
        w.write(ep)
    net = tiny.net.model_copy(update={"mpp_input": "relative"})
    ds = NlosStepDataset(tmp_path, net, planes_per_step=2, plane_order="largest")
    got = ds.read_planes(0)
    src = {p.plane_id: p for p in ep.steps[0].planes}
    for p in got:  # float32 storage here: exact
        np.testing.assert_array_equal(p.relative, src[p.plane_id].relative)
    sample = ds[0]
    # MPP-T's tokens are the relative change (masked), not the raw image
    tokens = sample.planes[0].raw
    assert np.abs(tokens).max() < 0.1 and np.abs(tokens).max() > 0


def test_a_relative_model_names_the_missing_field(tmp_path, tiny):
    from perception.errors import InputError
    from perception.nlos.packing import patchify_patch

    patch = _episode(0, [(40, 40)]).steps[0].planes[0]
    net = tiny.net.model_copy(update={"mpp_input": "relative"})
    with pytest.raises(InputError, match="plane 0: field 'relative' is missing"):
        patchify_patch(patch, net)
    assert patchify_patch(patch, tiny.net).raw.shape[0] > 0  # a raw model reads it


def test_relative_changes_beyond_the_clip_read_as_zero(tiny):
    from perception.nlos.packing import mpp_image

    patch = _episode(0, [(40, 40)]).steps[0].planes[0]
    rel = np.full(patch.image.shape, 0.01, np.float32)
    rel[:5] = 0.2  # a mask edge, not the person
    patch = dataclasses.replace(patch, relative=rel)
    net = tiny.net.model_copy(update={"mpp_input": "relative", "relative_clip": 0.05})
    got = mpp_image(patch, net)
    assert (got[:5] == 0).all() and np.allclose(got[5:], 0.01)


def test_relative_blur_keeps_a_smooth_change_and_suppresses_pixel_noise(tiny):
    from perception.nlos.packing import mpp_image

    rng = np.random.default_rng(3)
    patch = _episode(0, [(60, 90)]).steps[0].planes[0]  # 9 x 6 m at 10 cm pixels
    patch = dataclasses.replace(patch, valid=np.ones((60, 90), bool))
    cols = np.arange(90) / 90.0
    smooth = (0.01 * np.cos(2 * np.pi * cols))[None, :, None] * np.ones((60, 1, 3))
    noise = rng.normal(0, 0.01, smooth.shape)
    patch = dataclasses.replace(patch, relative=(smooth + noise).astype(np.float32))
    net = tiny.net.model_copy(update={"mpp_input": "relative", "relative_blur_m": 0.3})
    got = mpp_image(patch, net)
    inner = np.s_[10:-10, 10:-10]
    err_blur = np.sqrt(np.mean((got[inner] - smooth[inner]) ** 2))
    err_raw = np.sqrt(np.mean(noise[inner] ** 2))
    assert err_blur < 0.2 * err_raw  # noise down by ~sqrt(4 pi sigma^2) = 10x at 3 px
    assert np.corrcoef(got[inner].ravel(), smooth[inner].ravel())[0, 1] > 0.95


def test_a_relative_difference_divides_the_walls_texture_out(tiny):
    from perception.nlos.packing import dpp_image, patchify_patch

    rng = np.random.default_rng(4)
    patch = _episode(0, [(40, 40)]).steps[0].planes[0]
    prev = (0.05 + 0.5 * rng.random(patch.image.shape)).astype(np.float32)  # strong texture
    change = np.full(prev.shape, 0.004, np.float32)
    change[:4] = 0.3  # a mask edge, not the person
    diff = prev * change
    patch = dataclasses.replace(patch, image=prev + diff, diff=diff)
    assert dpp_image(patch, tiny.net) is patch.diff  # the paper's DPP-T reads the difference
    net = tiny.net.model_copy(update={"dpp_input": "relative", "relative_clip": 0.05})
    got = dpp_image(patch, net)
    assert (got[:4] == 0).all() and np.allclose(got[4:], 0.004, rtol=1e-4)
    assert patchify_patch(patch, net).diff.shape[0] > 0
