"""slam.metrics against known answers and against evo (GPL, used in tests only)."""

import math

import numpy as np
import pytest

from slam.io import write_tum
from slam.metrics import ate, map_scores, pairs_by_path, relative_errors, rpe_per_distance, umeyama_se2
from slam.types import Trajectory2D, TrunkMap


def _loop(n=600, seed=0):
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 2 * np.pi, n)
    ref = np.column_stack([20 * np.cos(t), 8 * np.sin(t), t + np.pi / 2])
    est = ref.copy()
    est[:, :2] += np.cumsum(rng.normal(0, 0.02, (n, 2)), axis=0)
    est[:, 2] += np.cumsum(rng.normal(0, 0.002, n))
    stamps = 1_700_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 50_000_000
    return Trajectory2D(stamps, est), Trajectory2D(stamps, ref)


def _transform(traj, yaw, t):
    c, s = math.cos(yaw), math.sin(yaw)
    p = traj.poses_xyyaw.copy()
    p[:, :2] = p[:, :2] @ np.array([[c, s], [-s, c]]) + t
    p[:, 2] += yaw
    return Trajectory2D(traj.stamps_ns, p)


def test_alignment_recovers_a_rigid_transform_exactly():
    _est, ref = _loop()
    moved = _transform(ref, 0.7, np.array([3.0, -5.0]))
    result = ate(moved, ref, align=True)
    assert result.rmse_m < 1e-9
    assert ate(moved, ref, align=False).rmse_m > 3.0
    a = umeyama_se2(moved.poses_xyyaw[:, :2], ref.poses_xyyaw[:, :2])
    assert a.yaw_rad == pytest.approx(-0.7)


@pytest.mark.parametrize("scale", [1.0, 1.03])
def test_ate_matches_evo(tmp_path, scale):
    """SE(2) alignment for a rigidly moved estimate; Sim(2) (evo's correct_scale) when it is
    also scaled."""
    from evo.core import metrics, sync
    from evo.tools import file_interface

    est, ref = _loop()
    est = _transform(est, 0.3, np.array([1.0, 2.0]))
    est = Trajectory2D(est.stamps_ns, np.column_stack([est.poses_xyyaw[:, :2] * scale, est.poses_xyyaw[:, 2]]))
    write_tum(tmp_path / "est.tum", est)
    write_tum(tmp_path / "ref.tum", ref)
    e = file_interface.read_tum_trajectory_file(str(tmp_path / "est.tum"))
    r = file_interface.read_tum_trajectory_file(str(tmp_path / "ref.tum"))
    r, e = sync.associate_trajectories(r, e)
    e.align(r, correct_scale=scale != 1.0)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((r, e))
    ours = ate(est, ref, align=True, with_scale=scale != 1.0)
    assert ours.rmse_m == pytest.approx(ape.get_statistic(metrics.StatisticsType.rmse), rel=1e-6)
    assert ours.max_m == pytest.approx(ape.get_statistic(metrics.StatisticsType.max), rel=1e-6)
    if scale != 1.0:
        assert ours.alignment.scale == pytest.approx(1 / scale, rel=0.02)
        assert ate(est, ref, align=True).rmse_m > ours.rmse_m


def test_rpe_matches_evo(tmp_path):
    from evo.core import metrics, sync
    from evo.tools import file_interface

    est, ref = _loop()
    write_tum(tmp_path / "est.tum", est)
    write_tum(tmp_path / "ref.tum", ref)
    e = file_interface.read_tum_trajectory_file(str(tmp_path / "est.tum"))
    r = file_interface.read_tum_trajectory_file(str(tmp_path / "ref.tum"))
    r, e = sync.associate_trajectories(r, e)
    # our segments follow the reference path; evo picks them on the estimate unless told
    rpe = metrics.RPE(
        metrics.PoseRelation.translation_part, 10.0, metrics.Unit.meters, all_pairs=False, pairs_from_reference=True
    )
    rpe.process_data((r, e))
    ours = rpe_per_distance(est, ref, delta_m=10.0)
    assert ours.n_pairs == len(rpe.error)
    assert ours.trans_rmse_m == pytest.approx(rpe.get_statistic(metrics.StatisticsType.rmse), rel=1e-5)


