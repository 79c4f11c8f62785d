"""Patch datasets from the formats people label real data in.

- ``folders``: ``SRC/<class>/*.jpg|png`` (or ``SRC/<split>/<class>/...`` with split folders
  ``train``, ``valid``, ``test``): every image is one patch, resized to 100 x 30.
- ``masks``: images with a binary mask beside each (``name_mask.png``, 1 = trunk), as in
  ``vine-trunk-thumbnails``; optionally in split folders.
- ``yolo``: images with darknet ``.txt`` boxes beside them or in a parallel ``labels`` folder
  (``class cx cy w h``, normalised), one class ``trunk``; optionally in split folders.

For masks and boxes, windows are cut at the scale at which the trunk fills 75 % of the window
width (the paper's 60-90 %), with the window's 10:3 aspect, then resized to 100 x 30: trunk
windows are centred on trunk columns (at least 50 % trunk pixels, the middle third 70 %),
others are windows with under 5 % trunk. Without split folders, whole images are assigned to
train / test (80 / 20) by a hash of their file name, so a source image is never in both.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from vitrude.cvarrays import u8
from vitrude.data.patches import CLASSES_2, PATCH_MARGIN_PX, DatasetError, PatchDataset
from vitrude.detect.keypoints import WINDOW_HEIGHT_PX, WINDOW_WIDTH_PX

ImportFormat = Literal["folders", "yolo", "masks"]
IMPORT_FORMATS: tuple[str, ...] = ("folders", "yolo", "masks")
SPLIT_NAMES: tuple[str, ...] = ("train", "valid", "test")
_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
_FILL = 0.75


def _split_folders(src: Path) -> list[tuple[str, Path]]:
    found = [(name, src / name) for name in SPLIT_NAMES if (src / name).is_dir()]
    return found or [("", src)]


def _hash_split(name: str) -> str:
    return "test" if int(hashlib.sha1(name.encode()).hexdigest(), 16) % 5 == 0 else "train"


def _read_rgb(path: Path) -> NDArray[np.uint8]:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise DatasetError(f"{path}: cannot read this image (corrupt or not an image)")
    return u8(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))


def _to_patch(region: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Resize a window region (with its margin) to the patch size."""
    size = (WINDOW_WIDTH_PX + 2 * PATCH_MARGIN_PX, WINDOW_HEIGHT_PX + 2 * PATCH_MARGIN_PX)
    return u8(cv2.resize(region, size, interpolation=cv2.INTER_AREA))


def import_dataset(fmt: ImportFormat, src: Path, name: str | None = None) -> PatchDataset:
    """Import ``src`` in format ``fmt`` into a 2-class (trunk / others) patch dataset."""
    src = Path(src)
    if not src.is_dir():
        raise DatasetError(f"{src}: no such folder")
    if fmt == "folders":
        return _import_folders(src, name or src.name)
    if fmt == "masks":
        return _import_masks(src, name or src.name)
    if fmt == "yolo":
        return _import_yolo(src, name or src.name)
    raise DatasetError(f"unknown import format {fmt!r}; use one of {', '.join(IMPORT_FORMATS)}")


def _collect(items: list[tuple[NDArray[np.uint8], int, str, str]], name: str, description: str) -> PatchDataset:
    if not items:
        raise DatasetError(f"dataset {name}: no patches found")
    labels = np.array([i[1] for i in items], np.int64)
    if not (np.any(labels == 0) and np.any(labels == 1)):
        raise DatasetError(f"dataset {name}: need patches of both classes (trunk and others)")
    dataset = PatchDataset(
        name,
        CLASSES_2,
        np.stack([i[0] for i in items]),
        labels,
        np.array([i[2] for i in items]),
        np.array([i[3] for i in items]),
        PATCH_MARGIN_PX,
        description,
    )
    dataset.check_sources_disjoint()
    return dataset


def _import_folders(src: Path, name: str) -> PatchDataset:
    items = []
    for split, folder in _split_folders(src):
        for class_dir in sorted(p for p in folder.iterdir() if p.is_dir()):
            label = 0 if class_dir.name.lower() in ("trunk", "trunks", "mast", "masts") else 1
            for path in sorted(class_dir.iterdir()):
                if path.suffix.lower() not in _IMAGE_SUFFIXES:
                    continue
                rgb = _read_rgb(path)
                patch = u8(
                    cv2.copyMakeBorder(
                        cv2.resize(rgb, (WINDOW_WIDTH_PX, WINDOW_HEIGHT_PX), interpolation=cv2.INTER_AREA),
                        PATCH_MARGIN_PX,
                        PATCH_MARGIN_PX,
                        PATCH_MARGIN_PX,
                        PATCH_MARGIN_PX,
                        cv2.BORDER_REPLICATE,
                    )
                )
                source = str(path.relative_to(src))
                items.append((patch, label, source, split or _hash_split(source)))
    return _collect(items, name, f"imported from class folders {src}")


