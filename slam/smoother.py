"""LandmarkSlam: iSAM2 over poses and landmarks with known associations, batch LM polish.

In the pattern of GTSAM's ``Pose2ISAM2Example``: each new pose is initialised from the current
estimate of the previous pose composed with the odometry increment; observations of a mapped
landmark are added as factors; a landmark seen with a range is initialised from its first
sighting; a bearing-only landmark waits until it triangulates (at least ``min_sightings``
rays, ``min_parallax_deg`` between them, in front of every ray) and then enters with a weak
prior and all its buffered observations. ``result`` runs a final Levenberg-Marquardt polish.

Callers give landmark ids; :mod:`slam.association` finds them when nobody does.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Literal

import gtsam
import numpy as np
from numpy.typing import NDArray

from slam.errors import OptimizerError, SlamError, check_settings
from slam.graph import (
    ODOMETRY_SCALE_KEY,
    RobustKernel,
    between_factor,
    gaussian,
    gaussian_from_covariance,
    landmark_from_observation,
    landmark_key,
    observation_factor,
    pose2,
    pose_key,
    prior_factor,
    scaled_between_factor,
    xyyaw_of,
)
from slam.landmarks import in_front_of_all, parallax_rad, triangulate


@dataclass(frozen=True)
class SlamSettings:
    robust_kernel: RobustKernel = "huber"
    robust_k: float = 1.345
    first_pose_sigmas: tuple[float, float, float] = (1e-6, 1e-6, 1e-8)
    landmark_prior_sigma_m: float | None = 50.0  # weak prior on each new landmark (None: none)
    min_sightings: int = 3
    min_parallax_deg: float = 5.0
    relinearize_threshold: float = 0.1  # GTSAM's default
    # iSAM2 checks for relinearisation every this many updates (GTSAM's default 10). A
    # bearing to a trunk passed at 1-2 m is far from linear: with 10 the new poses' errors
    # piled up between checks (0.5 chi2 1113 -> 3259 in 9 keyframes) and the check then threw
    # trunks hundreds of metres along their rays. 1 to 5 all cure it; 5 costs less, and our
    # association did better with it than with 1 on the vineyard runs (docs/benchmarks.md)
    relinearize_skip: int = 5
    # iSAM2's step: Powell's dogleg (a trust region) or GTSAM's default Gauss-Newton. Gauss-
    # Newton steps from freshly triangulated bearing-only trunks overshot in session 4, and the
    # run then ended in a different local minimum for a 1e-4 change of the inputs; on session
    # 25's code they no longer do (vitrude's vineyard defaults take Gauss-Newton), but dogleg's
    # step, which evaluates the whole graph every update, stays the cautious default here
    isam2_optimizer: Literal["dogleg", "gauss-newton"] = "dogleg"
    polish_max_iterations: int = 100
    # > 0: the final polish also estimates one odometry scale factor, with a prior of this sigma
    # about 1 (wheels wear, tyres deflate: their scale error is systematic; ranges fix it)
    odometry_scale_prior_sigma: float = 0.0
    # a scale estimated further from 1 than this many prior sigmas is a conflict, not a
    # measurement (biased ranges or wrong associations shrinking the map): the polish without
    # the scale is kept and the rejected value reported
    odometry_scale_max_sigmas: float = 4.0

    def __post_init__(self) -> None:
        """Each setting in its range (0 relinearisation skip kills GTSAM with a division by zero)."""
        checks = (
            (self.robust_kernel in ("none", "huber", "cauchy"), "robust_kernel must be none, huber or cauchy"),
            (self.robust_k > 0, "robust_k must be > 0"),
            (len(self.first_pose_sigmas) == 3 and min(self.first_pose_sigmas) > 0, "first_pose_sigmas: three, > 0"),
            (
                self.landmark_prior_sigma_m is None or self.landmark_prior_sigma_m > 0,
                "landmark_prior_sigma_m: > 0 or None",
            ),
            (self.min_sightings >= 2, "min_sightings must be >= 2 (a bearing-only trunk needs two rays)"),
            (0 <= self.min_parallax_deg < 180, "min_parallax_deg must be within [0, 180)"),
            (self.relinearize_threshold > 0, "relinearize_threshold must be > 0"),
            (self.relinearize_skip >= 1, "relinearize_skip must be >= 1"),
            (self.isam2_optimizer in ("dogleg", "gauss-newton"), "isam2_optimizer must be dogleg or gauss-newton"),
            (self.polish_max_iterations >= 1, "polish_max_iterations must be >= 1"),
            (self.odometry_scale_prior_sigma >= 0, "odometry_scale_prior_sigma must be >= 0 (0: not estimated)"),
            (self.odometry_scale_max_sigmas > 0, "odometry_scale_max_sigmas must be > 0"),
        )
        check_settings("slam settings", checks)


# where SlamDiagnostics.landmark_covariances says the trunk covariances come from
COVARIANCES_BATCH = "batch"  # the batch marginals at the final estimate
COVARIANCES_ISAM2 = "isam2"  # iSAM2's, the final estimate's system being singular
COVARIANCES_ISAM2_SOME_MISSING = "isam2, some missing"  # ... and NaN for trunks iSAM2 could not give
# the batch marginals are taken as joint marginals of this many trunks at a time (see
# _batch_landmark_covariances)
LANDMARK_COVARIANCE_BATCH = 256


@dataclass
class SlamDiagnostics:
    n_poses: int = 0
    n_landmarks: int = 0
    n_odometry_factors: int = 0
    n_observation_factors: int = 0
    n_pending_bearing_only: int = 0
    update_times_s: list[float] = field(default_factory=list)
    half_chi2_incremental: float = float("nan")
    half_chi2_final: float = float("nan")
    polish_time_s: float = 0.0
    odometry_scale: float = 1.0  # estimated by the polish when asked for
    odometry_scale_rejected: float | None = None  # the estimate, when beyond the prior's bound
    landmark_covariances: str = ""  # one of the COVARIANCES_* above
    # updates solved by a fresh iSAM2 over every factor instead of incrementally (the latest
    # pose id of each): those iSAM2 could not solve, and those asked for (update(rebuild=True))
    isam2_rebuilds: list[int] = field(default_factory=list)


@dataclass(frozen=True)
class SlamEstimate:
    """Poses (ids, (N, 3)) and landmarks (ids, (M, 2), (M, 2, 2) covariances)."""

    pose_ids: NDArray[np.int64]
    poses_xyyaw: NDArray[np.float64]
    landmark_ids: NDArray[np.int64]
    landmarks_xy_m: NDArray[np.float64]
    landmark_covariances: NDArray[np.float64]
    diagnostics: SlamDiagnostics


def _first_line(err: Exception) -> str:
    """The first non-empty line of an exception's message."""
    return next((line.strip() for line in str(err).splitlines() if line.strip()), type(err).__name__)


