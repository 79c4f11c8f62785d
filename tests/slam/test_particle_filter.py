import math

import numpy as np
import pytest

from slam.errors import RecordError, SlamError
from slam.particle_filter import ParticleLocalizer, ParticleSettings, turned
from slam.types import wrap_angle_rad


def _rows(seed=1):
    """Two rows of trunks 2.8 m apart, spaced 0.6-1.4 m at random along 40 m (no two stretches
    alike, as a real row): (T, 2) points and (T,) diameters (m)."""
    rng = np.random.default_rng(seed)
    rows = []
    for y in (1.4, -1.4):
        xs = np.cumsum(rng.uniform(0.6, 1.4, 50)) - 5.0
        rows.append(np.column_stack([xs[xs < 40.0], np.full(np.sum(xs < 40.0), y)]))
    points = np.vstack(rows)
    return points, rng.uniform(0.06, 0.14, len(points))


def _detections(pose, points, diameters, rng, false_fraction=0.2, sigma_deg=0.5):
    """Bearings (rad, noisy), sigmas and widths of the trunks within 10 m and +-40 deg of
    ``pose``, and a share of false bearings anywhere in the view (no width)."""
    sigma_rad = math.radians(sigma_deg)
    d = points - pose[:2]
    distance = np.hypot(d[:, 0], d[:, 1])
    bearing = wrap_angle_rad(np.arctan2(d[:, 1], d[:, 0]) - pose[2])
    seen = (distance < 10.0) & (np.abs(bearing) < math.radians(40))
    b = bearing[seen] + rng.normal(0.0, sigma_rad, int(seen.sum()))
    w = diameters[seen] / distance[seen]
    n_false = rng.binomial(len(b) + 1, false_fraction)
    b = np.concatenate([b, rng.uniform(-math.radians(40), math.radians(40), n_false)])
    w = np.concatenate([w, np.full(n_false, np.nan)])
    return b, np.full(len(b), sigma_rad), w


def _drive(
    points,
    diameters,
    start_offset,
    slip_at=None,
    slip_m=0.0,
    measure=True,
    seed=2,
    over_read=(),
    kept=None,
    slip_deg=0.0,
    blind=(),
    **settings,
):
    """Drive along the alley (y = 0) 0.3 m a keyframe with exact odometry, the filter started
    ``start_offset`` (3,) from the truth with a 0.3 m / 3 deg spread; at keyframe ``slip_at``
    the odometry says ``slip_m`` more than was driven and ``slip_deg`` more turned (no trunks
    seen at the keyframes ``blind``), and at the keyframes ``over_read`` a
    quarter more (the wheels spinning on loose soil, as the simulator's slip bursts). The world
    is turned by 35 deg (the heading matters); ``settings``: ParticleSettings' besides count
    and seed. The filter's error (m, rad) at each keyframe; the filter appended to ``kept``."""
    rng = np.random.default_rng(seed)
    turn = math.radians(35.0)
    c, s = math.cos(turn), math.sin(turn)
    points = points @ np.array([[c, s], [-s, c]])  # each row turned by +turn
    pf = ParticleLocalizer(points, diameters, ParticleSettings(count=1000, seed=seed, **settings))
    truth = np.array([0.0, 0.0, turn])
    pf.start(truth + start_offset, np.diag([0.3**2, 0.3**2, math.radians(3) ** 2]))
    errors = []
    step_cov = np.diag([0.03**2, 0.02**2, math.radians(0.5) ** 2])
    for k in range(80):
        if k:
            truth = truth + [0.3 * c, 0.3 * s, 0.0]
            said = 0.3 + (slip_m if k == slip_at else 0.0) + (0.075 if k in over_read else 0.0)
            turned = math.radians(slip_deg) if k == slip_at else 0.0
            pf.predict(np.array([said, 0.0, turned]), step_cov)
        if measure and k not in blind:
            pf.correct(*_detections(truth, points, diameters, rng))
        pose, _cov = pf.estimate()
        errors.append((math.hypot(*(pose[:2] - truth[:2])), abs(math.remainder(pose[2] - truth[2], math.tau))))
    if kept is not None:
        kept.append(pf)
    return np.array(errors)


def test_the_cloud_finds_the_pose_from_half_a_metre_off_among_false_bearings():
    points, diameters = _rows()
    offset = np.array([0.5, 0.2, math.radians(2.0)])
    errors = _drive(points, diameters, offset)
    assert np.all(errors[20:, 0] < 0.08), errors[20:, 0].max()
    assert np.all(errors[20:, 1] < math.radians(1.0))
    blind = _drive(points, diameters, offset, measure=False)
    assert np.all(blind[20:, 0] > 0.3)  # without the trunks the start's offset stays


