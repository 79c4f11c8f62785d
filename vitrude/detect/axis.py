"""The axis of one trunk in a frame, to the pixel: what a bearing needs and what the SVM's
30 px windows cannot give (their trunk score is flat over +- 6 px around the axis).

Within the rows where the classifier saw the trunk and a few window widths around its column,
each band of ``band_px`` rows votes for the middle of its strongest pair of opposite vertical
edges (the two sides of the trunk, darker or brighter than what is behind it); a line through
the votes, found by exhaustive RANSAC over pairs of bands (trunks lean: at most ``max_slope``
px per px) and refined by a weighted least-squares fit to its inliers, is the axis.

A trunk lit from the camera's side has no such pair: its lit side is as bright as what is behind
it. ``texture_extent`` widens the axis from the pair (then its shadow strip) over the columns
beside it whose bark texture and colour say they are the same trunk.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from vitrude.config import require


@dataclass(frozen=True)
class AxisSettings:
    band_px: int = 20  # rows per vote
    min_width_px: int = 3  # narrowest trunk side-to-side
    max_slope: float = 0.2  # |du/dv| of a leaning trunk (about 11 degrees)
    inlier_px: float = 3.0  # a band agrees with a line when its middle is this close
    min_support: int = 2  # bands on the line for an axis (else the trunk is not confirmed)
    min_edge: float = 40.0  # weakest side edge of a vote, band-mean Sobel units (a sharp 10-grey step is 40)
    max_shift_px: float = 30.0  # the axis lies this close to the classifier's column
    max_inner_edge: float = 0.7  # an edge inside a pair this strong (vs its sides) splits it: two trunks
    max_foliage: float = 0.15  # a pair's inside is leaves above this mean excess green (1: no test)
    width_tolerance: float = 0.4  # > 0: bands on one axis are this fraction (or 2 px) as wide as each other
    max_gap_bands: int = 1  # an axis's bands follow each other but for gaps of this many bands
    polarity: str = "dark"  # trunks darker than what is behind them ('dark'), brighter, or 'either'

    def __post_init__(self) -> None:
        require(self.band_px >= 1 and self.min_width_px >= 1, "band_px and min_width_px must be >= 1")
        require(self.min_support >= 1, "min_support must be >= 1 (bands on an axis)")
        require(self.max_slope >= 0 and self.inlier_px > 0, "max_slope must be >= 0 and inlier_px > 0")
        require(self.max_shift_px >= 0 and self.max_gap_bands >= 0, "max_shift_px and max_gap_bands must be >= 0")
        require(self.polarity in ("dark", "bright", "either"), "polarity must be 'dark', 'bright' or 'either'")


@dataclass(frozen=True)
class TrunkAxis:
    """A fitted trunk axis: column ``u_px`` at row ``v_px`` (the lowest supporting band),
    ``slope`` du/dv, ``support`` bands on it, the rows ``v_top_px`` .. ``v_px`` it spans and
    ``width_px``, the median side-to-side distance of its bands."""

    u_px: float
    v_px: float
    slope: float
    support: int
    v_top_px: float
    width_px: float = 0.0

    def u_at(self, v_px: float | NDArray[np.float64]) -> float | NDArray[np.float64]:
        """The axis's column at row(s) ``v_px`` (a float or an array of rows)."""
        return self.u_px + self.slope * (v_px - self.v_px)


