"""Keyframes from a wheel-odometry stream, the odometry between them, and the trajectory at
every odometry stamp once the keyframes are optimised. Plain numpy.

The odometry stream gives the base pose in the odom frame with its accumulated covariance
(x, y, yaw in the odom frame). Between two stamps the increment is the relative pose in the
earlier pose's frame; its covariance is what the stream's covariance gained in between
(Sigma_j - F Sigma_i F^T, F the Jacobian of composing a pose with a fixed increment),
rotated into the earlier frame, its negative part dropped and a floor of 1 mm / 0.03 deg added.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from slam.errors import RecordError, check_settings
from slam.types import Odometry, Pose2D, Trajectory2D, wrap_angle_rad

# the smallest increment covariance used (1 mm, 0.03 deg): a stream whose covariance does not
# grow consistently (Sigma_j < F Sigma_i F^T) must not make the odometry factors rigid
_MIN_VARIANCES = np.array([1e-6, 1e-6, 2.5e-7])


@dataclass(frozen=True)
class KeyframeSettings:
    """A frame becomes a keyframe when the robot moved this far or turned this much since the
    last keyframe."""

    min_distance_m: float = 0.3
    min_rotation_deg: float = 5.0

    def __post_init__(self) -> None:
        check_settings(
            "keyframe settings",
            (
                (self.min_distance_m >= 0, "min_distance_m must be >= 0"),
                (self.min_rotation_deg >= 0, "min_rotation_deg must be >= 0"),
            ),
        )


def dead_reckoning(odometry: Sequence[Odometry]) -> Trajectory2D:
    """The odometry stream as a trajectory: every message's odom -> base_link pose."""
    return Trajectory2D(
        np.array([o.stamp_ns for o in odometry], np.int64), np.array([o.pose_odom_base.as_array() for o in odometry])
    )


