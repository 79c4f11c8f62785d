import numpy as np
import pytest

from slam.errors import TrajectoryFileError
from slam.victoria_park import load_victoria_park


@pytest.fixture(scope="module")
def vp():
    return load_victoria_park()


def test_counts_are_the_files(vp):
    assert vp.n_poses == 6969
    assert vp.n_trees == 151
    assert len(vp.obs_pose) == 3640
    assert len(vp.odom_from) == 6968
    assert np.all(vp.odom_to > vp.odom_from) and np.all(vp.odom_from[1:] == vp.odom_to[:-1])  # one chain
    assert set(vp.obs_pose.tolist()) <= set(vp.pose_ids.tolist())
    assert not set(vp.obs_tree.tolist()) & set(vp.pose_ids.tolist())  # trees and poses share the id space


def test_matches_gtsam_load2d(vp):
    import gtsam

    graph, _initial = gtsam.load2D(gtsam.findExampleDataFile("victoria_park.txt"))
    br = [graph.at(i) for i in range(graph.size()) if isinstance(graph.at(i), gtsam.BearingRangeFactor2D)]
    between = [graph.at(i) for i in range(graph.size()) if isinstance(graph.at(i), gtsam.BetweenFactorPose2)]
    assert len(br) == len(vp.obs_pose) and len(between) == len(vp.odom_from)
    for k in (0, 1, 1000, 3639):
        f = br[k]
        assert f.keys()[0] == vp.obs_pose[k] and gtsam.Symbol(f.keys()[1]).index() == vp.obs_tree[k]
        assert f.measured().bearing().theta() == pytest.approx(vp.obs_bearing_rad[k], abs=1e-12)
        assert f.measured().range() == pytest.approx(vp.obs_range_m[k], abs=1e-9)
        assert np.allclose(f.noiseModel().sigmas(), [vp.obs_sigma_bearing_rad[k], vp.obs_sigma_range_m[k]])
    for k in (0, 5000):
        f = between[k]
        m = f.measured()
        assert [m.x(), m.y(), m.theta()] == pytest.approx(vp.odom_xyyaw[k].tolist(), abs=1e-12)
        assert np.allclose(f.noiseModel().sigmas(), np.sqrt(np.diag(vp.odom_covariance[k])))


def test_dead_reckoning_starts_at_origin_and_drifts(vp):
    ids, poses = vp.dead_reckoning()
    assert poses.shape == (6969, 3) and ids[0] == 0
    assert poses[0] == pytest.approx([0, 0, 0])
    assert np.hypot(*poses[-1, :2]) > 1.0


def test_bad_file(tmp_path):
    bad = tmp_path / "vp.txt"
    bad.write_text("ODOMETRY 0 1 0.1\n")
    with pytest.raises(TrajectoryFileError, match="vp.txt:1: expected an ODOMETRY"):
        load_victoria_park(bad)


def test_nearest_tree_ids_assigns_each_pose_one_to_one():
    """Two trees 0.5 m apart seen from one pose, a third from another; a pose not given: -1."""
    from slam.victoria_park import VictoriaPark, nearest_tree_ids

    poses = np.array([[0.0, 0.0, 0.5], [10.0, 0.0, -1.0]])
    trees = np.array([[5.0, 3.0], [5.0, 3.5], [12.0, -4.0]])
    seen_from = np.array([1, 1, 2, 1, 3])  # pose ids; pose 3 is not in the map's poses
    tree = np.array([7, 8, 9, 7, 9])
    rel = trees[[0, 1, 2, 0, 2]] - poses[[0, 0, 1, 0, 1], :2]
    bearing = np.arctan2(rel[:, 1], rel[:, 0]) - poses[[0, 0, 1, 0, 1], 2]
    rng = np.hypot(*rel.T)
    bearing[1] -= 0.03  # tree 8's sighting moved towards tree 7 (0.18 m from 8, 0.36 m from 7)
    rng[3] += 0.3  # a second sighting of tree 7 from pose 1: one to one, it takes what is left
    vp = VictoriaPark(
        odom_from=np.array([1]),
        odom_to=np.array([2]),
        odom_xyyaw=np.zeros((1, 3)),
        odom_covariance=np.tile(np.eye(3), (1, 1, 1)),
        obs_pose=seen_from,
        obs_tree=tree,
        obs_bearing_rad=bearing,
        obs_range_m=rng,
        obs_sigma_bearing_rad=np.full(5, 0.03),
        obs_sigma_range_m=np.full(5, 0.1),
    )
    out = nearest_tree_ids(vp, np.array([1, 2]), poses, np.array([7, 8, 9]), trees)
    assert out.tolist() == [7, 8, 9, 9, -1]


