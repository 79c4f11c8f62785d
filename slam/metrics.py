"""Trajectory and map scores in plain numpy (scipy for the assignment).

- ATE: absolute trajectory error of positions after associating stamps and, optionally, the
  SE(2) alignment (rotation + translation, no scale) that minimises it (Umeyama in 2-D).
- RPE per travelled distance: the relative pose error over segments of ``delta_m`` of path,
  pairs chosen as evo does (``filter_pairs_by_path``, consecutive segments).
- Map scores: one-to-one matching of estimated to true trunks within a radius; precision,
  recall, RMSE of the matched, and NEES (mean squared Mahalanobis error; 2 when covariances
  are honest for 2-D positions).
- Association scores: purity of the estimated trunks' detections and the true objects
  recovered, against known associations (Victoria Park's tree ids, the simulator's truth).

Cross-checked against evo in the tests (evo is GPL: tests only, never imported here).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from slam.errors import RecordError
from slam.map_refinement import passes
from slam.types import Trajectory2D, TrunkMap


@dataclass(frozen=True)
class Alignment2D:
    """x_ref = scale R(yaw) x_est + t (scale 1: SE(2); else Sim(2), as evo's --correct_scale)."""

    yaw_rad: float
    t_m: NDArray[np.float64]
    scale: float = 1.0

    def apply_xy(self, xy: NDArray[np.float64]) -> NDArray[np.float64]:
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        return self.scale * (xy @ np.array([[c, s], [-s, c]])) + self.t_m

    def apply_poses(self, poses: NDArray[np.float64]) -> NDArray[np.float64]:
        out = poses.copy()
        out[:, :2] = self.apply_xy(poses[:, :2])
        out[:, 2] = np.angle(np.exp(1j * (poses[:, 2] + self.yaw_rad)))
        return out


IDENTITY = Alignment2D(0.0, np.zeros(2))


@dataclass(frozen=True)
class AteResult:
    rmse_m: float
    mean_m: float
    median_m: float
    max_m: float
    n_poses: int
    alignment: Alignment2D
    errors_m: NDArray[np.float64]


def associate(
    estimate: Trajectory2D, reference: Trajectory2D, max_dt_ns: int = 0
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Indices (i_est, i_ref) of poses with matching stamps (nearest within ``max_dt_ns``)."""
    ref = reference.stamps_ns
    j = np.clip(np.searchsorted(ref, estimate.stamps_ns), 0, len(ref) - 1)
    j_prev = np.clip(j - 1, 0, len(ref) - 1)
    better_prev = np.abs(ref[j_prev] - estimate.stamps_ns) < np.abs(ref[j] - estimate.stamps_ns)
    j = np.where(better_prev, j_prev, j)
    ok = np.abs(ref[j] - estimate.stamps_ns) <= max_dt_ns
    i = np.nonzero(ok)[0]
    j = j[ok]
    # one reference pose per estimate pose and vice versa: keep the first of duplicates
    _, first = np.unique(j, return_index=True)
    return i[np.sort(first)], j[np.sort(first)]


def umeyama_se2(
    source_xy: NDArray[np.float64], target_xy: NDArray[np.float64], with_scale: bool = False
) -> Alignment2D:
    """The rotation and translation (and, ``with_scale``, the scale: Umeyama's similarity)
    minimising sum |c R s + t - d|^2 (no reflection)."""
    if len(source_xy) < 2:
        raise RecordError("alignment needs at least 2 associated poses")
    mu_s, mu_t = source_xy.mean(axis=0), target_xy.mean(axis=0)
    cov = (target_xy - mu_t).T @ (source_xy - mu_s)
    yaw = math.atan2(cov[1, 0] - cov[0, 1], cov[0, 0] + cov[1, 1])
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s], [s, c]])
    scale = 1.0
    if with_scale:
        var_s = float(np.sum((source_xy - mu_s) ** 2))
        scale = float(np.trace(rot.T @ cov)) / var_s if var_s > 0 else 1.0
    return Alignment2D(yaw, mu_t - scale * rot @ mu_s, scale)


def ate(
    estimate: Trajectory2D, reference: Trajectory2D, align: bool = True, max_dt_ns: int = 0, with_scale: bool = False
) -> AteResult:
    """Absolute trajectory error of positions (metres), after an SE(2) alignment (``align``),
    Sim(2) with ``with_scale`` (bearing-only SLAM cannot observe scale)."""
    i, j = associate(estimate, reference, max_dt_ns)
    if len(i) == 0:
        raise RecordError("no poses of the estimate have a reference pose at the same stamp")
    est = estimate.poses_xyyaw[i, :2]
    ref = reference.poses_xyyaw[j, :2]
    alignment = umeyama_se2(est, ref, with_scale) if align else IDENTITY
    err = np.linalg.norm(alignment.apply_xy(est) - ref, axis=1)
    return AteResult(
        float(np.sqrt(np.mean(err**2))),
        float(err.mean()),
        float(np.median(err)),
        float(err.max()),
        len(err),
        alignment,
        err,
    )


def _relative(p: NDArray[np.float64], q: NDArray[np.float64]) -> NDArray[np.float64]:
    """p^-1 * q for arrays of poses (N, 3)."""
    c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
    dx, dy = q[:, 0] - p[:, 0], q[:, 1] - p[:, 1]
    return np.column_stack([c * dx + s * dy, -s * dx + c * dy, np.angle(np.exp(1j * (q[:, 2] - p[:, 2])))])


def path_m(xy: NDArray[np.float64]) -> NDArray[np.float64]:
    """(n,) the distance travelled along the path ``xy`` (n, 2) to each of its points, m."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])


def pairs_by_path(xy: NDArray[np.float64], delta_m: float) -> list[tuple[int, int]]:
    """Consecutive index pairs (i, j) whose path length from i first reaches ``delta_m``."""
    cumulative = path_m(xy)
    pairs = []
    i = 0
    while True:
        j = int(np.searchsorted(cumulative, cumulative[i] + delta_m, side="left"))
        if j >= len(xy):
            break
        pairs.append((i, j))
        i = j
    return pairs


@dataclass(frozen=True)
class RpeResult:
    delta_m: float
    trans_rmse_m: float
    trans_rmse_pct: float
    rot_rmse_deg: float
    n_pairs: int


def relative_errors(
    estimate: Trajectory2D, reference: Trajectory2D, delta_m: float = 10.0, max_dt_ns: int = 0
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per segment of ``delta_m`` metres of the reference path (consecutive, as
    ``pairs_by_path``): where it starts along the path (n,) m, and the error of the estimate's
    relative pose over it (n, 3): x m, y m (in the segment's start frame), yaw rad."""
    i, j = associate(estimate, reference, max_dt_ns)
    est, ref = estimate.poses_xyyaw[i], reference.poses_xyyaw[j]
    pairs = pairs_by_path(ref[:, :2], delta_m)
    if not pairs:
        raise RecordError(f"the reference path is shorter than delta_m = {delta_m} m")
    a, b = np.array(pairs).T
    return path_m(ref[:, :2])[a], _relative(_relative(ref[a], ref[b]), _relative(est[a], est[b]))


def rpe_per_distance(
    estimate: Trajectory2D, reference: Trajectory2D, delta_m: float = 10.0, max_dt_ns: int = 0
) -> RpeResult:
    """Relative pose error over segments of ``delta_m`` metres of the reference path."""
    _start, err = relative_errors(estimate, reference, delta_m, max_dt_ns)
    return rpe_from_errors(err, delta_m)


def rpe_from_errors(err: NDArray[np.float64], delta_m: float) -> RpeResult:
    """The RMSEs of ``relative_errors``' (n, 3) per-segment errors over ``delta_m`` m segments."""
    trans = np.hypot(err[:, 0], err[:, 1])
    rmse = float(np.sqrt(np.mean(trans**2)))
    return RpeResult(
        delta_m, rmse, 100.0 * rmse / delta_m, float(np.degrees(np.sqrt(np.mean(err[:, 2] ** 2)))), len(err)
    )


@dataclass(frozen=True)
class MapScores:
    precision: float
    recall: float
    rmse_m: float
    nees: float
    n_estimated: int
    n_truth: int
    n_matched: int
    matches: NDArray[np.int64]  # (K, 2) rows (estimated index, truth index)


def map_scores(
    estimated: TrunkMap, truth_xy_m: NDArray[np.float64], radius_m: float = 0.5, alignment: Alignment2D = IDENTITY
) -> MapScores:
    """One-to-one matching (Hungarian on distance) of estimated to true trunks within a radius."""
    from scipy.optimize import linear_sum_assignment

    truth = np.asarray(truth_xy_m, np.float64).reshape(-1, 2)
    est = alignment.apply_xy(estimated.positions_xy_m) if len(estimated) else np.zeros((0, 2))
    if len(est) == 0 or len(truth) == 0:
        return MapScores(
            float("nan"), 0.0, float("nan"), float("nan"), len(est), len(truth), 0, np.zeros((0, 2), np.int64)
        )
    dist = np.linalg.norm(est[:, None, :] - truth[None, :, :], axis=2)
    cost = np.where(dist <= radius_m, dist, 1e6)
    rows, cols = linear_sum_assignment(cost)
    ok = dist[rows, cols] <= radius_m
    rows, cols = rows[ok], cols[ok]
    d = est[rows] - truth[cols]
    rmse = float(np.sqrt(np.mean(np.sum(d**2, axis=1)))) if len(rows) else float("nan")
    c, s = math.cos(alignment.yaw_rad), math.sin(alignment.yaw_rad)
    rot = np.array([[c, -s], [s, c]])
    nees_terms = []
    for k, r in enumerate(rows):
        cov = rot @ estimated.covariances[r] @ rot.T
        if np.all(np.isfinite(cov)) and np.linalg.det(cov) > 0:
            nees_terms.append(float(d[k] @ np.linalg.solve(cov, d[k])))
    n = len(rows)
    return MapScores(
        n / len(est),
        n / len(truth),
        rmse,
        float(np.mean(nees_terms)) if nees_terms else float("nan"),
        len(est),
        len(truth),
        n,
        np.column_stack([rows, cols]).astype(np.int64),
    )


@dataclass(frozen=True)
class AssociationScores:
    """Estimated associations against true ones.

    purity: of the associated detections, the fraction that belong to the true object most
    of their estimated trunk's detections belong to. recovered: the true objects with at
    least ``min_detections`` detections that are the majority object of some estimated trunk.
    """

    detections: int
    associated: int
    purity: float
    n_trunks: int
    eligible: int
    recovered: int

    @property
    def recovered_fraction(self) -> float:
        return self.recovered / self.eligible if self.eligible else float("nan")


def association_scores(
    estimated: NDArray[np.int64], truth: NDArray[np.int64], min_detections: int = 3
) -> AssociationScores:
    """``estimated`` (N,) trunk id per detection (-1: not associated), ``truth`` (N,) object id."""
    est = np.asarray(estimated, np.int64)
    tru = np.asarray(truth, np.int64)
    if est.shape != tru.shape:
        raise ValueError(f"association_scores: {est.shape} estimated ids for {tru.shape} true ones")
    assoc = est >= 0
    majority_total = 0
    majority_of: set[int] = set()
    for t in np.unique(est[assoc]):
        obj, count = _majority(tru[est == t])
        majority_total += count
        majority_of.add(obj)
    objects, counts = np.unique(tru, return_counts=True)
    eligible = {int(o) for o, c in zip(objects, counts, strict=True) if c >= min_detections}
    n_assoc = int(assoc.sum())
    return AssociationScores(
        detections=len(est),
        associated=n_assoc,
        purity=majority_total / n_assoc if n_assoc else float("nan"),
        n_trunks=len(np.unique(est[assoc])),
        eligible=len(eligible),
        recovered=len(eligible & majority_of),
    )


def _majority(objects: NDArray[np.int64]) -> tuple[int, int]:
    """The most frequent object id among one trunk's detections (the lowest on a tie) and its count."""
    values, counts = np.unique(objects, return_counts=True)
    return int(values[np.argmax(counts)]), int(counts.max())


def majority_only_ids(estimated: NDArray[np.int64], truth: NDArray[np.int64]) -> NDArray[np.int64]:
    """``estimated`` (N,) with every detection that is not of its trunk's majority object set
    to -1 (false detections, ``truth`` < 0, too; the majority counts true objects only): the
    associations with their mistakes taken out and their splits and merges of passes kept, to
    measure what the mistakes cost."""
    est = np.asarray(estimated, np.int64)
    tru = np.asarray(truth, np.int64)
    if est.shape != tru.shape:
        raise ValueError(f"majority_only_ids: {est.shape} estimated ids for {tru.shape} true ones")
    out = np.full_like(est, -1)
    for t in np.unique(est[est >= 0]):
        members = np.flatnonzero((est == t) & (tru >= 0))
        if len(members) == 0:
            continue
        out[members[tru[members] == _majority(tru[members])[0]]] = t
    return out


def per_pass_ids(truth: NDArray[np.int64], pose_index: NDArray[np.int64], gap: int) -> NDArray[np.int64]:
    """(N,) ids that give each pass over a true object its own trunk (a pass: that object's
    detections at most ``gap`` poses apart, as ``slam.map_refinement.passes``; ``truth`` < 0
    stays -1): perfect association within passes and none across them, to measure what
    linking the passes (closing loops) is worth."""
    tru = np.asarray(truth, np.int64)
    index = np.asarray(pose_index, np.int64)
    if tru.shape != index.shape:
        raise ValueError(f"per_pass_ids: {tru.shape} ids for {index.shape} pose indices")
    out = np.full_like(tru, -1)
    next_id = 0
    for t in np.unique(tru[tru >= 0]):
        members = np.flatnonzero(tru == t)
        for group in passes(index[members], gap):
            out[members[group]] = next_id
            next_id += 1
    return out
