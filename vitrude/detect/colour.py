"""Colour classes: every pixel's colour discretised into 8 classes, cheaply and tolerant of light.

The paper discretises "the colour space into n colours" (n = 8) without saying how. vitrude
uses hue and saturation, which change little when the light gets brighter or dimmer, and keeps
brightness only to set the achromatic pixels apart:

====  ============  =============================================================
code  name          rule (OpenCV HSV: H in 0..179 (2 deg), S and V in 0..255)
====  ============  =============================================================
0     dark          V < 50: shadows, dark bark, where hue is noise
1     bright        S < 40 and V >= 185: sky, clouds, glare
2     grey          S < 40 and 50 <= V < 185: concrete, stones, overcast sky, posts
3     red           hue in [0, 10) or [165, 180): NIR foliage behind the blue filter, red soil
4     orange        hue in [10, 20): brown soil and bark, NoIR foliage
5     yellow-green  hue in [20, 33): dry grass, sunlit bark, yellowing leaves
6     green         hue in [33, 85): foliage and grass
7     blue-violet   hue in [85, 165): sky, NoIR sky and shadows
====  ============  =============================================================

(hue bounds in OpenCV units: multiply by 2 for degrees.) The rule is a 3-D look-up table over
quantised (H, S, V), applied per pixel in a compiled loop after OpenCV's HSV conversion; the class counts on real and
simulated vineyard frames are reported in ``docs/colour_classes.md``.
"""

from __future__ import annotations

import cv2
import numba
import numpy as np
from numpy.typing import NDArray

from vitrude.cvarrays import f32

N_COLOURS = 8
COLOUR_NAMES: tuple[str, ...] = ("dark", "bright", "grey", "red", "orange", "yellow-green", "green", "blue-violet")
QUANTISER_VERSION = "hsv8-v1"

_DARK_V = 50
_GREY_S = 40
_BRIGHT_V = 185
_HUE_EDGES = (10, 20, 33, 85, 165)  # OpenCV hue units (0..179); red wraps around 0


def _hue_class(h: NDArray[np.int64]) -> NDArray[np.uint8]:
    cls = np.full(h.shape, 3, np.uint8)  # red-brown wraps around 0
    for code, (lo, hi) in zip((4, 5, 6, 7), zip(_HUE_EDGES[:-1], _HUE_EDGES[1:], strict=True), strict=True):
        cls[(h >= lo) & (h < hi)] = code
    return cls


def _build_lut() -> NDArray[np.uint8]:
    """(180, 256, 256) would be 11 MB; classes depend on S and V only through thresholds, so the
    table is (180, 2, 3): hue x (chromatic?) x (dark, mid, bright)."""
    h = np.arange(180)
    lut = np.empty((180, 2, 3), np.uint8)
    hue = _hue_class(h)
    for chromatic in (0, 1):
        for level in (0, 1, 2):
            if level == 0:
                lut[:, chromatic, level] = 0
            elif chromatic:
                lut[:, chromatic, level] = hue
            else:
                lut[:, chromatic, level] = 1 if level == 2 else 2
    return lut


_LUT = _build_lut()


def colour_classes(rgb: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """(H, W) colour class in 0..7 of each pixel of an (H, W, 3) uint8 RGB image."""
    image = np.asarray(rgb)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"colour_classes expects (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
    hsv = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2HSV)
    return _classify(hsv, _LUT, _GREY_S, _DARK_V, _BRIGHT_V)


@numba.njit(cache=True, nogil=True)
def _classify(hsv, lut, grey_s: int, dark_v: int, bright_v: int):
    rows, cols = hsv.shape[0], hsv.shape[1]
    out = np.empty((rows, cols), np.uint8)
    for r in range(rows):
        for c in range(cols):
            s = hsv[r, c, 1]
            v = hsv[r, c, 2]
            level = (1 if v >= dark_v else 0) + (1 if v >= bright_v else 0)
            out[r, c] = lut[hsv[r, c, 0], 1 if s >= grey_s else 0, level]
    return out


def excess_green(rgb: NDArray[np.uint8]) -> NDArray[np.float32]:
    """(H, W) excess green 2g - r - b of the chromaticities (r + g + b = 1): about 0 on bark,
    soil and sky, 0.1 - 0.4 on leaves (Woebbecke et al. 1995). OpenCV per-pixel transforms:
    16x faster than the numpy expression, to the bit."""
    c = rgb.astype(np.float32)
    numerator = cv2.transform(c, np.array([[-1.0, 2.0, -1.0]], np.float32))
    total = cv2.transform(c, np.array([[1.0, 1.0, 1.0]], np.float32)) + np.float32(1e-3)
    return f32(cv2.divide(numerator, total))
