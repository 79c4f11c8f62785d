"""Tables II and III of the paper reproduced: 6 datasets x 2 descriptors x 4 kernels = 48 rows.

For each row: train on the dataset's train split, test on its test split (the paper's
T/TN/F/FN/S/SN/O/ON counts and accuracy), time the whole frame pipeline (Sobel, keypoints,
descriptors, SVM) on frames of the same simulated camera, and put the paper's numbers beside
ours. A trivial baseline (mean colour + logistic regression) is scored on every dataset.
"""

from __future__ import annotations

import csv
import io
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vitrude.data.patches import PatchDataset, load_dataset, save_dataset
from vitrude.evaluate import (
    KERNEL_CONFIGS,
    KERNEL_LABELS,
    confusion_matrix,
    median_frame_time_s,
    paper_row,
    read_paper_tables,
)

log = logging.getLogger(__name__)

PAPER_DATASETS: tuple[str, ...] = ("NoIRI_2", "NoIRF_2", "RGB_2", "NoIRI_4", "NoIRF_4", "RGB_4")
DESCRIPTOR_ORDER: tuple[str, ...] = ("by-colour", "plus-colour")


@dataclass
class TableRow:
    dataset: str
    descriptor: str
    kernel: str
    counts: dict[str, float]
    accuracy_pct: float
    sec_per_frame: float
    windows_per_frame: float
    n_support_vectors: int
    paper: dict[str, str]


def ensure_dataset(
    name: str, datasets_dir: Path, cache_dir: Path, workers: int, on_frame: Callable[[int], None] | None = None
) -> PatchDataset:
    """Load ``datasets_dir/name.npz``, building it from its recipe first if missing."""
    from vitrude.data.simulated import build_simulated_dataset, load_recipe

    path = Path(datasets_dir) / f"{name}.npz"
    if path.exists():
        return load_dataset(path)
    dataset = build_simulated_dataset(load_recipe(name), cache_dir, workers, on_frame)
    save_dataset(dataset, path)
    return dataset


def timing_frames(name: str, cache_dir: Path, n: int = 20) -> list[np.ndarray]:
    """``n`` frames spread over the cached simulated run of dataset ``name``."""
    from vitrude.bags import BagReader
    from vitrude.data.simulated import load_recipe, simulation_for

    folder = simulation_for(load_recipe(name), cache_dir, workers=1)
    bag = next(folder.glob("*.mcap"))
    with BagReader(bag) as reader:
        frames = [f.image for f in reader.frames()]
    idx = np.linspace(0, len(frames) - 1, n).astype(int)
    return [frames[i] for i in idx]


def reproduce_tables(
    datasets_dir: Path,
    cache_dir: Path,
    workers: int = 1,
    only: tuple[str, ...] = PAPER_DATASETS,
    on_row: Callable[[TableRow], None] | None = None,
) -> tuple[list[TableRow], dict[str, float]]:
    """All rows for the datasets in ``only``, and the baseline accuracy per dataset."""
    from vitrude.detect.baseline import mean_colour_baseline
    from vitrude.detect.descriptors import DescriptorSettings
    from vitrude.detect.detector import DetectorSettings, TrunkDetector
    from vitrude.detect.svm import SvmSettings

    paper = read_paper_tables()
    rows: list[TableRow] = []
    baseline: dict[str, float] = {}
    for name in only:
        dataset = ensure_dataset(name, datasets_dir, cache_dir, workers)
        train, test = dataset.subset("train"), dataset.subset("test")
        predicted = mean_colour_baseline(train.patches, train.labels, test.patches, dataset.margin_px)
        baseline[name] = 100.0 * float(np.mean(predicted == test.labels))
        frames = timing_frames(name, cache_dir)
        for descriptor in DESCRIPTOR_ORDER:
            for kernel, coef0 in KERNEL_CONFIGS:
                settings = DetectorSettings(
                    descriptor=DescriptorSettings(name=descriptor), svm=SvmSettings(kernel=kernel, coef0=coef0)
                )  # type: ignore[arg-type]
                detector = TrunkDetector.fit(
                    train.patches,
                    train.labels,
                    dataset.classes,
                    dataset.margin_px,
                    settings,
                    {"dataset": name, "fingerprint": train.fingerprint()},
                )
                from vitrude.detect.descriptors import patch_descriptors

                pred, _ = detector.predict_features(
                    patch_descriptors(test.patches, test.margin_px, settings.descriptor)
                )
                cm = confusion_matrix(test.labels, pred, len(dataset.classes))
                counts = paper_row(cm, dataset.classes)
                sec, windows = median_frame_time_s(detector, frames)
                label = KERNEL_LABELS[(kernel, coef0)]
                row = TableRow(
                    name,
                    descriptor,
                    label,
                    counts,
                    counts["accuracy_pct"],
                    sec,
                    windows,
                    detector.model.n_support_vectors,
                    paper.get((name, descriptor, label), {}),
                )
                rows.append(row)
                if on_row is not None:
                    on_row(row)
    return rows, baseline