def _position_rms(a, b) -> float:
    """RMS distance (m) between two estimates' positions, pose by pose."""
    return float(np.sqrt(np.mean(np.sum((a.poses_xyyaw[:, :2] - b.poses_xyyaw[:, :2]) ** 2, axis=1))))


def test_own_associations_on_the_first_3000_poses(vp):
    """Case (c) on the first 3000 poses: the front end's associations against the file's ids.
    Trees of the file closer than 1.05 m to each other at the file's own solution (4 such
    pairs; nearest neighbour disagrees with the file for 18-40 % of their sightings even there)
    are counted as one tree in the second purity."""
    from slam.metrics import association_scores
    from slam.victoria_park import (
        association_ids,
        file_slam_settings,
        nearest_tree_ids,
        run_associating_slam,
        run_landmark_slam,
    )

    last = 3000
    front = run_associating_slam(vp, last_pose=last)
    seen = np.array(sorted(front.associations))
    assert len(seen) == int(np.sum(vp.obs_pose <= last))
    all_ids = association_ids(front.associations, len(vp.obs_tree))
    ids = all_ids[seen]
    truth = vp.obs_tree[seen]
    scores = association_scores(ids, truth)
    assert scores.purity >= 0.96, scores
    assert scores.recovered_fraction >= 0.85, scores
    # pairs of file trees closer than 1.05 m at (a)'s solution of the whole file
    # (benchmarks/victoria_park.py, summary.json: near_duplicate_tree_groups)
    group = {189: 34, 179: 41, 756: 108, 4985: 4969}
    merged = association_scores(ids, np.array([group.get(int(t), int(t)) for t in truth]))
    assert merged.purity >= 0.99, merged
    # the same run, re-solved with the file's noise and our ids, is near the file's solution
    est = run_landmark_slam(vp, file_slam_settings(), last_pose=last).estimate(polish=True)
    ours = run_landmark_slam(vp, file_slam_settings(), last_pose=last, tree_ids=all_ids).estimate(polish=True)
    rms = _position_rms(ours, est)
    assert rms < 1.0, rms
    # what geometry allows: each sighting to its best-fitting tree of the file's own solution
    # agrees with the file's ids on the other trees, not on the close pairs (measured 99.87 %, 90.2 %)
    best = nearest_tree_ids(vp, est.pose_ids, est.poses_xyyaw, est.landmark_ids, est.landmarks_xy_m)
    in_pair = np.isin(truth, list(group) + list(group.values()))
    assert np.mean(best[seen][~in_pair] == truth[~in_pair]) >= 0.995
    assert np.mean(best[seen][in_pair] == truth[in_pair]) <= 0.95
    # the trunks that are two, split on the re-solved map (measured: 5 splits, all of single
    # trees of the file, their passes' centres 1.4-1.8 m apart: purity unchanged, poses 0.36 ->
    # 0.26 m from the file's solution; the pairs split only on the whole file, in the benchmark)
    from slam.map_refinement import split_merged_trunks
    from slam.victoria_park import sighting_points

    split = split_merged_trunks(all_ids, vp.obs_pose, sighting_points(vp, ours.pose_ids, ours.poses_xyyaw))
    assert split.splits
    after = association_scores(split.trunk_ids[seen], truth)
    assert after.purity >= scores.purity and after.recovered >= scores.recovered, (after, scores)
    refined = run_landmark_slam(vp, file_slam_settings(), last_pose=last, tree_ids=split.trunk_ids).estimate(True)
    rms_refined = _position_rms(refined, est)
    assert rms_refined < 0.9 * rms, (rms_refined, rms)
