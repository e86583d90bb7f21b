"""Inference: relay-wall planes in, per-plane estimates of the hidden person out.

``NlosEstimator(checkpoint)`` turns ``list[PlanePatch]`` (one step) into
``list[PlaneEstimate]`` in SI units, in each plane's frame; ``estimate_steps`` packs several
time steps into one sequence (block-diagonal attention keeps them independent), which
amortises reading the weights on a CPU (see ``pathfinder bench nlos``).

Precisions (``InferOptions.precision``):

* ``fp32``: the trained network as is.
* ``bf16``: the transformer body and heads in bfloat16 (AMX / AVX512-BF16 matrix units); the
  patch embedding keeps float32 accuracy through a two-term bf16 split of its input
  (``x = hi + lo``), because the NLOS signal is a sub-percent change of the wall's brightness
  that one bf16 rounding (8 significant bits) of the pixels would erase.
* ``int8``: dynamic int8 quantisation (``torch.ao.quantization.quantize_dynamic``) of the
  body's linear layers; the patch embedding stays float32 for the same reason.
Both streams run fused into one batched computation (``InferOptions.fused``, fp32 and bf16),
which halves the operation count that bounds small models on a CPU.

* ``auto``: bf16 for a model whose weights dominate its cost (at least
  ``BF16_MIN_PARAMETERS`` per stream, e.g. the paper preset) on a CPU with AMX-BF16 or
  AVX512-BF16 (or on a GPU), else fp32.

Measured with ``pathfinder bench nlos`` (2 threads of this project's AMX Xeon, one step of
three planes, steps/s; the machine is shared, so indicative): paper preset fp32 15.5, fp32
fused 22, bf16 38, int8 30, bf16 autocast 17 (it re-casts every weight on every call); with 8
steps packed per sequence fp32 60, bf16 113-120, int8 139. Small preset fp32 171, fp32 fused
275-288, bf16 127 (fused 221), int8 138; 4 steps packed: fused fp32 405. So at one step per
call (live, 2 Hz) ``auto`` is right: bf16 where the weights dominate, fused fp32 otherwise;
int8 pays only for long multi-step sequences of the paper preset.
"""

from __future__ import annotations

import copy
import logging
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from perception.errors import InputError
from perception.nlos.checkpoint import load_model
from perception.nlos.fused import FusedNlosNet
from perception.nlos.model import NlosOutput, NlosPatchNet, count_parameters
from perception.nlos.normalise import Normalisation, center_in_planes
from perception.nlos.options import InferOptions, NlosOptions
from perception.nlos.packing import PlaneTokens, pack, patchify_patch
from perception.types import PlaneEstimate, PlanePatch

log = logging.getLogger(__name__)


def _check_center(center_xy: Sequence[float] | np.ndarray) -> np.ndarray:
    c = np.asarray(center_xy, np.float64)
    if c.shape != (2,) or not np.isfinite(c).all():
        raise InputError(f"hidden_center: expected finite world (x, y) in metres, got "
                         f"{np.asarray(center_xy).tolist()}")
    return c


