"""The paper's patch datasets (Table I), built from simulated bags and their ground truth.

A recipe (``datasets/paper/*.yaml``) names the scene, the camera profile, the classes (2:
trunk / others; 4: trunk / sky / floor / others) and the counts (3000 patches per class, 2500
train / 500 test). The builder

1. simulates the run once (bag + truth + per-pixel material labels), cached by its settings;
2. reads the frames back from the bag (so patches carry the same JPEG artefacts the detector
   sees) with the label masks and ``visible.csv``;
3. cuts labelled windows: trunk windows on the axes of visible trunks and masts (at most 25 %
   hidden, 8-45 px wide), at random heights along them; the other classes from the detector's
   own keypoint windows plus random windows, labelled by the materials under them;
4. splits by time: the run is cut into blocks and whole blocks go to the test split, so train
   and test never share a source image (nor, mostly, the same trunks).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from vitrude.config import DATASETS_DIR, require, resolve_recipe
from vitrude.config import load_recipe as load_recipe_file
from vitrude.cvarrays import u8
from vitrude.data.patches import CLASSES_2, CLASSES_4, PATCH_MARGIN_PX, DatasetError, PatchDataset, cut_patch
from vitrude.detect.keypoints import WINDOW_HEIGHT_PX, WINDOW_WIDTH_PX, lattice_keypoints

log = logging.getLogger(__name__)

_TRUNK, _SKY, _FLOOR, _OTHER, _AMBIGUOUS = 0, 1, 2, 3, -1


@dataclass(frozen=True)
class DatasetRecipe:
    """How to build one patch dataset from a simulated run."""

    name: str
    classes: Literal[2, 4] = 2
    camera: Literal["rgb", "noir", "noir-filter"] = "rgb"
    scene: str = "default"
    seed: int = 11
    duration_s: float = 240.0
    per_class: int = 3000
    test_per_class: int = 500
    n_blocks: int = 12
    test_blocks: int = 2
    hard_negatives: bool = False
    description: str = ""

    def __post_init__(self) -> None:
        require(self.classes in (2, 4), "classes must be 2 or 4")
        require(0 < self.test_per_class < self.per_class, "test_per_class must be within 1..per_class-1")
        require(0 < self.test_blocks < self.n_blocks, "test_blocks must be within 1..n_blocks-1")

    @property
    def class_names(self) -> tuple[str, ...]:
        return CLASSES_2 if self.classes == 2 else CLASSES_4


def recipes_dir() -> Path:
    return DATASETS_DIR / "paper"


def load_recipe(name_or_path: str) -> DatasetRecipe:
    """A recipe by name (``RGB_4``) from ``datasets/paper`` or from a YAML path."""
    return load_recipe_file(DatasetRecipe, resolve_recipe(name_or_path, recipes_dir(), "dataset recipe"))


def simulation_for(
    recipe: DatasetRecipe, cache_dir: Path, workers: int, on_frame: Callable[[int], None] | None = None
) -> Path:
    """The cached simulated run of a recipe (made when missing): its folder."""
    from vitrude.sim.scene import load_scene
    from vitrude.sim.simulate import plan_simulation, write_simulation

    scene = load_scene(
        recipe.scene, {"seed": recipe.seed, "duration_s": recipe.duration_s, "camera": {"profile": recipe.camera}}
    )
    folder = Path(cache_dir) / f"{scene.name}_{recipe.camera}_seed{recipe.seed}_{recipe.duration_s:g}s"
    if (folder / "truth" / "labels").is_dir() and (folder / f"{scene.name}.mcap").exists():
        return folder
    write_simulation(
        plan_simulation(scene), folder, "mcap", workers=workers, overwrite=True, on_frame=on_frame, labels=True
    )
    return folder


def _window_class(labels: NDArray[np.uint8], top: int, left: int, four: bool, hard: bool = False) -> int:
    from vitrude.sim.render import M_FLOOR, M_MAST, M_SKY, M_TRUNK

    win = labels[top : top + WINDOW_HEIGHT_PX, left : left + WINDOW_WIDTH_PX]
    trunk = (win == M_TRUNK) | (win == M_MAST)
    fr_trunk = trunk.mean()
    centre = trunk[:, WINDOW_WIDTH_PX // 3 : 2 * WINDOW_WIDTH_PX // 3].mean()
    if fr_trunk >= 0.4 and centre >= 0.7:
        return _TRUNK
    if fr_trunk >= 0.05:
        # part of a trunk, off-centre: ambiguous for the paper's datasets; a 'hard negative'
        # for a frame detector that must fire only on windows centred on a trunk
        return _OTHER if hard and centre < 0.3 else _AMBIGUOUS
    if four:
        if (win == M_SKY).mean() >= 0.9:
            return _SKY
        if (win == M_FLOOR).mean() >= 0.9:
            return _FLOOR
    return _OTHER


def _frame_candidates(
    image: NDArray[np.uint8],
    labels: NDArray[np.uint8],
    visible: NDArray,
    four: bool,
    rng: np.random.Generator,
    hard: bool = False,
) -> list[tuple[int, int, int]]:
    """(class, top, left) of the labelled windows of one frame."""
    h, w = labels.shape
    out: list[tuple[int, int, int]] = []
    for row in visible:
        if row["occluded_fraction"] > 0.25 or not 8 <= row["width_px"] <= 45:
            continue
        v_lo = max(0.0, min(row["v_top_px"], row["v_base_px"]))
        v_hi = min(float(h), max(row["v_top_px"], row["v_base_px"]))
        if v_hi - v_lo < 0.6 * WINDOW_HEIGHT_PX:
            continue
        for _ in range(2):
            centre_v = rng.uniform(
                v_lo + 0.3 * WINDOW_HEIGHT_PX, max(v_lo + 0.3 * WINDOW_HEIGHT_PX, v_hi - 0.3 * WINDOW_HEIGHT_PX)
            )
            top = int(np.clip(centre_v - WINDOW_HEIGHT_PX / 2, 0, h - WINDOW_HEIGHT_PX))
            left = int(np.clip(row["u_px"] + rng.normal(0, 2.0) - WINDOW_WIDTH_PX / 2, 0, w - WINDOW_WIDTH_PX))
            if _window_class(labels, top, left, four) == _TRUNK:
                out.append((_TRUNK, top, left))
    gray = u8(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY))
    corners = list(map(tuple, lattice_keypoints(gray)))
    corners += [
        (int(rng.integers(0, h - WINDOW_HEIGHT_PX + 1)), int(rng.integers(0, w - WINDOW_WIDTH_PX + 1)))
        for _ in range(12)
    ]
    if hard:  # windows beside each trunk, half a window off its axis
        for row in visible:
            for side in (-1, 1):
                top = int(rng.integers(0, h - WINDOW_HEIGHT_PX + 1))
                left = int(
                    np.clip(
                        row["u_px"] + side * rng.uniform(0.5, 1.0) * WINDOW_WIDTH_PX - WINDOW_WIDTH_PX / 2,
                        0,
                        w - WINDOW_WIDTH_PX,
                    )
                )
                corners.append((top, left))
    for top, left in corners:
        cls = _window_class(labels, int(top), int(left), four, hard)
        if cls != _AMBIGUOUS:
            out.append((cls, int(top), int(left)))
    return out


def build_simulated_dataset(
    recipe: DatasetRecipe, cache_dir: Path, workers: int = 1, on_frame: Callable[[int], None] | None = None
) -> PatchDataset:
    """Build the dataset of ``recipe`` (simulating its run first if it is not cached)."""
    from vitrude.bags import BagReader
    from vitrude.sim.simulate import read_visible_by_stamp

    folder = simulation_for(recipe, cache_dir, workers, on_frame)
    bag = next(folder.glob("*.mcap"))
    by_stamp, no_rows = read_visible_by_stamp(folder / "truth")
    four = recipe.classes == 4
    # internal class codes -> dataset labels
    to_label = {_TRUNK: 0, _SKY: 1, _FLOOR: 2, _OTHER: 3} if four else {_TRUNK: 0, _SKY: 1, _FLOOR: 1, _OTHER: 1}
    rng = np.random.default_rng(recipe.seed + 1000 * recipe.classes)
    frame_stamps: list[int] = []
    candidates: list[tuple[int, int, int, int]] = []  # (frame, label, top, left)
    with BagReader(bag) as reader:
        for i, frame in enumerate(reader.frames()):
            labels = cv2.imread(str(folder / "truth" / "labels" / f"{frame.stamp_ns}.png"), cv2.IMREAD_UNCHANGED)
            if labels is None:
                raise DatasetError(f"{folder}: no label mask for frame {frame.stamp_ns}")
            rows = by_stamp.get(frame.stamp_ns, no_rows)
            for cls, top, left in _frame_candidates(frame.image, u8(labels), rows, four, rng, recipe.hard_negatives):
                candidates.append((i, to_label[cls], top, left))
            frame_stamps.append(frame.stamp_ns)
    n_frames = len(frame_stamps)
    block = (np.arange(n_frames) * recipe.n_blocks) // max(n_frames, 1)
    test_blocks = set(rng.choice(recipe.n_blocks, recipe.test_blocks, replace=False).tolist())
    cand = np.array(candidates, np.int64).reshape(-1, 4)
    is_test = np.isin(block[cand[:, 0]], list(test_blocks))
    chosen: list[tuple[int, int, int, int, str]] = []
    classes = recipe.class_names
    for split, mask, count in (
        ("train", ~is_test, recipe.per_class - recipe.test_per_class),
        ("test", is_test, recipe.test_per_class),
    ):
        for label in range(len(classes)):
            pool = np.nonzero(mask & (cand[:, 1] == label))[0]
            if len(pool) < count:
                raise DatasetError(
                    f"recipe {recipe.name}: only {len(pool)} {classes[label]!r} windows for the {split} split, "
                    f"{count} needed; raise duration_s (now {recipe.duration_s:g} s)"
                )
            for j in rng.choice(pool, count, replace=False):
                f, lab, top, left = cand[j]
                chosen.append((int(f), int(lab), int(top), int(left), split))
    return _cut_chosen(recipe, bag, frame_stamps, chosen)


def _cut_chosen(
    recipe: DatasetRecipe, bag: Path, frame_stamps: list[int], chosen: list[tuple[int, int, int, int, str]]
) -> PatchDataset:
    from vitrude.bags import BagReader

    chosen.sort()
    patches = np.empty(
        (len(chosen), WINDOW_HEIGHT_PX + 2 * PATCH_MARGIN_PX, WINDOW_WIDTH_PX + 2 * PATCH_MARGIN_PX, 3), np.uint8
    )
    labels = np.empty(len(chosen), np.int64)
    source = np.empty(len(chosen), dtype="<U40")
    split = np.empty(len(chosen), dtype="<U5")
    k = 0
    with BagReader(bag) as reader:
        for i, frame in enumerate(reader.frames()):
            while k < len(chosen) and chosen[k][0] == i:
                _, lab, top, left, sp = chosen[k]
                patches[k] = cut_patch(frame.image, top, left)
                labels[k], source[k], split[k] = lab, f"{bag.stem}@{frame_stamps[i]}", sp
                k += 1
    dataset = PatchDataset(
        recipe.name, recipe.class_names, patches, labels, source, split, PATCH_MARGIN_PX, recipe.description
    )
    dataset.check_sources_disjoint()
    return dataset
