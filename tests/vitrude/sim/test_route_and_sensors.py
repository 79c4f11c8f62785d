import numpy as np
import pytest

from vitrude.plot import dead_reckoning_in_map
from vitrude.sim.scene import load_scene
from vitrude.sim.simulate import plan_simulation


@pytest.fixture(scope="module")
def default_sim():
    return plan_simulation(load_scene("default"))


def test_route_is_a_serpentine_that_returns_to_a_driven_alley(default_sim):
    sim = default_sim
    route, world = sim.route, sim.world
    assert 200 < route.length_m < 500  # a few hundred metres
    assert route.speed_mps.min() >= 0.3 - 1e-9 and route.speed_mps.max() <= 1.0 + 1e-9
    c = world.contour.c_of(route.x_m, route.y_m)
    alley = np.round(c / world.config.terrace_pitch_m).astype(int)
    in_row = (route.x_m > 0) & (route.x_m < world.config.row_length_m)
    visits = [a for i, a in enumerate(alley[in_row]) if i == 0 or a != alley[in_row][i - 1]]
    assert visits == [0, 1, 2, 1]
    # smooth: no jumps and bounded curvature
    step = np.hypot(np.diff(route.x_m), np.diff(route.y_m))
    assert step.max() < 0.05
    assert np.abs(np.diff(route.yaw_rad)).max() < 0.05


def test_frames_are_duration_times_rate(default_sim):
    sim = default_sim
    assert len(sim.frame_stamps_ns) == int(np.floor(sim.duration_s * 5.0))
    assert np.all(np.diff(sim.frame_stamps_ns) == 200_000_000)
    odo_dt = np.diff(sim.odometry.stamps_ns)
    assert np.all(odo_dt == 20_000_000)


def test_dead_reckoning_drifts_while_truth_is_exact(default_sim):
    sim = default_sim
    truth = sim.truth.poses_xyyaw
    t = (sim.odometry.stamps_ns - sim.start_ns) / 1e9
    expected = sim.route.pose_at(t)
    assert truth[:, :2] == pytest.approx(expected[:, :2], abs=1e-12)
    assert np.abs(np.angle(np.exp(1j * (truth[:, 2] - expected[:, 2])))).max() < 1e-12
    dr = dead_reckoning_in_map(sim.odometry.poses_xyyaw, truth[0])
    final_error = np.hypot(*(dr[-1, :2] - truth[-1, :2]))
    assert final_error > 0.01 * sim.route.length_m
    # the reported covariance grows with distance
    assert sim.odometry.covariances[-1, 0, 0] > 10 * sim.odometry.covariances[100, 0, 0]


def test_gnss_is_degraded(default_sim):
    g = default_sim.gnss
    assert g is not None
    no_fix = g.status < 0
    assert 0.05 < no_fix.mean() < 0.8
    assert np.all(np.isnan(g.xy_m[no_fix]))
    truth = default_sim.route.pose_at((g.stamps_ns[~no_fix] - default_sim.start_ns) / 1e9)[:, :2]
    err = np.hypot(*(g.xy_m[~no_fix] - truth).T)
    assert np.median(err) > 1.0  # multipath: metres, not centimetres


def test_seeds_change_sensors_and_world():
    a = plan_simulation(load_scene("tiny", {"seed": 5}))
    b = plan_simulation(load_scene("tiny", {"seed": 5}))
    c = plan_simulation(load_scene("tiny", {"seed": 6}))
    assert np.array_equal(a.odometry.poses_xyyaw, b.odometry.poses_xyyaw)
    assert np.array_equal(a.truth.poses_xyyaw, b.truth.poses_xyyaw)
    assert not np.array_equal(a.world.plants.xyz_m[:5], c.world.plants.xyz_m[:5])
