import math
from dataclasses import replace
from functools import partial

import gtsam
import numpy as np
import pytest

from slam.association import (
    DROP_REASONS,
    AssociatingSlam,
    AssociationSettings,
    Measurement,
    assign,
    assign_with_margins,
    correlative_pose,
    fit_pose,
    gate_chi2,
    predict,
)
from slam.graph import xyyaw_of
from slam.metrics import association_scores
from slam.smoother import LandmarkSlam, SlamSettings


def test_predict_jacobians_match_finite_differences_in_gtsams_tangent_spaces():
    pose = np.array([1.0, -2.0, 0.7])
    lm = np.array([4.0, 1.5])
    z, h_pose, h_lm = predict(pose, lm)
    p = gtsam.Pose2(*pose)
    eps = 1e-6
    for k in range(3):
        delta = np.zeros(3)
        delta[k] = eps
        q = p.retract(delta)
        dz = (predict(np.array([q.x(), q.y(), q.theta()]), lm)[0] - z) / eps
        np.testing.assert_allclose(dz, h_pose[:, k], atol=1e-5)
    for k in range(2):
        d = np.zeros(2)
        d[k] = eps
        np.testing.assert_allclose((predict(pose, lm + d)[0] - z) / eps, h_lm[:, k], atol=1e-5)
    # and the measurement itself agrees with gtsam's bearing/range
    assert z[0] == pytest.approx(p.bearing(gtsam.Point2(*lm)).theta())
    assert z[1] == pytest.approx(p.range(gtsam.Point2(*lm)))


def test_assign_is_one_to_one_and_respects_the_gate():
    cost = np.array([[1.0, 2.0, 50.0], [1.5, 40.0, 50.0], [50.0, 50.0, 50.0]])
    pairs = assign(cost, gate=9.21)
    assert sorted(pairs) == [(0, 1), (1, 0)]  # the global optimum, not row 0's nearest
    assert gate_chi2(0.99, 2) == pytest.approx(9.2103, abs=1e-3)
    assert gate_chi2(0.99, 1) == pytest.approx(6.6349, abs=1e-3)


def _rows_world(spacing_m=1.0, length_m=30.0, half_width_m=1.4):
    """Two rows of trunks ``spacing_m`` apart along x, at y = +-half_width (a vineyard alley)."""
    xs = np.arange(0.0, length_m + 1e-9, spacing_m)
    left = np.column_stack([xs, np.full(len(xs), half_width_m)])
    right = np.column_stack([xs + 0.5 * spacing_m, np.full(len(xs), -half_width_m)])
    return np.vstack([left, right])


def _drive(
    trunks,
    with_range,
    false_rate=0.1,
    seed=0,
    step_m=0.25,
    n_steps=100,
    range_sigma_fraction=None,
    sigma_b=0.01,
    diameters_m=None,
    prior_map=None,
    odometry_scale=1.0,
    start_offset=(0.0, 0.0, 0.0),
    slam_overrides=None,
    seen_within_m=6.0,
    narrow_fraction=0.0,
    slip=None,
    pose_hint=None,
    odometry_cov_factor=1.0,
    **assoc,
):
    """Drive down the alley; returns (AssociatingSlam, true ids per detection index, truth
    poses). Bearings have a ``sigma_b`` (rad) sigma; ranges 5 cm, or ``range_sigma_fraction``
    of the range; with ``diameters_m`` (one per trunk) each detection has an apparent width
    (diameter over distance, 0.17 log-sigma; clutter 0.01-0.1 rad); ``prior_map`` ((ids,
    points, covariances)) is known before the run; the wheels read ``odometry_scale`` times
    the travel; the first pose is given ``start_offset`` off the truth (robot frame);
    trunks are seen within ``seen_within_m``; a ``narrow_fraction`` of the widths are 2-6
    times too narrow (as a detector's, of a trunk partly hidden); ``slip`` ((step, metres)):
    at that step the wheels read that much more; ``pose_hint(step, true pose)`` gives
    ``observe`` its pose hint; the odometry is said ``odometry_cov_factor`` times looser than
    it is (in covariance, as ``vitrude localize`` against a map); ``slam_overrides`` and
    ``assoc`` override slam and association settings."""
    rng = np.random.default_rng(seed)
    width_rng = np.random.default_rng([seed, 1])  # the same bearings with widths or without
    settings = SlamSettings(
        robust_kernel="huber", landmark_prior_sigma_m=50.0, min_parallax_deg=5.0, **(slam_overrides or {})
    )
    front = AssociatingSlam(
        LandmarkSlam(settings),
        AssociationSettings(**{"min_parallax_deg": 5.0, "max_range_m": 10.0, "active_keyframes": 8, **assoc}),
    )
    poses = np.column_stack(
        [np.arange(n_steps) * step_m - 2.0, 0.05 * np.sin(np.arange(n_steps) / 9.0), np.zeros(n_steps)]
    )
    poses[:, 2] = np.gradient(poses[:, 1], step_m)
    if prior_map is not None:
        front.add_prior_map(*prior_map)
    start = gtsam.Pose2(*poses[0]).compose(gtsam.Pose2(*start_offset))
    front.add_first_pose(0, (start.x(), start.y(), start.theta()))
    truth_ids: list[int] = []
    odo_sigma = np.array([0.01, 0.005, 0.003])
    for i in range(n_steps):
        if i > 0:
            a, b = poses[i - 1], poses[i]
            c, s = math.cos(a[2]), math.sin(a[2])
            d = b[:2] - a[:2]
            inc = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], b[2] - a[2]]) + rng.normal(0, odo_sigma)
            inc[:2] *= odometry_scale
            if slip is not None and i == slip[0]:
                inc[0] += slip[1]
            front.add_odometry(i, inc, np.diag(odo_sigma**2) * odometry_cov_factor)
        measurements = []
        x, y, yaw = poses[i]
        for j, (tx, ty) in enumerate(trunks):
            dx, dy = tx - x, ty - y
            r = math.hypot(dx, dy)
            b = math.atan2(dy, dx) - yaw
            if 0.8 < r < seen_within_m and abs(b) < math.radians(60):
                sigma_r = 0.05 if range_sigma_fraction is None else range_sigma_fraction * r
                truth_ids.append(j)
                width = None if diameters_m is None else diameters_m[j] / r * math.exp(width_rng.normal(0, 0.17))
                if width is not None and width_rng.random() < narrow_fraction:
                    width /= math.exp(width_rng.uniform(math.log(2.0), math.log(6.0)))
                measurements.append(
                    Measurement(
                        len(truth_ids) - 1,
                        b + rng.normal(0, sigma_b),
                        sigma_b,
                        r + rng.normal(0, sigma_r) if with_range else None,
                        sigma_r if with_range else None,
                        width,
                    )
                )
        n_false = rng.binomial(len(measurements), false_rate)
        for _ in range(n_false):  # clutter: anywhere in the field of view
            truth_ids.append(-1)
            bearing = rng.uniform(-1.0, 1.0)
            r = rng.uniform(1.0, 6.0) if with_range else None
            sigma = None if r is None else 0.05 if range_sigma_fraction is None else range_sigma_fraction * r
            width = None if diameters_m is None else math.exp(width_rng.uniform(math.log(0.01), math.log(0.1)))
            measurements.append(Measurement(len(truth_ids) - 1, bearing, sigma_b, r, sigma, width))
        front.observe(measurements, None if pose_hint is None else pose_hint(i, poses[i]))
        front.update()
    front.finish()
    return front, np.array(truth_ids), poses


