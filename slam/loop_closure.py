"""Loop closure after a run: each stretch of the trunk map registered onto the older map.

Along vineyard rows the trunks are look-alikes on a lattice (a vine spacing along the row, a row
spacing across): one detection, or one short track, fits the trunk a vine further as well as its
own, and the online front end's re-observations were mostly wrong (docs/benchmarks.md). What the
lattice does not repeat is its pattern: masts between vines, missing vines, the jitter of the
planting, the rows' ends. So a closure is decided for a whole stretch of the map at once.

A *stretch* is the trunks first seen within ``window_keyframes`` keyframes. The *older map* is
the trunks seen on a pass that ended ``min_gap_keyframes`` before the stretch began. The stretch
is moved rigidly over a grid of rotations and translations (about its centroid, within
``search_deg`` and ``search_m``) and each placement is scored by how well its trunks land on the
older ones: the sum over the stretch of a Gaussian kernel of ``point_sigma_m`` on the distance to
the nearest older trunk (a correlative scan matcher: Olson, "Real-time correlative scan
matching", ICRA 2009). The stretch closes the loop when its best placement

- scores at least ``min_score_ratio`` times the best placement ``rival_distance_m`` or more
  away from it (the next vine, the next row),
- puts ``min_inliers`` trunks within ``inlier_distance_m`` of an older trunk, one to one, with
  ``min_inliers_per_side`` of them on each side of the robot (an alley revisited shows both of
  its rows),
- and an overlapping stretch passes too, pairing the trunks both hold with the same older ones
  (a chance alias rarely repeats from one stretch to the next);

those trunks are then the older ones (their ids are merged). What no test here can tell apart
is a whole alley one terrace away when the drift brings it within the search: the rows are laid
out alike (``search_m`` bounds the drift believed possible).

By default only trunks mapped from range + bearing sightings take part (``min_ranged_sightings``):
our association's bearing-only maps are too mixed to show the pattern (measured: their best
placements are mostly wrong and none passes). A bearing-only map whose passes are mapped right
does register (``min_ranged_sightings=0``, ``min_sightings``), and the trunks' diameters, where
the map has them, make the placement much clearer (``diameter_log_sigma``: each trunk's kernel
weighted by how alike its diameter and the older trunk's are; the thick and thin vines are a
pattern the lattice does not repeat; docs/benchmarks.md, session 13).

Plain numpy and scipy: trunk positions and ids in, pairs of ids out; ``slam.localize`` re-solves
the run with the merged ids.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from slam.errors import RecordError
from slam.map_refinement import passes


@dataclass(frozen=True)
class RegistrationSettings:
    window_keyframes: int = 40  # a stretch: the trunks first seen within this many keyframes
    min_gap_keyframes: int = 60  # older trunks: seen on a pass that ended this long before
    pass_gap_keyframes: int = 25  # sightings further apart start a new pass of a trunk
    search_m: float = 2.0  # translations tried, +- per axis: the drift between the passes
    search_deg: float = 15.0  # rotations tried, +-
    step_m: float = 0.05
    step_deg: float = 0.5
    point_sigma_m: float = 0.1  # the score's kernel: a trunk's error within a stretch
    inlier_distance_m: float = 0.25
    min_trunks: int = 8  # stretches (and their older neighbourhoods) with fewer are skipped
    min_inliers: int = 8
    min_score_ratio: float = 1.25  # best placement / best placement rival_distance_m away
    rival_distance_m: float = 0.4
    min_ranged_sightings: int = 2  # trunks with fewer range + bearing sightings take no part
    min_sightings: int = 1  # ... nor trunks with fewer sightings in all (ranged or not)
    min_shared_pairs: int = 3  # two overlapping stretches confirm each other on this many
    # inliers on each side of the robot (trunks seen left, trunks seen right): revisiting an
    # alley matches both of its rows, a placement one row off only one (0: not required)
    min_inliers_per_side: int = 3
    # the trunks' diameters in the score, where the map has them: a trunk landing on an older
    # one counts exp(-(log ratio of their diameters)^2 / 2 sigma^2) of its kernel (the rows'
    # pattern of thick and thin vines, which the lattice does not repeat; None: not used)
    diameter_log_sigma: float | None = None

    def __post_init__(self) -> None:
        if not (self.window_keyframes >= 2 and self.min_gap_keyframes >= 0 and self.pass_gap_keyframes >= 1):
            raise RecordError("registration windows: window_keyframes >= 2, gaps >= 0 and >= 1")
        if not (self.step_m > 0 and self.step_deg > 0 and self.search_m >= 0 and self.search_deg >= 0):
            raise RecordError("registration search: steps must be > 0 and ranges >= 0")
        if not (self.point_sigma_m > 0 and self.min_score_ratio >= 1.0 and self.min_inliers >= 1):
            raise RecordError("registration test: point_sigma_m > 0, min_score_ratio >= 1, min_inliers >= 1")
        if self.diameter_log_sigma is not None and not self.diameter_log_sigma > 0:
            raise RecordError("registration: diameter_log_sigma must be > 0 (or None)")
        if self.min_sightings < 1:
            raise RecordError("registration: min_sightings must be >= 1")


@dataclass(frozen=True)
class Placement:
    """A rigid move of a stretch: ``rotation_rad`` about its centroid, then ``translation_m``."""

    score: float
    rotation_rad: float
    translation_m: tuple[float, float]


@dataclass(frozen=True)
class StretchRegistration:
    """One stretch: its first keyframe, sizes, best and rival placements, the pairs (stretch
    trunk id, older trunk id) of its inliers and whether it closed the loop."""

    first_keyframe: int
    n_stretch: int
    n_older: int
    best: Placement
    rival: Placement | None
    pairs: list[tuple[int, int]]
    accepted: bool


def _rotation(angle_rad: float) -> NDArray[np.float64]:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s], [s, c]])


def _kernel_image(
    points_xy_m: NDArray[np.float64],
    origin_m: NDArray[np.float64],
    shape: tuple[int, int],
    step_m: float,
    sigma_m: float,
):
    """(rows, cols) image on the grid ``origin + (col, row) * step``: at each cell the kernel
    exp(-d^2 / 2 sigma^2) of the nearest point (the largest kernel, so that duplicates of a
    trunk do not count twice)."""
    image = np.zeros(shape)
    half = int(math.ceil(4.0 * sigma_m / step_m))
    offsets = np.arange(-half, half + 1)
    for p in points_xy_m:
        col, row = np.round((p - origin_m) / step_m).astype(int)
        cols = np.clip(col + offsets, 0, shape[1] - 1)
        rows = np.clip(row + offsets, 0, shape[0] - 1)
        cx = origin_m[0] + cols * step_m
        cy = origin_m[1] + rows * step_m
        patch = np.exp(-0.5 * (((cy[:, None] - p[1]) ** 2) + ((cx[None, :] - p[0]) ** 2)) / sigma_m**2)
        image[np.ix_(rows, cols)] = np.maximum(image[np.ix_(rows, cols)], patch)
    return image


# the diameters' classes of the score: log-diameter bin centres this far apart (sigma / 2:
# a class's error is small against the diameters' own)
_DIAMETER_BIN_OF_SIGMA = 0.5


def _diameter_weights(
    stretch_log_d: NDArray[np.float64], older_log_d: NDArray[np.float64], sigma: float
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """The older trunks' diameter class (m,) and each stretch trunk's weight on each class
    (n, k): exp(-(log d - class centre)^2 / 2 sigma^2); a trunk without a diameter (NaN) is
    class 0 / weighs 1 on every class (no evidence either way)."""
    known = np.isfinite(older_log_d)
    step = sigma * _DIAMETER_BIN_OF_SIGMA
    low = float(np.min(older_log_d[known])) if np.any(known) else 0.0
    classes = np.where(known, np.round((np.nan_to_num(older_log_d, nan=low) - low) / step).astype(int) + 1, 0)
    centres = low + (np.arange(int(classes.max()) + 1) - 1) * step
    weights = np.exp(-0.5 * ((stretch_log_d[:, None] - centres[None, :]) / sigma) ** 2)
    weights[:, 0] = 1.0  # older trunks without a diameter
    weights[~np.isfinite(stretch_log_d)] = 1.0
    return classes, weights


def score_placements(
    stretch_xy_m: NDArray[np.float64],
    older_xy_m: NDArray[np.float64],
    settings: RegistrationSettings,
    stretch_diameters_m: NDArray[np.float64] | None = None,
    older_diameters_m: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Scores (n_rotations, n_t, n_t) of every placement of the stretch (n, 2) on the older
    trunks (m, 2), with the rotations (rad) and the translations (m, per axis) tried. With
    both trunks' diameters (m; NaN: unknown) and ``settings.diameter_log_sigma``, each trunk's
    kernel is weighted by how alike its diameter and the older trunk's are."""
    step = settings.step_m
    n_t = int(round(settings.search_m / step))
    translations = np.arange(-n_t, n_t + 1, dtype=np.float64) * step
    n_r = int(round(settings.search_deg / settings.step_deg))
    rotations = np.radians(np.arange(-n_r, n_r + 1, dtype=np.float64) * settings.step_deg)
    centre = stretch_xy_m.mean(axis=0)
    reach = float(np.max(np.hypot(*(stretch_xy_m - centre).T))) + settings.search_m + 4.0 * settings.point_sigma_m
    origin = np.minimum(older_xy_m.min(axis=0), centre - reach) - step
    far = np.maximum(older_xy_m.max(axis=0), centre + reach) + step
    shape = (int(math.ceil((far[1] - origin[1]) / step)) + 1, int(math.ceil((far[0] - origin[0]) / step)) + 1)
    sigma_d = settings.diameter_log_sigma
    if sigma_d is None or stretch_diameters_m is None or older_diameters_m is None:
        images = _kernel_image(older_xy_m, origin, shape, step, settings.point_sigma_m)[None]
        weights = np.ones((len(stretch_xy_m), 1))
    else:
        classes, weights = _diameter_weights(np.log(stretch_diameters_m), np.log(older_diameters_m), sigma_d)
        images = np.array(
            [
                _kernel_image(older_xy_m[classes == c], origin, shape, step, settings.point_sigma_m)
                for c in range(weights.shape[1])
            ]
        )
    scores = np.zeros((len(rotations), 2 * n_t + 1, 2 * n_t + 1))
    for k, angle in enumerate(rotations):
        moved = (stretch_xy_m - centre) @ _rotation(float(angle)).T + centre
        cols, rows = np.round((moved - origin) / step).astype(int).T
        for col, row, w in zip(cols, rows, weights, strict=True):
            window = images[:, row - n_t : row + n_t + 1, col - n_t : col + n_t + 1]
            scores[k] += window[0] if len(w) == 1 else np.max(w[:, None, None] * window, axis=0)
    return scores, rotations, translations


