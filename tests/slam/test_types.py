import math

import numpy as np
import pytest

from slam.errors import RecordError
from slam.types import BearingObservation, Odometry, Pose2D, Trajectory2D, TrunkMap, wrap_angle_rad


def test_wrap_angle_is_in_half_open_interval():
    angles = np.array([-3 * math.pi, -math.pi, 0.0, math.pi, 3 * math.pi, 7.0])
    wrapped = wrap_angle_rad(angles)
    assert np.all(wrapped > -math.pi) and np.all(wrapped <= math.pi)
    assert wrapped[1] == pytest.approx(math.pi)
    assert wrapped[5] == pytest.approx(7.0 - 2 * math.pi)


def test_a_wrapped_float_is_the_wrapped_array_to_the_bit():
    # the scalar path (Python's modulo) must give what the array path (numpy's) gives: the back
    # end's results may not depend on which one an angle took
    rng = np.random.default_rng(3)
    edges = [math.pi, -math.pi, 0.0, -0.0, 3 * math.pi, -2 * math.pi, np.nextafter(math.pi, 4.0), 1e-300]
    angles = np.concatenate([rng.normal(0.0, 4.0, 20000), rng.uniform(-1e4, 1e4, 5000), edges])
    scalar = np.array([wrap_angle_rad(float(a)) for a in angles])
    assert isinstance(wrap_angle_rad(1.0), float) and isinstance(wrap_angle_rad(np.float64(7.0)), float)
    assert scalar.tobytes() == wrap_angle_rad(angles).tobytes()
    assert wrap_angle_rad(7) == pytest.approx(7.0 - 2 * math.pi)


def test_pose_compose_inverse_between():
    a = Pose2D(1.0, 2.0, 0.5)
    b = Pose2D(-0.3, 0.7, -1.2)
    ab = a.compose(b)
    back = a.between(ab)
    assert back.as_array() == pytest.approx(b.as_array())
    identity = a.compose(a.inverse())
    assert identity.as_array() == pytest.approx([0.0, 0.0, 0.0], abs=1e-12)
    # a point 1 m ahead of a pose facing +y lands at +y
    ahead = Pose2D(0.0, 0.0, math.pi / 2).compose(Pose2D(1.0, 0.0, 0.0))
    assert (ahead.x_m, ahead.y_m) == pytest.approx((0.0, 1.0), abs=1e-12)


def test_pose_rejects_nan():
    with pytest.raises(RecordError, match="x_m must be finite"):
        Pose2D(float("nan"), 0.0, 0.0)


def test_trajectory_requires_increasing_stamps():
    with pytest.raises(RecordError, match="strictly increasing"):
        Trajectory2D(np.array([0, 2, 1]), np.zeros((3, 3)))
    with pytest.raises(RecordError, match=r"expected shape \(N, 3\)"):
        Trajectory2D(np.array([0, 1]), np.zeros((2, 2)))
    with pytest.raises(RecordError, match="2 stamps but 3 poses"):
        Trajectory2D(np.array([0, 1]), np.zeros((3, 3)))


def test_trajectory_length():
    traj = Trajectory2D(np.array([0, 1, 2]), np.array([[0, 0, 0], [3, 4, 0], [3, 5, 0]], float))
    assert traj.length_m == pytest.approx(6.0)


def test_odometry_covariance_shape():
    with pytest.raises(RecordError, match=r"expected shape \(3, 3\)"):
        Odometry(0, Pose2D(0, 0, 0), np.eye(2))


def test_bearing_observation_validation():
    obs = BearingObservation(5, bearing_rad=4.0, sigma_rad=0.01)
    assert obs.bearing_rad == pytest.approx(4.0 - 2 * math.pi)
    with pytest.raises(RecordError, match="sigma_rad must be > 0"):
        BearingObservation(5, 0.0, 0.0)
    with pytest.raises(RecordError, match="given together"):
        BearingObservation(5, 0.0, 0.1, range_m=2.0)
    assert BearingObservation(5, 0.0, 0.1, width_rad=0.02).width_rad == 0.02
    for width in (0.0, -0.01, 4.0):
        with pytest.raises(RecordError, match="width_rad must be within"):
            BearingObservation(5, 0.0, 0.1, width_rad=width)


def test_trunk_map_diameters_default_to_unknown_and_must_match_the_trunks():
    tm = TrunkMap(np.array([3, 4]), np.zeros((2, 2)))
    assert np.all(np.isnan(tm.diameters_m)) and tm.diameters_m.shape == (2,)
    assert TrunkMap(np.array([3]), np.zeros((1, 2)), diameters_m=np.array([0.1])).diameters_m[0] == 0.1
    with pytest.raises(RecordError, match="TrunkMap.diameters_m"):
        TrunkMap(np.array([3, 4]), np.zeros((2, 2)), diameters_m=np.array([0.1]))


def test_trunk_map_defaults_and_unique_ids():
    tm = TrunkMap(np.array([3, 4]), np.zeros((2, 2)))
    assert tm.covariances.shape == (2, 2, 2) and tm.n_observations.tolist() == [0, 0]
    with pytest.raises(RecordError, match="unique"):
        TrunkMap(np.array([3, 3]), np.zeros((2, 2)))
