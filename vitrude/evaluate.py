"""Detection scores: confusion matrices, the paper's T/TN/F/FN/S/SN/O/ON rows, frame times,
Tables II and III side by side with the paper's, and trunk instances against the simulator's
visibility truth. Plain numpy; no gtsam, no scikit-learn objects.
"""

from __future__ import annotations

import csv
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

PAPER_TABLES_CSV = Path(__file__).resolve().parents[1] / "datasets" / "paper" / "tables_paper.csv"
KERNEL_CONFIGS: tuple[tuple[str, float], ...] = (("linear", 0.0), ("rbf", 0.0), ("poly", 0.0), ("poly", 100.0))
KERNEL_LABELS = {("linear", 0.0): "LINEAR", ("rbf", 0.0): "RBF", ("poly", 0.0): "POLY_C_0", ("poly", 100.0): "POLY_C_100"}
CAMERA_OF_DATASET = {"NoIRI": "NoIR without filter", "NoIRF": "NoIR with filter", "RGB": "RGB"}


def confusion_matrix(truth: NDArray[np.int64], predicted: NDArray[np.int64], n_classes: int) -> NDArray[np.int64]:
    """(C, C) counts: row = true class, column = predicted class."""
    cm = np.zeros((n_classes, n_classes), np.int64)
    np.add.at(cm, (np.asarray(truth), np.asarray(predicted)), 1)
    return cm


def paper_row(cm: NDArray[np.int64], classes: tuple[str, ...]) -> dict[str, float]:
    """The paper's columns: per class, correct (T, F, S, O) and wrong (TN, FN, SN, ON); accuracy %."""
    letters = {"trunk": "T", "floor": "F", "sky": "S", "others": "O"}
    row: dict[str, float] = {}
    for i, name in enumerate(classes):
        letter = letters[name]
        row[letter] = int(cm[i, i])
        row[letter + "N"] = int(cm[i].sum() - cm[i, i])
    row["accuracy_pct"] = 100.0 * float(np.trace(cm)) / max(int(cm.sum()), 1)
    return row


def read_paper_tables(path: Path = PAPER_TABLES_CSV) -> dict[tuple[str, str, str], dict[str, str]]:
    """The paper's Tables II and III: (dataset, descriptor, kernel label) -> row."""
    with Path(path).open(encoding="utf-8") as fh:
        return {(r["dataset"], r["descriptor"], r["kernel"]): r for r in csv.DictReader(fh)}


def median_frame_time_s(detector, frames: list[NDArray[np.uint8]], repeats: int = 1) -> tuple[float, float]:
    """Median seconds per frame of ``detector.classify_windows`` on one core (OpenCV and BLAS
    limited to one thread) and the median number of windows per frame."""
    import cv2
    from threadpoolctl import threadpool_limits

    previous = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with threadpool_limits(limits=1):
            detector.classify_windows(frames[0])  # warm-up (compilation, caches)
            times, windows = [], []
            for _ in range(repeats):
                for frame in frames:
                    t0 = time.perf_counter()
                    result = detector.classify_windows(frame)
                    times.append(time.perf_counter() - t0)
                    windows.append(len(result.corners_rc))
    finally:
        cv2.setNumThreads(previous)
    return statistics.median(times), statistics.median(windows)


@dataclass(frozen=True)
class InstanceScores:
    """Trunk instances against the truth: a detection matches a visible trunk when its column
    lies within the trunk's projected width (each truth trunk matched at most once)."""

    n_detections: int
    n_truth: int
    true_positives: int

    @property
    def precision(self) -> float:
        return self.true_positives / self.n_detections if self.n_detections else float("nan")

    @property
    def recall(self) -> float:
        return self.true_positives / self.n_truth if self.n_truth else float("nan")


def match_instances(detected_u: NDArray[np.float64], truth_u: NDArray[np.float64], truth_width: NDArray[np.float64],
                    truth_required: NDArray[np.bool_] | None = None) -> tuple[int, int, int]:
    """Greedy one-to-one matching within one frame, nearest first. Returns (TP, n_det, n_truth).

    ``truth_required`` marks the trunks that recall counts (e.g. near, unoccluded ones); a
    detection on any visible trunk, required or not, is not a false positive.
    """
    det = np.asarray(detected_u, np.float64)
    tu = np.asarray(truth_u, np.float64)
    half = np.maximum(np.asarray(truth_width, np.float64) / 2, 2.0)
    required = np.ones(len(tu), bool) if truth_required is None else np.asarray(truth_required, bool)
    if len(det) == 0 or len(tu) == 0:
        return 0, len(det), int(required.sum())
    dist = np.abs(det[:, None] - tu[None, :])
    ok = dist <= half[None, :]
    pairs = sorted((dist[i, j], i, j) for i, j in zip(*np.nonzero(ok), strict=True))
    used_d, used_t = set(), set()
    tp_required, matched_any = 0, 0
    for _d, i, j in pairs:
        if i in used_d or j in used_t:
            continue
        used_d.add(i)
        used_t.add(j)
        matched_any += 1
        tp_required += bool(required[j])
    unmatched_dets = len(det) - matched_any
    # detections matched to non-required trunks count neither way
    n_det_counted = tp_required + unmatched_dets
    return tp_required, n_det_counted, int(required.sum())
