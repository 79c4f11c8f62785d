import json
import math

import numpy as np
import pytest

from slam.association import AssociationSettings
from slam.errors import RecordError
from slam.io import format_associations_csv, format_trunk_map_csv, format_trunk_map_geojson, local_to_geodetic
from slam.keyframes import (
    KeyframeSettings,
    OdometryTrack,
    _blend_weights,
    is_keyframe,
    odometry_increment,
    trajectory_at_odometry,
)
from slam.landmarks import DiameterSettings
from slam.localize import LocalizeSettings, PriorMapSettings, localize
from slam.metrics import association_scores, ate, map_scores
from slam.smoother import SlamSettings
from slam.types import BearingObservation, Odometry, Pose2D, Trajectory2D, TrunkMap, wrap_angle_rad


def _odometry_along(poses, stamps, sigma=(0.01, 0.005, 0.002)):
    """Odometry records of the given poses with the covariance propagated as a driver does:
    Sigma_k = F Sigma_(k-1) F^T + G Q G^T (per-step body-frame noise ``sigma``)."""
    out = []
    cov = np.diag([1e-6, 1e-6, 1e-8])
    q = np.diag(np.square(sigma))
    for k, (p, s) in enumerate(zip(poses, stamps, strict=True)):
        if k:
            a = poses[k - 1]
            f = np.array([[1.0, 0.0, -(p[1] - a[1])], [0.0, 1.0, p[0] - a[0]], [0.0, 0.0, 1.0]])
            c, sn = math.cos(a[2]), math.sin(a[2])
            g = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
            cov = f @ cov @ f.T + g @ q @ g.T
        out.append(Odometry(int(s), Pose2D(*p), cov.copy()))
    return out


def test_increment_and_its_covariance_from_the_accumulated_stream():
    a = np.array([1.0, 2.0, 0.5])
    b = np.array([1.5, 2.4, 0.6])
    cov_a = np.diag([0.01, 0.02, 0.001])
    q_local = np.diag([1e-4, 4e-5, 1e-5])
    # the stream's covariance at b: cov_a carried through the increment plus q in a's frame
    f = np.array([[1.0, 0.0, -(b[1] - a[1])], [0.0, 1.0, b[0] - a[0]], [0.0, 0.0, 1.0]])
    c, s = math.cos(a[2]), math.sin(a[2])
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    cov_b = f @ cov_a @ f.T + rot @ q_local @ rot.T
    inc, cov = odometry_increment(a, cov_a, b, cov_b)
    d = b[:2] - a[:2]
    np.testing.assert_allclose(inc, [c * d[0] + s * d[1], -s * d[0] + c * d[1], 0.1], atol=1e-12)
    np.testing.assert_allclose(cov, q_local + np.diag([1e-6, 1e-6, 2.5e-7]), atol=1e-12)  # + the floor
    # a stream whose covariance does not grow: the floor only, never a negative variance
    _inc, cov0 = odometry_increment(a, cov_a, b, cov_a)
    assert np.all(np.linalg.eigvalsh(cov0) > 0) and np.all(np.diag(cov0) < 1e-2)


def test_keyframes_by_distance_or_rotation():
    settings = KeyframeSettings(min_distance_m=0.5, min_rotation_deg=10.0)
    assert is_keyframe(None, np.zeros(3), settings)
    assert not is_keyframe(np.zeros(3), np.array([0.3, 0.2, 0.1]), settings)
    assert is_keyframe(np.zeros(3), np.array([0.5, 0.0, 0.0]), settings)
    assert is_keyframe(np.zeros(3), np.array([0.0, 0.0, math.radians(11)]), settings)


def test_trajectory_at_every_odometry_stamp_follows_the_corrected_keyframes():
    stamps = np.arange(0, 101) * 10_000_000
    t = np.arange(101) * 0.1
    odom_poses = np.column_stack([t, np.zeros(101), np.zeros(101)])
    track = OdometryTrack(_odometry_along(odom_poses, stamps))
    kf_idx = np.array([0, 50, 100])
    # the optimiser moved the later keyframes sideways (odometry drift corrected)
    kf_poses = np.array([[0.0, 0.0, 0.0], [5.0, 0.2, 0.0], [10.0, 0.4, 0.0]])
    traj = trajectory_at_odometry(track, stamps[kf_idx], kf_poses)
    assert len(traj) == 101
    np.testing.assert_allclose(traj.poses_xyyaw[kf_idx], kf_poses, atol=1e-12)
    np.testing.assert_allclose(traj.poses_xyyaw[25], [2.5, 0.1, 0.0], atol=1e-12)  # blended halfway
    with pytest.raises(RecordError):
        track.at(int(stamps[-1]) + 1)


