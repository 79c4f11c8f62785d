"""Localize a run: wheel odometry + trunk observations (no ids) -> trajectory, trunk map,
associations. The whole back end in one call, for a recorded run.

Observations are grouped by stamp; a stamp becomes a keyframe when the odometry moved
``keyframes.min_distance_m`` or turned ``keyframes.min_rotation_deg`` since the last one (the
observations of the other stamps are skipped and counted). Keyframes are linked by the
odometry between them; :class:`slam.association.AssociatingSlam` decides which observation is
which trunk; iSAM2 runs once per keyframe and a batch LM polish at the end.

With a prior map (a surveyed map, or an earlier run's ``trunks.csv``, in the map frame of the
start pose) its trunks enter the graph with their covariances as the robot comes near, and
the detections are tested against them first: the map holds the scale and the drift that
bearings alone cannot (``PriorMapSettings``); a particle filter against the map
(``slam.particle_filter``) runs beside the graph, and its pose is taken where more detections
fit from it (a graph lost in a turn comes back). Where the filter re-seeds within the first
``prior_map.restart_within_keyframes`` keyframes (the start was not where it was said to be;
once its cloud has settled on one place), or its pose moved back along the odometry to the
start lies beyond the start's sigmas (it found the robot by itself), the run is solved again
from that start (the graph's first keyframes were assigned from the wrong place), at most
``prior_map.max_restarts`` times.
"""

from __future__ import annotations

import functools
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from slam.association import AssociatingSlam, AssociationSettings, Measurement, gate_chi2
from slam.errors import RecordError, check_settings
from slam.graph import poses_apart, walked_back
from slam.keyframes import (
    KeyframeSettings,
    OdometryTrack,
    base_pose,
    is_keyframe,
    odometry_increment,
    sensor_adjoint,
    sensor_increment,
    sensor_pose,
    trajectory_at_odometry,
)
from slam.landmarks import DiameterSettings, trunk_diameters_m
from slam.loop_closure import RegistrationSettings, TrunkSightings, closure_pairs, find_closures, merge_ids
from slam.particle_filter import ParticleLocalizer, ParticleSettings
from slam.smoother import LandmarkSlam, SlamSettings
from slam.types import BearingObservation, Odometry, Trajectory2D, TrunkMap


