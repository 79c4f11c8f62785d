"""Keypoints as the paper places them: Sobel edges, then points of a 30 px lattice on the edges,
each the centre of a 100 x 30 (height x width) window that the classifier looks at.

Details the paper leaves open, and what vitrude does:

- Edges: the Sobel gradient of the grey image (3 x 3 kernels), L1 magnitude |gx| + |gy|,
  thresholded at ``edge_threshold`` (80 by default, in the kernels' units).
- Lattice: points every ``spacing_px`` (30) in both directions, the first at half a spacing
  from the top-left corner. A lattice point is a keypoint when at least ``min_edge_fraction``
  of the pixels of its spacing x spacing cell are edge pixels: a point exactly on a one-pixel
  edge would be chance.
- Borders: a window that would cross the image border is shifted inwards until it fits, so
  trunks at the image edges are still seen; windows that end up identical are kept once.
  Images smaller than a window give no keypoints.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from vitrude.config import require
from vitrude.cvarrays import i16

WINDOW_HEIGHT_PX = 100
WINDOW_WIDTH_PX = 30
LATTICE_SPACING_PX = 30


@dataclass(frozen=True)
class KeypointSettings:
    """Where windows are placed; saved with every model."""

    spacing_px: int = LATTICE_SPACING_PX
    window_height_px: int = WINDOW_HEIGHT_PX
    window_width_px: int = WINDOW_WIDTH_PX
    edge_threshold: float = 80.0
    min_edge_fraction: float = 0.03

    def __post_init__(self) -> None:
        require(
            self.spacing_px >= 1 and self.window_height_px >= 1 and self.window_width_px >= 1,
            "spacing_px, window_height_px and window_width_px must be >= 1",
        )
        require(self.edge_threshold >= 0, "edge_threshold must be >= 0 (Sobel L1 units)")
        require(0 <= self.min_edge_fraction <= 1, "min_edge_fraction must be within [0, 1]")


def sobel_l1(gray: NDArray[np.uint8]) -> NDArray[np.int16]:
    """(H, W) |Sobel x| + |Sobel y| (3 x 3) in 16-bit integers: the edge strength used for the
    keypoints (the L1 magnitude: cheaper than the L2 one and as good for a threshold)."""
    gx = cv2.Sobel(gray, cv2.CV_16S, 1, 0, ksize=3)
    gy = cv2.Sobel(gray, cv2.CV_16S, 0, 1, ksize=3)
    return i16(cv2.add(cv2.absdiff(gx, 0), cv2.absdiff(gy, 0)))  # type: ignore[call-overload]


def edge_mask(gray: NDArray[np.uint8], settings: KeypointSettings = KeypointSettings()) -> NDArray[np.bool_]:
    """(H, W) the edge pixels the lattice's keypoints are chosen on."""
    return sobel_l1(gray) > settings.edge_threshold


def lattice_keypoints(
    gray: NDArray[np.uint8],
    settings: KeypointSettings = KeypointSettings(),
    col_offset_px: int = 0,
    edges: NDArray[np.bool_] | None = None,
) -> NDArray[np.int64]:
    """(K, 2) window top-left corners (row, col) of the keypoints of a grey image; the lattice's
    columns shifted right by ``col_offset_px`` (0: the paper's lattice). ``edges``: the image's
    ``edge_mask`` when already computed (both lattices of a frame share it)."""
    if gray.ndim != 2:
        raise ValueError(f"lattice_keypoints expects a 2-D grey image, got shape {gray.shape}")
    h, w = gray.shape
    wh, ww, sp = settings.window_height_px, settings.window_width_px, settings.spacing_px
    if h < wh or w < ww:
        return np.zeros((0, 2), np.int64)
    if edges is None:
        edges = edge_mask(gray, settings)
    # fraction of edge pixels in each lattice cell (centred on the lattice point)
    rows = np.arange(sp // 2, h, sp)
    cols = np.arange(sp // 2 + col_offset_px, w, sp)
    integral = cv2.integral(edges.view(np.uint8))
    r0 = np.clip(rows - sp // 2, 0, h)[:, None]
    r1 = np.clip(rows - sp // 2 + sp, 0, h)[:, None]
    c0 = np.clip(cols - sp // 2, 0, w)[None, :]
    c1 = np.clip(cols - sp // 2 + sp, 0, w)[None, :]
    count = integral[r1, c1] - integral[r0, c1] - integral[r1, c0] + integral[r0, c0]
    keep = count >= settings.min_edge_fraction * (r1 - r0) * (c1 - c0)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    centres = np.stack([rr[keep], cc[keep]], axis=1)
    return windows_at(centres, (h, w), settings)


def windows_at(
    centres_rc: NDArray[np.int64], shape_hw: tuple[int, int], settings: KeypointSettings = KeypointSettings()
) -> NDArray[np.int64]:
    """Top-left corners of windows centred on ``centres_rc``, shifted inside the image, unique."""
    h, w = shape_hw
    wh, ww = settings.window_height_px, settings.window_width_px
    top = np.clip(centres_rc[:, 0] - wh // 2, 0, h - wh)
    left = np.clip(centres_rc[:, 1] - ww // 2, 0, w - ww)
    corners = np.stack([top, left], axis=1).astype(np.int64)
    if len(corners) == 0:
        return corners.reshape(0, 2)
    _, first = np.unique(corners, axis=0, return_index=True)
    return corners[np.sort(first)]
