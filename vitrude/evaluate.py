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


@dataclass
class InstanceScores:
    """Trunk instances against the simulator's truth, summed over frames.

    A detection matches a visible trunk or mast when its column lies within the trunk's
    projected width (one-to-one, nearest first). Precision: matched detections / detections
    (a detection on any visible trunk, however far or hidden, is not a false positive).
    Recall: matched / required, where the required trunks are the ones a trunk detector must
    find: at most ``max_occluded`` hidden, at least ``min_width_px`` wide (near), with at least
    ``min_span_px`` of their axis inside the image.
    """

    detections: int = 0
    detections_matched: int = 0
    required: int = 0
    required_matched: int = 0
    frames: int = 0

    @property
    def precision(self) -> float:
        return self.detections_matched / self.detections if self.detections else float("nan")

    @property
    def recall(self) -> float:
        return self.required_matched / self.required if self.required else float("nan")

    def add_frame(
        self,
        detected_u: NDArray[np.float64],
        truth_u: NDArray[np.float64],
        truth_width: NDArray[np.float64],
        required: NDArray[np.bool_],
        seen: NDArray[np.bool_] | None = None,
    ) -> None:
        """Match one frame's detection columns (D,) to its truth trunks (T,): the required
        trunks first, then the other ``seen`` ones (all when None), each pass one-to-one,
        nearest first. A trunk that is not seen (hidden behind another trunk or the canopy)
        explains no detection. ``truth_u`` is (T,) or, for leaning trunks, (D, T): the axis of
        each trunk at the row each detection was measured at (``truth_axis_columns``)."""
        det = np.asarray(detected_u, np.float64)
        tu = np.asarray(truth_u, np.float64)
        half = np.maximum(np.asarray(truth_width, np.float64) / 2, 1.5)
        required = np.asarray(required, bool)
        seen = np.ones(len(half), bool) if seen is None else np.asarray(seen, bool) | required
        self.frames += 1
        self.detections += len(det)
        self.required += int(np.sum(required))
        if len(det) == 0 or len(half) == 0:
            return
        dist = np.abs(det[:, None] - (tu if tu.ndim == 2 else tu[None, :]))
        used_d: set[int] = set()
        for candidates in (required, seen & ~required):
            within = (dist <= half[None, :]) & candidates[None, :]
            used_t: set[int] = set()
            for _d, i, j in sorted((dist[i, j], i, j) for i, j in zip(*np.nonzero(within), strict=True)):
                if i in used_d or j in used_t:
                    continue
                used_d.add(i)
                used_t.add(j)
                self.detections_matched += 1
                self.required_matched += bool(required[j])


def truth_axis_columns(visible_rows, detected_v: NDArray[np.float64]) -> NDArray[np.float64]:
    """(D, T) the column of each truth trunk's axis at each detection's row (NaN rows: the
    trunk's ``u_px`` at mid-height), on the line through its base and top; truth files without
    ``u_base_px`` give ``u_px`` everywhere."""
    v = np.asarray(detected_v, np.float64)[:, None]
    u_mid = np.asarray(visible_rows["u_px"], np.float64)[None, :]
    names = visible_rows.dtype.names or ()
    if "u_base_px" not in names:
        return np.broadcast_to(u_mid, (len(v), u_mid.shape[1])).copy()
    ub, ut = visible_rows["u_base_px"][None, :], visible_rows["u_top_px"][None, :]
    vb, vt = visible_rows["v_base_px"][None, :], visible_rows["v_top_px"][None, :]
    dv = np.where(np.abs(vt - vb) < 1e-6, 1e-6, vt - vb)
    on_axis = ub + (v - vb) * (ut - ub) / dv
    return np.where(np.isnan(v), u_mid, on_axis)