@dataclass(frozen=True)
class PriorMapSettings:
    """How the trunks of a prior map (``localize(prior_map=...)``) are trusted."""

    # each trunk's position sigma (m), the same for all (a survey's); None: the map's own
    # covariances (a trunks.csv of ours has them)
    sigma_m: float | None = None
    # the odometry's covariance times this more (on top of odometry_covariance_scale): against
    # a map the wheels' systematic errors (their scale) must give way to the trunks
    # (docs/benchmarks.md, session 15)
    odometry_covariance_factor: float = 10.0
    # how well the start pose is known in the map's frame (a robot set down at the row's end
    # by eye; replaces slam.first_pose_sigmas): the map's trunks place it
    start_sigma_m: float = 0.2
    start_sigma_deg: float = 2.0
    # a track that fits none of the map's trunks becomes a new trunk (the map grows); off: a
    # complete map's other tracks are false detections or its own trunks seen ambiguously
    # (against a survey, off localizes better: docs/benchmarks.md, session 15)
    new_trunks: bool = False
    # a particle filter against the map runs beside the graph (slam.particle_filter): where
    # association.pose_hint_min_gain more detections fit from its pose than from the graph's
    # prediction, they are assigned from its pose (AssociatingSlam.observe's pose_hint): the
    # graph, once lost in a turn, comes back (on the detector's five vineyards against a survey
    # median 0.55 m against 0.76, the worst 0.85-1.06 against 2.13, session 18; with the width
    # cue one-sided 0.18-0.19 against 0.23, the worst 0.30-0.87 against 8.1, session 19; on the
    # simulator's truth bearings about as good as without: docs/benchmarks.md); ``particles``
    # its settings
    particle_filter: bool = True
    particles: ParticleSettings = field(default_factory=ParticleSettings)
    # iSAM2's step against a map, in place of slam.isam2_optimizer (None: that one). The map's
    # trunks hold the graph, so Gauss-Newton's steps do not overshoot as they can from fresh
    # bearing-only trunks, and its back-substitution stays local where dogleg's step costs the
    # whole graph every update: a 40-minute run localizes in 0.40x the time; on 17 of the
    # simulator's 18 draws against a survey the same to the millimetre, the five detector
    # vineyards too (docs/benchmarks.md, session 24)
    isam2_optimizer: Literal["dogleg", "gauss-newton"] | None = "gauss-newton"
    # where, at a check of the particle filter (particles.reseed_*) within
    # restart_within_keyframes of the start, it re-seeds, or (within
    # restart_found_within_keyframes) its pose moved back along the odometry to the start lies
    # beyond restart_probability of the start said (chi-square, 3 dof, the start's covariance
    # and the moved pose's summed: the filter found the robot by itself, and the graph's first
    # keyframes were assigned from the wrong place), the run is solved again from that start,
    # at most max_restarts times (0: never): a start 2.2 m and 10 deg off, said to 0.2 m and
    # 2 deg, 7.19 m -> 0.34 m by the re-seed alone (docs/benchmarks.md, session 27). The
    # odometry's systematic errors (its scale) are not in its covariance: moved back from 60-100
    # keyframes on, the default run's true start was 1.3-1.6 m beyond the gate, so it is
    # tested only on the first keyframes
    restart_within_keyframes: int = 100
    restart_found_within_keyframes: int = 30
    restart_probability: float = 0.999
    max_restarts: int = 3
    # a re-seeded cloud can hold two places, a look-alike beside the truth, its mean between
    # them (spread 0.86-3.1 m where a re-seed took a look-alike, 0.035-0.081 m where it took
    # the truth; docs/benchmarks.md, session 30): after a re-seed the restart waits till the
    # cloud's spread (its x-y covariance's largest sigma) is at most restart_settled_sigma_m,
    # and the filter has told the places apart, or restart_settle_keyframes keyframes
    restart_settled_sigma_m: float = 0.3
    restart_settle_keyframes: int = 20
    # where the particle filter re-seeds at a check its fallen fit triggered (a slip mid-run),
    # and away from where its cloud was (beyond slip_apart_probability, chi-square 3 dof), the
    # keyframes since slip_keyframes before the first check of the trigger's run of checks (a
    # trigger, its follow-up, the checks that fell again; the trigger's window can miss the
    # slip: a cloud in a headland turn loses slowly, the simulator's 1.5 m slip at 145 s lay
    # 14 keyframes before its check) are looked at again (their detections were associated
    # while the graph followed the wheels off, to look-alikes): scored on two walks along the
    # odometry, each keyframe's pose fitted to its detections before the next step, one forward
    # from the filter's pose at the first of them, one back from the re-seeded pose (their
    # misfits, d2 capped at the gates: AssociatingSlam.walked_misfits), where those from some
    # keyframe on fit the map better on the walk back by slip_min_gain, they are associated
    # again from there and the odometry into that keyframe takes slip_sigma_m and
    # slip_sigma_deg more (the slip; AssociatingSlam.associate_again). None: never
    slip_keyframes: int | None = 20
    slip_min_gain: float = 10.0
    slip_apart_probability: float = 0.999
    slip_sigma_m: float = 3.0
    slip_sigma_deg: float = 30.0

    def __post_init__(self) -> None:
        check_settings(
            "prior map settings",
            (
                (
                    self.restart_within_keyframes >= 1 and self.restart_found_within_keyframes >= 0,
                    "restart_within_keyframes must be >= 1 and restart_found_within_keyframes >= 0",
                ),
                (self.max_restarts >= 0, "max_restarts must be >= 0"),
                (
                    self.restart_settled_sigma_m > 0 and self.restart_settle_keyframes >= 0,
                    "restart_settled_sigma_m must be > 0 and restart_settle_keyframes >= 0",
                ),
                (0 < self.restart_probability < 1, "restart_probability must be within (0, 1)"),
                (
                    self.isam2_optimizer in (None, "dogleg", "gauss-newton"),
                    "isam2_optimizer must be dogleg, gauss-newton or None",
                ),
                (self.sigma_m is None or self.sigma_m > 0, "sigma_m must be > 0 (or None)"),
                (self.odometry_covariance_factor > 0, "odometry_covariance_factor must be > 0"),
                (self.start_sigma_m > 0 and self.start_sigma_deg > 0, "start sigmas must be > 0"),
                (self.slip_keyframes is None or self.slip_keyframes >= 1, "slip_keyframes must be >= 1 (or None)"),
                (
                    self.slip_min_gain > 0 and self.slip_sigma_m > 0 and self.slip_sigma_deg > 0,
                    "slip_min_gain, slip_sigma_m and slip_sigma_deg must be > 0",
                ),
                (0 < self.slip_apart_probability < 1, "slip_apart_probability must be within (0, 1)"),
            ),
        )