@pytest.mark.parametrize(
    "with_range, false_rate, min_purity, min_recovered, max_false_associated, map_median_m, map_max_m",
    [
        (True, 0.1, 0.99, 0.95, 0.1, 0.05, 0.25),
        # bearing only (measured: 99.2 % purity, 51/57 recovered without clutter; 97.9 %,
        # 50/57 and 23 % of the clutter associated with 10 % clutter): below the 99 % aimed at
        (False, 0.0, 0.99, 0.85, 0.0, 0.15, None),
        (False, 0.1, 0.97, 0.85, 0.3, 0.15, None),
    ],
)
def test_rows_of_trunks_one_metre_apart_with_false_detections(
    with_range, false_rate, min_purity, min_recovered, max_false_associated, map_median_m, map_max_m
):
    trunks = _rows_world()
    front, truth, poses = _drive(trunks, with_range, false_rate=false_rate)
    est_ids = np.full(len(truth), -1)
    for k, t in front.associations.items():
        if t is not None:
            est_ids[k] = t
    real = truth >= 0
    scores = association_scores(est_ids[real], truth[real])
    assert scores.purity >= min_purity, scores
    assert scores.recovered_fraction >= min_recovered, scores
    if false_rate:  # clutter: nearly all rejected (one may land on a trunk's prediction by chance)
        assert np.mean(est_ids[~real] >= 0) <= max_false_associated
    # the map (not aligned: odometry drift included) against the true trunks
    est = front.estimate(polish=True)
    errors = []
    for trunk_id, xy in zip(est.landmark_ids, est.landmarks_xy_m, strict=True):
        members = truth[(est_ids == trunk_id) & real]
        if len(members):
            errors.append(np.hypot(*(xy - trunks[np.bincount(members).argmax()])))
    assert np.median(errors) < map_median_m, np.round(np.sort(errors), 3)
    if map_max_m is not None:
        assert np.max(errors) < map_max_m, np.round(np.sort(errors)[-5:], 3)


def test_loose_ranges_gate_tightly_once_an_objects_sightings_are_fused():
    """Ranges with a 12 % sigma (the simulator check's) and 10 % clutter: a track predicting
    from its latest sighting alone gates 0.5 m along the ray and hops to the next trunk of the
    row (measured 97.0 % purity); its ranged sightings fused, 98.2 % (seeds 1-3: 99.3-99.7 %
    against 95.3-96.7 %)."""
    purity = {}
    for fuse in (True, False):
        front, truth, _poses = _drive(
            _rows_world(), True, false_rate=0.1, range_sigma_fraction=0.12, fuse_ranged_sightings=fuse
        )
        est_ids = np.full(len(truth), -1)
        for k, t in front.associations.items():
            if t is not None:
                est_ids[k] = t
        real = truth >= 0
        purity[fuse] = association_scores(est_ids[real], truth[real]).purity
    assert purity[True] >= 0.98 and purity[True] - purity[False] >= 0.01, purity