class SplitBf16Linear(nn.Module):
    """A linear layer with bf16 weights that keeps ~16 significant bits of its float32 input.

    The input is split as ``hi = bf16(x)``, ``lo = bf16(x - hi)`` and both halves go through
    one bf16 matrix product; the result is float32.
    """

    def __init__(self, linear: nn.Linear):
        super().__init__()
        self.weight = nn.Parameter(linear.weight.detach().to(torch.bfloat16), requires_grad=False)
        self.bias = nn.Parameter(linear.bias.detach().float(), requires_grad=False) \
            if linear.bias is not None else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``... in`` float32 -> ``... out`` float32."""
        hi = x.to(torch.bfloat16)
        lo = (x - hi.float()).to(torch.bfloat16)
        y = torch.nn.functional.linear(torch.stack([hi, lo]), self.weight).float()
        y = y[0] + y[1]
        return y + self.bias if self.bias is not None else y


def cpu_has_bf16() -> bool:
    """Whether this CPU has bf16 matrix instructions (AMX-BF16 or AVX512-BF16)."""
    try:
        flags = Path("/proc/cpuinfo").read_text().split()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


#: ``auto`` picks bf16 only for models with at least this many parameters per stream.
BF16_MIN_PARAMETERS = 8_000_000


def resolve_precision(precision: str, device: str | torch.device = "cpu",
                      parameters_per_stream: int = BF16_MIN_PARAMETERS) -> str:
    """``auto`` -> the precision this machine runs best (see the module docstring)."""
    if precision != "auto":
        return precision
    if parameters_per_stream < BF16_MIN_PARAMETERS:
        return "fp32"
    if torch.device(device).type != "cpu":
        return "bf16"
    return "bf16" if cpu_has_bf16() else "fp32"


def convert_for_inference(net: NlosPatchNet, precision: str, fused: bool = False
                          ) -> nn.Module:
    """A copy of ``net`` in eval mode, converted to ``precision`` (fp32, bf16 or int8).

    ``fused``: both streams as one batched computation (``perception.nlos.fused``; fp32 and
    bf16 only). The result maps a ``PackedBatch`` to ``NlosOutput`` like ``net``.
    """
    net = copy.deepcopy(net).eval()
    for p in net.parameters():
        p.requires_grad_(False)
    for stream in (net.mppt, net.dppt):
        stream.fold_input_standardisation()
    if fused and precision in ("fp32", "bf16"):
        dtype = torch.float32 if precision == "fp32" else torch.bfloat16
        return FusedNlosNet(net, dtype).eval()
    if precision == "fp32":
        return net
    for stream in (net.mppt, net.dppt):
        embed = stream.to_tokens
        if precision == "bf16":
            stream.to(torch.bfloat16)
            stream.to_tokens = SplitBf16Linear(embed)
        elif precision == "int8":
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # torch.ao.quantization deprecation notices
                from torch.ao.quantization import quantize_dynamic

                stream.blocks = quantize_dynamic(stream.blocks, {nn.Linear}, dtype=torch.qint8)
                stream.head = quantize_dynamic(stream.head, {nn.Linear}, dtype=torch.qint8)
        else:
            raise InputError(f"unknown precision {precision!r} (fp32, bf16, int8 or auto)")
    return net


class NlosEstimator:
    """The NLOS-Patch network as a callable: planes of one or more steps -> estimates.

    A ``center_offset`` model (see ``perception.nlos.normalise``) predicts the person's offset
    from the hidden space's centre, so it needs that centre (world x, y, m; from the scene or
    floor plan): ``hidden_center`` here, ``set_hidden_center`` or per call. Without one it
    falls back to the centre its training episodes shared (``config.prior``), logging a
    warning once; a model trained on several rooms has no fallback and raises ``InputError``.
    """

    def __init__(self, checkpoint: str | Path, options: InferOptions | None = None,
                 device: str = "cpu", hidden_center: Sequence[float] | None = None):
        net, opts, norm, self.config = load_model(checkpoint)
        self._setup(net, opts, norm, options or InferOptions(), device)
        self.set_hidden_center(hidden_center)

    @classmethod
    def from_network(cls, net: NlosPatchNet, opts: NlosOptions, norm: Normalisation,
                     options: InferOptions | None = None, device: str = "cpu",
                     hidden_center: Sequence[float] | None = None) -> NlosEstimator:
        """An estimator around an in-memory network (for evaluation and benchmarks)."""
        self = cls.__new__(cls)
        self.config = {}
        self._setup(net, opts, norm, options or InferOptions(), device)
        self.set_hidden_center(hidden_center)
        return self

    @property
    def needs_hidden_center(self) -> bool:
        """Whether this model reads the hidden space's centre (a ``center_offset`` model)."""
        return self.opts.net.target == "center_offset"

    def set_hidden_center(self, center_xy: Sequence[float] | None) -> None:
        """The hidden space's centre (world x, y, m) used when a call gives none."""
        self.hidden_center = None if center_xy is None else _check_center(center_xy)

    def prior_center(self) -> np.ndarray | None:
        """The hidden space's centre this estimator assumes (set, else the checkpoint's
        training rooms' centre), or None."""
        if self.hidden_center is not None:
            return self.hidden_center
        fallback = (self.config.get("prior") or {}).get("default_hidden_center")
        return None if fallback is None else np.asarray(fallback, np.float64)

    def _centers(self, steps: Sequence[Sequence[PlanePatch]], hidden_center) -> np.ndarray:
        """Per plane (flattened over the steps) the centre in its frame: ``m 2`` (m)."""
        if hidden_center is None:
            hidden_center = self.hidden_center
        if hidden_center is None:
            fallback = (self.config.get("prior") or {}).get("default_hidden_center")
            if fallback is None:
                raise InputError("this NLOS model predicts offsets from the hidden space's "
                                 "centre: give it (NlosEstimator.set_hidden_center or "
                                 "hidden_center=(x, y) in world metres)")
            if not getattr(self, "_warned_fallback", False):
                log.warning("no hidden-space centre given: using the training rooms' centre "
                            "%s (right for the scenario it was trained on only)", fallback)
                self._warned_fallback = True
            hidden_center = fallback
        c = np.asarray(hidden_center, np.float64)
        if c.ndim == 2:  # one centre per step
            if c.shape != (len(steps), 2):
                raise InputError(f"hidden_center: expected (2,) or ({len(steps)}, 2), got "
                                 f"{c.shape}")
            c = np.repeat(c, [len(s) for s in steps], axis=0)
        else:
            c = _check_center(c)
        T = np.array([np.asarray(p.world_from_plane, np.float64) for s in steps for p in s])
        return center_in_planes(T, c)

    def _setup(self, net, opts, norm, options, device) -> None:
        if options.threads:
            torch.set_num_threads(options.threads)
        self.opts, self.norm, self.device = opts, norm, torch.device(device)
        self.precision = resolve_precision(options.precision, device,
                                           count_parameters(net.mppt))
        if self.precision == "int8" and self.device.type != "cpu":
            raise InputError("int8 inference runs on the CPU only")
        self.net = convert_for_inference(net, self.precision, options.fused).to(self.device)

    def tokens(self, patch: PlanePatch) -> PlaneTokens:
        """Patchify one plane with this model's options."""
        return patchify_patch(patch, self.opts.net)

    def usable(self, patch: PlanePatch) -> bool:
        """Whether ``patch`` yields at least one token (big enough, enough valid pixels)."""
        try:
            self.tokens(patch)
        except InputError:
            return False
        return True

    @torch.inference_mode()
    def run_tokens(self, planes: Sequence[PlaneTokens], max_tokens: int | None = None,
                   prior: np.ndarray | None = None) -> NlosOutput:
        """Raw network outputs (normalised units) for pre-patchified planes (``prior``:
        ``m 2`` prior features, for ``center_offset`` models)."""
        batch = pack(planes, max_tokens)
        if prior is not None:
            batch = batch.with_prior(prior)
        return self.net(batch.to(self.device))

    def estimate(self, patches: Sequence[PlanePatch],
                 hidden_center: Sequence[float] | None = None) -> list[PlaneEstimate]:
        """Estimates for the planes of one step, in input order."""
        return self.estimate_steps([patches], hidden_center=hidden_center)[0]

    def estimate_steps(self, steps: Sequence[Sequence[PlanePatch]],
                       max_tokens: int | None = None,
                       hidden_center: Sequence[float] | np.ndarray | None = None
                       ) -> list[list[PlaneEstimate]]:
        """Estimates for several steps at once, packed into sequences of ``max_tokens``.

        ``None`` packs everything into one sequence. A plane too small for one patch, or with
        too few valid pixels, raises ``InputError``; filter with ``usable`` first to skip them.
        ``hidden_center``: world (x, y) of the hidden space's centre, one ``2`` for all steps
        or ``len(steps) 2``; only ``center_offset`` models read it (default: the estimator's).
        """
        flat = [p for step in steps for p in step]
        if not flat:
            raise InputError("no planes to estimate from: the sequence is empty")
        center = self._centers(steps, hidden_center) if self.needs_hidden_center else None
        out = self.run_tokens([self.tokens(p) for p in flat], max_tokens,
                              None if center is None else self.norm.prior_features(center))
        pos = self.norm.decode_position(out.position.cpu().numpy().astype(np.float64), center)
        vel = self.norm.decode_velocity(out.velocity.cpu().numpy().astype(np.float64))
        lvp = self.norm.position_log_var_si(out.log_var_position.cpu().numpy().astype(np.float64))
        lvv = self.norm.velocity_log_var_si(out.log_var_velocity.cpu().numpy().astype(np.float64))
        results: list[list[PlaneEstimate]] = []
        i = 0
        for step in steps:
            row = []
            for p in step:
                row.append(PlaneEstimate(
                    plane_id=p.plane_id, t=p.t, position=pos[i], velocity=vel[i],
                    log_var_position=lvp[i], log_var_velocity=lvv[i],
                    world_from_plane=np.asarray(p.world_from_plane, np.float64),
                    area_px=int(np.count_nonzero(p.valid))))
                i += 1
            results.append(row)
        return results
