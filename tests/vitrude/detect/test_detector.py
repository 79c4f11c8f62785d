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