def test_without_continuity_gates_rows_one_metre_apart_are_confused():
    """The same alley, gated only with a 3 m sensor noise: trunks 1 m apart cannot be told
    apart (the test above is not passing by construction)."""
    trunks = _rows_world()
    rng_front, truth, _ = _drive(trunks, True, false_rate=0.0)
    good = association_scores(
        np.array(
            [-1 if rng_front.associations.get(k) is None else rng_front.associations[k] for k in range(len(truth))]
        ),
        truth,
    )
    assert good.purity >= 0.99
    wide = AssociationSettings(local_bearing_sigma_rad=0.5, local_range_sigma_m=3.0, max_range_m=10.0)
    front = AssociatingSlam(LandmarkSlam(SlamSettings(robust_kernel="huber")), wide)
    front.add_first_pose(0, (0.0, 0.0, 0.0))
    truth_ids = []
    for i in range(40):
        if i:
            front.add_odometry(i, (0.25, 0.0, 0.0), np.diag([1e-4, 1e-4, 1e-5]))
        ms = []
        for j, (tx, ty) in enumerate(trunks):
            dx, dy = tx - 0.25 * i, ty
            if 0.8 < math.hypot(dx, dy) < 6.0 and abs(math.atan2(dy, dx)) < math.radians(60):
                truth_ids.append(j)
                ms.append(Measurement(len(truth_ids) - 1, math.atan2(dy, dx), 0.5, math.hypot(dx, dy), 3.0))
        front.observe(ms)
        front.update()
    front.finish()
    est = np.array([-1 if front.associations.get(k) is None else front.associations[k] for k in range(len(truth_ids))])
    assert association_scores(est, np.array(truth_ids)).purity < 0.9


def _two_passes(first_xy, second_xy, dormant: bool, frames=((14, 15), (44, 45)), **overrides):
    """Out along y = 0 and back along y = 0.5 (0.5 m steps); a trunk seen with a range at
    ``frames`` of each pass (default twice, never three times in a row; ``first_xy`` on the
    way out, ``second_xy`` on the way back): (AssociatingSlam, detection indices per pass)."""
    settings = AssociationSettings(
        min_sightings=3, track_timeout_keyframes=5, active_keyframes=3, dormant_tracks=dormant, **overrides
    )
    front = AssociatingSlam(LandmarkSlam(SlamSettings(robust_kernel="huber")), settings)
    poses = [(0.5 * i, 0.0, 0.0) for i in range(30)] + [(0.5 * (59 - i), 0.5, math.pi) for i in range(30, 60)]
    front.add_first_pose(0, poses[0])
    rng = np.random.default_rng(3)
    index = 0
    passes: list[list[int]] = [[], []]
    for i, (x, y, yaw) in enumerate(poses):
        if i:
            a = gtsam.Pose2(*poses[i - 1]).between(gtsam.Pose2(x, y, yaw))
            inc = np.array([a.x(), a.y(), a.theta()]) + rng.normal(0, [0.005, 0.005, 0.001])
            front.add_odometry(i, inc, np.diag([0.01, 0.01, 0.002]) ** 2)
        target = first_xy if i in frames[0] else second_xy if i in frames[1] else None
        ms = []
        if target is not None:
            dx, dy = target[0] - x, target[1] - y
            b = math.atan2(dy, dx) - yaw
            ms.append(Measurement(index, math.atan2(math.sin(b), math.cos(b)), 0.01, math.hypot(dx, dy), 0.05))
            passes[i > 30].append(index)
            index += 1
        front.observe(ms)
        front.update()
    front.finish()
    return front, passes


def test_a_trunk_seen_twice_on_each_of_two_passes_is_mapped_from_its_dormant_track():
    front, passes = _two_passes((10.0, 3.0), (10.0, 3.0), dormant=True)
    ids = {front.associations[k] for p in passes for k in p}
    assert len(ids) == 1 and None not in ids, front.associations
    assert front.diagnostics.dormant_revived == 1
    est = front.estimate()
    assert np.hypot(*(est.landmarks_xy_m[0] - (10.0, 3.0))) < 0.1
    # without dormant tracks each pass is too short: nothing is mapped
    front, passes = _two_passes((10.0, 3.0), (10.0, 3.0), dormant=False)
    assert all(front.associations[k] is None for p in passes for k in p)
    # two trunks 0.6 m apart (within dormant_search_m: the gate decides), one per pass
    front, passes = _two_passes((10.0, 3.0), (10.0, 3.6), dormant=True)
    assert all(front.associations[k] is None for p in passes for k in p)
    assert front.diagnostics.dormant_revived == 0


@pytest.mark.parametrize("track_reobservation", [True, False])
def test_a_loop_closes_only_when_tracks_may_reobserve_mapped_trunks(track_reobservation):
    """A trunk seen four times on the way out and four on the way back: the second pass's track
    merges into the trunk (one trunk), or with ``track_reobservation`` off is a second trunk."""
    front, passes = _two_passes(
        (10.0, 3.0),
        (10.0, 3.0),
        dormant=False,
        frames=(range(12, 16), range(42, 46)),
        single_reobservation=False,
        track_reobservation=track_reobservation,
    )
    first = {front.associations[k] for k in passes[0]}
    second = {front.associations[k] for k in passes[1]}
    assert len(first) == 1 and len(second) == 1 and None not in first | second, front.associations
    assert (first == second) is track_reobservation
    assert front.diagnostics.loop_closures == int(track_reobservation)


def _purity(front, truth) -> float:
    est_ids = np.array([-1 if front.associations.get(k) is None else front.associations[k] for k in range(len(truth))])
    return association_scores(est_ids[truth >= 0], truth[truth >= 0]).purity


