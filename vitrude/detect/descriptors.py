"""The paper's two window descriptors, L1-normalised, for all windows of a frame in one pass.

- *hLBP by colour*: one histogram of uniform LBP(8,2) codes per colour class:
  59 x 8 = 472 bins (bin = colour * 59 + code).
- *hLBP plus colour*: a histogram of the 256 full LBP(8,2) codes followed by a histogram of the
  8 colour classes: 256 + 8 = 264 bins.

Each half of *hLBP plus colour* sums to 1/2, so the whole descriptor sums to 1; *hLBP by colour*
sums to 1. LBP codes and colours are computed once per frame and the windows' histograms are
counted together with a single ``bincount``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numba
import numpy as np
from numpy.typing import NDArray

from vitrude.config import require
from vitrude.cvarrays import u8
from vitrude.detect.colour import N_COLOURS, QUANTISER_VERSION, colour_classes
from vitrude.detect.lbp import lbp_codes, n_codes

DescriptorName = Literal["by-colour", "plus-colour"]


@dataclass(frozen=True)
class DescriptorSettings:
    """Everything that defines a descriptor; a model file carries it and checks it on load."""

    name: DescriptorName = "plus-colour"
    lbp_points: int = 8
    lbp_radius: float = 2.0
    n_colours: int = N_COLOURS
    colour_quantiser: str = QUANTISER_VERSION

    def __post_init__(self) -> None:
        require(self.name in ("by-colour", "plus-colour"), "name must be 'by-colour' or 'plus-colour'")
        require(1 <= self.lbp_points <= 16, "lbp_points must be within 1..16 (the codes are 16-bit)")
        require(self.lbp_radius > 0 and self.n_colours >= 1, "lbp_radius must be > 0 and n_colours >= 1")

    @property
    def lbp_method(self) -> str:
        return "nri_uniform" if self.name == "by-colour" else "default"

    @property
    def n_features(self) -> int:
        codes = n_codes(self.lbp_points, self.lbp_method)  # type: ignore[arg-type]
        return codes * self.n_colours if self.name == "by-colour" else codes + self.n_colours


@dataclass(frozen=True)
class CodeMaps:
    """Per-pixel LBP codes and colour classes of one image."""

    lbp: NDArray[np.uint16]
    colour: NDArray[np.uint8]


def code_maps(rgb: NDArray[np.uint8], settings: DescriptorSettings, gray: NDArray[np.uint8] | None = None) -> CodeMaps:
    """LBP codes (of the grey image) and colour classes for every pixel of an RGB image."""
    import cv2

    if gray is None:
        gray = u8(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
    lbp = lbp_codes(gray, settings.lbp_points, settings.lbp_radius, settings.lbp_method)  # type: ignore[arg-type]
    return CodeMaps(lbp=lbp, colour=colour_classes(rgb))


@numba.njit(cache=True, nogil=True)
def _add_block(counts, lbp, colour, r0, r1, c0, c1, n_lbp: int, by_colour: bool, sign: int):  # pragma: no cover
    """Add ``sign`` times the codes of rows r0..r1, columns c0..c1 to the histogram ``counts``."""
    for r in range(r0, r1):
        for c in range(c0, c1):
            if by_colour:
                counts[colour[r, c] * n_lbp + lbp[r, c]] += sign
            else:
                counts[lbp[r, c]] += sign
                counts[n_lbp + colour[r, c]] += sign


@numba.njit(cache=True, nogil=True)
def _window_histograms(lbp, colour, corners, order, wh: int, ww: int, n_lbp: int, by_colour: bool, n_feat: int):
    """(K, n_feat) normalised histograms of the windows at ``corners`` (K, 2), visited in
    ``order``: a window overlapping the one before it on the same rows (or the same columns)
    is that one's counts with the columns (rows) it leaves taken out and those it enters put
    in; else counted whole. Counts are integers: the same histograms in any order."""
    k = corners.shape[0]
    out = np.zeros((k, n_feat), np.float64)
    counts = np.zeros(n_feat, np.int64)
    scale = 1.0 / (wh * ww) if by_colour else 0.5 / (wh * ww)
    pr, pc = -1, -1
    for m in range(k):
        i = order[m]
        r0, c0 = corners[i, 0], corners[i, 1]
        if m > 0 and r0 == pr and pc < c0 < pc + ww:  # moved right along the same rows
            _add_block(counts, lbp, colour, r0, r0 + wh, pc, c0, n_lbp, by_colour, -1)
            _add_block(counts, lbp, colour, r0, r0 + wh, pc + ww, c0 + ww, n_lbp, by_colour, 1)
        elif m > 0 and c0 == pc and pr < r0 < pr + wh:  # moved down the same columns
            _add_block(counts, lbp, colour, pr, r0, c0, c0 + ww, n_lbp, by_colour, -1)
            _add_block(counts, lbp, colour, pr + wh, r0 + wh, c0, c0 + ww, n_lbp, by_colour, 1)
        elif not (m > 0 and r0 == pr and c0 == pc):
            counts[:] = 0
            _add_block(counts, lbp, colour, r0, r0 + wh, c0, c0 + ww, n_lbp, by_colour, 1)
        for f in range(n_feat):
            out[i, f] = counts[f] * scale
        pr, pc = r0, c0
    return out


def window_descriptors(
    maps: CodeMaps, corners_rc: NDArray[np.int64], window_hw: tuple[int, int], settings: DescriptorSettings
) -> NDArray[np.float64]:
    """(K, n_features) L1-normalised descriptors of the windows with top-left ``corners_rc``."""
    corners = np.ascontiguousarray(corners_rc, dtype=np.int64).reshape(-1, 2)
    wh, ww = window_hw
    h, w = maps.lbp.shape
    if len(corners) and (corners.min() < 0 or corners[:, 0].max() + wh > h or corners[:, 1].max() + ww > w):
        raise ValueError(f"windows of {wh}x{ww} at these corners do not fit a {h}x{w} image")
    by_colour = settings.name == "by-colour"
    n_lbp = n_codes(settings.lbp_points, settings.lbp_method)  # type: ignore[arg-type]
    return _window_histograms(
        maps.lbp, maps.colour, corners, _visit_order(corners, wh, ww), wh, ww, n_lbp, by_colour, settings.n_features
    )


def _visit_order(corners: NDArray[np.int64], wh: int, ww: int) -> NDArray[np.int64]:
    """The order ``_window_histograms`` counts the windows (K, 2) in: along the rows (windows
    sliding sideways: the fine scan's) or down the columns (a lattice's windows, taller than its
    spacing), whichever leaves fewer pixels to count."""
    if len(corners) < 2:
        return np.arange(len(corners), dtype=np.int64)
    orders = []
    for major, minor, span, other in ((0, 1, ww, wh), (1, 0, wh, ww)):
        order = np.lexsort((corners[:, minor], corners[:, major]))
        a, b = corners[order[:-1]], corners[order[1:]]
        step = b[:, minor] - a[:, minor]
        slides = (a[:, major] == b[:, major]) & (step > 0) & (step < span)
        pixels = np.where(slides, 2 * step * other, wh * ww).sum()
        orders.append((int(pixels), order))
    return min(orders, key=lambda o: o[0])[1].astype(np.int64)


def patch_descriptors(patches: NDArray[np.uint8], margin_px: int, settings: DescriptorSettings) -> NDArray[np.float64]:
    """(N, n_features) descriptors of (N, h + 2m, w + 2m, 3) patches whose inner h x w part is
    the window; the margin gives the LBP its real neighbours, as in a whole frame."""
    n, ph, pw = patches.shape[:3]
    wh, ww = ph - 2 * margin_px, pw - 2 * margin_px
    out = np.empty((n, settings.n_features))
    corner = np.array([[margin_px, margin_px]], np.int64)
    for i in range(n):
        out[i] = window_descriptors(code_maps(patches[i], settings), corner, (wh, ww), settings)[0]
    return out
