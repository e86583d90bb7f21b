"""Patchify relay-wall planes of any size and aspect ratio and pack many into sequences.

NaViT-style ("Patch n' Pack", Dehghani et al. 2023): every plane is cut into ``p x p`` patches
on its own grid, patches with too few valid pixels are dropped, and the surviving tokens of
many planes (and of many time steps) are concatenated into one sequence; a slot index per token
says which plane it belongs to, so attention and pooling stay within a plane.

Choices the paper leaves open, written down here:

* The grid is anchored at the wall's bottom-left corner (u = 0, v = 0: the floor), so a grid
  row means the same height on every wall; the image's top and right are padded (invalid) up
  to a whole patch. Grid rows count from the floor up, columns along u.
* Invalid pixels are zeroed in both streams (the paper's masked plane ``I * M``).
* A plane whose grid exceeds ``max_grid`` patches on a side is downsampled (area averaging,
  which also averages sensor noise) until it fits: NaViT's resolution sampling, bounding cost.
* Each token also carries metric features (patch centre u, v and extent in metres, and its
  valid fraction) for the model's optional metric position embedding.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from einops import rearrange
from numpy.typing import NDArray

from perception.errors import InputError
from perception.nlos.options import NetOptions

#: Metric features per token: u centre, v centre, patch width, patch height (m), valid fraction.
METRIC_FEATURES = 5


@dataclass(frozen=True)
class PlaneTokens:
    """The kept patches of one plane, before packing (``n`` tokens, ``d = p * p * c``).

    raw, diff: ``n d`` float32; grid: ``n 2`` int64 (row from the floor, column);
    metric: ``n 5`` float32 (see ``METRIC_FEATURES``).
    """

    raw: NDArray[np.float32]
    diff: NDArray[np.float32]
    grid: NDArray[np.int64]
    metric: NDArray[np.float32]
    plane_id: int = -1

    @property
    def num_tokens(self) -> int:
        """Number of kept patches."""
        return int(self.raw.shape[0])


def _check_arrays(image, diff, valid, channels: int, plane_id: int):
    name = f"plane {plane_id}"
    image = np.asarray(image)
    diff = np.asarray(diff)
    valid = np.asarray(valid)
    if image.ndim != 3 or image.shape[2] != channels:
        raise InputError(f"{name}: field 'image' must be (rows, cols, {channels}), "
                         f"got shape {image.shape}")
    if diff.shape != image.shape:
        raise InputError(f"{name}: field 'diff' has shape {diff.shape}, "
                         f"expected the image's {image.shape}")
    if valid.shape != image.shape[:2]:
        raise InputError(f"{name}: field 'valid' has shape {valid.shape}, "
                         f"expected {image.shape[:2]}")
    if not (np.issubdtype(image.dtype, np.floating) and np.issubdtype(diff.dtype, np.floating)):
        raise InputError(f"{name}: fields 'image' and 'diff' must be floating point, "
                         f"got {image.dtype} and {diff.dtype}")
    return image.astype(np.float32, copy=False), diff.astype(np.float32, copy=False), \
        valid.astype(bool, copy=False)


def patchify(
    image: NDArray[np.floating],
    diff: NDArray[np.floating],
    valid: NDArray[np.bool_],
    size_m: tuple[float, float],
    opts: NetOptions,
    plane_id: int = -1,
) -> PlaneTokens:
    """Cut one rectified plane (row 0 = top of the wall) into its kept patches."""
    p = opts.patch
    image, diff, valid = _check_arrays(image, diff, valid, opts.channels, plane_id)
    rows, cols = valid.shape
    if rows < p or cols < p:
        raise InputError(f"plane {plane_id}: {rows}x{cols} px is smaller than one "
                         f"{p}x{p} patch")
    width_m, height_m = (float(s) for s in size_m)
    if not (math.isfinite(width_m) and math.isfinite(height_m) and width_m > 0 and height_m > 0):
        raise InputError(f"plane {plane_id}: field 'size_m' must be positive, got {size_m}")
    if not (np.isfinite(image).all() and np.isfinite(diff).all()):
        raise InputError(f"plane {plane_id}: 'image' or 'diff' holds NaN or infinity")

    limit = opts.max_grid * p
    scale = max(rows / limit, cols / limit)
    if scale > 1.0:
        size = (max(p, int(cols / scale)), max(p, int(rows / scale)))  # cv2 wants (w, h)
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA).reshape(
            size[1], size[0], -1)
        diff = cv2.resize(diff, size, interpolation=cv2.INTER_AREA).reshape(
            size[1], size[0], -1)
        valid = cv2.resize(valid.astype(np.float32), size, interpolation=cv2.INTER_AREA) > 0.5
        rows, cols = valid.shape

    gh, gw = -(-rows // p), -(-cols // p)
    pad = ((gh * p - rows, 0), (0, gw * p - cols))  # pad the top and the right
    mask = np.pad(valid, pad)
    img = np.pad(image * valid[..., None], pad + ((0, 0),))
    dif = np.pad(diff * valid[..., None], pad + ((0, 0),))

    frac = rearrange(mask, "(gh p1) (gw p2) -> gh gw (p1 p2)", p1=p, p2=p).mean(-1)
    keep = frac >= opts.min_valid_fraction
    if not keep.any():
        raise InputError(f"plane {plane_id}: no {p}x{p} patch is at least "
                         f"{opts.min_valid_fraction:.0%} valid")
    r, c = np.nonzero(keep)
    img = rearrange(img, "(gh p1) (gw p2) ch -> gh gw (p1 p2 ch)", p1=p, p2=p)[r, c]
    dif = rearrange(dif, "(gh p1) (gw p2) ch -> gh gw (p1 p2 ch)", p1=p, p2=p)[r, c]
    row_up = gh - 1 - r
    du, dv = p * width_m / cols, p * height_m / rows
    metric = np.stack(
        [(c + 0.5) * du, (row_up + 0.5) * dv, np.full(r.shape, du), np.full(r.shape, dv),
         frac[r, c]], axis=-1).astype(np.float32)
    grid = np.stack([row_up, c], axis=-1).astype(np.int64)
    return PlaneTokens(np.ascontiguousarray(img, np.float32),
                       np.ascontiguousarray(dif, np.float32), grid, metric, int(plane_id))


def mpp_image(patch, opts: NetOptions) -> NDArray[np.floating]:
    """What MPP-T reads of a ``PlanePatch``: its raw image or its relative change
    (``opts.mpp_input``; changes beyond ``opts.relative_clip`` read as 0)."""
    if opts.mpp_input == "raw":
        return patch.image
    if patch.relative is None:
        raise InputError(f"plane {patch.plane_id}: field 'relative' is missing; this model "
                         "reads each wall's change against its running background (a "
                         "perception.planes front-end, or a data set generated with one)")
    rel = np.asarray(patch.relative, np.float32)
    rel = np.where(np.abs(rel) <= opts.relative_clip, rel, np.float32(0))
    if opts.relative_blur_m > 0:
        sigma = opts.relative_blur_m * rel.shape[1] / float(patch.size_m[0])  # in pixels
        known = ((rel != 0).any(-1) & np.asarray(patch.valid, bool)).astype(np.float32)
        num = cv2.GaussianBlur(rel * known[..., None], (0, 0), sigma).reshape(rel.shape)
        den = cv2.GaussianBlur(known, (0, 0), sigma)
        rel = np.where(den[..., None] > 0.05, num / np.maximum(den, 1e-6)[..., None],
                       np.float32(0)).astype(np.float32)
    return rel


def dpp_image(patch, opts: NetOptions) -> NDArray[np.floating]:
    """What DPP-T reads of a ``PlanePatch``: its difference image or that over the previous
    view (``opts.dpp_input``; changes beyond ``opts.relative_clip`` read as 0)."""
    if opts.dpp_input == "raw":
        return patch.diff
    diff = np.asarray(patch.diff, np.float32)
    prev = np.asarray(patch.image, np.float32) - diff
    ok = prev > 0
    rel = np.divide(diff, prev, out=np.zeros_like(diff), where=ok)
    return np.where(np.abs(rel) <= opts.relative_clip, rel, np.float32(0))


def patchify_patch(patch, opts: NetOptions) -> PlaneTokens:
    """Patchify a ``perception.types.PlanePatch`` (MPP-T's and DPP-T's inputs per
    ``opts.mpp_input`` and ``opts.dpp_input``)."""
    return patchify(mpp_image(patch, opts), dpp_image(patch, opts), patch.valid, patch.size_m,
                    opts, patch.plane_id)


@dataclass
class PackedBatch:
    """Tokens of many planes packed into ``b`` sequences of ``n`` tokens (``m`` planes).

    raw, diff: ``b n d`` float32 patches of the raw and the difference planes (d = p*p*c);
    grid: ``b n 2`` int64 (row from the floor, column); metric: ``b n 5`` float32;
    slot: ``b n`` int64, the plane slot of each token in its sequence, -1 for padding;
    plane_seq, plane_slot: ``m`` int64, where plane ``i`` (input order) lives;
    num_slots: slots per sequence (the most planes any sequence holds);
    prior: ``m 2`` float32 or None, per plane (input order) the hidden space's centre in its
    frame over the room scale (``Normalisation.prior_features``), for ``center_offset`` models.
    """

    raw: torch.Tensor
    diff: torch.Tensor
    grid: torch.Tensor
    metric: torch.Tensor
    slot: torch.Tensor
    plane_seq: torch.Tensor
    plane_slot: torch.Tensor
    num_slots: int
    prior: torch.Tensor | None = None

    @property
    def num_planes(self) -> int:
        """Number of planes ``m`` packed."""
        return int(self.plane_seq.shape[0])

    @property
    def shape(self) -> tuple[int, int]:
        """``(b, n)``: sequences and tokens per sequence."""
        return int(self.slot.shape[0]), int(self.slot.shape[1])

    def to(self, device: torch.device | str) -> PackedBatch:
        """The same batch on ``device``."""
        return PackedBatch(self.raw.to(device), self.diff.to(device), self.grid.to(device),
                           self.metric.to(device), self.slot.to(device),
                           self.plane_seq.to(device), self.plane_slot.to(device),
                           self.num_slots,
                           None if self.prior is None else self.prior.to(device))

    def with_prior(self, prior: NDArray[np.float32] | torch.Tensor) -> PackedBatch:
        """The same batch with per-plane prior features ``m 2`` (input order)."""
        t = torch.as_tensor(prior, dtype=torch.float32).reshape(-1, 2)
        if t.shape[0] != self.num_planes:
            raise InputError(f"prior for {t.shape[0]} planes, the batch holds "
                             f"{self.num_planes}")
        if not torch.isfinite(t).all():
            raise InputError("the hidden space's centre (prior) holds NaN or infinity")
        return PackedBatch(self.raw, self.diff, self.grid, self.metric, self.slot,
                           self.plane_seq, self.plane_slot, self.num_slots,
                           t.to(self.slot.device))

    def prior_slots(self) -> torch.Tensor:
        """``b s 2``: each plane's prior at its slot (zeros in empty slots)."""
        b = self.slot.shape[0]
        out = torch.zeros(b, self.num_slots, 2, dtype=torch.float32, device=self.slot.device)
        if self.prior is not None:
            out[self.plane_seq, self.plane_slot] = self.prior.to(out.device)
        return out


