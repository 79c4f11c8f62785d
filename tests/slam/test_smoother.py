import math

import numpy as np
import pytest

from slam.errors import SlamError
from slam.landmarks import in_front_of_all, parallax_rad, triangulate
from slam.smoother import LandmarkSlam, SlamSettings

POSES = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.1], [2.0, 0.2, 0.2]])
LANDMARKS = {7: np.array([3.0, 2.0]), 9: np.array([2.5, -1.5])}


def _bearing(pose, point):
    d = point - pose[:2]
    return math.atan2(d[1], d[0]) - pose[2]


def _increment(a, b):
    c, s = math.cos(a[2]), math.sin(a[2])
    d = b[:2] - a[:2]
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], b[2] - a[2]])


def _run(settings, with_range):
    slam = LandmarkSlam(settings)
    slam.add_first_pose(0, POSES[0])
    for i, pose in enumerate(POSES):
        if i > 0:
            slam.add_odometry(i, _increment(POSES[i - 1], pose), np.diag([1e-4, 1e-4, 1e-5]))
        for j, point in LANDMARKS.items():
            rng = float(np.hypot(*(point - pose[:2]))) if with_range else None
            slam.add_observation(j, _bearing(pose, point), 0.01, rng, 0.05 if with_range else None)
        slam.update()
    return slam.estimate(polish=True)


def _ranged_run(poses, landmarks, odometry_variances, range_sigma_m):
    """A LandmarkSlam (no robust kernel, no landmark prior) driven along ``poses`` (N, 3),
    seeing every one of ``landmarks`` ({id: (2,)}) from each, exact bearings (said 0.01 rad)
    and ranges (said ``range_sigma_m``), updated at each pose; and its iSAM2 estimate."""
    slam = LandmarkSlam(SlamSettings(robust_kernel="none", landmark_prior_sigma_m=None))
    slam.add_first_pose(0, poses[0])
    for i, pose in enumerate(poses):
        if i > 0:
            slam.add_odometry(i, _increment(poses[i - 1], pose), np.diag(odometry_variances))
        for j, point in landmarks.items():
            slam.add_observation(j, _bearing(pose, point), 0.01, float(np.hypot(*(point - pose[:2]))), range_sigma_m)
        slam.update()
    return slam, slam.isam.calculateEstimate()


@pytest.mark.parametrize("with_range", [False, True])
def test_noise_free_observations_recover_landmarks_to_1e_6(with_range):
    est = _run(SlamSettings(robust_kernel="none", landmark_prior_sigma_m=None, min_parallax_deg=2.0), with_range)
    assert est.landmark_ids.tolist() == [7, 9]
    for j, xy in zip(est.landmark_ids, est.landmarks_xy_m, strict=True):
        assert xy == pytest.approx(LANDMARKS[int(j)], abs=1e-6)
    assert est.poses_xyyaw == pytest.approx(POSES, abs=1e-6)
    assert est.diagnostics.half_chi2_final < 1e-9
    assert np.all(np.linalg.eigvalsh(est.landmark_covariances) > 0)


def test_landmark_covariances_fall_back_to_isam2_where_the_final_system_is_singular():
    """A final graph in which trunk 9 is one ray (its range unconstrained): the batch marginals
    cannot be had, iSAM2's (which saw every sighting) are; a trunk iSAM2 never saw stays NaN."""
    import gtsam

    from slam.graph import landmark_key, pose_key

    slam, values = _ranged_run(POSES, LANDMARKS, [1e-4, 1e-4, 1e-5], 0.05)
    assert slam._landmark_covariances(slam.graph, values, np.array([7, 9])).shape == (2, 2, 2)
    assert slam.diagnostics.landmark_covariances == "batch"
    one_ray = gtsam.NonlinearFactorGraph()
    for i in range(slam.graph.size()):
        if landmark_key(9) not in slam.graph.at(i).keys():
            one_ray.add(slam.graph.at(i))
    noise = gtsam.noiseModel.Isotropic.Sigma(1, 0.01)
    one_ray.add(
        gtsam.BearingFactor2D(pose_key(0), landmark_key(9), gtsam.Rot2(_bearing(POSES[0], LANDMARKS[9])), noise)
    )
    covs = slam._landmark_covariances(one_ray, values, np.array([7, 9]))
    assert slam.diagnostics.landmark_covariances == "isam2"
    for n, j in enumerate([7, 9]):
        assert covs[n] == pytest.approx(slam.isam.marginalCovariance(landmark_key(j)))
        assert np.all(np.linalg.eigvalsh(covs[n]) > 0)
    covs = slam._landmark_covariances(one_ray, values, np.array([7, 9, 11]))
    assert np.all(np.isnan(covs[2])) and np.all(np.isfinite(covs[:2]))
    assert slam.diagnostics.landmark_covariances == "isam2, some missing"


