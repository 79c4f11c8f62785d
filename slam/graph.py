"""Keys, noise models and factors of the landmark graph (GTSAM). gtsam objects stay in slam.

Poses are ``X(i)``, trunks ``L(j)``. Noise models are diagonal Gaussians, optionally wrapped in
a robust kernel (Huber by default for observations; odometry and priors stay Gaussian).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import gtsam
import numpy as np
from numpy.typing import NDArray

RobustKernel = Literal["none", "huber", "cauchy"]


def pose_key(i: int) -> int:
    return gtsam.symbol("x", int(i))


def landmark_key(j: int) -> int:
    return gtsam.symbol("l", int(j))


def gaussian(sigmas: NDArray[np.float64] | list[float]) -> gtsam.noiseModel.Base:
    return gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, np.float64))


def gaussian_from_covariance(covariance: NDArray[np.float64]) -> gtsam.noiseModel.Base:
    """A Gaussian from a full covariance; diagonal when the off-diagonal terms are zero."""
    cov = np.asarray(covariance, np.float64)
    if np.count_nonzero(cov - np.diag(np.diag(cov))) == 0:
        return gaussian(np.sqrt(np.diag(cov)))
    return gtsam.noiseModel.Gaussian.Covariance(cov)


def robust(model: gtsam.noiseModel.Base, kernel: RobustKernel, k: float) -> gtsam.noiseModel.Base:
    """Wrap ``model`` in a robust kernel with threshold ``k`` (in sigmas)."""
    if kernel == "none":
        return model
    estimator = (
        gtsam.noiseModel.mEstimator.Huber.Create(k)
        if kernel == "huber"
        else gtsam.noiseModel.mEstimator.Cauchy.Create(k)
    )
    return gtsam.noiseModel.Robust.Create(estimator, model)


def pose2(xyyaw: NDArray[np.float64] | tuple[float, float, float]) -> gtsam.Pose2:
    x, y, yaw = (float(v) for v in xyyaw)
    return gtsam.Pose2(x, y, yaw)


def xyyaw_of(p: gtsam.Pose2) -> NDArray[np.float64]:
    """``pose2``'s inverse: (3,) x m, y m, yaw rad."""
    return np.array([p.x(), p.y(), p.theta()])


def moved_back(
    at: gtsam.Pose2, cov: NDArray[np.float64], increment: gtsam.Pose2, increment_cov: NDArray[np.float64]
) -> tuple[gtsam.Pose2, NDArray[np.float64]]:
    """The earlier pose and its (3, 3) covariance (its tangent) from the later pose ``at`` with
    ``cov`` (its tangent) and the odometry's ``increment`` between them with ``increment_cov``:
    the increment undone, the covariance plus the increment's carried into the earlier
    pose's tangent."""
    ad = increment.AdjointMap()  # the later pose's tangent into the earlier's
    return at.compose(increment.inverse()), ad @ (cov + increment_cov) @ ad.T


def moved_on(
    at: gtsam.Pose2, cov: NDArray[np.float64], increment: gtsam.Pose2, increment_cov: NDArray[np.float64]
) -> tuple[gtsam.Pose2, NDArray[np.float64]]:
    """The later pose and its (3, 3) covariance (its tangent) from the earlier pose ``at`` with
    ``cov`` (its tangent) and the odometry's ``increment`` between them with ``increment_cov``
    (the later pose's tangent): ``moved_back`` undone, the covariance carried into the later
    pose's tangent plus the increment's."""
    ad = increment.inverse().AdjointMap()  # the earlier pose's tangent into the later's
    return at.compose(increment), ad @ cov @ ad.T + increment_cov


def walked_back(
    pose_xyyaw: NDArray[np.float64],
    cov: NDArray[np.float64],
    increments: Sequence[tuple[NDArray[np.float64], NDArray[np.float64]]],
) -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """The earlier poses (3,) with their (3, 3) covariances (``moved_back``), latest first,
    from the latest ``pose_xyyaw`` with ``cov`` and the odometry's (increment (3,), covariance
    (3, 3)) into each later pose, in order (the last one's into the latest)."""
    at, out = pose2(pose_xyyaw), []
    for increment, q in reversed(increments):
        at, cov = moved_back(at, cov, pose2(increment), q)
        out.append((xyyaw_of(at), cov))
    return out