def best_and_rival(
    scores: NDArray[np.float64],
    rotations: NDArray[np.float64],
    translations: NDArray[np.float64],
    rival_distance_m: float,
) -> tuple[Placement, Placement | None]:
    """The best placement and the best one whose translation is at least ``rival_distance_m``
    from the best's (any rotation); None when the search holds no such placement."""

    def at_max(values: NDArray[np.float64]) -> Placement:
        k, i, j = np.unravel_index(int(np.argmax(values)), values.shape)
        return Placement(float(scores[k, i, j]), float(rotations[k]), (float(translations[j]), float(translations[i])))

    best = at_max(scores)
    ty, tx = np.meshgrid(translations, translations, indexing="ij")
    far = np.hypot(tx - best.translation_m[0], ty - best.translation_m[1]) >= rival_distance_m
    if not far.any():
        return best, None
    return best, at_max(np.where(far[None, :, :], scores, -np.inf))


def place(stretch_xy_m: NDArray[np.float64], placement: Placement) -> NDArray[np.float64]:
    """The stretch (n, 2) moved by ``placement``."""
    centre = stretch_xy_m.mean(axis=0)
    return (stretch_xy_m - centre) @ _rotation(placement.rotation_rad).T + centre + np.asarray(placement.translation_m)


def inlier_pairs(
    moved_xy_m: NDArray[np.float64], older_xy_m: NDArray[np.float64], distance_m: float
) -> list[tuple[int, int]]:
    """(stretch index, older index) pairs within ``distance_m``, one to one (the assignment
    with the least total distance)."""
    d = np.hypot(*(moved_xy_m[:, None, :] - older_xy_m[None, :, :]).transpose(2, 0, 1))
    cost = np.where(d <= distance_m, d, 1e6)
    rows, cols = linear_sum_assignment(cost)
    return [(int(r), int(c)) for r, c in zip(rows, cols, strict=True) if d[r, c] <= distance_m]


