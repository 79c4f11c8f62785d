import math

import numpy as np
import pytest

from vitrude.camera import Camera, CameraIntrinsics, CameraMount, bearing_observation, project_optical
from vitrude.records import TrunkDetection

CAMERA = Camera(CameraIntrinsics(), CameraMount(x_m=0.2, y_m=0.05, z_m=0.6, yaw_deg=15.0, pitch_deg=8.0))


def _detection_of(trunk_xy, with_base=True):
    m = CAMERA.mount
    base = np.array([[trunk_xy[0], trunk_xy[1], 0.0]]) - m.translation_base_m
    u, v = project_optical(base @ m.rotation_base_optical, CAMERA.intrinsics)[0]
    return TrunkDetection(stamp_ns=7, u_px=float(u), v_base_px=float(v) if with_base else None, score=1.0)


@pytest.mark.parametrize("trunk_xy", [(2.0, 1.1), (4.0, -0.9), (1.5, 0.6), (8.0, 2.5)])
def test_noise_free_detection_gives_true_bearing_and_range(trunk_xy):
    obs = bearing_observation(_detection_of(trunk_xy), CAMERA)
    assert obs.bearing_rad == pytest.approx(math.atan2(trunk_xy[1], trunk_xy[0]), abs=1e-9)
    assert obs.range_m == pytest.approx(math.hypot(*trunk_xy), abs=1e-9)
    assert obs.sigma_rad == pytest.approx(3.0 / 500.0)


@pytest.mark.parametrize("trunk_xy", [(2.0, 1.1), (4.0, -0.9), (1.5, 0.6)])
@pytest.mark.parametrize("with_base", [True, False])
def test_from_the_camera_the_bearing_and_range_are_the_camera_centres_exactly(trunk_xy, with_base):
    """``from_camera``: measured from the mount's (x, y), whether the range is seen or not, and
    with no width's distance needed (a width given changes nothing)."""
    import dataclasses

    seen = _detection_of(trunk_xy)  # without the base row: the column measured at that row
    det = dataclasses.replace(seen, width_px=25.0, v_base_px=seen.v_base_px if with_base else None, v_px=seen.v_base_px)
    obs = bearing_observation(det, CAMERA, from_camera=True)
    dx, dy = trunk_xy[0] - CAMERA.mount.x_m, trunk_xy[1] - CAMERA.mount.y_m
    assert obs.bearing_rad == pytest.approx(math.atan2(dy, dx), abs=1e-9)
    assert (obs.range_m is not None) == with_base
    if with_base:
        assert obs.range_m == pytest.approx(math.hypot(dx, dy), abs=1e-9)


def test_range_sigma_grows_with_distance():
    sigmas = [bearing_observation(_detection_of((d, 0.8)), CAMERA).range_sigma_m for d in (1.5, 3.0, 6.0, 12.0)]
    assert all(a < b for a, b in zip(sigmas, sigmas[1:], strict=False))
    # a camera 0.6 m up: a 3 degree ground slope alone moves a base point 1.7 m away by ~0.24 m
    assert 0.15 < sigmas[0] < 0.3 and sigmas[-1] > 5.0
    flat = bearing_observation(_detection_of((1.5, 0.8)), CAMERA, ground_slope_rad=0.0).range_sigma_m
    assert 0.01 < flat < 0.1  # the base-row term only: 6 px at ~250 px/m


def test_without_base_row_only_a_bearing():
    obs = bearing_observation(_detection_of((3.0, 1.0), with_base=False), CAMERA)
    assert obs.range_m is None and obs.range_sigma_m is None
    # seen from the camera centre: off by about the mount offset over the distance
    assert abs(obs.bearing_rad - math.atan2(1.0, 3.0)) < 0.08


def test_the_apparent_width_is_the_angle_its_pixels_span():
    """width_rad = width_px / fx (the simulator's 500 px focal), with or without a range; none
    without a measured width."""
    for with_base in (True, False):
        det = _detection_of((3.0, 1.0), with_base=with_base)
        wide = TrunkDetection(det.stamp_ns, det.u_px, det.v_base_px, det.score, width_px=20.0)
        assert bearing_observation(wide, CAMERA).width_rad == pytest.approx(20.0 / 500.0)
        assert bearing_observation(det, CAMERA).width_rad is None


def test_base_row_above_the_horizon_gives_no_range():
    det = TrunkDetection(stamp_ns=1, u_px=320.0, v_base_px=10.0, score=1.0)
    assert bearing_observation(det, CAMERA).range_m is None


def test_the_column_is_read_at_its_own_row_on_a_pitched_camera():
    """The camera is pitched and yawed, so a vertical trunk's image is slanted: its column at a
    row above the principal point says where the trunk is only at that row (v_px)."""
    m = CAMERA.mount
    trunk = np.array([3.0, 1.2])
    point = np.array([[trunk[0], trunk[1], 1.1]]) - m.translation_base_m
    u, v = project_optical(point @ m.rotation_base_optical, CAMERA.intrinsics)[0]
    expected = math.atan2(trunk[1] - m.y_m, trunk[0] - m.x_m)  # from the camera centre
    at_row = bearing_observation(TrunkDetection(1, float(u), None, 1.0, v_px=float(v)), CAMERA)
    assert at_row.bearing_rad == pytest.approx(expected, abs=1e-9)
    unknown_row = bearing_observation(TrunkDetection(1, float(u), None, 1.0), CAMERA)
    assert abs(unknown_row.bearing_rad - expected) > 1e-3  # read at the principal row: off


def test_a_leaning_trunk_meets_the_ground_at_its_axis_column_at_the_base():
    # the column measured higher up (u_px at v_px) is off the base; u_base_px is where it stands
    import dataclasses

    truth = (3.0, 0.7)
    at_base = _detection_of(truth)
    leaning = dataclasses.replace(at_base, u_px=at_base.u_px + 14.0, v_px=at_base.v_base_px - 80.0)
    obs = bearing_observation(dataclasses.replace(leaning, u_base_px=at_base.u_px), CAMERA)
    assert obs.bearing_rad == pytest.approx(math.atan2(truth[1], truth[0]), abs=1e-9)
    assert obs.range_m == pytest.approx(math.hypot(*truth), abs=1e-9)
    off = bearing_observation(leaning, CAMERA)  # without it: the column 14 px off, a degree or more
    assert abs(off.bearing_rad - obs.bearing_rad) > math.radians(1.0)
