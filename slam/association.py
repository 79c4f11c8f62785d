"""Data association: which detection is which trunk, when nobody says.

Two questions, answered with different evidence:

1. **Continuity** (is this the trunk I saw a moment ago?). Every object seen within the last
   ``active_keyframes`` keyframes (a mapped trunk or a tentative track) predicts the new
   detection from its latest sightings (the world points of those with a range fused, else
   its rays), moved with the current pose estimate: over a few
   keyframes the odometry is accurate, so the gate is the sensor's own noise
   (``local_bearing_sigma_rad``, ``local_range_sigma_m``) plus a little drift per keyframe.
   Detections and objects are assigned globally per keyframe with the Hungarian method
   (one detection to at most one object). Where detections carry the trunk's apparent width
   and ``width_log_sigma`` is set, the width is a second cue: the log ratio of a detection's
   width to the one an object predicts (its latest widths, scaled by how much nearer its
   point now is), in sigmas squared and capped, adds to the cost (two trunks a bearing cannot
   tell apart often differ in width).
2. **Re-observation** (is this a trunk mapped long ago, a loop closure?). A detection that
   continues nothing starts a tentative track. When the track has ``min_sightings``
   sightings it is tested against every mapped trunk not seen in the current keyframe: the
   latest sighting's squared Mahalanobis distance, with the innovation covariance from
   iSAM2's *joint* marginal of the last optimised pose and the trunk (their correlation kept:
   after a long loop both carry the same drift) and the detection's noise, and every earlier
   sighting's residual. A unique consistent trunk takes over the track's sightings (the loop
   closes); several consistent trunks make the track ambiguous (its sightings are rejected,
   counted); none makes it a new trunk: range + bearing at once, bearing only once it
   triangulates (parallax gate and in front of every ray). Re-observation can be switched off
   for single detections (``single_reobservation``) and for tracks (``track_reobservation``):
   with both off every track that triangulates is a new trunk and no loop is closed (for rows
   of look-alike trunks, where most such decisions are wrong).

Tracks not seen for ``track_timeout_keyframes`` keyframes are dropped and counted, except a
short track with a range (``dormant_tracks``): it waits, dormant, for a later pass. When another
short track times out whose point agrees with exactly one dormant track's (squared Mahalanobis
distance with iSAM2's joint marginal of their two latest poses, and within
``dormant_search_m``), their sightings count together and, once ``min_sightings``, are resolved
as any track (a trunk seen briefly on each of several passes is mapped). The row structure of
a vineyard is not used.

**A prior map** (``add_prior_map``: a survey of the trunks, or an earlier run's map) changes the
first question's order: its trunks enter the graph as the robot comes near and each keyframe's
detections are first assigned to them, from the pose's own uncertainty (not the local one):
the detections that fit one trunk unambiguously (the best assignment with such a detection on
another trunk costs ``prior_ambiguity_margin`` more) fix the pose (a robust fit), and from that
tighter pose every detection is assigned again (on a smaller margin,
``prior_fitted_ambiguity_margin``). When too few fit from the odometry's prediction
(after a headland turn, or a start set down by eye), a correlative search over the pose's
uncertainty (``correlative_pose``) finds where the bearings of the latest
``prior_search_keyframes`` keyframes, moved rigidly with the pose as the estimate has them,
fit the map (one keyframe's few bearings alias along a row of look-alike trunks), and their
unambiguous fits together fix the pose (``fit_pose``); a search in vain makes the next wait a
keyframe longer each time, up to the window's length. Against the map the width cue is
one-sided by default (``prior_width_narrow_cost_cap`` 0, ``prior_width_wide_cost_cap`` None:
uncapped): a detection too wide for a trunk where it is costs (the trunk is too far for it),
one too narrow does not (a detector misses a side of a partly hidden trunk, and of a lit one
where it does not find the lit side). The rest go on as above: tracks, and new trunks
only if ``add_prior_map(..., new_trunks=True)``. From a start known only to metres (the pose
hint and the graph's prediction both wider than ``prior_wait_sigma_m`` or
``prior_wait_sigma_deg``) the first keyframes wait: nothing is assigned from them until a
later keyframe's pose is fixed on the map, and then their detections are assigned backwards
from it along the odometry (``_backfill``).
"""

from __future__ import annotations

import functools
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import gtsam
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from slam.errors import SlamError, check_settings
from slam.graph import (
    landmark_from_observation,
    landmark_key,
    moved_back,
    moved_on,
    pose2,
    pose_key,
    poses_apart,
    walked_back,
    xyyaw_of,
)
from slam.landmarks import in_front_of_all, parallax_rad, triangulate
from slam.smoother import LandmarkSlam
from slam.types import wrap_angle_rad

_NO_MATCH = 1e9


class GridWidths(NamedTuple):
    """The width cue as ``correlative_pose`` takes it: (N,) the detections' log widths (NaN:
    none), (T,) the points' log diameters (NaN: none) and (T,) the variances of a log width
    about its prediction, and the most its d2 adds for a detection narrower than its point
    would look (``narrow_cap``) and for one wider (``wide_cap``)."""

    log_widths: NDArray[np.float64]
    log_diameters: NDArray[np.float64]
    variances: NDArray[np.float64]
    narrow_cap: float
    wide_cap: float


def _log_widths(measurements: list[Measurement]) -> NDArray[np.float64]:
    """(N,) the detections' log apparent widths (NaN: none)."""
    return np.array([math.log(m.width_rad) if m.width_rad else np.nan for m in measurements], np.float64)


def uncapped(cap: float | None) -> float:
    """A cost cap as ``width_d2`` takes it: None (no cap) is inf."""
    return math.inf if cap is None else float(cap)


def width_d2(excess: NDArray[np.float64], inverse_variance, narrow_cap: float, wide_cap: float) -> NDArray[np.float64]:
    """The width cue's d2 of log-width excesses (> 0: wider than predicted), capped at
    ``narrow_cap`` below zero and ``wide_cap`` above."""
    d2 = excess**2 * inverse_variance
    return np.where(excess < 0, np.minimum(d2, narrow_cap), np.minimum(d2, wide_cap))


@dataclass(frozen=True)
class AssociationSettings:
    gate_probability: float = 0.999  # chi-square gates (2 dof with a range, 1 without)
    reobservation_gate_probability: float = 0.99999  # loop closures: iSAM2's covariance is optimistic
    ambiguity_margin: float = 10.0  # a second trunk this close in d2 makes a loop closure ambiguous
    min_sightings: int = 3
    min_parallax_deg: float = 5.0  # bearing-only tracks
    active_keyframes: int = 25  # objects seen this recently are candidates for continuity
    single_ray_active_keyframes: int = 2  # ... and bearing-only tracks of one ray
    track_timeout_keyframes: int = 40
    max_range_m: float = 40.0  # trunks farther than this from the robot are not candidates
    # the sensor's noise for continuity gates (None: each detection's own sigma)
    local_bearing_sigma_rad: float | None = None
    local_range_sigma_m: float | None = None
    local_drift_m_per_keyframe: float = 0.02  # position drift between sightings
    single_reobservation: bool = True  # a single detection may re-observe a mapped trunk
    # a track may re-observe a mapped trunk (merge into it: a loop closure); False: a track
    # that triangulates is always a new trunk
    track_reobservation: bool = True
    ray_window: int = 10  # bearing-only objects predict from their latest rays
    # objects with ranges predict from the fused world points of their latest ranged sightings
    # (False: from the latest one alone; its gate let false detections in, docs/benchmarks.md)
    fuse_ranged_sightings: bool = True
    reobservation_sightings: int = 5  # a track's latest sightings tested against a mapped trunk
    # a ranged track that times out short of min_sightings waits, dormant, for a later pass
    # to see its trunk again (its sightings then count together)
    dormant_tracks: bool = True
    dormant_search_m: float = 1.0  # dormant tracks farther apart (point to point) are not compared
    # the trunk's apparent width as a second continuity cue, where detections have one (None:
    # not used): the spread of a detection's log width about its trunk's (the detector's is
    # about 0.17, docs/benchmarks.md) ...
    width_log_sigma: float | None = None
    # ... the most a width mismatch adds to a continuity cost (d2; below the gates, so that a
    # width alone never rejects: occlusion and merged detections make widths wrong at times) ...
    width_cost_cap: float = 9.0
    width_window: int = 3  # ... and how many of an object's latest sightings predict its width
    # a bearing-only track whose rays give no point yet continues with a depth along its last
    # ray: the distance a trunk of ray_depth_diameter_m would be at its apparent width, with a
    # log spread of ray_depth_log_sigma (trunks' diameters vary, and the width's error); None,
    # or a sighting without a width: the smallest change of the ray's direction continues it
    # (as for a trunk far away)
    ray_depth_diameter_m: float | None = None
    ray_depth_log_sigma: float = 0.3
    # a prior map's trunks are candidates within max_range_m + this of the robot (the trunks
    # beyond the range are seen too: they must compete for the detections, or a far trunk's
    # detection goes to the farthest candidate) ...
    prior_activation_margin_m: float = 6.0
    # ... and a detection re-observes one only where the best assignment with it on another
    # trunk costs this much more (d2; assign_with_margins)
    prior_ambiguity_margin: float = 6.0
    # when too few detections fit from the odometry's prediction, the correlative search
    # matches the detections of this many latest keyframes (moved rigidly with the pose, as
    # the estimate has them) and their fits fix the pose together: one keyframe's bearings
    # alias along a row of look-alike trunks
    prior_search_keyframes: int = 5
    # the last assignment, from the pose the first fits fixed (far tighter than the odometry's
    # prediction), takes a detection on a smaller margin than prior_ambiguity_margin (None: the
    # same): the far trunks along a row lie within 4-6 d2 of their neighbours
    prior_fitted_ambiguity_margin: float | None = 4.0
    # against a prior map a detection narrower than its trunk would look from where it is costs
    # up to prior_width_narrow_cost_cap (d2), a wider one (the trunk too far for it) up to
    # prior_width_wide_cost_cap (None: uncapped). The detector's widths are more often too
    # narrow (a side edge missed: partly hidden trunks; lit trunks whose lit side it does not
    # find, all of them before session 20) than too wide (1 % over 2.6 times): one-sided, a narrow detection is no evidence against a near trunk, a wide
    # one is against a far trunk (with the particle filter's the same: the detector's five
    # vineyards against a survey median 0.18 m against 0.55 with both capped at 4, the
    # simulator's seven draws 0.076 against 0.080; docs/benchmarks.md, session 19). With lit
    # trunks whole (session 20) a cap of 4 on the narrow side was measured again, and kept
    # off: the simulator's truth bearings median 0.055 m against 0.076 but one draw of seven
    # over 10 cm, the detector's five vineyards from the camera centre no better (median
    # 0.058-0.063 against 0.055-0.062, the worst 0.080-0.227 against 0.072-0.097; session 21)
    prior_width_narrow_cost_cap: float | None = 0.0
    prior_width_wide_cost_cap: float | None = None
    # a pose hint (observe's: a particle filter's) is taken where at least this many more
    # detections fit a prior map's trunks unambiguously from it than from the graph's prediction
    # (over the detector's five vineyards from one start, 1: 0.53 m median, 2: 0.31;
    # docs/benchmarks.md, session 18) ...
    pose_hint_min_gain: int = 2
    # ... but where the hint and the graph's prediction disagree beyond this chi-square
    # probability (3 dof, their covariances summed), where the keyframe's detections fit the
    # map better from it (each one's best d2 from the pose taken as exact, capped at its gate,
    # summed): a graph lost in a turn claims centimetres where it is off by decimetres, and its
    # wrong unambiguous fits can be as many as the filter's right ones (docs/benchmarks.md,
    # session 24); None: by the count alone
    pose_hint_disagreement_probability: float | None = 0.999
    # from a start known only to metres the bearings alias onto the wrong trunks of a row, and
    # the fits made from there held the start's error to the end (docs/benchmarks.md, session
    # 25). So within the first prior_wait_keyframes keyframes, until a detection is assigned to
    # the prior map, a keyframe whose pose hint and graph's prediction are both wider than
    # prior_wait_sigma_m (the larger sigma of their x-y) or prior_wait_sigma_deg waits: nothing
    # is assigned from it then, and once a later keyframe's pose is fixed on the map the waited
    # keyframes' detections are assigned backwards from there along the odometry (``_backfill``;
    # those that fit nothing, or all of them when the wait runs out, are dropped as "waited").
    # The first keyframe whose hint is that narrow, the graph's prediction still wider, is
    # assigned from the hint (the wide prediction's search aliases). 0.25 m, a quarter of the
    # trunks' spacing (0.5 m: a cloud still 0.48 m wide fixed a start 0.5 m off, and the
    # waited keyframes with it; docs/benchmarks.md, session 26). None: never wait
    prior_wait_sigma_m: float | None = 0.25
    prior_wait_sigma_deg: float = 5.0
    prior_wait_keyframes: int = 30

    def __post_init__(self) -> None:
        optional_positive = (self.local_bearing_sigma_rad, self.local_range_sigma_m)
        check_settings(
            "association settings",
            (
                (0 < self.gate_probability < 1, "gate_probability must be within (0, 1)"),
                (0 < self.reobservation_gate_probability < 1, "reobservation_gate_probability must be within (0, 1)"),
                (self.ambiguity_margin >= 0, "ambiguity_margin must be >= 0"),
                (self.min_sightings >= 2, "min_sightings must be >= 2"),
                (0 <= self.min_parallax_deg < 180, "min_parallax_deg must be within [0, 180)"),
                (min(self.active_keyframes, self.single_ray_active_keyframes) >= 1, "active keyframes must be >= 1"),
                (self.track_timeout_keyframes >= 1, "track_timeout_keyframes must be >= 1"),
                (self.max_range_m > 0, "max_range_m must be > 0"),
                (all(v is None or v > 0 for v in optional_positive), "local sigmas must be > 0 (or None)"),
                (self.local_drift_m_per_keyframe >= 0, "local_drift_m_per_keyframe must be >= 0"),
                (self.ray_window >= 2, "ray_window must be >= 2 (a point needs two rays)"),
                (self.reobservation_sightings >= 1, "reobservation_sightings must be >= 1"),
                (self.dormant_search_m > 0, "dormant_search_m must be > 0"),
                (self.width_log_sigma is None or self.width_log_sigma > 0, "width_log_sigma must be > 0 (or None)"),
                (self.width_cost_cap >= 0, "width_cost_cap must be >= 0"),
                (self.width_window >= 1, "width_window must be >= 1"),
                (
                    self.ray_depth_diameter_m is None or self.ray_depth_diameter_m > 0,
                    "ray_depth_diameter_m must be > 0 (or None)",
                ),
                (self.ray_depth_log_sigma > 0, "ray_depth_log_sigma must be > 0"),
                (self.prior_activation_margin_m >= 0, "prior_activation_margin_m must be >= 0"),
                (self.prior_ambiguity_margin >= 0, "prior_ambiguity_margin must be >= 0"),
                (self.prior_search_keyframes >= 1, "prior_search_keyframes must be >= 1"),
                (self.pose_hint_min_gain >= 1, "pose_hint_min_gain must be >= 1"),
                (
                    (self.prior_wait_sigma_m is None or self.prior_wait_sigma_m > 0) and self.prior_wait_sigma_deg > 0,
                    "prior_wait_sigma_m (or None) and prior_wait_sigma_deg must be > 0",
                ),
                (self.prior_wait_keyframes >= 0, "prior_wait_keyframes must be >= 0"),
                (
                    self.pose_hint_disagreement_probability is None or 0 < self.pose_hint_disagreement_probability < 1,
                    "pose_hint_disagreement_probability must be within (0, 1) (or None)",
                ),
                (
                    self.prior_fitted_ambiguity_margin is None or self.prior_fitted_ambiguity_margin >= 0,
                    "prior_fitted_ambiguity_margin must be >= 0 (or None)",
                ),
                (
                    all(
                        c is None or c >= 0 for c in (self.prior_width_narrow_cost_cap, self.prior_width_wide_cost_cap)
                    ),
                    "prior_width_narrow_cost_cap and prior_width_wide_cost_cap must be >= 0 (or None)",
                ),
            ),
        )


