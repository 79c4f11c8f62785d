"""Pinhole camera and its mount on the robot.

Frames: the robot's ``base_link`` is x forward, y left, z up (REP 103); the camera's optical frame
is x right, y down, z forward (REP 103 ``*_optical``). Image pixels are (u right, v down) with
(0, 0) the centre of the top-left pixel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from vitrude.config import require

if TYPE_CHECKING:
    from vitrude.records import BearingObservation, TrunkDetection

# Columns are the optical axes expressed in base_link: x_opt -> -y_base, y_opt -> -z_base,
# z_opt -> +x_base.
_BASE_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels; ``distortion`` is plumb-bob (k1, k2, p1, p2, k3)."""

    width_px: int = 640
    height_px: int = 480
    fx_px: float = 500.0
    fy_px: float = 500.0
    cx_px: float = 319.5
    cy_px: float = 239.5
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        require(self.width_px > 0 and self.height_px > 0, "camera size must be positive")
        require(self.fx_px > 0 and self.fy_px > 0, "camera focal lengths must be positive")

    @property
    def matrix(self) -> NDArray[np.float64]:
        """(3, 3) K."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    @property
    def horizontal_fov_rad(self) -> float:
        return 2.0 * math.atan(self.width_px / (2.0 * self.fx_px))


@dataclass(frozen=True)
class CameraMount:
    """Where the camera sits on the robot: offset in metres, yaw/pitch/roll in degrees.

    ``yaw_deg`` is CCW from the robot's heading (positive looks left); ``pitch_deg`` positive
    tilts the optical axis down towards the ground.
    """

    x_m: float = 0.2
    y_m: float = 0.0
    z_m: float = 0.6
    yaw_deg: float = 0.0
    pitch_deg: float = 5.0
    roll_deg: float = 0.0

    def __post_init__(self) -> None:
        require(self.z_m > 0.05, f"camera mount z_m must be above the ground, got {self.z_m}")
        require(abs(self.pitch_deg) < 80, f"camera pitch_deg must be within +-80, got {self.pitch_deg}")

    @property
    def rotation_base_optical(self) -> NDArray[np.float64]:
        """(3, 3) R such that v_base = R @ v_optical."""
        yaw, pitch, roll = (math.radians(a) for a in (self.yaw_deg, self.pitch_deg, self.roll_deg))
        cz, sz = math.cos(yaw), math.sin(yaw)
        cy, sy = math.cos(pitch), math.sin(pitch)
        cx, sx = math.cos(roll), math.sin(roll)
        rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
        ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
        rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
        return rz @ ry @ rx @ _BASE_FROM_OPTICAL

    @property
    def translation_base_m(self) -> NDArray[np.float64]:
        """(3,) camera centre in base_link, metres."""
        return np.array([self.x_m, self.y_m, self.z_m])

    def quaternion_xyzw(self) -> tuple[float, float, float, float]:
        """The rotation base_link -> camera optical frame as a unit quaternion (x, y, z, w)."""
        return quaternion_from_matrix(self.rotation_base_optical)


@dataclass(frozen=True)
class Camera:
    """Intrinsics plus mount: everything needed to turn pixels into rays in base_link."""

    intrinsics: CameraIntrinsics = field(default_factory=CameraIntrinsics)
    mount: CameraMount = field(default_factory=CameraMount)


def quaternion_from_matrix(rotation: NDArray[np.float64]) -> tuple[float, float, float, float]:
    """(x, y, z, w) unit quaternion of a (3, 3) rotation matrix (Shepperd's method)."""
    m = rotation
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    return (x / norm, y / norm, z / norm, w / norm)


def matrix_from_quaternion(x: float, y: float, z: float, w: float) -> NDArray[np.float64]:
    """(3, 3) rotation matrix of a quaternion (x, y, z, w); normalises it first."""
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if norm == 0:
        raise ValueError("zero quaternion")
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def pixel_rays_optical(intrinsics: CameraIntrinsics) -> NDArray[np.float32]:
    """(H, W, 3) float32 unit rays in the optical frame through every pixel centre (no distortion)."""
    u = (np.arange(intrinsics.width_px, dtype=np.float64) - intrinsics.cx_px) / intrinsics.fx_px
    v = (np.arange(intrinsics.height_px, dtype=np.float64) - intrinsics.cy_px) / intrinsics.fy_px
    uu, vv = np.meshgrid(u, v)
    rays = np.stack([uu, vv, np.ones_like(uu)], axis=-1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    return rays.astype(np.float32)


def project_optical(points_optical: NDArray[np.float64], intrinsics: CameraIntrinsics) -> NDArray[np.float64]:
    """(N, 3) points in the optical frame -> (N, 2) pixels (u, v). Points need z > 0."""
    z = points_optical[:, 2]
    u = intrinsics.fx_px * points_optical[:, 0] / z + intrinsics.cx_px
    v = intrinsics.fy_px * points_optical[:, 1] / z + intrinsics.cy_px
    return np.stack([u, v], axis=1)


def bearing_from_pixel(
    u_px: float | NDArray[np.float64],
    v_px: float | NDArray[np.float64],
    camera: Camera,
) -> NDArray[np.float64]:
    """Bearing (rad, base frame, CCW+) of the vertical plane through the ray of pixel (u, v).

    For a vertical trunk this is the trunk's bearing from the camera centre, whatever the pitch.
    """
    k = camera.intrinsics
    x = (np.asarray(u_px, dtype=np.float64) - k.cx_px) / k.fx_px
    y = (np.asarray(v_px, dtype=np.float64) - k.cy_px) / k.fy_px
    rays = np.stack([x, y, np.ones_like(x)], axis=-1) @ camera.mount.rotation_base_optical.T
    return np.arctan2(rays[..., 1], rays[..., 0])


def ground_point_from_pixel(u_px: float, v_px: float, camera: Camera) -> NDArray[np.float64] | None:
    """Where the ray through pixel (u, v) meets flat ground (z = 0 of base_link): (x, y) metres
    in base_link, or None when the ray does not go down (at or above the horizon)."""
    k = camera.intrinsics
    ray = camera.mount.rotation_base_optical @ np.array([(u_px - k.cx_px) / k.fx_px, (v_px - k.cy_px) / k.fy_px, 1.0])
    if ray[2] >= -1e-9:
        return None
    origin = camera.mount.translation_base_m
    t = -origin[2] / ray[2]
    point = origin + t * ray
    return point[:2]


# a vine trunk's diameter, for the distance its apparent width gives (measured: the resulting
# distance has a robust spread of about 50 %, enough to move a bearing from the camera centre to
# the base_link origin, not to be a range)
NOMINAL_TRUNK_DIAMETER_M = 0.10


def bearing_observation(
    detection: TrunkDetection,
    camera: Camera,
    sigma_u_px: float = 3.0,
    sigma_v_px: float = 6.0,
    ground_slope_rad: float = 0.05,
    from_camera: bool = False,
) -> BearingObservation:
    """A :class:`BearingObservation` from a :class:`TrunkDetection`, measured from the base_link
    origin or, with ``from_camera``, from the camera centre (its mount's x, y; the base's
    heading): what a back end that knows where the camera sits (``slam.localize(...,
    sensor_xy_m=)``) needs, with no distance to move it by.

    Bearing (CCW+): with a range, the direction to the trunk's ground point; without one, of the
    vertical plane through the trunk's column seen from the camera centre (from base_link: moved
    there at the distance its apparent width gives, ``width_px`` and a
    ``NOMINAL_TRUNK_DIAMETER_M`` trunk, when known; else the mount offset adds an error of about
    offset / distance). sigma_rad = sigma_u / fx.

    Range: when the base row is seen and its ray meets the ground ahead, the distance to that
    ground point, assuming the ground is locally flat. Its sigma combines the base-row
    uncertainty ``sigma_v_px`` (propagated through the ray) with a local ground slope of
    ``ground_slope_rad`` (terraces are flat, but not perfectly): honest, and it grows quickly
    with distance.
    """
    from vitrude.records import BearingObservation

    k = camera.intrinsics
    v_ref = detection.v_base_px if detection.v_base_px is not None else k.cy_px
    # the column was measured at row v_px when known: with a pitched camera the row matters
    v_column = detection.v_px
    sigma_rad = sigma_u_px / k.fx_px
    width_rad = detection.width_px / k.fx_px if detection.width_px else None  # small angles
    origin = camera.mount.translation_base_m[:2] if from_camera else np.zeros(2)
    # the ground point under a leaning trunk: its axis's column at the base row, when known
    u_ground = detection.u_px if detection.u_base_px is None else detection.u_base_px
    ground = ground_point_from_pixel(u_ground, v_ref, camera) if detection.v_base_px is not None else None
    if ground is None:
        bearing = float(bearing_from_pixel(detection.u_px, v_ref if v_column is None else v_column, camera))
        if detection.width_px and not from_camera:  # to base_link, at the distance the width gives
            distance = k.fx_px * NOMINAL_TRUNK_DIAMETER_M / detection.width_px
            camera_xy = camera.mount.translation_base_m[:2]
            point = camera_xy + distance * np.array([np.cos(bearing), np.sin(bearing)])
            bearing = float(np.arctan2(point[1], point[0]))
        return BearingObservation(detection.stamp_ns, bearing, sigma_rad, None, None, float(detection.score), width_rad)
    dx, dy = ground - origin
    range_m = float(np.hypot(dx, dy))
    bearing = float(np.arctan2(dy, dx))
    # range sensitivity to the base row, by central difference
    up = ground_point_from_pixel(u_ground, v_ref - 1.0, camera)
    down = ground_point_from_pixel(u_ground, v_ref + 1.0, camera)
    if up is None or down is None:
        dr_dv = range_m  # at the horizon: the range is unbounded
    else:
        dr_dv = abs(float(np.hypot(*(up - origin))) - float(np.hypot(*(down - origin)))) / 2.0
    height = camera.mount.z_m
    # a slope s tilts the ground: at distance r the ground is r*s higher or lower, which moves
    # the intersection by about r * (r * s / h)
    slope_term = range_m * range_m * np.tan(ground_slope_rad) / height
    range_sigma = float(np.hypot(dr_dv * sigma_v_px, slope_term))
    return BearingObservation(
        detection.stamp_ns, bearing, sigma_rad, range_m, max(range_sigma, 1e-3), float(detection.score), width_rad
    )