def test_the_correction_between_keyframes_is_blended_in_as_the_odometry_moves():
    """The correction between two keyframes goes where the odometry moved (its errors are the
    wheels'): none while it stands still, all of a slip at once where the wheels read it. A
    robot that stands for half the interval, then drives 0.3 m, its wheels reading 1.5 m it
    did not go in one step (the second keyframe optimised to where it really is): within 0.15
    m of the truth at every stamp (blended by time instead: 1.19 m just before the slip, and
    up to 0.75 m off while it stands)."""
    n = 101
    stamps = np.arange(n, dtype=np.int64) * 10_000_000
    truth_x = np.clip(np.arange(n) - 50, 0, None) * 0.006  # stands, then 0.3 m
    odom_x = truth_x + np.where(np.arange(n) >= 80, 1.5, 0.0)  # the slip between stamps 79 and 80
    track = OdometryTrack(_odometry_along(np.column_stack([odom_x, np.zeros(n), np.zeros(n)]), stamps))
    kf = np.array([0, n - 1])
    weights = _blend_weights(track, stamps[kf], np.arange(n), np.zeros(n, np.int64))
    np.testing.assert_allclose(weights[:51], 0.0, atol=1e-12)  # standing still
    np.testing.assert_allclose(weights[80] - weights[79], (1.5 + 0.006) / 1.8, atol=1e-12)  # the slip at once
    got = trajectory_at_odometry(track, stamps[kf], np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0]])).poses_xyyaw
    assert np.abs(got[:, 0] - truth_x).max() < 0.15 + 1e-9, np.abs(got[:, 0] - truth_x).max()
    # with no motion at all in an interval, by time
    still = OdometryTrack(_odometry_along(np.zeros((n, 3)), stamps))
    np.testing.assert_allclose(
        _blend_weights(still, stamps[kf], np.arange(n), np.zeros(n, np.int64)), np.arange(n) / 100
    )


def _trajectory_stamp_by_stamp(track, kf_stamps, kf_poses):
    """``trajectory_at_odometry`` as it was written before it took every stamp at once: each
    stamp's pose composed with ``Pose2D`` (the reference the vectorised one must equal), the
    blend's weight of each stamp its own call."""

    def between(a, b):
        return Pose2D(*a).between(Pose2D(*b)).as_array()

    kf_odom = np.array([track.at(int(s))[0] for s in kf_stamps])
    out = np.zeros_like(track.poses)
    k = np.searchsorted(kf_stamps, track.stamps_ns, side="right") - 1
    for n in range(len(track.stamps_ns)):
        i = max(int(k[n]), 0)
        start = Pose2D(*kf_poses[i])
        pose = start.compose(Pose2D(*between(kf_odom[i], track.poses[n]))).as_array()
        if 0 <= k[n] < len(kf_stamps) - 1:
            j = i + 1
            w = _blend_weights(track, kf_stamps, np.array([n]), np.array([i]))[0]  # tested below
            reached = start.compose(Pose2D(*between(kf_odom[i], kf_odom[j]))).as_array()
            error = np.array([*(kf_poses[j][:2] - reached[:2]), float(wrap_angle_rad(kf_poses[j][2] - reached[2]))])
            pose = pose + w * error
        out[n] = pose
    out[:, 2] = wrap_angle_rad(out[:, 2])
    return out


def test_trajectory_at_odometry_is_the_same_to_the_bit_as_composing_each_stamp():
    # a curving drive across yaw +-pi, keyframes between the odometry's stamps and the first
    # after the stream's start (stamps before it), optimised poses moved and turned off it
    rng = np.random.default_rng(7)
    n = 400
    stamps = np.arange(n, dtype=np.int64) * 20_000_000 + 5
    yaw = np.cumsum(rng.normal(0.02, 0.03, n)) + 2.9
    xy = np.cumsum(0.03 * np.column_stack([np.cos(yaw), np.sin(yaw)]), axis=0)
    track = OdometryTrack(_odometry_along(np.column_stack([xy, wrap_angle_rad(yaw)]), stamps))
    kf_stamps = np.unique(rng.integers(stamps[3], stamps[-2], 23)).astype(np.int64)
    kf_stamps[5] = stamps[100]  # one keyframe on an odometry stamp
    kf_poses = np.array([track.at(int(s))[0] for s in kf_stamps])
    kf_poses += rng.normal(0, [0.3, 0.3, 0.2], kf_poses.shape)
    kf_poses[:, 2] += 2 * math.pi * rng.integers(-1, 2, len(kf_poses))  # yaws not wrapped
    got = trajectory_at_odometry(track, kf_stamps, kf_poses).poses_xyyaw
    want = _trajectory_stamp_by_stamp(track, kf_stamps, kf_poses)
    assert np.array_equal(got, want)
    assert np.ptp(got[:, 2]) > 6.0  # the drive did cross +-pi
    bad = kf_poses.copy()
    bad[7, 1] = math.nan
    with pytest.raises(RecordError, match="y_m must be finite"):
        trajectory_at_odometry(track, kf_stamps, bad)


