import warnings

import numpy as np
import pytest
from skimage.feature import local_binary_pattern

from vitrude.detect.lbp import lbp_codes, n_codes, uniform_lut


def _skimage(image, p, r, method):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # scikit-image warns about float images
        return local_binary_pattern(image, p, r, method).astype(np.int64)


def test_known_answers_on_hand_made_patches():
    flat = np.full((7, 7), 9, np.uint8)
    # every neighbour equals the centre: all bits set (ties count as 'not darker')
    assert lbp_codes(flat)[3, 3] == 255
    assert lbp_codes(flat, method="nri_uniform")[3, 3] == 57  # the all-ones uniform code
    spot = np.zeros((7, 7), np.uint8)
    spot[3, 3] = 50  # a bright point: every neighbour darker
    assert lbp_codes(spot)[3, 3] == 0
    assert lbp_codes(spot, method="nri_uniform")[3, 3] == 0
    right = np.zeros((7, 7), np.uint8)
    right[:, 5:] = 100  # bright from 2 px to the right: neighbours 0 (on grid), 1 and 7 (interpolated)
    right[3, 3] = 10
    assert lbp_codes(right)[3, 3] == 0b10000011
    # uniform 11000001: three ones starting at 7 -> n_ones 3, rotation 1 -> 1 + (3 - 1) * 8 + 1
    assert lbp_codes(right, method="nri_uniform")[3, 3] == 18
    # a vertical edge through the centre: the right half circle (p = 0, 1, 7 and the ties at 2, 6)
    edge = np.zeros((9, 9), np.uint8)
    edge[:, 4:] = 200
    code = lbp_codes(edge)[4, 4]
    assert code == lbp_codes(edge)[5, 4]  # same along the edge
    assert code == int(_skimage(edge, 8, 2, "default")[4, 4])


@pytest.mark.parametrize("method", ["default", "nri_uniform"])
@pytest.mark.parametrize(("points", "radius"), [(8, 2.0), (8, 1.0), (16, 2.5), (4, 3.0)])
def test_agrees_with_scikit_image_code_for_code(method, points, radius):
    rng = np.random.default_rng(points)
    image = rng.integers(0, 256, (60, 80)).astype(np.uint8)
    image[10:30, 10:40] = 77  # flat: ties everywhere
    image[40:, :20] = rng.integers(100, 103, (20, 20))  # near-ties
    ours = lbp_codes(image, points, radius, method)
    assert np.array_equal(ours, _skimage(image, points, radius, method))
    assert ours.max() < n_codes(points, method)


def test_agrees_on_real_frames_and_float_images():
    import cv2

    from tests.conftest import SHARED_REAL

    path = SHARED_REAL / "ardvo-vineyard-frames" / "Vigneto_2_RGB_left.jpg"
    gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    assert gray is not None, f"missing real frame {path}"
    for method in ("default", "nri_uniform"):
        assert np.array_equal(lbp_codes(gray, method=method), _skimage(gray, 8, 2, method))
    scaled = gray.astype(np.float64) / 3.0
    assert np.array_equal(lbp_codes(scaled), _skimage(scaled, 8, 2, "default"))


@pytest.mark.parametrize("shape", [(1, 1), (3, 3), (4, 7), (5, 5), (2, 40)])
def test_tiny_images_match_at_the_borders(shape):
    image = np.random.default_rng(1).integers(0, 4, shape).astype(np.uint8)
    for method in ("default", "nri_uniform"):
        assert np.array_equal(lbp_codes(image, method=method), _skimage(image, 8, 2, method))


def test_uniform_lut_has_59_codes():
    lut = uniform_lut(8)
    assert len(np.unique(lut)) == 59
    assert lut[0] == 0 and lut[255] == 57 and lut[0b01010101] == 58


def test_bad_input():
    with pytest.raises(ValueError, match="2-D grey image"):
        lbp_codes(np.zeros((4, 4, 3)))
    with pytest.raises(ValueError, match="radius must be > 0"):
        lbp_codes(np.zeros((4, 4)), radius=0)
    with pytest.raises(ValueError, match="method must be one of"):
        lbp_codes(np.zeros((4, 4)), method="ror")
