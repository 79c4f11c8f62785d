import cv2
import numpy as np
import pytest

from tests.conftest import SHARED_REAL
from vitrude.data.importers import import_dataset, windows_from_mask
from vitrude.data.patches import DatasetError, PatchDataset, cut_patch, load_dataset, save_dataset

THUMBS = SHARED_REAL / "vine-trunk-thumbnails"


def test_dataset_round_trip_and_errors(small_dataset, tmp_path):
    path = tmp_path / "d.npz"
    save_dataset(small_dataset, path)
    back = load_dataset(path)
    assert back.classes == small_dataset.classes
    assert np.array_equal(back.patches, small_dataset.patches) and np.array_equal(back.labels, small_dataset.labels)
    assert back.fingerprint() == small_dataset.fingerprint()
    with pytest.raises(DatasetError, match="no 'valid' split"):
        back.subset("valid")
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(DatasetError, match="cannot read this dataset"):
        load_dataset(tmp_path / "junk.npz")
    with pytest.raises(DatasetError, match="no such dataset file"):
        load_dataset(tmp_path / "none.npz")


def test_a_source_in_two_splits_is_refused(small_dataset):
    bad = PatchDataset(
        "bad",
        small_dataset.classes,
        small_dataset.patches[:2],
        small_dataset.labels[:2],
        np.array(["img1", "img1"]),
        np.array(["train", "test"]),
    )
    with pytest.raises(DatasetError, match="in both"):
        bad.check_sources_disjoint()


def test_cut_patch_replicates_beyond_the_border():
    image = np.arange(120 * 40 * 3, dtype=np.uint32).reshape(120, 40, 3).astype(np.uint8)
    patch = cut_patch(image, 0, 0)
    assert patch.shape == (104, 34, 3)
    assert np.array_equal(patch[2:, 2:][:100, :30], image[:100, :30])
    assert np.array_equal(patch[0, 2:32], image[0, :30])  # the margin above row 0 repeats row 0


def test_windows_from_a_synthetic_mask():
    rgb = np.full((128, 128, 3), 200, np.uint8)
    mask = np.zeros((128, 128), bool)
    mask[:, 50:68] = True  # an 18 px trunk
    rgb[mask] = (90, 60, 40)
    windows = windows_from_mask(rgb, mask)
    labels = np.array([lab for _p, lab in windows])
    assert (labels == 0).sum() >= 2 and (labels == 1).sum() >= 10
    for patch, label in windows:
        assert patch.shape == (104, 34, 3)
        inner = patch[2:-2, 2:-2].reshape(-1, 3).astype(int)
        trunk_px = np.mean(np.abs(inner - [90, 60, 40]).sum(axis=1) < 40)
        if label == 0:
            assert trunk_px >= 0.45  # the trunk fills most of the window, as in the paper
        else:
            assert trunk_px <= 0.08


def test_import_real_masks():
    dataset = import_dataset("masks", THUMBS)
    counts = dataset.counts()
    assert set(counts) == {"train", "valid", "test"}
    for split in counts.values():
        assert split["trunk"] > 10 and split["others"] > 10
    dataset.check_sources_disjoint()


def test_import_class_folders_and_yolo(tmp_path):
    rng = np.random.default_rng(0)
    for cls in ("trunk", "others"):
        (tmp_path / "folders" / cls).mkdir(parents=True)
        for i in range(6):
            cv2.imwrite(
                str(tmp_path / "folders" / cls / f"{cls}{i}.png"), rng.integers(0, 255, (90, 28, 3), dtype=np.uint8)
            )
    folders = import_dataset("folders", tmp_path / "folders")
    assert len(folders) == 12 and set(folders.labels.tolist()) == {0, 1}
    yolo = tmp_path / "yolo"
    yolo.mkdir()
    for i in range(3):
        img = np.full((240, 320, 3), 180, np.uint8)
        img[:, 150:170] = (60, 40, 30)
        cv2.imwrite(str(yolo / f"f{i}.jpg"), img)
        (yolo / f"f{i}.txt").write_text(f"0 {160 / 320} 0.5 {20 / 320} 1.0\n")
    data = import_dataset("yolo", yolo)
    assert (data.labels == 0).sum() > 0 and (data.labels == 1).sum() > 0
    (yolo / "f0.txt").write_text("0 nonsense\n")
    with pytest.raises(DatasetError, match=r"f0.txt:1: expected 'class cx cy w h'"):
        import_dataset("yolo", yolo)
    with pytest.raises(DatasetError, match="no such folder"):
        import_dataset("masks", tmp_path / "nope")
