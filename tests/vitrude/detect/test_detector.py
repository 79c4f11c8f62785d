import json
import zipfile

import numpy as np
import pytest

from vitrude.detect.descriptors import DescriptorSettings, patch_descriptors
from vitrude.detect.detector import DetectorSettings, ModelError, TrunkDetector
from vitrude.detect.svm import SvmSettings


@pytest.fixture(scope="module")
def trained(small_dataset):
    train = small_dataset.subset("train")
    settings = DetectorSettings(descriptor=DescriptorSettings(name="plus-colour"), svm=SvmSettings("linear"))
    return TrunkDetector.fit(
        train.patches, train.labels, train.classes, train.margin_px, settings, {"dataset": "tiny_4"}
    )


def test_small_dataset_is_balanced_and_split_by_source(small_dataset):
    counts = small_dataset.counts()
    assert counts["train"] == {"trunk": 60, "sky": 60, "floor": 60, "others": 60}
    assert counts["test"] == {"trunk": 20, "sky": 20, "floor": 20, "others": 20}
    small_dataset.check_sources_disjoint()


def test_detector_classifies_held_out_patches(trained, small_dataset):
    test = small_dataset.subset("test")
    predicted, score = trained.predict_features(
        patch_descriptors(test.patches, test.margin_px, trained.settings.descriptor)
    )
    accuracy = np.mean(predicted == test.labels)
    from vitrude.detect.baseline import mean_colour_baseline

    train = small_dataset.subset("train")
    baseline = np.mean(mean_colour_baseline(train.patches, train.labels, test.patches, 2) == test.labels)
    # 60 training patches per class: far from the paper's 2500, yet far above chance (0.25)
    assert accuracy >= 0.8 and accuracy > baseline
    trunk = test.labels == 0
    assert np.median(score[trunk]) > 0 > np.median(score[~trunk])


def test_model_file_round_trip(trained, small_dataset, tmp_path):
    path = tmp_path / "m.npz"
    trained.save(path)
    loaded = TrunkDetector.load(path, expect_descriptor="plus-colour")
    x = patch_descriptors(small_dataset.patches[:50], 2, trained.settings.descriptor)
    assert np.array_equal(loaded.predict_features(x)[0], trained.predict_features(x)[0])
    assert loaded.classes == trained.classes and loaded.settings == trained.settings
    with zipfile.ZipFile(path) as z:
        assert not any(name.endswith(".pkl") for name in z.namelist())
    with pytest.raises(ModelError, match="'plus-colour' descriptor, not 'by-colour'"):
        TrunkDetector.load(path, expect_descriptor="by-colour")


def test_model_file_errors(trained, tmp_path):
    with pytest.raises(ModelError, match="no such model file"):
        TrunkDetector.load(tmp_path / "missing.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip at all")
    with pytest.raises(ModelError, match="not a readable vitrude model"):
        TrunkDetector.load(junk)
    path = tmp_path / "m.npz"
    trained.save(path)
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    header = json.loads(bytes(arrays["header"]).decode())
    header["version"] = 99
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
    other = tmp_path / "v99.npz"
    np.savez(other, **arrays)
    with pytest.raises(ModelError, match="format version 99"):
        TrunkDetector.load(other)
    arrays["header"] = np.frombuffer(json.dumps({**header, "version": 1}).encode(), np.uint8)
    arrays["support_vectors"] = arrays["support_vectors"][:, :10]
    broken = tmp_path / "broken.npz"
    np.savez(broken, **arrays)
    with pytest.raises(ModelError, match="do not match"):
        TrunkDetector.load(broken)
    # a model file edited by hand: settings out of range are named, not used
    header["settings"]["svm"]["C"] = -1.0
    arrays["header"] = np.frombuffer(json.dumps({**header, "version": 1}).encode(), np.uint8)
    arrays["support_vectors"] = np.load(path)["support_vectors"]
    edited = tmp_path / "edited.npz"
    np.savez(edited, **arrays)
    with pytest.raises(ModelError, match=r"edited.npz: model settings not understood \(svm: C must be > 0"):
        TrunkDetector.load(edited)


def test_detect_finds_trunks_near_their_truth_columns(trained):
    from vitrude.sim.scene import load_scene
    from vitrude.sim.simulate import make_renderer, plan_simulation, render_frame

    sim = plan_simulation(load_scene("tiny", {"seed": 8, "duration_s": 30.0, "camera": {"compressed": False}}))
    renderer = make_renderer(sim)
    hits = total = 0
    for index in (20, 60, 100):
        frame = render_frame(sim, renderer, index)
        detections = trained.detect(frame.image, int(sim.frame_stamps_ns[index]))
        vis = frame.visible
        near = (vis.occluded_fraction < 0.2) & (vis.width_px > 12)
        for u, w in zip(vis.u_px[near], vis.width_px[near], strict=True):
            total += 1
            hits += any(abs(d.u_px - u) <= w / 2 for d in detections)
    assert total >= 5
    assert hits / total >= 0.5


