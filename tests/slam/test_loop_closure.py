import math
from dataclasses import replace

import numpy as np
import pytest

from slam.association import AssociationSettings
from slam.errors import RecordError
from slam.localize import LocalizeSettings, localize
from slam.loop_closure import (
    Placement,
    RegistrationSettings,
    StretchRegistration,
    TrunkSightings,
    _agree,
    closure_pairs,
    find_closures,
    merge_ids,
    register_stretch,
)
from slam.metrics import association_scores, ate
from slam.smoother import SlamSettings
from slam.types import BearingObservation, Odometry, Pose2D, Trajectory2D


def _vineyard_rows(rng, rows_y=(-1.1, 1.1, 3.3, 5.5), length_m=30.0, patterned=True):
    """Trunks (n, 2) of parallel rows as planted: vines 1.2 m apart with 8 cm of jitter, a
    mast half-way between every 5th and 6th vine, 6 % of the vines missing (``patterned``);
    else a plain lattice."""
    points = []
    n_vines = int(length_m // 1.2) + 1
    for y in rows_y:
        xs = np.arange(n_vines) * 1.2
        if patterned:
            xs = xs + rng.normal(0.0, 0.08, n_vines)
            present = rng.random(n_vines) >= 0.06
            masts = [0.5 * (xs[i] + xs[i + 1]) for i in range(4, n_vines - 1, 5)]
            xs = np.concatenate([xs[present], masts])
        points.extend((float(x), y) for x in xs)
    return np.array(points)


def _rotate(xy, angle_rad, about):
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return (xy - about) @ np.array([[c, -s], [s, c]]).T + about


def _drifted_stretch(trunks, rng, x_range=(9.0, 21.0), rows_y=(-1.1, 1.1)):
    """The trunks of two rows within ``x_range`` as a later pass maps them: 4 deg and
    (0.9, -0.6) m of drift, 3 cm of map noise. Returns (indices into trunks, stretch xy)."""
    sel = np.flatnonzero(
        (trunks[:, 0] >= x_range[0]) & (trunks[:, 0] <= x_range[1]) & np.isin(np.round(trunks[:, 1], 1), rows_y)
    )
    xy = trunks[sel] + rng.normal(0.0, 0.03, (len(sel), 2))
    moved = _rotate(xy, math.radians(4.0), xy.mean(axis=0)) + np.array([0.9, -0.6])
    return sel, moved


def test_a_stretch_registers_onto_the_older_map_through_the_rows_pattern():
    rng = np.random.default_rng(0)
    trunks = _vineyard_rows(rng)
    older = trunks + rng.normal(0.0, 0.03, trunks.shape)
    sel, stretch = _drifted_stretch(trunks, rng)
    best, rival, pairs, accepted = register_stretch(stretch, older, RegistrationSettings())
    assert accepted
    assert rival is not None and best.score >= 1.25 * rival.score
    # the placement undoes the drift: (0.9, -0.6) m and 4 deg
    assert best.translation_m == pytest.approx((-0.9, 0.6), abs=0.1)
    assert math.degrees(best.rotation_rad) == pytest.approx(-4.0, abs=1.0)
    assert len(pairs) >= 0.9 * len(sel)
    assert all(sel[a] == b for a, b in pairs)  # every inlier pair is the same tree


def test_a_plain_lattice_of_trunks_is_refused_as_ambiguous():
    rng = np.random.default_rng(0)
    trunks = _vineyard_rows(rng, patterned=False)
    older = trunks + rng.normal(0.0, 0.03, trunks.shape)
    _sel, stretch = _drifted_stretch(trunks, rng)
    best, rival, pairs, accepted = register_stretch(stretch, older, RegistrationSettings())
    assert len(pairs) >= 8  # it fits: a vine further fits as well
    assert rival is not None and best.score < 1.25 * rival.score
    assert not accepted


def test_the_trunks_diameters_tell_a_plain_lattice_apart():
    """The lattice above, each tree 6-14 cm thick, both maps' diameters 15 % off (log): the
    diameters' pattern places the stretch, which the geometry alone could not."""
    rng = np.random.default_rng(0)
    trunks = _vineyard_rows(rng, patterned=False)
    older = trunks + rng.normal(0.0, 0.03, trunks.shape)
    sel, stretch = _drifted_stretch(trunks, rng)
    diameters = rng.uniform(0.06, 0.14, len(trunks))
    older_d = diameters * np.exp(rng.normal(0.0, 0.15, len(trunks)))
    stretch_d = diameters[sel] * np.exp(rng.normal(0.0, 0.15, len(sel)))
    settings = RegistrationSettings(diameter_log_sigma=0.25)
    best, rival, pairs, accepted = register_stretch(stretch, older, settings, stretch_d, older_d)
    assert accepted and rival is not None and best.score >= 1.25 * rival.score
    assert best.translation_m == pytest.approx((-0.9, 0.6), abs=0.1)
    assert len(pairs) >= 0.9 * len(sel) and all(sel[a] == b for a, b in pairs)
    # unknown diameters (NaN) weigh as the geometry alone: ambiguous again
    unknown = np.full(len(sel), np.nan)
    assert not register_stretch(stretch, older, settings, unknown, older_d)[3]
    assert not register_stretch(stretch, older, RegistrationSettings(), stretch_d, older_d)[3]  # the term off


def _two_passes(rng, drift_deg=3.0, drift_m=(0.7, 0.4), ranged=True, patterned=True, diameters=False):
    """Sightings of two passes along the alley between rows -1.1 and 1.1: the first (keyframes
    0-99, ids 0..n-1) maps the trees where they are, the second (keyframes 200-299, ids
    n..2n-1) maps them drifted. Each trunk is seen 3 times as the robot passes its x. With
    ``diameters`` the trees are 6-14 cm thick, each pass's map 15 % off (log)."""
    trunks = _vineyard_rows(rng, rows_y=(-1.1, 1.1), patterned=patterned)
    n = len(trunks)
    first = trunks + rng.normal(0.0, 0.03, trunks.shape)
    second = _rotate(trunks + rng.normal(0.0, 0.03, trunks.shape), math.radians(drift_deg), trunks.mean(axis=0))
    second = second + np.asarray(drift_m)
    obs_ids, obs_kf, obs_bearing = [], [], []
    for pass_start, offset in ((0, 0), (200, n)):
        for i, (x, y) in enumerate(trunks):
            kf = pass_start + int(np.clip(x / 30.0 * 99, 0, 99))
            for k in (kf - 2, kf - 1, kf):
                obs_ids.append(i + offset)
                obs_kf.append(max(k, pass_start))
                obs_bearing.append(0.3 if y > 0 else -0.3)
    m = len(obs_ids)
    sightings = TrunkSightings(
        np.array(obs_ids, np.int64),
        np.array(obs_kf, np.int64),
        np.full(m, ranged),
        np.array(obs_bearing),
        np.arange(2 * n, dtype=np.int64),
        np.vstack([first, second]),
    )
    if diameters:
        true_d = rng.uniform(0.06, 0.14, n)
        mapped = np.concatenate([true_d, true_d]) * np.exp(rng.normal(0.0, 0.15, 2 * n))
        sightings = replace(sightings, trunk_diameters_m=mapped)
    return sightings, n


def test_the_second_pass_along_an_alley_is_merged_onto_the_first():
    sightings, n = _two_passes(np.random.default_rng(1))
    stretches = find_closures(sightings, RegistrationSettings())
    pairs = closure_pairs(stretches)
    assert any(s.accepted for s in stretches)
    window = RegistrationSettings().window_keyframes
    assert all(s.first_keyframe > 200 - window for s in stretches if s.accepted)  # the first pass has no past
    assert len(pairs) >= 0.8 * n
    assert all(a == b + n for a, b in pairs)  # each trunk of the second pass onto its own tree
    merged = merge_ids(sightings.observation_trunk_ids, pairs)
    assert len(np.unique(merged)) <= 2 * n - len(pairs)


def test_bearing_only_maps_and_drift_beyond_the_search_close_no_loop():
    sightings, _n = _two_passes(np.random.default_rng(1), ranged=False)
    assert find_closures(sightings, RegistrationSettings()) == []
    far, _n = _two_passes(np.random.default_rng(1), drift_m=(0.7, 4.4))  # one terrace further
    assert closure_pairs(find_closures(far, RegistrationSettings())) == []


def test_bearing_only_sightings_take_part_when_asked_and_diameters_close_a_plain_lattice():
    """``min_ranged_sightings=0``: every trunk with ``min_sightings`` takes part. On a plain
    lattice driven twice the geometry alone closes no loop; the trunks' diameters close it,
    every merged pair the same tree (measured, seeds 0-5: 52 / 52 / 22 / 40 / 40 / 52 of the
    52 trees merged, none wrongly; without the diameters none)."""
    bearing_only = RegistrationSettings(min_ranged_sightings=0, diameter_log_sigma=0.25)
    plain, n = _two_passes(np.random.default_rng(1), ranged=False, patterned=False)
    assert closure_pairs(find_closures(plain, bearing_only)) == []
    thick_thin, n = _two_passes(np.random.default_rng(1), ranged=False, patterned=False, diameters=True)
    pairs = closure_pairs(find_closures(thick_thin, bearing_only))
    assert len(pairs) >= 0.8 * n and all(a == b + n for a, b in pairs), (len(pairs), n)
    # each trunk is seen 3 times: with min_sightings 4 none takes part
    assert find_closures(thick_thin, replace(bearing_only, min_sightings=4)) == []


def test_overlapping_stretches_confirm_each_other_only_on_the_same_pairs():
    p = Placement(10.0, 0.0, (0.0, 0.0))
    settings = RegistrationSettings()
    a = StretchRegistration(100, 10, 10, p, None, [(5, 1), (6, 2), (7, 3), (8, 9)], False)
    alike = StretchRegistration(120, 10, 10, p, None, [(6, 2), (7, 3), (8, 9), (11, 12)], False)
    one_off = StretchRegistration(120, 10, 10, p, None, [(6, 3), (7, 4), (8, 10)], False)  # a vine further
    too_few = StretchRegistration(120, 10, 10, p, None, [(6, 2), (7, 3)], False)
    later = StretchRegistration(100 + settings.window_keyframes, 10, 10, p, None, a.pairs, False)
    assert _agree(a, alike, settings)
    assert not _agree(a, one_off, settings)
    assert not _agree(a, too_few, settings)
    assert not _agree(a, later, settings)  # no overlap


def test_closure_pairs_leave_out_conflicts_and_merge_ids_follow_chains():
    p = Placement(10.0, 0.0, (0.0, 0.0))
    a = StretchRegistration(100, 10, 10, p, None, [(5, 1), (6, 2)], True)
    b = StretchRegistration(120, 10, 10, p, None, [(6, 3), (7, 4)], True)
    c = StretchRegistration(140, 10, 10, p, None, [(8, 0)], False)
    assert closure_pairs([a, b, c]) == [(5, 1), (7, 4)]
    ids = np.array([9, 5, 7, 4, -1], np.int64)
    np.testing.assert_array_equal(merge_ids(ids, [(9, 5), (5, 1), (7, 4)]), [1, 1, 4, 4, -1])


def test_registration_settings_are_checked():
    with pytest.raises(RecordError):
        RegistrationSettings(step_m=0.0)
    with pytest.raises(RecordError):
        RegistrationSettings(min_score_ratio=0.9)
    with pytest.raises(RecordError, match="diameter_log_sigma must be > 0"):
        RegistrationSettings(diameter_log_sigma=0.0)
    with pytest.raises(RecordError, match="min_sightings must be >= 1"):
        RegistrationSettings(min_sightings=0)


# ---- end to end: a robot drives an alley twice, the loop closed after the run ---------------------
def _route(step_m=0.05):
    """Alley y=0 eastbound (x 0-30), a U-turn up into the alley y=4.4 westbound, a U-turn
    down, the alley y=0 eastbound again: poses (n, 3)."""
    r = 2.2
    out = []

    def straight(x0, x1, y, yaw):
        n = int(abs(x1 - x0) / step_m)
        out.extend((x0 + (x1 - x0) * k / n, y, yaw) for k in range(n))

    def turn(cx, cy, start, sweep):
        n = int(abs(sweep) * r / step_m)
        for k in range(n):
            a = start + sweep * k / n
            out.append((cx + r * math.cos(a), cy + r * math.sin(a), a + math.copysign(math.pi / 2, sweep)))

    straight(-2.0, 32.0, 0.0, 0.0)
    turn(32.0, 2.2, -math.pi / 2, math.pi)
    straight(32.0, -2.0, 4.4, math.pi)
    turn(-2.0, 2.2, math.pi / 2, math.pi)
    straight(-2.0, 32.0, 0.0, 0.0)
    poses = np.array(out)
    poses[:, 2] = np.arctan2(np.sin(poses[:, 2]), np.cos(poses[:, 2]))
    return poses


def _drive(trunks, rng):
    """Odometry (yaw scale +4 %, 2 % long) and ranged bearings (trunks within 5 m and +-34 deg;
    0.5 deg, 5 % range noise) every 0.05 m; (odometry, observations, true trunk index of each,
    truth trajectory)."""
    truth = _route()
    stamps = (np.arange(len(truth)) * 50_000_000).astype(np.int64)
    odo, pose, cov = [], np.array(truth[0]), np.diag([1e-6, 1e-6, 1e-8])
    q = np.diag([0.01, 0.005, 0.004]) ** 2 * 0.05
    for k in range(len(truth)):
        if k:
            a, b = truth[k - 1], truth[k]
            c, s = math.cos(a[2]), math.sin(a[2])
            d = b[:2] - a[:2]
            inc = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], math.remainder(b[2] - a[2], 2 * math.pi)])
            inc = inc * np.array([1.02, 1.0, 1.04]) + rng.normal(0.0, np.sqrt(np.diag(q)))
            c, s = math.cos(pose[2]), math.sin(pose[2])
            pose = pose + np.array([c * inc[0] - s * inc[1], s * inc[0] + c * inc[1], inc[2]])
            cov = cov + q
        odo.append(Odometry(int(stamps[k]), Pose2D(*pose), cov.copy()))
    obs, owner = [], []
    for k in range(0, len(truth), 4):
        x, y, yaw = truth[k]
        rel = trunks - np.array([x, y])
        rng_m = np.hypot(*rel.T)
        bearing = np.arctan2(rel[:, 1], rel[:, 0]) - yaw
        bearing = np.arctan2(np.sin(bearing), np.cos(bearing))
        for j in np.flatnonzero((rng_m <= 5.0) & (np.abs(bearing) <= math.radians(34)) & (rng_m > 0.5)):
            sigma_r = 0.05 * rng_m[j]
            obs.append(
                BearingObservation(
                    int(stamps[k]),
                    float(bearing[j] + rng.normal(0.0, math.radians(0.5))),
                    math.radians(0.5),
                    float(rng_m[j] + rng.normal(0.0, sigma_r)),
                    float(sigma_r),
                )
            )
            owner.append(int(j))
    return odo, obs, np.array(owner), Trajectory2D(stamps, truth)


