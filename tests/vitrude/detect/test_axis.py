import numpy as np
import pytest

from tests.conftest import side_lit_trunk_scene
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


def _green_scene(h=240, w=160):
    """A grey background with a dark grey trunk at u = 50 and a dark green streak (a shadow in
    the leaves) at u = 110."""
    img = np.full((h, w, 3), 170, np.uint8)
    img[:, 45:55] = (60, 60, 60)
    img[:, 105:115] = (40, 110, 40)
    return img


def test_a_pair_whose_inside_is_leaves_does_not_vote():
    from vitrude.detect.colour import excess_green

    img = _green_scene()
    gx, leaves = _horizontal_gradient(img), excess_green(img)
    assert excess_green(img)[0, 110] > 0.3 and abs(excess_green(img)[0, 50]) < 1e-6
    assert fit_axis(band_votes(gx, 110.0, 20, 220, 20)) is not None  # edges alone: a trunk
    assert fit_axis(band_votes(gx, 110.0, 20, 220, 20, foliage=leaves)) is None
    trunk = fit_axis(band_votes(gx, 50.0, 20, 220, 20, foliage=leaves))
    assert trunk is not None and abs(trunk.u_px - 49.5) < 1.0 and trunk.width_px == pytest.approx(10, abs=1)


def _votes(rows, u, width, strength=100.0):
    return np.array([(r, u, strength, width) for r in rows], np.float64)


def test_an_axis_is_the_heaviest_run_of_bands_that_follow_each_other():
    # bands 10-70 and 150-190 on one vertical line: with at most one missing band between two
    # of its bands the axis is the longer run; without the rule, all of them
    votes = _votes([10, 30, 50, 70, 150, 170, 190], 40.0, 8.0)
    axis = fit_axis(votes)
    assert axis is not None and axis.support == 4 and axis.v_px == 70 and axis.v_top_px == 10
    assert fit_axis(votes, AxisSettings(max_gap_bands=99)).support == 7
    assert fit_axis(_votes([10, 30, 90], 40.0, 8.0)).support == 2  # 30 -> 90 is two bands missing
    assert fit_axis(_votes([10, 110], 40.0, 8.0)) is None  # two lone bands are chance


def test_bands_of_different_widths_are_not_one_trunk():
    votes = np.concatenate([_votes([10, 50], 40.0, 4.0), _votes([30, 70], 40.0, 14.0, 90.0)])
    axis = fit_axis(votes)
    assert axis is not None and axis.support == 2 and axis.width_px == 4.0
    assert fit_axis(votes, AxisSettings(width_tolerance=0.0, max_gap_bands=99)).support == 4


@pytest.mark.parametrize("base, slope", [(180, 0.0), (150, 0.1)])
def test_the_base_row_is_where_the_trunk_edges_end(base, slope):
    from vitrude.detect.axis import base_row

    img = _scene([(80.0, slope, 12, 60)], h=240)
    img[base:] = _scene([], h=240, seed=5)[base:]  # below the base: background only
    gx = _horizontal_gradient(img)
    axis = fit_axis(band_votes(gx, 80.0, 20, base, 20))
    assert axis is not None and axis.v_px < base
    assert abs(base_row(gx, axis) - base) <= 2.0


def test_a_trunk_that_runs_out_of_the_image_has_no_base():
    from vitrude.detect.axis import base_row

    img = _scene([(80.0, 0.0, 12, 60)], h=240)
    gx = _horizontal_gradient(img)
    axis = fit_axis(band_votes(gx, 80.0, 20, 240, 20))
    assert axis is not None and base_row(gx, axis) is None


def _shadow_strip_axis(img):
    """The grey edge-pair axis near column 74 of ``img`` and the frame's axis images."""
    from vitrude.detect.detector import GroupingSettings, axis_images

    images = axis_images(img, GroupingSettings(extent_from_texture=True))
    axis = fit_axis(band_votes(images.gx, 74.0, 20, 220, 20))
    assert axis is not None
    return axis, images


def test_a_side_lit_trunk_is_widened_from_its_shadow_strip_over_its_lit_bark():
    from vitrude.detect.axis import texture_extent

    axis, images = _shadow_strip_axis(side_lit_trunk_scene())
    assert axis.width_px < 6 and abs(axis.u_px - 74) < 1.0  # the grey edge pair: the shadow strip
    wide = texture_extent(images.bark, axis, 20)
    assert wide.width_px == pytest.approx(16, abs=2)
    assert wide.u_px == pytest.approx(80, abs=1.0)
    assert wide.slope == axis.slope and wide.v_px == axis.v_px


def test_spotted_leaves_beside_a_dark_strip_are_not_its_lit_side():
    """The same scene with the spotted strip green, not bark-coloured: colour is what tells."""
    from vitrude.detect.axis import texture_extent

    axis, images = _shadow_strip_axis(side_lit_trunk_scene(lit=(96, 150, 84)))
    assert axis.width_px < 6
    assert texture_extent(images.bark, axis, 20) is axis


def test_a_dark_trunk_on_a_smooth_background_keeps_its_edge_pair():
    from vitrude.detect.axis import texture_extent
    from vitrude.detect.detector import GroupingSettings, axis_images

    img = _scene([(80.3, 0.1, 12, 60)])
    images = axis_images(img, GroupingSettings(extent_from_texture=True))
    axis = fit_axis(band_votes(images.gx, 84.0, 20, 220, 20))
    assert axis is not None and texture_extent(images.bark, axis, 20) is axis


def test_a_lit_side_searched_beyond_the_image_or_on_a_short_axis_is_not_widened():
    from vitrude.detect.axis import ExtentSettings, texture_extent

    axis, images = _shadow_strip_axis(side_lit_trunk_scene())
    assert texture_extent(images.bark, axis, 20, ExtentSettings(search_px=90)) is axis
    short = ExtentSettings(min_rows_px=int(axis.v_px - axis.v_top_px) + 1)
    assert texture_extent(images.bark, axis, 20, short) is axis