def _alley_run(xs=None, slip=None):
    """Two rows of trunks 1 m apart (at ``xs`` along the row, m: an irregular row), 28 m
    driven at 20 Hz, bearings at 5 Hz (0.5 deg noise, 10 % false, widths exact as seen from a
    camera 0.6 m ahead), odometry with a yaw-rate bias and, with ``slip`` ((stamp index,
    metres)), the wheels reading that much more there: (odometry, observations, their true
    trunk (-1: false), true poses, stamps, trunks, diameters, settings)."""
    rng = np.random.default_rng(3)
    xs = np.arange(0.0, 30.0, 1.0) if xs is None else np.asarray(xs, np.float64)
    trunks = np.vstack(
        [np.column_stack([xs, np.full(len(xs), 1.4)]), np.column_stack([xs + 0.5, np.full(len(xs), -1.4)])]
    )
    diameters = 0.06 + 0.02 * (np.arange(len(trunks)) % 5)
    n = 401
    stamps = (np.arange(n) * 50_000_000).astype(np.int64)  # 20 Hz
    truth = np.column_stack([np.linspace(-2.0, 26.0, n), 0.1 * np.sin(np.linspace(0, 6, n)), np.zeros(n)])
    truth[:, 2] = np.arctan2(np.gradient(truth[:, 1]), np.gradient(truth[:, 0]))
    # odometry: the true increments with noise and a yaw-rate bias, integrated
    odo = np.zeros_like(truth)
    odo[0] = truth[0]
    for k in range(1, n):
        a, b = truth[k - 1], truth[k]
        c, s = math.cos(a[2]), math.sin(a[2])
        d = b[:2] - a[:2]
        inc = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], b[2] - a[2]])
        inc += rng.normal(0, [0.002, 0.001, 0.0005]) + [0.0, 0.0, 0.0004]
        if slip is not None and k == slip[0]:
            inc[0] += slip[1]
        c, s = math.cos(odo[k - 1, 2]), math.sin(odo[k - 1, 2])
        odo[k] = odo[k - 1] + [c * inc[0] - s * inc[1], s * inc[0] + c * inc[1], inc[2]]
    odometry = _odometry_along(odo, stamps, sigma=(0.002, 0.001, 0.0007))
    sigma = math.radians(0.5)
    observations, obs_truth = [], []
    for k in range(0, n, 4):  # 5 Hz camera
        x, y, yaw = truth[k]
        for j, (tx, ty) in enumerate(trunks):
            r = math.hypot(tx - x, ty - y)
            b = math.remainder(math.atan2(ty - y, tx - x) - yaw, 2 * math.pi)
            if 0.8 < r < 8.0 and abs(b) < 0.6:
                width = diameters[j] / math.hypot(tx - x - 0.6 * math.cos(yaw), ty - y - 0.6 * math.sin(yaw))
                observations.append(
                    BearingObservation(int(stamps[k]), b + rng.normal(0, sigma), sigma, width_rad=width)
                )
                obs_truth.append(j)
                if rng.random() < 0.1:
                    observations.append(BearingObservation(int(stamps[k]), rng.uniform(-0.6, 0.6), sigma))
                    obs_truth.append(-1)
    settings = LocalizeSettings(
        keyframes=KeyframeSettings(min_distance_m=0.2),
        slam=SlamSettings(robust_kernel="huber", landmark_prior_sigma_m=50.0, min_parallax_deg=5.0),
        association=AssociationSettings(max_range_m=10.0, min_parallax_deg=5.0),
        odometry_covariance_scale=4.0,  # the yaw bias is not in the reported covariance
        diameters=DiameterSettings(viewpoint_xy_m=(0.6, 0.0)),
    )
    return odometry, observations, np.array(obs_truth), truth, stamps, trunks, diameters, settings


def test_localize_bearing_only_rows_without_ids_recovers_map_and_trajectory():
    """Two rows of trunks 1 m apart, bearings only (0.5 deg noise, 10 % false), odometry with
    a yaw bias: localize() beats dead reckoning and maps the trunks, with their diameters from
    the detections' widths (exact here, seen from a camera 0.6 m ahead of base_link; the cue
    itself off, as AssociationSettings' default)."""
    odometry, observations, obs_truth, truth, stamps, trunks, diameters, settings = _alley_run()
    n = len(stamps)
    odo = np.array([o.pose_odom_base.as_array() for o in odometry])
    result = localize(odometry, observations, settings, start_pose_xyyaw=tuple(truth[0]))
    reference = Trajectory2D(stamps, truth)
    ours = ate(result.trajectory, reference, align=False)
    dead = ate(Trajectory2D(stamps, odo), reference, align=False)
    assert len(result.trajectory) == n  # every odometry stamp
    purity = association_scores(result.trunk_ids[obs_truth >= 0], obs_truth[obs_truth >= 0])
    assert purity.purity >= 0.9, purity  # measured 92.4 %
    assert dead.max_m > 0.3
    assert ours.rmse_m < 0.5 * dead.rmse_m, (ours.rmse_m, dead.rmse_m)
    seen = np.unique([t for t in obs_truth if t >= 0])
    aligned = ate(result.trajectory, reference, align=True)
    scores = map_scores(result.trunk_map, trunks[seen], radius_m=0.5, alignment=aligned.alignment)
    # far from the simulator targets (recall >= 95 %, RMSE <= 10 cm): bearing-only
    # association along a row with clutter is the weak part (purity 92 %)
    assert aligned.rmse_m < 0.2, aligned.rmse_m
    # measured: ATE 0.17 m (dead reckoning 1.04 m), aligned 0.1 m; map recall 67 % within
    # 0.5 m, precision 70 %, RMSE 0.26 m
    assert scores.recall >= 0.65, scores
    assert scores.rmse_m < 0.35, scores
    # the matched trunks' diameters: the widths times the distances in the estimate (measured:
    # median 3.5 % off over the 46 matched, every mapped trunk has one; seen from base_link, not
    # the camera, 13.5 %)
    ratio = result.trunk_map.diameters_m[scores.matches[:, 0]] / diameters[seen][scores.matches[:, 1]]
    assert np.all(np.isfinite(result.trunk_map.diameters_m))
    assert np.median(np.abs(ratio - 1.0)) < 0.1, np.round(np.sort(ratio), 2)
    assert result.diagnostics["keyframes"] == len(result.keyframes) <= len({o.stamp_ns for o in observations})
    assert len(result.trunk_ids) == len(observations)


