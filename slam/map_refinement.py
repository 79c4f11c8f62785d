"""Map refinement after a run: trunks that are two.

An online front end that merges a track into a mapped trunk cannot take the merge back, and two
trees a metre apart fall into one gate when the robot first comes back to them. After the run,
with the final estimate, the sightings of each trunk are grouped into *passes* (runs of
sightings at most ``pass_gap`` poses apart) and each pass gives one mean world point. The pass
means of one tree scatter (the pose error between passes, the sensor's view-dependent centre of
a wide trunk) by ``sigma_pass``, estimated robustly over the whole map. A trunk whose passes fall
into two groups (the best split along their principal axis, at least ``min_passes_per_side``
passes each) whose means lie further apart, in standard errors, than the best split of as many
passes of one tree would with probability ``false_split_probability`` (the null distribution
drawn by Monte Carlo: Gaussian pass means, a fixed seed) is split in two.

Plain numpy: the world points come from any estimate (range + bearing sightings only).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from slam.errors import RecordError

# the median distance of a 2-D isotropic Gaussian sample from its centre, in per-axis sigmas
_RAYLEIGH_MEDIAN = math.sqrt(2.0 * math.log(2.0))


@dataclass(frozen=True)
class SplitSettings:
    pass_gap: int = 25  # sightings further apart (in pose index) start a new pass
    min_passes: int = 4  # trunks seen on fewer passes are left alone
    min_passes_per_side: int = 2
    false_split_probability: float = 0.01  # per trunk, were its passes one tree's
    null_samples: int = 2000


@dataclass(frozen=True)
class SplitResult:
    trunk_ids: NDArray[np.int64]  # (N,) the ids after splitting (-1 stays -1)
    splits: list[tuple[int, int, float, float]]  # (trunk id, new id, z, separation m)
    pass_sigma_m: float  # the per-axis scatter of one pass's mean point


def passes(pose_index: NDArray[np.int64], gap: int) -> list[NDArray[np.int64]]:
    """Indices into ``pose_index`` (one trunk's sightings) grouped into passes, in time order."""
    order = np.argsort(pose_index, kind="stable")
    breaks = np.flatnonzero(np.diff(pose_index[order]) > gap) + 1
    return np.split(order, breaks)


def split_merged_trunks(
    trunk_ids: NDArray[np.int64],
    pose_index: NDArray[np.int64],
    points_xy_m: NDArray[np.float64],
    settings: SplitSettings = SplitSettings(),
) -> SplitResult:
    """Split the trunks that are two (see the module). ``trunk_ids`` (N,) per sighting (-1: none),
    ``pose_index`` (N,) the pose each was seen from (increasing in time), ``points_xy_m`` (N, 2)
    each sighting's world point in the final estimate (NaN rows: no range, not used)."""
    ids = np.asarray(trunk_ids, np.int64)
    index = np.asarray(pose_index, np.int64)
    points = np.asarray(points_xy_m, np.float64)
    if ids.shape != index.shape or points.shape != (len(ids), 2):
        raise RecordError(f"split_merged_trunks: {ids.shape} ids, {index.shape} pose indices, {points.shape} points")
    usable = (ids >= 0) & np.all(np.isfinite(points), axis=1)
    pass_means: dict[int, tuple[NDArray[np.float64], list[NDArray[np.int64]]]] = {}
    deviations: list[float] = []
    for trunk in np.unique(ids[usable]):
        members = np.flatnonzero(usable & (ids == trunk))
        groups = [members[g] for g in passes(index[members], settings.pass_gap)]
        means = np.array([points[g].mean(axis=0) for g in groups])
        pass_means[int(trunk)] = (means, groups)
        if len(groups) >= 3:
            deviations.extend(np.hypot(*(means - np.median(means, axis=0)).T))
    out = ids.copy()
    if not deviations:
        return SplitResult(out, [], float("nan"))
    sigma = float(np.median(deviations)) / _RAYLEIGH_MEDIAN
    pooled = tuple(float(d) / sigma for d in deviations)
    next_id = int(ids.max()) + 1
    splits = []
    for trunk, (means, groups) in pass_means.items():
        if len(groups) < settings.min_passes:
            continue
        best = _best_two_groups(means, settings.min_passes_per_side)
        if best is None:
            continue
        first, second = best
        separation, z_unit = _separation(means, first, second)
        z = z_unit / sigma
        if z > null_threshold(len(groups), settings, pooled):
            for g in second:
                out[groups[g]] = next_id
            splits.append((trunk, next_id, z, separation))
            next_id += 1
    return SplitResult(out, splits, sigma)


def split_statistic(means: NDArray[np.float64], min_per_side: int) -> float:
    """The best split's separation in standard errors for pass means of unit scatter."""
    best = _best_two_groups(means, min_per_side)
    return 0.0 if best is None else _separation(means, *best)[1]


def _separation(means: NDArray[np.float64], first: NDArray[np.int64], second: NDArray[np.int64]) -> tuple[float, float]:
    """(distance between the two groups' means, the same in standard errors of unit scatter)."""
    separation = float(np.linalg.norm(means[first].mean(axis=0) - means[second].mean(axis=0)))
    return separation, separation / math.sqrt(1.0 / len(first) + 1.0 / len(second))


def null_threshold(n_passes: int, settings: SplitSettings, pooled: tuple[float, ...] | None = None) -> float:
    """The (1 - false_split_probability) quantile of ``split_statistic`` over ``n_passes`` pass
    means of one tree (Monte Carlo, seeded by ``n_passes``: deterministic): Gaussian, or with
    ``pooled`` (the map's pass-mean distances from their trunk's median, in sigmas) drawn from
    those distances in random directions, their heavy tail kept."""
    return _null_threshold(
        n_passes, settings.min_passes_per_side, settings.false_split_probability, settings.null_samples, pooled
    )


@functools.lru_cache(maxsize=256)
def _null_threshold(
    n_passes: int, min_per_side: int, probability: float, samples: int, pooled: tuple[float, ...] | None
) -> float:
    rng = np.random.default_rng(n_passes)
    draws = []
    for _ in range(samples):
        if pooled is None:
            means = rng.normal(size=(n_passes, 2))
        else:
            radius = rng.choice(np.asarray(pooled), n_passes)
            angle = rng.uniform(0.0, 2.0 * math.pi, n_passes)
            means = np.column_stack([radius * np.cos(angle), radius * np.sin(angle)])
        draws.append(split_statistic(means, min_per_side))
    return float(np.quantile(draws, 1.0 - probability))


def _best_two_groups(
    means: NDArray[np.float64], min_per_side: int
) -> tuple[NDArray[np.int64], NDArray[np.int64]] | None:
    """The split of the pass means into two groups along their principal axis with the least
    within-group sum of squares (at least ``min_per_side`` each), or None."""
    n = len(means)
    if n < 2 * min_per_side:
        return None
    centred = means - means.mean(axis=0)
    axis = np.linalg.svd(centred, full_matrices=False)[2][0]
    order = np.argsort(centred @ axis)
    best, best_cost = None, math.inf
    for k in range(min_per_side, n - min_per_side + 1):
        first, second = order[:k], order[k:]
        cost = float(
            np.sum((means[first] - means[first].mean(axis=0)) ** 2)
            + np.sum((means[second] - means[second].mean(axis=0)) ** 2)
        )
        if cost < best_cost:
            best, best_cost = (first, second), cost
    return best
