import numpy as np
import pytest

from vitrude.detect.axis import AxisSettings, band_votes, fit_axis
from vitrude.detect.detector import _horizontal_gradient


def _scene(bars, h=240, w=160, background=170, noise=6.0, seed=0):
    """An RGB image with dark (or bright) leaning bars: (u at the middle row, slope du/dv, width, grey)."""
    rng = np.random.default_rng(seed)
    img = np.full((h, w), background, np.float64) + rng.normal(0, noise, (h, w))
    cols = np.arange(w)[None, :] + 0.5
    rows = np.arange(h)[:, None] + 0.5
    for u_mid, slope, width, grey in bars:
        axis = u_mid + slope * (rows - h / 2)
        cover = np.clip(width / 2 - np.abs(cols - axis) + 0.5, 0, 1)  # anti-aliased edges
        img = img * (1 - cover) + grey * cover
    grey8 = np.clip(img, 0, 255).astype(np.uint8)
    return np.repeat(grey8[..., None], 3, axis=2)


@pytest.mark.parametrize("slope", [0.0, 0.12, -0.15])
def test_a_leaning_dark_trunk_is_found_to_a_fraction_of_a_pixel(slope):
    img = _scene([(80.3, slope, 12, 60)])
    votes = band_votes(_horizontal_gradient(img), 84.0, 20, 220, 20)
    axis = fit_axis(votes)
    assert axis is not None and axis.support >= 8
    truth = 80.3 + slope * (axis.v_px + 0.5 - 120)
    assert abs(axis.u_px - truth) < 1.0  # a tenth of the width; votes are half-pixel steps
    assert abs(axis.slope - slope) < 0.02


def test_the_bright_gap_between_two_trunks_is_not_a_trunk():
    """Two dark trunks 22 px apart: the bright strip between them is an edge pair too, of the
    other polarity; the fit must land on a trunk, not on the gap."""
    img = _scene([(70, 0.0, 10, 50), (92, 0.0, 10, 50)])
    axis = fit_axis(band_votes(_horizontal_gradient(img), 81.0, 20, 220, 20))
    assert axis is not None
    assert min(abs(axis.u_px - 70), abs(axis.u_px - 92)) < 1.0
    either = fit_axis(band_votes(_horizontal_gradient(img), 81.0, 20, 220, 20, AxisSettings(polarity="bright")))
    assert either is not None and abs(either.u_px - 81) < 1.0  # what 'bright' finds: the gap


def test_texture_without_a_trunk_gives_no_axis():
    img = _scene([], noise=12.0, seed=3)
    assert fit_axis(band_votes(_horizontal_gradient(img), 80.0, 20, 220, 20)) is None


def test_excluding_the_first_axis_finds_a_second_trunk_beside_it():
    img = _scene([(70, 0.0, 10, 50), (88, 0.05, 8, 60)])
    gx = _horizontal_gradient(img)
    first = fit_axis(band_votes(gx, 79.0, 20, 220, 20))
    assert first is not None
    second = fit_axis(band_votes(gx, 79.0, 20, 220, 20, exclude=(first,)))
    assert second is not None and second.support >= 5
    found = sorted([first.u_at(120), second.u_at(120)])
    assert found == pytest.approx([70.0, 88.0], abs=1.0)
    assert fit_axis(band_votes(gx, 79.0, 20, 220, 20, exclude=(first, second))) is None