def test_the_trunks_width_tells_neighbours_apart_where_their_bearings_cannot():
    """Bearing only, 1.5 deg of noise (neighbours in a row 1 m apart are a few degrees apart),
    10 % clutter, trunk diameters 5-20 cm: the width cue raises the purity (measured, seeds
    0 / 1 / 2: 78.1 / 82.2 / 74.7 % without it, 91.6 / 89.6 / 87.5 % with it); with no widths
    in the detections the cue changes nothing."""
    trunks = _rows_world()
    diameters = np.exp(np.random.default_rng(7).uniform(math.log(0.05), math.log(0.2), len(trunks)))
    drive = partial(_drive, trunks, False, sigma_b=0.026)
    without = _purity(*drive(diameters_m=diameters)[:2])
    with_cue = _purity(*drive(diameters_m=diameters, width_log_sigma=0.17)[:2])
    assert with_cue >= without + 0.08, (with_cue, without)
    front, truth, _ = drive(width_log_sigma=0.17)  # no widths: as without the cue
    plain, _truth, _ = drive()
    assert front.associations == plain.associations


def test_dropped_detections_are_counted_by_why_their_track_never_became_a_trunk():
    # bearing only, with clutter: each dropped detection counted once, under a known reason
    front, _truth, _poses = _drive(_rows_world(), with_range=False, false_rate=0.1)
    d = front.diagnostics
    assert sum(d.dropped_detections_by_reason.values()) == d.dropped_detections > 0
    assert set(d.dropped_detections_by_reason) <= set(DROP_REASONS)
    assert d.dropped_detections_by_reason["short"] > 0  # clutter: lone false detections
    # a trunk 20 m dead ahead, seen 8 times over 1.75 m: its rays part by 0.1 deg, never 5
    front = AssociatingSlam(LandmarkSlam(SlamSettings(robust_kernel="huber")), AssociationSettings(min_sightings=3))
    front.add_first_pose(0, (0.0, 0.0, 0.0))
    for i in range(8):
        if i:
            front.add_odometry(i, (0.25, 0.0, 0.0), np.diag([0.01, 0.01, 0.002]) ** 2)
        front.observe([Measurement(i, math.atan2(0.5, 20.0 - 0.25 * i), 0.01)])
        front.update()
    front.finish()
    assert front.diagnostics.dropped_detections_by_reason == {"parallax": 8}
    assert all(front.associations[i] is None for i in range(8))


def _near_trunk_track(settings: AssociationSettings) -> list[int | None]:
    """One trunk 2.5 m ahead and 1.6 m to the left, 0.12 m wide, seen from 6 keyframes 0.3 m
    apart (no noise): each detection's trunk id."""
    front = AssociatingSlam(LandmarkSlam(SlamSettings(robust_kernel="huber")), settings)
    front.add_first_pose(0, (0.0, 0.0, 0.0))
    for i in range(6):
        if i:
            front.add_odometry(i, (0.3, 0.0, 0.0), np.diag([0.01, 0.01, 0.002]) ** 2)
        dx, dy = 2.5 - 0.3 * i, 1.6
        front.observe([Measurement(i, math.atan2(dy, dx), 0.01, width_rad=0.12 / math.hypot(dx, dy))])
        front.update()
    front.finish()
    return [front.associations[i] for i in range(6)]


def test_a_near_trunks_young_track_continues_at_the_depth_its_width_gives():
    """A bearing-only track of one ray continues with the detection whose ray turned least (as
    for a far trunk): a near trunk's ray turns by 3-6 sigmas per keyframe, so its track never
    grows and the trunk is never mapped. With ``ray_depth_diameter_m`` the ray's point at the
    depth the width gives predicts the next bearing, and the trunk is mapped from all six."""
    base = AssociationSettings(min_sightings=3, min_parallax_deg=5.0)
    assert _near_trunk_track(base) == [None] * 6
    with_depth = _near_trunk_track(replace(base, ray_depth_diameter_m=0.1))
    assert with_depth[0] is not None and with_depth == [with_depth[0]] * 6


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"gate_probability": 1.5}, "gate_probability must be within"),  # every gate open: nothing mapped
        ({"reobservation_gate_probability": 0.0}, "reobservation_gate_probability"),
        ({"min_sightings": 1}, "min_sightings must be >= 2"),
        ({"active_keyframes": 0}, "active keyframes must be >= 1"),
        ({"max_range_m": -1.0}, "max_range_m must be > 0"),
        ({"local_bearing_sigma_rad": 0.0}, "local sigmas must be > 0"),
        ({"ray_window": 1}, "ray_window must be >= 2"),
        ({"width_log_sigma": 0.0}, "width_log_sigma must be > 0"),
        ({"width_cost_cap": -1.0}, "width_cost_cap must be >= 0"),
        ({"width_window": 0}, "width_window must be >= 1"),
        ({"ray_depth_diameter_m": 0.0}, "ray_depth_diameter_m must be > 0"),
        ({"ray_depth_log_sigma": -0.1}, "ray_depth_log_sigma must be > 0"),
        ({"prior_search_keyframes": 0}, "prior_search_keyframes must be >= 1"),
        ({"prior_fitted_ambiguity_margin": -1.0}, "prior_fitted_ambiguity_margin must be >= 0"),
    ],
)
def test_association_settings_out_of_range_are_one_clear_error(change, message):
    from slam.errors import RecordError

    with pytest.raises(RecordError, match=message):
        AssociationSettings(**change)