@pytest.mark.parametrize("batch", [1, 2, 3, 5, 64])
def test_batch_landmark_covariances_are_each_trunks_own_marginal_in_the_order_asked(batch):
    """Eleven trunks seen with ranges from a curved drive: the diagonal blocks of joint
    marginals, ``batch`` trunks at a time (one and two take gtsam's own paths), are each
    trunk's marginal covariance, in the order of the ids asked for."""
    import gtsam

    from slam.graph import landmark_key
    from slam.smoother import _batch_landmark_covariances

    trunks = {j: np.array([0.7 * j, 1.5 if j % 2 else -1.5]) for j in range(11)}
    poses = np.column_stack([np.linspace(-1.0, 8.0, 10), 0.2 * np.sin(np.linspace(0.0, 3.0, 10)), np.zeros(10)])
    poses[:, 2] = 0.1 * np.cos(np.linspace(0.0, 3.0, 10))
    slam, values = _ranged_run(poses, trunks, [1e-3, 1e-3, 1e-4], 0.1)
    marginals = gtsam.Marginals(slam.graph, values)
    ids = np.array([4, 0, 10, 7, 1, 9, 2, 8, 3, 6, 5])
    covs = _batch_landmark_covariances(marginals, ids, batch)
    expected = np.array([marginals.marginalCovariance(landmark_key(int(j))) for j in ids])
    assert covs.shape == (11, 2, 2)
    np.testing.assert_allclose(covs, expected, rtol=1e-9, atol=0.0)
    assert len({round(float(c[0, 0]), 12) for c in covs}) > 5  # the trunks' covariances differ: the order matters
    assert _batch_landmark_covariances(marginals, np.array([], np.int64), batch).shape == (0, 2, 2)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"relinearize_skip": 0}, "relinearize_skip must be >= 1"),  # GTSAM divides by it: SIGFPE
        ({"robust_k": 0.0}, "robust_k must be > 0"),
        ({"robust_kernel": "tukey"}, "robust_kernel must be"),
        ({"min_sightings": 1}, "min_sightings must be >= 2"),
        ({"landmark_prior_sigma_m": 0.0}, "landmark_prior_sigma_m"),
        ({"first_pose_sigmas": (1e-6, 0.0, 1e-8)}, "first_pose_sigmas"),
        ({"isam2_optimizer": "lm"}, "isam2_optimizer must be"),
        ({"polish_max_iterations": 0}, "polish_max_iterations must be >= 1"),
        ({"odometry_scale_prior_sigma": -0.1}, "odometry_scale_prior_sigma must be >= 0"),
    ],
)
def test_settings_out_of_range_are_one_clear_error(change, message):
    from slam.errors import RecordError

    with pytest.raises(RecordError, match=message):
        SlamSettings(**change)


def test_bearing_only_landmark_waits_for_parallax():
    slam = LandmarkSlam(SlamSettings(min_parallax_deg=45.0))
    slam.add_first_pose(0)
    slam.add_observation(7, 0.5, 0.01)
    slam.update()
    est = slam.estimate(polish=False)
    assert len(est.landmark_ids) == 0 and est.diagnostics.n_pending_bearing_only == 1


def test_triangulation_helpers():
    poses = POSES
    bearings = np.array([_bearing(p, LANDMARKS[7]) for p in poses])
    assert triangulate(poses, bearings) == pytest.approx(LANDMARKS[7], abs=1e-9)
    assert parallax_rad(poses, bearings) > math.radians(5)
    assert in_front_of_all(LANDMARKS[7], poses, bearings)
    assert not in_front_of_all(-LANDMARKS[7], poses, bearings)
    assert triangulate(poses[:1].repeat(2, axis=0), bearings[:1].repeat(2)) is None  # one ray twice