def register_stretch(
    stretch_xy_m: NDArray[np.float64],
    older_xy_m: NDArray[np.float64],
    settings: RegistrationSettings,
    stretch_diameters_m: NDArray[np.float64] | None = None,
    older_diameters_m: NDArray[np.float64] | None = None,
) -> tuple[Placement, Placement | None, list[tuple[int, int]], bool]:
    """Register a stretch (n, 2) onto older trunks (m, 2), with their diameters when given
    (``score_placements``): (best, rival, inlier index pairs, whether the loop closes)."""
    scores, rotations, translations = score_placements(
        stretch_xy_m, older_xy_m, settings, stretch_diameters_m, older_diameters_m
    )
    best, rival = best_and_rival(scores, rotations, translations, settings.rival_distance_m)
    pairs = inlier_pairs(place(stretch_xy_m, best), older_xy_m, settings.inlier_distance_m)
    unique = rival is None or best.score >= settings.min_score_ratio * rival.score
    return best, rival, pairs, bool(unique and len(pairs) >= settings.min_inliers)


@dataclass(frozen=True)
class TrunkSightings:
    """Per observation (n,): its trunk id (< 0: none), its keyframe index, whether it had a
    range and its bearing (rad, CCW+: > 0 left of the robot); and the map: trunk ids (m,) with
    positions (m, 2) metres."""

    observation_trunk_ids: NDArray[np.int64]
    observation_keyframes: NDArray[np.int64]
    observation_ranged: NDArray[np.bool_]
    observation_bearings_rad: NDArray[np.float64]
    trunk_ids: NDArray[np.int64]
    trunk_xy_m: NDArray[np.float64]
    trunk_diameters_m: NDArray[np.float64] | None = None  # (m,), NaN where unknown


