"""The robot's route: along an alley, a headland turn, into the next alley (serpentine).

The route is built as a dense polyline (2 cm spacing), smoothed so that heading and curvature
are continuous, then given a speed profile (slower in turns, gentle random variation, always
within 0.3-1.0 m/s). ``Route.pose_at(t)`` is exact ground truth: every sensor samples it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vitrude.sim.scene import RouteConfig
from vitrude.sim.world import World

_STEP_M = 0.02


@dataclass(frozen=True)
class Route:
    """Dense samples along the path: arc length, time, pose (x, y, yaw) and speed."""

    s_m: NDArray[np.float64]
    t_s: NDArray[np.float64]
    x_m: NDArray[np.float64]
    y_m: NDArray[np.float64]
    yaw_rad: NDArray[np.float64]  # unwrapped
    speed_mps: NDArray[np.float64]
    in_turn: NDArray[np.bool_]

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    @property
    def length_m(self) -> float:
        return float(self.s_m[-1])

    def pose_at(self, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
        """(N, 3) poses [x_m, y_m, yaw_rad (unwrapped)] at times t (s); the robot waits at the end."""
        t = np.clip(np.asarray(t_s, dtype=np.float64), 0.0, self.duration_s)
        return np.stack(
            [np.interp(t, self.t_s, self.x_m), np.interp(t, self.t_s, self.y_m), np.interp(t, self.t_s, self.yaw_rad)],
            axis=1,
        )

    def speed_at(self, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
        t = np.asarray(t_s, dtype=np.float64)
        v = np.interp(np.clip(t, 0.0, self.duration_s), self.t_s, self.speed_mps)
        return np.where(t > self.duration_s, 0.0, v)

    def yaw_rate_at(self, t_s: NDArray[np.float64], dt_s: float = 0.02) -> NDArray[np.float64]:
        t = np.asarray(t_s, dtype=np.float64)
        return (self.pose_at(t + dt_s / 2)[:, 2] - self.pose_at(t - dt_s / 2)[:, 2]) / dt_s


def build_route(world: World, config: RouteConfig, rng: np.random.Generator) -> Route:
    """The serpentine route through ``config.alleys`` of ``world``."""
    wc = world.config
    x_lo = -config.headland_m
    x_hi = wc.row_length_m + config.headland_m
    pieces: list[NDArray[np.float64]] = []
    turn_flags: list[NDArray[np.bool_]] = []
    direction = 1
    for i, alley in enumerate(config.alleys):
        start = x_lo - config.start_before_row_m if i == 0 else (x_lo if direction > 0 else x_hi)
        end = x_hi if direction > 0 else x_lo
        pts = _alley_points(world, alley, start, end, config.lateral_wander_m, rng)
        pieces.append(pts)
        turn_flags.append(np.zeros(len(pts), bool))
        if i + 1 < len(config.alleys):
            nxt = config.alleys[i + 1]
            turn = _turn_points(world, alley, nxt, end, direction)
            pieces.append(turn)
            turn_flags.append(np.ones(len(turn), bool))
            direction = -direction
    raw = np.concatenate(pieces)
    flags = np.concatenate(turn_flags)
    return _timed_route(raw, flags, config, rng)


def _alley_points(
    world: World, alley: int, x_start: float, x_end: float, wander_m: float, rng: np.random.Generator
) -> NDArray[np.float64]:
    n = max(2, int(abs(x_end - x_start) / _STEP_M))
    x = np.linspace(x_start, x_end, n)
    wander = _smooth_noise(n, rng, correlation_samples=int(4.0 / _STEP_M)) * wander_m
    y = world.contour.offset(x) + world.alley_c_m(alley) + wander
    return np.stack([x, y], axis=1)


def _turn_points(world: World, alley: int, nxt: int, x_end: float, direction: int) -> NDArray[np.float64]:
    """A half-circle beyond the row end from ``alley`` to ``nxt`` (either way up or down)."""
    c0, c1 = world.alley_c_m(alley), world.alley_c_m(nxt)
    y0 = float(world.contour.offset(x_end)) + c0
    y1 = float(world.contour.offset(x_end)) + c1
    radius = abs(y1 - y0) / 2
    centre = np.array([x_end, (y0 + y1) / 2])
    n = max(8, int(np.pi * radius / _STEP_M))
    up = 1.0 if y1 > y0 else -1.0
    # angle measured from the centre: start at -90 deg (going up) or +90 deg (going down)
    a0 = -up * np.pi / 2
    theta = a0 + direction * up * np.linspace(0, np.pi, n)
    return centre + radius * np.stack([np.cos(theta), np.sin(theta)], axis=1)[1:-1]


def _smooth_noise(n: int, rng: np.random.Generator, correlation_samples: int) -> NDArray[np.float64]:
    """Zero-mean, unit-ish amplitude noise smoothed over ``correlation_samples``."""
    white = rng.normal(0.0, 1.0, n + 2 * correlation_samples)
    kernel = np.hanning(max(3, correlation_samples))
    kernel /= kernel.sum()
    smooth = np.convolve(white, kernel, mode="same")[correlation_samples:-correlation_samples]
    return smooth / (np.std(smooth) + 1e-12)


def _resample(points: NDArray[np.float64], step_m: float) -> NDArray[np.float64]:
    seg = np.hypot(*np.diff(points, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    keep = np.concatenate([[True], seg > 1e-9])
    s, points = s[keep], points[keep]
    s_new = np.arange(0.0, s[-1], step_m)
    return np.stack([np.interp(s_new, s, points[:, 0]), np.interp(s_new, s, points[:, 1])], axis=1)


def _gaussian_smooth(values: NDArray[np.float64], sigma_samples: float) -> NDArray[np.float64]:
    """Gaussian smoothing with edge padding (endpoints stay where they were)."""
    half = int(3 * sigma_samples)
    k = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma_samples) ** 2)
    k /= k.sum()
    padded = np.pad(values, [(half, half)] + [(0, 0)] * (values.ndim - 1), mode="edge")
    if values.ndim == 1:
        return np.convolve(padded, k, mode="valid")
    return np.stack([np.convolve(padded[:, j], k, mode="valid") for j in range(values.shape[1])], axis=1)


def _timed_route(
    raw: NDArray[np.float64], turn_flags: NDArray[np.bool_], config: RouteConfig, rng: np.random.Generator
) -> Route:
    # flags travel with the points through resampling by nearest arc length
    seg = np.hypot(*np.diff(raw, axis=0).T)
    s_raw = np.concatenate([[0.0], np.cumsum(seg)])
    pts = _resample(raw, _STEP_M)
    pts = _gaussian_smooth(pts, sigma_samples=0.35 / _STEP_M)
    d = np.diff(pts, axis=0)
    seg = np.hypot(d[:, 0], d[:, 1])
    s = np.concatenate([[0.0], np.cumsum(seg)])
    yaw = np.unwrap(np.arctan2(np.gradient(pts[:, 1]), np.gradient(pts[:, 0])))
    in_turn = np.interp(s, s_raw[: len(turn_flags)], turn_flags.astype(float)) > 0.5
    target = np.where(in_turn, config.speed_turn_mps, config.speed_row_mps)
    jitter = _smooth_noise(len(s), rng, correlation_samples=int(8.0 / _STEP_M)) * config.speed_jitter_mps
    target = target + np.where(in_turn, 0.3, 1.0) * jitter
    speed = _gaussian_smooth(target, sigma_samples=1.2 / _STEP_M)
    ramp = np.clip(np.minimum(s, s[-1] - s) / 1.0, 0.0, 1.0)  # ease in/out over 1 m
    speed = np.clip(0.3 + (speed - 0.3) * ramp, 0.3, 1.0)
    dt = np.diff(s) / (0.5 * (speed[1:] + speed[:-1]))
    t = np.concatenate([[0.0], np.cumsum(dt)])
    return Route(s_m=s, t_s=t, x_m=pts[:, 0], y_m=pts[:, 1], yaw_rad=yaw, speed_mps=speed, in_turn=in_turn)