def test_errors():
    slam = LandmarkSlam()
    with pytest.raises(SlamError, match="add_first_pose before odometry"):
        slam.add_odometry(1, (1, 0, 0), np.eye(3))
    slam.add_first_pose(0)
    with pytest.raises(SlamError, match="already added"):
        slam.add_first_pose(0)


def test_victoria_park_first_500_poses_reach_the_batch_optimum():
    """A smaller version of benchmarks/victoria_park.py case (a): iSAM2 + LM polish equals a
    batch LM started from the iSAM2 solution's own optimum (0.5 chi2 does not move)."""
    import gtsam

    from slam.victoria_park import file_slam_settings, load_victoria_park, run_landmark_slam

    vp = load_victoria_park()
    slam = run_landmark_slam(vp, file_slam_settings(), last_pose=500)
    est = slam.estimate(polish=True)
    d = est.diagnostics
    assert d.half_chi2_final <= d.half_chi2_incremental + 1e-9
    again = gtsam.LevenbergMarquardtOptimizer(slam.graph, slam.isam.calculateEstimate()).optimize()
    assert slam.graph.error(again) == pytest.approx(d.half_chi2_final, rel=1e-6)


def test_a_waiting_bearing_only_landmark_starts_with_its_first_range():
    """Rays buffered for triangulation, then a sighting with a range: the landmark starts from
    the range and keeps the earlier rays (once, not twice)."""
    slam = LandmarkSlam(SlamSettings(robust_kernel="none", landmark_prior_sigma_m=None))
    slam.add_first_pose(0, POSES[0])
    point = LANDMARKS[7]
    slam.add_observation(7, _bearing(POSES[0], point), 0.01)
    slam.update()
    slam.add_odometry(1, _increment(POSES[0], POSES[1]), np.diag([1e-4, 1e-4, 1e-5]))
    slam.add_observation(7, _bearing(POSES[1], point), 0.01, float(np.hypot(*(point - POSES[1][:2]))), 0.05)
    slam.update()
    slam.add_odometry(2, _increment(POSES[1], POSES[2]), np.diag([1e-4, 1e-4, 1e-5]))
    slam.add_observation(7, _bearing(POSES[2], point), 0.01)
    slam.update()
    est = slam.estimate(polish=True)
    np.testing.assert_allclose(est.landmarks_xy_m[list(est.landmark_ids).index(7)], point, atol=1e-6)
    assert est.diagnostics.n_observation_factors == 3


def _scaled_run(scale_prior_sigma, odometry_scale=1.05, n=25):
    """A robot driving a gentle curve past a row of landmarks, its wheels 5 % long, noise-free
    ranges and bearings: the scale is in the ranges only."""
    rng = np.random.default_rng(3)
    poses = np.array([[0.4 * k, 0.3 * math.sin(0.1 * k), 0.03 * math.cos(0.1 * k)] for k in range(n)])
    points = {j: np.array([0.8 * j, 1.5 if j % 2 else -1.5]) for j in range(14)}
    slam = LandmarkSlam(SlamSettings(robust_kernel="none", odometry_scale_prior_sigma=scale_prior_sigma))
    slam.add_first_pose(0, poses[0])
    for i, pose in enumerate(poses):
        if i > 0:
            inc = _increment(poses[i - 1], pose) * np.array([odometry_scale, odometry_scale, 1.0])
            slam.add_odometry(i, inc, np.diag([1e-6, 1e-6, 1e-7]))
        for j, point in points.items():
            r = float(np.hypot(*(point - pose[:2])))
            if r < 4.0:
                slam.add_observation(j, _bearing(pose, point) + rng.normal(0, 1e-4), 1e-3, r, 0.05)
        slam.update()
    return poses, slam.estimate(polish=True)