def test_the_cloud_comes_back_after_the_wheels_slip_and_dead_reckoning_does_not():
    """These widths are exact: a narrow width costing up to 4 (d2) brings the cloud back
    within 15 keyframes of a 0.5 m slip; the default, one-sided (a narrow width is no evidence:
    the detector's often are), within 30 (measured: 22-24, seeds 2 and 3)."""
    points, diameters = _rows()
    errors = _drive(points, diameters, np.zeros(3), slip_at=40, slip_m=0.5)
    assert np.all(errors[70:, 0] < 0.08), errors[70:, 0].max()
    both_ways = _drive(points, diameters, np.zeros(3), slip_at=40, slip_m=0.5, width_narrow_cost_cap=4.0)
    assert np.all(both_ways[55:, 0] < 0.08), both_ways[55:, 0].max()
    blind = _drive(points, diameters, np.zeros(3), slip_at=40, slip_m=0.5, measure=False)
    assert np.all(blind[45:, 0] > 0.3)  # without the trunks the slip stays


def test_the_cloud_follows_wheels_that_over_read_for_six_metres():
    """Twenty keyframes of wheels reading a quarter too far (1.5 m over 6 m, as on seed 14's
    vineyard): the default motion noise (4 times the odometry's covariance) keeps particles
    where the robot is and the trunks keep the cloud there; with the odometry's covariance
    alone (and no re-seeding) the cloud runs ahead and settles a trunk along the row (1.1-1.4
    m, seeds 2-4); re-seeding brings that cloud back (at keyframe 49, gain 14.4; measured
    0.05 m from keyframe 60)."""
    points, diameters = _rows()
    slipping = range(30, 50)
    errors = _drive(points, diameters, np.zeros(3), over_read=slipping)
    assert np.all(errors[30:55, 0] < 0.2), errors[30:55, 0].max()  # measured 0.11
    assert np.all(errors[60:, 0] < 0.08), errors[60:, 0].max()
    narrow = _drive(
        points, diameters, np.zeros(3), over_read=slipping, motion_noise_scale=1.0, reseed_every_keyframes=None
    )
    assert np.all(narrow[60:, 0] > 0.8), narrow[60:, 0].min()
    kept: list[ParticleLocalizer] = []
    reseeded = _drive(points, diameters, np.zeros(3), over_read=slipping, motion_noise_scale=1.0, kept=kept)
    assert np.all(reseeded[60:, 0] < 0.1), reseeded[60:, 0].max()
    assert kept[0].reseeds and all(30 <= k < 60 for k in kept[0].reseeds), kept[0].reseeds


def test_a_cloud_started_where_the_robot_is_not_is_seeded_again_where_the_bearings_fit():
    """Started 2.15 m and 8 deg off with a spread of 0.3 m and 3 deg (a start said tighter
    than it is known): every particle is wrong, and without re-seeding the cloud settles on a
    look-alike place (measured 2.31 and 0.85 m off, seeds 2 and 3); re-seeded at a check of
    the last ten keyframes (at keyframe 9, gains 41.2 and 38.3; session 28's narrow first check
    10.6 and 28.7), within 8 cm from keyframe 30 on (measured 0.055-0.057 m)."""
    points, diameters = _rows()
    offset = np.array([2.0, 0.8, math.radians(8.0)])
    for seed in (2, 3):
        kept: list[ParticleLocalizer] = []
        errors = _drive(points, diameters, offset, seed=seed, kept=kept)
        assert np.all(errors[30:, 0] < 0.08), (seed, errors[30:, 0].max())
        assert kept[0].reseeds and kept[0].reseeds[0] < 30, kept[0].reseeds
        stuck = _drive(points, diameters, offset, seed=seed, reseed_every_keyframes=None)
        assert np.all(stuck[30:, 0] > 0.5), (seed, stuck[30:, 0].min())