@dataclass(frozen=True)
class LocalizeSettings:
    keyframes: KeyframeSettings = field(default_factory=KeyframeSettings)
    slam: SlamSettings = field(default_factory=SlamSettings)
    association: AssociationSettings = field(default_factory=AssociationSettings)
    odometry_covariance_scale: float = 1.0  # > 1 when the odometry's covariance is optimistic
    # after the run, stretches of the map registered onto the older map close loops
    # (slam.loop_closure; None: not tried); each round re-solves the run with the merged ids
    loop_closure: RegistrationSettings | None = None
    loop_closure_rounds: int = 3
    diameters: DiameterSettings = field(default_factory=DiameterSettings)  # the map's, from the widths
    prior_map: PriorMapSettings = field(default_factory=PriorMapSettings)


@dataclass(frozen=True)
class SlamResult:
    """The trajectory at every odometry stamp, the keyframes, the trunk map with covariances,
    each observation's trunk id (-1: rejected, skipped or never a trunk) and diagnostics."""

    trajectory: Trajectory2D
    keyframes: Trajectory2D
    trunk_map: TrunkMap
    trunk_ids: NDArray[np.int64]  # (n_observations,), in the order given
    diagnostics: dict


def localize(
    odometry: Sequence[Odometry],
    observations: Sequence[BearingObservation],
    settings: LocalizeSettings = LocalizeSettings(),
    start_pose_xyyaw=(0.0, 0.0, 0.0),
    known_ids: Sequence[int] | NDArray[np.int64] | None = None,
    prior_map: TrunkMap | None = None,
    sensor_xy_m: tuple[float, float] = (0.0, 0.0),
) -> SlamResult:
    """Run the back end over a recorded run (see the module). The map frame is the pose
    ``start_pose_xyyaw`` at the first keyframe. ``sensor_xy_m``: where the observations'
    bearings and ranges are measured from, in the base frame (m; a camera's mount, facing the
    base's heading): the graph's poses are then that sensor's, the odometry moved to it, and the
    results are the base's again. ``known_ids`` (one per observation, < 0:
    leave it out) replaces the data association, e.g. to measure what association costs.
    With ``settings.loop_closure`` (and no ``known_ids``) the run is then re-solved with the
    ids that registering its map's stretches merged, for up to ``loop_closure_rounds`` rounds.
    ``prior_map``: trunks known before the run, in the map frame (see the module), the start
    pose then known to ``settings.prior_map``'s sigmas; the result's map holds the map's
    trunks seen in the run (their ids kept) and the new ones (ids above)."""
    t0 = time.perf_counter()
    prior = None if prior_map is None else _prior_covariances(prior_map, settings.prior_map)
    if prior is not None and settings.loop_closure is not None:
        raise RecordError("a prior map and the post-run loop closure (loop_closure) together are not supported")
    solve = functools.partial(
        _solve, odometry, observations, settings, known_ids=known_ids, prior_map=prior, sensor_xy_m=sensor_xy_m
    )
    result = _solve_restarting(solve, start_pose_xyyaw, settings.prior_map.max_restarts)
    if known_ids is not None or settings.loop_closure is None:
        return result
    association = result.diagnostics["association"]
    rebuilds = list(result.diagnostics["isam2_rebuilds"])  # every solve's, in order
    columns = _observation_columns(observations)
    rounds = []
    for _ in range(settings.loop_closure_rounds):
        stretches = find_closures(trunk_sightings(result, columns), settings.loop_closure)
        pairs = closure_pairs(stretches)
        rounds.append(
            {"stretches": len(stretches), "closed": sum(s.accepted for s in stretches), "merged_trunks": len(pairs)}
        )
        if not pairs:
            break
        merged = merge_ids(result.trunk_ids, pairs)
        closed = _solve(odometry, observations, settings, start_pose_xyyaw, merged, None, sensor_xy_m)
        assert isinstance(closed, SlamResult)  # restart off
        result = closed
        rebuilds += result.diagnostics["isam2_rebuilds"]
    result.diagnostics["association"] = association
    result.diagnostics["isam2_rebuilds"] = rebuilds
    result.diagnostics["loop_closure_rounds"] = rounds
    result.diagnostics["total_s"] = time.perf_counter() - t0
    return result