def test_geojson_local_and_geodetic():
    m = TrunkMap(
        np.array([3, 7]), np.array([[0.0, 0.0], [100.0, 50.0]]), np.tile(np.eye(2) * 0.01, (2, 1, 1)), np.array([4, 9])
    )
    local = json.loads(format_trunk_map_geojson(m))
    assert local["features"][1]["geometry"]["coordinates"] == [100.0, 50.0]
    assert local["features"][1]["properties"]["n_observations"] == 9
    assert "local metres" in local["properties"]["coordinates"]
    geo = json.loads(format_trunk_map_geojson(m, origin_lat_lon_deg=(41.0, -7.5)))
    lon, lat = geo["features"][1]["geometry"]["coordinates"]
    lat_ref, lon_ref = local_to_geodetic(np.array([[100.0, 50.0]]), 41.0, -7.5)
    assert (lat, lon) == pytest.approx((lat_ref[0], lon_ref[0]))
    # 50 m north is 50 m north: about 0.00045 degrees of latitude
    assert (lat - 41.0) * math.pi / 180 * 6_378_137.0 == pytest.approx(50.0, rel=1e-9)
    assert geo["features"][0]["geometry"]["coordinates"] == pytest.approx([-7.5, 41.0])


def test_trunk_diameters_are_the_median_width_times_the_distance():
    from slam.landmarks import trunk_diameters_m

    trunks = np.array([[4.0, 0.0], [0.0, 3.0], [9.0, 9.0]])
    seen_from = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
    ids = np.array([10, 10, 11, 11, 99])  # 99: not a mapped trunk
    widths = np.array([0.1 / 4, 0.1 / 2, 0.2 / 3, 0.5 / 2, 0.01])  # 11: 0.2 m seen once, 0.5 m once
    out = trunk_diameters_m(np.array([10, 11, 12]), trunks, ids, seen_from, widths)
    np.testing.assert_allclose(out[:2], [0.1, 0.5 * (0.2 + 0.5)])  # the median of two: their mean
    assert np.isnan(out[2])  # never seen
    m = TrunkMap(np.array([10, 11, 12]), trunks, diameters_m=out)
    rows = format_trunk_map_csv(m).splitlines()
    assert rows[0].endswith(",n_observations,diameter_m") and rows[1].endswith(",0.1000") and rows[3].endswith(",")
    features = json.loads(format_trunk_map_geojson(m))["features"]
    assert (
        features[0]["properties"]["diameter_m"] == pytest.approx(0.1) and "diameter_m" not in features[2]["properties"]
    )
    # sightings narrower than min_width_rad take no part: 10's both are, 11 keeps its 0.25 rad one
    wide = trunk_diameters_m(np.array([10, 11, 12]), trunks, ids, seen_from, widths, min_width_rad=0.1)
    assert np.isnan(wide[0]) and wide[1] == pytest.approx(0.5) and np.isnan(wide[2])


def test_diameter_settings_out_of_range_are_one_clear_error():
    with pytest.raises(RecordError, match="diameter settings: min_width_rad must be >= 0"):
        DiameterSettings(min_width_rad=-0.01)
    with pytest.raises(RecordError, match="viewpoint_xy_m must be two finite numbers"):
        DiameterSettings(viewpoint_xy_m=(0.2, math.nan))


def test_associations_csv():
    text = format_associations_csv(np.array([4, -1, 4]), np.array([10, 10, 20]))
    assert text.splitlines() == ["measurement_index,stamp_ns,trunk_id", "0,10,4", "1,10,", "2,20,4"]


def test_keyframe_settings_out_of_range_are_one_clear_error():
    from slam.errors import RecordError

    with pytest.raises(RecordError, match="min_distance_m must be >= 0"):
        KeyframeSettings(min_distance_m=-0.3)
    with pytest.raises(RecordError, match="min_rotation_deg must be >= 0"):
        KeyframeSettings(min_rotation_deg=-5.0)


def _survey_of(trunks, sigma_m, seed=4, covariances=True):
    rng = np.random.default_rng(seed)
    xy = trunks + rng.normal(0.0, sigma_m, trunks.shape)
    cov = np.tile(np.eye(2) * sigma_m**2, (len(trunks), 1, 1)) if covariances else np.zeros((0, 2, 2))
    return TrunkMap(np.arange(len(trunks), dtype=np.int64) + 500, xy, cov)


