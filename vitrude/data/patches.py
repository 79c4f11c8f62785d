"""Patch datasets: labelled 100 x 30 windows for training and testing the detector.

A :class:`PatchDataset` holds (N, 100 + 2m, 30 + 2m, 3) uint8 RGB patches whose inner 100 x 30
part is the window and whose margin m (2 px, the LBP radius) gives the LBP its real
neighbours, as it has them in a whole frame. Every patch knows its class, the image it was cut
from (``source``) and its split; train and test never share a source image.

Files are ``.npz`` (no pickle) with a JSON header: ``vitrude dataset build`` and ``vitrude
dataset import`` write them, ``vitrude train`` and ``vitrude test`` read them.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from vitrude.detect.keypoints import WINDOW_HEIGHT_PX, WINDOW_WIDTH_PX
from vitrude.errors import VitrudeError

DATASET_FORMAT = "vitrude-patch-dataset"
DATASET_VERSION = 1
PATCH_MARGIN_PX = 2
CLASSES_2: tuple[str, ...] = ("trunk", "others")
CLASSES_4: tuple[str, ...] = ("trunk", "sky", "floor", "others")


class DatasetError(VitrudeError):
    """A patch dataset file is missing, corrupt, or not what the command needs."""


@dataclass(frozen=True)
class PatchDataset:
    """Labelled patches with their class names, sources and splits (arrays of length N)."""

    name: str
    classes: tuple[str, ...]
    patches: NDArray[np.uint8]
    labels: NDArray[np.int64]
    source: NDArray[np.str_]
    split: NDArray[np.str_]
    margin_px: int = PATCH_MARGIN_PX
    description: str = ""

    def __post_init__(self) -> None:
        n = len(self.labels)
        shape = (n, WINDOW_HEIGHT_PX + 2 * self.margin_px, WINDOW_WIDTH_PX + 2 * self.margin_px, 3)
        if self.patches.shape != shape or self.patches.dtype != np.uint8:
            raise DatasetError(
                f"dataset {self.name}: patches must be {shape} uint8, got {self.patches.shape} {self.patches.dtype}"
            )
        if len(self.source) != n or len(self.split) != n:
            raise DatasetError(f"dataset {self.name}: labels, sources and splits differ in length")
        if n and (self.labels.min() < 0 or self.labels.max() >= len(self.classes)):
            raise DatasetError(f"dataset {self.name}: labels outside 0..{len(self.classes) - 1}")

    def __len__(self) -> int:
        return len(self.labels)

    @property
    def splits(self) -> list[str]:
        return sorted(set(self.split.tolist()))

    def subset(self, split: str) -> PatchDataset:
        """The patches of one split ('train', 'test', 'valid')."""
        if split not in self.splits:
            raise DatasetError(f"dataset {self.name} has no {split!r} split (it has: {', '.join(self.splits)})")
        keep = self.split == split
        return PatchDataset(
            self.name,
            self.classes,
            self.patches[keep],
            self.labels[keep],
            self.source[keep],
            self.split[keep],
            self.margin_px,
            self.description,
        )

    def counts(self) -> dict[str, dict[str, int]]:
        """{split: {class: count}}."""
        return {
            s: {c: int(np.sum((self.split == s) & (self.labels == i))) for i, c in enumerate(self.classes)}
            for s in self.splits
        }

    def fingerprint(self) -> str:
        """sha256 of the patches and labels: a model records the data it was trained on."""
        h = hashlib.sha256()
        h.update(np.ascontiguousarray(self.patches).tobytes())
        h.update(np.ascontiguousarray(self.labels).tobytes())
        return h.hexdigest()[:16]

    def check_sources_disjoint(self) -> None:
        """Raise if a source image gives patches to more than one split."""
        seen: dict[str, str] = {}
        for src, sp in zip(self.source.tolist(), self.split.tolist(), strict=True):
            if seen.setdefault(src, sp) != sp:
                raise DatasetError(f"dataset {self.name}: source {src!r} is in both {seen[src]!r} and {sp!r}")


def save_dataset(dataset: PatchDataset, path: Path) -> None:
    """Write ``dataset`` as .npz with a JSON header, atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    header = {
        "format": DATASET_FORMAT,
        "version": DATASET_VERSION,
        "name": dataset.name,
        "classes": list(dataset.classes),
        "margin_px": dataset.margin_px,
        "description": dataset.description,
        "counts": dataset.counts(),
    }
    tmp = path.with_name(f".{path.name}.partial")
    with tmp.open("wb") as fh:
        np.savez_compressed(
            fh,
            header=np.frombuffer(json.dumps(header).encode(), np.uint8),
            patches=dataset.patches,
            labels=dataset.labels,
            source=dataset.source.astype(str),
            split=dataset.split.astype(str),
        )
    os.replace(tmp, path)


def load_dataset(path: Path) -> PatchDataset:
    """Read a dataset written by :func:`save_dataset`."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(
            f"{path}: no such dataset file (build one with `vitrude dataset build` or `vitrude dataset import`)"
        )
    try:
        with np.load(path, allow_pickle=False) as data:
            header = json.loads(bytes(data["header"]).decode())
            if header.get("format") != DATASET_FORMAT:
                raise DatasetError(f"{path}: not a vitrude patch dataset")
            if header.get("version") != DATASET_VERSION:
                raise DatasetError(
                    f"{path}: dataset format version {header.get('version')}, this vitrude reads {DATASET_VERSION}"
                )
            return PatchDataset(
                header["name"],
                tuple(header["classes"]),
                data["patches"],
                data["labels"].astype(np.int64),
                data["source"],
                data["split"],
                int(header["margin_px"]),
                header.get("description", ""),
            )
    except DatasetError:
        raise
    except Exception as err:  # zip, JSON or key errors: a damaged or foreign file
        raise DatasetError(f"{path}: cannot read this dataset ({type(err).__name__}: {err})") from None


def cut_patch(image: NDArray[np.uint8], top: int, left: int, margin_px: int = PATCH_MARGIN_PX) -> NDArray[np.uint8]:
    """The window at (top, left) with its margin; pixels beyond the image border are replicated."""
    h, w = image.shape[:2]
    rows = np.clip(np.arange(top - margin_px, top + WINDOW_HEIGHT_PX + margin_px), 0, h - 1)
    cols = np.clip(np.arange(left - margin_px, left + WINDOW_WIDTH_PX + margin_px), 0, w - 1)
    return image[rows[:, None], cols[None, :]]
