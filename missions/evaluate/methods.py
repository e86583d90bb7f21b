"""The methods of the table: ours and its ablations, the baselines, the room-centre reference.

Ours runs the NLOS-Patch network once per trial on every usable stored plane of every step
(several steps packed per sequence; the attention is block-diagonal per plane, so a plane's
estimate does not depend on what it is packed with), and every variant below is a fusion of
those per-plane estimates (``perception.fusion``):

- ``ours``: all planes, inverse-variance weighted least squares with outlier rejection, then
  the constant-velocity Kalman filter with position and velocity (DPP-T) measurements;
- ``ours_one_plane``: the first plane the network reads only, same tracker;
- ``ours_no_velocity``: a network trained without the velocity loss when one is given
  (``--checkpoint-no-velocity``), else the same network with the fusion ignoring the velocity
  stream; either way the Kalman filter gets positions only (its velocity is then the filter's);
- ``ours_no_optimisation``: the mean of the first three planes read per step, no weighting,
  no tracking (the paper's "w/o optimization");
- ``ours_paper_fusion``: the paper's optimisation (largest plane as reference, the second and
  third reflected across their planes when that agrees better), per step, no tracking -- the
  paper's pipeline as published;
- ``ours_no_tracking`` (extra): our weighted fusion per step without the Kalman filter, which
  splits "fusion better than averaging" into the combination and the tracking;
- ``planes_k``: ``ours`` fed only the first ``k`` planes read (the paper's planes figure).

Reading order: the network's ``plane_order`` option (perception.nlos.selection): the paper
ranks planes by size ("the three largest"), ``hidden_first`` puts the walls facing and nearest
the hidden room first (they carry ~100x the person's signal of the hall's walls in our
scenes); the evaluation follows the network, and records which (``checkpoint.plane_order``).
Within the three planes, the paper's fusion still takes the largest as its reference.

The hidden room's centre (``room_center`` of the episode, what a floor plan gives) is handed to
the network per trial: a ``center_offset`` network predicts the person's offset from it (a
zero output is then the room-centre reference), as the learned baselines do (their target is
``(X - room_centre) / room_size``, perception.baselines.frames), so every learned method gets
the same information about the room.

A step before the first estimate (or with no usable plane before the track starts) answers
the hidden room's centre with zero velocity, so every method is scored on every step.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from missions.evaluate.episodes import EvalEpisode
from perception.fusion import FusionOptions, PersonFuser
from perception.types import PlaneEstimate, PlanePatch

F64 = NDArray[np.float64]

#: Steps packed into one network call (bounds the sequence length, not the result).
STEPS_PER_CALL = 8


@dataclass(frozen=True)
class Variant:
    """One of our rows: a fusion of the per-plane estimates."""

    name: str
    label: str
    fusion: dict[str, Any] = field(default_factory=dict)
    max_planes: int | None = None
    #: Which network's estimates: the main one or the no-velocity one (if given).
    network: str = "main"


VARIANTS: tuple[Variant, ...] = (
    Variant("ours", "All planes"),
    Variant("ours_one_plane", "One plane", {"mode": "largest"}, max_planes=1),
    Variant("ours_no_velocity", "w/o velocity", {"use_velocity": False}, network="no_velocity"),
    Variant("ours_no_optimisation", "w/o optimisation", {"mode": "mean3", "track": False},
            max_planes=3),
    Variant("ours_paper_fusion", "Paper's fusion", {"mode": "paper", "track": False},
            max_planes=3),
    Variant("ours_no_tracking", "w/o tracking (extra)", {"track": False}),
)


def planes_variant(k: int) -> Variant:
    """``ours`` fed the first ``k`` planes of each step in reading order."""
    return Variant(f"planes_{k}", f"{k} planes", max_planes=k)


def reading_order(estimator: Any) -> str:
    """The order the network reads a step's planes in (its ``plane_order`` option:
    ``hidden_first`` or the paper's ``largest``; networks without the option: ``largest``)."""
    return str(getattr(getattr(estimator, "opts", None), "plane_order", "largest"))