def windows_from_mask(
    rgb: NDArray[np.uint8], trunk_mask: NDArray[np.bool_], stride_frac: float = 1 / 3
) -> list[tuple[NDArray[np.uint8], int]]:
    """Labelled patches of one image from its trunk mask (see the module docstring)."""
    h, w = trunk_mask.shape
    runs = trunk_mask.sum(axis=1)
    width = float(np.median(runs[runs > 0])) if np.any(runs > 0) else 18.0
    win_w = max(8, int(round(width / _FILL)))
    win_h = int(round(win_w * WINDOW_HEIGHT_PX / WINDOW_WIDTH_PX))
    if win_h > h:
        win_h = h
        win_w = max(4, int(round(win_h * WINDOW_WIDTH_PX / WINDOW_HEIGHT_PX)))
    if win_w > w:
        return []
    margin = max(1, int(round(PATCH_MARGIN_PX * win_w / WINDOW_WIDTH_PX)))
    padded = u8(cv2.copyMakeBorder(rgb, margin, margin, margin, margin, cv2.BORDER_REPLICATE))
    step_x = max(1, int(win_w * stride_frac))
    step_y = max(1, int(win_h * stride_frac))
    out = []
    third = slice(win_w // 3, max(win_w // 3 + 1, 2 * win_w // 3))
    for top in range(0, h - win_h + 1, step_y):
        for left in range(0, w - win_w + 1, step_x):
            m = trunk_mask[top : top + win_h, left : left + win_w]
            frac = m.mean()
            if frac >= 0.5 and m[:, third].mean() >= 0.7:
                label = 0
            elif frac < 0.05:
                label = 1
            else:
                continue
            region = padded[top : top + win_h + 2 * margin, left : left + win_w + 2 * margin]
            out.append((_to_patch(region), label))
    return out


def _import_masks(src: Path, name: str) -> PatchDataset:
    items = []
    for split, folder in _split_folders(src):
        for mask_path in sorted(folder.glob("*_mask.png")):
            stem = mask_path.name[: -len("_mask.png")]
            image_path = next(
                (folder / f"{stem}{s}" for s in _IMAGE_SUFFIXES if (folder / f"{stem}{s}").exists()), None
            )
            if image_path is None:
                raise DatasetError(f"{mask_path}: no image {stem}.jpg/.png beside this mask")
            rgb = _read_rgb(image_path)
            mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
            if mask is None or mask.shape != rgb.shape[:2]:
                raise DatasetError(f"{mask_path}: mask missing, corrupt, or not the size of its image")
            source = str(image_path.relative_to(src))
            for patch, label in windows_from_mask(rgb, mask > 0):
                items.append((patch, label, source, split or _hash_split(source)))
    return _collect(items, name, f"imported from image + mask pairs {src}")


def _import_yolo(src: Path, name: str) -> PatchDataset:
    items = []
    for split, folder in _split_folders(src):
        image_dir = folder / "images" if (folder / "images").is_dir() else folder
        label_dir = folder / "labels" if (folder / "labels").is_dir() else image_dir
        for image_path in sorted(p for p in image_dir.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES):
            rgb = _read_rgb(image_path)
            h, w = rgb.shape[:2]
            mask = np.zeros((h, w), bool)
            label_path = label_dir / f"{image_path.stem}.txt"
            if label_path.exists():
                for lineno, line in enumerate(label_path.read_text().splitlines(), start=1):
                    parts = line.split()
                    if not parts:
                        continue
                    try:
                        _cls, cx, cy, bw, bh = (float(v) for v in parts[:5])
                    except ValueError:
                        raise DatasetError(f"{label_path}:{lineno}: expected 'class cx cy w h', got {line!r}") from None
                    x0, x1 = int((cx - bw / 2) * w), int(np.ceil((cx + bw / 2) * w))
                    y0, y1 = int((cy - bh / 2) * h), int(np.ceil((cy + bh / 2) * h))
                    mask[max(y0, 0) : y1, max(x0, 0) : x1] = True
            source = str(image_path.relative_to(src))
            for patch, label in windows_from_mask(rgb, mask):
                items.append((patch, label, source, split or _hash_split(source)))
    return _collect(items, name, f"imported from YOLO boxes {src}")