def test_the_polish_estimates_a_systematic_odometry_scale_from_ranges():
    poses, fixed = _scaled_run(0.0)
    _, scaled = _scaled_run(0.1)
    assert fixed.diagnostics.odometry_scale == 1.0  # not estimated
    assert scaled.diagnostics.odometry_scale == pytest.approx(1 / 1.05, abs=2e-3)
    err_fixed = np.linalg.norm(fixed.poses_xyyaw[:, :2] - poses[:, :2], axis=1).max()
    err_scaled = np.linalg.norm(scaled.poses_xyyaw[:, :2] - poses[:, :2], axis=1).max()
    assert err_fixed > 0.2 and err_scaled < 0.02


def test_a_scale_far_outside_its_prior_is_rejected_and_the_unscaled_polish_kept():
    """5 % long wheels against a 1 % prior: the ranges pull the scale 4.8 sigmas away, a
    conflict the polish reports instead of following (the poses are the unscaled polish's)."""
    _, fixed = _scaled_run(0.0)
    _, tight = _scaled_run(0.01)
    assert tight.diagnostics.odometry_scale == 1.0
    assert tight.diagnostics.odometry_scale_rejected == pytest.approx(1 / 1.05, abs=5e-3)
    np.testing.assert_allclose(tight.poses_xyyaw, fixed.poses_xyyaw, atol=1e-9)
    _, loose = _scaled_run(0.1)
    assert loose.diagnostics.odometry_scale_rejected is None


def test_an_indeterminate_graph_is_one_optimizer_error_not_a_gtsam_traceback():
    """A landmark held by one bearing and no prior cannot be solved: iSAM2 raises, the caller
    gets OptimizerError (a SlamError: one line in the CLI) naming the pose."""
    from slam.errors import OptimizerError

    slam = LandmarkSlam(SlamSettings(robust_kernel="none", landmark_prior_sigma_m=None))
    slam.add_first_pose(0)
    slam.add_odometry(1, (1.0, 0.0, 0.0), np.diag([1e-4, 1e-4, 1e-6]))
    slam.add_landmark(7, np.array([3.0, 2.0]), [(1, 0.5, 0.01, None, None)])
    with pytest.raises(OptimizerError, match="iSAM2 failed at pose 1.*solved again from every factor") as err:
        slam.update()
    assert isinstance(err.value, SlamError)


def test_a_fresh_isam2_over_every_factor_carries_on_from_the_same_estimate():
    """The recovery from an update iSAM2 cannot solve (``update(rebuild=True)`` takes the same
    path): a fresh iSAM2 given every factor at the old one's estimate plus the pending values.
    Halfway through a bearing-only run, with a new pose and its observations pending, the run
    then ends at the same polished estimate as without it."""
    rebuilt_at = 60
    (_, plain), (_, rebuilt) = (_row_passing_estimate(seed=0, rebuild_at=k) for k in (None, rebuilt_at))
    assert plain.diagnostics.isam2_rebuilds == []
    assert rebuilt.diagnostics.isam2_rebuilds == [rebuilt_at]
    assert rebuilt.poses_xyyaw == pytest.approx(plain.poses_xyyaw, abs=1e-4)
    assert rebuilt.landmarks_xy_m == pytest.approx(plain.landmarks_xy_m, abs=1e-3)
    assert rebuilt.diagnostics.half_chi2_final == pytest.approx(plain.diagnostics.half_chi2_final, rel=1e-4)


def _row_passing_run(settings: SlamSettings, seed: int) -> tuple[float, float]:
    """A robot passing rows of trunks 0.7 m and 2.9 m to each side (1.2 m apart along the rows),
    bearing-only with known ids, its wheels 10 % long; (0.5 chi2 of iSAM2's estimate, after
    the polish)."""
    d = _row_passing_estimate(seed, settings)[1].diagnostics
    return d.half_chi2_incremental, d.half_chi2_final


