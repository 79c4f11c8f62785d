"""SVM training with scikit-learn's SVC (LibSVM, as the paper) and our own fast inference.

Kernels as in the paper's Tables II and III: LINEAR, RBF, POLY_C_0 and POLY_C_100 (degree 3,
coef0 0 and 100), gamma = 1 / n_features (0.00212 for the 472-bin descriptor, 0.00379 for the
264-bin one), C configurable.

Features are scaled to [-1, 1] per dimension on the training set first, as LibSVM's
``svm-scale`` does; the scaling is part of the model. (On raw L1-normalised histograms,
gamma = 1 / n_features makes the RBF kernel ~1 everywhere and POLY_C_0 ~0: the models fall to
chance with nearly every sample a support vector.)

Inference does not call scikit-learn: the one-vs-one decision values are one matrix product of
the kernel matrix with a (support vectors x pairs) coefficient matrix (for the linear kernel, a
single weight vector per pair), voted like LibSVM. The float64 path agrees with SVC's
``decision_function`` to 1e-9; the float32 path predicts the same classes, faster.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from vitrude.config import require

KernelName = Literal["linear", "rbf", "poly"]


@dataclass(frozen=True)
class SvmSettings:
    """Kernel and parameters; gamma None means 1 / n_features (LibSVM's default, the paper's)."""

    kernel: KernelName = "linear"
    coef0: float = 0.0
    degree: int = 3
    C: float = 1.0
    gamma: float | None = None

    def __post_init__(self) -> None:
        require(self.kernel in ("linear", "rbf", "poly"), "kernel must be 'linear', 'rbf' or 'poly'")
        require(self.C > 0 and self.degree >= 1, "C must be > 0 and degree >= 1")
        require(self.gamma is None or self.gamma > 0, "gamma must be > 0 (or unset: 1 / n_features)")

    @property
    def label(self) -> str:
        """The paper's name: LINEAR, RBF, POLY_C_0, POLY_C_100."""
        if self.kernel == "poly":
            return f"POLY_C_{self.coef0:g}"
        return self.kernel.upper()


@dataclass(frozen=True)
class SvmModel:
    """A trained SVM in plain arrays (no scikit-learn object)."""

    settings: SvmSettings
    gamma: float
    n_classes: int
    feature_min: NDArray[np.float64]  # (F,)
    feature_scale: NDArray[np.float64]  # (F,): 2 / (max - min), 0 for constant features
    support_vectors: NDArray[np.float64]  # (S, F), in the scaled space
    pair_coef: NDArray[np.float64]  # (S, P): coefficient of each support vector in each pair
    intercept: NDArray[np.float64]  # (P,)
    linear_w: NDArray[np.float64] | None  # (P, F) for the linear kernel

    @property
    def pairs(self) -> list[tuple[int, int]]:
        """The one-vs-one pairs (i, j), i < j, in LibSVM's order."""
        return list(combinations(range(self.n_classes), 2))

    @property
    def n_support_vectors(self) -> int:
        return int(self.support_vectors.shape[0])

    def scale(self, features: NDArray, dtype=np.float64) -> NDArray:
        """svm-scale: map each feature to [-1, 1] with the training set's min and max."""
        x = np.asarray(features, dtype=dtype)
        return (x - self.feature_min.astype(dtype)) * self.feature_scale.astype(dtype) - dtype(1.0) * (
            self.feature_scale > 0
        ).astype(dtype)

    def decision_ovo(self, features: NDArray, dtype=np.float64) -> NDArray:
        """(N, P) one-vs-one decision values; positive favours the first class of the pair."""
        x = self.scale(features, dtype)
        if self.linear_w is not None:
            return x @ self.linear_w.T.astype(dtype) + self.intercept.astype(dtype)
        coef = self.pair_coef.astype(dtype)
        if self.settings.kernel == "poly" and self.settings.coef0 != 0:
            # (a + c)^d is ~c^d with small variations: with coef0 = 100 that is 1e6 + O(3e4 a),
            # which float32 cannot resolve. Take the constant c^d out of the kernel (it only
            # shifts each pair's decision by c^d * sum(coef)) and keep the small part exact.
            k = shifted_poly_kernel(x, self.support_vectors.astype(dtype), self.settings, dtype(self.gamma))
            shift = (self.settings.coef0**self.settings.degree) * self.pair_coef.sum(axis=0)
            return k @ coef + (self.intercept + shift).astype(dtype)
        k = kernel_matrix(x, self.support_vectors.astype(dtype), self.settings, dtype(self.gamma))
        return k @ coef + self.intercept.astype(dtype)

    def predict(self, features: NDArray, dtype=np.float64) -> tuple[NDArray[np.int64], NDArray]:
        """Class index per row (LibSVM voting, ties to the lower index) and the decision values."""
        dec = self.decision_ovo(features, dtype)
        return vote(dec, self.n_classes), dec