def test_a_start_off_by_tens_of_degrees_is_found_by_the_first_checks_wide_search():
    """Started 2-3 m and 30 deg off, said to 0.3 m and 3 deg: by the first check the cloud is
    beyond the later checks' search (3 m, 15 deg about its mean); the first checks' wide one
    (5 m, 45 deg) re-seeds it at keyframe 9 (gains 72-106 measured, seeds 2-4), within 8 cm
    from keyframe 30 (measured 0.055-0.066 m, seeds 2 and 3). Searching as the later checks from the first, it stays
    lost (measured 6.3-26 m at worst after keyframe 30, seeds 2 and 3)."""
    points, diameters = _rows()
    for offset_deg in ((-3.0, -0.5, -30.0), (2.0, 0.8, 30.0)):
        offset = np.array([offset_deg[0], offset_deg[1], math.radians(offset_deg[2])])
        for seed in (2, 3):
            kept: list[ParticleLocalizer] = []
            errors = _drive(points, diameters, offset, seed=seed, kept=kept)
            assert np.all(errors[30:, 0] < 0.08), (offset_deg, seed, errors[30:, 0].max())
            assert kept[0].reseeds == [9], kept[0].reseeds
            narrow = _drive(points, diameters, offset, seed=seed, reseed_wide_checks=0)
            assert np.any(narrow[30:, 0] > 1.0), (offset_deg, seed, narrow[30:, 0].max())


def test_a_cloud_that_has_the_pose_is_not_seeded_again_and_the_checks_stop_when_told():
    """From the true start the checks find nothing better by the gain (none re-seeds, the
    best gain measured 1.3 on seeds 2-4, the first three checks wide), every tenth keyframe up to
    reseed_until_keyframe (and none triggered after: reseed_trigger_nats off)."""
    points, diameters = _rows()
    kept: list[ParticleLocalizer] = []
    errors = _drive(points, diameters, np.zeros(3), kept=kept, reseed_until_keyframe=50, reseed_trigger_nats=None)
    pf = kept[0]
    assert not pf.reseeds and np.all(errors[10:, 0] < 0.08)
    assert [k for k, _gain in pf.reseed_checks] == pf.scheduled_checks == [9, 19, 29, 39, 49]
    assert max(gain for _k, gain in pf.reseed_checks) < pf.settings.reseed_min_gain


def test_a_slip_after_the_checks_schedule_is_found_where_the_clouds_fit_falls():
    """The wheels read 1.5 m too far at keyframe 50, the scheduled checks over at 30: without
    the trigger the cloud stays behind (measured 1.41-1.42 m at keyframes 70-79, seeds 2-4);
    with it the window's fit falls by 10 nats within a few keyframes (measured 17.6-27.6
    within ten, slips of 1-2.5 m, seeds 2-4), the check then mostly finds too little (its
    window straddles the slip; gains -0.1-6.7 on seeds 2 and 4-6, 11.6 on seed 3, which it
    re-seeds) and its follow-up a window later re-seeds the cloud by keyframe 66 (gains
    29-33): within 8 cm from keyframe 70 (measured 0.038-0.072 m, seeds 2-6). Without the slip
    nothing is re-seeded."""
    points, diameters = _rows()
    for seed in (2, 3, 4):
        kept: list[ParticleLocalizer] = []
        errors = _drive(
            points, diameters, np.zeros(3), slip_at=50, slip_m=1.5, seed=seed, kept=kept, reseed_until_keyframe=30
        )
        pf = kept[0]
        assert np.all(errors[70:, 0] < 0.08), (seed, errors[70:, 0].max())
        assert pf.reseeds and all(50 <= k <= 66 for k in pf.reseeds), (seed, pf.reseeds)
        assert set(pf.reseeds) <= set(pf.triggered_checks), (seed, pf.reseeds, pf.triggered_checks)
        assert pf.scheduled_checks == [9, 19, 29], pf.scheduled_checks  # the rest: triggered
        lost = _drive(
            points,
            diameters,
            np.zeros(3),
            slip_at=50,
            slip_m=1.5,
            seed=seed,
            reseed_until_keyframe=30,
            reseed_trigger_nats=None,
        )
        assert np.all(lost[70:, 0] > 0.8), (seed, lost[70:, 0].min())
        kept.clear()
        steady = _drive(points, diameters, np.zeros(3), seed=seed, kept=kept, reseed_until_keyframe=30)
        assert not kept[0].reseeds and np.all(steady[10:, 0] < 0.08), (seed, kept[0].reseeds)


