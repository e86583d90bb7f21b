"""The physical limit of a trial: the Cramer-Rao bound on the person's floor position.

``sim.crb`` gives the Fisher information ``F_k`` of one colour frame about the person's floor
position, from the simulator's forward model (light transport, renderer) and its sensor noise
model (shot, read, quantisation noise), counting the relay-wall pixels. Per trial:

- ``crb``: the frame-wise bound ``sqrt(mean_k trace(F_k^-1))`` over ``frames`` steps spread
  evenly over the trial (``sim.crb.TrialFisher.crb_m``): the RMSE no unbiased estimator that
  reads each frame on its own can beat;
- ``bcrb``: the Bayesian (van Trees) bound ``sqrt(mean_k trace((F_k + J_p)^-1))`` with a
  Gaussian prior of the person's positions (``J_p`` the inverse covariance of where people
  walk in the evaluated trials): a tracker that knows the room may beat the frame-wise CRB
  when the frames carry little information (it is then biased toward the room), but not this;
- ``crb_v`` and ``bcrb_v``: the same two bounds on the person's velocity from each picked
  frame and the step before it (``sim.crb.velocity_bound_sq``: the information of the pair
  about the position and the velocity over the step, which is what a difference image
  measures; the Bayesian one adds the position prior and a Gaussian prior of the velocities,
  ``J_v``, the inverse covariance of the true velocities in the evaluated trials). The
  velocity ablation is only meaningful where ``bcrb_v`` is clearly below the error of
  "standing still": otherwise no estimator reading two frames can do much better than zero.
  A picked frame that is a trial's first step has no step before it and counts only for the
  position bounds.

The exposure is the one the rig meters on the episode's first frame (t = 0), as the generator's
auto-exposure did; when the camera is replayed from the episode's stored poses (the rebuilt
trajectory differs, see missions/evaluate/rigs.py) it is metered on the first stored step. Frames are evaluated on a coarse ``resolution`` grid of the same camera
(scaled by the pixel-count ratio; agreement measured in tests/sim/test_crb.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class TrialBound:
    """The bounds of one trial (metres; inf when the information is singular)."""

    episode: int
    times: tuple[float, ...]
    fims: tuple[F64, ...]
    crb_m: float
    bcrb_m: float | None
    pixels: float
    singular_frames: int
    #: The two-frame velocity bounds (m/s; None where no picked frame has a step before it,
    #: or, for the Bayesian one, without priors).
    crb_v_mps: float | None = None
    bcrb_v_mps: float | None = None


def bayesian_bound(fims: list[F64], prior_info: NDArray | None) -> float | None:
    """``sqrt(mean_k trace((F_k + J_p)^-1))`` (None without a prior)."""
    if prior_info is None:
        return None
    J = np.asarray(prior_info, np.float64)
    return math.sqrt(float(np.mean([np.trace(np.linalg.inv(F + J)) for F in fims])))


def _frame(rig, t: float, cam, exposure_s: float | None, pose: NDArray | None):
    """``sim.crb.frame_fisher`` at time ``t``, with the colour camera at ``pose`` if given."""
    from sim import crb

    if pose is None:
        return crb.frame_fisher(rig, t, sample_camera=cam, exposure_s=exposure_s)
    o = crb.CrbOptions()
    jac = crb.texture_jacobian(rig.transport, rig.person.pose(t), o.step_m)
    return crb.view_fisher(rig.scene, rig.transport, rig.renderer, rig.color_sensor,
                           np.asarray(pose, np.float64), jac, cam, exposure_s, rig.detail, o, t)


def velocity_bounds(fims: list[F64], prev_fims: list[F64 | None], dts: list[float],
                    prior_info: NDArray | None = None, velocity_prior_info: NDArray | None = None
                    ) -> tuple[float | None, float | None]:
    """(frame-pair CRB, Bayesian bound) on the velocity (m/s), RMS over the frames that have a
    step before them (``prev_fims[k]`` not None); None where none has, and a Bayesian bound
    only with both priors."""
    from sim.crb import velocity_bound_sq

    pairs = [(F, P, dt) for F, P, dt in zip(fims, prev_fims, dts, strict=True) if P is not None]
    if not pairs:
        return None, None
    crb = math.sqrt(float(np.mean([velocity_bound_sq(F, P, dt) for F, P, dt in pairs])))
    if prior_info is None or velocity_prior_info is None:
        return crb, None
    bcrb = math.sqrt(float(np.mean([velocity_bound_sq(F, P, dt, prior_info, velocity_prior_info)
                                    for F, P, dt in pairs])))
    return crb, bcrb


def trial_bound(rig, episode: int, times: list[float], resolution: tuple[int, int] | None,
                prior_info: NDArray | None = None, poses: list[NDArray] | None = None,
                prev: list[tuple[float, NDArray | None] | None] | None = None,
                velocity_prior_info: NDArray | None = None) -> TrialBound:
    """The bounds of one trial at ``times`` (s) of its rig; ``poses`` (one colour-camera
    ``world_from_camera`` per time, e.g. the episode's stored ones) replace the rig's camera
    trajectory, and the exposure is then metered at the first of them (the t = 0 frame the
    generator metered on is not stored). ``prev`` (one per time: the step before it as
    ``(time, pose or None)``, or None for a trial's first step) adds the velocity bounds."""
    cam = rig.color_camera.scaled(*resolution) if resolution else None
    if poses is not None and len(poses) != len(times):
        raise ValueError(f"{len(poses)} poses for {len(times)} times")
    if prev is not None and len(prev) != len(times):
        raise ValueError(f"{len(prev)} previous steps for {len(times)} times")
    if poses is None:
        first = _frame(rig, 0.0, cam, None, None)  # the episode's metered exposure
    else:
        first = _frame(rig, float(times[0]), cam, None, poses[0])
    frames = [_frame(rig, float(t), cam, first.exposure_s, None if poses is None else poses[k])
              for k, t in enumerate(times)]
    fims = [f.fim for f in frames]
    bounds = [f.crb_m for f in frames]
    finite = [b for b in bounds if math.isfinite(b)]
    crb_m = math.sqrt(float(np.mean(np.square(bounds)))) if len(finite) == len(bounds) \
        else math.inf
    crb_v = bcrb_v = None
    if prev is not None:
        # a step before a bound frame that is itself bound (adjacent picks) is not redone:
        # a trial's camera is where the rig or its stored poses have it at that time
        done = {float(t): F for t, F in zip(times, fims, strict=True)}

        def fim_at(t: float, pose: NDArray | None) -> F64:
            if t not in done:
                done[t] = _frame(rig, t, cam, first.exposure_s, pose).fim
            return done[t]

        prev_fims = [None if p is None else fim_at(float(p[0]), p[1]) for p in prev]
        dts = [float(t) - (float(p[0]) if p is not None else math.nan)
               for t, p in zip(times, prev, strict=True)]
        crb_v, bcrb_v = velocity_bounds(fims, prev_fims, dts, prior_info, velocity_prior_info)
    return TrialBound(episode, tuple(float(t) for t in times), tuple(fims), crb_m,
                      bayesian_bound(fims, prior_info),
                      float(np.mean([f.pixels for f in frames])),
                      len(bounds) - len(finite), crb_v, bcrb_v)


def prior_information(positions: list[NDArray]) -> F64:
    """Inverse covariance (1/m^2) of the person's floor positions over trials."""
    p = np.concatenate([np.asarray(x, np.float64)[:, :2] for x in positions])
    cov = np.cov(p.T) if len(p) > 2 else np.eye(2)
    return np.linalg.inv(cov + 1e-9 * np.eye(2))


def pick_steps(n: int, frames: int) -> list[int]:
    """``frames`` step indices spread evenly over a trial of ``n`` steps (all if fewer)."""
    if frames >= n:
        return list(range(n))
    return np.unique(np.linspace(0, n - 1, frames).round().astype(int)).tolist()


def pick_times(t: NDArray, frames: int) -> list[float]:
    """``frames`` step times spread evenly over a trial (all if it has fewer)."""
    t = np.asarray(t, np.float64)
    return t[pick_steps(len(t), frames)].tolist()
