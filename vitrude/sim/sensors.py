"""Simulated sensors: wheel odometry with realistic error, a degraded GNSS, sensor clocks.

Every sensor samples the exact route (``Route.pose_at``). Odometry integrates body-frame
increments corrupted by a scale error, a yaw scale error, a slow heading drift, random walk per
travelled distance, and slip bursts (the wheels over-read on loose soil of the slope and in
turns). Its reported covariance follows the nominal noise model, as a real driver's would: it
does not know about the slips.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vitrude.sim.route import Route
from vitrude.sim.scene import GnssConfig, OdometryConfig
from vitrude.sim.world import World


@dataclass(frozen=True)
class OdometryStream:
    """(N,) stamps, (N, 3) poses in the odom frame, (N, 3, 3) covariances, (N, 2) twist (v, w)."""

    stamps_ns: NDArray[np.int64]
    poses_xyyaw: NDArray[np.float64]
    covariances: NDArray[np.float64]
    twist_v_w: NDArray[np.float64]
    slipping: NDArray[np.bool_]


@dataclass(frozen=True)
class GnssStream:
    """(N,) stamps; (N, 2) local metres (NaN when no fix); (N,) sigma metres; (N,) status (-1 no fix)."""

    stamps_ns: NDArray[np.int64]
    xy_m: NDArray[np.float64]
    alt_m: NDArray[np.float64]
    sigma_m: NDArray[np.float64]
    status: NDArray[np.int8]


def sensor_stamps_ns(start_ns: int, duration_s: float, rate_hz: float) -> NDArray[np.int64]:
    """Stamps of a sensor at ``rate_hz`` over ``duration_s``: floor(duration * rate) samples."""
    n = int(math.floor(duration_s * rate_hz + 1e-9))
    period_ns = 1e9 / rate_hz
    return start_ns + np.round(np.arange(n) * period_ns).astype(np.int64)


def simulate_odometry(
    route: Route, stamps_ns: NDArray[np.int64], start_ns: int, config: OdometryConfig, rng: np.random.Generator
) -> OdometryStream:
    """Integrate corrupted body-frame increments between consecutive true poses."""
    t = (stamps_ns - start_ns) / 1e9
    truth = route.pose_at(t)
    n = len(t)
    dx, dy, dyaw = _body_increments(truth)
    dist = np.hypot(dx, dy)
    slipping = _slip_mask(t, route, config, rng)
    scale = 1.0 + config.scale_error + np.where(slipping, config.slip_fraction, 0.0)
    drift = math.radians(config.heading_drift_deg_per_min) / 60.0
    dt = np.diff(t, prepend=t[0])
    sq = np.sqrt(dist)
    meas_dx = dx * scale + rng.normal(0, 1, n) * config.noise_forward_m_per_sqrt_m * sq
    meas_dy = dy + rng.normal(0, 1, n) * config.noise_lateral_m_per_sqrt_m * sq
    meas_dy = meas_dy + np.where(slipping, 0.05 * dx, 0.0)  # side slip down the slope
    meas_dyaw = (
        dyaw * (1.0 + config.yaw_scale_error) + drift * dt + rng.normal(0, 1, n) * config.noise_yaw_rad_per_sqrt_m * sq
    )
    poses, covs = _integrate(meas_dx, meas_dy, meas_dyaw, dist, config)
    dt_safe = np.where(dt > 0, dt, 1.0)
    twist = np.stack([meas_dx / dt_safe, meas_dyaw / dt_safe], axis=1)
    twist[0] = 0.0
    return OdometryStream(stamps_ns, poses, covs, twist, slipping)


def _body_increments(poses: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
    """Increments (dx, dy, dyaw) of pose k in the frame of pose k-1; the first is zero."""
    d = np.diff(poses, axis=0)
    c, s = np.cos(poses[:-1, 2]), np.sin(poses[:-1, 2])
    dx = np.concatenate([[0.0], c * d[:, 0] + s * d[:, 1]])
    dy = np.concatenate([[0.0], -s * d[:, 0] + c * d[:, 1]])
    dyaw = np.concatenate([[0.0], d[:, 2]])
    return dx, dy, dyaw


def _slip_mask(
    t: NDArray[np.float64], route: Route, config: OdometryConfig, rng: np.random.Generator
) -> NDArray[np.bool_]:
    """Slip bursts: Poisson in travelled distance, each lasting ``slip_burst_duration_s``."""
    n_bursts = rng.poisson(config.slip_bursts_per_100m * route.length_m / 100.0)
    starts = np.sort(rng.uniform(0, route.duration_s, n_bursts))
    mask = np.zeros(len(t), bool)
    for start in starts:
        mask |= (t >= start) & (t < start + config.slip_burst_duration_s * rng.uniform(0.5, 1.5))
    return mask


def _integrate(
    dx: NDArray[np.float64],
    dy: NDArray[np.float64],
    dyaw: NDArray[np.float64],
    dist: NDArray[np.float64],
    config: OdometryConfig,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Dead-reckon increments from the origin and propagate the nominal covariance."""
    n = len(dx)
    poses = np.zeros((n, 3))
    covs = np.zeros((n, 3, 3))
    x = y = yaw = 0.0
    cov = np.diag([1e-6, 1e-6, 1e-8])
    for k in range(n):
        c, s = math.cos(yaw), math.sin(yaw)
        # Jacobians of x_{k} = x_{k-1} (+) delta w.r.t. the previous pose (F) and the increment (G)
        f = np.array([[1.0, 0.0, -s * dx[k] - c * dy[k]], [0.0, 1.0, c * dx[k] - s * dy[k]], [0.0, 0.0, 1.0]])
        g = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        q = np.diag(
            [
                config.noise_forward_m_per_sqrt_m**2 * dist[k] + 1e-10,
                config.noise_lateral_m_per_sqrt_m**2 * dist[k] + 1e-10,
                config.noise_yaw_rad_per_sqrt_m**2 * dist[k] + 1e-12,
            ]
        )
        cov = f @ cov @ f.T + g @ q @ g.T
        x += c * dx[k] - s * dy[k]
        y += s * dx[k] + c * dy[k]
        yaw += dyaw[k]
        poses[k] = (x, y, yaw)
        covs[k] = cov
    poses[:, 2] = np.arctan2(np.sin(poses[:, 2]), np.cos(poses[:, 2]))
    return poses, covs


