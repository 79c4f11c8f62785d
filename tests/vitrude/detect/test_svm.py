import numpy as np
import pytest

from vitrude.detect.svm import SvmSettings, train_svm, vote

CONFIGS = [SvmSettings("linear"), SvmSettings("rbf"), SvmSettings("poly", 0.0), SvmSettings("poly", 100.0)]


def _data(n_classes, n=240, n_features=264, seed=0):
    rng = np.random.default_rng(seed)
    y = np.arange(n) % n_classes
    x = rng.dirichlet(np.full(n_features, 0.5), n) + 0.003 * y[:, None] * np.linspace(0, 1, n_features)
    return x / x.sum(axis=1, keepdims=True), y


@pytest.mark.parametrize("n_classes", [2, 4])
@pytest.mark.parametrize("settings", CONFIGS, ids=lambda s: s.label)
def test_our_decision_function_equals_libsvm(n_classes, settings):
    x, y = _data(n_classes)
    model, svc = train_svm(x, y, n_classes, settings)
    scaled = model.scale(x)
    theirs = svc.decision_function(scaled)
    if n_classes == 2:
        theirs = -theirs[:, None]  # scikit-learn flips the binary sign so that positive = classes_[1]
    ours = model.decision_ovo(x)
    assert np.abs(ours - theirs).max() < 1e-9
    predicted, _ = model.predict(x)
    assert np.array_equal(predicted, svc.predict(scaled))
    fast, _ = model.predict(x, np.float32)
    assert np.array_equal(fast, predicted)


def test_gamma_defaults_to_one_over_n_features():
    for n_features, expected in ((472, 0.00212), (264, 0.00379)):
        x, y = _data(2, n=60, n_features=n_features)
        model, _ = train_svm(x, y, 2, SvmSettings("rbf"))
        assert model.gamma == pytest.approx(1 / n_features) and model.gamma == pytest.approx(expected, abs=5e-6)


def test_scaling_maps_training_features_to_minus_one_one():
    x, y = _data(2, n=50)
    x[:, 0] = 0.25  # a constant feature
    model, _ = train_svm(x, y, 2, SvmSettings("linear"))
    s = model.scale(x)
    assert s.min() == pytest.approx(-1.0) and s.max() == pytest.approx(1.0)
    assert np.all(s[:, 0] == 0.0)


def test_linear_model_is_one_weight_vector_per_pair():
    x, y = _data(4)
    model, _ = train_svm(x, y, 4, SvmSettings("linear"))
    assert model.linear_w is not None and model.linear_w.shape == (6, x.shape[1])


def test_vote_ties_go_to_the_lower_class():
    # three classes, each pair a different winner: a three-way tie -> class 0
    dec = np.array([[1.0, -1.0, 1.0]])  # (0,1)->0, (0,2)->2, (1,2)->1
    assert vote(dec, 3).tolist() == [0]


def test_training_needs_every_class():
    x, y = _data(2, n=20)
    with pytest.raises(ValueError, match="expected all of 0..2"):
        train_svm(x, y, 3, SvmSettings("linear"))


def test_float32_path_is_exact_enough_for_poly_coef0_100():
    """(gamma x.y + 100)^3 is ~1e6: float32 lost the decision in it (measured: 86.5 % instead
    of 97.8 % on NoIRF_4). The shifted kernel keeps float32 predictions equal to float64."""
    x, y = _data(4, n=400, n_features=472, seed=3)
    model, svc = train_svm(x, y, 4, SvmSettings("poly", 100.0, C=1.0))
    p64, d64 = model.predict(x)
    p32, d32 = model.predict(x, np.float32)
    assert np.array_equal(p32, p64)
    assert np.abs(d32 - d64).max() < 1e-3 * max(1.0, np.abs(d64).max())
    naive = (
        model.gamma * (model.scale(x).astype(np.float32) @ model.support_vectors.T.astype(np.float32)) + np.float32(100)
    ) ** 3
    exact = (model.gamma * (model.scale(x) @ model.support_vectors.T) + 100.0) ** 3
    assert np.abs(naive - exact).max() > 1e-2  # the naive float32 kernel really is off
