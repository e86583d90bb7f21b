"""``sim crb``: the Cramer-Rao bound on the hidden person's position for a scenario (sim/crb.py).

``--frames N`` frames ``--step-s`` apart from ``--t0`` (default: 10 frames at the paper's 2 Hz
estimation rate from t = 0): per frame the bound ``sqrt(trace(F^-1))`` (mm) of the colour
frame's Fisher information about the person's floor position, counting the relay-wall pixels
(``--all-walls``: every wall pixel), and over the trial the frame-wise bound
``sqrt(mean_k trace(F_k^-1))``, the bound if the person stood still (information summed), and
the two-frame bound on the person's velocity (RMS over consecutive pairs, mm/s: what any
estimator reading a pair of frames, as DPP-T reads their difference, can do at best).
The exposure is metered on the first frame, as a data set episode's is. It is
``pathfinder sim crb`` (registered through missions/cli/sim.py's EXTENSIONS).
"""

from __future__ import annotations

import argparse
import json
import math


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``crb``."""
    p = sub.add_parser("crb", help="Cramer-Rao bound on the hidden person's position",
                       description="Print the Cramer-Rao bound on the person's floor position "
                                   "per frame and over the trial, from the simulator's forward "
                                   "and noise models.")
    p.add_argument("--scenario", default="default",
                   help="scenario file (TOML/YAML) or a shipped scenario's name (default)")
    p.add_argument("--seed", type=int, help="override the scenario's seed")
    p.add_argument("--frames", type=int, default=10, help="number of frames (10)")
    p.add_argument("--step-s", type=float, default=0.5, help="seconds between frames (0.5)")
    p.add_argument("--t0", type=float, default=0.0, help="time of the first frame (s)")
    p.add_argument("--resolution", default="full",
                   help="grid WxH the information is evaluated on (default: full resolution)")
    p.add_argument("--all-walls", action="store_true", help="count every wall pixel, not only "
                                                            "relay walls")
    p.add_argument("--no-quantisation", action="store_true", help="ignore the 8-bit step")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)


def _mm(x: float) -> float | None:
    return 1000.0 * x if math.isfinite(x) else None


def run(args: argparse.Namespace) -> int:
    """``crb``."""
    import numpy as np

    from missions.cli.eval import parse_resolution
    from sim import crb
    from sim.errors import SimError
    from sim.rig import SimRig
    from sim.scenario import load_scenario

    if args.frames < 1:
        raise SimError(f"--frames must be at least 1, got {args.frames}")
    if not (math.isfinite(args.step_s) and args.step_s > 0):
        raise SimError(f"--step-s must be a finite number > 0, got {args.step_s}")
    if not math.isfinite(args.t0):
        raise SimError(f"--t0 must be a finite number of seconds, got {args.t0}")
    scenario = load_scenario(args.scenario)
    times = [args.t0 + k * args.step_s for k in range(args.frames)]
    if args.t0 < 0 or times[-1] > scenario.duration + 1e-9:
        raise SimError(f"{args.frames} frames from t0 = {args.t0:g} s every {args.step_s:g} s end "
                       f"at {times[-1]:g} s, beyond the scenario's duration of "
                       f"{scenario.duration:g} s ({args.scenario}: field 'duration')")
    from missions.evaluate.runner import EvalError

    try:
        res = parse_resolution(args.resolution)
    except EvalError as err:  # a user mistake about --resolution
        raise SimError(str(err).replace("--crb-resolution", "--resolution")) from None
    rig = SimRig.from_scenario(scenario, seed=args.seed)
    try:
        cam = rig.color_camera.scaled(*res) if res else None
        opts = crb.CrbOptions(relay_only=not args.all_walls,
                              quantisation=not args.no_quantisation)
        trial = crb.trial_fisher(rig, times, opts, cam)
    finally:
        rig.close()
    doc = {"scenario": scenario.name, "seed": rig.seed, "resolution": list(res or ()) or "full",
           "relay_only": not args.all_walls,
           "frames": [{"t": f.t, "person_xy": [float(v) for v in f.position],
                       "crb_mm": _mm(f.crb_m), "pixels": f.pixels, "exposure_s": f.exposure_s,
                       "fim": np.asarray(f.fim).tolist()} for f in trial.frames],
           "trial": {"crb_mm": _mm(trial.crb_m), "static_crb_mm": _mm(trial.static_crb_m),
                     "velocity_crb_mm_s": _mm(trial.velocity_crb_m_s),
                     "frames": len(trial.frames)}}
    if args.json:
        print(json.dumps(doc, indent=1))
        return 0
    print(f"Cramer-Rao bound on the person's floor position: scenario {scenario.name}, seed "
          f"{rig.seed}, {'relay walls' if not args.all_walls else 'all walls'}")
    print(f"{'t (s)':>7} {'x (m)':>7} {'y (m)':>7} {'CRB (mm)':>12} {'pixels':>8}")
    for f in doc["frames"]:
        c = "singular" if f["crb_mm"] is None else f"{f['crb_mm']:.1f}"
        print(f"{f['t']:7.2f} {f['person_xy'][0]:7.2f} {f['person_xy'][1]:7.2f} {c:>12} "
              f"{f['pixels']:8d}")
    t = doc["trial"]

    def fmt(v):
        return "singular" if v is None else f"{v:.1f} mm"

    print(f"trial: CRB {fmt(t['crb_mm'])} (frame-wise RMS), standing still "
          f"{fmt(t['static_crb_mm'])}")
    v = t["velocity_crb_mm_s"]
    print("velocity from two frames: CRB " + ("n/a (one frame)" if len(trial.frames) < 2 else
                                              "singular" if v is None else f"{v:.1f} mm/s"))
    return 0