def test_localize_against_a_prior_map_keeps_its_ids_and_leaves_out_the_trunks_never_seen():
    """The alley run against a survey of its trunks (2 cm) and of trunks it never passes: the
    trajectory within 10 cm of the truth unaligned (dead reckoning over 0.3 m off), the map's
    trunks seen keep their ids, the ones never seen are not in the result, no new trunk (the
    default against a map); the start is found from 0.3 m off (said to within 0.2 m)."""
    odometry, observations, obs_truth, truth, stamps, trunks, _d, settings = _alley_run()
    far = trunks + [0.0, 40.0]  # another alley, never driven
    survey = _survey_of(np.vstack([trunks, far]), 0.02)
    start = (truth[0, 0] + 0.3, truth[0, 1], truth[0, 2])
    result = localize(odometry, observations, settings, start, prior_map=survey)
    reference = Trajectory2D(stamps, truth)
    assert ate(result.trajectory, reference, align=False).max_m < 0.1
    ids = result.trunk_map.ids
    seen = ids[ids < 500 + len(survey)]
    assert len(seen) and np.all(seen >= 500) and np.all(seen < 500 + len(trunks))  # none of the far alley
    d = result.diagnostics["prior_map"]
    assert d["trunks"] == len(survey) and d["trunks_seen"] == len(seen) == len(ids) and d["new_trunks"] == 0
    own = [(t, j) for t, j in zip(result.trunk_ids, obs_truth, strict=True) if j >= 0 and 500 <= t < 500 + len(trunks)]
    assert np.mean([t == 500 + j for t, j in own]) >= 0.97, len(own)
    assert result.diagnostics["isam2_optimizer"] == "gauss-newton"  # against a map (prior_map.isam2_optimizer)


def _irregular_alley(row_seed: int, offset: tuple[float, float, float], slip=None):
    """An irregular alley (vines 0.6-1.4 m apart, drawn by ``row_seed``), its 2 cm survey and a
    start ``offset`` (m, m, deg) from the truth (``slip``: ``_alley_run``'s): (odometry,
    observations, truth, reference, survey, start, settings)."""
    xs = np.cumsum(np.random.default_rng(row_seed).uniform(0.6, 1.4, 40))
    odometry, observations, _obs_truth, truth, stamps, trunks, _d, settings = _alley_run(xs[xs < 30.0], slip)
    start = (truth[0, 0] + offset[0], truth[0, 1] + offset[1], truth[0, 2] + math.radians(offset[2]))
    return odometry, observations, truth, Trajectory2D(stamps, truth), _survey_of(trunks, 0.02), start, settings


@pytest.mark.parametrize(
    ("row_seed", "offset", "found_at", "reseeded_at"),
    [
        (6, (2.0, 0.8, 8.0), (9,), (9,)),
        (5, (-1.5, -0.9, -6.0), (9,), (9,)),
        (7, (2.0, 0.8, 8.0), (20,), (19,)),
    ],
)
def test_a_start_said_tighter_than_it_is_known_is_found_and_the_run_solved_again_from_it(
    row_seed, offset, found_at, reseeded_at
):
    """An irregular alley against a 2 cm survey, the start 2.2 m and 8 deg off (or 1.7 m and
    6 deg) but said to the default 0.2 m and 2 deg: the particle filter re-seeds where the last
    ten keyframes' bearings fit the map, and the run is solved again from the start that
    gives, within 6 cm of the truth throughout (measured 0.041-0.057 m). Session 29's search
    took a look-alike place first in the first two (two passes each) and lost the third (5.97 m,
    its three restarts each from a look-alike): its random refinement left the scouts near the
    truth ranked below look-alikes; the Gauss-Newton steps find it at the first re-seed (the
    third waits a keyframe for its cloud to settle). Solved once, the first keyframes assigned
    from the wrong place pull the trajectory (measured 0.24-0.45 m RMS); without re-seeding it
    is lost (1.12-1.30 m)."""
    from dataclasses import replace

    from slam.particle_filter import ParticleSettings

    odometry, observations, truth, reference, survey, start, settings = _irregular_alley(row_seed, offset)
    result = localize(odometry, observations, settings, start, prior_map=survey)
    assert ate(result.trajectory, reference, align=False).max_m < 0.06
    found = result.diagnostics["prior_map"]["restarts"]
    assert tuple(r["found_at_keyframe"] for r in found) == found_at, found
    assert tuple(r["reseeded_at_keyframe"] for r in found) == reseeded_at, found
    # moved back along the biased odometry from its keyframe (measured 0.03-0.22 m off)
    assert np.hypot(*(np.array(found[-1]["start_pose_xyyaw"][:2]) - truth[0, :2])) < 0.5, found
    once = replace(settings, prior_map=replace(settings.prior_map, max_restarts=0))
    solved_once = localize(odometry, observations, once, start, prior_map=survey)
    assert ate(solved_once.trajectory, reference, align=False).rmse_m > 0.2
    assert (
        "restarts" not in solved_once.diagnostics["prior_map"]
        and solved_once.diagnostics["prior_map"]["particle_reseeds"]
    )
    never = replace(
        settings, prior_map=replace(settings.prior_map, particles=ParticleSettings(reseed_every_keyframes=None))
    )
    lost = localize(odometry, observations, never, start, prior_map=survey)
    assert ate(lost.trajectory, reference, align=False).rmse_m > 1.0
    assert lost.diagnostics["prior_map"]["particle_reseed_checks"] == 0