def _prior_covariances(prior_map: TrunkMap, settings: PriorMapSettings) -> TrunkMap:
    """``prior_map`` with the covariances the graph uses: ``settings.sigma_m`` for every trunk,
    or the map's own (each must be finite and positive definite)."""
    if len(prior_map) == 0:
        raise RecordError("the prior map has no trunks")
    if settings.sigma_m is not None:
        cov = np.tile(np.eye(2) * settings.sigma_m**2, (len(prior_map), 1, 1))
    else:
        cov = prior_map.covariances
        bad = [
            int(t)
            for t, c in zip(prior_map.ids, cov, strict=True)
            if not np.all(np.isfinite(c)) or np.linalg.eigvalsh(0.5 * (c + c.T)).min() <= 0
        ]
        if bad:
            raise RecordError(
                f"the prior map's trunk {bad[0]} (and {len(bad) - 1} more) has no usable covariance "
                "(missing, or not positive definite); give every trunk one sigma (prior_map.sigma_m; "
                "vitrude localize --prior-map-sigma-m)"
            )
    return TrunkMap(prior_map.ids, prior_map.positions_xy_m, cov, prior_map.n_observations, prior_map.diameters_m)


def _observation_columns(observations: Sequence[BearingObservation]):
    """Per observation (n,): stamp (ns), whether it has a range, bearing (rad)."""
    return (
        np.array([o.stamp_ns for o in observations], np.int64),
        np.array([o.range_m is not None for o in observations], bool),
        np.array([o.bearing_rad for o in observations], np.float64),
    )


def observation_keyframes(result: SlamResult, stamps_ns: NDArray[np.int64]) -> NDArray[np.int64]:
    """(n,) the index of the keyframe at or after each observation stamp (the last keyframe
    for stamps after it)."""
    n = len(result.keyframes.stamps_ns)
    return np.clip(np.searchsorted(result.keyframes.stamps_ns, stamps_ns), 0, n - 1)


def trunk_sightings(result: SlamResult, columns) -> TrunkSightings:
    """What ``slam.loop_closure`` registers: each observation's trunk, keyframe and range,
    and the map. ``columns``: the observations' (stamps, ranged, bearings), as
    ``_observation_columns`` gives them (the same for every round)."""
    stamps, ranged, bearings = columns
    return TrunkSightings(
        result.trunk_ids,
        observation_keyframes(result, stamps),
        ranged,
        bearings,
        result.trunk_map.ids,
        result.trunk_map.positions_xy_m,
        result.trunk_map.diameters_m,
    )


