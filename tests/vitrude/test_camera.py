import math

import numpy as np
import pytest

from vitrude.bags import mount_from_transform
from vitrude.camera import (
    Camera,
    CameraIntrinsics,
    CameraMount,
    bearing_from_pixel,
    matrix_from_quaternion,
    project_optical,
)


def test_optical_axis_points_forward_and_down_with_pitch():
    mount = CameraMount(yaw_deg=0.0, pitch_deg=10.0)
    axis = mount.rotation_base_optical @ np.array([0.0, 0.0, 1.0])
    assert axis == pytest.approx([math.cos(math.radians(10)), 0.0, -math.sin(math.radians(10))])
    right = mount.rotation_base_optical @ np.array([1.0, 0.0, 0.0])
    assert right == pytest.approx([0.0, -1.0, 0.0])  # image right is the robot's right


def test_quaternion_round_trip():
    mount = CameraMount(yaw_deg=-35.0, pitch_deg=12.0, roll_deg=3.0)
    q = mount.quaternion_xyzw()
    assert matrix_from_quaternion(*q) == pytest.approx(mount.rotation_base_optical)


def test_mount_from_transform_inverts_mount():
    mount = CameraMount(x_m=0.3, y_m=-0.1, z_m=0.7, yaw_deg=25.0, pitch_deg=8.0, roll_deg=-2.0)
    back = mount_from_transform(mount.rotation_base_optical, mount.translation_base_m)
    for name in ("x_m", "y_m", "z_m", "yaw_deg", "pitch_deg", "roll_deg"):
        assert getattr(back, name) == pytest.approx(getattr(mount, name), abs=1e-9)


def test_bearing_of_a_vertical_trunk_is_the_same_along_its_image_line():
    """A pitched, yawed camera: every pixel of a vertical trunk maps to the trunk's bearing."""
    camera = Camera(CameraIntrinsics(), CameraMount(x_m=0.0, y_m=0.0, z_m=0.6, yaw_deg=20.0, pitch_deg=12.0))
    trunk_xy = np.array([3.0, 1.4])
    heights = np.linspace(0.0, 1.0, 9)
    points_base = (
        np.column_stack([np.full(9, trunk_xy[0]), np.full(9, trunk_xy[1]), heights]) - camera.mount.translation_base_m
    )
    points_opt = points_base @ camera.mount.rotation_base_optical  # R^T v, row-wise
    pixels = project_optical(points_opt, camera.intrinsics)
    bearings = bearing_from_pixel(pixels[:, 0], pixels[:, 1], camera)
    assert bearings == pytest.approx(np.full(9, math.atan2(1.4, 3.0)), abs=1e-9)
    assert np.ptp(pixels[:, 0]) > 1.0  # the trunk is slanted in the image, yet the bearing holds