def test_the_restart_waits_till_the_re_seeded_cloud_settles_on_one_place():
    """An alley whose re-seed at keyframe 9 holds two places (the truth and a look-alike):
    restarted at once (restart_settle_keyframes 0, session 29's behaviour) the next pass starts
    from between them, 3.5 m off, and needs a second re-seed; waiting till the cloud's spread is
    within restart_settled_sigma_m (keyframe 15), one pass, from 0.22 m off (measured). A
    settle or spread out of range is one error."""
    from dataclasses import replace

    odometry, observations, truth, _reference, survey, start, settings = _irregular_alley(13, (2.5, -0.9, -10.0))

    def restarts(**prior_map):
        solved = localize(
            odometry,
            observations,
            replace(settings, prior_map=replace(settings.prior_map, **prior_map)),
            start,
            prior_map=survey,
        )
        found = solved.diagnostics["prior_map"]["restarts"]
        return [
            (r["found_at_keyframe"], float(np.hypot(*(np.array(r["start_pose_xyyaw"][:2]) - truth[0, :2]))))
            for r in found
        ]

    impatient = restarts(restart_settle_keyframes=0)
    assert [k for k, _ in impatient] == [9, 19] and impatient[0][1] > 1.0, impatient
    waited = restarts()
    assert [k for k, _ in waited] == [15] and waited[0][1] < 0.3, waited
    with pytest.raises(RecordError, match="restart_settled_sigma_m must be > 0 and restart_settle_keyframes >= 0"):
        PriorMapSettings(restart_settle_keyframes=-1)


def test_against_a_prior_map_the_graph_steps_by_prior_maps_optimizer_or_by_slams():
    """prior_map.isam2_optimizer replaces slam.isam2_optimizer against a map (None: slam's);
    dogleg and Gauss-Newton both localize the alley run within 10 cm; without a map slam's
    runs; a value neither names is one error."""
    from dataclasses import replace

    odometry, observations, _obs_truth, truth, stamps, trunks, _d, settings = _alley_run()
    survey = _survey_of(trunks, 0.02)
    reference = Trajectory2D(stamps, truth)
    for optimizer, expected in ((None, "dogleg"), ("dogleg", "dogleg"), ("gauss-newton", "gauss-newton")):
        chosen = replace(settings, prior_map=replace(settings.prior_map, isam2_optimizer=optimizer))
        result = localize(odometry, observations, chosen, tuple(truth[0]), prior_map=survey)
        assert result.diagnostics["isam2_optimizer"] == expected
        assert ate(result.trajectory, reference, align=False).max_m < 0.1, optimizer
    assert settings.slam.isam2_optimizer == "dogleg"
    assert localize(odometry, observations, settings, tuple(truth[0])).diagnostics["isam2_optimizer"] == "dogleg"
    with pytest.raises(RecordError, match="isam2_optimizer"):
        PriorMapSettings(isam2_optimizer="newton")  # type: ignore[arg-type]


def test_a_prior_map_without_covariances_needs_one_sigma_and_no_post_run_loop_closure():
    from dataclasses import replace

    from slam.loop_closure import RegistrationSettings

    odometry, observations, _truth, truth, _stamps, trunks, _d, settings = _alley_run()
    bare = _survey_of(trunks, 0.02, covariances=False)  # a survey's id, x_m, y_m only
    with pytest.raises(RecordError, match=r"no usable covariance .*--prior-map-sigma-m"):
        localize(odometry, observations, settings, tuple(truth[0]), prior_map=bare)
    with pytest.raises(RecordError, match="loop closure"):
        localize(
            odometry,
            observations,
            replace(settings, loop_closure=RegistrationSettings(), prior_map=PriorMapSettings(sigma_m=0.05)),
            tuple(truth[0]),
            prior_map=bare,
        )
    with pytest.raises(RecordError, match="sigma_m must be > 0"):
        PriorMapSettings(sigma_m=0.0)


def test_sensor_frame_adjoint_and_increment_agree_with_gtsam():
    """The odometry moved to a sensor mounted at (0.6, 0.1): the increment is the sensor poses'
    between (T^-1 inc T), and the covariance maps by GTSAM's Pose2 adjoint of T^-1, so that a
    perturbation of the base's increment moves the sensor's as the Jacobian says."""
    import gtsam

    from slam.keyframes import base_pose, sensor_adjoint, sensor_increment, sensor_pose

    mount = (0.6, 0.1)
    np.testing.assert_allclose(sensor_adjoint(mount), gtsam.Pose2(*mount, 0.0).inverse().AdjointMap(), atol=1e-15)
    a, b = np.array([1.0, 2.0, 0.5]), np.array([1.8, 2.5, 0.9])
    inc = Pose2D(*a).between(Pose2D(*b)).as_array()
    cov = np.diag([1e-4, 4e-5, 1e-5])
    moved, moved_cov = sensor_increment(inc, cov, mount)
    np.testing.assert_allclose(
        moved, Pose2D(*sensor_pose(a, mount)).between(Pose2D(*sensor_pose(b, mount))).as_array(), atol=1e-12
    )
    np.testing.assert_allclose(base_pose(sensor_pose(b, mount), mount), b, atol=1e-12)
    # a small perturbation xi of the base's increment moves the sensor's by Ad xi
    xi = np.array([1e-5, -2e-5, 3e-5])
    base_moved = gtsam.Pose2(*inc).retract(xi)
    sensor_moved = sensor_increment(np.array([base_moved.x(), base_moved.y(), base_moved.theta()]), cov, mount)[0]
    delta = gtsam.Pose2(*moved).localCoordinates(gtsam.Pose2(*sensor_moved))
    np.testing.assert_allclose(delta, sensor_adjoint(mount) @ xi, atol=1e-9)
    ad = sensor_adjoint(mount)
    np.testing.assert_allclose(moved_cov, ad @ cov @ ad.T, atol=1e-15)