def _survey(trunks, sigma_m=0.02, seed=5):
    """A prior map of ``trunks``: ids of its own (100 on), each moved by ``sigma_m`` of noise."""
    rng = np.random.default_rng(seed)
    ids = np.arange(len(trunks)) + 100
    covs = np.tile(np.eye(2) * sigma_m**2, (len(trunks), 1, 1))
    return ids, trunks + rng.normal(0.0, sigma_m, trunks.shape), covs


def _pose_errors_m(front, poses):
    return np.hypot(*(front.estimate(polish=True).poses_xyyaw[:, :2] - poses[:, :2]).T)


def _prior_purity(front, truth):
    """Of the real trunks' detections associated with a prior map's trunk, the fraction with
    their own (map id 100 + j)."""
    pairs = [(truth[k], t) for k, t in front.associations.items() if t is not None and truth[k] >= 0 and t >= 100]
    return np.mean([t == 100 + j for j, t in pairs]), len(pairs)


def test_against_a_prior_map_the_wheels_scale_error_does_not_build_up():
    """Wheels reading 5 % long, bearings only, 10 % clutter, trunks seen to 12 m (mapped
    within 8): bearing-only SLAM keeps the wheels' scale (the end over 0.5 m off); against a
    survey of the trunks (2 cm) the trajectory stays within 10 cm of the truth, unaligned, and
    the detections go to their own trunks of the map (measured 95.7 %; taking every
    assignment, ambiguous or not, 84 %)."""
    trunks = _rows_world()
    drive = partial(
        _drive, trunks, False, false_rate=0.1, odometry_scale=1.05, n_steps=120, seen_within_m=12.0, max_range_m=8.0
    )
    mapped, truth, poses = drive(prior_map=_survey(trunks))
    alone, _truth, _poses = drive()
    assert _pose_errors_m(alone, poses).max() > 0.5
    errors = _pose_errors_m(mapped, poses)
    assert errors.max() < 0.1, np.round(errors[::10], 3)
    purity, n = _prior_purity(mapped, truth)
    assert purity >= 0.93 and n > 0.5 * np.sum(truth >= 0), (purity, n)
    assert mapped.diagnostics.prior_trunks_activated == len(trunks)


def test_from_the_fitted_pose_a_smaller_margin_assigns_more_detections_as_purely():
    """The last assignment, from the pose the first fits fixed, on a margin of 4 d2 (the
    default) instead of the first round's 6: more of the real trunks' detections go to the map
    (measured 1559 against 1454 of 2312) and as many of them to their own trunk (98.1 against
    97.7 %; a margin of 2: 1714 at 96.2 %)."""
    trunks = _rows_world()
    drive = partial(
        _drive, trunks, False, false_rate=0.1, odometry_scale=1.05, n_steps=120, seen_within_m=12.0, max_range_m=8.0
    )
    smaller, truth, _poses = drive(prior_map=_survey(trunks))
    same, _truth, _poses = drive(prior_map=_survey(trunks), prior_fitted_ambiguity_margin=None)
    purity, n = _prior_purity(smaller, truth)
    purity_same, n_same = _prior_purity(same, truth)
    assert n > 1.05 * n_same, (n, n_same)
    assert purity >= purity_same - 0.005 and purity >= 0.97, (purity, purity_same)


def test_against_a_prior_map_a_narrow_width_is_no_evidence_against_a_near_trunk():
    """A fifth of the widths 2-6 times too narrow (as the detector's: partly hidden trunks),
    trunks seen to 14 m: the one-sided width cue against a map (the default: only a detection
    wider than its trunk would look costs, uncapped) gives fewer detections to the wrong trunk
    than one capped at 4 both ways (continuity's cap in vitrude localize) at about as many
    assigned (measured, seeds 0 and 2: 21 and 16 wrong of 1747 and 1763 against 46 and 43 of
    1765 and 1810; capped at 4 on the narrow side only, 75 and 15 of 1839 and 1819)."""
    trunks = _rows_world()
    diameters = 0.06 + 0.02 * (np.arange(len(trunks)) % 5)
    prior = (*_survey(trunks), diameters)
    drive = partial(
        _drive,
        trunks,
        False,
        odometry_scale=1.05,
        n_steps=120,
        seen_within_m=14.0,
        max_range_m=8.0,
        prior_map=prior,
        diameters_m=diameters,
        narrow_fraction=0.2,
        width_log_sigma=0.17,
    )
    wrong, assigned = {}, {}
    for one_sided in (True, False):
        caps = {} if one_sided else {"prior_width_narrow_cost_cap": 4.0, "prior_width_wide_cost_cap": 4.0}
        for seed in (0, 2):
            front, truth, _poses = drive(seed=seed, width_cost_cap=4.0, **caps)
            purity, n = _prior_purity(front, truth)
            wrong[one_sided] = wrong.get(one_sided, 0) + round((1.0 - purity) * n)
            assigned[one_sided] = assigned.get(one_sided, 0) + n
    assert wrong[True] <= 0.75 * wrong[False], wrong
    assert assigned[True] >= 0.97 * assigned[False], assigned


def test_a_start_4_degrees_off_is_found_on_the_prior_map():
    """The robot set down by eye, its heading 4 deg off (said to within 3 deg, 0.1 m), trunks
    seen to 12 m: from so loose a pose no detection fits one trunk; the correlative search of
    the pose finds where the bearings fit the map, and the whole run is within 10 cm
    (measured 3.5 cm; without the search 1.18 m, a row's trunks taken for their neighbours)."""
    trunks = _rows_world()
    front, _truth, poses = _drive(
        trunks,
        False,
        prior_map=_survey(trunks),
        start_offset=(0.0, 0.0, math.radians(4.0)),
        slam_overrides={"first_pose_sigmas": (0.1, 0.1, math.radians(3.0))},
        n_steps=60,
        seen_within_m=12.0,
        max_range_m=8.0,
    )
    errors = _pose_errors_m(front, poses)
    assert errors.max() < 0.1, np.round(errors[:10], 3)