def _levenberg_marquardt(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, params: gtsam.LevenbergMarquardtParams
) -> gtsam.Values:
    """The batch polish; a failing solve becomes an :class:`OptimizerError`."""
    try:
        return gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    except RuntimeError as err:
        raise OptimizerError(f"the final Levenberg-Marquardt polish failed ({_first_line(err)})") from None


class LandmarkSlam:
    """Incremental landmark SLAM with known associations (see the module docstring)."""

    def __init__(self, settings: SlamSettings = SlamSettings()) -> None:
        self.settings = settings
        self.isam = self._new_isam2()
        self.graph = gtsam.NonlinearFactorGraph()  # every factor, for the final polish
        self._odometry_factors: list[tuple] = []  # (index in graph, i, j, increment, covariance)
        self._observation_factors: list[tuple[int, int]] = []  # (index in graph, pose id)
        self._new = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._last_pose_id: int | None = None
        self._last_pose = gtsam.Pose2()
        self._pose_ids: list[int] = []
        self._pose_set: set[int] = set()
        self._landmarks: set[int] = set()
        self._pending: dict[int, list[tuple[int, float, float]]] = {}
        self._optimised_pose_id: int | None = None
        self.diagnostics = SlamDiagnostics()

    # ---- state, for a front end --------------------------------------------------------------
    @property
    def latest_pose_id(self) -> int:
        if self._last_pose_id is None:
            raise SlamError("no pose yet")
        return self._last_pose_id

    @property
    def latest_pose_xyyaw(self) -> NDArray[np.float64]:
        """The latest pose: optimised, or predicted from odometry if added since the update."""
        return xyyaw_of(self._last_pose)

    @property
    def last_optimised_pose_id(self) -> int | None:
        """The latest pose iSAM2 has (None before the first update)."""
        return self._optimised_pose_id

    @property
    def landmark_ids(self) -> list[int]:
        return sorted(self._landmarks)

    def pose_xyyaw(self, pose_id: int) -> NDArray[np.float64]:
        return xyyaw_of(self._estimate_pose(pose_id))

    def landmark_xy(self, landmark_id: int) -> NDArray[np.float64]:
        """A landmark's current estimate (its initial position if added since the update)."""
        key = landmark_key(landmark_id)
        if self._new_values.exists(key):
            return np.asarray(self._new_values.atPoint2(key), float).reshape(2)
        return np.asarray(self.isam.calculateEstimatePoint2(key), float).reshape(2)

    # ---- building ----------------------------------------------------------------------------
    def _add(self, factor) -> None:
        self._new.add(factor)
        self.graph.add(factor)

    def add_first_pose(self, pose_id: int, pose_xyyaw=(0.0, 0.0, 0.0), covariance=None) -> None:
        """The first pose, its prior's (3, 3) ``covariance`` or, when None, the settings'
        ``first_pose_sigmas``."""
        if self._last_pose_id is not None:
            raise SlamError("the first pose was already added")
        sigmas = self.settings.first_pose_sigmas if covariance is None else None
        self._add(prior_factor(pose_id, pose_xyyaw, sigmas, covariance))
        self._new_values.insert(pose_key(pose_id), pose2(pose_xyyaw))
        self._last_pose_id, self._last_pose = pose_id, pose2(pose_xyyaw)
        self._pose_ids.append(pose_id)
        self._pose_set.add(pose_id)

    def add_odometry(self, pose_id: int, increment_xyyaw, covariance) -> None:
        """A new pose ``pose_id``, the given increment after the previous pose."""
        if self._last_pose_id is None:
            raise SlamError("add_first_pose before odometry")
        if pose_id in self._pose_set:
            raise SlamError(f"pose {pose_id} was already added")
        self._odometry_factors.append((self.graph.size(), self._last_pose_id, pose_id, increment_xyyaw, covariance))
        self._add(between_factor(self._last_pose_id, pose_id, increment_xyyaw, covariance))
        predicted = self._last_pose.compose(pose2(increment_xyyaw))
        self._new_values.insert(pose_key(pose_id), predicted)
        self._last_pose_id, self._last_pose = pose_id, predicted
        self._pose_ids.append(pose_id)
        self._pose_set.add(pose_id)
        self.diagnostics.n_odometry_factors += 1

    def add_observation(
        self,
        landmark_id: int,
        bearing_rad: float,
        sigma_rad: float,
        range_m: float | None = None,
        range_sigma_m: float | None = None,
    ) -> None:
        """An observation of ``landmark_id`` from the latest pose."""
        i = self._last_pose_id
        if i is None:
            raise SlamError("add a pose before observations")
        observation = (i, bearing_rad, sigma_rad, range_m, range_sigma_m)
        if landmark_id in self._landmarks:
            self.add_observations(landmark_id, [observation])
            return
        if range_m is not None:
            self._start_landmark(
                landmark_id, landmark_from_observation(xyyaw_of(self._last_pose), bearing_rad, range_m)
            )
            # rays buffered while it waited to triangulate join it now
            rays = [(p, b, sig, None, None) for p, b, sig in self._pending.pop(landmark_id, [])]
            self.add_observations(landmark_id, [observation, *rays])
            return
        self._pending.setdefault(landmark_id, []).append((i, float(bearing_rad), float(sigma_rad)))

    def add_landmark(
        self,
        landmark_id: int,
        xy: NDArray[np.float64],
        observations: list[tuple[int, float, float, float | None, float | None]],
    ) -> None:
        """A new landmark at ``xy`` with its observations (pose id, bearing, sigma, range or
        None, range sigma or None) from poses already added."""
        if landmark_id in self._landmarks or landmark_id in self._pending:
            raise SlamError(f"landmark {landmark_id} already exists")
        self._start_landmark(landmark_id, np.asarray(xy, float))
        self.add_observations(landmark_id, observations)

    def add_observations(
        self, landmark_id: int, observations: list[tuple[int, float, float, float | None, float | None]]
    ) -> None:
        """Observations (pose id, bearing, sigma, range or None, range sigma or None) of a
        mapped landmark from poses already added."""
        if landmark_id not in self._landmarks:
            raise SlamError(f"landmark {landmark_id} is not mapped")
        s = self.settings
        for pose_id, bearing, sigma, range_m, range_sigma in observations:
            if pose_id not in self._pose_set:
                raise SlamError(f"landmark {landmark_id}: observation from unknown pose {pose_id}")
            self._observation_factors.append((self.graph.size(), pose_id))
            self._add(
                observation_factor(
                    pose_id, landmark_id, bearing, sigma, range_m, range_sigma, s.robust_kernel, s.robust_k
                )
            )
            self.diagnostics.n_observation_factors += 1

    def add_prior_landmark(self, landmark_id: int, xy: NDArray[np.float64], covariance: NDArray[np.float64]) -> None:
        """A landmark known before the run (a prior map's trunk): at ``xy`` (2,) m with a prior
        of that (2, 2) covariance (m^2) instead of the weak one; observations come later."""
        if landmark_id in self._landmarks or landmark_id in self._pending:
            raise SlamError(f"landmark {landmark_id} already exists")
        self._start_landmark(landmark_id, np.asarray(xy, float), np.asarray(covariance, float))

    def _start_landmark(
        self, landmark_id: int, xy: NDArray[np.float64], prior_covariance: NDArray[np.float64] | None = None
    ) -> None:
        """A new landmark's value and its prior: ``prior_covariance`` (a prior map's), else the
        weak ``landmark_prior_sigma_m`` (None: none)."""
        point = gtsam.Point2(float(xy[0]), float(xy[1]))
        self._new_values.insert(landmark_key(landmark_id), point)
        noise = None
        if prior_covariance is not None:
            noise = gaussian_from_covariance(prior_covariance)
        elif self.settings.landmark_prior_sigma_m is not None:
            noise = gaussian([self.settings.landmark_prior_sigma_m] * 2)
        if noise is not None:
            self._add(gtsam.PriorFactorPoint2(landmark_key(landmark_id), point, noise))
        self._landmarks.add(landmark_id)
        self.diagnostics.n_landmarks += 1

    def _try_triangulate(self) -> None:
        if not self._pending:
            return
        s = self.settings
        for landmark_id in list(self._pending):
            rays = self._pending[landmark_id]
            if len(rays) < s.min_sightings:
                continue
            poses = np.array([xyyaw_of(self._estimate_pose(i)) for i, _b, _s in rays])
            bearings = np.array([b for _i, b, _s in rays])
            if parallax_rad(poses, bearings) < math.radians(s.min_parallax_deg):
                continue
            point = triangulate(poses, bearings)
            if point is None or not in_front_of_all(point, poses, bearings):
                continue
            self._start_landmark(landmark_id, point)
            self.add_observations(landmark_id, [(i, b, sig, None, None) for i, b, sig in rays])
            del self._pending[landmark_id]

    def _estimate_pose(self, i: int) -> gtsam.Pose2:
        key = pose_key(i)
        if self._new_values.exists(key):
            return self._new_values.atPose2(key)
        return self.isam.calculateEstimatePose2(key)

    def _new_isam2(self) -> gtsam.ISAM2:
        s = self.settings
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(s.relinearize_threshold)
        params.relinearizeSkip = s.relinearize_skip
        if s.isam2_optimizer == "dogleg":
            params.setOptimizationParams(gtsam.ISAM2DoglegParams())
        return gtsam.ISAM2(params)

    def update(self, rebuild: bool = False) -> None:
        """Hand the pending factors and values to iSAM2. Where iSAM2 cannot solve the update
        (an indeterminate system: its older linearisations, of trunks wrongly estimated at
        the robot's feet, seen on a simulated bearing-only run) or with ``rebuild``, a fresh
        iSAM2 is given every factor at the current estimate; :class:`OptimizerError` when
        that fails too."""
        self._try_triangulate()
        t0 = time.perf_counter()
        try:
            if rebuild:
                self._rebuild("a rebuild asked for")
            else:
                self.isam.update(self._new, self._new_values)
        except RuntimeError as err:  # gtsam's IndeterminateLinearSystemException and kin
            self._rebuild(_first_line(err))
        self.diagnostics.update_times_s.append(time.perf_counter() - t0)
        self._new = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        if self._last_pose_id is not None:
            self._last_pose = self.isam.calculateEstimatePose2(pose_key(self._last_pose_id))
            self._optimised_pose_id = self._last_pose_id

    def revise(
        self,
        drop_from: set[int],
        loosened: dict[int, NDArray[np.float64]],
        starts: dict[int, NDArray[np.float64]],
    ) -> int:
        """The graph revised, and iSAM2 solved afresh over it: the observations from the poses
        ``drop_from`` (ids) dropped (their landmarks keep their other factors and priors;
        bearing-only rays waiting to triangulate too), the odometry into each pose of
        ``loosened`` given that (3, 3) covariance instead, and each pose of ``starts`` started
        at that (x, y, yaw). Add the poses' observations again after (``add_observations``). The
        number of observations dropped."""
        if self._new.size() or self._new_values.size():
            self.update()
        dropped = {index for index, pose_id in self._observation_factors if pose_id in drop_from}
        odometry = {entry[0]: entry for entry in self._odometry_factors}
        graph = gtsam.NonlinearFactorGraph()
        renumbered: dict[int, int] = {}
        self._odometry_factors = []
        for index in range(self.graph.size()):
            if index in dropped:
                continue
            renumbered[index] = graph.size()
            factor = self.graph.at(index)
            if index in odometry:
                _, i, j, increment, covariance = odometry[index]
                if j in loosened:
                    covariance = np.asarray(loosened[j], np.float64)
                    factor = between_factor(i, j, increment, covariance)
                self._odometry_factors.append((graph.size(), i, j, increment, covariance))
            graph.add(factor)
        self.graph = graph
        self._observation_factors = [(renumbered[i], p) for i, p in self._observation_factors if i not in dropped]
        self.diagnostics.n_observation_factors -= len(dropped)
        for landmark_id in list(self._pending):
            rays = [ray for ray in self._pending[landmark_id] if ray[0] not in drop_from]
            if rays:
                self._pending[landmark_id] = rays
            else:
                del self._pending[landmark_id]
        values = self._current_values()
        for pose_id, xyyaw in starts.items():
            values.update(pose_key(pose_id), pose2(xyyaw))
        self._rebuild("a revision", values, counted=False)
        self._last_pose = self.isam.calculateEstimatePose2(pose_key(self.latest_pose_id))
        return len(dropped)

    def _rebuild(self, failure: str, values: gtsam.Values | None = None, counted: bool = True) -> None:
        """A fresh iSAM2 over every factor (``graph``), started from ``values`` (None: the old
        iSAM2's estimate and the pending values of variables it did not have); ``failure``
        says why; ``counted``: in ``diagnostics.isam2_rebuilds`` (a revision is not)."""
        if values is None:
            values = self._current_values()
        isam = self._new_isam2()
        try:
            isam.update(self.graph, values)
        except RuntimeError as err:
            raise OptimizerError(
                f"iSAM2 failed at pose {self._last_pose_id} ({failure}; solved again from every "
                f"factor: {_first_line(err)}): the graph is indeterminate, usually after a wrong "
                "association; try stricter association gates"
            ) from None
        self.isam = isam
        if counted and self._last_pose_id is not None:
            self.diagnostics.isam2_rebuilds.append(self._last_pose_id)

    def _current_values(self) -> gtsam.Values:
        """iSAM2's estimate (its linearisation point where it cannot give one) and the pending
        values of variables it does not have."""
        try:
            values = self.isam.calculateEstimate()
        except RuntimeError:
            values = gtsam.Values(self.isam.getLinearizationPoint())
        pending = gtsam.Values(self._new_values)
        for key in pending.keys():
            if values.exists(key):
                pending.erase(key)
        values.insert(pending)
        return values

    # ---- results -----------------------------------------------------------------------------
    def estimate(self, polish: bool = True) -> SlamEstimate:
        """Current estimate; with ``polish`` a batch LM run over every factor first."""
        if self._new.size() or self._new_values.size():
            self.update()
        values = self.isam.calculateEstimate()
        d = self.diagnostics
        d.half_chi2_incremental = float(self.graph.error(values))
        graph = self.graph
        if polish:
            t0 = time.perf_counter()
            params = gtsam.LevenbergMarquardtParams()
            params.setMaxIterations(self.settings.polish_max_iterations)
            values = _levenberg_marquardt(graph, values, params)
            sigma = self.settings.odometry_scale_prior_sigma
            if sigma > 0 and self._odometry_factors:
                scaled_graph, scaled = self._scaled_odometry_graph(values)
                scaled = _levenberg_marquardt(scaled_graph, scaled, params)
                scale = float(scaled.atVector(ODOMETRY_SCALE_KEY)[0])
                if abs(scale - 1.0) <= self.settings.odometry_scale_max_sigmas * sigma:
                    graph, values, d.odometry_scale = scaled_graph, scaled, scale
                else:
                    d.odometry_scale_rejected = scale
            d.polish_time_s = time.perf_counter() - t0
        d.half_chi2_final = float(graph.error(values))
        d.n_poses = len(self._pose_ids)
        d.n_pending_bearing_only = len(self._pending)
        pose_ids = np.array(self._pose_ids, np.int64)
        poses = np.array([xyyaw_of(values.atPose2(pose_key(i))) for i in pose_ids])
        lm_ids = np.array(sorted(self._landmarks), np.int64)
        lms = np.array([values.atPoint2(landmark_key(j)) for j in lm_ids]).reshape(-1, 2)
        covs = self._landmark_covariances(graph, values, lm_ids)
        return SlamEstimate(pose_ids, poses, lm_ids, lms, covs, d)

    def _scaled_odometry_graph(self, values: gtsam.Values) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        """Every factor, the odometry ones replaced by ``scaled_between_factor``, plus the
        scale's prior; the values with the scale (starting at 1)."""
        graph = gtsam.NonlinearFactorGraph()
        odometry = {index for index, *_ in self._odometry_factors}
        for index in range(self.graph.size()):
            if index not in odometry:
                graph.add(self.graph.at(index))
        for _index, i, j, increment, covariance in self._odometry_factors:
            graph.add(scaled_between_factor(i, j, increment, covariance))
        sigma = self.settings.odometry_scale_prior_sigma
        graph.add(gtsam.PriorFactorVector(ODOMETRY_SCALE_KEY, np.array([1.0]), gaussian([sigma])))
        values = gtsam.Values(values)
        values.insert(ODOMETRY_SCALE_KEY, np.array([1.0]))
        return graph, values

    def _landmark_covariances(
        self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, ids: NDArray[np.int64]
    ) -> NDArray[np.float64]:
        """(M, 2, 2) marginal covariances at the final estimate; where its linear system is
        singular there (seen after a wrong loop-closure merge on a simulated ranged run: the
        merged trunk had been pulled onto the pose of one of its sightings) iSAM2's, at its own
        linearisation point; NaN where neither can be had. ``diagnostics.landmark_covariances``
        says which."""
        try:
            covariances = _batch_landmark_covariances(gtsam.Marginals(graph, values), ids)
            self.diagnostics.landmark_covariances = COVARIANCES_BATCH
            return covariances
        except RuntimeError:
            pass
        out = np.full((len(ids), 2, 2), np.nan)
        for n, j in enumerate(ids):
            try:
                out[n] = self.isam.marginalCovariance(landmark_key(int(j)))
            except (RuntimeError, IndexError):  # singular there too, or not in iSAM2
                continue
        complete = np.all(np.isfinite(out))
        self.diagnostics.landmark_covariances = COVARIANCES_ISAM2 if complete else COVARIANCES_ISAM2_SOME_MISSING
        return out


def _batch_landmark_covariances(
    marginals: gtsam.Marginals, ids: NDArray[np.int64], batch: int = LANDMARK_COVARIANCE_BATCH
) -> NDArray[np.float64]:
    """(M, 2, 2) the marginal covariances of the trunks ``ids`` (M,), the diagonal blocks of
    joint marginals of ``batch`` trunks at a time. gtsam takes a joint of more than two by
    eliminating the graph once more with those last; one marginal at a time climbs the Bayes
    tree from each trunk's clique, a cost that grows with the run: against a survey at 20
    minutes 1165 trunks took 11.5 s one at a time (in the run), 2.6 s in joints of 256 (on the
    graph saved), the same to about 3e-17 m^2 (docs/benchmarks.md, session 31)."""
    out = np.empty((len(ids), 2, 2))
    for first in range(0, len(ids), batch):
        keys = gtsam.KeyVector([landmark_key(int(j)) for j in ids[first : first + batch]])
        joint = marginals.jointMarginalCovariance(keys)
        for n, key in enumerate(keys):
            out[first + n] = joint.at(key, key)
    return out