def vote(decision_ovo: NDArray, n_classes: int) -> NDArray[np.int64]:
    """LibSVM's one-vs-one voting: pair (i, j) votes i when its value is > 0, else j."""
    votes = np.zeros((decision_ovo.shape[0], n_classes), np.int64)
    for p, (i, j) in enumerate(combinations(range(n_classes), 2)):
        win = decision_ovo[:, p] > 0
        votes[:, i] += win
        votes[:, j] += ~win
    return np.argmax(votes, axis=1)


def kernel_matrix(x: NDArray, sv: NDArray, settings: SvmSettings, gamma) -> NDArray:
    """(N, S) kernel values between rows of x and the support vectors."""
    dot = x @ sv.T
    if settings.kernel == "linear":
        return dot
    if settings.kernel == "poly":
        base = gamma * dot + x.dtype.type(settings.coef0)
        return base * base * base if settings.degree == 3 else base**settings.degree
    sq = np.einsum("ij,ij->i", x, x)[:, None] + np.einsum("ij,ij->i", sv, sv)[None, :] - 2 * dot
    return np.exp(-gamma * np.maximum(sq, 0))


def shifted_poly_kernel(x: NDArray, sv: NDArray, settings: SvmSettings, gamma) -> NDArray:
    """(gamma x.sv + c)^d - c^d, computed without cancellation: for d = 3,
    a (3c^2 + 3ca + a^2) with a = gamma x.sv."""
    a = gamma * (x @ sv.T)
    c = x.dtype.type(settings.coef0)
    if settings.degree == 3:
        return a * (3 * c * c + a * (3 * c + a))
    return (a + c) ** settings.degree - c**settings.degree


def fit_scaling(features: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-feature min and the factor 2 / (max - min) (0 where the feature is constant)."""
    lo = features.min(axis=0)
    span = features.max(axis=0) - lo
    scale = np.where(span > 0, 2.0 / np.where(span > 0, span, 1.0), 0.0)
    return lo, scale


def train_svm(
    features: NDArray, labels: NDArray[np.int64], n_classes: int, settings: SvmSettings
) -> tuple[SvmModel, object]:
    """Fit an SVC; returns our model and the scikit-learn estimator (for cross-checks only)."""
    from sklearn.svm import SVC

    x = np.asarray(features, dtype=np.float64)
    y = np.asarray(labels, dtype=np.int64)
    present = np.unique(y)
    if len(present) != n_classes:
        raise ValueError(f"training labels hold classes {present.tolist()}, expected all of 0..{n_classes - 1}")
    lo, scale = fit_scaling(x)
    xs = (x - lo) * scale - (scale > 0)
    gamma = settings.gamma if settings.gamma is not None else 1.0 / x.shape[1]
    svc = SVC(
        kernel=settings.kernel,
        C=settings.C,
        gamma=gamma,
        coef0=settings.coef0,
        degree=settings.degree,
        decision_function_shape="ovo",
        cache_size=1000,
    )
    svc.fit(xs, y)
    return model_from_svc(svc, settings, gamma, n_classes, lo, scale), svc


def model_from_svc(svc, settings: SvmSettings, gamma: float, n_classes: int, lo, scale) -> SvmModel:
    """Rearrange LibSVM's dual coefficients into one coefficient column per class pair."""
    sv = np.asarray(svc.support_vectors_, dtype=np.float64)
    n_sv = np.asarray(svc.n_support_, dtype=np.int64)
    dual = np.asarray(svc.dual_coef_, dtype=np.float64)  # (n_classes - 1, S)
    starts = np.concatenate([[0], np.cumsum(n_sv)])
    pairs = list(combinations(range(n_classes), 2))
    coef = np.zeros((sv.shape[0], len(pairs)))
    for p, (i, j) in enumerate(pairs):
        si = slice(starts[i], starts[i + 1])
        sj = slice(starts[j], starts[j + 1])
        coef[si, p] = dual[j - 1, si]
        coef[sj, p] = dual[i, sj]
    # scikit-learn stores -rho as intercept_; for two classes it flips the sign of its public
    # attributes and decision_function so that positive means classes_[1]. Undo that.
    intercept = (
        np.asarray(svc._intercept_, dtype=np.float64)
        if hasattr(svc, "_intercept_")
        else np.asarray(svc.intercept_, dtype=np.float64)
    )
    if n_classes == 2 and hasattr(svc, "_dual_coef_"):
        coef[:, 0] = np.asarray(svc._dual_coef_, dtype=np.float64)[0]
    linear_w = coef.T @ sv if settings.kernel == "linear" else None
    return SvmModel(
        settings,
        float(gamma),
        n_classes,
        np.asarray(lo, np.float64),
        np.asarray(scale, np.float64),
        sv,
        coef,
        intercept,
        linear_w,
    )
