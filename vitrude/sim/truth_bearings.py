"""Bearings (and, optionally, ranges of the near trunks) from the simulator's truth instead of a
detector: what the SLAM back end is measured on before any detector error (issue 4's check).

For each frame, the trunks that are seen (from ``truth/visible.csv``, or by geometry: within a
range and the camera's field of view) give the exact bearing from the true base pose to the
trunk's base, plus Gaussian noise; a fraction of false bearings (uniform over the field of
view) is mixed in. Each observation remembers the trunk it came from (-1: false).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from slam.types import BearingObservation, Trajectory2D
from vitrude.errors import ConfigError


@dataclass(frozen=True)
class TruthBearingSettings:
    sigma_deg: float = 0.5  # noise added (the detector's robust bearing spread was 0.53 deg)
    false_fraction: float = 0.1  # false bearings per true one
    half_fov_rad: float = 0.6  # false bearings fall in +- this
    max_occluded: float = 0.5  # visible.csv: trunks at most this hidden are seen
    min_width_px: float = 4.0  # visible.csv: and at least this wide (about 10 m at 600 px focal)
    seed: int = 0
    range_within_m: float | None = None  # trunks nearer than this also get a range ...
    range_sigma_fraction: float = 0.12  # ... with this relative sigma (the detector's flat-ground
    # ranges: robust sigma 0.35 m within 4 m, docs/detection.md)
    # only the trunks within range_within_m are seen, and the false detections have a range too
    # (uniform from 1 m to range_within_m): a sensor that ranges everything it reports
    ranged_only: bool = False
    # apparent widths like the detector's (when the trunks' diameters are given): the true one
    # (diameter over distance) times exp(N(width_log_bias, width_log_sigma)), the detector's
    # against the truth's (docs/benchmarks.md, "A second cue"); a false bearing's width uniform
    # in log within false_width_rad (3 to 15 px at the simulator's 500 px focal: the detector's
    # false detections are narrow, 90 % of them within that, median 4 px)
    width_log_bias: float = -0.10
    width_log_sigma: float = 0.17
    false_width_rad: tuple[float, float] = (0.006, 0.03)
    # ... and this fraction of the true ones 2-6 times narrower still (log-uniform): the
    # detector's narrow tail (partly hidden trunks, a side edge missed; a fifth of its widths on
    # the default run, docs/benchmarks.md session 17)
    width_narrow_fraction: float = 0.0

    def __post_init__(self) -> None:
        if self.ranged_only and self.range_within_m is None:
            raise ConfigError("truth bearings: ranged_only needs range_within_m (the range a sensor ranges within)")
        low, high = self.false_width_rad
        if self.width_log_sigma < 0 or not 0 < low <= high:
            raise ConfigError("truth bearings: width_log_sigma must be >= 0 and false_width_rad 0 < low <= high")
        if not 0 <= self.width_narrow_fraction <= 1:
            raise ConfigError("truth bearings: width_narrow_fraction must be within [0, 1]")


def bearings_from_truth(
    frame_stamps_ns: NDArray[np.int64],
    true_poses_xyyaw: NDArray[np.float64],
    seen_ids: list[NDArray[np.int64]],
    trunk_ids: NDArray[np.int64],
    trunk_xy_m: NDArray[np.float64],
    settings: TruthBearingSettings = TruthBearingSettings(),
    trunk_diameter_m: NDArray[np.float64] | None = None,
) -> tuple[list[BearingObservation], NDArray[np.int64]]:
    """Observations (sigma = the added noise) and (n,) the true trunk id of each (-1: false).
    With ``trunk_diameter_m`` ((N,), in ``trunk_ids``' order) each has an apparent width too,
    drawn from its own random stream (the bearings are the same with widths or without)."""
    rng = np.random.default_rng(settings.seed)
    width_rng = np.random.default_rng([settings.seed, 1])
    sigma = math.radians(settings.sigma_deg)
    index = {int(t): k for k, t in enumerate(trunk_ids)}
    obs: list[BearingObservation] = []
    truth: list[int] = []
    for stamp, pose, ids in zip(frame_stamps_ns, true_poses_xyyaw, seen_ids, strict=True):
        x, y, yaw = pose
        n_before = len(truth)
        for t in ids:
            tx, ty = trunk_xy_m[index[int(t)]]
            b = math.atan2(ty - y, tx - x) - yaw + rng.normal(0, sigma)
            r = math.hypot(tx - x, ty - y)
            if settings.ranged_only and r > settings.range_within_m:  # type: ignore[operator]
                continue
            range_m = range_sigma = None
            if settings.range_within_m is not None and r <= settings.range_within_m:
                range_sigma = settings.range_sigma_fraction * r
                range_m = max(r + rng.normal(0, range_sigma), 0.1)
            width = None
            if trunk_diameter_m is not None:
                noise = width_rng.normal(settings.width_log_bias, settings.width_log_sigma)
                if settings.width_narrow_fraction and width_rng.random() < settings.width_narrow_fraction:
                    noise -= width_rng.uniform(math.log(2.0), math.log(6.0))
                width = min(float(trunk_diameter_m[index[int(t)]]) / max(r, 0.05) * math.exp(noise), 3.0)
            bearing = float(math.remainder(b, 2 * math.pi))
            obs.append(BearingObservation(int(stamp), bearing, sigma, range_m, range_sigma, width_rad=width))
            truth.append(int(t))
        n_seen = len(truth) - n_before  # the trunks of this frame seen (no false ones yet)
        for _ in range(rng.binomial(n_seen, settings.false_fraction) if n_seen else 0):
            bearing = float(rng.uniform(-1, 1) * settings.half_fov_rad)
            width = None
            if trunk_diameter_m is not None:
                width = float(np.exp(width_rng.uniform(*np.log(settings.false_width_rad))))
            if settings.ranged_only:
                r = float(rng.uniform(1.0, settings.range_within_m))  # type: ignore[arg-type]
                obs.append(
                    BearingObservation(
                        int(stamp), bearing, sigma, r, settings.range_sigma_fraction * r, width_rad=width
                    )
                )
            else:
                obs.append(BearingObservation(int(stamp), bearing, sigma, width_rad=width))
            truth.append(-1)
    return obs, np.array(truth, np.int64)


def seen_in_visible_csv(
    truth_dir: Path, frame_stamps_ns: NDArray[np.int64], settings: TruthBearingSettings = TruthBearingSettings()
) -> list[NDArray[np.int64]]:
    """Per frame, the ids of the trunks ``visible.csv`` says are seen (occlusion, width)."""
    from vitrude.sim.simulate import read_visible_by_stamp

    by_stamp, empty = read_visible_by_stamp(Path(truth_dir))
    out = []
    for stamp in frame_stamps_ns:
        rows = by_stamp.get(int(stamp), empty)
        keep = (rows["occluded_fraction"] <= settings.max_occluded) & (rows["width_px"] >= settings.min_width_px)
        out.append(rows["trunk_id"][keep].astype(np.int64))
    return out


def seen_by_geometry(
    true_poses_xyyaw: NDArray[np.float64],
    trunk_ids: NDArray[np.int64],
    trunk_xy_m: NDArray[np.float64],
    max_range_m: float = 8.0,
    half_fov_rad: float = 0.6,
) -> list[NDArray[np.int64]]:
    """Per pose, the trunks within ``max_range_m`` and the field of view (no occlusion)."""
    out = []
    for x, y, yaw in true_poses_xyyaw:
        d = trunk_xy_m - np.array([x, y])
        r = np.hypot(d[:, 0], d[:, 1])
        b = np.angle(np.exp(1j * (np.arctan2(d[:, 1], d[:, 0]) - yaw)))
        out.append(trunk_ids[(r <= max_range_m) & (r > 0.5) & (np.abs(b) <= half_fov_rad)])
    return out


def poses_at(trajectory: Trajectory2D, stamps_ns: NDArray[np.int64]) -> NDArray[np.float64]:
    """(n, 3) poses of a trajectory at stamps, linearly interpolated (yaw unwrapped)."""
    t = trajectory.stamps_ns.astype(np.float64)
    q = np.asarray(stamps_ns, np.float64)
    yaw = np.unwrap(trajectory.poses_xyyaw[:, 2])
    return np.column_stack(
        [
            np.interp(q, t, trajectory.poses_xyyaw[:, 0]),
            np.interp(q, t, trajectory.poses_xyyaw[:, 1]),
            np.angle(np.exp(1j * np.interp(q, t, yaw))),
        ]
    )