def test_localize_closes_the_loop_of_an_alley_driven_twice():
    """Four patterned rows, the middle alley driven twice with a U-turn through the next one;
    ranged bearings within 5 m, no online re-observation: the registration closes the loop."""
    rng = np.random.default_rng(4)
    trunks = _vineyard_rows(rng, rows_y=(-1.1, 1.1, 3.3, 5.5))
    odo, obs, owner, truth = _drive(trunks, rng)
    base = LocalizeSettings(
        slam=SlamSettings(landmark_prior_sigma_m=50.0),
        association=AssociationSettings(
            active_keyframes=8, min_sightings=4, single_reobservation=False, track_reobservation=False
        ),
        odometry_covariance_scale=3.0,
    )
    start = tuple(truth.poses_xyyaw[0])
    open_loop = localize(odo, obs, base, start)
    closed = localize(odo, obs, LocalizeSettings(**{**vars(base), "loop_closure": RegistrationSettings()}), start)
    rounds = closed.diagnostics["loop_closure_rounds"]
    assert rounds and rounds[0]["closed"] >= 1
    # the second pass's trunks became the first pass's: one trunk per tree (the open loop maps
    # the alley twice: about 1.45x), each still one tree
    assert len(closed.trunk_map) <= 1.15 * len(trunks) < len(open_loop.trunk_map)
    assert association_scores(closed.trunk_ids, owner).purity >= 0.98
    e_open = ate(open_loop.trajectory, truth).rmse_m
    e_closed = ate(closed.trajectory, truth).rmse_m
    assert e_closed < 0.35 and e_closed < 0.5 * e_open, (e_open, e_closed)  # measured 0.19 vs 0.88 m
