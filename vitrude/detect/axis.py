"""The axis of one trunk in a frame, to the pixel: what a bearing needs and what the SVM's
30 px windows cannot give (their trunk score is flat over +- 6 px around the axis).

Within the rows where the classifier saw the trunk and a few window widths around its column,
each band of ``band_px`` rows votes for the middle of its strongest pair of opposite vertical
edges (the two sides of the trunk, darker or brighter than what is behind it); a line through
the votes, found by exhaustive RANSAC over pairs of bands (trunks lean: at most ``max_slope``
px per px) and refined by a weighted least-squares fit to its inliers, is the axis.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class AxisSettings:
    band_px: int = 20  # rows per vote
    min_width_px: int = 3  # narrowest trunk side-to-side
    max_slope: float = 0.2  # |du/dv| of a leaning trunk (about 11 degrees)
    inlier_px: float = 3.0  # a band agrees with a line when its middle is this close
    min_support: int = 2  # bands on the line for an axis (else the trunk is not confirmed)
    min_edge: float = 60.0  # weakest side edge of a vote, band-mean Sobel units (a 10-grey step is 40)
    max_shift_px: float = 30.0  # the axis lies this close to the classifier's column
    max_inner_edge: float = 0.7  # an edge inside a pair this strong (vs its sides) splits it: two trunks
    polarity: str = "dark"  # trunks darker than what is behind them ('dark'), brighter, or 'either'


@dataclass(frozen=True)
class TrunkAxis:
    """A fitted trunk axis: column ``u_px`` at row ``v_px`` (the lowest supporting band),
    ``slope`` du/dv, ``support`` bands on it and the rows ``v_top_px`` .. ``v_px`` it spans."""

    u_px: float
    v_px: float
    slope: float
    support: int
    v_top_px: float

    def u_at(self, v_px: float) -> float:
        return self.u_px + self.slope * (v_px - self.v_px)


@functools.lru_cache(maxsize=8)
def _pair_geometry(n: int) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]]:
    """For n columns: (n, n) left and right column of every pair, and the (n, n, n) mask of the
    columns strictly inside each pair (one column in from both edges). Built once per width:
    every group of every frame has the same search width."""
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    k = np.arange(n)
    between = (k[None, None, :] > i[:, :, None] + 1) & (k[None, None, :] < j[:, :, None] - 1)
    for a in (i, j, between):
        a.flags.writeable = False
    return i, j, between


def band_votes(
    gx: NDArray[np.float32],
    u0: float,
    top: int,
    bottom: int,
    half_px: int,
    settings: AxisSettings = AxisSettings(),
    exclude: tuple[TrunkAxis, ...] = (),
    exclude_px: float = 6.0,
) -> NDArray[np.float64]:
    """(B, 3) votes (row, middle column, strength) of the bands of rows ``top``..``bottom`` of a
    horizontal-gradient image ``gx`` (H, W), searched within ``u0 +- half_px``; strength is the
    weaker edge of the best pair, in gradient units. Pairs whose middle lies within
    ``exclude_px`` of an ``exclude`` axis (a trunk already found) do not vote."""
    h, w = gx.shape
    c0, c1 = int(max(0, np.floor(u0 - half_px))), int(min(w, np.ceil(u0 + half_px) + 1))
    n = c1 - c0
    if n < settings.min_width_px + 2:
        return np.zeros((0, 3))
    i, j, between = _pair_geometry(n)
    sep = j - i
    mid = c0 + 0.5 * (i + j)
    pair_ok = (sep >= settings.min_width_px) & (sep <= 2 * half_px) & (np.abs(mid - u0) <= settings.max_shift_px)
    votes = []
    band = settings.band_px
    for r0 in range(max(0, top), min(h, bottom) - band // 2, band):
        r1 = min(h, r0 + band)
        p = gx[r0:r1, c0:c1].mean(axis=0)
        if settings.polarity == "dark":  # falling edge on the left, rising on the right
            opposite = (p[:, None] < 0) & (p[None, :] > 0)
        elif settings.polarity == "bright":
            opposite = (p[:, None] > 0) & (p[None, :] < 0)
        else:
            opposite = (p[:, None] * p[None, :]) < 0
        allowed = pair_ok & opposite
        if settings.polarity != "either":  # a trunk's inside holds no edge as strong as its sides
            inner = np.where(between, np.abs(p)[None, None, :], 0.0).max(axis=2)
            allowed &= inner < settings.max_inner_edge * np.minimum(np.abs(p)[:, None], np.abs(p)[None, :])
        for axis in exclude:
            allowed &= np.abs(mid - axis.u_at(0.5 * (r0 + r1 - 1))) > exclude_px
        strength = np.where(allowed, np.minimum(np.abs(p)[:, None], np.abs(p)[None, :]), 0.0)
        k = int(np.argmax(strength))
        if strength.flat[k] >= settings.min_edge:
            votes.append((0.5 * (r0 + r1 - 1), float(mid.flat[k]), float(strength.flat[k])))
    return np.array(votes, np.float64).reshape(-1, 3)


def fit_axis(votes: NDArray[np.float64], settings: AxisSettings = AxisSettings()) -> TrunkAxis | None:
    """The line through the most (strength-weighted) votes; None below ``min_support`` bands."""
    if len(votes) < settings.min_support:
        return None
    v, u, s = votes[:, 0], votes[:, 1], votes[:, 2]
    best_weight, best = -1.0, None
    for a in range(len(v)):
        for b in range(a + 1, len(v)):
            slope = (u[b] - u[a]) / (v[b] - v[a])
            if abs(slope) > settings.max_slope:
                continue
            inliers = np.abs(u - (u[a] + slope * (v - v[a]))) <= settings.inlier_px
            weight = float(s[inliers].sum())
            if weight > best_weight:
                best_weight, best = weight, inliers
    if best is None or best.sum() < settings.min_support:
        return None
    vi, ui, si = v[best], u[best], s[best]
    v_low = float(vi.max())
    design = np.stack([np.ones(len(vi)), vi - v_low], axis=1) * np.sqrt(si)[:, None]
    intercept, slope = np.linalg.lstsq(design, ui * np.sqrt(si), rcond=None)[0]
    slope = float(np.clip(slope, -settings.max_slope, settings.max_slope))
    return TrunkAxis(float(intercept), v_low, slope, int(best.sum()), float(vi.min()))
