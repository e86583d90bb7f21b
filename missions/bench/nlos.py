"""NLOS-Patch network: inference and training throughput per preset on this machine.

For three planes packed in one sequence (one estimation step), per preset: ``parameters``
(both streams; ``parameters_per_stream`` too) and, at the precision ``auto`` picks,
``inferences_per_s``, ``latency_ms_p50`` and ``latency_ms_p99``; ``train_steps_per_s`` for the
small preset. ``variants`` gives every precision (fp32, bf16, int8 dynamic quantisation, plain
bf16 autocast; ``_fused``: both streams as one batched computation) at 1, 4 and 8 time steps
packed per sequence, as steps per second. With ``--attention``, ``attention`` compares the
block-masked SDPA the model uses with a per-plane loop, nested (jagged) tensors and compiled
FlexAttention (microseconds per call, and FlexAttention's one-off compile time).

The planes are 128x192, 128x128 and 96x128 px (about 80 % of one 256x256 colour frame; 5.8 x
3.8 m and smaller at the planes front-end's 3 cm pixels), random weights: speed does not
depend on training. ``load_average_1m`` (before) and ``cpu_share`` (process CPU time over wall
time times threads, while timing the headline figures) say how contended the machine was:
well below 1, the figures are lower bounds.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import time
from collections.abc import Callable

#: Rows x columns of the three benchmark planes.
PLANE_SIZES = ((128, 192), (128, 128), (96, 128))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``pathfinder bench nlos``."""
    parser.add_argument("--presets", default="small,paper", help="comma-separated presets")
    parser.add_argument("--iterations", type=int, default=100,
                        help="timed inferences per measurement (paper preset: a quarter)")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--steps", default="1,4,8", help="time steps packed per sequence")
    parser.add_argument("--precisions", default="fp32,fp32_fused,bf16,bf16_fused,int8,autocast",
                        help="variants to measure (_fused: both streams batched)")
    parser.add_argument("--train-steps", type=int, default=20, help="timed training steps")
    parser.add_argument("--no-variants", action="store_true", help="headline figures only")
    parser.add_argument("--attention", action="store_true",
                        help="also compare attention implementations (compiles FlexAttention)")