def detection_truth_ids(
    stamps_ns: NDArray[np.int64],
    u_px: NDArray[np.float64],
    v_px: NDArray[np.float64],
    visible_by_stamp: dict[int, NDArray],
    empty: NDArray,
) -> NDArray[np.int64]:
    """(n,) the true trunk of each detection (frame stamp, column, row; row NaN: unknown), -1
    for none: the seen trunk (``seen_trunks``) whose axis at the detection's row is nearest its
    column, within half the trunk's width (1.5 px at least). ``visible_by_stamp`` and ``empty``
    as ``vitrude.sim.simulate.read_visible_by_stamp`` gives them."""
    stamps = np.asarray(stamps_ns, np.int64)
    u, v = np.asarray(u_px, np.float64), np.asarray(v_px, np.float64)
    out = np.full(len(stamps), -1, np.int64)
    order = np.argsort(stamps, kind="stable")
    frames, starts = np.unique(stamps[order], return_index=True)
    for stamp, members in zip(frames, np.split(order, starts[1:]), strict=True):  # one frame at a time
        rows = visible_by_stamp.get(int(stamp), empty)
        seen = seen_trunks(rows)
        if not np.any(seen):
            continue
        dist = np.where(seen[None, :], np.abs(truth_axis_columns(rows, v[members]) - u[members, None]), np.inf)
        nearest = np.argmin(dist, axis=1)
        within = dist[np.arange(len(members)), nearest] <= np.maximum(rows["width_px"][nearest] / 2, 1.5)
        out[members[within]] = rows["trunk_id"][nearest[within]].astype(np.int64)
    return out


def detection_rows_truth_ids(detections, visible_by_stamp: dict[int, NDArray], empty: NDArray) -> NDArray[np.int64]:
    """``detection_truth_ids`` of the rows of a detections.csv read as a structured array
    (``np.genfromtxt(..., names=True)``): its stamp_ns, u_px and v_px columns (v_px NaN where
    the file has none)."""
    names = detections.dtype.names or ()
    v_px = detections["v_px"] if "v_px" in names else np.full(len(detections), np.nan)
    return detection_truth_ids(
        detections["stamp_ns"].astype(np.int64), detections["u_px"], v_px, visible_by_stamp, empty
    )


def truth_widths_px(
    stamps_ns: NDArray[np.int64], truth_ids: NDArray[np.int64], visible_by_stamp: dict[int, NDArray]
) -> NDArray[np.float64]:
    """(n,) the true width in px (visible.csv's width_px) of each detection's true trunk in its
    frame (``truth_ids`` as ``detection_truth_ids`` gives them), NaN where it has none."""
    out = np.full(len(truth_ids), np.nan)
    for i in np.flatnonzero(np.asarray(truth_ids) >= 0):
        rows = visible_by_stamp[int(stamps_ns[i])]
        out[i] = float(rows["width_px"][rows["trunk_id"] == truth_ids[i]][0])
    return out


def seen_trunks(visible_rows, max_occluded: float = 0.9) -> NDArray[np.bool_]:
    """Which rows of a frame's visibility truth can explain a detection: at least
    1 - ``max_occluded`` of the trunk's pixels are in the image."""
    return visible_rows["occluded_fraction"] <= max_occluded


def required_trunks(
    visible_rows, height_px: int, max_occluded: float = 0.25, min_width_px: float = 12.0, min_span_px: float = 60.0
) -> NDArray[np.bool_]:
    """Which rows of a frame's visibility truth a detector must find (see InstanceScores)."""
    v0 = np.clip(np.minimum(visible_rows["v_top_px"], visible_rows["v_base_px"]), 0, height_px)
    v1 = np.clip(np.maximum(visible_rows["v_top_px"], visible_rows["v_base_px"]), 0, height_px)
    return (
        (visible_rows["occluded_fraction"] <= max_occluded)
        & (visible_rows["width_px"] >= min_width_px)
        & ((v1 - v0) >= min_span_px)
    )