def _solve(
    odometry: Sequence[Odometry],
    observations: Sequence[BearingObservation],
    settings: LocalizeSettings,
    start_pose_xyyaw,
    known_ids: Sequence[int] | NDArray[np.int64] | None,
    prior_map: TrunkMap | None,
    sensor_xy_m: tuple[float, float],
    restart: bool = False,
) -> SlamResult | _Restart:
    """One pass of the back end over the run: associated by the front end, or ``known_ids``;
    ``prior_map`` (with the covariances to use) known before it; the graph's poses those of
    the sensor at ``sensor_xy_m``. With ``restart``, a ``_Restart`` as soon as the particle
    filter re-seeds, or finds the start elsewhere, near the start (see ``PriorMapSettings``)."""
    t0 = time.perf_counter()
    track = OdometryTrack(odometry)
    by_stamp: dict[int, list[int]] = {}
    for k, ob in enumerate(observations):
        by_stamp.setdefault(int(ob.stamp_ns), []).append(k)
    stamps = sorted(s for s in by_stamp if track.covers(s))
    outside = sum(len(by_stamp[s]) for s in by_stamp if not track.covers(s))
    if not stamps:
        raise RecordError("no observation falls inside the odometry's time span")
    slam_settings, odometry_scale = settings.slam, settings.odometry_covariance_scale
    first_sigmas = np.array(slam_settings.first_pose_sigmas, np.float64)
    if prior_map is not None:
        p = settings.prior_map
        first_sigmas = np.array([p.start_sigma_m, p.start_sigma_m, math.radians(p.start_sigma_deg)])
        odometry_scale *= p.odometry_covariance_factor
        if p.isam2_optimizer is not None:
            slam_settings = replace(slam_settings, isam2_optimizer=p.isam2_optimizer)
    ad = sensor_adjoint(sensor_xy_m)
    front = AssociatingSlam(LandmarkSlam(slam_settings), settings.association)
    if prior_map is not None:
        front.add_prior_map(
            prior_map.ids,
            prior_map.positions_xy_m,
            prior_map.covariances,
            prior_map.diameters_m,
            settings.prior_map.new_trunks,
        )
    particles = None if known_ids is not None else _particle_filter(prior_map, settings.prior_map)  # ids: no use
    particle_counts: list[int] = []  # the cloud's size after each keyframe's correction (KLD-sampling)
    kf_stamps: list[int] = []
    # the odometry into each keyframe after the first, while a restart may come
    sensor_increments: list[tuple[NDArray[np.float64], NDArray[np.float64]]] = []
    restart_within = settings.prior_map.restart_within_keyframes if restart else 0
    found_within = settings.prior_map.restart_found_within_keyframes if restart else 0
    restart_gate = gate_chi2(settings.prior_map.restart_probability, 3)
    reseeded_at: int | None = None  # the keyframe of this pass's first re-seed, while its cloud settles
    # the latest keyframes (pose id, detections, the filter's pose, the odometry into it), for a
    # slip found by a triggered re-seed (PriorMapSettings.slip_*)
    slip_keyframes = settings.prior_map.slip_keyframes
    window = settings.prior_map.particles.reseed_window_keyframes
    # (a run of checks: a trigger, its follow-up, one more)
    recent: deque[_Keyframe] = deque(maxlen=(slip_keyframes or 0) + 4 * window + 1)
    slips: list[dict] = []
    last_pose = last_cov = None
    skipped = 0
    for stamp in stamps:
        pose, cov = track.at(stamp)
        if not is_keyframe(last_pose, pose, settings.keyframes):
            skipped += len(by_stamp[stamp])
            continue
        n = len(kf_stamps)
        sensor_inc: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None  # the odometry into it
        if last_pose is None:
            start = sensor_pose(np.asarray(start_pose_xyyaw, np.float64), sensor_xy_m)
            start_cov = ad @ np.diag(first_sigmas**2) @ ad.T
            front.add_first_pose(0, start, start_cov)
            if particles is not None:
                particles.start(start, start_cov)
        else:
            assert last_cov is not None  # set with last_pose
            increment, inc_cov = odometry_increment(last_pose, last_cov, pose, cov)
            sensor_inc = sensor_increment(increment, inc_cov * odometry_scale, sensor_xy_m)
            front.add_odometry(n, *sensor_inc)
            if n < restart_within or reseeded_at is not None:
                sensor_increments.append(sensor_inc)
            if particles is not None:
                particles.predict(*sensor_inc)
        if known_ids is None:
            measurements = [_measurement(k, observations[k]) for k in by_stamp[stamp]]
            hint = None
            if particles is not None:
                particles.correct(*_particle_inputs(measurements))
                hint = particles.estimate()
                particle_counts.append(len(particles.poses))
                # a check the filter's schedule made (one its fallen fit triggered is of a slip
                # mid-run, not of the start)
                checked = n in particles.scheduled_checks[-1:]
                if checked and n < restart_within and reseeded_at is None and particles.reseeds:
                    reseeded_at = n
                if reseeded_at is not None:
                    if n - reseeded_at >= settings.prior_map.restart_settle_keyframes or (
                        _spread_m(hint[1]) <= settings.prior_map.restart_settled_sigma_m
                    ):
                        back, _ = _back_to_first(*hint, sensor_increments)
                        return _Restart(base_pose(back, sensor_xy_m), n, time.perf_counter() - t0, reseeded_at)
                elif checked and n < min(found_within, restart_within):  # the increments kept reach it
                    back, back_cov = _back_to_first(*hint, sensor_increments)
                    if poses_apart(start, start_cov, back, back_cov, restart_gate):
                        return _Restart(base_pose(back, sensor_xy_m), n, time.perf_counter() - t0, None)
            front.observe(measurements, hint)
        else:
            for k in by_stamp[stamp]:
                if known_ids[k] >= 0:
                    front.add_known(_measurement(k, observations[k]), int(known_ids[k]))
        front.update()
        if particles is not None and slip_keyframes is not None:
            assert hint is not None  # the filter's, every keyframe
            recent.append(_Keyframe(n, measurements, *hint, sensor_inc))
            if particles.reseeds[-1:] == [n] and particles.triggered_checks[-1:] == [n]:
                since = _first_of_checks(particles.triggered_checks, window) - slip_keyframes
                slip = _associate_slip_again(front, [k for k in recent if k.pose_id >= since], settings.prior_map)
                if slip is not None:
                    slips.append(slip)
                recent.clear()
        kf_stamps.append(stamp)
        last_pose, last_cov = pose, cov
    front.finish()
    est = front.estimate(polish=True)
    kf = Trajectory2D(np.array(kf_stamps, np.int64), np.array([base_pose(p, sensor_xy_m) for p in est.poses_xyyaw]))
    trunk_ids = np.full(len(observations), -1, np.int64)
    for k, t in front.associations.items():
        if t is not None:
            trunk_ids[k] = t
    counts = np.array([int(np.sum(trunk_ids == t)) for t in est.landmark_ids], np.int64)
    diameters = _trunk_diameters(observations, trunk_ids, kf, est.landmark_ids, est.landmarks_xy_m, settings.diameters)
    seen = counts > 0 if prior_map is not None else np.ones(len(counts), bool)  # a prior trunk never seen: left out
    trunk_map = TrunkMap(
        est.landmark_ids[seen], est.landmarks_xy_m[seen], est.landmark_covariances[seen], counts[seen], diameters[seen]
    )
    d = est.diagnostics
    diagnostics = {
        "keyframes": len(kf_stamps),
        "observations": len(observations),
        "observations_skipped_between_keyframes": skipped,
        "observations_outside_odometry": outside,
        "odometry_factors": d.n_odometry_factors,
        "observation_factors": d.n_observation_factors,
        "half_chi2_incremental": d.half_chi2_incremental,
        "half_chi2_final": d.half_chi2_final,
        "median_update_s": float(np.median(d.update_times_s)) if d.update_times_s else 0.0,
        "polish_s": d.polish_time_s,
        "odometry_scale": d.odometry_scale,
        "odometry_scale_rejected": d.odometry_scale_rejected,
        "landmark_covariances": d.landmark_covariances,
        "isam2_rebuilds": list(d.isam2_rebuilds),
        "isam2_optimizer": slam_settings.isam2_optimizer,  # the step that ran (prior_map's against a map)
        "total_s": time.perf_counter() - t0,
        "association": dict(vars(front.diagnostics)),
    }
    if prior_map is not None:
        in_prior = np.isin(trunk_map.ids, prior_map.ids)
        diagnostics["prior_map"] = {
            "trunks": len(prior_map),
            "trunks_seen": int(np.sum(in_prior)),
            "new_trunks": int(np.sum(~in_prior)),
            "observations_of_prior_trunks": int(np.sum(np.isin(trunk_ids, prior_map.ids))),
        }
        if particles is not None:
            diagnostics["prior_map"]["particle_resamples"] = particles.resamples
            gains = [g for _, g in particles.reseed_checks]
            diagnostics["prior_map"]["particle_reseeds"] = list(particles.reseeds)  # at these keyframes
            diagnostics["prior_map"]["particle_reseed_checks"] = len(gains)
            # of which made because the cloud's fit fell (after the checks' schedule ended)
            diagnostics["prior_map"]["particle_reseed_checks_triggered"] = list(particles.triggered_checks)
            diagnostics["prior_map"]["particle_reseed_gain_max"] = max(gains) if gains else None
            diagnostics["prior_map"]["slips"] = slips  # the keyframes associated again after a slip
            sizes = particle_counts or [particles.settings.count]
            diagnostics["prior_map"]["particles_median"] = int(np.median(sizes))  # of the keyframes'
            diagnostics["prior_map"]["particles_max"] = int(max(sizes))
    trajectory = trajectory_at_odometry(track, kf.stamps_ns, kf.poses_xyyaw)
    return SlamResult(trajectory, kf, trunk_map, trunk_ids, diagnostics)


