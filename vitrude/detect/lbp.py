"""Local binary patterns, LBP(P, R) with bilinear interpolation of the off-grid neighbours.

Two variants, as the paper uses them:

- ``"default"``: the full 2**P codes (256 for P = 8), used by *hLBP plus colour*;
- ``"nri_uniform"``: non-rotation-invariant uniform patterns, P (P - 1) + 3 codes (59 for
  P = 8; the paper's LBP^u_{8,2}), used by *hLBP by colour*.

The definition is scikit-image's ``local_binary_pattern`` exactly, ties included: neighbour p
sits at (r - R sin(2 pi p / P), c + R cos(2 pi p / P)) rounded to 5 decimals, its grey level is
bilinearly interpolated in float64 with zeros outside the image, and bit p is set when
``neighbour - centre >= 0``. A neighbour exactly as bright as the centre sets its bit, and the
floating-point rounding of the interpolation is reproduced operation for operation, so the
codes agree with scikit-image's on every pixel. The implementation is a compiled loop (numba),
about 50x faster than scikit-image's.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numba
import numpy as np
from numpy.typing import NDArray

LbpMethod = Literal["default", "nri_uniform"]
LBP_METHODS: tuple[str, ...] = ("default", "nri_uniform")


def n_codes(points: int, method: LbpMethod) -> int:
    """Number of distinct codes: 2**P (default) or P (P - 1) + 3 (nri_uniform)."""
    return 2**points if method == "default" else points * (points - 1) + 3


def neighbour_offsets(points: int, radius: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(P,) row and column offsets of the sampling points (scikit-image's convention)."""
    angles = 2 * np.pi * np.arange(points, dtype=np.float64) / points
    return np.round(-radius * np.sin(angles), 5), np.round(radius * np.cos(angles), 5)


def uniform_lut(points: int) -> NDArray[np.int32]:
    """Map from the default code to the nri_uniform code, (2**P,)."""
    lut = np.empty(2**points, np.int32)
    for code in range(2**points):
        bits = [(code >> i) & 1 for i in range(points)]
        changes = sum(abs(bits[i] - bits[i + 1]) for i in range(points - 1))
        if changes > 2:
            lut[code] = points * (points - 1) + 2
            continue
        n_ones = sum(bits)
        if n_ones == 0:
            lut[code] = 0
        elif n_ones == points:
            lut[code] = points * (points - 1) + 1
        else:
            first_one = bits.index(1)
            first_zero = bits.index(0)
            rot = n_ones - first_zero if first_one == 0 else points - first_one
            lut[code] = 1 + (n_ones - 1) * points + rot
    return lut


@numba.njit(cache=True, nogil=True)
def _pixel(image, r: int, c: int) -> float:
    if r < 0 or c < 0 or r >= image.shape[0] or c >= image.shape[1]:
        return 0.0
    return float(image[r, c])


@numba.njit(cache=True, nogil=True)
def _lbp_border(image, out, rp, cp, reach: int) -> None:
    """Codes of the pixels within ``reach`` of the border (neighbours outside read as 0)."""
    rows, cols = image.shape
    n = rp.shape[0]
    for r in range(rows):
        step = 1 if (r < reach or r >= rows - reach) else max(cols - 2 * reach, 1)
        c = 0
        while c < cols:
            centre = float(image[r, c])
            code = 0
            for i in range(n):
                rr = r + rp[i]
                cc = c + cp[i]
                r0 = math.floor(rr)
                c0 = math.floor(cc)
                r1 = math.ceil(rr)
                c1 = math.ceil(cc)
                dr = rr - r0
                dc = cc - c0
                top = (1 - dc) * _pixel(image, r0, c0) + dc * _pixel(image, r0, c1)
                bottom = (1 - dc) * _pixel(image, r1, c0) + dc * _pixel(image, r1, c1)
                if (1 - dr) * top + dr * bottom - centre >= 0:
                    code |= 1 << i
            out[r, c] = code
            if c == reach - 1 and step > 1:
                c += step
            else:
                c += 1


_INTERIOR_KERNELS: dict[tuple[int, float], object] = {}