def tables_markdown(rows: list[TableRow], baseline: dict[str, float]) -> str:
    """docs/tables.md: our rows beside the paper's, one table per class count."""
    out = io.StringIO()
    out.write("# Tables II and III reproduced\n\n")
    out.write("Generated by `vitrude tables`. Datasets: the paper's six (Table I), built from simulated runs\n")
    out.write("(`datasets/paper/*.yaml`): 3000 patches per class, 2500 train / 500 test, train and test from\n")
    out.write("disjoint time blocks of the run. sec/frame: median over 20 simulated 640x480 frames of the whole\n")
    out.write("pipeline (Sobel, keypoints, LBP, colours, descriptors, SVM), one core; the paper's column is an\n")
    out.write("i7-4700HQ (2013).\n\n")
    for n_classes, title in (
        (2, "Table II: two classes (Trunks and Others)"),
        (4, "Table III: four classes (Trunks, Sky, Floor, Others)"),
    ):
        sel = [r for r in rows if r.dataset.endswith(f"_{n_classes}")]
        if not sel:
            continue
        letters = ["T", "TN", "O", "ON"] if n_classes == 2 else ["T", "TN", "F", "FN", "S", "SN", "O", "ON"]
        out.write(f"## {title}\n\n")
        out.write(
            "| dataset | descriptor | kernel | "
            + " | ".join(letters)
            + " | accuracy % | paper % | sec/frame | paper sec/frame | speed-up | windows | SVs |\n"
        )
        out.write("|---" * (len(letters) + 10) + "|\n")
        for r in sel:
            p = r.paper
            pa = f"{float(p['accuracy_pct']):.2f}" if p else "-"
            ps = float(p["sec_per_frame"]) if p else float("nan")
            speed = ps / r.sec_per_frame if p else float("nan")
            counts = " | ".join(str(int(r.counts[k])) for k in letters)
            out.write(
                f"| {r.dataset} | {r.descriptor} | {r.kernel} | {counts} | {r.accuracy_pct:.2f} | {pa} | "
                f"{r.sec_per_frame:.4f} | {ps:.3f} | {speed:.0f}x | {r.windows_per_frame:.0f} | {r.n_support_vectors} |\n"
            )
        out.write("\n")
    accs = [r.accuracy_pct for r in rows]
    if accs:
        out.write(
            f"Summary: {len(accs)} configurations; lowest accuracy {min(accs):.2f} %, "
            f"{sum(a >= 95 for a in accs)} at least 95 %, {sum(a >= 98 for a in accs)} at least 98 %; "
            f"smallest speed-up over the paper {min((float(r.paper['sec_per_frame']) / r.sec_per_frame) for r in rows if r.paper):.0f}x.\n\n"
        )
    out.write(
        "## Trivial baseline: mean colour of the window + logistic regression\n\n| dataset | accuracy % | best SVM % |\n|---|---:|---:|\n"
    )
    for name, acc in baseline.items():
        best = max((r.accuracy_pct for r in rows if r.dataset == name), default=float("nan"))
        out.write(f"| {name} | {acc:.2f} | {best:.2f} |\n")
    return out.getvalue()


def write_tables(rows: list[TableRow], baseline: dict[str, float], out_dir: Path) -> tuple[Path, Path]:
    """Write tables.md and tables.csv into ``out_dir`` (atomically)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    md = out_dir / "tables.md"
    tmp = md.with_name(".tables.md.partial")
    tmp.write_text(tables_markdown(rows, baseline), encoding="utf-8")
    os.replace(tmp, md)
    path = out_dir / "tables.csv"
    tmp = path.with_name(".tables.csv.partial")
    letters = ["T", "TN", "F", "FN", "S", "SN", "O", "ON"]
    with tmp.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(
            [
                "dataset",
                "descriptor",
                "kernel",
                *letters,
                "accuracy_pct",
                "sec_per_frame",
                "windows_per_frame",
                "n_support_vectors",
                "paper_accuracy_pct",
                "paper_sec_per_frame",
            ]
        )
        for r in rows:
            w.writerow(
                [
                    r.dataset,
                    r.descriptor,
                    r.kernel,
                    *[r.counts.get(k, "") for k in letters],
                    f"{r.accuracy_pct:.2f}",
                    f"{r.sec_per_frame:.5f}",
                    f"{r.windows_per_frame:.0f}",
                    r.n_support_vectors,
                    r.paper.get("accuracy_pct", ""),
                    r.paper.get("sec_per_frame", ""),
                ]
            )
    os.replace(tmp, path)
    return md, path
