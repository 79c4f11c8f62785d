"""Delayed landmark initialisation for bearing-only observations: triangulation with a parallax
gate and an in-front check; a mapped trunk's diameter from its apparent widths. Plain numpy."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from slam.errors import check_settings


@dataclass(frozen=True)
class DiameterSettings:
    """How a mapped trunk's diameter is read off its sightings' apparent widths."""

    # narrower sightings take no part: a trunk a few pixels wide is quantised (8 px at the
    # simulator's 500 px focal: 15.6-29.7 % off against 25.6-39.7 % from every width, measured)
    min_width_rad: float = 0.0
    # where the widths are seen from, in the base frame (m): the camera's mount
    viewpoint_xy_m: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        check_settings(
            "diameter settings",
            [
                (math.isfinite(self.min_width_rad) and self.min_width_rad >= 0.0, "min_width_rad must be >= 0"),
                (
                    len(self.viewpoint_xy_m) == 2 and all(math.isfinite(v) for v in self.viewpoint_xy_m),
                    "viewpoint_xy_m must be two finite numbers (x, y) in metres",
                ),
            ],
        )


def triangulate(poses_xyyaw: NDArray[np.float64], bearings_rad: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """Least-squares intersection of the bearing rays (map frame) from ``poses``: (2,) or None
    when the rays are (nearly) parallel."""
    poses = np.asarray(poses_xyyaw, np.float64).reshape(-1, 3)
    angles = poses[:, 2] + np.asarray(bearings_rad, np.float64)
    # each ray: points p with n . p = n . origin, n the ray's normal
    normals = np.column_stack([-np.sin(angles), np.cos(angles)])
    a = normals
    b = np.sum(normals * poses[:, :2], axis=1)
    ata = a.T @ a
    if np.linalg.cond(ata) > 1e8:
        return None
    return np.linalg.solve(ata, a.T @ b)


def parallax_rad(poses_xyyaw: NDArray[np.float64], bearings_rad: NDArray[np.float64]) -> float:
    """The largest angle between any two rays (map frame)."""
    angles = np.asarray(poses_xyyaw)[:, 2] + np.asarray(bearings_rad)
    diff = np.abs(np.angle(np.exp(1j * (angles[:, None] - angles[None, :]))))
    return float(diff.max())


def in_front_of_all(
    point_xy: NDArray[np.float64],
    poses_xyyaw: NDArray[np.float64],
    bearings_rad: NDArray[np.float64],
    max_angle_rad: float = math.radians(30),
) -> bool:
    """Whether the point lies ahead along every ray (not behind a camera), within an angle."""
    poses = np.asarray(poses_xyyaw, np.float64)
    d = point_xy[None, :] - poses[:, :2]
    to_point = np.arctan2(d[:, 1], d[:, 0])
    err = np.abs(np.angle(np.exp(1j * (to_point - poses[:, 2] - np.asarray(bearings_rad)))))
    return bool(np.all(err < max_angle_rad) and np.all(np.hypot(d[:, 0], d[:, 1]) > 1e-3))


def trunk_diameters_m(
    trunk_ids: NDArray[np.int64],
    trunk_xy_m: NDArray[np.float64],
    sighting_trunk_ids: NDArray[np.int64],
    sighting_xy_m: NDArray[np.float64],
    sighting_widths_rad: NDArray[np.float64],
    min_width_rad: float = 0.0,
) -> NDArray[np.float64]:
    """(M,) each trunk's diameter (m): the median over its sightings of the apparent width
    (rad) times the distance from where it was seen ((S, 2) m) to the trunk ((M, 2) m), the
    width taken as diameter over distance (small angles); NaN for a trunk without a sighting
    at least ``min_width_rad`` wide. Sightings of ids not in ``trunk_ids`` are ignored."""
    trunk_xy_m = np.asarray(trunk_xy_m, np.float64).reshape(-1, 2)
    out = np.full(len(trunk_ids), np.nan)
    index = {int(t): k for k, t in enumerate(trunk_ids)}
    rows = np.array([index.get(int(t), -1) for t in sighting_trunk_ids], np.int64)
    seen = (rows >= 0) & (np.asarray(sighting_widths_rad, np.float64) >= min_width_rad)
    if not np.any(seen):
        return out
    rows = rows[seen]
    distance = np.hypot(*(trunk_xy_m[rows] - np.asarray(sighting_xy_m, np.float64)[seen]).T)
    estimates = np.asarray(sighting_widths_rad, np.float64)[seen] * distance
    for k in np.unique(rows):
        out[k] = float(np.median(estimates[rows == k]))
    return out
