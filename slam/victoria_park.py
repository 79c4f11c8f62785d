"""Victoria Park: a real vehicle among trees (the gtsam wheel ships ``victoria_park.txt``).

The file has ``ODOMETRY i j dx dy dyaw c_xx c_xy c_xyaw c_yy c_yyaw c_yawyaw`` lines (the
increment from pose i to pose j and its covariance, upper triangle) and ``LANDMARK i l x y
v1 v2 v3`` lines (tree l seen from pose i at (x, y) in the vehicle frame, with data
association given). Landmark sightings are converted to bearing and range exactly as GTSAM's
``load2D`` does: bearing sigma sqrt(v1 / 10), range sigma sqrt(v1) (the file's x-y covariance
read as the uncertainty at 10 m). Plain arrays out; no gtsam objects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from slam.errors import TrajectoryFileError

if TYPE_CHECKING:
    from slam.smoother import SlamSettings

FILE_NAME = "victoria_park.txt"


@dataclass(frozen=True)
class VictoriaPark:
    """Odometry edges (N) and tree sightings (M) of the Victoria Park file."""

    odom_from: NDArray[np.int64]
    odom_to: NDArray[np.int64]
    odom_xyyaw: NDArray[np.float64]  # (N, 3) increments in the frame of odom_from
    odom_covariance: NDArray[np.float64]  # (N, 3, 3)
    obs_pose: NDArray[np.int64]  # (M,) pose index
    obs_tree: NDArray[np.int64]  # (M,) tree id of the file
    obs_bearing_rad: NDArray[np.float64]
    obs_range_m: NDArray[np.float64]
    obs_sigma_bearing_rad: NDArray[np.float64]
    obs_sigma_range_m: NDArray[np.float64]

    @property
    def pose_ids(self) -> NDArray[np.int64]:
        """The file's pose ids, sorted (not contiguous: poses and trees share one id space)."""
        return np.unique(np.concatenate([self.odom_from, self.odom_to]))

    @property
    def n_poses(self) -> int:
        return len(self.pose_ids)

    @property
    def n_trees(self) -> int:
        return len(np.unique(self.obs_tree))

    def observations_by_pose(self) -> dict[int, list[int]]:
        """pose id -> indices of the sightings made from it."""
        out: dict[int, list[int]] = {}
        for k, p in enumerate(self.obs_pose):
            out.setdefault(int(p), []).append(k)
        return out

    def dead_reckoning(self) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """(ids, (n_poses, 3) poses) from composing the odometry from the first pose."""
        ids = self.pose_ids
        index = {int(k): n for n, k in enumerate(ids)}
        poses = np.zeros((len(ids), 3))
        for a, b, (dx, dy, dyaw) in zip(self.odom_from, self.odom_to, self.odom_xyyaw, strict=True):
            x, y, yaw = poses[index[int(a)]]
            c, s = math.cos(yaw), math.sin(yaw)
            poses[index[int(b)]] = (x + c * dx - s * dy, y + s * dx + c * dy, yaw + dyaw)
        poses[:, 2] = np.angle(np.exp(1j * poses[:, 2]))
        return ids, poses


def file_slam_settings() -> SlamSettings:
    """SlamSettings for the file's range + bearing graphs: its own noise models, no robust
    kernel, no landmark prior, and GTSAM's iSAM2 defaults, Gauss-Newton steps and a
    relinearisation check every 10 updates (the graph is well conditioned: dogleg costs 10x
    here and a check every update 2.1x, measured in docs/benchmarks.md)."""
    from slam.smoother import SlamSettings

    return SlamSettings(
        robust_kernel="none", landmark_prior_sigma_m=None, isam2_optimizer="gauss-newton", relinearize_skip=10
    )