def band_votes(
    gx: NDArray[np.float32],
    u0: float,
    top: int,
    bottom: int,
    half_px: int,
    settings: AxisSettings = AxisSettings(),
    exclude: tuple[TrunkAxis, ...] = (),
    overlap_px: float = 2.0,
    foliage: NDArray[np.float32] | None = None,
) -> NDArray[np.float64]:
    """(B, 4) votes (row, middle column, strength, width) of the bands of rows ``top``..``bottom``
    of a horizontal-gradient image ``gx`` (H, W), searched within ``u0 +- half_px``; strength is
    the weaker edge of the best pair, in gradient units, width the distance between its edges.
    Pairs that overlap an ``exclude`` axis (a trunk already found, as wide as its ``width_px``)
    by more than ``overlap_px`` do not vote; with ``foliage`` (H, W excess green) neither do
    pairs whose inside is leaves. The pairs of each band searched by a compiled loop (``_best_pairs``)."""
    h, w = gx.shape
    c0, c1 = int(max(0, np.floor(u0 - half_px))), int(min(w, np.ceil(u0 + half_px) + 1))
    n = c1 - c0
    band = settings.band_px
    starts = np.arange(max(0, top), min(h, bottom) - band // 2, band)
    if n < settings.min_width_px + 2 or len(starts) == 0:
        return np.zeros((0, 4))
    ends = np.minimum(starts + band, h)
    rows_v = 0.5 * (starts + ends - 1)
    p = _band_means(gx, starts, ends, c0, c1)  # (B, n)
    if foliage is None:
        q = np.zeros((len(starts), 0))
    else:  # per band, the running sum of excess green over the columns: a pair's inside mean
        q = _running_sums(_band_means(foliage, starts, ends, c0, c1))
    excluded_u = np.array([np.asarray(axis.u_at(rows_v)) for axis in exclude]).reshape(len(exclude), len(starts))
    excluded_w = np.array([axis.width_px for axis in exclude], np.float64)
    mid, width, strength = _best_pairs(
        p,
        q,
        excluded_u,
        excluded_w,
        c0,
        float(u0),
        int(half_px),
        int(settings.min_width_px),
        float(settings.max_shift_px),
        _POLARITY_CODES[settings.polarity],
        float(settings.max_inner_edge),
        float(settings.max_foliage),
        float(overlap_px),
    )
    keep = strength >= settings.min_edge
    return np.stack([rows_v[keep], mid[keep], strength[keep], width[keep]], axis=1).reshape(-1, 4)


_POLARITY_CODES = {"dark": 0, "bright": 1, "either": 2}


@numba.njit(cache=True, nogil=True)
def _best_pairs(
    p, q, excluded_u, excluded_w, c0, u0, half_px, min_width, max_shift, polarity, max_inner, max_foliage, overlap
):  # pragma: no cover - compiled
    """Per band b of the band means ``p`` (B, n): the middle column, width and strength (the
    weaker side) of the strongest allowed pair of opposite edges (i, j), i < j; strength 0 where
    none is allowed. ``q`` (B, n + 1): running sums of excess green (no columns: no foliage
    test); ``excluded_u`` (E, B), ``excluded_w`` (E,): axes whose pairs may not overlap by more
    than ``overlap`` px. The first strongest pair in (i, j) order wins, as numpy's argmax."""
    n_bands, n = p.shape
    mid_out = np.empty(n_bands)
    width_out = np.empty(n_bands)
    strength_out = np.empty(n_bands)
    for b in range(n_bands):
        best, best_i, best_j = 0.0, 0, 0
        for i in range(n):
            left = p[b, i]
            if (polarity == 0 and not left < 0) or (polarity == 1 and not left > 0):
                continue
            inner = 0.0  # the strongest edge at columns i + 2 .. j - 2
            for j in range(i + 1, n):
                if j - 2 >= i + 2:
                    inner = max(inner, abs(p[b, j - 2]))
                sep = j - i
                if sep > 2 * half_px:
                    break
                if sep < min_width:
                    continue
                mid = c0 + 0.5 * (i + j)
                if not abs(mid - u0) <= max_shift:
                    continue
                right = p[b, j]
                if polarity == 0:
                    opposite = right > 0
                elif polarity == 1:
                    opposite = right < 0
                else:
                    opposite = left * right < 0
                if not opposite:
                    continue
                sides = min(abs(left), abs(right))
                if sides <= best:
                    continue
                if polarity != 2 and not inner < max_inner * sides:
                    continue
                clear = True
                for e in range(excluded_u.shape[0]):
                    if not abs(mid - excluded_u[e, b]) >= 0.5 * (sep + excluded_w[e]) - overlap:
                        clear = False
                        break
                if not clear:
                    continue
                if q.shape[1] > 0 and not (q[b, j] - q[b, i + 1]) / max(j - i - 1, 1) <= max_foliage:
                    continue
                best, best_i, best_j = sides, i, j
        mid_out[b] = c0 + 0.5 * (best_i + best_j)
        width_out[b] = float(best_j - best_i)
        strength_out[b] = best
    return mid_out, width_out, strength_out


@numba.njit(cache=True, nogil=True)
def _band_means(image, starts, ends, c0, c1):  # pragma: no cover - compiled
    """(B, c1 - c0) the mean of each band of rows ``starts[b]..ends[b]`` (consecutive bands,
    ascending) over columns c0..c1 of ``image`` (H, W): running sums down each column in float64
    from ``starts[0]``, differenced at the bands' ends."""
    n_bands, n = len(starts), c1 - c0
    first = starts[0]
    cum = np.zeros((ends[-1] - first + 1, n))
    for r in range(first, ends[-1]):
        for k in range(n):
            cum[r - first + 1, k] = cum[r - first, k] + np.float64(image[r, c0 + k])
    out = np.empty((n_bands, n))
    for b in range(n_bands):
        s, e = starts[b] - first, ends[b] - first
        for k in range(n):
            out[b, k] = (cum[e, k] - cum[s, k]) / (e - s)
    return out


@numba.njit(cache=True, nogil=True)
def _running_sums(values):  # pragma: no cover - compiled
    """(B, n + 1) per row the running sum of ``values`` (B, n), from 0."""
    out = np.zeros((values.shape[0], values.shape[1] + 1))
    for b in range(values.shape[0]):
        for k in range(values.shape[1]):
            out[b, k + 1] = out[b, k] + values[b, k]
    return out


def fit_axis(votes: NDArray[np.float64], settings: AxisSettings = AxisSettings()) -> TrunkAxis | None:
    """The line through the most (strength-weighted) votes (B, 4) of ``band_votes``; None below
    ``min_support`` bands."""
    if len(votes) < settings.min_support:
        return None
    v, u, s, wd = np.ascontiguousarray(votes.T)
    best = _best_line(
        v,
        u,
        s,
        wd,
        float(settings.max_slope),
        float(settings.inlier_px),
        float(settings.width_tolerance),
        float((settings.max_gap_bands + 1) * settings.band_px),
    )
    if best.sum() < settings.min_support:  # none when no pair gave a line (min_support >= 1)
        return None
    vi, ui, si = v[best], u[best], s[best]
    v_low = float(vi.max())
    design = np.stack([np.ones(len(vi)), vi - v_low], axis=1) * np.sqrt(si)[:, None]
    intercept, slope = np.linalg.lstsq(design, ui * np.sqrt(si), rcond=None)[0]
    slope = float(np.clip(slope, -settings.max_slope, settings.max_slope))
    width = float(np.median(votes[best, 3]))
    return TrunkAxis(float(intercept), v_low, slope, int(best.sum()), float(vi.min()), width)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _best_line(v, u, s, wd, max_slope, inlier_px, width_tolerance, max_step):  # pragma: no cover - compiled
    """Exhaustive RANSAC over pairs of votes (rows ``v``, columns ``u``, strengths ``s``,
    widths ``wd``, each (B,)): the (B,) inliers of the heaviest line (its inliers' heaviest
    run of bands, ``_heaviest_run``; none when no pair gives one). Pairs in (a, b) order; a
    later pair wins only when strictly heavier."""
    n = len(v)
    best = np.zeros(n, np.bool_)
    best_weight = -1.0
    inliers = np.empty(n, np.bool_)
    for a in range(n):
        for b in range(a + 1, n):
            slope = (u[b] - u[a]) / (v[b] - v[a])
            if abs(slope) > max_slope:
                continue
            w_ab, tol = 0.0, 0.0
            if width_tolerance > 0:
                w_ab = 0.5 * (wd[a] + wd[b])
                tol = max(2.0, width_tolerance * w_ab)
                if abs(wd[a] - wd[b]) > tol:
                    continue
            for k in range(n):
                inliers[k] = abs(u[k] - (u[a] + slope * (v[k] - v[a]))) <= inlier_px
                if width_tolerance > 0:
                    inliers[k] = inliers[k] and abs(wd[k] - w_ab) <= tol
            run = _heaviest_run(v, s, inliers, max_step)
            weight = 0.0
            for k in range(n):
                if run[k]:
                    weight += s[k]
            if weight > best_weight:
                best_weight, best = weight, run
    return best


@numba.njit(cache=True, nogil=True)
def _heaviest_run(v, s, inliers, max_step):  # pragma: no cover - compiled
    """The inliers (B,) of the heaviest run of bands whose rows follow each other within
    ``max_step``; the first of equally heavy runs."""
    idx = np.nonzero(inliers)[0]
    idx = idx[np.argsort(v[idx])]
    out = np.zeros(len(inliers), np.bool_)
    best_weight, best_start, best_end = -1.0, 0, 0
    start, weight = 0, 0.0
    for m in range(len(idx) + 1):
        if m == len(idx) or (m > 0 and v[idx[m]] - v[idx[m - 1]] > max_step + 1e-9):
            if weight > best_weight:
                best_weight, best_start, best_end = weight, start, m
            start, weight = m, 0.0
        if m < len(idx):
            weight += s[idx[m]]
    for m in range(best_start, best_end):
        out[idx[m]] = True
    return out


def base_row(
    gx: NDArray[np.float32], axis: TrunkAxis, max_extend_px: int = 80, drop: float = 0.35, run_px: int = 4
) -> float | None:
    """The row where the trunk of ``axis`` ends below its lowest band: going down from the
    band's middle along the axis, the first of ``run_px`` rows in a row where the weaker of the
    two side edges (at +- half the axis's width, best of +- 1 px) falls below ``drop`` of its
    median over the rows above. None when the trunk runs out of the image or the search."""
    h, w = gx.shape
    half = max(axis.width_px / 2.0, 1.5)
    v0 = int(round(axis.v_px))
    v1 = min(h, v0 + max_extend_px)
    if v1 - v0 < run_px + 2:
        return None
    rows = np.arange(max(0, int(axis.v_top_px)), v1)
    centre = axis.u_at(rows)
    strength = np.zeros(len(rows))
    for off in (-1, 0, 1):
        left = np.clip(np.round(centre - half + off).astype(int), 0, w - 1)
        right = np.clip(np.round(centre + half + off).astype(int), 0, w - 1)
        for dl in (-1, 0, 1):
            li = np.clip(left + dl, 0, w - 1)
            s = np.minimum(-gx[rows, li], gx[rows, right])
            strength = np.maximum(strength, s)
    above = strength[rows < v0]
    if len(above) < 5:
        return None
    level = drop * float(np.median(above))
    weak = strength < level
    below = np.nonzero(rows >= v0)[0]
    for i in below[: len(below) - run_px + 1]:
        if weak[i : i + run_px].all():
            return float(rows[i])
    return None


@dataclass(frozen=True)
class ExtentSettings:
    """How far a trunk reaches beyond its grey edge pair (``texture_extent``). A trunk lit from
    the camera's side is as bright as what is behind it on its lit side: its grey edge pair is
    only the dark strip on its shadow side (3-5 px of a 10-20 px trunk in the simulator). Its lit
    side is told by its bark: more textured than the bank behind, and the strip's colour."""

    search_px: int = 20  # the lit side is looked for this far beyond the edge pair
    outside_px: int = 5  # the background's texture is measured over this many columns
    min_ratio: float = 1.5  # the lit side's texture is this many times the background's, both sides
    colour_margin: float = 1.0  # its colour is this many times nearer the shadow strip's than the background's
    min_rows_px: int = 0  # axes shorter than this (lowest to highest band) are left as they are

    def __post_init__(self) -> None:
        require(self.search_px >= 2 and self.outside_px >= 1, "search_px must be >= 2 and outside_px >= 1")
        require(self.min_ratio > 0 and self.colour_margin > 0, "min_ratio and colour_margin must be > 0")


def aligned_profile(image: NDArray[np.float32], axis: TrunkAxis, band_px: int, offsets: NDArray[np.int64]):
    """(len(offsets), C) the mean over the axis's rows (its bands' span) of an (H, W, C) image
    at each column offset from the axis (nearest pixel), NaN where no row is inside the image."""
    h, w = image.shape[:2]
    v0 = max(0, int(np.floor(axis.v_top_px - band_px / 2)))
    v1 = min(h, int(np.ceil(axis.v_px + band_px / 2)))
    rows = np.arange(v0, v1)
    out = np.full((len(offsets), image.shape[2]), np.nan)
    if len(rows) == 0:
        return out
    cols = np.round(np.asarray(axis.u_at(rows))[:, None] + offsets[None, :]).astype(np.int64)
    inside = (cols >= 0) & (cols < w)
    values = image[rows[:, None], np.clip(cols, 0, w - 1)]  # (R, n, C)
    count = inside.sum(axis=0)
    total = np.einsum("rn,rnc->nc", inside.astype(np.float32), values, dtype=np.float64)
    np.divide(total, count[:, None], out=out, where=count[:, None] > 0)
    return out


def texture_extent(
    bark_images: NDArray[np.float32],
    axis: TrunkAxis,
    band_px: int,
    settings: ExtentSettings = ExtentSettings(),
) -> TrunkAxis:
    """``axis`` widened over a lit side. ``bark_images`` (H, W, 3): the texture (|vertical
    difference| of the grey frame) and a*, b* of the blurred frame, each averaged over the axis's
    rows at every column offset from it. Beyond one side of the edge pair, the run of columns up
    to the one where the texture falls most against the next ``outside_px``, kept when it is bark:
    its mean texture ``min_ratio`` times the background's beyond it and beyond the pair's other
    side, and its colour nearer the pair's inside (the same bark in shadow) than the
    background's beyond it (by ``colour_margin``). The axis unchanged when no side is, when
    it spans fewer than ``min_rows_px`` rows or the search leaves the image."""
    s, m = settings.search_px, settings.outside_px
    if axis.v_px - axis.v_top_px < settings.min_rows_px:
        return axis
    half = axis.width_px / 2.0
    reach = int(np.ceil(half)) + s + m
    offsets = np.arange(-reach, reach + 1)
    profile = aligned_profile(bark_images, axis, band_px, offsets)
    if np.isnan(profile).any():
        return axis  # the search reaches out of the image
    tex, ab = profile[:, 0], profile[:, 1:]

    centre = reach  # index of offset 0
    inner_half = max(int(np.floor(half)) - 1, 0)
    shadow = ab[centre - inner_half : centre + inner_half + 1].mean(axis=0)  # the pair's inside
    tex_sum = np.concatenate([[0.0], np.cumsum(tex)])
    ab_sum = np.concatenate([np.zeros((1, 2)), np.cumsum(ab, axis=0)])
    lengths = np.arange(2, s + 1)
    best_score, best_far, best_side = -np.inf, 0, 0
    for side in (1, -1):
        edge = centre + side * int(round(half))  # the pair's edge on this side
        other = centre - side * int(round(half))
        beyond = (other - m, other) if side > 0 else (other + 1, other + m + 1)  # the other side's background
        far = edge + side * lengths
        lo, hi = (edge + 1, far + 1) if side > 0 else (far, edge)  # the run: the pair's edge to far
        out_lo, out_hi = (far + 1, far + m + 1) if side > 0 else (far - m, far)  # the m columns beyond it
        level = (tex_sum[hi] - tex_sum[lo]) / lengths
        outside = (tex_sum[out_hi] - tex_sum[out_lo]) / m
        background = (tex_sum[beyond[1]] - tex_sum[beyond[0]]) / m
        bark = (ab_sum[hi] - ab_sum[lo]) / lengths[:, None]
        ground = (ab_sum[out_hi] - ab_sum[out_lo]) / m
        ok = level >= settings.min_ratio * np.maximum(outside, background)
        ok &= np.linalg.norm(bark - shadow, axis=1) < settings.colour_margin * np.linalg.norm(bark - ground, axis=1)
        score = np.where(ok, level - outside, -np.inf)
        k = int(np.argmax(score))
        if score[k] > best_score:
            best_score, best_far, best_side = float(score[k]), int(far[k]), side
    if not np.isfinite(best_score):
        return axis
    near_edge = -best_side * half
    far_edge = float(offsets[best_far]) + 0.5 * best_side
    return dataclasses.replace(axis, u_px=axis.u_px + 0.5 * (near_edge + far_edge), width_px=abs(far_edge - near_edge))