def _solve_restarting(solve: Callable[..., SlamResult | _Restart], start_pose_xyyaw, max_restarts: int) -> SlamResult:
    """``solve`` (``_solve`` but for the start and ``restart``), again from the start the
    particle filter found each time it re-seeds, or finds the start elsewhere, near the start
    (at most ``max_restarts`` times: a re-seed can take a look-alike place, and a later check of
    the next pass finds the right one); the passes given up in the diagnostics
    (``prior_map.restarts``)."""
    restarts: list[dict] = []
    while True:
        solved = solve(start_pose_xyyaw=start_pose_xyyaw, restart=len(restarts) < max_restarts)
        if isinstance(solved, SlamResult):
            break
        start_pose_xyyaw = solved.start_pose_xyyaw
        restarts.append(
            {
                "found_at_keyframe": solved.keyframe,
                "reseeded_at_keyframe": solved.reseeded_at,
                "start_pose_xyyaw": [float(v) for v in start_pose_xyyaw],
                "pass_s": solved.seconds,
            }
        )
    if restarts:
        solved.diagnostics["prior_map"]["restarts"] = restarts
        solved.diagnostics["total_s"] += sum(r["pass_s"] for r in restarts)
    return solved


@dataclass(frozen=True)
class _Restart:
    """A pass given up: at ``keyframe`` the particle filter's cloud, re-seeded at
    ``reseeded_at`` (None: not re-seeded), had settled or found the start elsewhere; the start
    (base, map frame) its pose gives (the next pass's, said to the settings' sigmas as the
    first), and the pass's time (s)."""

    start_pose_xyyaw: NDArray[np.float64]
    keyframe: int
    seconds: float
    reseeded_at: int | None


