"""Monte Carlo localization against a prior map: particles carried by the odometry, weighted
by how well each keyframe's bearings (and widths) fit the map's trunks (Thrun, Burgard, Fox,
Probabilistic Robotics, ch. 8).

A vineyard's rows alias: one keyframe's bearings fit the robot one trunk along the row, or
one row over, nearly as well as where it is. A single Gaussian estimate (the graph's) that
takes a wrong fit once is lost for good (docs/benchmarks.md, session 17: headland turns); a
particle cloud keeps every place that still fits, and the odometry decides between them as
the robot moves on.

Each detection's likelihood at a particle is its best fit to one trunk within
``max_range_m`` (bearing, and width where both have one: one-sided by default, a detection
narrower than the trunk would look costs nothing, a wider one its d2), floored by the chance that it is
a false detection or a trunk the map lacks: ``f + (1 - f) exp(-d2 / 2)``. Bearings are taken
at least ``min_bearing_sigma_deg`` wide, as filters must be (a likelihood sharper than the
particles' spacing empties the cloud).

A cloud started where the robot is not (a start said tighter than it is known), or left behind
by a slip beyond the motion noise, never comes back by itself: every particle is wrong. So every
``reseed_every_keyframes`` keyframes the filter looks about it (sensor resetting, Lenser and
Veloso, ICRA 2000, over a window of keyframes rather than one): poses scattered within
``reseed_search_m`` and ``reseed_search_deg`` of the cloud's mean (at the first
``reseed_wide_checks`` after a start within ``reseed_wide_search_m`` and
``reseed_wide_search_deg``: a start said wrongly can be off by metres and tens of degrees) are
scored on the last ``reseed_window_keyframes`` keyframes' detections (the keyframes placed
behind each pose along the odometry), first with bearings ``reseed_coarse_sigma_deg`` wide
(wide basins, few poses needed); the best are moved to their basins' bottoms by Gauss-Newton
steps on the bearings each matches (``reseed_stepped``: a scout near the truth then ranks as
the truth, where random moves left it behind look-alikes) and ranked again, and the best of
those refined by random moves at the filter's own sigmas; where the best fits the window by
``reseed_min_gain`` (log likelihood) more than the cloud's best particles, refined by the same
moves (else the search's refinement, fitting the detections' noise, beats a cloud on the
truth; the cloud's heaviest particles lie at their basins' bottoms already), the cloud is
drawn anew about it. Over ten keyframes one row or one vine along
fits nearly as well as the truth, so a gain as large is rare where the cloud has the pose, and
a re-seed can take a look-alike place: the next wide check finds the truth from there
(docs/benchmarks.md, sessions 27-30). The checks run every ``reseed_every_keyframes`` up to
``reseed_until_keyframe`` (a start said wrongly); later, only where the cloud's fit of the
window's detections has fallen well below its running level (a slip mid-run; augmented MCL's
test, Thrun et al. 8.3.5, deciding when to look rather than injecting particles), searching as
wide as a start's checks as well (``reseed_trigger_wide``: a skid in a headland turn turns
the cloud out of the narrow search's reach; each region's best kept and refined apart, the wide
one on a random stream of its own, so that look-alikes from further off neither crowd out nor
change what the narrow search finds). The search
draws on its own random stream: a run that never re-seeds is the same as without it.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from statistics import NormalDist
from typing import Literal

import numba
import numpy as np
from numpy.typing import NDArray

from slam.association import uncapped
from slam.errors import RecordError, check_settings
from slam.types import Pose2D, wrap_angle_rad


@dataclass(frozen=True)
class ParticleSettings:
    count: int = 1000  # particles
    min_bearing_sigma_deg: float = 1.0  # each bearing's sigma at least this
    false_probability: float = 0.3  # a detection fits no trunk of the map (the likelihood's floor)
    max_range_m: float = 14.0  # trunks farther than this from a particle are not candidates
    # the odometry's covariance (as the graph takes it against a map) times this spreads the
    # cloud: wheels that over-read for metres (slip on loose soil) must leave particles where
    # the robot is, or the cloud runs ahead and settles a trunk along the row (session 22)
    motion_noise_scale: float = 4.0
    # a detection's log width about its trunk's log(diameter / distance) (None: widths unused),
    # and the most a width mismatch costs (d2; None: uncapped), narrower than the trunk would
    # look and wider: one-sided as the graph's against a map (AssociationSettings.
    # prior_width_narrow_cost_cap): a detector misses a side of lit or partly hidden trunks
    width_log_sigma: float | None = 0.3
    width_narrow_cost_cap: float | None = 0.0
    width_wide_cost_cap: float | None = None
    resample_fraction: float = 0.5  # resample when the effective number falls below this
    # KLD-sampling (Fox, IJRR 2003): each resampling draws as many particles as bound, with
    # kld_confidence, the KL divergence between the cloud's histogram (bins kld_bin_m x
    # kld_bin_m x kld_bin_deg) and the posterior's by kld_error; at least min_count (None:
    # always count), at most count. A cloud that has the pose needs few, one spread along a
    # row of look-alike trunks many (min_count above count: count)
    min_count: int | None = 250
    kld_error: float = 0.05
    kld_confidence: float = 0.99
    kld_bin_m: float = 0.2
    kld_bin_deg: float = 5.0
    # a start known only roughly needs more particles than count to hold the pose at all (3 m
    # and 20 deg: lost with 1000, found with 5000; docs/benchmarks.md, session 25): the start's
    # cloud has count particles per start_spread_m x start_spread_m x start_spread_deg of the
    # start's sigmas (their product; the default start, 0.2 m and 2 deg, far below: count; 2 m
    # and 10 deg: 4000, 3 m and 20 deg: 18001; with 2 m per count a start 2 m off settled one
    # row over, session 26), at most start_max_count, and keeps that many at most until
    # KLD-sampling first asks for no more than count (the cloud has narrowed).
    # start_max_count at count: never more
    start_spread_m: float = 1.0
    start_spread_deg: float = 10.0
    start_max_count: int = 20000
    # re-seeding (see the module; None: never). Measured on the default run: the best pose
    # within 3 m beat a cloud that had the pose by at most 6 nats over ten keyframes, and a
    # cloud 2.8 m off by 28 (docs/benchmarks.md, session 27)
    reseed_every_keyframes: int | None = 10
    # the last keyframe checked every reseed_every_keyframes (None: the whole run): a check
    # costs 0.10-0.15 s, a wide one 0.36-0.51 s (below; the three made the default run's own
    # association 11 % slower than narrow ones, session 29); later, a check is made where the
    # cloud's fit falls (reseed_trigger_nats)
    reseed_until_keyframe: int | None = 100
    # after reseed_until_keyframe, a check also when the cloud fits the window's keyframes
    # this much worse (log likelihood, summed over their detections) than its running level per
    # detection predicts (augmented MCL's long- and short-term averages, Probabilistic Robotics
    # 8.3.5; the level the mean fit so far, then an average over about
    # reseed_trigger_memory_keyframes), at most once a window, and once more a window later
    # (the first window straddles the slip; None: never). Measured (session 32, test alleys): a
    # cloud left 1-2.5 m behind by a slip 17.6-27.6 within ten keyframes; one that has the pose,
    # or takes a 0.5 m slip in its stride, 4.6-17.3; on the simulator's 20-minute run against a
    # survey 6 triggers and their follow-ups in 2432 keyframes (its turns' few far trunks), none
    # re-seeded, 2.8 s of 67
    reseed_trigger_nats: float | None = 10.0
    reseed_trigger_memory_keyframes: float = 100.0
    # a triggered check (and its follow-up) searches as wide as the first checks after a start
    # (reseed_wide_*) beside the narrow search, each region's best kept and refined apart (the
    # narrow search's result a narrow-only check's to the bit): a skid in a headland turn,
    # where few trunks are seen, turns the cloud out of the narrow search's reach. Measured
    # (docs/benchmarks.md, session 34): on the simulator's run 10 deg too far at 135 s (the cloud
    # 15 deg and 0.4 m off at the turn's first trunks) ATE 0.28 m against 7.86 narrow only, 1.5 m
    # too far at 145 s 0.22 against 3.88; on the three test alleys of a slip mid-row as narrow
    # (0.026-0.043 m; session 33's wide search alone, without the narrow region's best, 0.24 on
    # one: look-alikes from further off crowded out the truth)
    reseed_trigger_wide: bool = True
    reseed_window_keyframes: int = 10
    reseed_search_m: float = 3.0
    reseed_search_deg: float = 15.0
    reseed_scouts: int = 1500  # poses scattered about the cloud's mean
    # the first reseed_wide_checks checks after a start search wider instead, as many scouts per
    # m^2 deg: a start said tighter than it is known can be off by metres and tens of degrees,
    # and the cloud turns further off before the first check (3.6 m and 20 deg off: 32 deg by
    # keyframe 9), or the first takes a look-alike place (session 29)
    reseed_wide_checks: int = 3
    reseed_wide_search_m: float = 5.0
    reseed_wide_search_deg: float = 45.0
    reseed_wide_scouts: int = 12000
    reseed_kept: int = 40  # the best of them refined
    # the coarse ranking's best reseed_stepped are first moved by Gauss-Newton steps and ranked
    # again (0: not; see the module): on twenty first checks of lost starts the truth was found
    # by 68 of 80 searches, by 49 without; from true starts the best gains stayed below 0.2
    # (session 30)
    reseed_stepped: int = 400
    # the scouts are first ranked on every other keyframe of the window, bearings at least
    # reseed_coarse_sigma_deg wide, trunks within reseed_coarse_range_m (None: max_range_m; a
    # ranking only, the gain is the full likelihood's). Nearer than the detections reach, the
    # ranking fails: poses off by rows explain the far detections by other trunks, the truth
    # cannot (8 m: the truth ranked 54th-1432nd of 12000 scouts, at 14 m first; session 29)
    reseed_coarse_sigma_deg: float = 3.0
    reseed_coarse_range_m: float | None = None
    # log likelihood over the window above the cloud's best, refined alike: 10 (from starts
    # said right the checks measured at most 4.3 with the wide first checks, 7.2 without; a
    # start 2.2 m off said to 0.2 m was found at 13.4; docs/benchmarks.md, sessions 28-29)
    reseed_min_gain: float = 10.0
    seed: int = 0

    def __post_init__(self) -> None:
        check_settings(
            "particle settings",
            (
                (self.count >= 10, "count (particles) must be >= 10"),
                (self.min_bearing_sigma_deg > 0, "min_bearing_sigma_deg must be > 0"),
                (0 < self.false_probability < 1, "false_probability must be in (0, 1)"),
                (self.max_range_m > 0, "max_range_m must be > 0"),
                (self.motion_noise_scale > 0, "motion_noise_scale must be > 0"),
                (self.width_log_sigma is None or self.width_log_sigma > 0, "width_log_sigma must be > 0 (or None)"),
                (
                    all(c is None or c >= 0 for c in (self.width_narrow_cost_cap, self.width_wide_cost_cap)),
                    "width_narrow_cost_cap and width_wide_cost_cap must be >= 0 (or None)",
                ),
                (0 < self.resample_fraction <= 1, "resample_fraction must be in (0, 1]"),
                (self.min_count is None or self.min_count >= 10, "min_count must be >= 10 (or None)"),
                (0 < self.kld_error < 1, "kld_error must be in (0, 1)"),
                (0.5 < self.kld_confidence < 1, "kld_confidence must be in (0.5, 1)"),
                (self.kld_bin_m > 0 and self.kld_bin_deg > 0, "kld_bin_m and kld_bin_deg must be > 0"),
                (
                    self.start_spread_m > 0 and self.start_spread_deg > 0,
                    "start_spread_m and start_spread_deg must be > 0",
                ),
                (self.start_max_count >= self.count, "start_max_count must be >= count (particles)"),
                (
                    self.reseed_every_keyframes is None or self.reseed_every_keyframes >= 1,
                    "reseed_every_keyframes must be >= 1 (or None)",
                ),
                (self.reseed_window_keyframes >= 1, "reseed_window_keyframes must be >= 1"),
                (
                    self.reseed_until_keyframe is None or self.reseed_until_keyframe >= 0,
                    "reseed_until_keyframe must be >= 0 (or None)",
                ),
                (
                    self.reseed_coarse_range_m is None or self.reseed_coarse_range_m > 0,
                    "reseed_coarse_range_m must be > 0 (or None)",
                ),
                (
                    min(self.reseed_search_m, self.reseed_search_deg) > 0
                    and min(self.reseed_wide_search_m, self.reseed_wide_search_deg) > 0,
                    "reseed_search_m, reseed_search_deg, reseed_wide_search_m and reseed_wide_search_deg must be > 0",
                ),
                (
                    min(self.reseed_scouts, self.reseed_wide_scouts) >= self.reseed_kept >= 1,
                    "reseed_scouts, reseed_wide_scouts >= reseed_kept >= 1 (poses) is needed",
                ),
                (self.reseed_wide_checks >= 0, "reseed_wide_checks must be >= 0"),
                (
                    self.reseed_stepped == 0 or self.reseed_stepped >= self.reseed_kept,
                    "reseed_stepped must be 0 or >= reseed_kept",
                ),
                (self.reseed_coarse_sigma_deg > 0, "reseed_coarse_sigma_deg must be > 0"),
                (self.reseed_min_gain > 0, "reseed_min_gain must be > 0"),
                (
                    self.reseed_trigger_nats is None or self.reseed_trigger_nats > 0,
                    "reseed_trigger_nats must be > 0 (or None)",
                ),
                (self.reseed_trigger_memory_keyframes >= 1, "reseed_trigger_memory_keyframes must be >= 1"),
            ),
        )


class ParticleLocalizer:
    """A particle cloud over the pose (x m, y m, yaw rad) against known trunks.

    ``points_xy_m`` (T, 2): the map's trunks; ``diameters_m`` (T,) or None: their diameters
    (NaN: unknown; the width cue is then off for that trunk)."""

    def __init__(
        self,
        points_xy_m: NDArray[np.float64],
        diameters_m: NDArray[np.float64] | None = None,
        settings: ParticleSettings = ParticleSettings(),
    ) -> None:
        self.points = np.asarray(points_xy_m, np.float64).reshape(-1, 2)
        if not len(self.points):
            raise RecordError("particle localization needs a map with trunks")
        diameters = np.full(len(self.points), np.nan) if diameters_m is None else np.asarray(diameters_m, np.float64)
        if diameters.shape != (len(self.points),):
            raise RecordError(f"diameters_m: expected shape ({len(self.points)},), got {diameters.shape}")
        with np.errstate(divide="ignore", invalid="ignore"):
            self.log_diameters = np.where(diameters > 0, np.log(diameters), np.nan)
        self.settings = settings
        self.rng = np.random.default_rng(settings.seed)
        self._kld_z = NormalDist().inv_cdf(settings.kld_confidence)  # kld_count's normal quantile
        self.poses = np.zeros((settings.count, 3))
        self.log_weights = np.zeros(settings.count)
        self.resamples = 0
        self._most = settings.count  # the most particles a resampling draws (start_count's, then count)
        # re-seeding: the last keyframes' odometry increments (into each) and detections, the
        # keyframes so far, each check's (keyframe, gain), the keyframes checked on the schedule
        # (reseed_every_keyframes), the keyframes re-seeded at
        self._window: deque[tuple[NDArray[np.float64], _Detections | None]] = deque(
            maxlen=settings.reseed_window_keyframes
        )
        self.keyframes = 0
        self.reseed_checks: list[tuple[int, float]] = []
        self.scheduled_checks: list[int] = []
        self.reseeds: list[int] = []
        # the trigger (reseed_trigger_nats): the cloud's running fit per detection (None: no
        # keyframe with detections yet), each keyframe's shortfall against it over the window,
        # and the keyframes checked because of it
        self._fit_level: float | None = None
        self._fits_followed = 0
        self._follow_up_at: int | None = None  # a triggered check's follow-up, a window later
        self._shortfalls: deque[float] = deque(maxlen=settings.reseed_window_keyframes)
        self.triggered_checks: list[int] = []
        self._reseed_rng = np.random.default_rng([settings.seed, 1])  # its own stream (see the module)
        self._checks_since_start = 0  # the first reseed_wide_checks look wider

    def start(self, pose_xyyaw: NDArray[np.float64], covariance: NDArray[np.float64]) -> None:
        """Draw the cloud about ``pose_xyyaw`` (3,) with ``covariance`` (3, 3) in the pose's
        tangent (its own frame, as GTSAM's: x ahead, y to the left, then yaw): ``start_count``
        particles."""
        pose = np.asarray(pose_xyyaw, np.float64)
        self._most = n = self.start_count(covariance)
        noise = self.rng.multivariate_normal(np.zeros(3), turned(covariance, float(pose[2])), n)
        self.poses = pose[None, :] + noise
        self.poses[:, 2] = wrap_angle_rad(self.poses[:, 2])
        self.log_weights = np.zeros(n)
        self._window.clear()
        self._window.append((np.zeros(3), None))
        self._fit_level = None
        self._fits_followed = 0
        self._follow_up_at = None
        self._shortfalls.clear()
        self.keyframes = 1
        self._checks_since_start = 0

    def start_count(self, covariance: NDArray[np.float64]) -> int:
        """The particles of a start with this (3, 3) covariance: ``count`` per
        ``start_spread_m`` x ``start_spread_m`` x ``start_spread_deg`` of the product of its
        sigmas (x-y: its (2, 2) block's determinant's root), within [``count``,
        ``start_max_count``]."""
        s = self.settings
        cov = np.asarray(covariance, np.float64)
        xy_area = math.sqrt(max(float(np.linalg.det(cov[:2, :2])), 0.0))
        spread = (
            xy_area * math.sqrt(max(float(cov[2, 2]), 0.0)) / (s.start_spread_m**2 * math.radians(s.start_spread_deg))
        )
        return int(min(max(math.ceil(s.count * spread), s.count), s.start_max_count))

    def predict(self, increment_xyyaw: NDArray[np.float64], covariance: NDArray[np.float64]) -> None:
        """Move every particle by the odometry's ``increment_xyyaw`` (3,) (in its own frame)
        plus a draw of ``covariance`` (3, 3) times ``motion_noise_scale``."""
        cov = np.asarray(covariance, np.float64) * self.settings.motion_noise_scale
        inc = np.asarray(increment_xyyaw, np.float64)[None, :] + self.rng.multivariate_normal(
            np.zeros(3), cov, len(self.poses)
        )
        c, s = np.cos(self.poses[:, 2]), np.sin(self.poses[:, 2])
        self.poses[:, 0] += c * inc[:, 0] - s * inc[:, 1]
        self.poses[:, 1] += s * inc[:, 0] + c * inc[:, 1]
        self.poses[:, 2] = wrap_angle_rad(self.poses[:, 2] + inc[:, 2])
        self._window.append((np.asarray(increment_xyyaw, np.float64).copy(), None))
        self.keyframes += 1

    def correct(
        self,
        bearings_rad: NDArray[np.float64],
        sigmas_rad: NDArray[np.float64],
        widths_rad: NDArray[np.float64] | None = None,
    ) -> None:
        """Weigh the particles by the detections (D,) bearings and sigmas (rad), and their
        apparent widths (rad; NaN or None: none), then resample if the weights have narrowed
        (systematic resampling, below ``resample_fraction`` effective particles); every
        ``reseed_every_keyframes`` keyframes, re-seed where the window's detections say the cloud
        is elsewhere (see the module)."""
        bearings = np.asarray(bearings_rad, np.float64)
        sigmas = np.asarray(sigmas_rad, np.float64)
        if self._window:
            self._window[-1] = (self._window[-1][0], (bearings, sigmas, widths_rad))
        if len(bearings):
            likelihood = self._log_likelihood(bearings, sigmas, widths_rad)
            self._follow_fit(likelihood, len(bearings))
            self.log_weights += likelihood
            self.log_weights -= self.log_weights.max()
            w = np.exp(self.log_weights)
            w /= w.sum()
            if 1.0 / np.sum(w**2) < self.settings.resample_fraction * len(w):
                self._resample(w)
        due = self._reseed_due()
        if due is not None:
            self._check_reseed(wide=due == "triggered" and self.settings.reseed_trigger_wide)

    def _follow_fit(self, likelihood: NDArray[np.float64], detections: int) -> None:
        """Note how well the cloud (its weights before this keyframe) fits this keyframe's
        ``detections`` (``likelihood`` (P,) each particle's log likelihood of them): the
        shortfall of its fit against the running level per detection, then the level moved
        towards it (``reseed_trigger_*``)."""
        prior = self.log_weights - np.logaddexp.reduce(self.log_weights)
        fit = float(np.logaddexp.reduce(prior + likelihood)) / detections  # log p(z | cloud) per detection
        level = fit if self._fit_level is None else self._fit_level
        self._shortfalls.append(detections * (level - fit))
        # the mean of the fits so far, then a moving average over about the memory's keyframes
        self._fits_followed += 1
        self._fit_level = level + (fit - level) / min(
            self._fits_followed, self.settings.reseed_trigger_memory_keyframes
        )

    def _reseed_due(self) -> Literal["scheduled", "triggered"] | None:
        """Whether this keyframe is one to check for a re-seed (see the settings), and why:
        every ``reseed_every_keyframes`` up to ``reseed_until_keyframe`` (scheduled), then where
        the cloud's fit has fallen (``reseed_trigger_nats``; triggered); None: not."""
        s, latest = self.settings, self.keyframes - 1
        if s.reseed_every_keyframes is None or len(self._window) < s.reseed_window_keyframes:
            return None
        if s.reseed_until_keyframe is None or latest <= s.reseed_until_keyframe:
            if self.keyframes % s.reseed_every_keyframes:
                return None
            self.scheduled_checks.append(latest)
            return "scheduled"
        if s.reseed_trigger_nats is None or len(self._shortfalls) < s.reseed_window_keyframes:
            return None
        if self._follow_up_at is not None and latest >= self._follow_up_at:
            # the window of the triggered check straddled where the cloud was lost (a slip's
            # keyframes explained by no one pose); this one's lies after it
            self._follow_up_at = None
        else:
            last_checked = self.reseed_checks[-1][0] if self.reseed_checks else -math.inf
            if latest - last_checked < s.reseed_window_keyframes or sum(self._shortfalls) < s.reseed_trigger_nats:
                return None
            self._follow_up_at = latest + s.reseed_window_keyframes
        self.triggered_checks.append(latest)
        return "triggered"

    def _check_reseed(self, wide: bool = False) -> None:
        """Score poses about the cloud's mean on the window's detections and re-seed the cloud
        about the best where it beats the cloud's best particles (``RESEED_CLOUD_POSES``),
        refined alike, by ``reseed_min_gain``. The first ``reseed_wide_checks`` after a start
        search wide (``reseed_wide_*``), the others narrow (``reseed_search_*``); ``wide``: both,
        each region's best kept and refined apart (``_best_scouts``, ``_refined``; the wide one
        on its own random stream), so that look-alikes from further off neither crowd out nor
        change what the narrow search finds."""
        s = self.settings
        rng = self._reseed_rng
        mean, _ = self.estimate()
        narrow_region = (s.reseed_scouts, s.reseed_search_m, s.reseed_search_deg)
        wide_region = (s.reseed_wide_scouts, s.reseed_wide_search_m, s.reseed_wide_search_deg)
        if self._checks_since_start < s.reseed_wide_checks:
            regions = [wide_region]
        else:
            regions = [narrow_region, wide_region] if wide else [narrow_region]
        self._checks_since_start += 1
        views = self._window_views()
        # the first region on the check's stream with the cloud's best, as a check of it alone
        first, *beside = regions
        scouts = self._best_scouts(views, _scattered(rng, mean, *first))
        poses, all_fits = self._refined(views, np.vstack([scouts, self._heaviest_distinct(RESEED_CLOUD_POSES)]), rng)
        kept, fits, cloud = poses[: len(scouts)], all_fits[: len(scouts)], all_fits[len(scouts) :]
        for region in beside:  # the wide one on a stream of its own: the narrow search's result stays its own
            stream = np.random.default_rng([s.seed, 2, self.keyframes])
            more, more_fits = self._refined(views, self._best_scouts(views, _scattered(stream, mean, *region)), stream)
            kept, fits = np.vstack([kept, more]), np.concatenate([fits, more_fits])
        gain = float(fits.max() - cloud.max())
        self.reseed_checks.append((self.keyframes - 1, gain))
        if gain < s.reseed_min_gain:
            return
        weights = np.exp(fits - fits.max())
        pick = rng.choice(len(kept), size=s.count, p=weights / weights.sum())
        last_m, last_deg = RESEED_STEPS[-1]
        self.poses = kept[pick] + rng.standard_normal((s.count, 3)) * [last_m, last_m, math.radians(last_deg)]
        self.poses[:, 2] = wrap_angle_rad(self.poses[:, 2])
        self.log_weights = np.zeros(s.count)
        self._most = s.count
        self.reseeds.append(self.keyframes - 1)

    def _refined(
        self,
        views: list[tuple[int, NDArray[np.float64], _Detections]],
        poses: NDArray[np.float64],
        stream: np.random.Generator,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``poses`` (N, 3) moved by random steps (``RESEED_STEPS``, drawn from ``stream``, each
        kept where it fits the window's detections better) and (N,) their fits (log likelihood,
        bearings at least ``min_bearing_sigma_deg`` wide)."""
        s = self.settings
        fine_sigma = math.radians(s.min_bearing_sigma_deg)
        poses = np.array(poses, np.float64)
        fits = self._window_log_likelihood(views, poses, fine_sigma, s.max_range_m)
        for step_m, step_deg in RESEED_STEPS:
            for _ in range(2):
                moved = poses + stream.standard_normal(poses.shape) * [step_m, step_m, math.radians(step_deg)]
                moved_fits = self._window_log_likelihood(views, moved, fine_sigma, s.max_range_m)
                better = moved_fits > fits
                poses[better], fits[better] = moved[better], moved_fits[better]
        return poses, fits

    def _best_scouts(
        self, views: list[tuple[int, NDArray[np.float64], _Detections]], scouts: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """(<= reseed_kept, 3) the best of ``scouts`` (N, 3) on the window's detections
        (``_window_views``): ranked coarse (``reseed_coarse_*``), the best ``reseed_stepped``
        moved to their basins' bottoms and ranked again (see the module)."""
        s = self.settings
        coarse_range_m = s.max_range_m if s.reseed_coarse_range_m is None else s.reseed_coarse_range_m
        coarse_sigma = math.radians(s.reseed_coarse_sigma_deg)
        coarse = self._window_log_likelihood(views, scouts, coarse_sigma, coarse_range_m, stride=2)
        order = np.argsort(-coarse, kind="stable")
        if not s.reseed_stepped:
            return scouts[order[: s.reseed_kept]]
        stepped = self._gauss_newton_steps(views, scouts[order[: s.reseed_stepped]], RESEED_STEP_SIGMAS_DEG)
        ranked = self._window_log_likelihood(views, stepped, coarse_sigma, coarse_range_m)
        return stepped[np.argsort(-ranked, kind="stable")[: s.reseed_kept]]

    def _heaviest_distinct(self, count: int) -> NDArray[np.float64]:
        """(<= count, 3) the heaviest distinct particles, heaviest first (a resampled cloud
        holds copies; only the ``4 * count`` heaviest are looked at)."""
        heaviest = self.poses[np.argsort(-self.log_weights, kind="stable")[: 4 * count]]
        _, first = np.unique(heaviest, axis=0, return_index=True)
        return heaviest[np.sort(first)[:count]]

    def _window_views(self) -> list[tuple[int, NDArray[np.float64], _Detections]]:
        """The window's keyframes with detections, latest first: (k, its keyframes back from the
        latest; its pose (3,) in the latest's frame, placed behind it along the odometry's
        increments; its detections). Once per check: the check's ~11 likelihoods share them."""
        views = []
        behind = np.zeros(3)  # the keyframe's pose in the latest's frame
        for k, (increment, detections) in enumerate(reversed(self._window)):
            if detections is not None and len(detections[0]):
                views.append((k, behind, detections))
            behind = _composed(behind[None, :], Pose2D(*increment).inverse().as_array())[0]
        return views

    def _window_log_likelihood(
        self,
        views: list[tuple[int, NDArray[np.float64], _Detections]],
        poses: NDArray[np.float64],
        min_sigma_rad: float,
        max_range_m: float,
        stride: int = 1,
    ) -> NDArray[np.float64]:
        """(N,) the log likelihood of the window's detections (``_window_views``) were the
        latest keyframe at each of ``poses`` (N, 3); bearings at least ``min_sigma_rad`` wide,
        trunks within ``max_range_m``; every ``stride``-th keyframe from the latest."""
        total = np.zeros(len(poses))
        for k, behind, detections in views:
            if k % stride == 0:
                best, _ = self._best_fits(_composed(poses, behind), *detections, min_sigma_rad, max_range_m)
                total += _mixture_log_likelihood(best, self.settings.false_probability)
        return total

    def _gauss_newton_steps(
        self,
        views: list[tuple[int, NDArray[np.float64], _Detections]],
        poses: NDArray[np.float64],
        sigmas_deg: tuple[float, ...],
    ) -> NDArray[np.float64]:
        """(N, 3) each of ``poses`` (N, 3) moved by one Gauss-Newton step on the window's
        bearings (``_window_views``) per entry of ``sigmas_deg`` (bearings at least that wide):
        each detection matched to the trunk it fits best and weighted by the chance that it is
        that trunk's rather than false (the likelihood's mixture, an EM step); steps at most
        ``RESEED_STEP_MAX`` (m, rad). Unlike random moves it takes each pose to its basin's
        bottom in a few steps, so a scout near the truth ranks as the truth."""
        s = self.settings
        poses = np.array(poses, np.float64)
        floor = s.false_probability
        for sigma_deg in sigmas_deg:
            hessian, gradient = np.zeros((len(poses), 3, 3)), np.zeros((len(poses), 3))
            c, si = np.cos(poses[:, 2]), np.sin(poses[:, 2])
            for _k, behind, (bearings, sigmas, widths) in views:
                at = _composed(poses, behind)
                d2, trunk = self._best_fits(at, bearings, sigmas, widths, math.radians(sigma_deg), s.max_range_m)
                matched = trunk >= 0
                safe = np.where(matched, trunk, 0)
                dx, dy = self.points[safe, 0] - at[:, None, 0], self.points[safe, 1] - at[:, None, 1]  # (N, D)
                q = np.maximum(dx * dx + dy * dy, 1e-6)
                sig = np.maximum(np.asarray(sigmas, np.float64), math.radians(sigma_deg))[None, :]
                residual = wrap_angle_rad(bearings[None, :] - (np.arctan2(dy, dx) - at[:, None, 2]))
                fit = (1.0 - floor) * np.exp(-0.5 * np.minimum(np.where(matched, d2, 0.0), 700.0))
                weight = np.where(matched, fit / (floor + fit), 0.0) / sig**2
                # the predicted bearing's derivatives by the latest pose's x, y, yaw (the keyframe
                # placed behind it: its position turns with the yaw)
                jx, jy = dy / q, -dx / q
                turn_x, turn_y = -si * behind[0] - c * behind[1], c * behind[0] - si * behind[1]
                jacobian = np.stack([jx, jy, jx * turn_x[:, None] + jy * turn_y[:, None] - 1.0], axis=-1)
                hessian += np.einsum("nd,ndi,ndj->nij", weight, jacobian, jacobian)
                gradient += np.einsum("nd,ndi,nd->ni", weight, jacobian, residual)
            step = np.linalg.solve(hessian + 1e-6 * np.eye(3), gradient[:, :, None])[:, :, 0]
            poses += np.clip(step, -RESEED_STEP_MAX, RESEED_STEP_MAX)
            poses[:, 2] = wrap_angle_rad(poses[:, 2])
        return poses

    def _nearby(self, poses: NDArray[np.float64], max_range_m: float) -> NDArray[np.intp]:
        """The trunks within ``max_range_m`` of some pose of ``poses`` (N, 3) (indices into
        ``points``)."""
        lo, hi = poses[:, :2].min(axis=0), poses[:, :2].max(axis=0)
        inside = np.all((self.points >= lo - max_range_m) & (self.points <= hi + max_range_m), axis=1)
        return np.flatnonzero(inside)

    def _log_likelihood(
        self, bearings: NDArray[np.float64], sigmas: NDArray[np.float64], widths: NDArray[np.float64] | None
    ) -> NDArray[np.float64]:
        """(P,) the log likelihood of the detections at each particle (see the module)."""
        s = self.settings
        best, _ = self._best_fits(
            self.poses, bearings, sigmas, widths, math.radians(s.min_bearing_sigma_deg), s.max_range_m
        )
        return _mixture_log_likelihood(best, s.false_probability)

    def _best_fits(
        self,
        poses: NDArray[np.float64],
        bearings: NDArray[np.float64],
        sigmas: NDArray[np.float64],
        widths: NDArray[np.float64] | None,
        min_sigma_rad: float,
        max_range_m: float,
    ) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
        """Each detection's best fit at each of ``poses`` (N, 3): (N, D) its d2 (inf: no trunk
        within ``max_range_m``) and (N, D) that trunk (an index into ``points``; -1: none),
        bearings at least ``min_sigma_rad`` wide (see the module)."""
        s = self.settings
        trunks = self._nearby(poses, max_range_m)
        if not len(trunks):
            return np.full((len(poses), len(bearings)), np.inf), np.full((len(poses), len(bearings)), -1, np.intp)
        sig = np.maximum(sigmas, min_sigma_rad)
        log_w = np.full(len(bearings), np.nan)  # NaN: no width
        inverse_variance = 0.0
        if widths is not None and s.width_log_sigma is not None:
            inverse_variance = s.width_log_sigma**-2
            w = np.asarray(widths, np.float64)
            with np.errstate(divide="ignore", invalid="ignore"):
                log_w = np.log(np.where(w > 0, w, np.nan))
        best, index = _best_d2(
            poses,
            self.points[trunks],  # fancy indexing: fresh contiguous copies
            self.log_diameters[trunks],
            np.asarray(bearings, np.float64),
            sig,
            log_w,
            inverse_variance,
            uncapped(s.width_narrow_cost_cap),
            uncapped(s.width_wide_cost_cap),
            max_range_m,
        )  # (N, D) each
        return best, np.where(index >= 0, trunks[np.maximum(index, 0)], -1)

    def _resample(self, weights: NDArray[np.float64]) -> None:
        """Draw the cloud again from its normalised ``weights`` (P,): systematic resampling, one
        random offset for all (the least variance of the usual schemes), as many particles as
        ``kld_count`` asks of a draw of ``count`` (of the start's count, till it first asks
        for no more than ``count``); the weights even after."""
        cumulative = np.cumsum(weights)
        offset = self.rng.random()
        index = _systematic(cumulative, offset, self._most)
        s = self.settings
        n = s.count if s.min_count is None else self.kld_count(self.poses[index], self._most)
        if n <= s.count:
            self._most = s.count
        if n < len(index):
            index = _systematic(cumulative, offset, n)
        self.poses = self.poses[index]
        self.log_weights = np.zeros(len(index))
        self.resamples += 1

    def kld_count(self, poses: NDArray[np.float64], most: int | None = None) -> int:
        """The particles KLD-sampling asks for a cloud of ``poses`` (P, 3): from k, the bins
        they occupy, (k - 1) / (2 e) (1 - 2 / (9 (k - 1)) + sqrt(2 / (9 (k - 1))) z)^3 (the
        Wilson-Hilferty chi-square quantile; e ``kld_error``, z the normal quantile of
        ``kld_confidence``), within [``min_count``, ``most``] (None: ``count``)."""
        s = self.settings
        most = s.count if most is None else most
        low = s.count if s.min_count is None else min(s.min_count, s.count)
        bins = np.floor(poses / [s.kld_bin_m, s.kld_bin_m, math.radians(s.kld_bin_deg)]).astype(np.int64)
        k = len(np.unique(bins, axis=0))
        if k < 2:
            return low
        a = 2.0 / (9.0 * (k - 1))
        n = (k - 1) / (2.0 * s.kld_error) * (1.0 - a + math.sqrt(a) * self._kld_z) ** 3
        return int(min(max(math.ceil(n), low), most))

    def estimate(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The cloud's weighted mean pose (3,) (yaw the circular mean) and its (3, 3) covariance
        in the mean pose's tangent (its own frame, as GTSAM's marginals and ``start``'s)."""
        w = np.exp(self.log_weights - self.log_weights.max())
        w /= w.sum()
        yaw = math.atan2(float(w @ np.sin(self.poses[:, 2])), float(w @ np.cos(self.poses[:, 2])))
        mean = np.array([float(w @ self.poses[:, 0]), float(w @ self.poses[:, 1]), yaw])
        dev = self.poses - mean
        dev[:, 2] = wrap_angle_rad(dev[:, 2])
        return mean, turned((dev * w[:, None]).T @ dev, -yaw)


# the re-seeding search's refinement: steps (m, deg) of random moves kept where they fit better
RESEED_STEPS = ((0.3, 3.0), (0.15, 1.5), (0.07, 0.7), (0.03, 0.3))
# the Gauss-Newton steps of the coarse ranking's best (ParticleSettings.reseed_stepped):
# bearings at least these wide (deg), one step each, each at most RESEED_STEP_MAX (m, m, rad)
RESEED_STEP_SIGMAS_DEG = (4.0, 3.0)
RESEED_STEP_MAX = np.array([0.5, 0.5, 0.1])
# the cloud's best: the best fit of the window among its 30 heaviest distinct particles, each
# refined as the scouts are
RESEED_CLOUD_POSES = 30
_Detections = tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64] | None]  # bearings, sigmas, widths


def _mixture_log_likelihood(best_d2: NDArray[np.float64], floor: float) -> NDArray[np.float64]:
    """(N,) the log likelihood of D detections at N poses from each one's best fit (N, D) (d2;
    inf: no trunk), floored by the chance ``floor`` that it fits none: the sum over detections,
    in their order, of log(floor + (1 - floor) exp(-d2 / 2)) (see the module)."""
    total = np.zeros(len(best_d2))
    for i in range(best_d2.shape[1]):  # in the detections' order, as summed before
        total += np.log(floor + (1.0 - floor) * np.exp(-0.5 * best_d2[:, i]))
    return total


def _scattered(
    rng: np.random.Generator, center_xyyaw: NDArray[np.float64], n: int, radius_m: float, half_angle_deg: float
) -> NDArray[np.float64]:
    """(n, 3) poses uniform within ``radius_m`` of ``center_xyyaw`` (3,) and ``half_angle_deg``
    of its heading."""
    radius, angle = radius_m * np.sqrt(rng.random(n)), 2.0 * math.pi * rng.random(n)
    turn = math.radians(half_angle_deg) * (2 * rng.random(n) - 1)
    return center_xyyaw + np.column_stack([radius * np.cos(angle), radius * np.sin(angle), turn])


def _composed(poses: NDArray[np.float64], other: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, 3) each of ``poses`` (N, 3) composed with ``other`` (3,) (in its own frame)."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    x, y, yaw = other
    return np.column_stack(
        [poses[:, 0] + c * x - s * y, poses[:, 1] + s * x + c * y, wrap_angle_rad(poses[:, 2] + yaw)]
    )


def turned(covariance: NDArray[np.float64], yaw_rad: float) -> NDArray[np.float64]:
    """A pose's (3, 3) covariance (x m, y m, yaw rad) with its (x, y) block turned by
    ``yaw_rad``: from a pose's tangent (its own frame) into the map's by the pose's yaw, back
    by minus it (first order in the pose's own spread)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    j = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return j @ np.asarray(covariance, np.float64) @ j.T


def _systematic(cumulative: NDArray[np.float64], offset: float, n: int) -> NDArray[np.intp]:
    """(n,) indices of a systematic draw from the weights' ``cumulative`` sum (P,) at
    ``offset`` in [0, 1)."""
    positions = (offset + np.arange(n)) / n
    return np.minimum(np.searchsorted(cumulative, positions), len(cumulative) - 1)


@numba.njit(cache=True, nogil=True)
def _wrapped(angle):  # pragma: no cover - compiled
    """``angle`` wrapped to (-pi, pi], as ``slam.types.wrap_angle_rad``."""
    return np.pi - np.mod(np.pi - angle, 2.0 * np.pi)


@numba.njit(cache=True, nogil=True, parallel=True)
def _best_d2(
    poses, points, log_diameters, bearings, sigmas, log_widths, inverse_variance, narrow_cap, wide_cap, max_range_m
):  # pragma: no cover - compiled
    """(P, D) each detection's best d2 at each particle ``poses`` (P, 3) over the trunks
    ``points`` (T, 2) within ``max_range_m``: its bearing's (``bearings``, ``sigmas`` (D,), the
    difference wrapped to (-pi, pi]) plus, where both have one, its width cue's (``log_widths``
    (D,) and ``log_diameters`` (T,), NaN: none; the log-width excess's square times
    ``inverse_variance``, capped at ``narrow_cap`` below zero and ``wide_cap`` above, as
    ``slam.association.width_d2``, never below 0); inf where no trunk is in range.

    Per particle the trunks in range are sorted by predicted bearing, and each detection's are
    visited outwards from its own bearing, each way until the bearing's d2 alone exceeds the
    best found: the same minimum as over every trunk, at a fraction of the cost. Also (P, D)
    the trunk of each (an index into ``points``; -1: none).

    The particles are shared among numba's threads (``NUMBA_NUM_THREADS``, all cores by
    default), each particle's row the same to the bit whichever thread computes it. Numba's
    default threading layer (workqueue) runs one such call at a time in a process: a filter
    per thread of one process needs ``NUMBA_THREADING_LAYER=tbb`` (``slam.localize`` itself
    runs on one thread)."""
    n_p, n_t, n_d = poses.shape[0], points.shape[0], bearings.shape[0]
    out = np.full((n_p, n_d), np.inf)
    index = np.full((n_p, n_d), -1, np.int64)
    wrapped_bearings = np.empty(n_d)
    for i in range(n_d):
        wrapped_bearings[i] = _wrapped(bearings[i])
    # beyond this squared distance a trunk is out of range without its hypot (the exact test,
    # on the hypot, decides the rest)
    surely_beyond = (max_range_m * (1.0 + 1e-6) + 1e-9) ** 2
    for p in numba.prange(n_p):
        predicted = np.empty(n_t)
        around = np.empty(n_t)  # the predicted bearings wrapped, to sort by
        expected = np.empty(n_t)
        in_range = np.empty(n_t, np.int64)  # the trunks within range, in the order of predicted
        x, y, yaw = poses[p, 0], poses[p, 1], poses[p, 2]
        m = 0
        for t in range(n_t):
            dx, dy = points[t, 0] - x, points[t, 1] - y
            if dx * dx + dy * dy > surely_beyond:
                continue
            distance = np.hypot(dx, dy)
            if not distance <= max_range_m:
                continue
            predicted[m] = np.arctan2(dy, dx) - yaw
            around[m] = _wrapped(predicted[m])
            expected[m] = log_diameters[t] - np.log(max(distance, 0.3))
            in_range[m] = t
            m += 1
        if m == 0:
            continue
        order = np.argsort(around[:m])
        sorted_around = around[:m][order]
        for i in range(n_d):
            bw = wrapped_bearings[i]
            k = np.searchsorted(sorted_around, bw)
            best, best_j = np.inf, -1
            for step in (1, -1):
                for c in range(m):
                    idx = (k + c) % m if step > 0 else (k - 1 - c) % m
                    offset = np.mod(step * (sorted_around[idx] - bw), 2.0 * np.pi)  # this way round
                    if offset > np.pi:
                        break  # the rest lie nearer the other way round
                    lower = max(offset - 1e-9, 0.0) / sigmas[i]
                    if lower * lower > best:
                        break
                    j = order[idx]
                    d2 = (_wrapped(bearings[i] - predicted[j]) / sigmas[i]) ** 2
                    if np.isfinite(log_widths[i]) and not np.isnan(expected[j]):  # NaN: a diameter unknown
                        excess = log_widths[i] - expected[j]
                        cue = excess**2 * inverse_variance
                        d2 = d2 + (min(cue, narrow_cap) if excess < 0 else min(cue, wide_cap))
                    if d2 < best:
                        best, best_j = d2, in_range[j]
            out[p, i] = best
            index[p, i] = best_j
    return out, index
