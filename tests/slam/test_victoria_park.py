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