@pytest.mark.parametrize("new_trunks", [False, True])
def test_only_the_prior_maps_trunks_are_mapped_unless_new_trunks_are_asked_for(new_trunks):
    trunks = _rows_world()
    front, _truth, _poses = _drive(trunks, False, prior_map=(*_survey(trunks), None, new_trunks), n_steps=60)
    ids = front.estimate(polish=True).landmark_ids
    new = ids[(ids < 100) | (ids >= 100 + len(trunks))]
    dropped = front.diagnostics.dropped_detections_by_reason.get("not_in_map", 0)
    if new_trunks:
        assert len(new) > 0 and np.all(new >= 100 + len(trunks)) and dropped == 0  # ids above the map's
    else:
        assert len(new) == 0 and dropped > 0  # the clutter's tracks


def test_assignment_margins_say_how_much_worse_the_next_best_explanation_is():
    cost = np.array([[0.5, 3.0], [3.0, 0.5]])
    out = assign_with_margins(cost, np.array([10.0, 10.0]))
    # row 0 on column 1 forces row 1 onto column 0 (3 + 3) instead of 0.5 + 0.5
    assert sorted(out) == [(0, 0, pytest.approx(5.0)), (1, 1, pytest.approx(5.0))]
    apart = assign_with_margins(np.array([[0.5, 50.0], [50.0, 0.5]]), np.array([10.0, 10.0]))
    assert [m for _r, _c, m in apart] == [math.inf, math.inf]  # no other column within the gate
    # a row beyond every gate stays unassigned
    assert assign_with_margins(np.array([[20.0, 30.0]]), np.array([10.0])) == []


def test_the_correlative_search_finds_the_pose_the_bearings_fit():
    points = _rows_world(length_m=12.0)
    true_pose = np.array([2.0, 0.1, 0.05])
    measurements = []
    for k, (px, py) in enumerate(points):
        z = predict(true_pose, np.array([px, py]))[0]
        if 0.8 < z[1] < 8.0 and abs(z[0]) < 1.0:
            measurements.append(Measurement(k, float(z[0]), 0.01))
    guess = np.array([2.3, -0.1, 0.05 + math.radians(3.0)])
    cov = np.diag([0.2**2, 0.2**2, math.radians(2.0) ** 2])
    gates = np.full(len(measurements), gate_chi2(0.999, 1))
    found = correlative_pose(measurements, guess, cov, points, gates)
    # a coarse search (5 cm, 0.25 deg steps, a grid step of position traded for yaw): the
    # fit to the detections it then assigns refines it; the guess was 3 deg off
    assert np.hypot(*(found[:2] - true_pose[:2])) < 0.06
    assert abs(found[2] - true_pose[2]) < math.radians(0.75)


def test_a_window_of_keyframes_fixes_a_pose_one_keyframes_two_bearings_cannot():
    """Five keyframes 0.3 m apart, each seeing only its two nearest trunks: two bearings leave
    a curve of poses that fit them exactly, so one keyframe's search settles anywhere on it
    (measured 0.16 m and 3.25 deg off); the five moved rigidly together fit only the truth
    (measured 1.5 cm, 0.25 deg). The coarse grid blurs the bearings: with sigmas of 0.3 deg
    the fit is sharper than its 10 cm cells."""
    rng = np.random.default_rng(2)
    xs = np.arange(0.0, 14.0, 1.0)
    jitter = rng.normal(0.0, 0.08, (2, len(xs)))  # planting: the rows are not a perfect lattice
    points = np.vstack(
        [
            np.column_stack([xs + jitter[0], np.full(len(xs), 1.4)]),
            np.column_stack([xs + 0.5 + jitter[1], np.full(len(xs), -1.4)]),
        ]
    )
    true_pose = gtsam.Pose2(5.0, 0.1, 0.04)
    measurements, relative = [], []
    for k in (4, 3, 2, 1, 0):  # the latest last
        rel = gtsam.Pose2(-0.3 * k, 0.0, -0.01 * k)
        at = xyyaw_of(true_pose.compose(rel))
        seen = sorted(
            (z[1], float(z[0])) for z in (predict(at, p)[0] for p in points) if 0.8 < z[1] < 8.0 and abs(z[0]) < 1.0
        )
        for _range, bearing in seen[:2]:
            measurements.append(Measurement(len(measurements), bearing, 0.005))
            relative.append(xyyaw_of(rel))
    guess = xyyaw_of(true_pose.compose(gtsam.Pose2(0.25, -0.15, math.radians(3.0))))
    cov = np.diag([0.2**2, 0.2**2, math.radians(2.0) ** 2])
    gates = np.full(len(measurements), gate_chi2(0.999, 1))
    truth = xyyaw_of(true_pose)

    def errors(found):
        return np.hypot(*(found[:2] - truth[:2])), abs(found[2] - truth[2])

    window = errors(correlative_pose(measurements, guess, cov, points, gates, relative_xyyaw=np.array(relative)))
    alone = errors(correlative_pose(measurements[-2:], guess, cov, points, gates[-2:]))
    assert window[0] < 0.03 and window[1] < math.radians(0.5), window
    assert alone[0] > 0.1, alone  # what the window is for