@dataclass(frozen=True)
class _Keyframe:
    """A keyframe as a slip found later looks at it: its pose id, detections, the particle
    filter's pose (3,) and (3, 3) covariance then, and the odometry into it (the sensor's
    increment (3,) and its (3, 3) covariance as the graph took them; None: the first)."""

    pose_id: int
    measurements: list[Measurement]
    filter_pose_xyyaw: NDArray[np.float64]
    filter_cov: NDArray[np.float64]
    increment_into: tuple[NDArray[np.float64], NDArray[np.float64]] | None


def _first_of_checks(triggered: list[int], window: int) -> int:
    """The first check (keyframe) of the run of ``triggered`` checks the latest ends: each
    within two ``window`` s of the next (a trigger, its follow-up, the checks that fell again)."""
    first = len(triggered) - 1
    while first > 0 and triggered[first] - triggered[first - 1] <= 2 * window:
        first -= 1
    return triggered[first]


def _associate_slip_again(
    front: AssociatingSlam, keyframes: list[_Keyframe], settings: PriorMapSettings
) -> dict | None:
    """Where the particle filter re-seeded at the latest of ``keyframes`` (a slip found by
    its trigger) away from where it was (``slip_apart_probability``), the earlier ones (their
    detections associated while the graph was lost) scored on a walk forward from the filter's
    pose at the first of them and on a walk back from the re-seeded pose (each keyframe fitted
    before the next step: ``AssociatingSlam.walked_misfits``): from the keyframe on whose
    detections fit the map better walked back (``slip_min_gain`` in all, the most) associated
    again from there, the odometry into it the slip (``slip_sigma_*`` more;
    ``AssociatingSlam.associate_again``). What was done (None: nothing)."""
    latest, earlier = keyframes[-1], keyframes[:-1]
    increments = [_increment_into(later) for later in keyframes[1:]]
    if not earlier:
        return None
    (before,) = walked_back(latest.filter_pose_xyyaw, latest.filter_cov, increments[-1:])  # the keyframe before
    gate = gate_chi2(settings.slip_apart_probability, 3)
    if not poses_apart(earlier[-1].filter_pose_xyyaw, earlier[-1].filter_cov, *before, gate):
        return None
    detections = [k.measurements for k in earlier]
    still = (np.zeros(3), np.zeros((3, 3)))  # the walk forward starts at the first keyframe
    forward = front.walked_misfits(
        detections, [still, *increments[: len(earlier) - 1]], earlier[0].filter_pose_xyyaw, earlier[0].filter_cov
    )
    back = front.walked_misfits(detections, increments, latest.filter_pose_xyyaw, latest.filter_cov, backward=True)
    gains = np.cumsum((forward - back)[::-1])[::-1]  # of associating each keyframe on again, walked back
    first = int(np.argmax(gains))
    if gains[first] < settings.slip_min_gain:
        return None
    slip_sigmas = np.array([settings.slip_sigma_m, settings.slip_sigma_m, math.radians(settings.slip_sigma_deg)])
    into = earlier[first].increment_into
    loosened = {} if into is None else {earlier[first].pose_id: into[1] + np.diag(slip_sigmas**2)}
    again = [
        (k.pose_id, k.measurements, *increment)
        for k, increment in zip(earlier[first:], increments[first:], strict=True)
    ]
    t0 = time.perf_counter()
    dropped, assigned = front.associate_again(again, (latest.filter_pose_xyyaw, latest.filter_cov), loosened)
    return {
        "reseeded_at_keyframe": latest.pose_id,
        "slip_into_keyframe": earlier[first].pose_id,
        "keyframes_associated_again": len(again),
        "observations_dropped": dropped,
        "detections_assigned_again": assigned,
        "misfit_gain": float(gains[first]),
        "seconds": time.perf_counter() - t0,  # the graph solved afresh and the detections assigned again
    }


