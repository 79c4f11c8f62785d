"""Where the detector, the bags and (later) slam meet: bag or images in, results folder out.

``detect_to_folder`` runs a trained detector over a bag, an image or a folder of images and
writes ``detections.csv`` (one row per trunk instance; for a bag with CameraInfo and a
/tf_static mount also its bearing in base_link and, when its base is seen, a flat-ground range
with their sigmas) and annotated images like the paper's Fig. 7 (red: sky windows, green:
trunk windows, blue: floor windows; yellow lines: trunk axes).
"""

from __future__ import annotations

import csv
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from vitrude.errors import ImageDecodeError, VitrudeError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
# spread of the window-based base row against the truth on the simulated default run (px)
BASE_ROW_SIGMA_PX = 17.0
# spread of the detected trunk column as a bearing on the same run: 0.53 deg at fx = 500 px
BEARING_SIGMA_PX = 5.0


def _images_of(source: Path) -> list[Path]:
    if source.is_file():
        return [source]
    return sorted(p for p in source.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def _is_bag(source: Path) -> bool:
    from vitrude.bags import bag_storage_kind

    if source.is_file():
        return source.suffix in (".bag", ".mcap", ".db3")
    return bag_storage_kind(source) == "ros2-folder" and (source / "metadata.yaml").exists()


def camera_of_bag(source: Path, image_topic: str | None):
    """The camera (intrinsics from CameraInfo, mount from /tf_static) of a bag, or None."""
    from vitrude.bags import BagReader, TopicChoice
    from vitrude.camera import Camera

    if not _is_bag(source):
        return None
    with BagReader(source, TopicChoice(image=image_topic)) as reader:
        intrinsics = reader.camera_intrinsics()
        mount = reader.camera_mount()
    if intrinsics is None or mount is None:
        return None
    return Camera(intrinsics, mount)


def _iter_source(source: Path, image_topic: str | None) -> Iterator[tuple[str, int, NDArray[np.uint8]]]:
    """(source name, stamp_ns, RGB image) for every frame of a bag or image of a folder."""
    from vitrude.bags import BagReader, TopicChoice

    if _is_bag(source):
        with BagReader(source, TopicChoice(image=image_topic)) as reader:
            topic = reader.image_topic()
            for frame in reader.frames():
                yield str(topic), frame.stamp_ns, frame.image
        return
    for path in _images_of(source):
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise ImageDecodeError(f"{path}: cannot read this image (corrupt or not an image)")
        yield path.name, 0, cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def _bearing_columns(detection, camera) -> list[str]:
    """bearing_rad, sigma_rad, range_m, range_sigma_m of a detection ('' when unknown)."""
    if camera is None:
        return ["", "", "", ""]
    from vitrude.camera import bearing_observation

    obs = bearing_observation(detection, camera, sigma_u_px=BEARING_SIGMA_PX, sigma_v_px=BASE_ROW_SIGMA_PX)
    rng = ["", ""] if obs.range_m is None else [f"{obs.range_m:.3f}", f"{obs.range_sigma_m:.3f}"]
    return [f"{obs.bearing_rad:.5f}", f"{obs.sigma_rad:.5f}", *rng]


def detect_to_folder(
    source: Path,
    model: Path,
    out: Path,
    image_topic: str | None = None,
    annotate_every: int = 25,
    progress: Callable[..., Any] | None = None,
    truth_dir: Path | None = None,
):
    """Run the detector; returns (images, trunk instances, InstanceScores or None). With
    ``truth_dir`` (a simulated run's truth/), detections are scored against visible.csv."""
    from vitrude.detect.detector import TrunkDetector
    from vitrude.evaluate import InstanceScores, required_trunks, seen_trunks, truth_axis_columns
    from vitrude.plot import annotate_windows, save_image

    source, out = Path(source), Path(out)
    if not source.exists():
        raise VitrudeError(f"{source}: no such bag, image or folder")
    detector = TrunkDetector.load(model)
    camera = camera_of_bag(source, image_topic)
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / "detections.csv"
    tmp = csv_path.with_name(".detections.csv.partial")
    n_images = n_det = 0
    truth, no_rows = None, None
    if truth_dir is not None:
        from vitrude.sim.simulate import read_visible_by_stamp

        truth, no_rows = read_visible_by_stamp(truth_dir)
    scores = InstanceScores() if truth is not None else None
    matched_truth = 0
    bag = _is_bag(source)
    total = None if bag else len(_images_of(source))
    bar = progress(total or 0, "frame", "detecting") if progress is not None else None
    try:
        with tmp.open("w", newline="", encoding="utf-8") as fh:
            writer = csv.writer(fh)
            writer.writerow(
                [
                    "source",
                    "stamp_ns",
                    "u_px",
                    "v_base_px",
                    "score",
                    "bearing_rad",
                    "sigma_rad",
                    "range_m",
                    "range_sigma_m",
                    "v_px",
                    "width_px",
                ]
            )
            for name, stamp, rgb in _iter_source(source, image_topic):
                found, windows = detector.detect_with_windows(rgb, stamp)
                if truth is not None and scores is not None:
                    rows = truth.get(stamp)
                    matched_truth += rows is not None
                    if rows is None:  # no trunk in view in this frame
                        rows = no_rows
                    scores.add_frame(
                        np.array([d.u_px for d in found]),
                        truth_axis_columns(rows, np.array([np.nan if d.v_px is None else d.v_px for d in found])),
                        rows["width_px"],
                        required_trunks(rows, rgb.shape[0]),
                        seen_trunks(rows),
                    )
                for d in found:
                    writer.writerow(
                        [
                            name,
                            stamp,
                            f"{d.u_px:.1f}",
                            "" if d.v_base_px is None else f"{d.v_base_px:.1f}",
                            f"{d.score:.4f}",
                            *_bearing_columns(d, camera),
                            "" if d.v_px is None else f"{d.v_px:.1f}",
                            "" if d.width_px is None else f"{d.width_px:.1f}",
                        ]
                    )
                if not bag or (annotate_every and n_images % annotate_every == 0):
                    stem = Path(name).stem if not bag else f"frame_{n_images:06d}"
                    save_image(out / f"{stem}_detections.png", annotate_windows(rgb, windows, detector.classes, found))
                n_images += 1
                n_det += len(found)
                if bar is not None:
                    bar.update(1)
        if truth is not None and n_images and not matched_truth:
            raise VitrudeError(f"{truth_dir}: none of its stamps is a frame of {source}; is it the truth of this bag?")
        os.replace(tmp, csv_path)
    finally:
        if bar is not None:
            bar.close()
        tmp.unlink(missing_ok=True)
    return n_images, n_det, scores
