import math

import numpy as np
import pytest

from vitrude.errors import ConfigError
from vitrude.sim.truth_bearings import TruthBearingSettings, bearings_from_truth


def _scene():
    """Two frames of a robot at the origin (yaw 0, then 90 deg) seeing trunks 2, 4 and 9 m ahead."""
    stamps = np.array([10, 20], np.int64)
    poses = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, math.pi / 2]])
    ids = np.array([7, 8, 9], np.int64)
    xy = np.array([[2.0, 0.0], [4.0, 0.5], [9.0, -1.0]])
    seen = [ids, ids]
    return stamps, poses, seen, ids, xy


def test_noise_free_bearings_and_ranges_are_the_geometry():
    stamps, poses, seen, ids, xy = _scene()
    settings = TruthBearingSettings(sigma_deg=1e-9, false_fraction=0.0, range_within_m=5.0, range_sigma_fraction=1e-12)
    obs, truth = bearings_from_truth(stamps, poses, seen, ids, xy, settings)
    assert truth.tolist() == [7, 8, 9, 7, 8, 9]
    expected = [math.atan2(y, x) for x, y in xy]
    np.testing.assert_allclose([o.bearing_rad for o in obs[:3]], expected, atol=1e-9)
    np.testing.assert_allclose(
        [o.bearing_rad for o in obs[3:]], [math.remainder(b - math.pi / 2, 2 * math.pi) for b in expected], atol=1e-9
    )
    # ranges only within 5 m
    assert [o.range_m is not None for o in obs[:3]] == [True, True, False]
    assert obs[1].range_m == pytest.approx(math.hypot(4.0, 0.5), abs=1e-9)


def test_ranged_only_sees_the_near_trunks_and_ranges_its_false_detections():
    stamps, poses, seen, ids, xy = _scene()
    settings = TruthBearingSettings(false_fraction=1.0, range_within_m=5.0, ranged_only=True, seed=3)
    obs, truth = bearings_from_truth(stamps, poses, seen, ids, xy, settings)
    assert 9 not in truth.tolist()  # 9.06 m away: not seen
    assert all(o.range_m is not None for o in obs)
    false = [o for o, t in zip(obs, truth, strict=True) if t < 0]
    assert len(false) == 4  # one per true detection (false_fraction 1)
    assert all(1.0 <= o.range_m <= 5.0 for o in false)
    with pytest.raises(ConfigError):
        TruthBearingSettings(ranged_only=True)


def test_widths_are_the_diameter_over_the_distance_with_the_detectors_error():
    stamps, poses, seen, ids, xy = _scene()
    diameters = np.array([0.1, 0.2, 0.15])
    exact = TruthBearingSettings(false_fraction=0.0, width_log_bias=0.0, width_log_sigma=0.0, seed=4)
    obs, _truth = bearings_from_truth(stamps, poses, seen, ids, xy, exact, diameters)
    np.testing.assert_allclose([o.width_rad for o in obs], np.tile(diameters / np.hypot(*xy.T), 2))
    # the detector's error (about 10 % too narrow, 0.17 log-sigma) and false ones within their
    # bounds; the bearings are the same with widths or without
    noisy = TruthBearingSettings(false_fraction=1.0, seed=4)
    obs, truth = bearings_from_truth(stamps, poses, seen, ids, xy, noisy, diameters)
    plain, _ = bearings_from_truth(stamps, poses, seen, ids, xy, noisy)
    assert [o.bearing_rad for o in obs] == [o.bearing_rad for o in plain]
    assert all(o.width_rad is None for o in plain)
    false = [o.width_rad for o, t in zip(obs, truth, strict=True) if t < 0]
    assert len(false) == 6 and all(0.006 <= w <= 0.03 for w in false)
    ratio = [o.width_rad / (diameters[t - 7] / np.hypot(*xy[t - 7])) for o, t in zip(obs, truth, strict=True) if t >= 0]
    assert not np.allclose(ratio, 1.0)


def test_a_fraction_of_the_widths_is_two_to_six_times_too_narrow_as_the_detectors():
    """``width_narrow_fraction``: that share of the true widths 2-6 times narrower (and the
    rest exact here); 0, the default, draws nothing more (the widths as before)."""
    stamps = np.arange(400, dtype=np.int64)
    poses = np.zeros((400, 3))
    ids = np.array([7], np.int64)
    xy = np.array([[3.0, 0.0]])
    seen = [ids] * 400
    exact = dict(false_fraction=0.0, width_log_bias=0.0, width_log_sigma=0.0, seed=4)
    obs, _ = bearings_from_truth(
        stamps, poses, seen, ids, xy, TruthBearingSettings(**exact, width_narrow_fraction=0.2), np.array([0.1])
    )
    ratio = np.array([o.width_rad for o in obs]) / (0.1 / 3.0)
    narrow = ratio < 0.999
    assert 0.15 < narrow.mean() < 0.25, narrow.mean()
    assert np.all((ratio[narrow] >= 1 / 6 - 1e-9) & (ratio[narrow] <= 0.5 + 1e-9))
    np.testing.assert_allclose(ratio[~narrow], 1.0)
    default, _ = bearings_from_truth(stamps, poses, seen, ids, xy, TruthBearingSettings(**exact), np.array([0.1]))
    np.testing.assert_allclose([o.width_rad for o in default], 0.1 / 3.0)
    with pytest.raises(ConfigError, match="width_narrow_fraction"):
        TruthBearingSettings(width_narrow_fraction=1.5)
