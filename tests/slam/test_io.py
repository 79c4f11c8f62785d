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