def test_fit_pose_recovers_the_pose_from_bearings_of_several_keyframes_with_their_information():
    """Noise-free bearings from four keyframes relative to the latest: from a start 0.3 m and
    3 deg off (the prediction 10 m loose) the fit is the truth to 1e-6, and its covariance is
    the inverse of the information of the residuals' Jacobians taken by finite differences
    through each keyframe's relative pose (a wrong chain through that pose fails both)."""
    points = np.array([[2.0, 1.5], [3.5, -1.2], [6.0, 2.0], [8.0, -1.5], [4.5, 0.9]])
    truth = gtsam.Pose2(1.0, 0.2, 0.1)
    sigma = 0.01
    matches = []
    for k in range(4):
        rel = gtsam.Pose2(-0.4 * k, 0.05 * k, -0.03 * k)
        at = xyyaw_of(truth.compose(rel))
        for p in points:
            z = predict(at, p)[0]
            matches.append((Measurement(len(matches), float(z[0]), sigma), p, np.zeros((2, 2)), rel))
    start = xyyaw_of(truth.compose(gtsam.Pose2(0.3, -0.2, math.radians(3.0))))
    loose = np.eye(3) * 100.0
    fitted, cov = fit_pose(start, loose, matches, start=start)
    assert np.allclose(fitted, xyyaw_of(truth), atol=1e-6)

    def bearings_at(delta):
        moved = truth.retract(delta)
        return np.array([predict(xyyaw_of(moved.compose(rel)), p)[0][0] for _m, p, _c, rel in matches])

    eps = 1e-6
    jac = np.column_stack([(bearings_at(e * eps) - bearings_at(-e * eps)) / (2 * eps) for e in np.eye(3)])
    expected = np.linalg.inv(np.linalg.inv(loose) + jac.T @ jac / sigma**2)
    assert np.allclose(cov, expected, rtol=1e-5, atol=1e-12)


def _irregular_rows(seed=1, length_m=32.0):
    """Two rows of trunks 2.8 m apart, spaced 0.6-1.4 m at random (as a real row's, with its
    gaps): no stretch looks like the next."""
    rng = np.random.default_rng(seed)
    rows = []
    for y, start in ((1.4, -1.0), (-1.4, -0.7)):
        xs = np.cumsum(rng.uniform(0.6, 1.4, 60)) + start
        rows.append(np.column_stack([xs[xs < length_m], np.full(np.sum(xs < length_m), y)]))
    return np.vstack(rows)


def test_a_pose_hint_brings_the_graph_back_after_a_slip_and_a_wrong_one_does_not_lead_it_astray():
    """Against a survey, the wheels slip 1 m at step 50: the graph alone is lost for good
    (measured 0.85-1.01 m off from step 70 on). Given the true pose as a hint (5 cm, 0.5 deg:
    as a particle filter's once it has the pose), far from the graph's prediction and fitting
    the detections better, it is taken and the graph is back within 10 cm from step 55 on
    (measured 7 cm at most, 3.4 cm from step 60; the steps just before the slip are pulled up
    to 0.5 m off by the smoothing: a metre's slip is no Gaussian odometry error). By the count
    of unambiguous fits alone (pose_hint_disagreement_probability=None) it takes the hint
    where two more detections fit from there, and the graph is still 0.9 m off at step 60
    (back from step 80 on). A hint a metre off, and the slip none, is never taken (apart from
    the graph at every keyframe, it fits worse) and harms nothing (4.0 cm)."""
    trunks = _irregular_rows()
    cov = np.diag([0.05**2, 0.05**2, math.radians(0.5) ** 2])
    drive = partial(_drive, trunks, False, prior_map=_survey(trunks), n_steps=120, seen_within_m=12.0, max_range_m=8.0)
    lost, _truth, poses = drive(slip=(50, 1.0))
    assert _pose_errors_m(lost, poses)[70:].min() > 0.5
    back, _truth, poses = drive(slip=(50, 1.0), pose_hint=lambda _i, pose: (pose.copy(), cov))
    assert _pose_errors_m(back, poses)[55:].max() < 0.1
    assert back.diagnostics.pose_hints_taken > 0 and back.diagnostics.pose_hints_apart > 0
    by_count, _truth, poses = drive(
        slip=(50, 1.0), pose_hint=lambda _i, pose: (pose.copy(), cov), pose_hint_disagreement_probability=None
    )
    errors = _pose_errors_m(by_count, poses)
    assert errors[60] > 0.5 and errors[80:].max() < 0.1 and by_count.diagnostics.pose_hints_apart == 0
    misled, _truth, poses = drive(pose_hint=lambda _i, pose: (pose + [1.0, 0.0, 0.0], cov))
    assert _pose_errors_m(misled, poses).max() < 0.1
    assert misled.diagnostics.pose_hints_taken == 0 and misled.diagnostics.pose_hints_apart > 100


def test_the_graphs_pose_and_the_hint_are_compared_in_the_poses_own_frame():
    """Heading up the map's y, 0.5 m uncertain along the heading and 2 cm across (both
    covariances in the pose's tangent, as GTSAM's marginals and the particle filter's): a hint
    0.3 m ahead agrees with the prediction, one 0.3 m to the side does not."""
    front = AssociatingSlam(LandmarkSlam(SlamSettings()), AssociationSettings())
    pose = np.array([2.0, 1.0, math.pi / 2])
    cov = np.diag([0.5**2, 0.02**2, math.radians(1.0) ** 2])
    hint_cov = np.diag([0.02**2, 0.02**2, math.radians(0.5) ** 2])
    assert not front._apart(pose, cov, pose + [0.0, 0.3, 0.0], hint_cov)
    assert front._apart(pose, cov, pose + [-0.3, 0.0, 0.0], hint_cov)