def _row_passing_estimate(seed: int, settings: SlamSettings | None = None, rebuild_at: int | None = None):
    """The run of ``_row_passing_run``: (its LandmarkSlam, the polished estimate); with
    ``rebuild_at`` that pose's update is the failure recovery (a fresh iSAM2 over every
    factor) instead of an incremental one."""
    rng = np.random.default_rng(seed)
    along = np.arange(-2.0, 52.0, 1.2)
    trunks = [(x, side * 0.7) for x in along for side in (1, -1)]
    trunks += [(x + 0.6, side * 2.9) for x in along for side in (1, -1)]
    sigma = math.radians(0.5)
    slam = LandmarkSlam(settings or SlamSettings())
    slam.add_first_pose(0, (0.0, 0.0, 0.0))
    poses: list[np.ndarray] = []
    for k in range(120):
        pose = np.array([k * 0.35, 0.1 * math.sin(k / 10), 0.05 * math.sin(k / 15)])
        if k:
            increment = _increment(poses[-1], pose)
            increment[:2] *= 1.1
            slam.add_odometry(k, increment, np.diag([0.02**2, 0.01**2, 0.005**2]))
        poses.append(pose)
        for j, point in enumerate(np.array(trunks)):
            r = float(np.hypot(*(point - pose[:2])))
            b = math.remainder(_bearing(pose, point), 2 * math.pi)
            if 0.5 < r < 10.0 and abs(b) < math.radians(60):
                slam.add_observation(j, b + rng.normal(0, sigma), sigma)
        slam.update(rebuild=k == rebuild_at)
    return slam, slam.estimate(polish=True)


@pytest.mark.parametrize("seed", [0, 1])
def test_isam2_relinearises_often_enough_for_bearings_of_near_trunks_to_stay_at_the_optimum(seed):
    """Bearings to trunks passed at 0.7 m are far from linear in the pose: with GTSAM's default
    relinearisation check every 10 updates iSAM2's estimate drifts off the optimum between
    checks (measured: 0.5 chi2 68144 and 2016 against 1376 and 1367 after the polish); checked
    every 5 (the default) it stays near it (measured 2.6 % and 8.3 % above; every update 1.9 %
    and 1.7 %; the bounds leave room for other machines' rounding)."""
    incremental, final = _row_passing_run(SlamSettings(), seed)
    assert incremental <= 1.15 * final
    every_update, _ = _row_passing_run(SlamSettings(relinearize_skip=1), seed)
    assert every_update <= 1.05 * final
    gtsam_default, _ = _row_passing_run(SlamSettings(relinearize_skip=10), seed)
    assert gtsam_default > 1.3 * final


ROW_TRUNKS = {
    k: np.array([x, side]) for k, (x, side) in enumerate((x, s) for s in (-1.1, 1.1) for x in np.arange(15) * 1.2)
}
SLIPPED = range(8, 12)  # the poses after the slip


def _one_along(pose_id: int, trunk: int) -> int:
    """A slipped pose's association: each trunk taken for the next one along its row."""
    return trunk + 1 if pose_id in SLIPPED and trunk % 15 < 14 else trunk


def _seen(pose) -> list[int]:
    return [k for k, xy in ROW_TRUNKS.items() if np.hypot(*(xy - pose[:2])) < 4.0]


def _slipped_row(slam: LandmarkSlam):
    """Poses 0.5 m apart along a row of prior trunks 1.2 m apart on both sides (exact, tight
    priors), exact bearings of the trunks within 4 m; the odometry into pose 8 1.5 m too long
    (a slip the wheels did not report), and poses 8-11 seeing each trunk as the next one along
    (``_one_along``: the graph followed the wheels). The true poses (N, 3)."""
    for k, xy in ROW_TRUNKS.items():
        slam.add_prior_landmark(k, xy, np.eye(2) * 1e-6)
    truth = np.column_stack([np.arange(20) * 0.5, np.zeros(20), np.zeros(20)])
    slam.add_first_pose(0, truth[0], np.diag([1e-6, 1e-6, 1e-8]))
    for i, pose in enumerate(truth):
        if i:
            increment = _increment(truth[i - 1], pose) + np.array([1.5 if i == SLIPPED[0] else 0.0, 0.0, 0.0])
            slam.add_odometry(i, increment, np.diag([1e-4, 1e-4, 1e-6]))
        for k in _seen(pose):
            slam.add_observation(_one_along(i, k), _bearing(pose, ROW_TRUNKS[k]), 0.01)
        slam.update()
    return truth