class OdometryTrack:
    """An odometry stream as arrays: (N,) stamps, (N, 3) poses, (N, 3, 3) covariances, with
    interpolation at any stamp inside it."""

    def __init__(self, odometry: Sequence[Odometry]) -> None:
        if len(odometry) < 2:
            raise RecordError(f"odometry: need at least 2 messages, got {len(odometry)}")
        self.stamps_ns = np.array([o.stamp_ns for o in odometry], np.int64)
        if np.any(np.diff(self.stamps_ns) <= 0):
            raise RecordError("odometry: stamps must increase")
        poses = np.array([o.pose_odom_base.as_array() for o in odometry])
        poses[:, 2] = np.unwrap(poses[:, 2])
        self.poses = poses
        self.covariances = np.array([o.covariance for o in odometry])
        self._stamps = self.stamps_ns.tolist()

    def covers(self, stamp_ns: int) -> bool:
        return bool(self.stamps_ns[0] <= stamp_ns <= self.stamps_ns[-1])

    def at(self, stamp_ns: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(3,) pose (yaw unwrapped) and (3, 3) covariance at a stamp, linearly interpolated."""
        if not self.covers(stamp_ns):
            raise RecordError(f"stamp {stamp_ns} is outside the odometry ({self.stamps_ns[0]}..{self.stamps_ns[-1]})")
        j = bisect.bisect_left(self._stamps, int(stamp_ns))
        if self._stamps[j] == stamp_ns:
            return self.poses[j].copy(), self.covariances[j].copy()
        i = j - 1
        w = (stamp_ns - self._stamps[i]) / (self._stamps[j] - self._stamps[i])
        return (1 - w) * self.poses[i] + w * self.poses[j], (1 - w) * self.covariances[i] + w * self.covariances[j]


def _between(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """(3,) pose b in the frame of pose a (``Pose2D.between``)."""
    return Pose2D(*a).between(Pose2D(*b)).as_array()


def odometry_increment(
    pose_a: NDArray[np.float64], cov_a: NDArray[np.float64], pose_b: NDArray[np.float64], cov_b: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The increment from a to b in a's frame and its (3, 3) covariance (see the module)."""
    f = np.array([[1.0, 0.0, -(pose_b[1] - pose_a[1])], [0.0, 1.0, pose_b[0] - pose_a[0]], [0.0, 0.0, 1.0]])
    gained = cov_b - f @ cov_a @ f.T
    c, s = math.cos(pose_a[2]), math.sin(pose_a[2])
    rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    local = rot @ (0.5 * (gained + gained.T)) @ rot.T
    values, vectors = np.linalg.eigh(local)
    local = vectors @ np.diag(np.maximum(values, 0.0)) @ vectors.T + np.diag(_MIN_VARIANCES)
    return _between(pose_a, pose_b), local


def is_keyframe(last_pose: NDArray[np.float64] | None, pose: NDArray[np.float64], settings: KeyframeSettings) -> bool:
    if last_pose is None:
        return True
    moved = math.hypot(pose[0] - last_pose[0], pose[1] - last_pose[1])
    turned = abs(float(wrap_angle_rad(pose[2] - last_pose[2])))
    return moved >= settings.min_distance_m or turned >= math.radians(settings.min_rotation_deg)


def _wrapped_poses(xyyaw: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """(N, 3) poses as ``Pose2D`` holds them: x, y and the yaw wrapped, each (N,); a pose that
    is not finite is the ``RecordError`` its ``Pose2D`` would raise."""
    xyyaw = np.asarray(xyyaw, np.float64)
    for column, name in enumerate(("x_m", "y_m", "yaw_rad")):
        bad = np.flatnonzero(~np.isfinite(xyyaw[:, column]))
        if len(bad):
            raise RecordError(f"{name} must be finite, got {xyyaw[bad[0], column]!r}")
    return xyyaw[:, 0], xyyaw[:, 1], wrap_angle_rad(xyyaw[:, 2])


def _cos_sin(yaw_rad: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(N,) cos and sin of each yaw by ``math`` (``Pose2D``'s, to the bit: numpy's own may
    round differently on some processors)."""
    return np.array([math.cos(v) for v in yaw_rad]), np.array([math.sin(v) for v in yaw_rad])


def _composed(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, 3) ``Pose2D(*a[n]).compose(Pose2D(*b[n]))`` for every n, the same to the bit."""
    ax, ay, ayaw = _wrapped_poses(a)
    bx, by, byaw = _wrapped_poses(b)
    c, s = _cos_sin(ayaw)
    return np.column_stack([ax + c * bx - s * by, ay + s * bx + c * by, wrap_angle_rad(ayaw + byaw)])


def _betweens(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, 3) ``_between(a[n], b[n])`` for every n (b[n] in the frame of a[n]), the same to the bit."""
    ax, ay, ayaw = _wrapped_poses(a)
    c, s = _cos_sin(ayaw)
    inverse = np.column_stack([-c * ax - s * ay, s * ax - c * ay, -ayaw])
    return _composed(inverse, b)


# a turn counts as the travel of the wheels of a robot 1 m wide turning in place: 0.5 m a radian
_TURN_M_PER_RAD = 0.5


def _progress_m(poses_xyyaw: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N,) the odometry's progress to each of its poses (N, 3) from the first: the path's
    length plus its turning (``_TURN_M_PER_RAD``), m."""
    d = np.diff(poses_xyyaw, axis=0)
    step = np.hypot(d[:, 0], d[:, 1]) + _TURN_M_PER_RAD * np.abs(wrap_angle_rad(d[:, 2]))
    return np.concatenate([[0.0], np.cumsum(step)])


def _blend_weights(
    track: OdometryTrack, kf_stamps: NDArray[np.int64], n: NDArray[np.int64], j: NDArray[np.int64]
) -> NDArray[np.float64]:
    """How far into its keyframe interval ``j`` (from keyframe j to j + 1) each odometry stamp
    ``n`` (indices into ``track``) lies: 0 at keyframe j, 1 at j + 1, by the odometry's progress
    (``_progress_m``, between stamps linear as the track's poses are): the wheels' errors accrue
    as they turn, a slip all at once where they read it; by time where the odometry did not move."""
    stamps = track.stamps_ns
    since = (stamps - stamps[0]).astype(np.float64)
    progress = _progress_m(track.poses)
    at_kf = np.interp((kf_stamps - stamps[0]).astype(np.float64), since, progress)
    span = at_kf[j + 1] - at_kf[j]
    by_time = (stamps[n] - kf_stamps[j]) / (kf_stamps[j + 1] - kf_stamps[j])
    moved = span > 0.0
    return np.where(moved, (progress[n] - at_kf[j]) / np.where(moved, span, 1.0), by_time)


def trajectory_at_odometry(
    track: OdometryTrack, keyframe_stamps_ns: NDArray[np.int64], keyframe_poses: NDArray[np.float64]
) -> Trajectory2D:
    """The trajectory at every odometry stamp: each stamp takes the optimised pose of the
    keyframe before it composed with the odometry since, and the correction between that and
    the next keyframe's optimised pose is blended in over the interval in proportion to the
    odometry's progress (``_blend_weights``; so the trajectory is continuous). Before the first
    keyframe: its pose and the odometry before it. All stamps at once, the same to the bit as
    composing ``Pose2D`` stamp by stamp."""
    kf_stamps = np.asarray(keyframe_stamps_ns, np.int64)
    kf_poses = np.asarray(keyframe_poses, np.float64)
    if len(kf_stamps) == 0:
        raise RecordError("no keyframes")
    kf_odom = np.array([track.at(int(s))[0] for s in kf_stamps])
    stamps = track.stamps_ns
    k = np.searchsorted(kf_stamps, stamps, side="right") - 1
    i = np.maximum(k, 0)
    out = _composed(kf_poses[i], _betweens(kf_odom[i], track.poses))
    # the correction each keyframe interval blends in: the next keyframe against where its
    # odometry from this one reaches
    reached = _composed(kf_poses[:-1], _betweens(kf_odom[:-1], kf_odom[1:]))
    error = np.column_stack([kf_poses[1:, :2] - reached[:, :2], wrap_angle_rad(kf_poses[1:, 2] - reached[:, 2])])
    blended = (k >= 0) & (k < len(kf_stamps) - 1)
    n, j = np.flatnonzero(blended), k[blended]
    out[n] = out[n] + _blend_weights(track, kf_stamps, n, j)[:, None] * error[j]
    out[:, 2] = wrap_angle_rad(out[:, 2])
    return Trajectory2D(stamps.copy(), out)


def sensor_adjoint(sensor_xy_m: tuple[float, float]) -> NDArray[np.float64]:
    """(3, 3) how a perturbation of the base pose moves a sensor mounted at ``sensor_xy_m``
    (m, base frame, the base's heading): ``Ad(T^-1)`` of the mount T in GTSAM's Pose2 tangent
    [x, y, yaw], so that (base * Exp(xi)) * T = (base * T) * Exp(Ad @ xi)."""
    sx, sy = (float(v) for v in sensor_xy_m)
    return np.array([[1.0, 0.0, -sy], [0.0, 1.0, sx], [0.0, 0.0, 1.0]])


def sensor_pose(base_xyyaw: NDArray[np.float64], sensor_xy_m: tuple[float, float]) -> NDArray[np.float64]:
    """(3,) the pose of a sensor mounted at ``sensor_xy_m`` on a base at ``base_xyyaw``."""
    return Pose2D(*base_xyyaw).compose(Pose2D(*sensor_xy_m, 0.0)).as_array()


def base_pose(sensor_xyyaw: NDArray[np.float64], sensor_xy_m: tuple[float, float]) -> NDArray[np.float64]:
    """``sensor_pose``'s inverse: (3,) the base's pose from its sensor's."""
    return Pose2D(*sensor_xyyaw).compose(Pose2D(*sensor_xy_m, 0.0).inverse()).as_array()


def sensor_increment(
    increment_xyyaw: NDArray[np.float64], covariance: NDArray[np.float64], sensor_xy_m: tuple[float, float]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """An increment of the base (in the earlier base frame) and its (3, 3) covariance as the
    sensor's: T^-1 * increment * T, and Ad(T^-1) covariance Ad(T^-1)^T (``sensor_adjoint``)."""
    mount = Pose2D(*sensor_xy_m, 0.0)
    moved = mount.inverse().compose(Pose2D(*increment_xyyaw)).compose(mount).as_array()
    ad = sensor_adjoint(sensor_xy_m)
    return moved, ad @ np.asarray(covariance, np.float64) @ ad.T