def _interior_kernel(points: int, radius: float):
    """A compiled loop for the interior pixels, unrolled for this (P, R): constant offsets, the
    grid-aligned neighbours read directly (exact: 1 * v + 0 * w == v), branch-free bits."""
    key = (points, radius)
    if key in _INTERIOR_KERNELS:
        return _INTERIOR_KERNELS[key]
    rp, cp = neighbour_offsets(points, radius)
    lines = [
        "def kernel(image, out, drt, dct, reach):",
        "    rows, cols = image.shape",
        "    for r in range(reach, rows - reach):",
        "        for c in range(reach, cols - reach):",
        "            centre = float(image[r, c])",
        "            code = 0",
    ]
    for i in range(points):
        r0, c0, r1, c1 = math.floor(rp[i]), math.floor(cp[i]), math.ceil(rp[i]), math.ceil(cp[i])
        if r0 == r1 and c0 == c1:
            lines.append(f"            code |= (float(image[r + {r0}, c + {c0}]) - centre >= 0) * {1 << i}")
        else:
            lines += [
                f"            dr = drt[r, {i}]",
                f"            dc = dct[c, {i}]",
                f"            top = (1 - dc) * float(image[r + {r0}, c + {c0}]) + dc * float(image[r + {r0}, c + {c1}])",
                f"            bottom = (1 - dc) * float(image[r + {r1}, c + {c0}]) + dc * float(image[r + {r1}, c + {c1}])",
                f"            code |= ((1 - dr) * top + dr * bottom - centre >= 0) * {1 << i}",
            ]
    lines.append("            out[r, c] = code")
    namespace: dict[str, Any] = {"float": float}
    exec("\n".join(lines), namespace)  # noqa: S102 - generated from constants above
    kernel = numba.njit(nogil=True)(namespace["kernel"])
    _INTERIOR_KERNELS[key] = kernel
    return kernel


def _lbp_default(image: NDArray, points: int, radius: float) -> NDArray[np.uint16]:
    rp, cp = neighbour_offsets(points, radius)
    rows, cols = image.shape
    reach = int(math.ceil(np.abs(np.concatenate([rp, cp])).max()))
    out = np.empty((rows, cols), np.uint16)
    # fractional parts exactly as scikit-image forms them: (r + rp) - floor(r + rp)
    r = np.arange(rows, dtype=np.float64)[:, None]
    c = np.arange(cols, dtype=np.float64)[:, None]
    drt = np.ascontiguousarray((r + rp[None]) - (r + np.floor(rp)[None]))
    dct = np.ascontiguousarray((c + cp[None]) - (c + np.floor(cp)[None]))
    if rows > 2 * reach and cols > 2 * reach:
        _interior_kernel(points, radius)(image, out, drt, dct, reach)
    _lbp_border(image, out, rp, cp, min(reach, max(rows, cols)))
    return out


_UNIFORM_LUTS: dict[int, NDArray[np.uint16]] = {}


def lbp_codes(gray: NDArray, points: int = 8, radius: float = 2.0, method: LbpMethod = "default") -> NDArray[np.uint16]:
    """(H, W) LBP codes of a grey image (any real dtype; uint8 typical).

    Returns uint16 codes in [0, n_codes(points, method)). Raises ValueError for a non-2-D image,
    P outside 1..16, or a non-positive radius.
    """
    image = np.asarray(gray)
    if image.ndim != 2:
        raise ValueError(f"lbp_codes expects a 2-D grey image, got shape {image.shape}")
    if not 1 <= points <= 16:
        raise ValueError(f"points must be within 1..16, got {points}")
    if not radius > 0:
        raise ValueError(f"radius must be > 0, got {radius}")
    if method not in LBP_METHODS:
        raise ValueError(f"method must be one of {LBP_METHODS}, got {method!r}")
    if image.dtype not in (np.uint8, np.float64):
        image = image.astype(np.float64)
    codes = _lbp_default(np.ascontiguousarray(image), points, float(radius))
    if method == "nri_uniform":
        if points not in _UNIFORM_LUTS:
            _UNIFORM_LUTS[points] = uniform_lut(points).astype(np.uint16)
        return _UNIFORM_LUTS[points][codes]
    return codes