@dataclass(frozen=True)
class MaskTrunk:
    """One trunk of a segmentation mask, row by row where the mask is a single run of pixels:
    ``rows`` (R,), the run's middle ``centres_px`` (R,) and its width ``widths_px`` (R,)."""

    rows: NDArray[np.int64]
    centres_px: NDArray[np.float64]
    widths_px: NDArray[np.float64]

    @classmethod
    def of(cls, mask: NDArray[np.bool_], min_rows: int = 60, max_slope: float = 0.25) -> MaskTrunk | None:
        """The trunk of an (H, W) boolean mask, or None when fewer than ``min_rows`` rows hold a
        single run or its middle leans more than ``max_slope`` px per px (a line fit)."""
        rows, centres, widths = [], [], []
        for v, line in enumerate(np.asarray(mask, bool)):
            on = np.flatnonzero(line)
            if len(on) and on[-1] - on[0] + 1 == len(on):
                rows.append(v)
                centres.append(0.5 * (on[0] + on[-1]))
                widths.append(float(len(on)))
        if len(rows) < min_rows or abs(np.polyfit(rows, centres, 1)[0]) > max_slope:
            return None
        return cls(np.array(rows, np.int64), np.array(centres), np.array(widths))

    def against(self, u_px: float, v_px: float, v_top_px: float, width_px: float) -> tuple[bool, float, float]:
        """An axis measured at column ``u_px`` of row ``v_px``, spanning rows ``v_top_px``..``v_px``,
        ``width_px`` wide, against the mask: (on the trunk: its column within half the mask's
        width at that row; log(width / the mask's median width over the rows it spans); column
        error in mask widths). The mask's row nearest ``v_px`` gives the column and width there."""
        k = int(np.argmin(np.abs(self.rows - v_px)))
        spanned = (self.rows >= v_top_px) & (self.rows <= v_px)
        true_width = float(np.median(self.widths_px[spanned] if spanned.any() else self.widths_px))
        error = (u_px - self.centres_px[k]) / self.widths_px[k]
        return bool(abs(error) <= 0.5), float(np.log(width_px / true_width)), float(error)


def mask_trunk_images(
    root: Path, min_width_px: float = 5.0, max_width_px: float = 38.0
) -> list[tuple[Path, NDArray[np.uint8], MaskTrunk]]:
    """(image path, (H, W, 3) RGB image, its mask's trunk) of each ``*.jpg`` in the folders of
    ``root`` (vine-trunk-thumbnails' layout: ``<split>/<name>.jpg`` beside ``<name>_mask.png``)
    whose mask is one near-vertical trunk (``MaskTrunk.of``) of median width
    ``min_width_px``..``max_width_px``, sorted by path."""
    import cv2

    from vitrude.cvarrays import u8
    from vitrude.errors import VitrudeError

    images = sorted(Path(root).glob("*/*.jpg"))
    if not images:
        raise VitrudeError(f"{root}: no thumbnails (<split>/<name>.jpg beside <name>_mask.png) there")
    out = []
    for path in images:
        mask_path = path.with_name(path.stem + "_mask.png")
        mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE) if mask_path.exists() else None
        trunk = MaskTrunk.of(mask > 0) if mask is not None else None
        if trunk is None or not min_width_px <= float(np.median(trunk.widths_px)) <= max_width_px:
            continue
        bgr = cv2.imread(str(path))
        if bgr is None:
            raise VitrudeError(f"{path}: not a readable image (its mask is)")
        out.append((path, u8(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)), trunk))
    return out


def axes_against_masks(
    thumbnails: list[tuple[Path, NDArray[np.uint8], MaskTrunk]], grouping=None
) -> list[tuple[bool, float, float] | None]:
    """For each of ``mask_trunk_images``'s thumbnails, the detector's axis near its mask's
    median column over all rows (``vitrude.detect.detector.trunk_axis_at`` with ``grouping``,
    default settings when None) against the mask (``MaskTrunk.against``); None where no axis
    is found."""
    from vitrude.detect.detector import GroupingSettings, axis_images, trunk_axis_at

    grouping = GroupingSettings() if grouping is None else grouping
    out: list[tuple[bool, float, float] | None] = []
    for _path, rgb, trunk in thumbnails:
        column = float(np.median(trunk.centres_px))
        axis = trunk_axis_at(axis_images(rgb, grouping), column, 0, rgb.shape[0], grouping)
        out.append(None if axis is None else trunk.against(axis.u_px, axis.v_px, axis.v_top_px, axis.width_px))
    return out