def test_a_skid_that_turns_the_cloud_past_the_narrow_search_is_found_by_the_triggered_checks_wide_one():
    """The wheels read a turn of 40 deg that was not driven at keyframe 50 (a skid; the narrow
    search reaches 15 deg about the cloud's mean): the triggered check's follow-up searching as
    wide as a start's too (reseed_trigger_wide, the default) re-seeds the cloud by keyframe 60,
    within 8 cm from keyframe 70 (measured 0.033-0.067 m, seeds 2-6); searching only narrow, it
    re-seeds on look-alikes and stays off (measured 0.18-5.5 m at worst after keyframe 70,
    seeds 2-6)."""
    points, diameters = _rows()
    for seed in (2, 3, 4):
        kept: list[ParticleLocalizer] = []
        skid = {"slip_at": 50, "slip_deg": 40.0, "seed": seed, "reseed_until_keyframe": 30}
        errors = _drive(points, diameters, np.zeros(3), kept=kept, **skid)
        assert np.all(errors[70:, 0] < 0.08), (seed, errors[70:, 0].max())
        assert kept[0].reseeds and all(50 <= k <= 60 for k in kept[0].reseeds), (seed, kept[0].reseeds)
        narrow = _drive(points, diameters, np.zeros(3), reseed_trigger_wide=False, **skid)
        assert narrow[70:, 0].max() > 0.15, (seed, narrow[70:, 0].max())


def test_a_check_searching_wide_and_narrow_finds_at_least_what_the_narrow_one_alone_finds():
    """The same filter driven twice over a 1.5 m slip at keyframe 50, its triggered checks
    searching narrow only and narrow and wide: up to the first re-seed of either the two are
    the same cloud, and the narrow region's search (its scouts, steps and refinement) the same
    to the bit, so each check's gain searching both is at least the narrow one's (measured on
    seeds 2-4: equal at the start's wide checks, 0.0-3.5 more at the triggered ones)."""
    points, diameters = _rows()
    for seed in (2, 3, 4):
        filters = {}
        slip = {"slip_at": 50, "slip_m": 1.5, "seed": seed, "reseed_until_keyframe": 30}
        for wide in (False, True):
            kept: list[ParticleLocalizer] = []
            _drive(points, diameters, np.zeros(3), kept=kept, reseed_trigger_wide=wide, **slip)
            filters[wide] = kept[0]
        narrow, both = filters[False], filters[True]
        first = min([*narrow.reseeds, *both.reseeds])
        pairs = [(a, b) for a, b in zip(narrow.reseed_checks, both.reseed_checks, strict=False) if a[0] <= first]
        assert [a[0] for a, _b in pairs] == [b[0] for _a, b in pairs], (seed, pairs)
        assert any(a[0] in narrow.triggered_checks for a, _b in pairs), (seed, pairs)  # a triggered one compared
        assert all(b[1] >= a[1] for a, b in pairs), (seed, pairs)


def test_on_a_look_alike_alley_a_cloud_that_has_the_pose_keeps_it_against_the_refined_search():
    """Trunks evenly 1 m apart (a look-alike place every metre), the cloud started on the
    truth: the search's refined best beats the cloud's best, refined alike, by at most 5
    (measured at most 1.9 over seeds 2-7; with the cloud's particles taken as they are, up to
    9.6: the search's refinement fits the detections' noise, the cloud's did not)."""
    xs = np.arange(0.0, 40.0, 1.0)
    points = np.vstack(
        [np.column_stack([xs, np.full(len(xs), 1.4)]), np.column_stack([xs + 0.5, np.full(len(xs), -1.4)])]
    )
    for seed in range(2, 8):
        kept: list[ParticleLocalizer] = []
        errors = _drive(points, np.full(len(points), 0.1), np.zeros(3), seed=seed, kept=kept)
        assert not kept[0].reseeds and np.all(errors[10:, 0] < 0.08), (seed, kept[0].reseeds)
        assert max(gain for _k, gain in kept[0].reseed_checks) < 5.0, (seed, kept[0].reseed_checks)


def test_without_detections_the_cloud_spreads_with_the_odometry():
    points, diameters = _rows()
    pf = ParticleLocalizer(points, diameters, ParticleSettings(count=2000))
    pf.start(np.zeros(3), np.diag([0.01, 0.01, 1e-4]))
    _pose, before = pf.estimate()
    for _ in range(10):
        pf.predict(np.array([0.3, 0.0, 0.0]), np.diag([0.01, 0.01, 1e-4]))
    pose, after = pf.estimate()
    np.testing.assert_allclose(pose[:2], [3.0, 0.0], atol=0.05)
    assert after[1, 1] > 5 * before[1, 1]  # the heading's spread swings the cloud sideways too
    assert pf.resamples == 0