def simulate_gnss(
    route: Route,
    world: World,
    stamps_ns: NDArray[np.int64],
    start_ns: int,
    config: GnssConfig,
    rng: np.random.Generator,
) -> GnssStream:
    """Fixes with a wandering multipath bias, white noise and outages (worst on low terraces)."""
    t = (stamps_ns - start_ns) / 1e9
    truth = route.pose_at(t)
    n = len(t)
    # under the hill: the lower the terrace, the more sky the hill blocks
    c = world.contour.c_of(truth[:, 0], truth[:, 1])
    terrace_frac = np.clip(c / max(world.config.terrace_pitch_m * max(world.config.n_terraces - 1, 1), 1e-9), 0, 1)
    blockage = config.dropout_probability_low_terrace * (1.0 - 0.6 * terrace_frac)
    bias = np.zeros((n, 2))
    b = rng.normal(0, config.multipath_bias_sigma_m, 2)
    alpha = math.exp(-1.0 / (config.bias_time_constant_s * config.rate_hz))
    status = np.zeros(n, np.int8)
    in_outage = False
    for k in range(n):
        b = alpha * b + math.sqrt(1 - alpha**2) * rng.normal(0, config.multipath_bias_sigma_m, 2)
        bias[k] = b * (0.5 + blockage[k])
        p_stop = 1.0 / (config.mean_outage_s * config.rate_hz)
        p_start = p_stop * blockage[k] / max(1.0 - blockage[k], 1e-3)
        in_outage = (rng.random() >= p_stop) if in_outage else (rng.random() < p_start)
        status[k] = -1 if in_outage else 0
    noise = rng.normal(0, config.noise_sigma_m, (n, 2))
    xy = truth[:, :2] + bias + noise
    xy[status < 0] = np.nan
    ground = world.surface_height_m(truth[:, 0], truth[:, 1])
    alt = config.origin_alt_m + ground + 0.8 + rng.normal(0, 2 * config.noise_sigma_m, n)
    sigma = np.full(n, math.hypot(config.noise_sigma_m, config.multipath_bias_sigma_m * 0.5))
    return GnssStream(stamps_ns, xy, alt, sigma, status)