def _increment_into(keyframe: _Keyframe) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The odometry into ``keyframe`` (not the run's first): the increment (3,) and its (3, 3) covariance."""
    assert keyframe.increment_into is not None  # only the run's first has none
    return keyframe.increment_into


def _spread_m(cov: NDArray[np.float64]) -> float:
    """A pose's (3, 3) covariance's largest x-y sigma (m)."""
    return math.sqrt(max(float(np.linalg.eigvalsh(cov[:2, :2])[-1]), 0.0))


def _back_to_first(
    pose_xyyaw: NDArray[np.float64],
    cov: NDArray[np.float64],
    increments: list[tuple[NDArray[np.float64], NDArray[np.float64]]],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The first keyframe's pose (3,) and (3, 3) covariance (its tangent) from the latest's
    ``pose_xyyaw`` and ``cov``, and the odometry's (increment (3,), covariance (3, 3)) into
    each keyframe after the first, undone from the latest: each step back the covariance plus
    the step's, carried into the earlier pose's tangent (as the association's back-fill)."""
    return walked_back(pose_xyyaw, cov, increments)[-1] if increments else (pose_xyyaw, cov)


def _particle_filter(prior_map: TrunkMap | None, settings: PriorMapSettings) -> ParticleLocalizer | None:
    """The particle filter against the prior map beside the graph (None: off, or no map)."""
    if prior_map is None or not settings.particle_filter:
        return None
    return ParticleLocalizer(prior_map.positions_xy_m, prior_map.diameters_m, settings.particles)


def _particle_inputs(measurements: list[Measurement]):
    """A keyframe's detections as ``ParticleLocalizer.correct`` takes them: (D,) bearings,
    sigmas and widths (rad; NaN: none)."""
    return (
        np.array([m.bearing_rad for m in measurements], np.float64),
        np.array([m.sigma_rad for m in measurements], np.float64),
        np.array([np.nan if m.width_rad is None else m.width_rad for m in measurements], np.float64),
    )


def _trunk_diameters(
    observations: Sequence[BearingObservation],
    trunk_ids: NDArray[np.int64],
    keyframes: Trajectory2D,
    map_ids: NDArray[np.int64],
    map_xy_m: NDArray[np.float64],
    settings: DiameterSettings,
) -> NDArray[np.float64]:
    """(M,) the mapped trunks' diameters (m) from the widths of their sightings, each seen from
    ``settings.viewpoint_xy_m`` at its keyframe's estimate (``slam.landmarks.trunk_diameters_m``)."""
    keyframe_of = {int(s): k for k, s in enumerate(keyframes.stamps_ns)}
    used = [k for k, ob in enumerate(observations) if trunk_ids[k] >= 0 and ob.width_rad is not None]
    poses = np.array([keyframes.poses_xyyaw[keyframe_of[observations[k].stamp_ns]] for k in used]).reshape(-1, 3)
    vx, vy = settings.viewpoint_xy_m
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    where = poses[:, :2] + np.column_stack([c * vx - s * vy, s * vx + c * vy])
    widths = np.array([observations[k].width_rad for k in used], np.float64)
    return trunk_diameters_m(map_ids, map_xy_m, trunk_ids[used], where, widths, settings.min_width_rad)


def _measurement(index: int, ob: BearingObservation) -> Measurement:
    return Measurement(index, ob.bearing_rad, ob.sigma_rad, ob.range_m, ob.range_sigma_m, ob.width_rad)