def test_the_clouds_covariance_is_in_the_poses_own_frame_as_the_graphs():
    """Started heading up the map's y with 20 cm along the heading and 1 cm across (GTSAM's
    tangent, as the graph's marginals): the cloud spreads along the map's y, and the estimate
    gives the spread back in the pose's frame."""
    points, diameters = _rows()
    pf = ParticleLocalizer(points, diameters, ParticleSettings(count=4000))
    pf.start(np.array([1.0, 2.0, math.pi / 2]), np.diag([0.2**2, 0.01**2, 1e-6]))
    np.testing.assert_allclose([pf.poses[:, 0].std(), pf.poses[:, 1].std()], [0.01, 0.2], rtol=0.1)
    _pose, cov = pf.estimate()
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), [0.2, 0.01, 1e-3], rtol=0.1)


def test_turning_a_covariance_by_a_yaw_and_back_is_the_identity():
    cov = np.array([[0.04, 0.01, 0.002], [0.01, 0.02, -0.001], [0.002, -0.001, 0.003]])
    np.testing.assert_allclose(turned(turned(cov, 0.7), -0.7), cov, atol=1e-15)
    quarter = turned(cov, math.pi / 2)  # x ahead becomes the map's y
    np.testing.assert_allclose(np.diag(quarter), [0.02, 0.04, 0.003], atol=1e-15)


def test_kld_sampling_draws_many_particles_while_the_cloud_is_spread_and_few_once_it_has_the_pose():
    """Started 0.5 m off with a 0.3 m spread: the first resamplings keep most of the 1000
    particles, and within a few keyframes the cloud has the pose on the minimum (measured:
    250-278 from keyframe 4 on, seeds 2-4); with min_count None it keeps all 1000."""
    points, diameters = _rows()

    def counts(**settings):
        rng = np.random.default_rng(3)
        pf = ParticleLocalizer(points, diameters, ParticleSettings(count=1000, seed=3, **settings))
        truth = np.zeros(3)
        pf.start(truth + [0.5, 0.2, math.radians(2.0)], np.diag([0.3**2, 0.3**2, math.radians(3) ** 2]))
        out = []
        for k in range(30):
            if k:
                truth = truth + [0.3, 0.0, 0.0]
                pf.predict(np.array([0.3, 0.0, 0.0]), np.diag([0.03**2, 0.02**2, math.radians(0.5) ** 2]))
            pf.correct(*_detections(truth, points, diameters, rng))
            out.append(len(pf.poses))
        pose, _cov = pf.estimate()
        return np.array(out), math.hypot(*(pose[:2] - truth[:2]))

    adaptive, error = counts()
    assert adaptive[1] > 500 and np.all(adaptive[10:] < 350), adaptive
    assert error < 0.08
    fixed, _error = counts(min_count=None)
    assert np.all(fixed == 1000)


def _from_a_wide_start(seed, **settings):
    """Started 2.5 m, 1 m and 15 deg off, said to within 3 m and 20 deg, then 40 keyframes
    of 0.3 m along the alley: the start's cloud size, and the final position error (m)."""
    points, diameters = _rows()
    rng = np.random.default_rng(seed)
    pf = ParticleLocalizer(points, diameters, ParticleSettings(seed=seed, **settings))
    truth = np.zeros(3)
    pf.start(truth + [2.5, -1.0, math.radians(15.0)], np.diag([3.0**2, 3.0**2, math.radians(20.0) ** 2]))
    size = len(pf.poses)
    for k in range(40):
        if k:
            truth = truth + [0.3, 0.0, 0.0]
            pf.predict(np.array([0.3, 0.0, 0.0]), np.diag([0.03**2, 0.02**2, math.radians(0.5) ** 2]))
        pf.correct(*_detections(truth, points, diameters, rng))
    pose, _cov = pf.estimate()
    return size, len(pf.poses), math.hypot(*(pose[:2] - truth[:2]))


def test_a_start_known_to_metres_gets_a_cloud_as_big_as_its_spread_and_is_found():
    """With 1000 particles per 2 m x 2 m x 10 deg of the start's sigmas, 3 m and 20 deg get
    4501, and on six seeds the pose is found (measured 0.5-3.7 cm), the cloud back to
    min_count's 250 by the end; with the start's 1000 alone and no re-seeding three of the six
    are lost (measured 4.9-6.2 m off). The re-seed checks find two of those three again
    (session 30's Gauss-Newton steps of the search; none before)."""
    sized = [_from_a_wide_start(seed, start_spread_m=2.0) for seed in range(6)]
    assert all(size == 4501 and end <= 1000 and error < 0.1 for size, end, error in sized), sized
    alone = [_from_a_wide_start(seed, start_max_count=1000, reseed_every_keyframes=None) for seed in range(6)]
    assert all(size == 1000 for size, _end, _error in alone)
    assert sum(error > 1.0 for _size, _end, error in alone) >= 2, alone
    rescued = [_from_a_wide_start(seed, start_max_count=1000) for seed in range(6)]
    assert sum(error > 1.0 for _size, _end, error in rescued) <= 1, rescued


