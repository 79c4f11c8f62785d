"""Image-side records: camera frames and trunk detections.

They live in ``vitrude`` rather than ``slam.types`` because ``slam`` knows nothing about images.
The planar records (Pose2D, Odometry, Trajectory2D, ...) are re-exported from :mod:`slam.types`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from slam.errors import RecordError
from slam.types import BearingObservation, Odometry, Pose2D, Trajectory2D, TrunkMap

__all__ = [
    "BearingObservation",
    "Frame",
    "GnssFix",
    "Odometry",
    "Pose2D",
    "Trajectory2D",
    "TrunkDetection",
    "TrunkMap",
]


@dataclass(frozen=True)
class Frame:
    """One camera image: (H, W, 3) uint8 RGB, stamped in integer nanoseconds."""

    stamp_ns: int
    image: NDArray[np.uint8]
    frame_id: str = "camera"

    def __post_init__(self) -> None:
        image = np.asarray(self.image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise RecordError(f"Frame.image: expected (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
        object.__setattr__(self, "stamp_ns", int(self.stamp_ns))

    @property
    def height_px(self) -> int:
        return int(self.image.shape[0])

    @property
    def width_px(self) -> int:
        return int(self.image.shape[1])


@dataclass(frozen=True)
class TrunkDetection:
    """A trunk found in a frame: the column ``u_px`` of its axis at row ``v_px`` (trunks lean:
    the column depends on the row; None when unknown), its base row if seen, score, class,
    apparent width ``width_px`` between its two side edges and ``u_base_px``, the axis's column
    at the base row (None when not measured)."""

    stamp_ns: int
    u_px: float
    v_base_px: float | None
    score: float
    cls: str = "trunk"
    v_px: float | None = None
    width_px: float | None = None
    u_base_px: float | None = None

    def __post_init__(self) -> None:
        if not np.isfinite(self.u_px):
            raise RecordError(f"TrunkDetection.u_px must be finite, got {self.u_px!r}")


@dataclass(frozen=True)
class GnssFix:
    """A GNSS fix in geodetic degrees (None when the receiver reports no fix), sigma in metres."""

    stamp_ns: int
    latitude_deg: float | None
    longitude_deg: float | None
    altitude_m: float | None
    sigma_m: float
