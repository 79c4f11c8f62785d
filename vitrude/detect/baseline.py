"""A trivial baseline to show the datasets are not trivially separable: the mean colour of the
window (3 numbers), standardised, and a multinomial logistic regression."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def mean_colour_features(patches: NDArray[np.uint8], margin_px: int) -> NDArray[np.float64]:
    """(N, 3) mean RGB of each patch's window (margin excluded)."""
    m = margin_px
    inner = patches[:, m : patches.shape[1] - m, m : patches.shape[2] - m].astype(np.float64)
    return inner.reshape(len(patches), -1, 3).mean(axis=1)


def mean_colour_baseline(train_patches, train_labels, test_patches, margin_px: int) -> NDArray[np.int64]:
    """Predicted test labels of the mean-colour + logistic-regression baseline."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    model = make_pipeline(StandardScaler(), LogisticRegression(max_iter=5000))
    model.fit(mean_colour_features(train_patches, margin_px), train_labels)
    return np.asarray(model.predict(mean_colour_features(test_patches, margin_px)), np.int64)