def order_planes(planes: Sequence[PlanePatch], order: str, hidden_center: NDArray
                 ) -> list[PlanePatch]:
    """A step's planes in reading order (perception.nlos.selection; ``largest``: by valid
    pixels, as the paper ranks them)."""
    if len(planes) < 2:
        return list(planes)
    from perception.nlos.selection import plane_order

    idx = plane_order(np.stack([p.world_from_plane for p in planes]),
                      np.array([p.size_m for p in planes], np.float64),
                      np.array([int(p.valid.sum()) for p in planes]),
                      hidden_center if order == "hidden_first" else None)
    return [planes[i] for i in idx]


def plane_estimates(estimator: Any, episode: EvalEpisode) -> list[list[PlaneEstimate]]:
    """The network's estimates for every usable plane of every step, in the network's reading
    order (so "one plane", "the three planes" and the planes study take the planes it reads
    first)."""
    if hasattr(estimator, "set_hidden_center"):
        # a ``center_offset`` network predicts the offset from the hidden room's centre, which
        # the episode records (the scene's floor plan gives it at run time); others ignore it
        estimator.set_hidden_center(episode.room_center)
    order = reading_order(estimator)
    usable = [order_planes([p for p in step if estimator.usable(p)], order, episode.room_center)
              for step in episode.planes]
    out: list[list[PlaneEstimate]] = [[] for _ in usable]
    order = [s for s, step in enumerate(usable) if step]
    for i in range(0, len(order), STEPS_PER_CALL):
        chunk = order[i:i + STEPS_PER_CALL]
        for s, est in zip(chunk, estimator.estimate_steps([usable[s] for s in chunk])):
            out[s] = list(est)  # input order: the reading order
    return out


def fuse(variant: Variant, t: Sequence[float], estimates: Sequence[Sequence[PlaneEstimate]],
         room_center: NDArray, base: FusionOptions | None = None) -> tuple[F64, F64]:
    """Positions and velocities (S, 2) of a variant over a trial."""
    opts = (base or FusionOptions()).model_copy(update=variant.fusion)
    fuser = PersonFuser(FusionOptions.model_validate(opts.model_dump()))
    pos = np.tile(np.asarray(room_center, np.float64), (len(t), 1))
    vel = np.zeros((len(t), 2))
    for s, (ts, est) in enumerate(zip(t, estimates)):
        chosen = list(est)[: variant.max_planes] if variant.max_planes else list(est)
        out = fuser.update(float(ts), chosen)
        if out is not None:
            pos[s], vel[s] = out.position[:2], out.velocity[:2]
    return pos, vel


def room_centre(episode: EvalEpisode) -> tuple[F64, F64]:
    """The reference any tracker must beat: always the hidden room's centre, standing still."""
    return (np.tile(episode.room_center, (episode.steps, 1)), np.zeros((episode.steps, 2)))


def room_prior(offsets: dict[int, tuple[NDArray, NDArray, NDArray]]
               ) -> dict[int, tuple[F64, F64]]:
    """A reference for what a learned method gets from the room alone: per trial, the room's
    centre plus the mean offset from it of the people in the *other* trials (leave one out),
    standing still. ``offsets``: trial -> (offsets (S, 2), velocities, room centre (2,)).
    A method that does not beat it has learned where people tend to walk, not this person."""
    total = sum((np.asarray(o, np.float64).sum(0) for o, _, _ in offsets.values()), np.zeros(2))
    count = sum(len(o) for o, _, _ in offsets.values())
    out = {}
    for i, (o, _, centre) in offsets.items():
        rest = count - len(o)
        mean = (total - np.asarray(o, np.float64).sum(0)) / rest if rest else np.zeros(2)
        out[i] = (np.tile(np.asarray(centre, np.float64) + mean, (len(o), 1)),
                  np.zeros((len(o), 2)))
    return out


def background_centroid(episode: EvalEpisode) -> tuple[F64, F64]:
    """The non-learned baseline (perception.baselines.centroid)."""
    from perception.baselines.centroid import centroid_positions
    from perception.baselines.infer import finite_difference_velocity

    pos = centroid_positions(episode.planes, episode.room_center, episode.room_size)
    return pos, finite_difference_velocity(episode.t, pos)


def learned_baseline(net: Any, episode: EvalEpisode) -> tuple[F64, F64]:
    """A learned full-frame baseline on the episode's frames."""
    from perception.baselines.frames import read_frame_episode
    from perception.baselines.infer import predict_episode

    fe = read_frame_episode(episode.path, episode.index, net.opts.input_size)
    return predict_episode(net, fe)
