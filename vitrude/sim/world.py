"""The synthetic vineyard: terraces along a hillside contour, rows of vines and masts.

Geometry. The hill rises towards +y. The contour coordinate of a point is
``c(x, y) = y - f(x)`` with ``f(x) = A sin(2 pi x / wavelength + phase)``: lines of equal ``c``
are the gently curved contour lines the terraces follow. Terrace ``k`` is the band of ``c``
around ``k * pitch``; its floor is flat at height ``k * bank_height``; the bank up to terrace
``k + 1`` occupies ``c`` in ``[k pitch + pitch/2 - bank/2, k pitch + pitch/2 + bank/2]``. Each
terrace holds two rows at ``c = k pitch -+ row_spacing / 2`` with the alley between them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vitrude.sim.scene import WorldConfig

KIND_TRUNK = 0
KIND_MAST = 1
KIND_STAKE = 2  # a vine's stake: drawn and occluding, but not a trunk of the truth
KIND_NAMES = ("trunk", "mast", "stake")


@dataclass(frozen=True)
class Contour:
    """The hillside contour f(x) that the rows follow."""

    amplitude_m: float
    wavelength_m: float
    phase_rad: float

    def offset(self, x_m: NDArray[np.float64] | float) -> NDArray[np.float64]:
        """f(x): lateral offset of the contour at x, metres."""
        return self.amplitude_m * np.sin(2 * np.pi * np.asarray(x_m) / self.wavelength_m + self.phase_rad)

    def slope(self, x_m: NDArray[np.float64] | float) -> NDArray[np.float64]:
        """f'(x), dimensionless."""
        k = 2 * np.pi / self.wavelength_m
        return self.amplitude_m * k * np.cos(k * np.asarray(x_m) + self.phase_rad)

    def unit_tangent(self, x_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """(N, 2) the rows' unit direction (towards +x) at each of ``x_m`` (N,)."""
        tangent = np.column_stack([np.ones(len(x_m)), self.slope(x_m)])
        return tangent / np.linalg.norm(tangent, axis=1, keepdims=True)

    def c_of(self, x_m: NDArray[np.float64], y_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """Contour coordinate c(x, y) = y - f(x)."""
        return np.asarray(y_m) - self.offset(x_m)


@dataclass(frozen=True)
class Plants:
    """All trunks, masts and stakes, one entry each (arrays of length M; the stakes last, so
    that a world's trunk and mast ids do not depend on its stakes)."""

    ids: NDArray[np.int64]
    kind: NDArray[np.int8]  # KIND_TRUNK, KIND_MAST or KIND_STAKE
    xyz_m: NDArray[np.float64]  # (M, 3) base of the axis, z = floor height of its terrace
    diameter_m: NDArray[np.float64]
    height_m: NDArray[np.float64]
    lean_xy: NDArray[np.float64]  # (M, 2) horizontal displacement of the top per metre of height
    tint: NDArray[np.float64]  # (M, 3) colour multiplier
    style: NDArray[np.int8]  # texture variant (bark variant or mast material)
    terrace: NDArray[np.int64]
    row: NDArray[np.int64]  # global row index: 2 * terrace + (0 downhill, 1 uphill)

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def is_stake(self) -> NDArray[np.bool_]:
        """(M,) whether each plant is a stake (not a trunk or mast of the truth)."""
        return self.kind == KIND_STAKE


@dataclass(frozen=True)
class CanopySegment:
    """Foliage between two neighbouring plants of a row (planar quad), with a texture variant."""

    start_xy_m: NDArray[np.float64]
    end_xy_m: NDArray[np.float64]
    z_m: float
    variant: int
    row: int


@dataclass(frozen=True)
class World:
    """The vineyard: config, contour, plants, canopy segments, and wire spans between masts."""

    config: WorldConfig
    contour: Contour
    plants: Plants
    canopy: tuple[CanopySegment, ...]

    # ---- terrace geometry -------------------------------------------------------------------
    def alley_c_m(self, k: int) -> float:
        """Contour coordinate of the centre of terrace k's alley."""
        return k * self.config.terrace_pitch_m

    def ground_height_m(self, c_m: NDArray[np.float64] | float) -> NDArray[np.float64]:
        """Ground height (m) at contour coordinate c: flat floors joined by banks."""
        cfg = self.config
        c = np.asarray(c_m, dtype=np.float64)
        p, b, h = cfg.terrace_pitch_m, cfg.bank_width_m, cfg.bank_height_m
        k = np.floor((c + p / 2) / p)  # terrace whose band contains c
        local = c - k * p  # in [-p/2, p/2)
        rise_lo = p / 2 - b / 2
        up = np.clip((local - rise_lo) / b, 0.0, 1.0)  # lower half of bank k (towards k + 1)
        # local < -rise_lo: the upper half of bank k - 1, still below terrace k's floor
        below = np.where(local < -rise_lo, (local + p / 2 + b / 2) / b - 1.0, 0.0)
        return (k + up + below) * h

    @property
    def rows_x_range_m(self) -> tuple[float, float]:
        """x extent of the terraced part (the rows plus 0.8 m); beyond it lie the headlands."""
        xs = self.plants.xyz_m[:, 0]
        return float(xs.min()) - 0.8, float(xs.max()) + 0.8

    def ramp_slope(self) -> float:
        """dz/dc of the headland ramps, which join the alley centres of consecutive terraces."""
        return self.config.bank_height_m / self.config.terrace_pitch_m

    def surface_height_m(
        self, x_m: NDArray[np.float64] | float, y_m: NDArray[np.float64] | float
    ) -> NDArray[np.float64]:
        """Ground height (m) at map points: terraces between the row ends, ramps in the headlands.
        Both agree on every alley centre line, so a robot leaving an alley climbs smoothly."""
        x = np.asarray(x_m, dtype=np.float64)
        c = self.contour.c_of(x, np.asarray(y_m, dtype=np.float64))
        lo, hi = self.rows_x_range_m
        return np.where((x >= lo) & (x <= hi), self.ground_height_m(c), c * self.ramp_slope())

    def row_c_m(self, row: int) -> float:
        """Contour coordinate of a global row (2k downhill, 2k+1 uphill row of terrace k)."""
        k, side = divmod(row, 2)
        return self.alley_c_m(k) + (0.5 if side else -0.5) * self.config.row_spacing_m

    @property
    def extent_xy_m(self) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) of the plants, metres."""
        xy = self.plants.xyz_m[:, :2]
        return (float(xy[:, 0].min()), float(xy[:, 0].max()), float(xy[:, 1].min()), float(xy[:, 1].max()))


def build_world(config: WorldConfig, rng: np.random.Generator) -> World:
    """Lay out the terraces, rows, vines and masts for ``config`` with randomness from ``rng``."""
    contour = Contour(config.contour_amplitude_m, config.contour_wavelength_m, float(rng.uniform(0, 2 * np.pi)))
    records: list[tuple] = []
    canopy: list[CanopySegment] = []
    n_rows = 2 * config.n_terraces
    for row in range(n_rows):
        row_plants = _lay_row(config, contour, row, rng)
        records.extend(row_plants)
        canopy.extend(_canopy_for_row(config, row_plants, row, rng))
    if config.stake_fraction > 0:  # drawn last: the rows and canopy are those of the world without
        records.extend(_stakes_beside(config, contour, records, rng))
    plants = _plants_from_records(records)
    return World(config=config, contour=contour, plants=plants, canopy=tuple(canopy))


def _lay_row(config: WorldConfig, contour: Contour, row: int, rng: np.random.Generator) -> list[tuple]:
    """Plants of one row as tuples (kind, x, y, z, diameter, height, lean_x, lean_y, tint, style, terrace, row)."""
    terrace, side = divmod(row, 2)
    c_row = terrace * config.terrace_pitch_m + (0.5 if side else -0.5) * config.row_spacing_m
    z = terrace * config.bank_height_m
    n_vines = int(config.row_length_m // config.vine_spacing_m) + 1
    xs_vine = np.arange(n_vines) * config.vine_spacing_m
    xs_vine = xs_vine + rng.normal(0.0, config.vine_spacing_jitter_m, n_vines)
    present = rng.random(n_vines) >= config.missing_vine_fraction
    present[0] = present[-1] = True
    plants: list[tuple] = []

    def place(kind: int, x: float, diameter: float, height: float, lean_deg: float, style: int) -> None:
        normal = np.array([-float(contour.slope(x)), 1.0])
        normal /= np.linalg.norm(normal)
        lateral = rng.normal(0.0, config.vine_lateral_jitter_m)
        y = float(contour.offset(x)) + c_row + lateral * normal[1]
        x_pos = x + lateral * normal[0]
        azimuth = rng.uniform(0, 2 * np.pi)
        lean = math.tan(math.radians(lean_deg))
        hue = rng.normal(1.0, 0.05 if kind == KIND_TRUNK else 0.02, 3)
        tint = np.clip(hue * rng.normal(1.0, 0.15 if kind == KIND_TRUNK else 0.08), 0.55, 1.5)
        plants.append(
            (
                kind,
                x_pos,
                y,
                z,
                diameter,
                height,
                lean * math.cos(azimuth),
                lean * math.sin(azimuth),
                tint,
                style,
                terrace,
                row,
            )
        )

    end_offset = 0.6 * config.vine_spacing_m
    for x_end in (xs_vine[0] - end_offset, xs_vine[-1] + end_offset):
        place(
            KIND_MAST,
            x_end,
            rng.uniform(*config.mast_diameter_m) * 1.2,
            config.mast_height_m + 0.1,
            rng.uniform(0, 3.0),
            int(rng.integers(0, 3)),
        )
    for i, x in enumerate(xs_vine):
        if present[i]:
            diameter = rng.uniform(*config.trunk_diameter_m)
            height = rng.uniform(*config.trunk_height_m)
            lean_deg = config.trunk_lean_deg_max * math.sqrt(rng.random())
            place(KIND_TRUNK, float(x), diameter, height, lean_deg, int(rng.integers(0, 4)))
        if i < n_vines - 1 and (i + 1) % config.mast_every_n_vines == 0:
            x_mast = 0.5 * (xs_vine[i] + xs_vine[i + 1])
            place(
                KIND_MAST,
                float(x_mast),
                rng.uniform(*config.mast_diameter_m),
                config.mast_height_m,
                rng.uniform(0, 2.0),
                int(rng.integers(0, 3)),
            )
    plants.sort(key=lambda p: p[1])
    return plants


def _stakes_beside(
    config: WorldConfig, contour: Contour, records: list[tuple], rng: np.random.Generator
) -> list[tuple]:
    """Stakes (records as ``_lay_row``'s) beside a ``stake_fraction`` of the trunks: a thin rod
    ``stake_offset_m`` along the row from the trunk's base (either side), 2 cm off the row's
    line (sigma), upright within 2 degrees, on the trunk's ground."""
    stakes: list[tuple] = []
    for rec in records:
        if rec[0] != KIND_TRUNK or rng.random() >= config.stake_fraction:
            continue
        x, y, z = rec[1], rec[2], rec[3]
        tangent = contour.unit_tangent(np.array([x]))[0]
        normal = np.array([-tangent[1], tangent[0]])
        along = rng.uniform(*config.stake_offset_m) * (1.0 if rng.random() < 0.5 else -1.0)
        xy = np.array([x, y]) + along * tangent + rng.normal(0.0, 0.02) * normal
        lean = math.tan(math.radians(2.0 * math.sqrt(rng.random())))
        azimuth = rng.uniform(0, 2 * np.pi)
        tint = np.clip(rng.normal(1.0, 0.08) * rng.normal(1.0, 0.03, 3), 0.6, 1.4)
        stakes.append(
            (
                KIND_STAKE,
                float(xy[0]),
                float(xy[1]),
                z,
                rng.uniform(*config.stake_diameter_m),
                rng.uniform(*config.stake_height_m),
                lean * math.cos(azimuth),
                lean * math.sin(azimuth),
                tint,
                int(rng.integers(0, 2)),
                rec[10],
                rec[11],
            )
        )
    return stakes


def _canopy_for_row(
    config: WorldConfig, row_plants: list[tuple], row: int, rng: np.random.Generator
) -> list[CanopySegment]:
    segments = []
    for a, b in zip(row_plants[:-1], row_plants[1:], strict=True):
        segments.append(
            CanopySegment(
                start_xy_m=np.array([a[1], a[2]]),
                end_xy_m=np.array([b[1], b[2]]),
                z_m=float(a[3]),
                variant=int(rng.integers(0, 4)),
                row=row,
            )
        )
    return segments


def _plants_from_records(records: list[tuple]) -> Plants:
    m = len(records)
    cols = list(zip(*records, strict=True)) if records else [()] * 12
    return Plants(
        ids=np.arange(m, dtype=np.int64),
        kind=np.array(cols[0], dtype=np.int8),
        xyz_m=np.stack([np.array(cols[1]), np.array(cols[2]), np.array(cols[3])], axis=1).astype(np.float64),
        diameter_m=np.array(cols[4], dtype=np.float64),
        height_m=np.array(cols[5], dtype=np.float64),
        lean_xy=np.stack([np.array(cols[6]), np.array(cols[7])], axis=1).astype(np.float64),
        tint=np.array(cols[8], dtype=np.float64).reshape(m, 3),
        style=np.array(cols[9], dtype=np.int8),
        terrace=np.array(cols[10], dtype=np.int64),
        row=np.array(cols[11], dtype=np.int64),
    )