def test_a_revision_drops_a_slips_wrong_associations_and_loosens_its_odometry():
    """A row's poses 8-11 associated to the trunks one along (``_slipped_row``): the estimate is
    off by decimetres; revised (their observations dropped, the odometry into 8 loosened, 8-11
    started where they are) and their right observations added, every pose comes back to 1e-6
    m, and the factor count drops by the observations dropped (not counted as a rebuild)."""
    wrong = LandmarkSlam(SlamSettings(robust_kernel="none"))
    truth = _slipped_row(wrong)
    assert np.abs(wrong.estimate(polish=True).poses_xyyaw[:, 0] - truth[:, 0]).max() > 0.2
    slam = LandmarkSlam(SlamSettings(robust_kernel="none"))
    _slipped_row(slam)
    before = slam.diagnostics.n_observation_factors
    loose = np.diag([1e4, 1e4, 1e2])
    dropped = slam.revise(set(SLIPPED), {SLIPPED[0]: loose}, {i: truth[i] for i in SLIPPED})
    assert dropped == sum(len(_seen(truth[i])) for i in SLIPPED) == before - slam.diagnostics.n_observation_factors
    assert slam.graph.size() == wrong.graph.size() - dropped
    assert slam.diagnostics.isam2_rebuilds == []  # solved afresh by choice: not an update iSAM2 failed
    for i in SLIPPED:
        for k in _seen(truth[i]):
            slam.add_observations(k, [(i, _bearing(truth[i], ROW_TRUNKS[k]), 0.01, None, None)])
    slam.update()
    np.testing.assert_allclose(slam.estimate(polish=True).poses_xyyaw, truth, atol=1e-6)


def test_moved_on_is_moved_back_undone_and_carries_the_covariance_by_gtsams_jacobian():
    """``slam.graph.moved_on``: a pose moved back along an increment and on again comes back
    to 1e-12, and its covariance is the earlier one carried by the Jacobian gtsam's
    ``Pose2.compose`` gives (of the composition with respect to the earlier pose) plus the
    increment's."""
    import gtsam

    from slam.graph import moved_back, moved_on

    later, increment = gtsam.Pose2(2.2, 1.6, 1.5), gtsam.Pose2(0.9, 0.3, 0.6)
    q, cov = np.diag([1e-3, 2e-3, 1e-4]), np.array([[0.01, 0.002, 0.0], [0.002, 0.02, 0.001], [0.0, 0.001, 0.003]])
    earlier, _ = moved_back(later, cov, increment, q)
    again, again_cov = moved_on(earlier, cov, increment, q)
    np.testing.assert_allclose([again.x(), again.y(), again.theta()], [2.2, 1.6, 1.5], atol=1e-12)
    h1 = np.zeros((3, 3), order="F")
    earlier.compose(increment, h1, np.zeros((3, 3), order="F"))
    np.testing.assert_allclose(again_cov, h1 @ cov @ h1.T + q, atol=1e-15)
    assert not np.allclose(h1, np.eye(3))  # the turn moves the covariance: not the identity


def test_walked_back_undoes_the_odometry_and_grows_the_covariance_by_each_step():
    """``slam.graph.walked_back``: from the latest of poses along a curve, back along the
    increments between them, each earlier pose comes back to 1e-12 (latest first), and each
    step's covariance adds to the later pose's carried into the earlier one's tangent (the
    first step: Ad(inc) (cov + q) Ad(inc)^T, from gtsam's Pose2 adjoint)."""
    import gtsam

    from slam.graph import walked_back

    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.2, 0.3], [1.8, 0.7, 0.9], [2.2, 1.6, 1.5]])
    q = np.diag([1e-3, 2e-3, 1e-4])
    increments = [(_increment(poses[i - 1], poses[i]), q) for i in range(1, len(poses))]
    cov = np.diag([0.01, 0.02, 0.003])
    back = walked_back(poses[-1], cov, increments)
    assert len(back) == 3
    np.testing.assert_allclose([pose for pose, _ in back], poses[-2::-1], atol=1e-12)
    ad = gtsam.Pose2(*increments[-1][0]).AdjointMap()
    np.testing.assert_allclose(back[0][1], ad @ (cov + q) @ ad.T, atol=1e-15)
    assert np.all(np.diff([np.trace(c) for _, c in back]) > 0)  # uncertainty only grows going back
