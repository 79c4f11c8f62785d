import numpy as np
import pytest

from vitrude.detect.colour import COLOUR_NAMES, colour_classes
from vitrude.detect.descriptors import DescriptorSettings, code_maps, patch_descriptors, window_descriptors
from vitrude.detect.keypoints import KeypointSettings, lattice_keypoints


def _rgb(colour, shape=(4, 4)):
    return np.broadcast_to(np.array(colour, np.uint8), (*shape, 3)).copy()


@pytest.mark.parametrize(
    ("colour", "name"),
    [
        ((10, 10, 10), "dark"),
        ((240, 240, 245), "bright"),
        ((128, 128, 128), "grey"),
        ((200, 30, 40), "red"),
        ((150, 90, 40), "orange"),
        ((180, 170, 60), "yellow-green"),
        ((40, 140, 40), "green"),
        ((90, 140, 230), "blue-violet"),
    ],
)
def test_colour_classes_known_colours(colour, name):
    assert COLOUR_NAMES[int(colour_classes(_rgb(colour))[0, 0])] == name


def test_colour_classes_tolerate_illumination():
    for colour in ((150, 90, 40), (40, 140, 40), (90, 140, 230)):
        bright = colour_classes(_rgb(colour))[0, 0]
        dim = colour_classes(_rgb(tuple(int(c * 0.6) for c in colour)))[0, 0]
        assert bright == dim


def test_colour_classes_reject_wrong_input():
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8"):
        colour_classes(np.zeros((4, 4), np.uint8))


def test_keypoints_follow_edges_on_a_30px_lattice():
    blank = np.full((480, 640), 120, np.uint8)
    assert len(lattice_keypoints(blank)) == 0
    image = blank.copy()
    image[:, 300:] = 20  # one vertical edge at column 300
    corners = lattice_keypoints(image)
    # the edge response (columns 299-300) falls in the lattice cells centred at 285 and 315
    assert set(corners[:, 1].tolist()) == {285 - 15, 315 - 15}
    # 16 lattice rows, centres 15, 45, ..., 465; windows shifted inside the image: the two top
    # rows and the two bottom rows land on the same window, kept once -> 14 per column
    assert len(corners) == 2 * 14
    assert corners[:, 0].min() == 0 and corners[:, 0].max() == 480 - 100
    assert set(np.unique(corners[:, 0]).tolist()) >= {25, 55, 355}


def test_keypoints_on_small_images():
    assert len(lattice_keypoints(np.zeros((50, 20), np.uint8))) == 0


@pytest.mark.parametrize(("name", "n_features"), [("by-colour", 472), ("plus-colour", 264)])
def test_descriptor_sizes_and_normalisation(name, n_features):
    settings = DescriptorSettings(name=name)
    assert settings.n_features == n_features
    rgb = np.random.default_rng(0).integers(0, 256, (200, 120, 3)).astype(np.uint8)
    d = window_descriptors(code_maps(rgb, settings), np.array([[0, 0], [50, 60], [100, 90]]), (100, 30), settings)
    assert d.shape == (3, n_features)
    assert d.sum(axis=1) == pytest.approx(np.ones(3))
    assert gamma_of(n_features) == pytest.approx({472: 0.00212, 264: 0.00379}[n_features], abs=5e-6)


def gamma_of(n_features):
    return 1.0 / n_features


def test_descriptor_known_answer_on_a_flat_window():
    rgb = _rgb((40, 140, 40), (110, 40))  # flat green: every LBP code 255, colour green
    green = COLOUR_NAMES.index("green")
    plus = DescriptorSettings(name="plus-colour")
    d = window_descriptors(code_maps(rgb, plus), np.array([[5, 5]]), (100, 30), plus)[0]
    assert d[255] == pytest.approx(0.5) and d[256 + green] == pytest.approx(0.5) and d.sum() == pytest.approx(1.0)
    by = DescriptorSettings(name="by-colour")
    d = window_descriptors(code_maps(rgb, by), np.array([[5, 5]]), (100, 30), by)[0]
    assert d[green * 59 + 57] == pytest.approx(1.0)


def test_patch_descriptors_equal_frame_windows():
    from vitrude.data.patches import cut_patch

    rgb = np.random.default_rng(2).integers(0, 256, (240, 200, 3)).astype(np.uint8)
    corners = np.array([[10, 10], [120, 150]])
    for name in ("by-colour", "plus-colour"):
        s = DescriptorSettings(name=name)
        frame = window_descriptors(code_maps(rgb, s), corners, (100, 30), s)
        patches = np.stack([cut_patch(rgb, int(top), int(left)) for top, left in corners])
        assert np.allclose(patch_descriptors(patches, 2, s), frame)


def test_windows_sliding_over_each_other_are_counted_as_each_alone():
    """A fine scan's windows (3 px apart on the same rows), a lattice's (30 px apart down the
    same columns, 100 px tall) and scattered ones: each window's histogram is the one it has
    counted alone, whichever order they are counted in."""
    rng = np.random.default_rng(4)
    rgb = rng.integers(0, 256, (300, 240, 3)).astype(np.uint8)
    sideways = [[t, left] for t in (7, 50) for left in range(40, 71, 3)]
    down = [[t, 90] for t in range(0, 200, 30)]
    scattered = rng.integers(0, [200, 210], (12, 2)).tolist()
    for name in ("by-colour", "plus-colour"):
        s = DescriptorSettings(name=name)
        maps = code_maps(rgb, s)
        for corners in (sideways, down, scattered, sideways + down + scattered):
            together = window_descriptors(maps, np.array(corners), (100, 30), s)
            alone = np.vstack([window_descriptors(maps, np.array([c]), (100, 30), s) for c in corners])
            assert np.array_equal(together, alone)


def test_windows_outside_the_image_are_rejected():
    s = DescriptorSettings()
    maps = code_maps(np.zeros((120, 40, 3), np.uint8), s)
    with pytest.raises(ValueError, match="do not fit"):
        window_descriptors(maps, np.array([[30, 0]]), (100, 30), s)


def test_keypoint_settings_are_the_papers():
    k = KeypointSettings()
    assert (k.spacing_px, k.window_height_px, k.window_width_px) == (30, 100, 30)