def _offset_camera_run(mount):
    """Noise-free: a base driving a gentle curve past two rows of trunks, bearings measured from
    a camera at ``mount`` (base frame, the base's heading), exact odometry: (odometry,
    observations, their trunk ids, true poses, stamps, trunks)."""
    xs = np.arange(0.0, 12.0, 1.0)
    trunks = np.vstack(
        [np.column_stack([xs, np.full(len(xs), 1.4)]), np.column_stack([xs + 0.5, np.full(len(xs), -1.4)])]
    )
    n = 121
    stamps = (np.arange(n) * 100_000_000).astype(np.int64)
    truth = np.column_stack([np.linspace(-2.0, 10.0, n), 0.2 * np.sin(np.linspace(0, 3, n)), np.zeros(n)])
    truth[:, 2] = np.arctan2(np.gradient(truth[:, 1]), np.gradient(truth[:, 0]))
    odometry = _odometry_along(truth, stamps, sigma=(1e-4, 1e-4, 1e-5))
    observations, ids = [], []
    for k in range(n):
        x, y, yaw = truth[k]
        cx = x + math.cos(yaw) * mount[0] - math.sin(yaw) * mount[1]
        cy = y + math.sin(yaw) * mount[0] + math.cos(yaw) * mount[1]
        for j, (tx, ty) in enumerate(trunks):
            b = math.remainder(math.atan2(ty - cy, tx - cx) - yaw, 2 * math.pi)
            if 0.5 < math.hypot(tx - cx, ty - cy) < 6.0 and abs(b) < 0.8:
                observations.append(BearingObservation(int(stamps[k]), b, math.radians(0.2)))
                ids.append(j)
    return odometry, observations, np.array(ids), truth, stamps, trunks


def test_localize_with_bearings_from_an_offset_camera_recovers_the_trunks_exactly():
    """Known answer: noise-free bearings from a camera 0.6 m ahead and 0.1 m left of base_link,
    the true ids: with ``sensor_xy_m`` the trunks and the base's trajectory come back to 1e-6 m
    (measured: 1e-14); taken as bearings from base_link the same data maps them 0.6 m off."""
    mount = (0.6, 0.1)
    odometry, observations, ids, truth, stamps, trunks = _offset_camera_run(mount)
    settings = LocalizeSettings(keyframes=KeyframeSettings(min_distance_m=0.2), slam=SlamSettings(min_parallax_deg=2.0))
    reference = Trajectory2D(stamps, truth)

    def worst_trunk_error(result) -> float:
        return max(
            float(np.linalg.norm(xy - trunks[t]))
            for t, xy in zip(result.trunk_map.ids, result.trunk_map.positions_xy_m, strict=True)
        )

    known = localize(odometry, observations, settings, tuple(truth[0]), known_ids=ids, sensor_xy_m=mount)
    assert len(known.trunk_map) >= len(np.unique(ids)) - 2  # the first of each row: too little parallax
    assert worst_trunk_error(known) < 1e-6, worst_trunk_error(known)
    assert ate(known.trajectory, reference, align=False).max_m < 1e-6
    np.testing.assert_allclose(known.keyframes.poses_xyyaw[0], truth[0], atol=1e-6)  # the base's, not the camera's
    wrong = localize(odometry, observations, settings, tuple(truth[0]), known_ids=ids)
    assert worst_trunk_error(wrong) > 0.3, worst_trunk_error(wrong)


def test_localize_against_a_prior_map_with_the_particle_filter_beside_the_graph():
    """prior_map.particle_filter: the filter runs beside the graph and its pose is taken where
    more detections fit from it; on the alley run (bearings from base_link) the trajectory
    stays within 10 cm of the truth, unaligned, as without it."""
    from dataclasses import replace

    odometry, observations, _obs_truth, truth, stamps, trunks, _d, settings = _alley_run()
    survey = _survey_of(trunks, 0.02)
    settings = replace(settings, prior_map=replace(settings.prior_map, particle_filter=True))
    reference = Trajectory2D(stamps, truth)
    result = localize(odometry, observations, settings, tuple(truth[0]), prior_map=survey)
    assert ate(result.trajectory, reference, align=False).max_m < 0.1
    assert result.diagnostics["prior_map"]["particle_resamples"] > 0
    d = result.diagnostics["prior_map"]  # KLD-sampling: the cloud that has the pose is the smallest allowed
    assert d["particles_median"] == settings.prior_map.particles.min_count < d["particles_max"] <= 1000, d
    assert "pose_hints_taken" in result.diagnostics["association"]