def _rough_start(**overrides):
    """Bearings only, set down 1.5 m and 8 deg off, said to within 2 m and 10 deg; the pose
    hint (a filter's cloud) as uncertain for the first 25 keyframes, then right to 5 cm; the
    odometry said 30 times looser (in covariance, as ``vitrude localize`` against a map):
    the pose errors (m) at each step, and the AssociatingSlam."""
    trunks = _irregular_rows()
    offset = np.array([1.5, 0.4, math.radians(8.0)])
    wide = np.diag([2.0**2, 2.0**2, math.radians(10.0) ** 2])
    tight = np.diag([0.05**2, 0.05**2, math.radians(0.5) ** 2])

    def hint(i, pose):
        return (pose + offset, wide) if i < 25 else (pose.copy(), tight)

    front, _truth, poses = _drive(
        trunks,
        False,
        prior_map=_survey(trunks),
        n_steps=60,
        seen_within_m=12.0,
        max_range_m=8.0,
        start_offset=tuple(offset),
        slam_overrides={"first_pose_sigmas": (2.0, 2.0, math.radians(10.0))},
        pose_hint=hint,
        odometry_cov_factor=30.0,
        **overrides,
    )
    return _pose_errors_m(front, poses), front


def test_from_a_start_known_to_metres_the_map_waits_for_the_filter_then_assigns_the_waited_keyframes():
    """Waiting for the pose (no detection assigned to the map while both the hint and the
    graph's prediction are that uncertain), then assigning the waited keyframes' detections
    backwards from the first fixed pose along the odometry, the whole run ends within 10 cm
    (measured 6.4 cm at most). Waiting without that (their detections dropped), the first
    keyframes keep part of the start's error: the start's prior and the loose odometry hold
    them (measured 0.17-0.21 m over the first five). Not waiting, the fits made from the wrong
    start hold it: the first keyframes end about a metre off (measured 0.88-1.18 m over the
    first 24)."""
    errors, front = _rough_start()
    d = front.diagnostics
    assert errors.max() < 0.1, np.round(errors[:30], 3)
    assert d.prior_waits == 25 and d.prior_backfilled > 100, d  # keyframes 0-24; measured 307 of their 599
    # the waited detections that fit nothing from the pose found (far trunks, clutter) dropped, counted
    assert d.dropped_detections_by_reason["waited"] > 0
    assert sum(d.dropped_detections_by_reason.values()) == d.dropped_detections
    held_errors, held = _rough_start(prior_wait_sigma_m=None)
    assert held_errors[:20].min() > 0.5 and held.diagnostics.prior_waits == 0


def _seen_from(trunks, pose, sigma_b=0.01):
    """The noise-free detections of ``trunks`` from ``pose`` (as ``_drive`` sees them)."""
    out = []
    for tx, ty in trunks:
        dx, dy = tx - pose[0], ty - pose[1]
        b = math.atan2(dy, dx) - pose[2]
        if 0.8 < math.hypot(dx, dy) < 6.0 and abs(b) < math.radians(60):
            out.append(Measurement(len(out), b, sigma_b))
    return out


def test_walked_misfits_fit_from_the_truth_either_way_and_not_from_a_pose_beside_it():
    """``AssociatingSlam.walked_misfits`` on an alley localized against its survey: ten
    keyframes' noise-free detections walked forward from the first true pose, or back from
    the pose after the last, along the true odometry, fit the map (misfit a few d2 in all:
    the survey's 2 cm) and alike either way; walked from the truth moved 0.5 m along the row
    (between two trunks, so no look-alike) they do not (measured 39 % of the gates, though the
    fits pull the walk back as it goes)."""
    trunks = _rows_world()
    front, _truth, poses = _drive(trunks, False, false_rate=0.0, prior_map=_survey(trunks), n_steps=60)
    walk = poses[20:31]  # ten keyframes and the pose after them
    detections = [_seen_from(trunks, p) for p in walk[:-1]]
    steps = [xyyaw_of(gtsam.Pose2(*a).between(gtsam.Pose2(*b))) for a, b in zip(walk[:-1], walk[1:], strict=True)]
    q, cov = np.diag([0.01, 0.005, 0.003]) ** 2, np.diag([0.05, 0.05, 0.02]) ** 2
    into = [(np.zeros(3), np.zeros((3, 3))), *[(s, q) for s in steps[:-1]]]  # forward: into each keyframe
    forward = front.walked_misfits(detections, into, walk[0], cov)
    back = front.walked_misfits(detections, [(s, q) for s in steps], walk[-1], cov, backward=True)
    gates = sum(len(d) for d in detections) * gate_chi2(front.settings.gate_probability, 1)
    assert forward.sum() < 0.02 * gates and back.sum() < 0.02 * gates, (forward, back, gates)
    np.testing.assert_allclose(forward, back, atol=1.0)
    beside = gtsam.Pose2(*walk[0]).compose(gtsam.Pose2(0.5, 0.0, 0.0))
    off = front.walked_misfits(detections, into, xyyaw_of(beside), cov)
    assert off.sum() > 0.3 * gates and off.sum() > 20 * forward.sum(), (off, forward, gates)