@dataclass(frozen=True)
class Measurement:
    """One detection from the current keyframe: bearing (rad, robot frame, CCW+) and an
    optional range (m), with sigmas, and the trunk's optional apparent width (rad);
    ``index`` identifies it for the caller."""

    index: int
    bearing_rad: float
    sigma_rad: float
    range_m: float | None = None
    range_sigma_m: float | None = None
    width_rad: float | None = None


@dataclass
class AssociationDiagnostics:
    continued: int = 0  # detections that continued a recently seen trunk or track
    reobserved: int = 0  # detections matched to a trunk not seen recently
    new_tracks: int = 0
    new_trunks: int = 0
    loop_closures: int = 0  # tracks merged into a trunk mapped earlier
    ambiguous_tracks: int = 0
    dropped_tracks: int = 0  # tracks that never became trunks
    dropped_detections: int = 0
    # the dropped detections by why their track never became a trunk (DROP_REASONS)
    dropped_detections_by_reason: dict[str, int] = field(default_factory=dict)
    dormant_revived: int = 0  # short tracks joined by a later pass's sightings of their trunk
    prior_trunks_activated: int = 0  # prior map trunks that came within reach (in the graph)
    pose_searches: int = 0  # correlative searches of the pose against a prior map (too few fit) ...
    pose_searches_fitted: int = 0  # ... and those after which enough fitted to fix the pose
    pose_hints_apart: int = 0  # keyframes whose pose hint and the graph's prediction disagreed
    # keyframes whose detections were assigned from the pose hint (a particle filter's) rather
    # than the graph's prediction: more of them fitted there unambiguously, or, the two apart,
    # they fitted the map better from there, or at a start known only roughly (prior_wait_*)
    # the graph's prediction still too wide
    pose_hints_taken: int = 0
    # keyframes whose detections waited for the pose (a start known only roughly), and of
    # those detections the ones assigned to the prior map afterwards (_backfill)
    prior_waits: int = 0
    prior_backfilled: int = 0
    # keyframes associated again after a slip (associate_again), their detections dropped from
    # the graph (each one's factors) and those assigned to the prior map again
    slip_keyframes: int = 0
    slip_observations_dropped: int = 0
    slip_reassociated: int = 0


# why a track never became a trunk (AssociationDiagnostics.dropped_detections_by_reason's keys),
# naming the setting (LocalizeSettings' path: `vitrude localize --set association.<name>=...`)
DROP_REASONS = {
    "short": "fewer sightings than association.min_sightings",
    "parallax": "rays meet at less than association.min_parallax_deg",
    "behind": "rays meet behind a camera",
    "beyond_range": "rays meet beyond association.max_range_m",
    "rays_disagree": "rays miss one point (several trunks or false detections in one track)",
    "ambiguous": "several mapped trunks fit",
    "late": "rays meet only at a later estimate than its last try",
    "not_in_map": "fits no trunk of the prior map (prior_map.new_trunks is off)",
    "waited": "seen while the start was too uncertain (association.prior_wait_sigma_m), fits no trunk of the prior map from the pose found after",
}


@dataclass(eq=False)
class _Object:
    """A tentative track (``trunk_id`` None) or a mapped trunk. Compared by identity: no two
    are ever the same object (list.remove compared their sightings field by field, 4 million
    comparisons in a 20-minute run against a map)."""

    sightings: list[tuple[int, Measurement]] = field(default_factory=list)  # (pose id, detection)
    last_keyframe: int = 0
    trunk_id: int | None = None


class _Detections:
    """A keyframe's detections as continuity tests them, what depends on each alone computed
    once: ``items``, their (2, 2) continuity noise ``local_covs``, chi-square ``gates`` (1 dof
    without a range, 2 with) and log widths (rad; NaN: none)."""

    def __init__(self, items: list[Measurement], local_cov, gate_probability: float) -> None:
        self.items = items
        self.local_covs = [local_cov(m) for m in items]
        self.gates = [gate_chi2(gate_probability, 2 if m.range_m is not None else 1) for m in items]
        self.log_widths = [math.nan if m.width_rad is None else math.log(m.width_rad) for m in items]


@functools.lru_cache(maxsize=64)
def gate_chi2(probability: float, dof: int) -> float:
    """The chi-square quantile of ``probability`` for ``dof`` degrees of freedom (remembered:
    scipy's quantile costs about 0.4 ms, asked for every keyframe)."""
    if dof == 2:
        return -2.0 * math.log(1.0 - probability)
    from scipy.stats import chi2

    return float(chi2.ppf(probability, dof))