def pack_groups(groups: Sequence[Sequence[PlaneTokens]]) -> PackedBatch:
    """Pack each group of planes into one sequence; planes keep the groups' order."""
    groups = [list(g) for g in groups if len(g)]
    if not groups:
        raise InputError("nothing to pack: the sequence holds no planes")
    for g in groups:
        for t in g:
            if t.num_tokens == 0:
                raise InputError(f"plane {t.plane_id}: no tokens to pack")
    d = groups[0][0].raw.shape[1]
    if any(t.raw.shape[1] != d for g in groups for t in g):
        raise InputError("planes patchified with different patch sizes cannot be packed")
    b = len(groups)
    n = max(sum(t.num_tokens for t in g) for g in groups)
    s = max(len(g) for g in groups)
    raw = np.zeros((b, n, d), np.float32)
    diff = np.zeros((b, n, d), np.float32)
    grid = np.zeros((b, n, 2), np.int64)
    metric = np.zeros((b, n, METRIC_FEATURES), np.float32)
    slot = np.full((b, n), -1, np.int64)
    plane_seq, plane_slot = [], []
    for i, g in enumerate(groups):
        k = sum(t.num_tokens for t in g)
        raw[i, :k] = np.concatenate([t.raw for t in g])
        diff[i, :k] = np.concatenate([t.diff for t in g])
        grid[i, :k] = np.concatenate([t.grid for t in g])
        metric[i, :k] = np.concatenate([t.metric for t in g])
        slot[i, :k] = np.repeat(np.arange(len(g)), [t.num_tokens for t in g])
        plane_seq += [i] * len(g)
        plane_slot += list(range(len(g)))
    return PackedBatch(torch.from_numpy(raw), torch.from_numpy(diff), torch.from_numpy(grid),
                       torch.from_numpy(metric), torch.from_numpy(slot),
                       torch.tensor(plane_seq), torch.tensor(plane_slot), s)