def test_the_start_count_follows_the_starts_spread_within_its_bounds():
    pf = ParticleLocalizer(*_rows(), ParticleSettings(count=1000, start_max_count=8000, start_spread_m=2.0))

    def sigmas(m, deg):
        return np.diag([m**2, m**2, math.radians(deg) ** 2])

    assert pf.start_count(sigmas(0.2, 2.0)) == 1000  # the default start: far below the spread
    assert pf.start_count(sigmas(2.0, 10.0)) == 1000
    assert pf.start_count(sigmas(4.0, 10.0)) == 4000
    assert pf.start_count(sigmas(10.0, 30.0)) == 8000  # at most start_max_count
    pf.start(np.zeros(3), sigmas(4.0, 10.0))
    assert len(pf.poses) == len(pf.log_weights) == 4000
    by_default = ParticleLocalizer(*_rows())  # 1000 per 1 m x 1 m x 10 deg, at most 20000
    assert [
        by_default.start_count(sigmas(m, deg)) for m, deg in ((0.2, 2.0), (2.0, 10.0), (3.0, 20.0), (5.0, 20.0))
    ] == [
        1000,
        4000,
        18001,
        20000,
    ]


def test_kld_count_grows_with_the_bins_the_cloud_occupies():
    pf = ParticleLocalizer(*_rows(), ParticleSettings(count=2000, min_count=100))
    rng = np.random.default_rng(0)
    one_bin = np.full((500, 3), 0.01)
    assert pf.kld_count(one_bin) == 100
    spreads = [pf.kld_count(rng.normal(0.0, [sd, sd, sd / 10], (2000, 3))) for sd in (0.05, 0.1, 0.3, 1.0)]
    assert spreads == sorted(spreads) and spreads[0] < 300 and spreads[-1] == 2000, spreads
    # k = 100 bins in a row: (99 / 0.1) (1 - 2 / 891 + sqrt(2 / 891) 2.3263)^3 = 1346.55
    row = np.column_stack([np.arange(100) * 0.2 + 0.1, np.full(100, 0.1), np.zeros(100)])
    assert pf.kld_count(row) == 1347


def test_a_keyframe_without_detections_changes_no_weight():
    points, diameters = _rows()
    pf = ParticleLocalizer(points, diameters, ParticleSettings(count=100))
    pf.start(np.zeros(3), np.eye(3) * 0.01)
    before = pf.poses.copy()
    pf.correct(np.zeros(0), np.zeros(0), np.zeros(0))
    np.testing.assert_array_equal(pf.poses, before)
    assert np.all(pf.log_weights == 0)


def _weights_of_a_near_and_a_far_place(width_rad, **caps):
    """Half the cloud 3 m from a trunk of 0.1 m, half 6 m from it on the same bearing (no
    noise): the weight of the far half over the near half after one detection of the trunk at
    that bearing, ``width_rad`` wide (0.1 / 3: as it looks from the near place)."""
    pf = ParticleLocalizer(np.array([[3.0, 0.0]]), np.array([0.1]), ParticleSettings(count=10, **caps))
    pf.poses = np.array([[0.0, 0.0, 0.0]] * 5 + [[-3.0, 0.0, 0.0]] * 5)
    pf.correct(np.zeros(1), np.full(1, math.radians(0.5)), np.full(1, width_rad))
    weights = np.exp(pf.log_weights)
    return weights[5:].sum() / weights[:5].sum()


def test_one_sided_a_narrow_width_is_no_evidence_against_a_near_trunk_and_a_wide_one_is_against_a_far_one():
    near_width, far_width = 0.1 / 3.0, 0.1 / 6.0
    one_sided = {"width_narrow_cost_cap": 0.0, "width_wide_cost_cap": None}
    assert _weights_of_a_near_and_a_far_place(near_width, **one_sided) < 0.4  # too wide for the far place
    assert _weights_of_a_near_and_a_far_place(far_width, **one_sided) == pytest.approx(1.0)  # narrow: either
    assert _weights_of_a_near_and_a_far_place(far_width) == pytest.approx(1.0)  # one-sided is the default
    capped = {"width_narrow_cost_cap": 4.0, "width_wide_cost_cap": 4.0}
    assert _weights_of_a_near_and_a_far_place(far_width, **capped) > 2.0  # both ways: the far place