def _two_trunk_windows():
    """A frame with two dark trunks 20 px apart (u = 100 and 120, rows 100-400) and the trunk
    windows of one lattice column over both."""
    from vitrude.detect.detector import WindowResult

    rng = np.random.default_rng(1)
    img = np.clip(rng.normal(170, 5, (480, 640)), 0, 255).astype(np.uint8)
    img[100:400, 95:105] = 55
    img[100:400, 116:124] = 65
    rgb = np.repeat(img[..., None], 3, axis=2)
    tops = np.arange(100, 301, 30)
    corners = np.stack([tops, np.full(len(tops), 95)], axis=1).astype(np.int64)
    windows = WindowResult(corners, np.zeros(len(tops), np.int64), np.full(len(tops), 1.0))
    return rgb, windows


@pytest.mark.parametrize("extra_support, expected", [(3, [100.0, 120.0]), (0, None)])
def test_two_trunks_in_one_lattice_column_are_two_instances(extra_support, expected):
    import dataclasses

    from vitrude.detect.detector import GroupingSettings, group_trunk_windows

    rgb, windows = _two_trunk_windows()
    settings = DetectorSettings(grouping=GroupingSettings(extra_axis_support=extra_support))
    found = group_trunk_windows(windows, rgb, 0, settings, 5, ("trunk", "others"))
    if expected is None:
        assert len(found) == 1 and min(abs(found[0].u_px - 99.5), abs(found[0].u_px - 119.5)) < 1.0
        return
    assert [round(d.u_px) for d in found] == pytest.approx(expected, abs=1)
    assert all(d.stamp_ns == 5 and d.v_px is not None and d.width_px > 6 for d in found)
    # the same trunk found twice (both lattices) is one instance
    again = group_trunk_windows(windows, rgb, 0, dataclasses.replace(settings), 5, ("trunk", "others"))
    from vitrude.detect.detector import _Instance, _suppressed

    both = [_Instance(d, None) for d in found + again]
    assert len(_suppressed(both, settings.grouping.merge_px)) == 2


def test_the_shifted_lattice_sits_half_a_spacing_to_the_right():
    from vitrude.detect.keypoints import KeypointSettings, lattice_keypoints

    rng = np.random.default_rng(0)
    gray = rng.integers(0, 255, (480, 640)).astype(np.uint8)
    paper = lattice_keypoints(gray, KeypointSettings())
    shifted = lattice_keypoints(gray, KeypointSettings(), 15)
    # every lattice cell holds edges here: the same rows, the columns 15 px right (the last one
    # shifted back inside the image)
    assert np.array_equal(np.unique(paper[:, 0]), np.unique(shifted[:, 0]))
    assert np.array_equal(np.unique(shifted[:, 1]), np.minimum(np.unique(paper[:, 1]) + 15, 640 - 30))


@pytest.mark.parametrize("extent", [True, False])
def test_a_side_lit_trunk_is_one_instance_as_wide_as_the_trunk(extent):
    """The side-lit trunk of tests.conftest (a 4 px shadow strip at 72..76, spotted bark to 88):
    with ``extent_from_texture`` its instance is the whole trunk, column and base column
    moved together; without, the shadow strip."""
    from tests.conftest import side_lit_trunk_scene
    from vitrude.detect.detector import GroupingSettings, WindowResult, group_trunk_windows

    rgb = side_lit_trunk_scene()
    tops = np.arange(20, 201, 30)
    corners = np.stack([tops, np.full(len(tops), 62)], axis=1).astype(np.int64)
    windows = WindowResult(corners, np.zeros(len(tops), np.int64), np.full(len(tops), 1.0))
    settings = DetectorSettings(grouping=GroupingSettings(extent_from_texture=extent))
    (found,) = group_trunk_windows(windows, rgb, 0, settings, 5, ("trunk", "others"))
    if extent:
        assert found.width_px == pytest.approx(16, abs=2) and found.u_px == pytest.approx(80, abs=1)
    else:
        assert found.width_px < 6 and found.u_px == pytest.approx(74, abs=1)
    assert found.u_base_px is None or found.u_base_px == pytest.approx(found.u_px, abs=1)


def _trunk_and_stake_scene(gnarled: bool, seed: int = 0) -> np.ndarray:
    """(240, 160, 3) RGB: bright stones (175 +- 6) behind a 16 px dark trunk at columns 56..72
    (rows 20 down) and a vine stake 3 px wide at 84..87 standing on the same ground. ``gnarled``:
    the trunk's sides wander +- 3 px and its bark is rough (its edge pair weaker than the
    stake's, as on real vines), else straight and darker than the stake."""
    rng = np.random.default_rng(seed)
    img = rng.normal(175, 6, (240, 160))
    if gnarled:
        wobble = np.round(3 * np.sin(np.arange(240) / 3.0)).astype(int)
        for v in range(20, 240):
            left, right = 56 + wobble[v], 72 + wobble[(v + 7) % 240]
            img[v, left:right] = 80 + rng.normal(0, 25, right - left)
        img[20:, 84:87] = 45
    else:
        img[20:, 56:72] = 40 + rng.normal(0, 5, (220, 16))
        img[20:, 84:87] = 70
    return np.repeat(np.clip(img, 0, 255).astype(np.uint8)[..., None], 3, axis=2)