def _planes(opts, steps: int, seed: int = 0):
    import numpy as np

    from perception.nlos.packing import patchify

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        for i, (h, w) in enumerate(PLANE_SIZES):
            img = rng.uniform(0.2, 0.8, (h, w, 3)).astype(np.float32)
            diff = rng.normal(0.0, 1e-3, (h, w, 3)).astype(np.float32)
            valid = np.ones((h, w), bool)
            valid[:, : w // 8] = False
            # 3 cm pixels, the planes front-end's default rectification resolution.
            out.append(patchify(img, diff, valid, (w * 0.03, h * 0.03), opts.net, i))
    return out


def _time(fn: Callable[[], object], iterations: int) -> list[float]:
    for _ in range(max(3, iterations // 10)):
        fn()
    times = []
    for _ in range(iterations):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return times


def _figures(times: list[float], steps: int) -> dict[str, float]:
    import numpy as np

    t = np.asarray(times)
    return {"inferences_per_s": round(steps / float(np.median(t)), 1),
            "latency_ms_p50": round(1e3 * float(np.percentile(t, 50)), 3),
            "latency_ms_p99": round(1e3 * float(np.percentile(t, 99)), 3)}


def _bench_preset(name: str, args: argparse.Namespace) -> dict:
    import torch

    from perception.nlos.infer import convert_for_inference, resolve_precision
    from perception.nlos.model import NlosPatchNet, count_parameters
    from perception.nlos.options import preset
    from perception.nlos.packing import pack

    opts = preset(name)
    torch.manual_seed(0)
    net = NlosPatchNet(opts.net).eval()
    iters = max(10, args.iterations // (4 if opts.net.dim >= 512 else 1))
    one = pack(_planes(opts, 1))
    best = resolve_precision("auto", "cpu", count_parameters(net.mppt))
    result: dict = {"parameters": count_parameters(net),
                    "parameters_per_stream": count_parameters(net.mppt),
                    "tokens_per_step": one.shape[1], "precision": best}
    result["fused"] = best in ("fp32", "bf16")
    models = {}

    def model(variant):
        if variant not in models:
            precision = variant.removesuffix("_fused")
            models[variant] = convert_for_inference(
                net, "fp32" if precision == "autocast" else precision,
                fused=variant.endswith("_fused"))
        return models[variant]

    with torch.inference_mode():
        headline = best + ("_fused" if result["fused"] else "")
        fn = model(headline)
        wall, cpu = time.perf_counter(), time.process_time()
        result.update(_figures(_time(lambda: fn(one), iters), 1))
        share = (time.process_time() - cpu) / ((time.perf_counter() - wall)
                                               * torch.get_num_threads())
        result["cpu_share"] = round(share, 2)
        if not args.no_variants:
            variants: dict = {}
            ref = model("fp32")(one).position
            for precision in args.precisions.split(","):
                ctx = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) \
                    if precision == "autocast" else contextlib.nullcontext
                m = model(precision)
                with ctx():
                    dev = float((m(one).position.float() - ref).abs().max())
                    row = {"max_abs_dev_vs_fp32": round(dev, 6)}
                    for s in (int(x) for x in args.steps.split(",")):
                        b = one if s == 1 else pack(_planes(opts, s))
                        f = _figures(_time(lambda m=m, b=b: m(b), max(5, iters // s)), s)
                        row[f"steps_{s}_per_s"] = f["inferences_per_s"]
                variants[precision] = row
            result["variants"] = variants
    if name == "small":
        result["train_steps_per_s"] = _train_rate(opts, net, args.train_steps)
    return result


def _train_rate(opts, net, steps: int) -> float:
    import numpy as np
    import torch

    from perception.nlos.loss import nlos_loss
    from perception.nlos.packing import pack

    net = type(net)(opts.net).train()
    optim = torch.optim.AdamW(net.parameters(), lr=1e-4)
    batch_steps = 16
    batch = pack(_planes(opts, batch_steps), opts.max_tokens_per_sequence)
    m = batch.num_planes
    target = torch.zeros(m, 2)

    def step():
        out = net(batch)
        loss, _ = nlos_loss(out, target, target, batch_steps, opts.loss)
        optim.zero_grad()
        loss.backward()
        optim.step()

    t = np.asarray(_time(step, steps))
    return round(1.0 / float(np.median(t)), 2)


def _bench_attention(iterations: int) -> dict:
    import numpy as np
    import torch
    import torch.nn.functional as F

    out = {}
    for label, heads, dim, lens in (("small_step", 4, 32, [24, 16, 12]),
                                    ("paper_step", 8, 128, [6, 4, 4]),
                                    ("small_8_steps", 4, 32, [24, 16, 12] * 8)):
        n = sum(lens)
        slot = torch.cat([torch.full((k,), i) for i, k in enumerate(lens)])[None]
        q, k, v = (torch.randn(1, heads, n, dim) for _ in range(3))
        mask = (slot[:, :, None] == slot[:, None, :])[:, None]

        def masked(q=q, k=k, v=v, mask=mask):
            return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)

        def loop(q=q, k=k, v=v, lens=lens):
            return torch.cat([F.scaled_dot_product_attention(a, b, c) for a, b, c in
                              zip(q.split(lens, 2), k.split(lens, 2), v.split(lens, 2),
                                  strict=True)], 2)

        def nested(q=q, k=k, v=v, lens=lens):
            parts = [x[0].split(lens, dim=1) for x in (q, k, v)]
            nq, nk, nv = (torch.nested.nested_tensor([p.transpose(0, 1) for p in ps],
                                                     layout=torch.jagged).transpose(1, 2)
                          for ps in parts)
            return F.scaled_dot_product_attention(nq, nk, nv)

        row = {}
        with torch.inference_mode():
            for key, fn in (("sdpa_block_mask_us", masked), ("per_plane_loop_us", loop),
                            ("nested_jagged_us", nested)):
                try:
                    row[key] = round(1e6 * float(np.median(_time(fn, iterations))), 1)
                except (RuntimeError, NotImplementedError) as err:
                    row[key] = f"unsupported: {str(err)[:80]}"
        row.update(_flex(q, k, v, slot[0], iterations))
        out[label] = row
    return out


def _flex(q, k, v, slot, iterations: int) -> dict:
    import numpy as np
    import torch

    try:
        from torch.nn.attention.flex_attention import create_block_mask, flex_attention

        n = slot.shape[0]
        t = time.perf_counter()
        block = create_block_mask(lambda b, h, i, j: slot[i] == slot[j], None, None, n, n,
                                  device="cpu")
        fn = torch.compile(flex_attention)
        with torch.no_grad():
            fn(q, k, v, block_mask=block)
            compile_s = time.perf_counter() - t
            us = 1e6 * float(np.median(_time(lambda: fn(q, k, v, block_mask=block),
                                             iterations)))
    except Exception as err:  # noqa: BLE001 - report any compile failure as a figure
        return {"flex_attention_us": f"unsupported: {str(err)[:80]}"}
    return {"flex_attention_us": round(us, 1), "flex_compile_s": round(compile_s, 2)}


def run(args: argparse.Namespace) -> dict:
    """Measure and return the figures (see the module docstring)."""
    import warnings

    import torch

    from perception.errors import ConfigError
    from perception.nlos.infer import cpu_has_bf16

    for flag, value, least in (("--threads", args.threads, 1),
                               ("--iterations", args.iterations, 1),
                               ("--train-steps", args.train_steps, 0)):
        if value < least:
            raise ConfigError(f"{flag} must be at least {least}, got {value}")
    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    warnings.filterwarnings("ignore", message=".*quantiz.*")
    warnings.filterwarnings("ignore", message=".*nested.*")
    result: dict = {"threads": args.threads, "cpu_bf16": cpu_has_bf16(),
                    "load_average_1m": round(os.getloadavg()[0], 2),
                    "plane_sizes_px": [list(s) for s in PLANE_SIZES]}
    for name in args.presets.split(","):
        result[name] = _bench_preset(name.strip(), args)
    if args.attention:
        result["attention"] = _bench_attention(args.iterations)
    return result
