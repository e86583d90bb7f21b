"""The stereo MSCKF: sensor packets in, ``PoseEstimate`` per stereo frame out.

One frame's step: validate the packet (``InputError`` before any state changes) -> buffer IMU
-> front-end (KLT with the gyro rotation prior) -> [initialise] -> propagate to the frame
time -> clone the pose -> store observations -> update with features that ended (lost) and,
once the window is full, with features seen in the oldest clone, which is then marginalised
-> health check (flag / re-initialise) -> estimate.

Window policy (OpenVINS-like): a feature used in an update gives up all its observations
(no measurement is used twice); a feature still tracked starts collecting anew.

Output frame: the VIO's world frame, z up; origin and yaw are the body's at initialisation
unless ``initial_pose`` (world_from_body at the first frame) is given (see ``initializer``).
``PoseEstimate.covariance`` is over (world-frame rotation error, position).
While the filter (re-)initialises, estimates are flagged (``healthy=False``) and carry the
last known pose with a covariance of 1e6 on the diagonal: no number to trust.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray
from threadpoolctl import ThreadpoolController

from perception.camera import StereoRig
from perception.errors import ConfigError, InputError
from perception.geometry import se3
from perception.types import ImuSample, PoseEstimate, SensorPacket
from perception.vio.features import FeatureFrame
from perception.vio.frontend import StereoFrontend
from perception.vio.health import HealthMonitor
from perception.vio.initializer import moving_init, static_init
from perception.vio.inputs import check_features, check_packet, imu_arrays
from perception.vio.options import VioOptions
from perception.vio.propagator import ImuBuffer, propagate
from perception.vio.so3 import exp_so3
from perception.vio.state import FilterState
from perception.vio.updater import FeatureTrack, MsckfUpdater, UpdateStats

log = logging.getLogger(__name__)

F64 = NDArray[np.float64]
UNKNOWN_COV = np.eye(6) * 1e6
_BLAS: ThreadpoolController | None = None


def _single_threaded_blas():
    """A context with BLAS on one thread: the filter's matrices are small (~100 x 100), and
    multi-threaded BLAS on them is 10-60x slower on a busy machine (measured: QR of 600 x 87
    2.7 ms single-threaded, 60 ms with 2 contended threads)."""
    global _BLAS
    if _BLAS is None:
        _BLAS = ThreadpoolController()
    return _BLAS.limit(limits=1, user_api="blas")


class StereoMsckf:
    """Stereo visual-inertial odometry (MSCKF) for one rectified stereo rig on the IMU body."""

    def __init__(self, rig: StereoRig, options: VioOptions | None = None,
                 initial_pose: F64 | None = None) -> None:
        if not rig.baseline_m > 0:
            raise ConfigError(f"stereo rig: baseline_m must be positive, got {rig.baseline_m}")
        self.rig = rig
        self.opt = options or VioOptions()
        if initial_pose is not None:
            initial_pose = np.asarray(initial_pose, dtype=float)
            if initial_pose.shape != (4, 4) or not np.all(np.isfinite(initial_pose)):
                raise InputError("initial_pose: expected a finite 4x4 world_from_body matrix")
        self.initial_pose = initial_pose
        u = self.opt.update
        f = 0.5 * (rig.left.fx + rig.left.fy)
        T = rig.body_from_left
        self.updater = MsckfUpdater(
            T[:3, :3], T[:3, 3], rig.baseline_m, u.pixel_noise_px / f, u.chi2_quantile,
            u.min_depth_m, u.max_depth_m, u.triangulation_iterations,
            u.max_reprojection_px / f, fej=(u.consistency == "fej"),
            max_dof=4 * (self.opt.window.max_clones + 2))
        self.frontend = StereoFrontend(rig, self.opt.frontend)
        self.health = HealthMonitor(self.opt.health)
        self.imu = ImuBuffer()
        self.last_packet_t: float | None = None
        self.last_frame_t: float | None = None
        self.frame_dts: deque[float] = deque(maxlen=20)
        self.reinit_count = 0
        self.last_stats = UpdateStats()
        self.last_healthy: tuple[float, F64, F64] | None = None  # (t, pose, velocity)
        self._restart(initial_pose, reinit=False)

    # ------------------------------------------------------------------ lifecycle
    def _restart(self, anchor: F64 | None, reinit: bool) -> None:
        self.state: FilterState | None = None
        self.tracks: dict[int, FeatureTrack] = {}
        self.init_frames: deque[FeatureFrame] = deque(maxlen=self.opt.init.moving_window_frames)
        self.anchor = anchor
        self.reinit = reinit
        self.health.reset()
        self.last_pose = anchor if anchor is not None else np.eye(4)

    @property
    def initialized(self) -> bool:
        """Whether the filter is running (not waiting to (re-)initialise)."""
        return self.state is not None

    # ------------------------------------------------------------------ inputs
    def process(self, packet: SensorPacket) -> PoseEstimate | None:
        """Consume one packet; returns an estimate for its stereo frame (None without one)."""
        t_imu, gyro, accel = check_packet(packet, self.rig, self.last_packet_t,
                                          self.last_frame_t, self._last_imu_t())
        self.last_packet_t = float(packet.t)
        self.imu.extend(t_imu, gyro, accel)
        if packet.stereo is None:
            return None
        t = float(packet.stereo.t)
        with _single_threaded_blas():
            features = self.frontend.process(packet.stereo, self._camera_rotation_prior(t))
            return self._step(features)

    def process_features(self, imu: Sequence[ImuSample], features: FeatureFrame
                         ) -> PoseEstimate:
        """Consume IMU samples and an externally tracked feature frame (no images)."""
        check_features(features, self.last_frame_t)
        t_imu, gyro, accel = imu_arrays(imu, self._last_imu_t(), float(features.t), "imu")
        self.imu.extend(t_imu, gyro, accel)
        with _single_threaded_blas():
            return self._step(features)

    def _last_imu_t(self) -> float | None:
        return float(self.imu.t[-1]) if len(self.imu) else None

    def _camera_rotation_prior(self, t: float) -> F64 | None:
        """cur_from_prev left-camera rotation from the gyro since the last frame."""
        if self.last_frame_t is None or len(self.imu) < 1:
            return None
        bg = self.state.imu.bg if self.state is not None else np.zeros(3)
        tk, gyro, _, _ = self.imu.knots(self.last_frame_t, t)
        w = 0.5 * (gyro[1:] + gyro[:-1]) - bg
        dR = np.eye(3)
        for step in exp_so3(w * np.diff(tk)[:, None]):
            dR = dR @ step
        R_bc = self.rig.body_from_left[:3, :3]
        return R_bc.T @ dR.T @ R_bc

    # ------------------------------------------------------------------ one frame
    def _step(self, ff: FeatureFrame) -> PoseEstimate:
        t = float(ff.t)
        notes: list[str] = []
        if self.last_frame_t is not None:
            dt = t - self.last_frame_t
            if len(self.frame_dts) >= 5 and dt > 1.5 * float(np.median(self.frame_dts)):
                notes.append(f"frame gap {dt:.3f} s")
            else:
                self.frame_dts.append(dt)
        self.last_frame_t = t
        healthy = True
        if self.state is None:
            if not self._initialise(ff):
                keep = t - self.opt.init.static_window_s - 0.1
                self.imu.drop_before(min(keep, self.init_frames[0].t))
                return self._unknown(t, "initialising: " + ("re-initialising after divergence"
                                                            if self.reinit else
                                                            "waiting for a still IMU or motion"))
            notes.append("re-initialised" if self.reinit else "initialised")
        else:
            prop = propagate(self.state, self.imu, t, self.opt.imu,
                             fej=self.opt.update.consistency == "fej")
            if prop.max_gap_s > self.opt.imu.max_bridged_gap_s:
                return self._diverge(t, f"imu gap {prop.max_gap_s:.3f} s too long to bridge")
            if prop.max_gap_s > self.opt.imu.max_gap_s:
                notes.append(f"imu gap {prop.max_gap_s:.3f} s bridged")
                healthy = False
        self.imu.drop_before(t)
        stats = self._visual_update(ff)
        self.last_stats = stats
        verdict = self.health.check(self.state, stats, len(ff))
        if verdict.diverged:
            return self._diverge(t, verdict.reason)
        if not verdict.healthy:
            notes.append(verdict.reason)
            healthy = False
        return self._estimate(t, healthy, "; ".join(notes) if notes else "ok")

    def _anchor_at(self, t: float) -> tuple[F64 | None, tuple[float, float] | None]:
        """The pose to initialise at ``t`` from, and how well it is known.

        First start: the user's initial pose (or none: the world frame starts here). After a
        divergence: the last healthy estimate moved on at its velocity to ``t`` (a guess, so
        its sigma grows with the time since: unknown accelerations of ~2 m/s^2, yaw rates of
        ~0.3 rad/s)."""
        if not self.reinit or self.last_healthy is None:
            return self.anchor, None
        t_h, T_h, v_h = self.last_healthy
        dt = max(t - t_h, 0.0)
        T = T_h.copy()
        T[:3, 3] += v_h * dt
        return T, (0.05 + 0.05 * dt + dt * dt, 0.02 + 0.3 * dt)

    def _initialise(self, ff: FeatureFrame) -> bool:
        self.init_frames.append(ff)
        st = static_init(self.imu, float(ff.t), self.opt.init, *self._anchor_at(float(ff.t)))
        if st is None and len(self.init_frames) == self.init_frames.maxlen:
            t0 = float(self.init_frames[0].t)
            st = moving_init(list(self.init_frames), self.imu, self.rig, self.opt.init,
                             *self._anchor_at(t0), sigma_norm=self.updater.sigma)
        if st is None:
            return False
        self.state = st
        self.init_frames.clear()
        return True

    def _visual_update(self, ff: FeatureFrame) -> UpdateStats:
        state = self.state
        clone = state.augment()
        fid = clone.frame_id
        for i, l, r in zip(ff.ids.tolist(), ff.left, ff.right):
            tr = self.tracks.get(i)
            if tr is None:
                tr = self.tracks[i] = FeatureTrack(i)
            tr.frames.append(fid)
            tr.left.append(l)
            tr.right.append(r)
        current = set(ff.ids.tolist())
        min_len = self.opt.window.min_track_length
        use: list[FeatureTrack] = []
        for i in [i for i in self.tracks if i not in current]:
            tr = self.tracks.pop(i)
            if len(tr) >= min_len:
                use.append(tr)
        marg = len(state.clones) > self.opt.window.max_clones
        consumed: list[FeatureTrack] = []
        if marg:
            oldest = state.clones[0].frame_id
            for tr in self.tracks.values():
                if tr.frames and tr.frames[0] == oldest:
                    if len(tr) >= min_len:
                        use.append(tr)
                        consumed.append(tr)
                    else:
                        del tr.frames[0], tr.left[0], tr.right[0]
        stats = self.updater.update(state, use)
        for tr in consumed:  # used: never reuse these measurements
            tr.frames.clear()
            tr.left.clear()
            tr.right.clear()
        if marg:
            state.marginalize(0)
        return stats

    # ------------------------------------------------------------------ outputs
    def _estimate(self, t: float, healthy: bool, status: str) -> PoseEstimate:
        s = self.state.imu
        pose = se3(s.R, s.p)
        if healthy:
            self.last_pose = pose
            self.last_healthy = (t, pose, s.v.copy())
        return PoseEstimate(t, pose, s.v.copy(), self.state.pose_covariance(), healthy, status)

    def _unknown(self, t: float, status: str) -> PoseEstimate:
        return PoseEstimate(t, self.last_pose.copy(), np.zeros(3), UNKNOWN_COV.copy(), False,
                            status)

    def _diverge(self, t: float, reason: str) -> PoseEstimate:
        log.warning("VIO at t=%.2f s: %s; re-initialising", t, reason)
        self.reinit_count += 1
        anchor = self.last_pose
        self._restart(anchor, reinit=True)
        return self._unknown(t, f"{reason}: re-initialising")