def find_closures(
    sightings: TrunkSightings, settings: RegistrationSettings = RegistrationSettings()
) -> list[StretchRegistration]:
    """Register every stretch of the map onto the older map (see the module), in time order.
    Stretches overlap by half a window; one closes the loop only when a neighbour passes the
    test too and both pair their shared trunks with the same older ones (an alias a row or a
    vine away rarely repeats from one stretch to the next; the drift does)."""
    first, pass_ends, left = _ranged_trunks(sightings, settings)
    if not first:
        return []
    position = {int(t): p for t, p in zip(sightings.trunk_ids, sightings.trunk_xy_m, strict=True)}
    diameters = sightings.trunk_diameters_m
    diameter = {} if diameters is None else dict(zip(sightings.trunk_ids.tolist(), diameters.tolist(), strict=True))
    tried = []
    last = max(int(e[-1]) for e in pass_ends.values())
    for k0 in range(0, last + 1, max(settings.window_keyframes // 2, 1)):
        stretch = [t for t, f in first.items() if k0 <= f < k0 + settings.window_keyframes]
        # a stretch's trunks are first seen in it: their first pass cannot have ended before it
        older = [t for t, ends in pass_ends.items() if ends[0] < k0 - settings.min_gap_keyframes]
        if len(stretch) < settings.min_trunks or len(older) < settings.min_trunks:
            continue
        s_xy = np.array([position[t] for t in stretch])
        o_xy = np.array([position[t] for t in older])
        near = np.min(np.hypot(*(o_xy[:, None, :] - s_xy[None, :, :]).transpose(2, 0, 1)), axis=1)
        keep = near <= settings.search_m * math.sqrt(2.0) + settings.inlier_distance_m
        if int(np.sum(keep)) < settings.min_trunks:
            continue
        older = [t for t, k in zip(older, keep, strict=True) if k]
        s_d = o_d = None
        if diameter:
            s_d = np.array([diameter[t] for t in stretch])
            o_d = np.array([diameter[t] for t in older])
        best, rival, pairs, passed = register_stretch(s_xy, o_xy[keep], settings, s_d, o_d)
        n_left = sum(left[stretch[a]] for a, _b in pairs)
        passed = passed and min(n_left, len(pairs) - n_left) >= settings.min_inliers_per_side
        tried.append(
            (
                StretchRegistration(
                    k0, len(stretch), len(older), best, rival, [(stretch[a], older[b]) for a, b in pairs], False
                ),
                passed,
            )
        )
    out = []
    for i, (reg, passed) in enumerate(tried):
        neighbours = [tried[j] for j in (i - 1, i + 1) if 0 <= j < len(tried)]
        out.append(
            replace(reg, accepted=passed and any(ok and _agree(reg, other, settings) for other, ok in neighbours))
        )
    return out


def closure_pairs(stretches: list[StretchRegistration]) -> list[tuple[int, int]]:
    """The (trunk id, older trunk id) pairs of the stretches that closed the loop; a trunk
    paired with two different older trunks is left out."""
    targets: dict[int, set[int]] = {}
    for reg in stretches:
        if reg.accepted:
            for a, b in reg.pairs:
                targets.setdefault(a, set()).add(b)
    return sorted((a, next(iter(b))) for a, b in targets.items() if len(b) == 1)


def _agree(a: StretchRegistration, b: StretchRegistration, settings: RegistrationSettings) -> bool:
    """Whether two overlapping stretches pair their shared trunks alike (no conflict and at
    least ``min_shared_pairs`` shared pairs)."""
    if abs(a.first_keyframe - b.first_keyframe) >= settings.window_keyframes:
        return False
    pa, pb = dict(a.pairs), dict(b.pairs)
    shared = set(pa) & set(pb)
    return len(shared) >= settings.min_shared_pairs and all(pa[t] == pb[t] for t in shared)


def _ranged_trunks(sightings: TrunkSightings, settings: RegistrationSettings):
    """Per trunk with ``min_ranged_sightings`` and ``min_sightings``: its first keyframe, the
    last keyframe of each of its passes, and whether it was seen on the left (the median bearing
    of its sightings)."""
    order = np.argsort(sightings.observation_trunk_ids, kind="stable")
    ids, starts = np.unique(sightings.observation_trunk_ids[order], return_index=True)
    rows = dict(zip(ids.tolist(), np.split(order, starts[1:]), strict=True))  # observations per trunk
    first, pass_ends, left = {}, {}, {}
    for t in (int(t) for t in sightings.trunk_ids):
        sel = rows.get(t, order[:0])
        if int(np.sum(sightings.observation_ranged[sel])) < settings.min_ranged_sightings:
            continue
        if len(sel) < settings.min_sightings:
            continue
        kfs = np.sort(sightings.observation_keyframes[sel])
        first[t] = int(kfs[0])
        pass_ends[t] = np.array([kfs[g].max() for g in passes(kfs, settings.pass_gap_keyframes)])
        left[t] = bool(np.median(sightings.observation_bearings_rad[sel]) > 0)
    return first, pass_ends, left


def merge_ids(observation_trunk_ids: NDArray[np.int64], pairs: list[tuple[int, int]]) -> NDArray[np.int64]:
    """Observation trunk ids (n,) with each pair's first id replaced by its second (chains
    followed: a trunk merged into one that was itself merged ends at the oldest)."""
    target = dict(pairs)

    def root(t: int) -> int:
        seen = set()
        while t in target and t not in seen:
            seen.add(t)
            t = target[t]
        return t

    lookup = {t: root(t) for t in target}
    return np.array([lookup.get(int(t), int(t)) for t in observation_trunk_ids], np.int64)