@pytest.mark.parametrize(
    ("field", "value", "says"),
    [
        ("count", 5, "count"),
        ("false_probability", 1.0, "false_probability"),
        ("min_bearing_sigma_deg", 0, "sigma"),
        ("width_narrow_cost_cap", -1.0, "width_narrow_cost_cap"),
        ("start_max_count", 500, "start_max_count"),
        ("start_spread_deg", 0.0, "start_spread"),
        ("reseed_every_keyframes", 0, "reseed_every_keyframes"),
        ("reseed_kept", 5000, "reseed_scouts"),
        ("reseed_wide_checks", -1, "reseed_wide_checks"),
        ("reseed_stepped", 10, "reseed_stepped"),
        ("reseed_min_gain", 0.0, "reseed_min_gain"),
        ("reseed_trigger_nats", 0.0, "reseed_trigger_nats"),
        ("reseed_trigger_memory_keyframes", 0.5, "reseed_trigger_memory_keyframes"),
    ],
)
def test_bad_particle_settings_say_which(field, value, says):
    with pytest.raises(SlamError, match=says):
        ParticleSettings(**{field: value})


def test_a_map_without_trunks_is_refused():
    with pytest.raises(RecordError, match="needs a map with trunks"):
        ParticleLocalizer(np.zeros((0, 2)))


# the C library's atan2 and log, as the compiled search calls them: numpy's own, vectorised,
# round differently in the last bit on some processors (AVX-512), the search's minimum not
_ATAN2 = np.vectorize(math.atan2, otypes=[np.float64])
_LOG = np.vectorize(math.log, otypes=[np.float64])


def _reference_d2(pf, bearings, sigmas, widths):
    """Each detection's d2 to every trunk near the cloud, as written before the likelihood was
    compiled (numpy over particles x trunks, atan2 and log the C library's): (P, D, T) (inf:
    out of range) and the (T,) trunks (indices into the map); the oracle of the compiled search."""
    from slam.association import uncapped, width_d2

    s = pf.settings
    trunks = pf._nearby(pf.poses, s.max_range_m)
    d = pf.points[trunks][None, :, :] - pf.poses[:, None, :2]
    distance = np.hypot(d[..., 0], d[..., 1])
    predicted = _ATAN2(d[..., 1], d[..., 0]) - pf.poses[:, 2:3]
    reachable = distance <= s.max_range_m
    sig = np.maximum(sigmas, math.radians(s.min_bearing_sigma_deg))
    log_w = expected = None
    inverse_variance = 0.0
    if widths is not None and s.width_log_sigma is not None:
        inverse_variance = s.width_log_sigma**-2
        log_w = np.log(np.where(widths > 0, widths, np.nan))
        expected = pf.log_diameters[trunks][None, :] - _LOG(np.maximum(distance, 0.3))
    caps = uncapped(s.width_narrow_cost_cap), uncapped(s.width_wide_cost_cap)
    out = np.full((len(pf.poses), len(bearings), len(trunks)), np.inf)
    for i, b in enumerate(bearings):
        d2 = (wrap_angle_rad(b - predicted) / sig[i]) ** 2
        if log_w is not None and expected is not None and np.isfinite(log_w[i]):
            d2 = d2 + np.nan_to_num(width_d2(log_w[i] - expected, inverse_variance, *caps), nan=0.0)
        out[:, i, :] = np.where(reachable, d2, np.inf)
    return out, trunks


def _reference_log_likelihood(pf, bearings, sigmas, widths):
    """The likelihood from ``_reference_d2``'s best fits."""
    floor = pf.settings.false_probability
    d2, trunks = _reference_d2(pf, bearings, sigmas, widths)
    if not len(trunks):
        return np.full(len(pf.poses), len(bearings) * math.log(floor))
    total = np.zeros(len(pf.poses))
    for i in range(len(bearings)):
        total += np.log(floor + (1.0 - floor) * np.exp(-0.5 * np.min(d2[:, i, :], axis=1)))
    return total