def assign_sequences(token_counts: Sequence[int], max_tokens: int | None) -> list[list[int]]:
    """First-fit-decreasing assignment of planes to sequences of at most ``max_tokens``.

    A plane larger than the budget gets a sequence of its own. ``None``: one sequence.
    """
    if max_tokens is None:
        return [list(range(len(token_counts)))]
    order = sorted(range(len(token_counts)), key=lambda i: -token_counts[i])
    bins: list[list[int]] = []
    room: list[int] = []
    for i in order:
        need = token_counts[i]
        for j, free in enumerate(room):
            if need <= free:
                bins[j].append(i)
                room[j] -= need
                break
        else:
            bins.append([i])
            room.append(max_tokens - need)
    return [sorted(b) for b in bins]


def pack(planes: Sequence[PlaneTokens], max_tokens: int | None = None) -> PackedBatch:
    """Pack planes into as few sequences of at most ``max_tokens`` as first-fit finds.

    ``plane_seq``/``plane_slot`` of the result follow the order of ``planes``.
    """
    planes = list(planes)
    if not planes:
        raise InputError("nothing to pack: the sequence holds no planes")
    bins = assign_sequences([t.num_tokens for t in planes], max_tokens)
    batch = pack_groups([[planes[i] for i in b] for b in bins])
    # Re-order the plane index maps back to the input order.
    where = {i: k for k, i in enumerate(i for b in bins for i in b)}
    perm = torch.tensor([where[i] for i in range(len(planes))])
    return PackedBatch(batch.raw, batch.diff, batch.grid, batch.metric, batch.slot,
                       batch.plane_seq[perm], batch.plane_slot[perm], batch.num_slots)