def test_pairs_by_path_on_a_straight_line():
    xy = np.column_stack([np.arange(0, 31, 1.0), np.zeros(31)])
    assert pairs_by_path(xy, 10.0) == [(0, 10), (10, 20), (20, 30)]


def test_relative_errors_say_where_each_segment_starts_and_what_it_got_wrong():
    # 30 m along x; the estimate's heading turns 0.01 rad per metre too much, and its last
    # segment (20-30 m) is 0.5 m too long
    x = np.arange(0, 31, 1.0)
    ref = Trajectory2D(np.arange(31, dtype=np.int64), np.column_stack([x, np.zeros(31), np.zeros(31)]))
    est_x = np.where(x > 20, 20 + (x - 20) * 1.05, x)
    est = Trajectory2D(ref.stamps_ns, np.column_stack([est_x, np.zeros(31), 0.01 * x]))
    start_m, err = relative_errors(est, ref, delta_m=10.0)
    assert start_m.tolist() == [0.0, 10.0, 20.0]
    np.testing.assert_allclose(err[:, 2], 0.1, atol=1e-12)
    # in each segment's start frame: the first is right; the last ends 10.5 m along x seen
    # from a start turned 0.2 rad, against 10 m ahead
    np.testing.assert_allclose(err[0, :2], 0.0, atol=1e-12)
    np.testing.assert_allclose(err[2, :2], [10.5 * math.cos(0.2) - 10.0, -10.5 * math.sin(0.2)], atol=1e-12)


def test_map_scores_known_answer():
    truth = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    est = TrunkMap(
        np.arange(4),
        np.array([[0.05, 0.0], [1.0, 0.1], [2.9, 0.0], [10.0, 10.0]]),
        np.tile(np.eye(2) * 0.01, (4, 1, 1)),
        np.ones(4, np.int64),
    )
    s = map_scores(est, truth, radius_m=0.3)
    assert (s.n_matched, s.precision, s.recall) == (3, 0.75, 0.75)
    assert s.rmse_m == pytest.approx(math.sqrt((0.05**2 + 0.1**2 + 0.1**2) / 3))
    assert s.nees == pytest.approx((0.0025 + 0.01 + 0.01) / 0.01 / 3)


def test_majority_only_ids_drops_the_minority_and_false_detections():
    from slam.metrics import association_scores, majority_only_ids

    # trunk 5: object 1 x3, object 2 x1, a false detection; trunk 6: object 2 x2; one unassociated
    est = np.array([5, 5, 5, 5, 5, 6, 6, -1])
    tru = np.array([1, 1, 1, 2, -1, 2, 2, 3])
    out = majority_only_ids(est, tru)
    assert out.tolist() == [5, 5, 5, -1, -1, 6, 6, -1]
    assert association_scores(out[tru >= 0], tru[tru >= 0]).purity == 1.0
    # a trunk of false detections only keeps nothing
    assert majority_only_ids(np.array([4, 4]), np.array([-1, -1])).tolist() == [-1, -1]
    with pytest.raises(ValueError):
        majority_only_ids(est, tru[:3])


def test_per_pass_ids_splits_each_object_at_gaps():
    from slam.metrics import per_pass_ids

    tru = np.array([7, 7, 7, 7, 8, 8, -1])
    pose = np.array([0, 2, 40, 41, 3, 5, 6])
    out = per_pass_ids(tru, pose, gap=25)
    assert out[0] == out[1] and out[2] == out[3] and out[0] != out[2]
    assert out[4] == out[5] and out[4] not in (out[0], out[2])
    assert out[6] == -1
    assert per_pass_ids(tru, pose, gap=100)[:4].tolist() == [out[0]] * 4