def predict(
    pose_xyyaw: NDArray[np.float64], landmark_xy: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Predicted (bearing rad, range m) of a landmark from a pose, with its Jacobians: (2, 3)
    with respect to the pose in its body frame (GTSAM's Pose2 tangent space) and (2, 2) with
    respect to the landmark's world position."""
    x, y, yaw = (float(v) for v in pose_xyyaw)
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = float(landmark_xy[0]) - x, float(landmark_xy[1]) - y
    px, py = c * dx + s * dy, -s * dx + c * dy  # the landmark in the robot frame
    q = max(px * px + py * py, 1e-12)
    r = math.sqrt(q)
    d_meas_p = np.array([[-py / q, px / q], [px / r, py / r]])
    d_p_pose = np.array([[-1.0, 0.0, py], [0.0, -1.0, -px]])
    d_p_lm = np.array([[c, s], [-s, c]])
    return np.array([math.atan2(py, px), r]), d_meas_p @ d_p_pose, d_meas_p @ d_p_lm


def assign(cost: NDArray[np.float64], gate: float) -> list[tuple[int, int]]:
    """(row, column) pairs of the cheapest one-to-one assignment among the entries below
    ``gate`` (Hungarian method); rows and columns without such an entry stay unassigned."""
    if cost.size == 0:
        return []
    masked = np.where(cost < gate, cost, _NO_MATCH)
    rows, cols = linear_sum_assignment(masked)
    return [(int(r), int(c)) for r, c in zip(rows, cols, strict=True) if masked[r, c] < gate]


def predicted_d2(
    measurements: list[Measurement],
    pose: NDArray[np.float64],
    cov: NDArray[np.float64],
    points: NDArray[np.float64],
    point_covs: NDArray[np.float64],
) -> NDArray[np.float64]:
    """(N, T) squared Mahalanobis distance of each detection to each point (T, 2) seen from
    ``pose`` (its (3, 3) tangent covariance ``cov``; the points' (T, 2, 2) ``point_covs``),
    with each detection's own noise: ``mahalanobis2`` of ``predict``, for every pair at once."""
    x, y, yaw = (float(v) for v in pose)
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = points[:, 0] - x, points[:, 1] - y
    px, py = c * dx + s * dy, -s * dx + c * dy
    q = np.maximum(px * px + py * py, 1e-12)
    r = np.sqrt(q)
    d_meas_p = np.stack([np.stack([-py / q, px / q], -1), np.stack([px / r, py / r], -1)], 1)  # (T, 2, 2)
    zeros, ones = np.zeros_like(px), np.ones_like(px)
    d_p_pose = np.stack([np.stack([-ones, zeros, py], -1), np.stack([zeros, -ones, -px], -1)], 1)  # (T, 2, 3)
    h_pose = d_meas_p @ d_p_pose
    h_lm = d_meas_p @ np.array([[c, s], [-s, c]])
    state = h_pose @ cov @ h_pose.transpose(0, 2, 1) + h_lm @ point_covs @ h_lm.transpose(0, 2, 1)  # (T, 2, 2)
    bearing = np.arctan2(py, px)
    out = np.empty((len(measurements), len(points)))
    for i, m in enumerate(measurements):
        nu_b = wrap_angle_rad(m.bearing_rad - bearing)
        s_bb = state[:, 0, 0] + m.sigma_rad**2
        if m.range_m is None:
            out[i] = nu_b**2 / s_bb
            continue
        nu_r = m.range_m - r
        s_rr = state[:, 1, 1] + float(m.range_sigma_m or 1.0) ** 2
        s_br = state[:, 0, 1]
        det = s_bb * s_rr - s_br**2
        out[i] = (s_rr * nu_b**2 - 2 * s_br * nu_b * nu_r + s_bb * nu_r**2) / det
    return out


def assign_with_margins(cost: NDArray[np.float64], gates: NDArray[np.float64]) -> list[tuple[int, int, float]]:
    """(row, column, margin) of the cheapest one-to-one assignment, each row either assigned
    to a column whose cost is below its gate or left unassigned at the cost of its gate
    ((R,) ``gates``). A pair's margin is how much more the best assignment costs in which
    that row takes another column (the other rows rearranged as they fit best; inf when no
    other column is within its gate): small where another assignment explains the rows almost
    as well (trunks in line, or a common pose error shifting every bearing by one trunk)."""
    n, m = cost.shape
    if n == 0 or m == 0:
        return []
    aug = np.full((n, m + n), _NO_MATCH)
    aug[:, :m] = np.where(cost < gates[:, None], cost, _NO_MATCH)
    aug[np.arange(n), m + np.arange(n)] = gates

    def best(matrix: NDArray[np.float64]) -> tuple[float, list[tuple[int, int]]]:
        rows, cols = linear_sum_assignment(matrix)
        return float(matrix[rows, cols].sum()), [(int(r), int(c)) for r, c in zip(rows, cols, strict=True)]

    total, pairs = best(aug)
    out = []
    for r, c in pairs:
        if c >= m:
            continue
        without = aug.copy()
        without[r, c] = without[r, m + r] = _NO_MATCH
        other = best(without)[0]
        out.append((r, c, math.inf if other >= _NO_MATCH else other - total))
    return out


def mahalanobis2(
    m: Measurement, z_pred: NDArray[np.float64], s_state: NDArray[np.float64], r_meas: NDArray[np.float64]
) -> float:
    """Squared Mahalanobis distance of a detection to a prediction (bearing only when the
    detection has no range); ``s_state`` (2, 2) is the prediction's covariance."""
    if m.range_m is None:  # one dimension: nu (nu / s) is what a 1 x 1 solve gives, to the bit
        nu_b = float(wrap_angle_rad(m.bearing_rad - z_pred[0]))
        return nu_b * (nu_b / float(s_state[0, 0] + r_meas[0, 0]))
    nu = np.array([float(wrap_angle_rad(m.bearing_rad - z_pred[0])), m.range_m - z_pred[1]])
    return float(nu @ np.linalg.solve(s_state + r_meas, nu))


def _as_observations(sightings: list[tuple[int, Measurement]]):
    """Sightings as LandmarkSlam observations: (pose id, bearing, sigma, range, range sigma)."""
    return [(p, m.bearing_rad, m.sigma_rad, m.range_m, m.range_sigma_m) for p, m in sightings]


def _noise(m: Measurement, bearing_sigma_rad: float | None = None, range_sigma_m: float | None = None):
    """(2, 2) noise of a detection: its own sigmas, or the ones given (1 m without a range)."""
    sb = m.sigma_rad if bearing_sigma_rad is None else bearing_sigma_rad
    sr = float(m.range_sigma_m or 1.0) if range_sigma_m is None else range_sigma_m
    return np.diag([sb * sb, sr * sr])


def world_point(pose_xyyaw: NDArray[np.float64], m: Measurement, r_meas: NDArray[np.float64]):
    """A range + bearing detection as a world point (2,) and its (2, 2) covariance."""
    r = float(m.range_m)  # type: ignore[arg-type]
    point = landmark_from_observation(pose_xyyaw, m.bearing_rad, r)
    a = float(pose_xyyaw[2]) + m.bearing_rad
    j = np.array([[-r * math.sin(a), math.cos(a)], [r * math.cos(a), math.sin(a)]])
    return point, j @ r_meas @ j.T


def fuse_points(points: list[tuple[NDArray[np.float64], NDArray[np.float64]]]):
    """Independent estimates (point (2,), covariance (2, 2)) of one point fused: the
    information-weighted mean and its covariance."""
    info = sum(np.linalg.inv(cov) for _p, cov in points)
    cov = np.linalg.inv(info)
    return cov @ sum(np.linalg.solve(c, p) for p, c in points), cov


_MIN_POSE_FIT = 3  # detections of a prior map's trunks that fix a pose
# how far the graph may move a prior map's trunk from its surveyed place: this many of its
# larger sigma plus a metre (_prior_near; a 5 cm survey's trunk 1.5 m, 30 of its sigmas)
_PRIOR_MOVE_SIGMAS = 10.0
_PRIOR_MOVE_M = 1.0
_GRID_XY_M = 0.05  # the correlative pose search's steps
_GRID_YAW_RAD = math.radians(0.25)
_IDENTITY = gtsam.Pose2()
# candidate trunks of a prior map as the assignment takes them (AssociatingSlam._prior_arrays)
_PriorArrays = tuple[NDArray[np.float64], NDArray[np.float64], tuple[NDArray[np.float64], NDArray[np.float64]] | None]
_SEARCH_CANDIDATES = 4  # the coarse grid's best basins refined on the fine one


def correlative_pose(
    measurements: list[Measurement],
    pose: NDArray[np.float64],
    cov: NDArray[np.float64],
    points: NDArray[np.float64],
    gates: NDArray[np.float64],
    min_xy_m: float = 0.5,
    max_xy_m: float = 1.0,
    min_yaw_rad: float = math.radians(2.0),
    max_yaw_rad: float = math.radians(10.0),
    widths: GridWidths | None = None,
    min_gain: float = 4.0,
    relative_xyyaw: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """The pose on a grid about ``pose`` (within 3 sigma of ``cov``, (3, 3) in the pose's
    tangent, clipped to ``min_xy_m``-``max_xy_m`` / ``min_yaw_rad``-``max_yaw_rad``: the
    covariance is optimistic once lost; a coarse grid of twice the steps with the bearings
    blurred by half a cell, its ``_SEARCH_CANDIDATES`` best basins refined at steps
    ``_GRID_XY_M``, ``_GRID_YAW_RAD``) where the detections' bearings fit the known points
    (T, 2) best: each detection's d2 to
    its nearest point's bearing, capped at its gate ((N,) ``gates``), summed, plus the
    offset's d2 under ``cov`` (a correlative scan match, Olson 2009, of bearings). ``widths``:
    the width cue (``GridWidths``). ``relative_xyyaw`` (N, 3): where each
    detection was made from, relative to ``pose`` (the keyframes of a window moved rigidly with
    it; None: all from ``pose``). Unless the best pose's cost is at least ``min_gain`` below the
    prediction's (about half a detection more explained), ``pose`` stands."""
    sd = np.sqrt(np.diag(cov))
    spans = np.array(
        [
            np.clip(3 * sd[0], min_xy_m, max_xy_m),
            np.clip(3 * sd[1], min_xy_m, max_xy_m),
            np.clip(3 * sd[2], min_yaw_rad, max_yaw_rad),
        ]
    )
    steps = np.array([_GRID_XY_M, _GRID_XY_M, _GRID_YAW_RAD])
    bearings = np.array([m.bearing_rad for m in measurements])
    sigmas = np.array([m.sigma_rad for m in measurements])
    info = np.asarray(np.linalg.inv(cov), np.float64)

    rel = np.zeros((len(bearings), 3)) if relative_xyyaw is None else np.asarray(relative_xyyaw, float)
    # the coarse grid (steps x 2) sees each bearing blurred by what half a cell turns it: a
    # sharp fit between its nodes is not missed (multi-resolution, as Olson's)
    blur = (math.sqrt(2.0) * steps[0], steps[2])
    pairs, coarse_sigmas = _search_pairs(pose, spans + 2 * steps, points, bearings, sigmas, gates, rel, blur)
    fine_sigmas = sigmas[pairs[0]]

    def costs_of(grid: NDArray[np.float64], pair_sigmas: NDArray[np.float64]) -> NDArray[np.float64]:
        return _grid_costs(pose, grid, points, bearings, gates, info, widths, rel, pairs, pair_sigmas)

    def grid_of(axes: list[NDArray[np.float64]]) -> NDArray[np.float64]:
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)

    coarse = grid_of([np.arange(-span, span + step, 2 * step) for span, step in zip(spans, steps, strict=True)])
    coarse_costs = costs_of(coarse, coarse_sigmas)
    offset, cost = np.zeros(3), math.inf
    for centre in _distinct_best(coarse, coarse_costs, 4 * steps, _SEARCH_CANDIDATES):  # each refined
        fine = grid_of([np.arange(o - 2 * step, o + 2.5 * step, step) for o, step in zip(centre, steps, strict=True)])
        fine_costs = costs_of(fine, fine_sigmas)
        k = int(np.argmin(fine_costs))
        if fine_costs[k] < cost:
            offset, cost = fine[k], float(fine_costs[k])
    cost_here = float(costs_of(np.zeros((1, 3)), fine_sigmas)[0])
    if cost_here - cost < min_gain:
        return np.asarray(pose, float)  # no clearly better place: the prediction stands
    return xyyaw_of(pose2(pose).compose(pose2(offset)))  # the offset is in the robot's frame


def _distinct_best(
    grid: NDArray[np.float64], costs: NDArray[np.float64], apart: NDArray[np.float64], n: int
) -> list[NDArray[np.float64]]:
    """The ``n`` cheapest rows of ``grid`` (K, 3) none of which lies within ``apart`` (3,) of
    a cheaper one on every axis (the best of each basin, not one basin's neighbours)."""
    out: list[NDArray[np.float64]] = []
    for k in np.argsort(costs):
        if all(np.any(np.abs(grid[k] - kept) > apart) for kept in out):
            out.append(grid[k])
            if len(out) == n:
                break
    return out


def _search_pairs(
    pose: NDArray[np.float64],
    spans: NDArray[np.float64],
    points: NDArray[np.float64],
    bearings: NDArray[np.float64],
    sigmas: NDArray[np.float64],
    gates: NDArray[np.float64],
    rel: NDArray[np.float64],
    blur: tuple[float, float],
) -> tuple[tuple[NDArray[np.intp], NDArray[np.intp]], NDArray[np.float64]]:
    """(detection, point) index pairs ((P,), (P,)), sorted by detection, that can fit within
    their gate somewhere in the search box (offsets within ``spans`` (3,) of ``pose``), and
    their blurred sigmas (P,) rad: each detection's sigma and what ``blur`` (m, rad) turns
    its bearing to the point, summed in quadrature. The pairs left out cost the gate
    wherever the pose is, under either sigma: leaving them out changes no cost. A detection
    seen from ``pose * rel`` moves within (span_xy * sqrt 2 + |rel_xy| * span_yaw) of there,
    which turns a point d away by at most asin of that over d, and the yaw by span_yaw."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    sensor = np.stack([pose[0] + c * rel[:, 0] - s * rel[:, 1], pose[1] + s * rel[:, 0] + c * rel[:, 1]], axis=1)
    reach = math.hypot(spans[0], spans[1]) + np.hypot(rel[:, 0], rel[:, 1]) * spans[2]  # (N,)
    d = points[None, :, :] - sensor[:, None, :]  # (N, T, 2)
    distance = np.hypot(d[..., 0], d[..., 1])
    turn = np.where(
        distance > reach[:, None], np.arcsin(np.minimum(reach[:, None] / np.maximum(distance, 1e-9), 1.0)), np.pi
    )
    err = np.abs(wrap_angle_rad(np.arctan2(d[..., 1], d[..., 0]) - pose[2] - rel[:, 2:3] - bearings[:, None]))
    blurred = np.hypot(sigmas[:, None], blur[0] / np.maximum(distance, 0.3) + blur[1])  # (N, T)
    fits = err - turn - spans[2] <= np.sqrt(gates)[:, None] * blurred
    detection, point = np.nonzero(fits)  # row-major: sorted by detection
    return (detection, point), blurred[detection, point]


def _grid_costs(
    pose: NDArray[np.float64],
    offsets: NDArray[np.float64],
    points: NDArray[np.float64],
    bearings: NDArray[np.float64],
    gates: NDArray[np.float64],
    info: NDArray[np.float64],
    widths: GridWidths | None,
    rel: NDArray[np.float64],
    pairs: tuple[NDArray[np.intp], NDArray[np.intp]],
    pair_sigmas: NDArray[np.float64],
    chunk: int = 256,
) -> NDArray[np.float64]:
    """``correlative_pose``'s cost of each offset (K, 3) (x, y in the robot's frame at
    ``pose``, yaw): the detections' capped d2 to their best fitting point (bearing, and the
    width cue where ``widths`` has one) plus the offset's d2 under the inverse covariance
    ``info``; each detection seen from ``pose`` moved by the offset, then by its ``rel``
    (N, 3) row; only the (detection, point) ``pairs`` (``_search_pairs``) can fit, each with
    its bearing sigma ``pair_sigmas`` (P,) rad. A bearing's error is taken as its tangent
    (cross over dot of the ray and the point's direction; a point behind never fits): within
    a gate the two differ by under 0.3 %, and no trigonometry is left per offset and pair."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    out = np.einsum("ki,ij,kj->k", offsets, info, offsets)
    pi, pt = pairs
    paired = np.unique(pi)
    paired_gates = gates[paired][None, :]
    out += gates.sum() - paired_gates.sum()  # the detections nothing can fit
    if not len(pi):
        return out
    starts = np.searchsorted(pi, paired)
    px, py = points[pt, 0], points[pt, 1]
    rx, ry = rel[pi, 0], rel[pi, 1]
    ray = rel[pi, 2] + bearings[pi]  # the ray's direction in the robot's frame
    ray_c, ray_s = np.cos(ray), np.sin(ray)
    scale = 1.0 / pair_sigmas
    if widths is not None:
        log_widths, log_diameters, variances, narrow_cap, wide_cap = widths
        # log(width) - (log(diameter) - log(distance)); no width or no diameter: no cue
        offset_log = log_widths[pi] - log_diameters[pt]
        cue = np.isfinite(offset_log)
        offset_log = np.where(cue, offset_log, 0.0)
        inverse_variance = np.where(cue, 1.0 / variances[pt], 0.0)
    for start in range(0, len(offsets), chunk):
        o = offsets[start : start + chunk]
        x = (pose[0] + c * o[:, 0] - s * o[:, 1])[:, None]
        y = (pose[1] + s * o[:, 0] + c * o[:, 1])[:, None]
        yaw = pose[2] + o[:, 2][:, None]
        cy, sy = np.cos(yaw), np.sin(yaw)
        dx = px - (x + cy * rx - sy * ry)  # (K, P): from the sensor to the point
        dy = py - (y + sy * rx + cy * ry)
        wc, ws = cy * ray_c - sy * ray_s, sy * ray_c + cy * ray_s  # the ray in the world
        along = dx * wc + dy * ws
        d2 = np.where(along > 0, ((dy * wc - dx * ws) / np.where(along > 0, along, 1.0) * scale) ** 2, np.inf)
        if widths is not None:
            log_distance = 0.5 * np.log(np.maximum(dx * dx + dy * dy, 0.09))
            d2 += width_d2(offset_log + log_distance, inverse_variance, narrow_cap, wide_cap)
        best = np.minimum.reduceat(d2, starts, axis=1)  # (K, detections with a pair)
        out[start : start + chunk] += np.minimum(best, paired_gates).sum(axis=1)
    return out


def _residual(m: Measurement, pose: NDArray[np.float64], point: NDArray[np.float64], point_cov: NDArray[np.float64]):
    """``m``'s residual to a known point seen from ``pose`` (bearing rad, and range m where it
    has one), its Jacobian with respect to the pose's tangent and its covariance (the point's
    and the detection's noise)."""
    z, h_pose, h_lm = predict(pose, point)
    n = 1 if m.range_m is None else 2
    r = np.array([float(wrap_angle_rad(m.bearing_rad - z[0])), (m.range_m or z[1]) - z[1]])
    s = h_lm @ point_cov @ h_lm.T + _noise(m)
    return r[:n], h_pose[:n], s[:n, :n]


def _within_sigmas(m: Measurement, pose, point, point_cov, sigmas: float) -> bool:
    """Whether each component of ``m``'s residual to ``point`` is within ``sigmas``."""
    r, _h, s = _residual(m, pose, point, point_cov)
    return bool(np.all(np.abs(r) <= sigmas * np.sqrt(np.diag(s))))


def fit_pose(
    pose: NDArray[np.float64],
    cov: NDArray[np.float64],
    matches: list[tuple[Measurement, NDArray, NDArray, gtsam.Pose2]],
    start: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The pose (x, y, yaw) and its (3, 3) tangent covariance that best fit the prediction
    ``pose`` / ``cov`` and the detections of known points ``matches`` (detection, point
    (2,), its (2, 2) covariance, where it was seen from relative to the pose): Gauss-Newton
    from ``start`` (None: ``pose``) with Huber weights (k = 1.345), then once more without
    the detections left beyond 3 sigma."""
    prior = pose2(pose)
    origin = prior if start is None else pose2(start)
    prior_offset = prior.localCoordinates(origin)  # the start in the prediction's tangent
    prior_info = np.linalg.inv(cov)
    # a detection seen from pose * rel moves with the pose's tangent through rel's adjoint
    kept = [(m, p, c, rel, rel.inverse().AdjointMap()) for m, p, c, rel in matches]
    for _round in range(2):
        delta = np.zeros(3)
        for _iteration in range(5):
            at = origin.retract(delta)
            info, grad = prior_info.copy(), -prior_info @ (prior_offset + delta)
            for m, point, point_cov, rel, adjoint in kept:
                r, h, s = _residual(m, xyyaw_of(at.compose(rel)), point, point_cov)
                h = h @ adjoint
                sd = np.sqrt(np.diag(s))
                w = np.minimum(1.0, 1.345 / np.maximum(np.abs(r) / sd, 1e-12))  # Huber
                s_inv = np.linalg.inv(s) * np.sqrt(np.outer(w, w))
                info += h.T @ s_inv @ h
                grad += h.T @ s_inv @ r
            delta = delta + np.linalg.solve(info, grad)
        at = origin.retract(delta)
        inliers = [k for k in kept if _within_sigmas(k[0], xyyaw_of(at.compose(k[3])), k[1], k[2], 3.0)]
        if len(inliers) == len(kept):
            break
        kept = inliers
    return xyyaw_of(at), np.linalg.inv(info)


class AssociatingSlam:
    """A :class:`LandmarkSlam` fed with detections that carry no trunk ids.

    Per keyframe: ``add_odometry``, then ``observe`` (that keyframe's detections), then
    ``update``; at the end ``finish`` and ``estimate``. ``associations`` maps every detection
    index to its trunk id, or None when it was rejected or its track never became a trunk.
    """

    def __init__(self, slam: LandmarkSlam, settings: AssociationSettings = AssociationSettings()) -> None:
        self.slam = slam
        self.settings = settings
        self.diagnostics = AssociationDiagnostics()
        self.associations: dict[int, int | None] = {}
        self._objects: list[_Object] = []
        self._dormant: list[_Object] = []  # short ranged tracks that timed out
        self._trunks: dict[int, _Object] = {}
        self._keyframe = 0
        self._odo_since_update: list[tuple[gtsam.Pose2, NDArray[np.float64]]] = []
        self._pose_cache: dict[int, NDArray[np.float64]] = {}
        self._landmark_cache: dict[int, NDArray[np.float64]] = {}
        self._next_trunk_id = 0
        # a prior map (add_prior_map): ids (P,), points (P, 2) m, covariances (P, 2, 2) m^2,
        # and which of them are in the graph yet
        self._prior_ids = np.zeros(0, np.int64)
        self._prior_xy = np.zeros((0, 2))
        self._prior_cov = np.zeros((0, 2, 2))
        self._prior_diameter = np.zeros(0)
        self._prior_active = np.zeros(0, bool)
        self._prior_index: dict[int, int] = {}
        self._prior_move_m = np.zeros(0)  # per trunk: how far the graph may move it (_prior_near)
        self._prior_new_trunks = True
        # the latest keyframes' (keyframe, pose id, detections) for the correlative search when lost
        self._search_window: deque[tuple[int, int, list[Measurement]]] = deque(maxlen=settings.prior_search_keyframes)
        self._failed_searches = 0  # in a row
        self._next_search = 0  # the keyframe the next search may be at
        self._pose_hint: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None  # observe's
        # a start known only roughly (prior_wait_*): over once a detection is assigned to the
        # prior map or the wait runs out; till then the waited keyframes' (pose id, detections)
        # and each pose's (previous pose id, odometry increment, its (3, 3) covariance)
        self._wait_over = True
        self._start_cov = np.zeros((3, 3))  # the first pose's prior (add_first_pose)
        self._waited: list[tuple[int, list[Measurement]]] = []
        self._wait_odometry: dict[int, tuple[int, gtsam.Pose2, NDArray[np.float64]]] = {}

    @property
    def has_prior_map(self) -> bool:
        return len(self._prior_ids) > 0

    def add_prior_map(
        self,
        ids: NDArray[np.int64],
        xy_m: NDArray[np.float64],
        covariances_m2: NDArray[np.float64],
        diameters_m: NDArray[np.float64] | None = None,
        new_trunks: bool = False,
    ) -> None:
        """Trunks known before the run, ids (P,), points (P, 2) m in the map frame, covariances
        (P, 2, 2) m^2: each enters the graph with its prior when the robot comes within
        ``max_range_m + prior_activation_margin_m``; detections and tracks are tested against
        them (re-observation, whatever ``single_reobservation`` / ``track_reobservation`` say).
        Their diameters (P,) m (NaN: unknown) make the width cue's prediction. A track that
        fits none of them becomes a new trunk only with ``new_trunks`` (ids above the map's;
        else it is dropped, counted as "not_in_map"). Call once, before the first update."""
        if self.has_prior_map or self._trunks:
            raise SlamError("add_prior_map: once, before any trunk is mapped")
        ids = np.asarray(ids, np.int64)
        self._prior_ids = ids
        self._prior_xy = np.asarray(xy_m, np.float64).reshape(-1, 2)
        self._prior_cov = np.asarray(covariances_m2, np.float64).reshape(-1, 2, 2)
        self._prior_diameter = np.full(len(ids), np.nan) if diameters_m is None else np.asarray(diameters_m, float)
        self._prior_active = np.zeros(len(ids), bool)
        self._prior_index = {int(t): k for k, t in enumerate(ids)}
        self._prior_move_m = _PRIOR_MOVE_M + _PRIOR_MOVE_SIGMAS * np.sqrt(np.linalg.eigvalsh(self._prior_cov)[:, -1])
        self._prior_new_trunks = new_trunks
        self._wait_over = self.settings.prior_wait_sigma_m is None or self.settings.prior_wait_keyframes == 0
        self._next_trunk_id = int(ids.max()) + 1 if len(ids) else 0

    def _activate_prior_near(self, pose: NDArray[np.float64]) -> None:
        """The prior map's trunks within reach of ``pose`` into the graph."""
        if not self.has_prior_map:
            return
        # a metre more than candidates reach (_candidates): in the graph before they are tested
        reach = self.settings.max_range_m + self.settings.prior_activation_margin_m + 1.0
        near = ~self._prior_active & (np.hypot(*(self._prior_xy - pose[:2]).T) <= reach)
        for k in np.flatnonzero(near):
            self._activate_prior(int(k))

    def _activate_prior(self, k: int) -> None:
        """The prior map's ``k``-th trunk into the graph: a mapped trunk not seen yet."""
        trunk_id = int(self._prior_ids[k])
        self.slam.add_prior_landmark(trunk_id, self._prior_xy[k], self._prior_cov[k])
        self._prior_active[k] = True
        obj = _Object(last_keyframe=-(10**9), trunk_id=trunk_id)  # never "recent" until seen
        self._objects.append(obj)
        self._trunks[trunk_id] = obj
        self.diagnostics.prior_trunks_activated += 1

    # ---- the LandmarkSlam side ---------------------------------------------------------------
    def add_first_pose(self, pose_id: int, pose_xyyaw=(0.0, 0.0, 0.0), covariance=None) -> None:
        self.slam.add_first_pose(pose_id, pose_xyyaw, covariance)
        sigmas = np.asarray(self.slam.settings.first_pose_sigmas, float)
        self._start_cov = np.diag(sigmas**2) if covariance is None else np.asarray(covariance, float)

    def add_odometry(self, pose_id: int, increment_xyyaw, covariance) -> None:
        previous = None if self._wait_over else self.slam.latest_pose_id
        self.slam.add_odometry(pose_id, increment_xyyaw, covariance)
        increment = (pose2(increment_xyyaw), np.asarray(covariance, float))
        self._odo_since_update.append(increment)
        if previous is not None:
            self._wait_odometry[pose_id] = (previous, *increment)

    def update(self) -> None:
        self._activate_prior_near(self.slam.latest_pose_xyyaw)
        self.slam.update()
        self._pose_cache.clear()
        self._landmark_cache.clear()
        self._keyframe += 1
        self._odo_since_update.clear()
        self._drop_stale_tracks()
        if not self._wait_over and self._keyframe >= self.settings.prior_wait_keyframes:
            self._end_wait()  # never fixed on the map in time: what waited is dropped

    def estimate(self, polish: bool = True):
        return self.slam.estimate(polish)

    def finish(self) -> None:
        """Drop the tracks that never became trunks (call before reading ``associations``)."""
        self._end_wait()
        for obj in [o for o in self._objects if o.trunk_id is None]:
            self._drop(obj)
        for obj in list(self._dormant):
            self._objects.append(obj)
            self._drop(obj)
        self._dormant.clear()

    def add_known(self, m: Measurement, trunk_id: int) -> None:
        """A detection of the latest pose whose trunk is known (no association); a prior map's
        trunk enters the graph first if it has not."""
        k = self._prior_index.get(trunk_id)
        if k is not None and not self._prior_active[k]:
            self._activate_prior(k)
        self.slam.add_observation(trunk_id, m.bearing_rad, m.sigma_rad, m.range_m, m.range_sigma_m)
        self.associations[m.index] = trunk_id

    # ---- one keyframe ------------------------------------------------------------------------
    def observe(
        self,
        measurements: list[Measurement],
        pose_hint: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
    ) -> None:
        """Associate the detections of the latest pose: continue recent objects, start tracks,
        promote or merge tracks that have enough sightings. ``pose_hint``: the latest pose
        (x, y, yaw) and its (3, 3) covariance in its tangent, from elsewhere (a particle filter
        against the prior map, ``slam.particle_filter``): where ``pose_hint_min_gain`` more detections fit a
        prior map's trunks unambiguously from it than from the graph's prediction, or, the two apart
        beyond ``pose_hint_disagreement_probability``, where they fit the map better from it,
        they are assigned from it (the graph's estimate, once lost, does not come back by itself).
        From a start known only roughly, while both are too uncertain, the detections wait
        (``prior_wait_sigma_m``) and are assigned once a later keyframe's pose is fixed."""
        self._pose_hint = pose_hint
        if not measurements or self._waits(measurements):
            return
        pose_id = self.slam.latest_pose_id
        pose = self.slam.latest_pose_xyyaw
        # a prior map's trunks are re-observed only (below: the pose's joint marginal with them)
        recent = [
            o
            for o in self._objects
            if self._keyframe - o.last_keyframe <= self._active_for(o) and o.trunk_id not in self._prior_index
        ]
        predictors = [self._predictor(o) for o in recent]
        widths: list[tuple[float, float] | None] = [None] * len(recent)  # no width among the detections: no cue
        if any(m.width_rad is not None for m in measurements):
            widths = [self._width_prediction(o, p, pose) for o, p in zip(recent, predictors, strict=True)]
        continued: set[int] = set()
        touched: list[_Object] = []
        # a prior map's trunks first: the map is what the run is localized against
        if self.has_prior_map:
            self._reobserve_rest(measurements, continued, touched, pose_id, pose)
        # objects that predict a point first (mapped trunks, tracks that triangulate or have a
        # range), then bearing-only tracks of one ray: a lone ray fits too much to compete
        for tier in (
            [j for j, p in enumerate(predictors) if p is not None],
            [j for j, p in enumerate(predictors) if p is None],
        ):
            rows = [i for i in range(len(measurements)) if i not in continued]
            if not tier or not rows:
                continue
            detections = _Detections([measurements[i] for i in rows], self._local_cov, self.settings.gate_probability)
            cost = np.full((len(rows), len(tier)), _NO_MATCH)
            for c, j in enumerate(tier):
                cost[:, c] = self._continuity_costs(recent[j], predictors[j], pose, detections, widths[j])
            for r, c in assign(cost, _NO_MATCH):
                i, obj = rows[r], recent[tier[c]]
                continued.add(i)
                self._attach(obj, pose_id, measurements[i])
                touched.append(obj)
                self.diagnostics.continued += 1
        if not self.has_prior_map and self.settings.single_reobservation:
            self._reobserve_rest(measurements, continued, touched, pose_id, pose)
        for i, m in enumerate(measurements):
            if i not in continued:
                obj = _Object()
                self._objects.append(obj)
                self._attach(obj, pose_id, m)
                touched.append(obj)
                self.diagnostics.new_tracks += 1
        seen_now = {o.trunk_id for o in touched if o.trunk_id is not None}
        for obj in list(touched):
            if obj.trunk_id is None and len(obj.sightings) >= self.settings.min_sightings:
                self._resolve_track(obj, pose, seen_now)

    def _reobserve_rest(
        self,
        measurements: list[Measurement],
        continued: set[int],
        touched: list[_Object],
        pose_id: int,
        pose: NDArray[np.float64],
    ) -> None:
        """The detections not ``continued`` that re-observe a mapped trunk (``_reobserve``)
        attached to it; ``continued`` and ``touched`` updated."""
        rest = [i for i in range(len(measurements)) if i not in continued]
        if not rest:
            return
        seen_now = {o.trunk_id for o in touched if o.trunk_id is not None}
        for i, trunk_id in self._reobserve([measurements[i] for i in rest], pose, seen_now):
            continued.add(rest[i])
            obj = self._trunks[trunk_id]
            self._attach(obj, pose_id, measurements[rest[i]])
            touched.append(obj)
            self.diagnostics.reobserved += 1

    def _active_for(self, obj: _Object) -> int:
        """How many keyframes an unseen object stays a candidate for continuity: a lone ray
        only ``single_ray_active_keyframes`` (it fits too much to wait for)."""
        if obj.trunk_id is None and len(obj.sightings) == 1 and obj.sightings[0][1].range_m is None:
            return self.settings.single_ray_active_keyframes
        return self.settings.active_keyframes

    def _attach(self, obj: _Object, pose_id: int, m: Measurement) -> None:
        obj.sightings.append((pose_id, m))
        obj.last_keyframe = self._keyframe
        if obj.trunk_id is not None:
            self.add_known(m, obj.trunk_id)

    # ---- continuity --------------------------------------------------------------------------
    def _local_cov(self, m: Measurement) -> NDArray[np.float64]:
        """The sensor's noise (continuity gates): the settings' sigmas where given."""
        return _noise(m, self._local_bearing_sigma(m), self.settings.local_range_sigma_m)

    def _local_bearing_sigma(self, m: Measurement) -> float:
        """``_local_cov``'s bearing sigma (rad), the settings' where given, without building the
        matrix (tracks' rays ask for it every keyframe)."""
        sigma = self.settings.local_bearing_sigma_rad
        return m.sigma_rad if sigma is None else sigma

    def _predictor(self, obj: _Object) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """What ``obj`` predicts from, computed once per keyframe: (point, its (2, 2)
        covariance), or None for a bearing-only track whose rays do not meet yet. With ranged
        sightings among its latest ``ray_window``: their world points fused (information-weighted
        mean; a detector gives ranges only sometimes), else its rays' point."""
        ranged = [(p, m) for p, m in obj.sightings[-self.settings.ray_window :] if m.range_m is not None]
        if not ranged:
            return self._bearing_only_point(obj)
        if not self.settings.fuse_ranged_sightings:
            ranged = ranged[-1:]
        # an older sighting's point drifts against the latest's as a random walk over the poses
        # between (pose ids count keyframes)
        latest = obj.sightings[-1][0]
        drift = self.settings.local_drift_m_per_keyframe
        points = self._world_points(ranged, self._local_cov)
        return fuse_points(
            [(x, c + drift**2 * (latest - p) * np.eye(2)) for (p, _m), (x, c) in zip(ranged, points, strict=True)]
        )

    def _continuity_costs(
        self,
        obj: _Object,
        predictor,
        pose: NDArray[np.float64],
        detections: _Detections,
        width: tuple[float, float] | None = None,
    ) -> NDArray[np.float64]:
        """(D,) each detection's squared Mahalanobis distance to what ``obj`` predicts
        (``_predictor``), plus the width cue's capped term when ``width``
        (``_width_prediction``) and the detection have one; no-match beyond the detection's gate.
        What depends on ``obj`` alone is computed once, the same to the bit as per pair."""
        out = np.full(len(detections.items), _NO_MATCH)
        if predictor is None:
            d2s = self._ray_costs(obj, pose, detections)
        else:
            gap = self._keyframe - obj.last_keyframe + 1
            drift = (self.settings.local_drift_m_per_keyframe * gap) ** 2 * np.eye(2)
            point, cov = predictor
            z, _h_pose, h_lm = predict(pose, point)
            s_state = h_lm @ (cov + drift) @ h_lm.T
            d2s = [mahalanobis2(m, z, s_state, r) for m, r in zip(detections.items, detections.local_covs, strict=True)]
        log_width, variance = (math.nan, math.nan) if width is None else width
        for k, (d2, m, gate) in enumerate(zip(d2s, detections.items, detections.gates, strict=True)):
            if width is not None and m.width_rad is not None and d2 < _NO_MATCH:
                d2 = d2 + min((detections.log_widths[k] - log_width) ** 2 / variance, self.settings.width_cost_cap)
            if d2 < gate:
                out[k] = d2
        return out

    def _width_prediction(self, obj: _Object, predictor, pose: NDArray[np.float64]) -> tuple[float, float] | None:
        """The log apparent width (rad) ``obj`` predicts at ``pose`` and its variance, from the
        widths of its latest ``width_window`` sightings, each scaled by its distance to the
        object's point over the current distance (no point: the distance taken as unchanged);
        None when the cue is off or no such sighting has a width. Distances under 0.3 m count
        as 0.3 m (a trunk that near fills the view)."""
        sigma = self.settings.width_log_sigma
        if sigma is None:
            return None
        latest = [(p, s.width_rad) for p, s in obj.sightings[-self.settings.width_window :] if s.width_rad]
        if not latest:
            return None
        logs = np.log([w for _p, w in latest])
        if predictor is not None:
            point = predictor[0]
            then = np.array([math.hypot(*(point - self._pose(p)[:2])) for p, _w in latest])
            now = math.hypot(*(point - pose[:2]))
            logs = logs + np.log(np.maximum(then, 0.3) / max(now, 0.3))
        return float(np.mean(logs)), sigma**2 * (1.0 + 1.0 / len(latest))

    def _pose(self, pose_id: int) -> NDArray[np.float64]:
        """A pose's current estimate, cached until the next update."""
        cached = self._pose_cache.get(pose_id)
        if cached is None:
            cached = self._pose_cache[pose_id] = self.slam.pose_xyyaw(pose_id)
        return cached

    def _world_points(self, ranged: list[tuple[int, Measurement]], noise=_noise) -> list[tuple[NDArray, NDArray]]:
        """Ranged sightings (pose id, detection) as world points with their (2, 2) covariances,
        from the current pose estimates and ``noise(m)`` (the detection's own, by default)."""
        return [world_point(self._pose(p), m, noise(m)) for p, m in ranged]

    def _bearing_only_point(self, obj: _Object) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """A point for a bearing-only object and its (2, 2) covariance from its rays (weak
        along them when the parallax is small): its estimate if mapped, else the rays'
        intersection (at least two rays, 1 degree of parallax, in front of every ray)."""
        window = obj.sightings[-self.settings.ray_window :]
        poses = np.array([self._pose(p) for p, _m in window])
        bearings = np.array([m.bearing_rad for _p, m in window])
        sigmas = np.array([self._local_bearing_sigma(m) for _p, m in window])
        point: NDArray[np.float64] | None
        if obj.trunk_id is not None:
            point = self._landmark(obj.trunk_id)
        else:
            if len(poses) < 2 or parallax_rad(poses, bearings) < math.radians(1.0):
                return None
            point = triangulate(poses, bearings)
            if point is None or not in_front_of_all(point, poses, bearings):
                return None
        angles = poses[:, 2] + bearings
        normals = np.column_stack([-np.sin(angles), np.cos(angles)])
        dist = np.maximum(np.hypot(*(point[None, :] - poses[:, :2]).T), 0.1)
        info = (normals / (dist * sigmas)[:, None]).T @ (normals / (dist * sigmas)[:, None])
        info += np.eye(2) / self.settings.max_range_m**2  # bounded along the rays
        return point, np.linalg.inv(info)

    def _ray_costs(self, obj: _Object, pose: NDArray[np.float64], detections: _Detections) -> list[float]:
        """A bearing-only track without a point, per detection: the change of the ray's
        direction in the map, in sigmas, squared (the smallest change continues a track). Rays
        that clearly diverge (they meet behind a camera or beyond ``max_range_m``, with more
        parallax than the noise explains) do not match; beyond its gate a detection's is not
        looked at further (it cannot match either way)."""
        last_pose_id, last = obj.sightings[-1]
        origin = self._pose(last_pose_id)
        depth = self._ray_depth(origin, last, pose)
        predicted, spread = (origin[2] + last.bearing_rad - pose[2], 0.0) if depth is None else depth
        last_sigma = self._local_bearing_sigma(last)
        last_variance = last_sigma * last_sigma
        out = []
        for m, local, gate in zip(detections.items, detections.local_covs, detections.gates, strict=True):
            change = float(wrap_angle_rad(predicted - m.bearing_rad))
            sigma = math.hypot(math.sqrt(local[0, 0] + last_variance), spread)
            d2 = (change / sigma) ** 2
            if abs(change) > 3.0 * sigma and d2 < gate and self._rays_diverge(origin, last, pose, m):
                d2 = _NO_MATCH
            out.append(d2)
        return out

    def _rays_diverge(
        self, origin: NDArray[np.float64], last: Measurement, pose: NDArray[np.float64], m: Measurement
    ) -> bool:
        """Whether ``last``'s ray from ``origin`` and ``m``'s from ``pose`` meet nowhere a trunk
        could be: behind either camera, or beyond ``max_range_m`` from ``pose``."""
        poses = np.array([origin, pose])
        bearings = np.array([last.bearing_rad, m.bearing_rad])
        point = triangulate(poses, bearings)
        if point is None or not in_front_of_all(point, poses, bearings):
            return True
        return math.hypot(point[0] - pose[0], point[1] - pose[1]) > self.settings.max_range_m

    def _ray_depth(
        self, origin: NDArray[np.float64], last: Measurement, pose: NDArray[np.float64]
    ) -> tuple[float, float] | None:
        """The bearing (rad) at ``pose`` of the point on ``last``'s ray (seen from ``origin``) at
        the depth its width gives (``ray_depth_diameter_m``), and that bearing's spread (rad)
        over the depth's log sigma; None without a width or the setting."""
        diameter = self.settings.ray_depth_diameter_m
        if diameter is None or not last.width_rad:
            return None
        direction = origin[2] + last.bearing_rad
        unit = np.array([math.cos(direction), math.sin(direction)])

        def bearing_at(depth_m: float) -> float:
            d = origin[:2] + depth_m * unit - pose[:2]
            return math.atan2(d[1], d[0]) - pose[2]

        depth = diameter / last.width_rad
        spread = self.settings.ray_depth_log_sigma
        near, far = bearing_at(depth * math.exp(-spread)), bearing_at(depth * math.exp(spread))
        return bearing_at(depth), 0.5 * abs(float(wrap_angle_rad(near - far)))

    def _gated(self, cost: NDArray[np.float64], measurements: list[Measurement], probability: float) -> NDArray:
        """``cost`` with the entries outside their detection's gate set to no-match."""
        gates = np.array([gate_chi2(probability, 2 if m.range_m is not None else 1) for m in measurements])
        return np.where(cost < gates[:, None], cost, _NO_MATCH)

    # ---- re-observation and new trunks -------------------------------------------------------
    def _resolve_track(self, track: _Object, pose: NDArray[np.float64], seen_now: set[int]) -> None:
        """A track with enough sightings: merge it into the one mapped trunk it re-observes,
        reject it when several fit, else make it a new trunk. A bearing-only track waits until
        it triangulates. Candidates are the trunks within range of ``pose``."""
        xy = self._track_point(track)
        if xy is None:
            return
        candidates = self._candidates(pose, seen_now) if self.settings.track_reobservation else []
        d2 = self._reobservation_costs(track, pose, candidates)
        best = self._unique_fit(d2)
        if best is not None:
            self._merge(track, self._trunks[candidates[best]])
            self.diagnostics.loop_closures += 1
        elif any(d < _NO_MATCH for d in d2):
            self.diagnostics.ambiguous_tracks += 1
            self._drop(track, count=False, reason="ambiguous")
        elif not self.has_prior_map or self._prior_new_trunks:
            self._promote(track, xy)
        else:
            self._drop(track, reason="not_in_map")

    def _reobserve(self, measurements: list[Measurement], pose, seen_now: set[int]) -> list[tuple[int, int]]:
        """(detection index, trunk id) of detections that re-observe a mapped trunk not seen in
        this keyframe: Hungarian over the joint-marginal d2 within the gate, and only where no
        second trunk comes within ``ambiguity_margin`` of the chosen one."""
        if self.has_prior_map:
            return self._reobserve_prior(measurements, pose, seen_now)
        trunks = self._candidates(pose, seen_now)
        base = self.slam.last_optimised_pose_id
        if not trunks or base is None:
            return []
        joint = self._joint([base], trunks)
        cost = np.stack([self._joint_costs(m, pose, trunks, joint) for m in measurements])
        gated = self._gated(cost, measurements, self.settings.gate_probability)
        out = []
        for i, j in assign(gated, _NO_MATCH):
            others = np.delete(cost[i], j)
            if len(others) and others.min() < cost[i, j] + self.settings.ambiguity_margin:
                continue  # left to a track: several sightings decide
            out.append((i, trunks[j]))
        return out

    def _reobserve_prior(self, measurements: list[Measurement], pose, seen_now: set[int]) -> list[tuple[int, int]]:
        """(detection index, trunk id) of detections that re-observe a prior map's trunk, in two
        rounds: those that fit one trunk unambiguously (``assign_with_margins``: by at least
        ``prior_ambiguity_margin``) from the odometry's prediction of the pose fix the pose
        (``fit_pose``), and from that far tighter pose every detection is assigned again (by
        ``prior_fitted_ambiguity_margin``). Too few: the pose is searched for
        (``_search_pose``). The trunks are taken at their estimates with the map's covariance
        (their correlation with the pose left out)."""
        self._search_window.append((self._keyframe, self.slam.latest_pose_id, measurements))
        trunks = self._candidates(pose, seen_now, prior_only=True)
        cov = self._predicted_cov()
        if not trunks or cov is None:
            return []
        arrays = points, point_covs, width_model = self._prior_arrays(trunks)  # once per keyframe
        gates_of = self._prior_gates
        margin = self.settings.prior_ambiguity_margin

        def unambiguous(ms: list[Measurement], at_pose, at_cov, by: float = margin) -> list[tuple[int, int]]:
            return self._prior_fits(ms, at_pose, at_cov, arrays, by)

        gates = gates_of(measurements)

        def misfit(at: NDArray[np.float64]) -> float:
            return self._misfit(measurements, at, arrays, gates)

        first = unambiguous(measurements, pose, cov)
        if self._pose_hint is not None:
            hint, hint_cov = self._pose_hint
            if not self._wait_over and self._too_uncertain(cov):
                # a start known only roughly, the filter narrowed and the graph not (_waits): the
                # graph's wide prediction aliases along the rows, the hint's does far less
                take, hinted = True, unambiguous(measurements, hint, hint_cov)
            elif self._apart(pose, cov, hint, hint_cov):
                # the graph, lost, claims centimetres where it is off by decimetres, and its
                # wrong fits can be as many as the hint's right ones: the better fit decides
                self.diagnostics.pose_hints_apart += 1
                take = misfit(hint) < misfit(pose)
                hinted = unambiguous(measurements, hint, hint_cov) if take else first
            else:
                need = len(first) + self.settings.pose_hint_min_gain
                hinted = unambiguous(measurements, hint, hint_cov) if need <= len(measurements) else first
                take = len(hinted) >= need
            if take:
                (pose, cov), first = self._pose_hint, hinted
                self.diagnostics.pose_hints_taken += 1
        if len(first) >= _MIN_POSE_FIT:
            matches = [(measurements[i], points[j], point_covs[j], _IDENTITY) for i, j in first]
            pose, cov = fit_pose(pose, cov, matches)
        elif self._keyframe < self._next_search:
            return []  # lost, and searched in vain lately: the next search sees these detections too
        else:  # lost: search the pose's uncertainty for where the latest keyframes' detections fit
            found = self._search_pose(pose, cov, points, point_covs, gates_of, unambiguous, width_model)
            self.diagnostics.pose_searches += 1
            if found is None:
                # back off while it stays lost: every keyframe's detections still take part in a search
                self._failed_searches += 1
                self._next_search = self._keyframe + min(self._failed_searches, self.settings.prior_search_keyframes)
                return []
            self._failed_searches = 0
            self.diagnostics.pose_searches_fitted += 1
            pose, cov = found
        out = [(i, trunks[j]) for i, j in unambiguous(measurements, pose, cov, self._fitted_margin())]
        if out and not self._wait_over:
            self._backfill(pose, cov)
        return out

    def _fitted_margin(self) -> float:
        """The ambiguity margin of the assignment from a fixed pose (d2)."""
        fitted = self.settings.prior_fitted_ambiguity_margin
        return self.settings.prior_ambiguity_margin if fitted is None else fitted

    def _predicted_cov(self) -> NDArray[np.float64] | None:
        """The latest pose's (3, 3) covariance in its tangent: the last optimised pose's
        marginal carried along the odometry since (None before the first update)."""
        base = self.slam.last_optimised_pose_id
        if base is None:
            return None
        jac, q_acc = self._pose_chain()
        return jac @ self.slam.isam.marginalCovariance(pose_key(base)) @ jac.T + q_acc

    def _prior_arrays(self, trunks: list[int]) -> _PriorArrays:
        """The prior map's candidate ``trunks`` as the assignment takes them: (T, 2) their
        current estimates, (T, 2, 2) the map's covariances, and ``_width_model``'s."""
        points = np.array([self._landmark(t) for t in trunks])
        point_covs = np.array([self._prior_cov[self._prior_index[t]] for t in trunks])
        return points, point_covs, self._width_model(trunks)

    def _prior_gates(self, measurements: list[Measurement]) -> NDArray[np.float64]:
        """(N,) each detection's chi-square gate (2 dof with a range, 1 without)."""
        p = self.settings.gate_probability
        return np.array([gate_chi2(p, 2 if m.range_m is not None else 1) for m in measurements])

    def _prior_fits(
        self,
        measurements: list[Measurement],
        pose: NDArray[np.float64],
        cov: NDArray[np.float64],
        arrays: _PriorArrays,
        margin: float,
    ) -> list[tuple[int, int]]:
        """(detection index, point index) of the detections that fit one of the prior map's
        trunks (``arrays``: ``_prior_arrays``') from ``pose`` (x, y, yaw) with its (3, 3) ``cov``
        unambiguously: the best assignment with such a detection on another trunk costs
        ``margin`` (d2) more (``assign_with_margins``)."""
        costs = self._prior_costs(measurements, pose, cov, arrays)
        return [(i, j) for i, j, gap in assign_with_margins(costs, self._prior_gates(measurements)) if gap >= margin]

    def _prior_costs(
        self, measurements: list[Measurement], pose: NDArray[np.float64], cov: NDArray[np.float64], arrays: _PriorArrays
    ) -> NDArray[np.float64]:
        """(N, T) each detection's d2 to each of the prior map's trunks (``arrays``:
        ``_prior_arrays``') from ``pose`` (x, y, yaw) with its (3, 3) ``cov``: bearing (and
        range), plus the width cue's."""
        points, point_covs, width_model = arrays
        costs = predicted_d2(measurements, pose, cov, points, point_covs)
        return costs + self._width_costs(measurements, pose, points, width_model)

    # ---- a start known only roughly ----------------------------------------------------------
    def _waits(self, measurements: list[Measurement]) -> bool:
        """Whether this keyframe's detections wait for the pose (kept for ``_backfill``): the
        wait not over (``prior_wait_*``), and both the pose hint and the graph's prediction (before
        the first update, the start's prior) too uncertain (``_too_uncertain``)."""
        if self._wait_over or self._pose_hint is None or not self._too_uncertain(self._pose_hint[1]):
            return False
        cov = self._predicted_cov()
        if not self._too_uncertain(self._start_cov if cov is None else cov):
            return False
        pose_id = self.slam.latest_pose_id
        self._waited.append((pose_id, measurements))
        self._search_window.append((self._keyframe, pose_id, measurements))
        self.diagnostics.prior_waits += 1
        return True

    def _too_uncertain(self, cov: NDArray[np.float64]) -> bool:
        """Whether a pose's (3, 3) covariance is wider than ``prior_wait_sigma_m`` (the larger
        sigma of its x-y) or ``prior_wait_sigma_deg``."""
        s = self.settings
        assert s.prior_wait_sigma_m is not None  # else the wait is over from the start
        xy_sigma = math.sqrt(float(np.linalg.eigvalsh(cov[:2, :2])[-1]))
        return xy_sigma > s.prior_wait_sigma_m or math.sqrt(float(cov[2, 2])) > math.radians(s.prior_wait_sigma_deg)

    def _backfill(self, pose: NDArray[np.float64], cov: NDArray[np.float64]) -> None:
        """The waited keyframes' detections assigned to the prior map backwards from the latest
        pose (x, y, yaw), just fixed on the map, with its (3, 3) covariance: each earlier pose
        is the later one moved back along the odometry between them (its covariance grown by
        the odometry's), then updated by its own keyframe's unambiguous fits
        (``_assign_waited``). Then the wait is over."""
        waited = dict(self._waited)
        at, at_cov = pose2(pose), cov
        pose_id = self.slam.latest_pose_id
        while waited and pose_id in self._wait_odometry:
            pose_id, increment, q = self._wait_odometry[pose_id]
            at, at_cov = moved_back(at, at_cov, increment, q)
            measurements = waited.pop(pose_id, None)
            if measurements:
                at, at_cov, assigned = self._assign_from(pose_id, measurements, at, at_cov)
                self.diagnostics.prior_backfilled += assigned
        self._end_wait()

    def walked_misfits(
        self,
        measurements: list[list[Measurement]],
        steps: list[tuple[NDArray[np.float64], NDArray[np.float64]]],
        pose: NDArray[np.float64],
        cov: NDArray[np.float64],
        backward: bool = False,
    ) -> NDArray[np.float64]:
        """(K,) how badly K keyframes' detections fit the prior map's trunks along a walk on the
        odometry from ``pose`` (x, y, yaw) with its (3, 3) ``cov``: each keyframe in turn (the
        last first when ``backward``) reached by its step (``steps[k]``, an increment (3,) and
        its (3, 3) covariance: forward the odometry into keyframe k, backward from keyframe k to
        the next), its pose fitted to the detections that fit one trunk unambiguously from there
        (``fit_pose``) before the next step, as ``_assign_from`` walks back; each detection's
        best d2 to a trunk within reach from the fitted pose (bearing, and width), capped at its
        gate, summed (0: every one on a trunk; ``_misfit``)."""
        out = np.zeros(len(measurements))
        at = pose2(pose)
        for k in reversed(range(len(measurements))) if backward else range(len(measurements)):
            increment, q = steps[k]
            at, cov = (moved_back if backward else moved_on)(at, cov, pose2(increment), q)
            fitted, cov, out[k] = self._fitted_misfit(measurements[k], xyyaw_of(at), cov)
            at = pose2(fitted)
        return out

    def _fitted_misfit(
        self, measurements: list[Measurement], pose: NDArray[np.float64], cov: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
        """``pose`` (3,) with its (3, 3) ``cov`` fitted to the detections that fit one of the prior
        map's trunks unambiguously from it (``_fitted_to_prior``), and ``_misfit`` from there."""
        gates = self._prior_gates(measurements)
        trunks = self._active_prior_within(pose)
        if not trunks:
            return pose, cov, float(gates.sum())
        pose, cov, _n, arrays = self._fitted_to_prior(measurements, pose, cov, trunks)
        return pose, cov, self._misfit(measurements, pose, arrays, gates)

    def _fitted_to_prior(
        self, measurements: list[Measurement], pose: NDArray[np.float64], cov: NDArray[np.float64], trunks: list[int]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], int, _PriorArrays]:
        """``pose`` (3,) and its (3, 3) ``cov`` fitted (``fit_pose``, the pose its prior) to the
        detections that fit one of the prior map's ``trunks`` unambiguously from it (by
        ``prior_ambiguity_margin``): the pose and covariance after, how many fitted, and the
        trunks' ``_prior_arrays``."""
        arrays = points, point_covs, _width_model = self._prior_arrays(trunks)
        first = self._prior_fits(measurements, pose, cov, arrays, self.settings.prior_ambiguity_margin)
        if first:
            matches = [(measurements[i], points[j], point_covs[j], _IDENTITY) for i, j in first]
            pose, cov = fit_pose(pose, cov, matches)
        return pose, cov, len(first), arrays

    def _misfit(
        self, measurements: list[Measurement], at: NDArray[np.float64], arrays: _PriorArrays, gates: NDArray[np.float64]
    ) -> float:
        """The detections' best d2 to one of the trunks (``arrays``: ``_prior_arrays``') from
        ``at`` taken as exact, each capped at its gate (``gates`` (N,)), summed: how well the
        keyframe fits the map from there."""
        costs = self._prior_costs(measurements, at, np.zeros((3, 3)), arrays)
        return float(np.minimum(costs.min(axis=1), gates).sum())

    def associate_again(
        self,
        keyframes: list[tuple[int, list[Measurement], NDArray[np.float64], NDArray[np.float64]]],
        latest: tuple[NDArray[np.float64], NDArray[np.float64]],
        loosened: dict[int, NDArray[np.float64]],
    ) -> tuple[int, int]:
        """Associate again the detections of earlier ``keyframes`` (pose id, its detections, the
        odometry from it to the next keyframe (3,) and its (3, 3) covariance; in order, the last
        one's next the latest pose), e.g. after a particle filter re-seeded where a slip had
        left the graph: their factors leave the graph, the odometry into each pose of
        ``loosened`` takes that (3, 3) covariance (the slip), the graph is solved afresh
        (``LandmarkSlam.revise``, each pose started at the latest one moved back along the
        odometry), and from the ``latest`` pose (x, y, yaw) with its (3, 3) covariance each
        keyframe in turn, latest first, is assigned to the prior map as a waited keyframe's
        (``_assign_from``: the pose moved back from the later one's fit). Tracks left without
        sightings are forgotten. How many observations left the graph, and how many detections
        were assigned again."""
        pose_ids = {pose_id for pose_id, *_ in keyframes}
        for obj in [*self._objects, *self._dormant]:
            obj.sightings = [(p, m) for p, m in obj.sightings if p not in pose_ids]
        self._objects = [o for o in self._objects if o.sightings or o.trunk_id is not None]
        self._dormant = [o for o in self._dormant if o.sightings]
        for m in (m for _p, ms, *_ in keyframes for m in ms):
            self.associations.pop(m.index, None)
        backs = walked_back(*latest, [(increment, q) for _p, _ms, increment, q in keyframes])[::-1]
        dropped = self.slam.revise(
            pose_ids, loosened, {k[0]: pose for k, (pose, _c) in zip(keyframes, backs, strict=True)}
        )
        self._pose_cache.clear()
        self._landmark_cache.clear()
        assigned = 0
        at, cov = pose2(latest[0]), latest[1]
        for pose_id, measurements, increment, q in reversed(keyframes):
            at, cov = moved_back(at, cov, pose2(increment), q)
            if measurements:
                at, cov, n = self._assign_from(pose_id, measurements, at, cov)
                assigned += n
            self.associations.update({m.index: None for m in measurements if m.index not in self.associations})
        d = self.diagnostics
        d.slip_keyframes += len(keyframes)
        d.slip_observations_dropped += dropped
        d.slip_reassociated += assigned
        return dropped, assigned

    def _active_prior_within(self, pose: NDArray[np.float64]) -> list[int]:
        """The prior map's trunks in the graph within reach of ``pose`` (``max_range_m`` plus
        ``prior_activation_margin_m``), after those within reach enter it."""
        self._activate_prior_near(pose)
        reach = self.settings.max_range_m + self.settings.prior_activation_margin_m
        return [
            t
            for t in self._prior_near(pose, reach)
            if self._prior_active[self._prior_index[t]] and math.hypot(*(self._landmark(t) - pose[:2])) <= reach
        ]

    def _assign_from(
        self, pose_id: int, measurements: list[Measurement], at: gtsam.Pose2, cov: NDArray[np.float64]
    ) -> tuple[gtsam.Pose2, NDArray[np.float64], int]:
        """An earlier keyframe's detections assigned to the prior map from its pose ``at`` with
        the (3, 3) ``cov`` (``_backfill``'s, ``associate_again``'s), as the latest keyframe's are:
        its unambiguous fits update the pose (``fit_pose``, the propagated pose its prior: even
        one or two, for the wheels may slip beyond the odometry's covariance), and from there
        every detection is assigned again (on the fitted margin where ``_MIN_POSE_FIT`` or more
        fitted); the pose and its covariance after, and how many were assigned."""
        pose = xyyaw_of(at)
        trunks = self._active_prior_within(pose)
        if not trunks:
            return at, cov, 0
        pose, cov, fitted, arrays = self._fitted_to_prior(measurements, pose, cov, trunks)
        margin = self._fitted_margin() if fitted >= _MIN_POSE_FIT else self.settings.prior_ambiguity_margin
        fits = self._prior_fits(measurements, pose, cov, arrays, margin)
        for i, j in fits:
            m, trunk = measurements[i], self._trunks[trunks[j]]
            assert trunk.trunk_id is not None
            self.slam.add_observations(
                trunk.trunk_id, [(pose_id, m.bearing_rad, m.sigma_rad, m.range_m, m.range_sigma_m)]
            )
            self.associations[m.index] = trunk.trunk_id
            trunk.sightings.append((pose_id, m))
            trunk.sightings.sort(key=lambda sighting: sighting[0])
        return pose2(pose), cov, len(fits)

    def _end_wait(self) -> None:
        """The wait over: the waited detections not assigned dropped (as "waited")."""
        left = [m for _pose_id, ms in self._waited for m in ms if self.associations.get(m.index) is None]
        for m in left:
            self.associations[m.index] = None
        if left:
            by_reason = self.diagnostics.dropped_detections_by_reason
            by_reason["waited"] = by_reason.get("waited", 0) + len(left)
            self.diagnostics.dropped_detections += len(left)
        self._wait_over = True
        self._waited.clear()
        self._wait_odometry.clear()

    def _apart(
        self,
        pose: NDArray[np.float64],
        cov: NDArray[np.float64],
        hint: NDArray[np.float64],
        hint_cov: NDArray[np.float64],
    ) -> bool:
        """Whether the graph's prediction (pose, (3, 3) cov) and the pose hint disagree beyond
        ``pose_hint_disagreement_probability`` (chi-square, 3 dof, their covariances summed:
        both in their pose's tangent, and the hint taken in the prediction's)."""
        probability = self.settings.pose_hint_disagreement_probability
        if probability is None:
            return False
        return poses_apart(pose, cov, hint, hint_cov, gate_chi2(probability, 3))

    def _search_pose(
        self,
        pose: NDArray[np.float64],
        cov: NDArray[np.float64],
        points: NDArray[np.float64],
        point_covs: NDArray[np.float64],
        gates_of: Callable[[list[Measurement]], NDArray[np.float64]],
        unambiguous: Callable[[list[Measurement], NDArray[np.float64], NDArray[np.float64]], list[tuple[int, int]]],
        width_model: tuple[NDArray[np.float64], NDArray[np.float64]] | None,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """The latest pose (x, y, yaw) and its (3, 3) covariance from the detections of the
        latest ``prior_search_keyframes`` keyframes (those without detections count too):
        ``correlative_pose`` over them all, each keyframe where the estimate puts it relative
        to the latest, then each keyframe's unambiguous fits (``unambiguous``: detection and
        trunk indices) at the found pose with the grid step's covariance, fitted together
        (``fit_pose``); None when fewer than ``_MIN_POSE_FIT`` fit. ``points`` (T, 2) and
        ``point_covs`` (T, 2, 2): the candidate trunks."""
        here = pose2(pose)
        latest = self.slam.latest_pose_id
        oldest = self._keyframe - self.settings.prior_search_keyframes  # keyframes without detections count
        window = [
            (_IDENTITY if pid == latest else here.between(pose2(self._pose(pid))), ms)
            for keyframe, pid, ms in self._search_window
            if keyframe > oldest
        ]
        every = [m for _rel, ms in window for m in ms]
        relative = np.array([xyyaw_of(rel) for rel, ms in window for _m in ms])
        searched = correlative_pose(
            every,
            pose,
            cov,
            points,
            gates_of(every),
            widths=self._grid_widths(every, width_model),
            relative_xyyaw=relative,
        )
        grid_cov = np.diag([_GRID_XY_M**2, _GRID_XY_M**2, _GRID_YAW_RAD**2])
        at = pose2(searched)
        matches = []
        for rel, ms in window:
            for i, j in unambiguous(ms, xyyaw_of(at.compose(rel)), grid_cov):
                matches.append((ms[i], points[j], point_covs[j], rel))
        if len(matches) < _MIN_POSE_FIT:
            return None
        return fit_pose(pose, cov, matches, start=searched)

    def _grid_widths(self, measurements: list[Measurement], model) -> GridWidths | None:
        """The width cue as ``correlative_pose`` takes it, from ``_width_model``'s (None: off)."""
        if model is None:
            return None
        return GridWidths(_log_widths(measurements), model[0], model[1], *self._prior_width_caps())

    def _prior_width_caps(self) -> tuple[float, float]:
        """The prior map's width cue's caps (d2): narrower than predicted, and wider (inf: none)."""
        return uncapped(self.settings.prior_width_narrow_cost_cap), uncapped(self.settings.prior_width_wide_cost_cap)

    def _width_model(self, trunks: list[int]) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """The width cue's prediction per trunk: (T,) log diameters (NaN: none known) and (T,)
        variances of a detection's log width about log(diameter / distance): the prior map's
        diameter, else ``ray_depth_diameter_m`` with ``ray_depth_log_sigma`` more spread;
        None when the cue is off (``width_log_sigma``)."""
        sigma = self.settings.width_log_sigma
        if sigma is None:
            return None
        diameters = np.array(
            [self._prior_diameter[self._prior_index[t]] if t in self._prior_index else np.nan for t in trunks]
        )
        variances = np.full(len(trunks), sigma**2)
        unknown = ~np.isfinite(diameters)
        if self.settings.ray_depth_diameter_m is not None:
            diameters[unknown] = self.settings.ray_depth_diameter_m
            variances[unknown] += self.settings.ray_depth_log_sigma**2
        return np.log(diameters), variances

    def _width_costs(
        self, measurements: list[Measurement], pose: NDArray[np.float64], points: NDArray[np.float64], model
    ) -> NDArray[np.float64]:
        """(detections, trunks) the prior map's width cue's d2 (``model``: ``_width_model``'s
        for the trunks at points (T, 2); capped as ``_prior_width_caps`` says): 0 where the cue
        is off, a detection has no width or a trunk no diameter."""
        if model is None:
            return np.zeros((len(measurements), len(points)))
        log_diameters, variances = model
        expected = log_diameters - np.log(np.maximum(np.hypot(*(points - pose[:2]).T), 0.3))
        excess = _log_widths(measurements)[:, None] - expected[None, :]  # > 0: wider than the trunk would look
        return np.nan_to_num(width_d2(excess, 1.0 / variances, *self._prior_width_caps()), nan=0.0)

    def _candidates(self, pose: NDArray[np.float64], seen_now: set[int], prior_only: bool = False) -> list[int]:
        """Mapped trunks iSAM2 has, not seen in this keyframe, within ``max_range_m`` (with
        ``prior_only``: the prior map's alone, within their reach: the trunks a little beyond
        the range are seen too, and must compete)."""
        reach = self.settings.max_range_m
        if prior_only:
            reach += self.settings.prior_activation_margin_m
        out = []
        for t in self._prior_near(pose, reach) if prior_only else self.slam.landmark_ids:
            if t in seen_now:
                continue
            if not self.slam.isam.valueExists(landmark_key(t)):
                continue
            xy = self._landmark(t)
            if math.hypot(xy[0] - pose[0], xy[1] - pose[1]) <= reach:
                out.append(t)
        return out

    def _prior_near(self, pose: NDArray[np.float64], reach_m: float) -> list[int]:
        """The prior map's trunk ids (ascending) whose surveyed place is within ``reach_m`` of
        ``pose`` plus how far the graph may have moved them (``_PRIOR_MOVE_SIGMAS`` times the
        larger sigma of their covariance, and ``_PRIOR_MOVE_M``): a scan of the map's arrays
        that spares the graph's estimate of every trunk far away."""
        near = np.hypot(*(self._prior_xy - pose[:2]).T) <= reach_m + self._prior_move_m
        return sorted(int(t) for t in self._prior_ids[near])

    def _landmark(self, trunk_id: int) -> NDArray[np.float64]:
        """A trunk's current estimate, cached until the next update."""
        cached = self._landmark_cache.get(trunk_id)
        if cached is None:
            cached = self._landmark_cache[trunk_id] = self.slam.landmark_xy(trunk_id)
        return cached

    def _reobservation_costs(self, track: _Object, pose: NDArray[np.float64], trunks: list[int]) -> list[float]:
        """Per candidate trunk: the sum over the track's latest sightings of their d2 with iSAM2's
        joint marginal of the sighting's pose and the trunk (no-match when the sum is beyond
        the chi-square gate of all the sightings' degrees of freedom)."""
        base = self.slam.last_optimised_pose_id
        if not trunks or base is None:
            return [_NO_MATCH] * len(trunks)
        latest_pose_id = self.slam.latest_pose_id
        sightings = track.sightings[-self.settings.reobservation_sightings :]
        poses = {p for p, _m in sightings if p != latest_pose_id} | {base}
        joint = self._joint(sorted(poses), trunks)
        total = np.zeros(len(trunks))
        dof = 0
        for pose_id, m in sightings:
            if pose_id == latest_pose_id:
                total += self._joint_costs(m, pose, trunks, joint)
            else:
                total += self._joint_costs(m, self._pose(pose_id), trunks, joint, pose_id)
            dof += 2 if m.range_m is not None else 1
        gate = gate_chi2(self.settings.reobservation_gate_probability, dof)
        return [float(d) if d < gate else _NO_MATCH for d in total]

    def _joint(self, pose_ids: list[int], trunks: list[int]):
        """iSAM2's joint marginal covariance of optimised poses and trunks (one call)."""
        return self.slam.isam.jointMarginalCovariance(
            [pose_key(p) for p in pose_ids] + [landmark_key(t) for t in trunks]
        )

    def _pose_chain(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """How the latest pose depends on the last optimised one: the (3, 3) Jacobian of its
        tangent with respect to the optimised pose's, and the (3, 3) covariance of the
        odometry added since, in the latest pose's tangent space (Pose2 adjoints)."""
        jac, q_acc = np.eye(3), np.zeros((3, 3))
        for increment, q in self._odo_since_update:
            a = increment.inverse().AdjointMap()
            jac = a @ jac
            q_acc = a @ q_acc @ a.T + q
        return jac, q_acc

    def _joint_costs(
        self, m: Measurement, pose: NDArray[np.float64], trunks: list[int], joint, pose_id: int | None = None
    ) -> NDArray[np.float64]:
        """d2 of ``m`` (seen from ``pose_id``, an optimised pose, or by default from the latest
        pose) to each trunk, the innovation covariance from ``joint`` (``_joint``: holding the
        optimised pose and the trunks), the odometry since (latest pose), the detection's noise."""
        base = self.slam.last_optimised_pose_id if pose_id is None else pose_id
        assert base is not None  # callers check that iSAM2 has a pose
        base_key = pose_key(base)
        jac, q_acc = self._pose_chain() if pose_id is None else (np.eye(3), np.zeros((3, 3)))
        p_pose = joint.at(base_key, base_key)
        out = []
        for trunk_id in trunks:
            key = landmark_key(trunk_id)
            z, h_pose, h_lm = predict(pose, self._landmark(trunk_id))
            h_base = h_pose @ jac
            cross = h_base @ joint.at(base_key, key) @ h_lm.T
            s_state = (
                h_base @ p_pose @ h_base.T
                + h_lm @ joint.at(key, key) @ h_lm.T
                + cross
                + cross.T
                + h_pose @ q_acc @ h_pose.T
            )
            out.append(mahalanobis2(m, z, s_state, _noise(m)))
        return np.array(out)

    def _merge(self, track: _Object, trunk: _Object) -> None:
        assert trunk.trunk_id is not None
        self.slam.add_observations(trunk.trunk_id, _as_observations(track.sightings))
        for _p, m in track.sightings:
            self.associations[m.index] = trunk.trunk_id
        trunk.sightings.extend(track.sightings)
        trunk.last_keyframe = self._keyframe
        self._objects.remove(track)

    def _track_point(self, track: _Object) -> NDArray[np.float64] | None:
        """Where a track's trunk would start: the mean of its range + bearing points, or its
        rays' intersection (None when they do not make one trunk: ``_track_point_or_reason``)."""
        return self._track_point_or_reason(track)[0]

    def _track_point_or_reason(self, track: _Object) -> tuple[NDArray[np.float64] | None, str]:
        """``_track_point``, and when it is None the reason (a ``DROP_REASONS`` key)."""
        sightings = track.sightings
        ranged = [(p, m) for p, m in sightings if m.range_m is not None]
        if ranged:
            return np.mean([x for x, _c in self._world_points(ranged)], axis=0), ""
        poses = np.array([self._pose(p) for p, _m in sightings])
        bearings = np.array([m.bearing_rad for _p, m in sightings])
        if parallax_rad(poses, bearings) < math.radians(self.settings.min_parallax_deg):
            return None, "parallax"
        point = triangulate(poses, bearings)
        if point is None or not in_front_of_all(point, poses, bearings):
            return None, "behind"
        if math.hypot(*(point - poses[-1, :2])) > self.settings.max_range_m:
            return None, "beyond_range"  # rays that meet beyond the sensor's range: not one trunk
        sigmas = np.array([self._local_bearing_sigma(m) for _p, m in sightings])
        residual = wrap_angle_rad(np.arctan2(point[1] - poses[:, 1], point[0] - poses[:, 0]) - poses[:, 2] - bearings)
        if np.any(np.abs(residual) > 3.0 * sigmas):
            return None, "rays_disagree"  # some ray misses the point: several trunks, or a false detection
        return point, ""

    def _drop_reason(self, track: _Object) -> str:
        """Why ``track`` is not a trunk (a ``DROP_REASONS`` key)."""
        if len(track.sightings) < self.settings.min_sightings:
            return "short"
        return self._track_point_or_reason(track)[1] or "late"

    def _promote(self, track: _Object, xy: NDArray[np.float64]) -> None:
        sightings = track.sightings
        trunk_id = self._next_trunk_id
        self._next_trunk_id += 1
        self.slam.add_landmark(trunk_id, xy, _as_observations(sightings))
        track.trunk_id = trunk_id
        self._trunks[trunk_id] = track
        for _p, m in sightings:
            self.associations[m.index] = trunk_id
        self.diagnostics.new_trunks += 1

    def _drop(self, track: _Object, count: bool = True, reason: str | None = None) -> None:
        """Forget a track that is not a trunk: its detections rejected, counted by ``reason``
        (a ``DROP_REASONS`` key; by default ``_drop_reason``'s)."""
        for _p, m in track.sightings:
            self.associations.setdefault(m.index, None)
        by_reason = self.diagnostics.dropped_detections_by_reason
        key = self._drop_reason(track) if reason is None else reason
        by_reason[key] = by_reason.get(key, 0) + len(track.sightings)
        self.diagnostics.dropped_detections += len(track.sightings)
        if count:
            self.diagnostics.dropped_tracks += 1
        self._objects.remove(track)

    def _drop_stale_tracks(self) -> None:
        """Tracks unseen for ``track_timeout_keyframes``: a short ranged one joins a dormant track
        of the same trunk or goes dormant itself (``dormant_tracks``); the others are dropped."""
        timeout = self.settings.track_timeout_keyframes
        for obj in [o for o in self._objects if o.trunk_id is None and self._keyframe - o.last_keyframe > timeout]:
            if self.settings.dormant_tracks and any(m.range_m is not None for _p, m in obj.sightings):
                self._objects.remove(obj)
                self._put_to_sleep(obj)
            else:
                self._drop(obj)

    def _put_to_sleep(self, track: _Object) -> None:
        """A timed-out ranged track: combined with the one dormant track whose point it meets
        (resolved as any track once they have ``min_sightings`` together), else dormant."""
        partner = self._dormant_partner(track)
        if partner is None:
            self._dormant.append(track)
            return
        self._dormant.remove(partner)
        partner.sightings = sorted(partner.sightings + track.sightings, key=lambda s: s[0])
        self.diagnostics.dormant_revived += 1
        if len(partner.sightings) < self.settings.min_sightings:
            self._dormant.append(partner)
            return
        self._objects.append(partner)
        self._resolve_track(partner, self._pose(partner.sightings[-1][0]), set())
        if partner.trunk_id is None and partner in self._objects:  # neither mapped, merged nor dropped
            self._objects.remove(partner)
            self._dormant.append(partner)

    def _unique_fit(self, d2: list[float]) -> int | None:
        """The index of the only finite cost, or of the best one by ``ambiguity_margin``."""
        order = sorted((d, i) for i, d in enumerate(d2) if d < _NO_MATCH)
        if order and (len(order) == 1 or order[1][0] - order[0][0] > self.settings.ambiguity_margin):
            return order[0][1]
        return None

    def _dormant_partner(self, track: _Object) -> _Object | None:
        """The one dormant track whose point agrees with ``track``'s (squared Mahalanobis
        distance within the gate, with iSAM2's joint marginal of the two tracks'
        latest poses: after a loop both carry the same drift)."""
        if not self._dormant:
            return None
        mine = self._mean_point(track)
        close = [
            (other, theirs)
            for other in self._dormant
            if math.dist((theirs := self._mean_point(other))[0], mine[0]) < self.settings.dormant_search_m
        ]
        if not close:
            return None
        gate = gate_chi2(self.settings.gate_probability, 2)
        d2 = [self._point_distance2(track, mine, other, theirs) for other, theirs in close]
        best = self._unique_fit([d if d < gate else _NO_MATCH for d in d2])
        return None if best is None else close[best][0]

    def _point_distance2(self, a: _Object, point_a: tuple, b: _Object, point_b: tuple) -> float:
        """Squared Mahalanobis distance between two ranged tracks' mean points (``_mean_point``)."""
        if {p for p, _m in a.sightings} & {p for p, _m in b.sightings}:
            return _NO_MATCH  # seen together: two trunks
        ka, kb = pose_key(a.sightings[-1][0]), pose_key(b.sightings[-1][0])
        joint = self.slam.isam.jointMarginalCovariance([ka, kb])
        (xa, ha, ra), (xb, hb, rb) = point_a, point_b
        cross = ha @ joint.at(ka, kb) @ hb.T
        s = ha @ joint.at(ka, ka) @ ha.T + hb @ joint.at(kb, kb) @ hb.T - cross - cross.T + ra + rb
        nu = xa - xb
        return float(nu @ np.linalg.solve(s, nu))

    def _mean_point(self, track: _Object) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """A ranged track's mean world point (2,), its (2, 3) Jacobian with respect to the pose
        of its latest sighting (Pose2 tangent; the track's poses moved rigidly with it) and the
        (2, 2) covariance of the mean from the detections' noise."""
        points = self._world_points([(p, m) for p, m in track.sightings if m.range_m is not None])
        covs = [c for _x, c in points]
        mean = np.mean([x for x, _c in points], axis=0)
        x, y, yaw = self._pose(track.sightings[-1][0])
        c, s = math.cos(yaw), math.sin(yaw)
        lx, ly = c * (mean[0] - x) + s * (mean[1] - y), -s * (mean[0] - x) + c * (mean[1] - y)
        h = np.array([[c, -s], [s, c]]) @ np.array([[1.0, 0.0, -ly], [0.0, 1.0, lx]])
        return mean, h, np.sum(covs, axis=0) / len(covs) ** 2