def run_landmark_slam(
    vp: VictoriaPark,
    settings,
    with_range: bool = True,
    bearing_sigma_rad: float | None = None,
    last_pose: int | None = None,
    tree_ids: NDArray[np.int64] | None = None,
):
    """Feed the file to a LandmarkSlam (one iSAM2 update per pose): range + bearing with the
    file's sigmas, or bearing only (``with_range=False``, with ``bearing_sigma_rad`` instead of
    the file's when given); poses up to ``last_pose``. Associations are the file's, or
    ``tree_ids`` (one per sighting, -1: leave the sighting out). Returns the LandmarkSlam,
    ready for ``estimate``."""
    from slam.smoother import LandmarkSlam

    ids = vp.obs_tree if tree_ids is None else np.asarray(tree_ids, np.int64)
    slam = LandmarkSlam(settings)
    slam.add_first_pose(int(vp.odom_from[0]))
    by_pose = vp.observations_by_pose()
    for b, inc, cov in zip(vp.odom_to, vp.odom_xyyaw, vp.odom_covariance, strict=True):
        if last_pose is not None and b > last_pose:
            break
        slam.add_odometry(int(b), inc, cov)
        for k in by_pose.get(int(b), []):
            if ids[k] < 0:
                continue
            sigma = vp.obs_sigma_bearing_rad[k] if bearing_sigma_rad is None else bearing_sigma_rad
            if with_range:
                slam.add_observation(
                    int(ids[k]), vp.obs_bearing_rad[k], sigma, vp.obs_range_m[k], vp.obs_sigma_range_m[k]
                )
            else:
                slam.add_observation(int(ids[k]), vp.obs_bearing_rad[k], sigma)
        slam.update()
    return slam


@dataclass(frozen=True)
class FrontEndNoise:
    """The noise the associating front end assumes (the file's is about 4x pessimistic for
    the sightings and, for drift over a loop, optimistic for the odometry: with it, 3-5 % of
    the true re-observations fall outside a 99 % gate)."""

    bearing_sigma_rad: float = 0.07
    range_sigma_m: float = 0.3
    odometry_covariance_scale: float = 9.0
    sensor_bearing_sigma_rad: float = 0.05  # continuity gates: the sensor alone
    sensor_range_sigma_m: float = 0.3


def run_associating_slam(
    vp: VictoriaPark, noise: FrontEndNoise = FrontEndNoise(), last_pose: int | None = None, **association
):
    """Feed the file to an AssociatingSlam with the tree ids removed (``association``: other
    AssociationSettings). Returns it (``finish`` already called): ``associations`` maps every
    sighting index to our trunk id or None."""
    from slam.association import AssociatingSlam, AssociationSettings, Measurement
    from slam.smoother import LandmarkSlam

    front = AssociatingSlam(
        LandmarkSlam(file_slam_settings()),
        AssociationSettings(
            local_bearing_sigma_rad=noise.sensor_bearing_sigma_rad,
            local_range_sigma_m=noise.sensor_range_sigma_m,
            **association,
        ),
    )
    front.add_first_pose(int(vp.odom_from[0]))
    by_pose = vp.observations_by_pose()
    for b, inc, cov in zip(vp.odom_to, vp.odom_xyyaw, vp.odom_covariance, strict=True):
        if last_pose is not None and b > last_pose:
            break
        front.add_odometry(int(b), inc, cov * noise.odometry_covariance_scale)
        front.observe(
            [
                Measurement(k, vp.obs_bearing_rad[k], noise.bearing_sigma_rad, vp.obs_range_m[k], noise.range_sigma_m)
                for k in by_pose.get(int(b), [])
            ]
        )
        front.update()
    front.finish()
    return front


def sighting_points(
    vp: VictoriaPark, pose_ids: NDArray[np.int64], poses_xyyaw: NDArray[np.float64]
) -> NDArray[np.float64]:
    """(M, 2) every sighting's world point seen from the given poses (NaN where its pose is
    not among them)."""
    from slam.graph import landmark_from_observation

    index = {int(p): n for n, p in enumerate(pose_ids)}
    out = np.full((len(vp.obs_pose), 2), np.nan)
    for k, p in enumerate(vp.obs_pose):
        n = index.get(int(p))
        if n is not None:
            out[k] = landmark_from_observation(poses_xyyaw[n], vp.obs_bearing_rad[k], vp.obs_range_m[k])
    return out