def poses_apart(
    a: NDArray[np.float64], a_cov: NDArray[np.float64], b: NDArray[np.float64], b_cov: NDArray[np.float64], gate: float
) -> bool:
    """Whether pose ``b`` (3,) lies beyond ``gate`` (chi-square, 3 dof) of pose ``a`` (3,),
    their (3, 3) covariances (each in its pose's tangent) summed, ``b`` taken in ``a``'s
    tangent."""
    delta = pose2(a).localCoordinates(pose2(b))
    return float(delta @ np.linalg.solve(a_cov + b_cov, delta)) > gate


def between_factor(i: int, j: int, increment_xyyaw, covariance) -> gtsam.BetweenFactorPose2:
    return gtsam.BetweenFactorPose2(
        pose_key(i), pose_key(j), pose2(increment_xyyaw), gaussian_from_covariance(covariance)
    )


ODOMETRY_SCALE_KEY = gtsam.symbol("s", 0)  # one variable: how long the odometry's metre is


def scaled_between_factor(i: int, j: int, increment_xyyaw, covariance) -> gtsam.CustomFactor:
    """Like ``between_factor``, but the increment's translation is multiplied by the odometry
    scale variable ``ODOMETRY_SCALE_KEY`` (a (1,) vector): error = Logmap(measured(s)^-1 *
    Xi^-1 * Xj). Wheels with a systematic scale error then cost nothing for it, and ranges (or
    anything metric) decide the scale. Jacobians by central differences (a batch polish only)."""
    dx, dy, dyaw = (float(v) for v in increment_xyyaw)

    def error(value_i: gtsam.Pose2, value_j: gtsam.Pose2, scale: float) -> NDArray[np.float64]:
        return gtsam.Pose2.Logmap(gtsam.Pose2(scale * dx, scale * dy, dyaw).between(value_i.between(value_j)))

    def evaluate(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> NDArray[np.float64]:
        ki, kj, ks = this.keys()
        xi, xj, s = values.atPose2(ki), values.atPose2(kj), float(values.atVector(ks)[0])
        e = error(xi, xj, s)
        if jacobians is not None:
            h = 1e-6
            ji, jj = np.zeros((3, 3)), np.zeros((3, 3))
            for c in range(3):
                d = np.zeros(3)
                d[c] = h
                ji[:, c] = (error(xi.retract(d), xj, s) - error(xi.retract(-d), xj, s)) / (2 * h)
                jj[:, c] = (error(xi, xj.retract(d), s) - error(xi, xj.retract(-d), s)) / (2 * h)
            js = ((error(xi, xj, s + h) - error(xi, xj, s - h)) / (2 * h)).reshape(3, 1)
            jacobians[0], jacobians[1], jacobians[2] = ji, jj, js
        return e

    return gtsam.CustomFactor(
        gaussian_from_covariance(covariance), [pose_key(i), pose_key(j), ODOMETRY_SCALE_KEY], evaluate
    )


def prior_factor(i: int, pose_xyyaw, sigmas=None, covariance=None) -> gtsam.PriorFactorPose2:
    """A prior on pose ``i``: diagonal ``sigmas`` (x m, y m, yaw rad) or a (3, 3) ``covariance``."""
    model = gaussian(sigmas) if covariance is None else gaussian_from_covariance(covariance)
    return gtsam.PriorFactorPose2(pose_key(i), pose2(pose_xyyaw), model)


def observation_factor(
    i: int,
    j: int,
    bearing_rad: float,
    sigma_rad: float,
    range_m: float | None,
    range_sigma_m: float | None,
    kernel: RobustKernel,
    k: float,
):
    """BearingRangeFactor2D when a range is given, else BearingFactor2D."""
    if range_m is not None and range_sigma_m is not None:
        model = robust(gaussian([sigma_rad, range_sigma_m]), kernel, k)
        return gtsam.BearingRangeFactor2D(
            pose_key(i), landmark_key(j), gtsam.Rot2(float(bearing_rad)), float(range_m), model
        )
    model = robust(gaussian([sigma_rad]), kernel, k)
    return gtsam.BearingFactor2D(pose_key(i), landmark_key(j), gtsam.Rot2(float(bearing_rad)), model)


def landmark_from_observation(pose_xyyaw, bearing_rad: float, range_m: float) -> NDArray[np.float64]:
    """(2,) map position of a landmark seen at (bearing, range) from a pose."""
    x, y, yaw = (float(v) for v in pose_xyyaw)
    a = yaw + bearing_rad
    return np.array([x + range_m * math.cos(a), y + range_m * math.sin(a)])