@pytest.mark.parametrize("gnarled", [True, False])
@pytest.mark.parametrize("stake_test", [True, False])
def test_a_stake_beside_a_trunk_is_passed_over(gnarled, stake_test):
    """A vine's stake beside its trunk (thin, dark, on the same ground): the trunk is the
    instance and the axis found at its column, whether the stake's edge pair is the stronger
    (gnarled trunk: the first axis, replaced) or not (then a further axis, dropped); without
    the test the stake is a trunk too, and at the trunk's column the gnarled trunk's axis is
    the stake's."""
    from vitrude.detect.detector import GroupingSettings, WindowResult, axis_images, group_trunk_windows, trunk_axis_at

    rgb = _trunk_and_stake_scene(gnarled)
    grouping = GroupingSettings(stake_width_ratio=2.0 if stake_test else 0.0)
    tops = np.arange(20, 201, 30)
    corners = np.stack([tops, np.full(len(tops), 55)], axis=1).astype(np.int64)
    windows = WindowResult(corners, np.zeros(len(tops), np.int64), np.full(len(tops), 1.0))
    found = group_trunk_windows(windows, rgb, 0, DetectorSettings(grouping=grouping), 5, ("trunk", "others"))
    axis = trunk_axis_at(axis_images(rgb, grouping), 70.0, 20, 240, grouping)
    assert axis is not None and found[0].u_px == pytest.approx(64, abs=1) and found[0].width_px >= 10
    if stake_test:
        assert len(found) == 1 and axis.u_px == pytest.approx(64, abs=1) and axis.width_px >= 10
    else:
        assert [round(d.u_px) for d in found] == [64, 85] and found[1].width_px < 5
        assert axis.u_px == pytest.approx(85 if gnarled else 64, abs=1)


def test_a_narrow_axis_is_a_stake_only_beside_a_wider_one_on_the_same_ground():
    from vitrude.detect.axis import TrunkAxis
    from vitrude.detect.detector import GroupingSettings, is_stake_beside

    grouping = GroupingSettings()  # 2 times as wide, lowest bands within 20 px, half the bands
    stake = TrunkAxis(85.0, 229.5, 0.0, 10, 29.5, 3.0)
    assert is_stake_beside(stake, TrunkAxis(64.0, 229.5, 0.0, 6, 29.5, 12.0), grouping)
    assert is_stake_beside(stake, TrunkAxis(64.0, 249.5, 0.0, 6, 29.5, 12.0), grouping)  # one band lower
    # a trunk of a row behind: narrower, standing higher (its lowest band above the near one's)
    assert not is_stake_beside(stake, TrunkAxis(64.0, 209.5, 0.0, 6, 29.5, 12.0), grouping)
    assert not is_stake_beside(stake, TrunkAxis(64.0, 269.5, 0.0, 6, 29.5, 12.0), grouping)  # far below it
    assert not is_stake_beside(stake, TrunkAxis(64.0, 229.5, 0.0, 6, 29.5, 5.5), grouping)  # not 2x as wide
    assert not is_stake_beside(stake, TrunkAxis(64.0, 229.5, 0.0, 4, 29.5, 12.0), grouping)  # on 4 of 10 bands
    assert not is_stake_beside(stake, TrunkAxis(64.0, 229.5, 0.0, 6, 29.5, 12.0), GroupingSettings(stake_width_ratio=0))


@pytest.mark.parametrize(
    "cls, changes, says",
    [
        ("GroupingSettings", {"axis_search_px": 0}, "axis_search_px"),
        ("GroupingSettings", {"stake_width_ratio": 0.5}, "stake_width_ratio"),
        ("AxisSettings", {"band_px": 0}, "band_px"),
        ("ExtentSettings", {"min_ratio": 0.0}, "min_ratio"),
        ("KeypointSettings", {"spacing_px": 0}, "spacing_px"),
        ("KeypointSettings", {"min_edge_fraction": 1.5}, "min_edge_fraction"),
        ("DescriptorSettings", {"lbp_points": 17}, "lbp_points"),
        ("DescriptorSettings", {"name": "by-texture"}, "name must be"),
        ("SvmSettings", {"C": 0.0}, "C must be > 0"),
        ("SvmSettings", {"gamma": -1.0}, "gamma must be > 0"),
    ],
)
def test_settings_out_of_range_are_one_config_error(cls, changes, says):
    from vitrude.detect import axis, descriptors, detector, keypoints, svm
    from vitrude.errors import ConfigError

    modules = (detector, axis, keypoints, descriptors, svm)
    settings_class = next(getattr(m, cls) for m in modules if hasattr(m, cls))
    settings_class()  # the defaults are in range
    with pytest.raises(ConfigError, match=says):
        settings_class(**changes)