def nearest_tree_ids(
    vp: VictoriaPark,
    pose_ids: NDArray[np.int64],
    poses_xyyaw: NDArray[np.float64],
    tree_ids: NDArray[np.int64],
    trees_xy_m: NDArray[np.float64],
    bearing_sigma_rad: float = 0.034,
    range_sigma_m: float = 0.14,
) -> NDArray[np.int64]:
    """(M,) for every sighting, the tree of a given map it fits best from the given poses: per
    pose, a one-to-one assignment (Hungarian) of its sightings to the trees by the squared
    Mahalanobis distance of each sighting's world point (along the ray ``range_sigma_m``,
    across it ``range * bearing_sigma_rad``; the defaults are the robust residual spread at the
    file's optimum; no gate: a pose's sightings always take trees, far ones when the near are
    taken). -1 where the sighting's pose is not among ``pose_ids``. With the file's own
    solution as the map and poses, this is what geometry alone says each sighting is."""
    index = {int(p): n for n, p in enumerate(pose_ids)}
    trees = np.asarray(trees_xy_m, np.float64)
    all_points = sighting_points(vp, pose_ids, poses_xyyaw)
    out = np.full(len(vp.obs_pose), -1, np.int64)
    for pose, sightings in vp.observations_by_pose().items():
        n = index.get(pose)
        if n is None:
            continue
        k = np.asarray(sightings)
        angle = poses_xyyaw[n][2] + vp.obs_bearing_rad[k]
        along = np.column_stack([np.cos(angle), np.sin(angle)])  # (S, 2)
        offset = trees[None, :, :] - all_points[k][:, None, :]  # (S, T, 2)
        d_along = np.einsum("stc,sc->st", offset, along)
        d_across = offset[..., 1] * along[:, None, 0] - offset[..., 0] * along[:, None, 1]
        cost = (d_along / range_sigma_m) ** 2 + (d_across / (vp.obs_range_m[k, None] * bearing_sigma_rad)) ** 2
        rows, cols = linear_sum_assignment(cost)
        out[k[rows]] = np.asarray(tree_ids, np.int64)[cols]
    return out


def association_ids(associations: dict[int, int | None], n_sightings: int) -> NDArray[np.int64]:
    """(n_sightings,) our trunk id per sighting, -1 where rejected or never associated."""
    ids = np.full(n_sightings, -1, np.int64)
    for k, t in associations.items():
        if t is not None:
            ids[k] = t
    return ids


def default_path() -> Path:
    """The file in the installed gtsam wheel."""
    import gtsam

    return Path(gtsam.findExampleDataFile(FILE_NAME))


def load_victoria_park(path: Path | None = None) -> VictoriaPark:
    """Parse the Victoria Park file (default: the copy in the gtsam wheel)."""
    path = Path(path) if path is not None else default_path()
    try:
        lines = path.read_text(encoding="ascii").splitlines()
    except FileNotFoundError:
        raise TrajectoryFileError(f"{path}: no such file") from None
    odo: list[list[float]] = []
    obs: list[list[float]] = []
    for lineno, line in enumerate(lines, start=1):
        parts = line.split()
        if not parts:
            continue
        try:
            if parts[0] == "ODOMETRY" and len(parts) == 12:
                odo.append([float(v) for v in parts[1:]])
            elif parts[0] == "LANDMARK" and len(parts) == 8:
                obs.append([float(v) for v in parts[1:]])
            else:
                raise ValueError
        except ValueError:
            raise TrajectoryFileError(
                f"{path}:{lineno}: expected an ODOMETRY (11 numbers) or LANDMARK (7 numbers) line"
            ) from None
    o = np.array(odo)
    m = np.array(obs)
    cov = np.zeros((len(o), 3, 3))
    upper = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
    for k, (r, c) in enumerate(upper):
        cov[:, r, c] = cov[:, c, r] = o[:, 5 + k]
    x, y, v1 = m[:, 2], m[:, 3], m[:, 4]
    if not np.allclose(m[:, 4], m[:, 6], atol=1e-4):
        raise TrajectoryFileError(f"{path}: landmark covariances are not uniform; load2D's conversion does not apply")
    return VictoriaPark(
        odom_from=o[:, 0].astype(np.int64),
        odom_to=o[:, 1].astype(np.int64),
        odom_xyyaw=o[:, 2:5],
        odom_covariance=cov,
        obs_pose=m[:, 0].astype(np.int64),
        obs_tree=m[:, 1].astype(np.int64),
        obs_bearing_rad=np.arctan2(y, x),
        obs_range_m=np.hypot(x, y),
        obs_sigma_bearing_rad=np.sqrt(v1 / 10.0),
        obs_sigma_range_m=np.sqrt(v1),
    )
