import re

import numpy as np
import pytest

from slam.errors import TrajectoryFileError
from slam.io import read_tum, write_tum
from slam.types import Trajectory2D


def _trajectory(n: int = 50) -> Trajectory2D:
    rng = np.random.default_rng(3)
    stamps = 1_790_000_000_000_000_000 + np.cumsum(rng.integers(1, 40_000_000, n))
    poses = np.column_stack([rng.normal(0, 10, n), rng.normal(0, 10, n), rng.uniform(-3.1, 3.1, n)])
    return Trajectory2D(stamps, poses)


def test_tum_round_trip_keeps_nanoseconds(tmp_path):
    traj = _trajectory()
    path = tmp_path / "t.tum"
    write_tum(path, traj)
    back = read_tum(path)
    assert np.array_equal(back.stamps_ns, traj.stamps_ns)
    assert back.poses_xyyaw[:, :2] == pytest.approx(traj.poses_xyyaw[:, :2], abs=1e-6)
    dyaw = np.angle(np.exp(1j * (back.poses_xyyaw[:, 2] - traj.poses_xyyaw[:, 2])))
    assert np.abs(dyaw).max() < 1e-7


def test_tum_is_read_by_evo(tmp_path):
    from evo.tools import file_interface

    traj = _trajectory()
    path = tmp_path / "t.tum"
    write_tum(path, traj)
    evo_traj = file_interface.read_tum_trajectory_file(str(path))
    assert evo_traj.num_poses == len(traj)
    assert evo_traj.positions_xyz[:, :2] == pytest.approx(traj.poses_xyyaw[:, :2], abs=1e-6)
    assert evo_traj.timestamps == pytest.approx(traj.stamps_ns / 1e9, abs=1e-6)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("1.0 0 0 0 0 0 0\n", "expected 8 columns"),
        ("1.0 0 0 0 0 0 0 x\n", "non-numeric"),
        ("2.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n", "timestamps must increase"),
        ("# only a comment\n", "no poses"),
    ],
)
def test_bad_tum_files(tmp_path, text, message):
    path = tmp_path / "bad.tum"
    path.write_text(text)
    with pytest.raises(TrajectoryFileError, match=message):
        read_tum(path)


def test_missing_tum_file(tmp_path):
    with pytest.raises(TrajectoryFileError, match="no such trajectory file"):
        read_tum(tmp_path / "nope.tum")


def test_write_is_atomic_no_partial_left(tmp_path):
    path = tmp_path / "t.tum"
    write_tum(path, _trajectory(3))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.tum"]


def test_a_trunk_map_reads_back_as_written_and_a_survey_needs_only_ids_and_positions(tmp_path):
    from slam.io import format_trunk_map_csv, read_trunk_map_csv
    from slam.types import TrunkMap

    written = TrunkMap(
        np.array([3, 7], np.int64),
        np.array([[1.25, -2.5], [4.0, 0.125]]),
        np.array([[[0.01, 0.002], [0.002, 0.04]], [[0.09, 0.0], [0.0, 0.01]]]),
        np.array([5, 9], np.int64),
        np.array([0.11, np.nan]),
    )
    path = tmp_path / "trunks.csv"
    path.write_text(format_trunk_map_csv(written, kinds=["trunk", "mast"]))
    back = read_trunk_map_csv(path)
    np.testing.assert_array_equal(back.ids, written.ids)
    np.testing.assert_allclose(back.positions_xy_m, written.positions_xy_m)
    np.testing.assert_allclose(back.covariances, written.covariances)
    np.testing.assert_array_equal(back.n_observations, written.n_observations)
    np.testing.assert_allclose(back.diameters_m, written.diameters_m)  # NaN where unknown
    survey = tmp_path / "survey.csv"
    survey.write_text("id,row,x_m,y_m\n1,0,0.5,1.5\n2,0,1.5,1.5\n")
    m = read_trunk_map_csv(survey)
    assert m.ids.tolist() == [1, 2] and np.isnan(m.covariances).all() and np.isnan(m.diameters_m).all()


@pytest.mark.parametrize(
    "text, message",
    [
        ("", "empty; expected a header with id, x_m, y_m"),
        ("id,x,y\n1,2,3\n", "the header has no x_m, y_m column"),
        ("id,x_m,y_m\n1,2\n", ":2: 2 cells, the header has 3"),
        ("id,x_m,y_m\n1,two,3\n", ":2: x_m is not a number: 'two'"),
        ("id,x_m,y_m\n1.5,2,3\n", ":2: id must be an integer"),
        ("id,x_m,y_m\n1,,3\n", ":2: x_m and y_m must be finite numbers"),
        ("id,x_m,y_m\n1,2,3\n1,4,5\n", "trunk id 1 appears more than once"),
        ("# a survey\nid,x_m,y_m\n\n1,2,oops\n", ":4: y_m is not a number: 'oops'"),  # the file's own line
    ],
)
def test_a_broken_trunk_map_is_one_clear_error_naming_the_line(tmp_path, text, message):
    from slam.io import read_trunk_map_csv

    path = tmp_path / "map.csv"
    path.write_text(text)
    with pytest.raises(TrajectoryFileError, match=re.escape(message)):
        read_trunk_map_csv(path)
    with pytest.raises(TrajectoryFileError, match="no such trunk map file"):
        read_trunk_map_csv(tmp_path / "nope.csv")
