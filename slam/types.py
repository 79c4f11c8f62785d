"""The records that flow between packages (frozen dataclasses, units in field names).

Times are integer nanoseconds. Angles are radians, counter-clockwise positive, wrapped to
(-pi, pi]. Every record validates its shapes in ``__post_init__`` and raises
:class:`slam.errors.RecordError` saying what was expected and what arrived.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from slam.errors import RecordError

_TWO_PI = 2.0 * math.pi


def wrap_angle_rad(angle_rad: float | NDArray[np.float64]) -> Any:
    """Wrap angles to (-pi, pi]. Works on floats and arrays (a float the same to the bit by
    either path: Python's float modulo is numpy's; the scalar one is 20x faster)."""
    if isinstance(angle_rad, (float, int)):
        return math.pi - ((math.pi - angle_rad) % _TWO_PI)
    wrapped = np.pi - np.mod(np.pi - np.asarray(angle_rad, dtype=np.float64), 2.0 * np.pi)
    if np.ndim(wrapped) == 0:
        return float(wrapped)
    return wrapped


def _check_finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise RecordError(f"{name} must be finite, got {value!r}")


def _as_array(name: str, value: Any, dtype: Any, shape: tuple[int | None, ...]) -> NDArray[Any]:
    """Convert ``value`` to an array of ``dtype`` and check it against ``shape`` (None = any)."""
    array = np.asarray(value, dtype=dtype)
    if array.ndim != len(shape) or any(
        want is not None and got != want for want, got in zip(shape, array.shape, strict=True)
    ):
        expected = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise RecordError(f"{name}: expected shape {expected}, got {array.shape}")
    array.setflags(write=False)
    return array


@dataclass(frozen=True)
class Pose2D:
    """A planar pose: position in metres, heading in radians (CCW from the x axis)."""

    x_m: float
    y_m: float
    yaw_rad: float

    def __post_init__(self) -> None:
        for name in ("x_m", "y_m", "yaw_rad"):
            _check_finite(name, getattr(self, name))
        object.__setattr__(self, "yaw_rad", wrap_angle_rad(self.yaw_rad))

    def as_array(self) -> NDArray[np.float64]:
        """(3,) array [x_m, y_m, yaw_rad]."""
        return np.array([self.x_m, self.y_m, self.yaw_rad])

    def compose(self, other: Pose2D) -> Pose2D:
        """self * other: ``other`` expressed in this pose's frame, returned in the parent frame."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        return Pose2D(
            self.x_m + c * other.x_m - s * other.y_m,
            self.y_m + s * other.x_m + c * other.y_m,
            self.yaw_rad + other.yaw_rad,
        )

    def inverse(self) -> Pose2D:
        """The inverse transform."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        return Pose2D(-c * self.x_m - s * self.y_m, s * self.x_m - c * self.y_m, -self.yaw_rad)

    def between(self, other: Pose2D) -> Pose2D:
        """self^-1 * other: ``other`` seen from this pose."""
        return self.inverse().compose(other)


@dataclass(frozen=True)
class Odometry:
    """Wheel odometry: the base pose in the odometry frame with its (3, 3) covariance.

    Covariance order is (x_m, y_m, yaw_rad), units m^2, m*rad, rad^2.
    """

    stamp_ns: int
    pose_odom_base: Pose2D
    covariance: NDArray[np.float64]

    def __post_init__(self) -> None:
        if not isinstance(self.stamp_ns, int | np.integer):
            raise RecordError(f"stamp_ns must be an integer (ns), got {type(self.stamp_ns).__name__}")
        object.__setattr__(self, "stamp_ns", int(self.stamp_ns))
        cov = _as_array("Odometry.covariance", self.covariance, np.float64, (3, 3))
        if not np.all(np.isfinite(cov)):
            raise RecordError("Odometry.covariance must be finite")
        object.__setattr__(self, "covariance", cov)


@dataclass(frozen=True)
class BearingObservation:
    """One trunk seen from the base frame: bearing (CCW+, wrapped), an optional range and
    the trunk's optional apparent width ``width_rad`` (the angle it spans: about its diameter
    over its distance), a second cue for which trunk it is."""

    stamp_ns: int
    bearing_rad: float
    sigma_rad: float
    range_m: float | None = None
    range_sigma_m: float | None = None
    score: float = 1.0
    width_rad: float | None = None

    def __post_init__(self) -> None:
        _check_finite("bearing_rad", self.bearing_rad)
        object.__setattr__(self, "bearing_rad", wrap_angle_rad(self.bearing_rad))
        if not self.sigma_rad > 0:
            raise RecordError(f"sigma_rad must be > 0, got {self.sigma_rad!r}")
        if (self.range_m is None) != (self.range_sigma_m is None):
            raise RecordError("range_m and range_sigma_m must be given together")
        if self.range_m is not None and not self.range_m > 0:
            raise RecordError(f"range_m must be > 0, got {self.range_m!r}")
        if self.width_rad is not None and not 0 < self.width_rad < math.pi:
            raise RecordError(f"width_rad must be within (0, pi), got {self.width_rad!r}")


@dataclass(frozen=True)
class Trajectory2D:
    """A planar trajectory: (N,) int64 stamps, strictly increasing, and (N, 3) [x_m, y_m, yaw_rad]."""

    stamps_ns: NDArray[np.int64]
    poses_xyyaw: NDArray[np.float64]

    def __post_init__(self) -> None:
        stamps = _as_array("Trajectory2D.stamps_ns", self.stamps_ns, np.int64, (None,))
        poses = _as_array("Trajectory2D.poses_xyyaw", self.poses_xyyaw, np.float64, (None, 3))
        if len(stamps) != len(poses):
            raise RecordError(f"Trajectory2D: {len(stamps)} stamps but {len(poses)} poses; they must match")
        if len(stamps) > 1 and not np.all(np.diff(stamps) > 0):
            bad = int(np.argmin(np.diff(stamps) > 0))
            raise RecordError(
                f"Trajectory2D stamps must be strictly increasing; stamp {bad + 1} "
                f"({stamps[bad + 1]}) follows {stamps[bad]}"
            )
        if not np.all(np.isfinite(poses)):
            raise RecordError("Trajectory2D.poses_xyyaw must be finite")
        object.__setattr__(self, "stamps_ns", stamps)
        object.__setattr__(self, "poses_xyyaw", poses)

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @property
    def length_m(self) -> float:
        """Path length in metres (sum of the distances between consecutive positions)."""
        steps = np.diff(self.poses_xyyaw[:, :2], axis=0)
        return float(np.sum(np.hypot(steps[:, 0], steps[:, 1])))


@dataclass(frozen=True)
class TrunkMap:
    """M trunks: ids (M,), positions (M, 2) metres, covariances (M, 2, 2) m^2, sightings (M,),
    diameters (M,) metres (NaN where unknown: no sighting had a width)."""

    ids: NDArray[np.int64]
    positions_xy_m: NDArray[np.float64]
    covariances: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2, 2)))
    n_observations: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    diameters_m: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        ids = _as_array("TrunkMap.ids", self.ids, np.int64, (None,))
        m = len(ids)
        pos = _as_array("TrunkMap.positions_xy_m", self.positions_xy_m, np.float64, (m, 2))
        cov = np.asarray(self.covariances, dtype=np.float64)
        if cov.size == 0 and m > 0:
            cov = np.full((m, 2, 2), np.nan)
        cov = _as_array("TrunkMap.covariances", cov, np.float64, (m, 2, 2))
        nobs = np.asarray(self.n_observations, dtype=np.int64)
        if nobs.size == 0 and m > 0:
            nobs = np.zeros(m, np.int64)
        nobs = _as_array("TrunkMap.n_observations", nobs, np.int64, (m,))
        diameters = np.asarray(self.diameters_m, dtype=np.float64)
        if diameters.size == 0 and m > 0:
            diameters = np.full(m, np.nan)
        diameters = _as_array("TrunkMap.diameters_m", diameters, np.float64, (m,))
        if len(set(ids.tolist())) != m:
            raise RecordError("TrunkMap.ids must be unique")
        for name, value in (
            ("ids", ids),
            ("positions_xy_m", pos),
            ("covariances", cov),
            ("n_observations", nobs),
            ("diameters_m", diameters),
        ):
            object.__setattr__(self, name, value)

    def __len__(self) -> int:
        return len(self.ids)