@pytest.mark.parametrize(("row_seed", "reseeded_by"), [(5, 70), (6, 70), (7, 90)])
def test_a_slip_after_the_checks_schedule_is_found_where_the_filters_fit_falls(row_seed, reseeded_by):
    """An irregular alley against a 2 cm survey, the wheels reading 1.5 m too far halfway
    (about keyframe 50), the filter's scheduled checks over by keyframe 20: without the
    trigger (``particles.reseed_trigger_nats``) the run stays lost to its end (measured 0.92-1.87
    m over the last 40 stamps), with it a check where the cloud's fit fell (and its follow-up a
    window later: the first one's window straddles the slip) re-seeds the cloud by keyframe 60-80
    and the graph follows it (measured 0.026-0.043 m); the keyframes before the slip keep
    their place (no restart: a triggered re-seed is of a slip, not of the start)."""
    from dataclasses import replace

    odometry, observations, truth, reference, survey, start, settings = _irregular_alley(
        row_seed, (0, 0, 0), (200, 1.5)
    )
    pm = settings.prior_map
    ends = {}
    for trigger in (None, pm.particles.reseed_trigger_nats):
        particles = replace(pm.particles, reseed_until_keyframe=20, reseed_trigger_nats=trigger)
        run = replace(settings, prior_map=replace(pm, particle_filter=True, particles=particles))
        result = localize(odometry, observations, run, start, prior_map=survey)
        error = np.hypot(*(result.trajectory.poses_xyyaw[:, :2] - truth[:, :2]).T)
        ends[trigger] = float(error[-40:].max())
        d = result.diagnostics["prior_map"]
        if trigger is not None:
            assert error[:190].max() < 0.1, error[:190].max()
            assert d["particle_reseed_checks_triggered"] and d["particle_reseeds"], d
            assert all(50 <= k <= reseeded_by for k in d["particle_reseeds"]), d["particle_reseeds"]
            assert "restarts" not in d, d.get("restarts")
    assert ends[None] > 0.5 and ends[pm.particles.reseed_trigger_nats] < 0.08, ends


@pytest.mark.parametrize("row_seed", [5, 6, 7])
def test_after_a_slip_found_late_the_keyframes_since_are_associated_again_from_the_reseed(row_seed):
    """The slip test's alleys (1.5 m too far at keyframe 50, re-seeded at 60, 68 or 80): the
    keyframes between were associated while the graph followed the wheels off, and stay 1.46-1.56
    m off (measured) where nothing looks back; associated again from the re-seeded pose moved
    back along the odometry (``prior_map.slip_*``: both sides walked and fitted keyframe by
    keyframe), the odometry into the slip loosened, they come within 10 cm from the slip on
    (measured 0.038 / 0.078 / 0.042 m), the split at the slip's keyframe itself (with the
    filter's poses of the time against moved-back poses fitted once, and a cost per keyframe,
    row 6's came one keyframe late); ``vitrude localize``'s line against a map says where
    (``vitrude.pipeline.prior_map_line``)."""
    from dataclasses import replace

    from vitrude.pipeline import prior_map_line

    odometry, observations, truth, _reference, survey, start, settings = _irregular_alley(
        row_seed, (0, 0, 0), (200, 1.5)
    )
    pm = settings.prior_map
    particles = replace(pm.particles, reseed_until_keyframe=20)
    worst = {}
    for slip_keyframes in (None, pm.slip_keyframes):
        run = replace(
            settings, prior_map=replace(pm, particle_filter=True, particles=particles, slip_keyframes=slip_keyframes)
        )
        result = localize(odometry, observations, run, start, prior_map=survey)
        d = result.diagnostics["prior_map"]
        (reseeded,) = d["particle_reseeds"]
        keyframe_stamps = result.keyframes.stamps_ns
        slip_at = int(
            np.searchsorted(keyframe_stamps, result.trajectory.stamps_ns[200])
        )  # the odometry into it slipped
        between = (result.trajectory.stamps_ns >= keyframe_stamps[slip_at]) & (
            result.trajectory.stamps_ns < keyframe_stamps[reseeded]
        )
        worst[slip_keyframes] = float(
            np.hypot(*(result.trajectory.poses_xyyaw[between, :2] - truth[between, :2]).T).max()
        )
        said = prior_map_line(result.diagnostics)  # vitrude localize's line against a map
        if slip_keyframes is None:
            assert d["slips"] == [], d["slips"]
            assert "a slip" not in said, said
        else:
            (slip,) = d["slips"]
            assert slip["reseeded_at_keyframe"] == reseeded and slip["slip_into_keyframe"] == slip_at, slip
            assert f"; a slip into keyframe {slip_at} (found at {reseeded}): " in said, said
            assert slip["detections_assigned_again"] >= 0.8 * slip["observations_dropped"], slip
    assert worst[None] > 1.0 and worst[pm.slip_keyframes] < 0.1, worst


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"slip_keyframes": 0}, "slip_keyframes must be >= 1"),
        ({"slip_sigma_m": 0.0}, "slip_min_gain, slip_sigma_m and slip_sigma_deg must be > 0"),
        ({"slip_apart_probability": 1.0}, "slip_apart_probability must be within"),
    ],
)
def test_slip_settings_out_of_range_are_one_clear_error(change, message):
    with pytest.raises(RecordError, match=message):
        PriorMapSettings(**change)