def _random_case(rng, trial):
    """A random map (some diameters unknown) and cloud, and detections (bearings beyond pi,
    widths missing or not, caps on and off, trunks out of every particle's range)."""
    points = rng.uniform(-20, 20, (int(rng.integers(1, 150)), 2))
    diameters = rng.uniform(0.05, 0.15, len(points))
    diameters[rng.random(len(points)) < 0.2] = np.nan
    settings = ParticleSettings(
        count=int(rng.integers(10, 200)),
        max_range_m=float(rng.choice([3.0, 14.0])),
        width_wide_cost_cap=None if trial % 2 else 4.0,
        width_narrow_cost_cap=0.0 if trial % 3 else None,
        width_log_sigma=None if trial % 7 == 0 else 0.3,
    )
    pf = ParticleLocalizer(points, diameters, settings)
    pf.start(rng.uniform(-5, 5, 3), np.diag([4.0, 4.0, 1.0]))
    n = int(rng.integers(1, 40))
    bearings, sigmas = rng.uniform(-4, 4, n), rng.uniform(0.001, 0.05, n)
    widths = np.exp(rng.uniform(-5, -2, n))
    widths[rng.random(n) < 0.2] = np.nan
    return pf, bearings, sigmas, None if trial % 5 == 0 else widths


def test_the_compiled_likelihood_is_the_numpy_one_to_the_bit():
    """Random maps, clouds and detections (``_random_case``): the compiled search over trunks
    sorted by bearing gives exactly the exhaustive numpy likelihood."""
    rng = np.random.default_rng(0)
    for trial in range(120):
        pf, bearings, sigmas, widths = _random_case(rng, trial)
        got = pf._log_likelihood(bearings, sigmas, widths)
        np.testing.assert_array_equal(got, _reference_log_likelihood(pf, bearings, sigmas, widths))


def test_each_detections_best_fit_names_the_trunk_it_fits():
    """The compiled search's trunk for each detection at each particle is the exhaustive
    search's best (its d2 the minimum; -1 and inf where no trunk is in range): what the
    search's Gauss-Newton steps match bearings to."""
    rng = np.random.default_rng(1)
    for trial in range(60):
        pf, bearings, sigmas, widths = _random_case(rng, trial)
        min_sigma = math.radians(pf.settings.min_bearing_sigma_deg)
        d2, trunk = pf._best_fits(pf.poses, bearings, sigmas, widths, min_sigma, pf.settings.max_range_m)
        reference, trunks = _reference_d2(pf, bearings, sigmas, widths)
        assert np.array_equal(trunk < 0, ~np.isfinite(d2))
        if not len(trunks):
            continue
        np.testing.assert_array_equal(d2, reference.min(axis=2))
        matched = trunk >= 0
        at = np.searchsorted(trunks, np.where(matched, trunk, trunks[0]))  # trunks ascend (np.flatnonzero)
        np.testing.assert_array_equal(np.take_along_axis(reference, at[..., None], 2)[..., 0][matched], d2[matched])


def test_gauss_newton_steps_take_poses_near_the_truth_to_it_and_each_step_is_bounded():
    """Ten keyframes of exact bearings and odometry along the alley: poses 0.3 m and 3 deg
    off the truth go to it within 1 cm and 0.1 deg in four steps (measured below 1 mm); a pose
    3 m off moves at most 0.5 m and 0.1 rad a step."""
    points, diameters = _rows()
    rng = np.random.default_rng(4)
    pf = ParticleLocalizer(points, diameters, ParticleSettings(count=100, reseed_every_keyframes=None))
    truth = np.array([2.0, 0.0, 0.0])
    pf.start(truth, np.diag([0.1, 0.1, 0.01]))
    for k in range(10):
        if k:
            truth = truth + [0.3, 0.0, 0.0]
            pf.predict(np.array([0.3, 0.0, 0.0]), np.diag([1e-6, 1e-6, 1e-8]))
        pf.correct(*_detections(truth, points, diameters, rng, false_fraction=0.0, sigma_deg=1e-4))
    views = pf._window_views()
    near = truth + np.array([[0.3, -0.2, math.radians(3.0)], [-0.25, 0.15, -math.radians(2.5)]])
    stepped = pf._gauss_newton_steps(views, near, (4.0, 3.0, 2.0, 1.0))
    assert np.all(np.hypot(*(stepped[:, :2] - truth[:2]).T) < 0.01), stepped - truth
    assert np.all(np.abs(wrap_angle_rad(stepped[:, 2] - truth[2])) < math.radians(0.1)), stepped - truth
    far = truth[None, :] + [3.0, 1.0, 0.5]
    moved = pf._gauss_newton_steps(views, far, (3.0,)) - far
    assert np.all(np.abs(moved[0, :2]) <= 0.5 + 1e-12) and abs(moved[0, 2]) <= 0.1 + 1e-12, moved
