"""Where the detector, the bags and (later) slam meet: bag or images in, results folder out.

``detect_to_folder`` runs a trained detector over a bag, an image or a folder of images and
writes ``detections.csv`` (one row per trunk instance; for a bag with CameraInfo and a
/tf_static mount also its bearing in base_link and, when its base is seen, a flat-ground range
with their sigmas) and annotated images like the paper's Fig. 7 (red: sky windows, green:
trunk windows, blue: floor windows; yellow lines: trunk axes).
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from numpy.typing import NDArray

from vitrude.config import to_mapping, with_assignments
from vitrude.cvarrays import u8
from vitrude.errors import BagError, ImageDecodeError, VitrudeError

if TYPE_CHECKING:
    from vitrude.bags import TopicChoice
    from vitrude.camera import Camera

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
# spread of the base row (where the trunk's edges end) against the truth on the simulated
# default run, tails included (px; robust spread 2-3 px, 90 % within 20 px)
BASE_ROW_SIGMA_PX = 4.0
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


def camera_of_bag(source: Path | str, image_topic: str | None):
    """The camera (intrinsics from CameraInfo, mount from /tf_static) of a bag, or None."""
    from vitrude.bags import BagReader, TopicChoice

    source = Path(source)
    if not _is_bag(source):
        return None
    with BagReader(source, TopicChoice(image=image_topic)) as reader:
        return _camera_of_reader(reader)


def _camera_of_reader(reader):
    """The camera of an open :class:`vitrude.bags.BagReader`, or None without CameraInfo or
    a camera mount."""
    from vitrude.camera import Camera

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
        yield path.name, 0, u8(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))


def _bearing_columns(detection, camera, ground_slope_deg: float = 3.0) -> list[str]:
    """bearing_rad, sigma_rad, range_m, range_sigma_m, width_rad of a detection, from the
    base_link origin ('' when unknown); the range sigma allows for a local ground slope of
    ``ground_slope_deg``."""
    obs = _observation(detection, camera, ground_slope_deg, from_camera=False)
    if obs is None:
        return ["", "", "", "", ""]
    width = "" if obs.width_rad is None else f"{obs.width_rad:.6f}"
    return [f"{obs.bearing_rad:.5f}", f"{obs.sigma_rad:.5f}", *_range_cells(obs), width]


def _camera_bearing_columns(detection, camera, ground_slope_deg: float = 3.0) -> list[str]:
    """camera_bearing_rad, camera_range_m, camera_range_sigma_m of a detection: from the camera
    centre ('' when unknown; the bearing's sigma is sigma_rad's)."""
    obs = _observation(detection, camera, ground_slope_deg, from_camera=True)
    if obs is None:
        return ["", "", ""]
    return [f"{obs.bearing_rad:.5f}", *_range_cells(obs)]


def _range_cells(obs) -> list[str]:
    """range_m, range_sigma_m of an observation as detections.csv writes them ('' without)."""
    return ["", ""] if obs.range_m is None else [f"{obs.range_m:.3f}", f"{obs.range_sigma_m:.3f}"]


def _observation(detection, camera, ground_slope_deg: float, from_camera: bool):
    """``vitrude.camera.bearing_observation`` with the detector's sigmas (None without a camera)."""
    if camera is None:
        return None
    import math

    from vitrude.camera import bearing_observation

    return bearing_observation(
        detection,
        camera,
        sigma_u_px=BEARING_SIGMA_PX,
        sigma_v_px=BASE_ROW_SIGMA_PX,
        ground_slope_rad=math.radians(ground_slope_deg),
        from_camera=from_camera,
    )


def detect_to_folder(
    source: Path,
    model: Path,
    out: Path,
    image_topic: str | None = None,
    annotate_every: int = 25,
    progress: Callable[..., Any] | None = None,
    truth_dir: Path | None = None,
    ground_slope_deg: float = 3.0,
    grouping_set: Sequence[str] = (),
    jobs: int = 1,
):
    """Run the detector; returns (images, trunk instances, InstanceScores or None). With
    ``truth_dir`` (a simulated run's truth/), detections are scored against visible.csv. The
    ranges' sigmas allow for a local ground slope of ``ground_slope_deg`` (0: flat terraces).
    ``grouping_set``: ``grouping.KEY=VALUE`` changes to the model's instance settings
    (``vitrude.detect.detector.with_grouping_assignments``). ``jobs``: frames detected in this
    many processes at once (the files the same as with one)."""
    from vitrude.detect.detector import TrunkDetector, with_grouping_assignments
    from vitrude.evaluate import InstanceScores, required_trunks, seen_trunks, truth_axis_columns
    from vitrude.plot import annotate_windows, save_image

    source, out = Path(source), Path(out)
    if not source.exists():
        raise VitrudeError(f"{source}: no such bag, image or folder")
    detector = TrunkDetector.load(model)
    detector.settings = with_grouping_assignments(detector.settings, grouping_set)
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
                    "width_rad",
                    "v_px",
                    "width_px",
                    "u_base_px",
                    "camera_bearing_rad",
                    "camera_range_m",
                    "camera_range_sigma_m",
                ]
            )
            for name, stamp, rgb, (found, windows) in _detected(detector, _iter_source(source, image_topic), jobs):
                if truth is not None and scores is not None:
                    rows = truth.get(stamp)
                    matched_truth += rows is not None
                    if rows is None:  # no trunk in view in this frame
                        rows = no_rows
                    assert rows is not None  # read together with truth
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
                            *_bearing_columns(d, camera, ground_slope_deg),
                            "" if d.v_px is None else f"{d.v_px:.1f}",
                            "" if d.width_px is None else f"{d.width_px:.1f}",
                            "" if d.u_base_px is None else f"{d.u_base_px:.1f}",
                            *_camera_bearing_columns(d, camera, ground_slope_deg),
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


def _detected(detector, frames: Iterator[tuple[str, int, NDArray[np.uint8]]], jobs: int):
    """(name, stamp_ns, rgb, (detections, windows)) of each frame in order: ``detector``'s
    ``detect_with_windows`` here (``jobs`` 1) or in ``jobs`` worker processes, each with its own
    copy of the detector, at most two frames a worker in flight; on one thread each way
    (``_one_thread``), so that both write the same numbers."""
    if jobs <= 1:
        with _one_thread():
            for name, stamp, rgb in frames:
                yield name, stamp, rgb, detector.detect_with_windows(rgb, stamp)
        return
    import multiprocessing
    from collections import deque
    from concurrent.futures import ProcessPoolExecutor

    context = multiprocessing.get_context("spawn")  # no fork of a process holding OpenCV's threads
    with ProcessPoolExecutor(jobs, mp_context=context, initializer=_start_worker, initargs=(detector,)) as pool:
        pending: deque = deque()
        try:
            for name, stamp, rgb in frames:
                pending.append((name, stamp, rgb, pool.submit(_detect_in_worker, rgb, stamp)))
                while len(pending) >= 2 * jobs:
                    yield _collected(pending.popleft())
            while pending:
                yield _collected(pending.popleft())
        finally:
            for *_frame, future in pending:
                future.cancel()


def _collected(submitted: tuple):
    """(name, stamp_ns, rgb, (detections, windows)) of a frame submitted to the pool."""
    name, stamp, rgb, future = submitted
    return name, stamp, rgb, future.result()


@contextmanager
def _one_thread() -> Iterator[None]:
    """BLAS and OpenCV on one thread while detecting: a multithreaded BLAS sums the SVM's
    products in another order (the scores' last digits change with the thread count), and the
    workers of ``jobs`` must not share the cores out twice."""
    from threadpoolctl import threadpool_limits

    before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with threadpool_limits(limits=1):
            yield
    finally:
        cv2.setNumThreads(before)


_WORKER_DETECTOR = None


def _start_worker(detector) -> None:
    """A detection worker's start: BLAS and OpenCV on one thread for its whole life (as
    ``_one_thread``; threadpoolctl's limits called, not entered, stay set), the detector kept
    for its frames."""
    from threadpoolctl import threadpool_limits

    global _WORKER_DETECTOR
    cv2.setNumThreads(1)
    threadpool_limits(limits=1)
    _WORKER_DETECTOR = detector


def _detect_in_worker(rgb: NDArray[np.uint8], stamp_ns: int):
    assert _WORKER_DETECTOR is not None  # set by _start_worker
    return _WORKER_DETECTOR.detect_with_windows(rgb, stamp_ns)


# ---- localize: bag + detections -> trajectory, trunk map, associations ---------------------------

ODOMETRY_SCALE_PRIOR_SIGMA = 0.05  # the odometry scale's prior about 1, when it is estimated
# a wheel driver's covariance is its nominal noise, not its scale error, heading drift or slips:
# x3 localized better than x1 on all three simulated vineyards (docs/benchmarks.md)
DEFAULT_ODOMETRY_COVARIANCE_SCALE = 3.0
RPE_DELTA_M = 5.0  # the heading error against the truth is measured over this much path
# a trunk's diameter in the map from its sightings at least this wide: narrower ones are a few
# quantised pixels (docs/benchmarks.md, session 13)
MIN_DIAMETER_WIDTH_PX = 8.0


@dataclass(frozen=True)
class PriorMapChoice:
    """Localize against a prior trunk map (``slam.localize``): its CSV (``slam.io.
    read_trunk_map_csv``: a trunks.csv of ours, a survey with id, x_m, y_m), one position
    sigma (m) for all its trunks (None: the file's covariances), and the run's start pose in
    the map's frame (x m, y m, yaw rad); ``particle_filter``: a particle filter against the
    map beside the graph or not (``PriorMapSettings.particle_filter``; None: as the settings say)."""

    path: Path
    sigma_m: float | None = None
    start_pose_xyyaw: tuple[float, float, float] = (0.0, 0.0, 0.0)
    particle_filter: bool | None = None


LOCALIZE_FILES = (
    "trajectory.tum",
    "keyframes.tum",
    "trunks.csv",
    "trunks.geojson",
    "associations.csv",
    "summary.json",
    "map.png",
)


def read_detection_bearings(
    path: Path, ranges_within_m: float | None = None, from_camera: bool = False
) -> tuple[list, NDArray[np.int64], int]:
    """The bearing observations of a ``detections.csv`` (rows without a bearing are left out),
    the 0-based detection row of each and the number of rows. A range is kept when it is at most
    ``ranges_within_m`` (None: bearings only): the detector's flat-ground ranges are honest
    within about 4-8 m (docs/detection.md). The apparent width is read where there is one
    (the ``width_rad`` column; files written before it have none). ``from_camera``: the
    bearings and ranges from the camera centre (``camera_bearing_rad``, ``camera_range_m``,
    ``camera_range_sigma_m``; a file without them, written before them, says so), else from
    base_link."""
    path = Path(path)
    if not path.is_file():
        raise VitrudeError(f"{path}: no such detections file (write one with `vitrude detect BAG`)")
    try:
        return _read_detection_bearings(path, ranges_within_m, from_camera)
    except (UnicodeDecodeError, csv.Error) as err:
        raise VitrudeError(f"{path}: not a vitrude detections.csv (not a text CSV: {err})") from None


def _read_detection_bearings(
    path: Path, ranges_within_m: float | None, from_camera: bool
) -> tuple[list, NDArray[np.int64], int]:
    """``read_detection_bearings`` of a file that exists."""
    from slam.errors import RecordError
    from slam.types import BearingObservation

    observations, rows = [], []
    n_rows = 0
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        missing = {"stamp_ns", "bearing_rad", "sigma_rad", "range_m", "range_sigma_m"} - set(reader.fieldnames or ())
        if missing:
            raise VitrudeError(f"{path}: not a vitrude detections.csv (no column {', '.join(sorted(missing))})")
        if from_camera and not _has_camera_bearings(reader.fieldnames):
            raise VitrudeError(
                f"{path}: no camera_bearing_rad column (written by an older vitrude detect): detect again, "
                "or localize from its base_link bearings"
            )
        prefix = "camera_" if from_camera else ""  # the same columns, from the camera centre
        bearing_column, range_column, sigma_column = (
            f"{prefix}{c}" for c in ("bearing_rad", "range_m", "range_sigma_m")
        )
        for k, row in enumerate(reader):
            n_rows = k + 1
            if not row[bearing_column]:
                continue
            try:
                stamp, bearing, sigma = int(row["stamp_ns"]), float(row[bearing_column]), float(row["sigma_rad"])
                rng = float(row[range_column]) if row[range_column] else None
                rng_sigma = float(row[sigma_column]) if row[sigma_column] else None
                width = float(row["width_rad"]) if row.get("width_rad") else None
                if rng is None or ranges_within_m is None or rng > ranges_within_m:
                    rng = rng_sigma = None
                observations.append(BearingObservation(stamp, bearing, sigma, rng, rng_sigma, width_rad=width))
            except (ValueError, RecordError) as err:
                raise VitrudeError(f"{path}, line {k + 2}: {err}") from None
            rows.append(k)
    if not observations:
        raise VitrudeError(
            f"{path}: no detection has a bearing (the bag needs CameraInfo and a /tf_static camera mount)"
        )
    return observations, np.array(rows, np.int64), n_rows


def _has_camera_bearings(fieldnames) -> bool:
    return {"camera_bearing_rad", "camera_range_m", "camera_range_sigma_m"} <= set(fieldnames or ())


# where `vitrude localize` takes the bearings from; "auto": the camera centre where it can
BEARINGS_FROM = ("auto", "base_link", "camera")


def _bearings_origin(asked: str, detections: Path, camera_unread: str | None) -> tuple[str, str | None]:
    """Where the bearings are taken from ("base_link" or "camera") for ``asked`` (one of
    ``BEARINGS_FROM``), and for "auto" falling back to base_link, why: the camera's need
    detections.csv's camera_* columns and the bag's camera mount (``camera_unread``: why the
    bag's camera was not read, None when it was). "camera" asked without the mount: one error."""
    if asked == "base_link":
        return asked, None
    if camera_unread is not None:
        if asked == "camera":
            raise VitrudeError(f"--bearings-from camera: {camera_unread}; the mount is where they are measured from")
        return "base_link", f"no camera mount from the bag ({camera_unread})"
    if asked == "auto":
        path = Path(detections)
        try:
            with path.open(newline="", encoding="utf-8") as fh:
                fieldnames = next(csv.reader(fh), [])
        except (OSError, ValueError, csv.Error):
            return "camera", None  # read_detection_bearings says what is wrong with the file
        if not _has_camera_bearings(fieldnames):
            return "base_link", f"{path} has no camera_bearing_rad column (written by an older vitrude detect)"
    return "camera", None


def localize_settings(
    odometry_covariance_scale: float = DEFAULT_ODOMETRY_COVARIANCE_SCALE,
    max_range_m: float = 8.0,
    odometry_scale_prior_sigma: float = 0.0,
    robust_kernel: str = "huber",
    loop_closures: bool = False,
    camera=None,
):
    """The back end's settings for a vineyard run: ``robust_kernel``, weak landmark priors, 5 deg
    of parallax before a bearing-only trunk is mapped, continuity over 8 keyframes, 4 sightings
    before a track is a trunk, trunks beyond ``max_range_m`` not mapped, the trunks' apparent
    widths a second continuity cue where the detections have them,
    iSAM2 stepping by Gauss-Newton, the odometry covariance times ``odometry_covariance_scale`` (default
    ``DEFAULT_ODOMETRY_COVARIANCE_SCALE``), the odometry's scale estimated
    with a prior of ``odometry_scale_prior_sigma`` (0: not estimated). No detection re-observes
    a trunk mapped long ago (online, in rows of look-alike trunks, most such decisions were
    wrong); with ``loop_closures`` the loops are closed after the run instead, by registering
    stretches of the map onto the older map (``slam.loop_closure``: trunks with ranges only).
    With ``camera`` (a :class:`vitrude.camera.Camera`) the map's diameters are read off the
    sightings at least ``MIN_DIAMETER_WIDTH_PX`` wide, seen from its mount. The defaults are
    the best of those measured on the simulated vineyards (docs/benchmarks.md)."""
    from slam.association import AssociationSettings
    from slam.landmarks import DiameterSettings
    from slam.localize import LocalizeSettings
    from slam.loop_closure import RegistrationSettings
    from slam.smoother import SlamSettings

    diameters = DiameterSettings()
    if camera is not None:
        x_m, y_m = (float(v) for v in camera.mount.translation_base_m[:2])
        diameters = DiameterSettings(MIN_DIAMETER_WIDTH_PX / camera.intrinsics.fx_px, (x_m, y_m))
    return LocalizeSettings(
        slam=SlamSettings(
            robust_kernel=robust_kernel,  # type: ignore[arg-type]
            landmark_prior_sigma_m=50.0,
            min_parallax_deg=5.0,
            odometry_scale_prior_sigma=odometry_scale_prior_sigma,
            # without a map too: the five detector vineyards the same to the millimetre as
            # dogleg, the simulator check's ten draws with the true ids the same (their own
            # association either way), the true ids' solve in a third of dogleg's time, a
            # 20-minute run in 0.40x (docs/benchmarks.md, session 25)
            isam2_optimizer="gauss-newton",
        ),
        # continuity means seen a moment ago: 8 keyframes (2.4 m of travel at 0.3 m); with 25 a
        # mapped trunk's ray took over the next trunk's track. A track becomes a trunk at 4
        # sightings (3 let more mixed tracks in). Both measured on two vineyards (docs/benchmarks.md).
        # No online re-observation: on the simulator's truth bearings 9 in 10 of the
        # re-observations and merges were of the wrong trunk (rows of look-alike trunks), and
        # without them all three runs localize better (docs/benchmarks.md). The trunks' widths
        # are a second continuity cue (0.17: the detector's spread; capped at 4: a width
        # mismatch alone never rejects): on the detector's bearings all three runs localize
        # better, ATE and heading, and on the truth draws the heading (docs/benchmarks.md)
        association=AssociationSettings(
            max_range_m=max_range_m,
            min_parallax_deg=5.0,
            active_keyframes=8,
            min_sightings=4,
            single_reobservation=False,
            track_reobservation=False,
            width_log_sigma=0.17,
            width_cost_cap=4.0,
        ),
        odometry_covariance_scale=odometry_covariance_scale,
        loop_closure=RegistrationSettings() if loop_closures else None,
        diameters=diameters,
    )


def localize_to_folder(
    bag: Path,
    out: Path,
    detections: Path,
    truth_dir: Path | None = None,
    ranges_within_m: float | None = None,
    odometry_covariance_scale: float = DEFAULT_ODOMETRY_COVARIANCE_SCALE,
    max_range_m: float = 8.0,
    estimate_scale: bool | None = None,
    robust_kernel: str = "huber",
    loop_closures: bool = False,
    settings_set: Sequence[str] = (),
    topics: TopicChoice | None = None,
    prior_map: PriorMapChoice | None = None,
    bearings_from: str = "auto",
    known_trunk_ids: NDArray[np.int64] | None = None,
) -> dict:
    """Localize a recorded run from its wheel odometry and the trunk bearings of its detections:
    writes the ``LOCALIZE_FILES`` into ``out`` (all of them or, on an error, none) and returns
    the summary. With ``truth_dir`` (a simulated run's truth/) the summary has the ATE of the
    estimate and of dead reckoning and the map's scores against the true trunks.
    ``estimate_scale`` (None: when ranges are used) lets the final polish estimate one odometry
    scale factor (prior 1 +- ``ODOMETRY_SCALE_PRIOR_SIGMA``); without ranges nothing metric
    constrains it. ``settings_set``: ``KEY=VALUE`` changes of the back end's settings
    (``vitrude.config.with_assignments`` on ``localize_settings``'s). ``topics``: the bag's
    odometry and image topics by name (None: found by type). ``prior_map``: localize against
    it (the trajectory and map in its frame; against the truth the ATE is then also taken
    without alignment). ``bearings_from``: "base_link" (detections.csv's bearing_rad, range_m),
    "camera" (its camera_* columns, measured from the camera centre: the back end's poses are
    then the camera's, ``slam.localize(..., sensor_xy_m=)`` the bag's mount) or "auto" (the
    camera's where the file has its columns and the bag its mount, else base_link's; the
    summary's ``bearings_from`` says which, ``bearings_from_why`` why not the camera's).
    ``known_trunk_ids``: one trunk id per row of detections.csv (< 0: none), given to the back
    end instead of its own association (``slam.localize(known_ids=)``; against a prior map,
    its ids): what a right association would make of these detections, e.g. with a simulated
    run's true ids (``vitrude.evaluate.detection_rows_truth_ids``)."""
    import json
    import shutil

    from slam.io import (
        format_associations_csv,
        format_trunk_map_csv,
        format_trunk_map_geojson,
        format_tum,
        read_trunk_map_csv,
    )
    from slam.keyframes import dead_reckoning
    from slam.localize import localize
    from vitrude.bags import BagReader

    bag, out = Path(bag), Path(out)
    if not bag.exists():
        raise VitrudeError(f"{bag}: no such bag")
    if estimate_scale is None:
        estimate_scale = ranges_within_m is not None
    prior = None if prior_map is None else read_trunk_map_csv(prior_map.path)
    if bearings_from not in BEARINGS_FROM:
        raise VitrudeError(f"bearings_from must be one of {', '.join(BEARINGS_FROM)}, got {bearings_from!r}")
    with BagReader(bag, topics) as reader:
        odometry_topic = reader.odometry_topic()
        odometry = list(reader.odometry())
        camera, camera_unread = _diameters_camera(reader)
    if len(odometry) < 2:
        raise VitrudeError(f"{bag}: {len(odometry)} odometry message(s); localizing needs a run")
    bearings_from, bearings_from_why = _bearings_origin(bearings_from, detections, camera_unread)
    from_camera = bearings_from == "camera"
    observations, rows, n_rows = read_detection_bearings(detections, ranges_within_m, from_camera)
    known = None
    if known_trunk_ids is not None:
        if len(known_trunk_ids) != n_rows:
            raise VitrudeError(f"{detections}: {n_rows} rows, but {len(known_trunk_ids)} known trunk ids")
        known = np.asarray(known_trunk_ids, np.int64)[rows]
    sensor_xy_m = (0.0, 0.0)
    if from_camera:
        assert camera is not None  # _bearings_origin chose the camera's only with its mount
        sensor_xy_m = (float(camera.mount.x_m), float(camera.mount.y_m))
    settings = with_assignments(  # a wrong --set: `vitrude localize` has said so before reading
        localize_settings(
            odometry_covariance_scale,
            max_range_m,
            ODOMETRY_SCALE_PRIOR_SIGMA if estimate_scale else 0.0,
            robust_kernel,
            loop_closures,
            camera,
        ),
        settings_set,
    )
    start = (0.0, 0.0, 0.0)
    if prior_map is not None:
        start = prior_map.start_pose_xyyaw
        if prior_map.sigma_m is not None:
            settings = replace(settings, prior_map=replace(settings.prior_map, sigma_m=prior_map.sigma_m))
        if prior_map.particle_filter is not None:
            settings = replace(
                settings, prior_map=replace(settings.prior_map, particle_filter=prior_map.particle_filter)
            )
    result = localize(
        odometry, observations, settings, start, known_ids=known, prior_map=prior, sensor_xy_m=sensor_xy_m
    )
    dead = dead_reckoning(odometry)
    trunk_ids = np.full(n_rows, -1, np.int64)  # one per row of detections.csv
    trunk_ids[rows] = result.trunk_ids
    summary: dict[str, Any] = {
        "bag": str(bag),
        "detections": str(detections),
        "odometry_topic": odometry_topic,
        "bearings": len(observations),
        # where they are measured from: base_link, or the camera centre (at sensor_xy_m in base_link)
        "bearings_from": bearings_from,
        "bearings_from_why": bearings_from_why,  # auto, and not the camera's: why (else None)
        "known_trunk_ids": known_trunk_ids is not None,  # given, not associated
        "sensor_xy_m": list(sensor_xy_m),
        "with_range": int(sum(o.range_m is not None for o in observations)),
        "with_width": int(sum(o.width_rad is not None for o in observations)),
        "ranges_within_m": ranges_within_m,
        "odometry_covariance_scale": odometry_covariance_scale,
        "max_range_m": max_range_m,
        "robust_kernel": robust_kernel,
        "loop_closures": loop_closures,
        "settings_set": list(settings_set),
        "settings": to_mapping(settings),  # the back end's, in full: what ran
        "odometry_scale": result.diagnostics["odometry_scale"] if estimate_scale else None,
        "odometry_scale_rejected": result.diagnostics["odometry_scale_rejected"],
        "keyframes": len(result.keyframes.stamps_ns),
        "trunks": len(result.trunk_map),
        "trunks_with_diameter": int(np.sum(np.isfinite(result.trunk_map.diameters_m))),
        # why the diameters took every width, from base_link (None: the bag's camera was read)
        "diameters_camera_unread": camera_unread,
        "bearings_associated": int(np.sum(result.trunk_ids >= 0)),
        "prior_map": None if prior_map is None else str(prior_map.path),
        "start_pose_xyyaw": list(start),
        "diagnostics": result.diagnostics,
    }
    truth = _truth_scores(truth_dir, result, dead, prior is not None) if truth_dir is not None else None
    if truth is not None:
        summary["truth"] = truth["scores"]
    staging = out / ".localize.partial"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    try:
        (staging / "trajectory.tum").write_text(format_tum(result.trajectory))
        (staging / "keyframes.tum").write_text(format_tum(result.keyframes))
        (staging / "trunks.csv").write_text(format_trunk_map_csv(result.trunk_map))
        (staging / "trunks.geojson").write_text(format_trunk_map_geojson(result.trunk_map))
        (staging / "associations.csv").write_text(format_associations_csv(trunk_ids))
        (staging / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
        _plot_localization(staging / "map.png", result, dead, truth)
        for name in LOCALIZE_FILES:
            os.replace(staging / name, out / name)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return summary


def _diameters_camera(reader) -> tuple[Camera | None, str | None]:
    """The camera of an open bag, for the map's diameters (``localize_settings``), and None; or
    None and why there is none: localizing from a detections.csv needs no camera, so a bag
    whose camera cannot be read (several image topics, a damaged CameraInfo, none recorded)
    localizes all the same, its diameters from every width (and the summary says why)."""
    try:
        camera = _camera_of_reader(reader)
    except BagError as err:
        return None, str(err).splitlines()[0]
    if camera is None:
        return None, f"{reader.path}: no CameraInfo, or no camera mount in /tf_static"
    return camera, None


def _truth_scores(truth_dir: Path, result, dead, in_map_frame: bool = False) -> dict:
    """ATE (SE(2) and Sim(2)) and the heading error over ``RPE_DELTA_M`` of path (RPE; None on a
    shorter run) of the estimate and of dead reckoning against truth/trajectory.tum, and the map
    (SE(2)-aligned as the trajectory, 0.3 m radius) against the true trunks within 6 m of the
    keyframes' true poses (the ones the run passed), with the matched trunks' diameters: the
    median of estimated / true and the median relative error (None without diameters).
    ``in_map_frame`` (localized against a prior map in the truth's frame): the ATE without
    alignment too, and the map and plot not aligned."""
    from slam.io import read_tum
    from slam.metrics import IDENTITY, associate, ate, map_scores
    from vitrude.sim.simulate import read_truth_trunks_with_diameters

    truth_dir = Path(truth_dir)
    _ids, trunk_xy, trunk_diameters = read_truth_trunks_with_diameters(truth_dir)
    truth = read_tum(truth_dir / "trajectory.tum")  # a missing or damaged file: one SlamError line
    est, est_sim = ate(result.trajectory, truth, align=True), ate(result.trajectory, truth, align=True, with_scale=True)
    dr, dr_sim = ate(dead, truth, align=True), ate(dead, truth, align=True, with_scale=True)
    _i, j = associate(result.keyframes, truth, max_dt_ns=50_000_000)
    near = np.min(np.linalg.norm(trunk_xy[:, None] - truth.poses_xyyaw[j][None, :, :2], axis=2), axis=1) <= 6.0
    alignment = IDENTITY if in_map_frame else est.alignment
    scores = map_scores(result.trunk_map, trunk_xy[near], radius_m=0.3, alignment=alignment)
    ratio = result.trunk_map.diameters_m[scores.matches[:, 0]] / trunk_diameters[near][scores.matches[:, 1]]
    ratio = ratio[np.isfinite(ratio)]
    return {
        "truth": truth,
        "trunk_xy": trunk_xy,
        "alignment": alignment,
        "in_map_frame": in_map_frame,
        "dead_alignment": dr.alignment,
        "scores": {
            "ate_unaligned_rmse_m": ate(result.trajectory, truth, align=False).rmse_m if in_map_frame else None,
            "ate_rmse_m": est.rmse_m,
            "ate_sim2_rmse_m": est_sim.rmse_m,
            "dead_reckoning_ate_rmse_m": dr.rmse_m,
            "dead_reckoning_ate_sim2_rmse_m": dr_sim.rmse_m,
            "rpe_delta_m": RPE_DELTA_M,
            "rpe_rot_deg": heading_error_deg(result.trajectory, truth),
            "dead_reckoning_rpe_rot_deg": heading_error_deg(dead, truth),
            "map_trunks_near_route": int(np.sum(near)),
            "map_recall": scores.recall,
            "map_precision": scores.precision,
            "map_rmse_m": scores.rmse_m,
            "map_diameter_trunks": len(ratio),  # matched trunks with a diameter
            "map_diameter_ratio_median": float(np.median(ratio)) if len(ratio) else None,
            "map_diameter_error_median": float(np.median(np.abs(ratio - 1.0))) if len(ratio) else None,
        },
    }


def unassociated_line(diagnostics: dict) -> str:
    """Where the bearings that are not in the map went (``slam.localize.SlamResult.diagnostics``):
    between keyframes, outside the odometry, or in tracks that never became trunks (by reason,
    most first; ``slam.association.DROP_REASONS``)."""
    from slam.association import DROP_REASONS

    by_reason = diagnostics["association"]["dropped_detections_by_reason"]
    reasons = ", ".join(f"{n} {DROP_REASONS[k]}" for k, n in sorted(by_reason.items(), key=lambda kv: -kv[1]) if n)
    outside = diagnostics["observations_outside_odometry"]
    return (
        f"not associated: {diagnostics['observations_skipped_between_keyframes']} bearings between keyframes, "
        + (f"{outside} outside the odometry's time span, " if outside else "")
        + f"{diagnostics['association']['dropped_detections']} in tracks that never became trunks"
        + (f" ({reasons})" if reasons else "")
    )


def prior_map_line(diagnostics: dict) -> str | None:
    """What a run against a prior map saw (``slam.localize.SlamResult.diagnostics``): the map's
    trunks seen, the pose searches, the particle filter's pose taken, its re-seeds and triggered
    checks, each slip's keyframes associated again, the start's wait; None without a map."""
    if "prior_map" not in diagnostics:
        return None
    p, a = diagnostics["prior_map"], diagnostics["association"]
    return (
        f"against the prior map: {p['trunks_seen']} of its {p['trunks']} trunks seen "
        f"({p['observations_of_prior_trunks']} bearings), {p['new_trunks']} new trunks; "
        f"the pose searched for at {a['pose_searches']} keyframes, fixed after {a['pose_searches_fitted']}"
        + (
            f"; the particle filter's pose taken at {a['pose_hints_taken']} "
            f"(apart from the graph's at {a['pose_hints_apart']}; its cloud {p['particles_median']} "
            f"particles, median of the keyframes, at most {p['particles_max']})"
            if "particle_resamples" in p
            else ""
        )
        + (
            f"; the filter seeded again at keyframes {', '.join(map(str, p['particle_reseeds']))} "
            "(its cloud elsewhere than the bearings fit)"
            if p.get("particle_reseeds")
            else ""
        )
        + (
            f"; it looked about it at {len(p['particle_reseed_checks_triggered'])} keyframes "
            "after the start's checks, where its fit fell"
            if p.get("particle_reseed_checks_triggered")
            else ""
        )
        + "".join(
            f"; a slip into keyframe {s['slip_into_keyframe']} (found at {s['reseeded_at_keyframe']}): "
            f"{s['keyframes_associated_again']} keyframes associated again "
            f"({s['detections_assigned_again']} bearings, {s['observations_dropped']} before)"
            for s in p.get("slips", [])
        )
        + (
            f"; {a['prior_waits']} keyframes at the start waited for the pose "
            f"({a['prior_backfilled']} of their bearings assigned once it was found)"
            if a["prior_waits"]
            else ""
        )
    )


# against a prior map, the graph's pose and the particle filter's disagree (beyond
# association.pose_hint_disagreement_probability) at 0-2 of about 730 keyframes on the eighteen
# simulator draws and ten detector vineyards that end within 10 cm, and at 189-365 on the runs
# lost for good (a start off by more than its sigmas say; docs/benchmarks.md, session 26)
LOST_APART_FRACTION = 0.05
LOST_APART_MIN = 10


def lost_on_map_line(summary: dict) -> str | None:
    """A warning when a run against a prior map is likely lost (``localize_to_folder``'s
    summary): the graph's pose and the particle filter's disagreed at ``LOST_APART_FRACTION``
    of the keyframes or more (and at least ``LOST_APART_MIN``); None otherwise."""
    if "particle_resamples" not in summary["diagnostics"].get("prior_map", {}):
        return None  # no prior map, or no filter
    apart, keyframes = summary["diagnostics"]["association"]["pose_hints_apart"], summary["keyframes"]
    if apart < max(LOST_APART_MIN, LOST_APART_FRACTION * keyframes):
        return None
    p = summary["settings"]["prior_map"]
    return (
        f"the graph's pose and the particle filter's disagreed at {apart} of {keyframes} keyframes: the run is "
        f"likely lost on the prior map. Is --start-pose right, in the map's frame? It is said to within "
        f"{p['start_sigma_m']:g} m and {p['start_sigma_deg']:g} deg; a start known only roughly: --set "
        "prior_map.start_sigma_m=... --set prior_map.start_sigma_deg=..."
    )


def restarted_line(summary: dict) -> str | None:
    """A warning when a run against a prior map was solved again from another start
    (``slam.localize``'s restarts: the particle filter re-seeded, or found the start
    elsewhere, near the start): where it found the start last against ``--start-pose``; None
    otherwise."""
    restarts = summary["diagnostics"].get("prior_map", {}).get("restarts")
    if not restarts:
        return None
    restarted = restarts[-1]
    given, found = np.asarray(summary["start_pose_xyyaw"], float), np.asarray(restarted["start_pose_xyyaw"], float)
    turn = math.degrees(abs(math.remainder(found[2] - given[2], 2 * math.pi)))
    p = summary["settings"]["prior_map"]
    return (
        f"the start was not where --start-pose says: by keyframe {restarted['found_at_keyframe']} the particle "
        f"filter found the robot where the bearings fit the map, a start {math.hypot(*(found[:2] - given[:2])):.2f} m "
        f"and {turn:.1f} deg from it, at ({found[0]:.3f}, {found[1]:.3f}, {found[2]:.4f}), and the run was solved "
        "again from there" + (f" (the start found {len(restarts)} times)" if len(restarts) > 1 else "") + ". "
        f"Said to within {p['start_sigma_m']:g} m and {p['start_sigma_deg']:g} deg; check the start, or say it "
        "to its real sigmas: --set prior_map.start_sigma_m=... --set prior_map.start_sigma_deg=..."
    )


def heading_error_deg(trajectory, truth, delta_m: float = RPE_DELTA_M) -> float | None:
    """The heading error over ``delta_m`` of path (RPE rotation RMSE, deg): how well the estimate
    keeps its shape locally, whatever the passes it links; None on a shorter run."""
    from slam.errors import RecordError
    from slam.metrics import rpe_per_distance

    try:
        return rpe_per_distance(trajectory, truth, delta_m).rot_rmse_deg
    except RecordError:  # the path is shorter than delta_m
        return None


def _plot_localization(path: Path, result, dead, truth: dict | None) -> None:
    """``vitrude.plot.plot_localization`` of a result, aligned on the truth when given."""
    from vitrude.plot import plot_localization

    est, trunks, dr = result.trajectory.poses_xyyaw[:, :2], result.trunk_map.positions_xy_m, dead.poses_xyyaw[:, :2]
    if truth is None:
        plot_localization(path, est, trunks, dr)
        return
    s = truth["scores"]
    title = (
        f"ATE {s['ate_rmse_m']:.2f} m (dead reckoning {s['dead_reckoning_ate_rmse_m']:.2f} m), "
        f"map recall {100 * s['map_recall']:.0f} %"
    )
    in_map_frame = truth["in_map_frame"]
    if in_map_frame:
        title = f"against the prior map: ATE {s['ate_unaligned_rmse_m']:.2f} m in its frame, unaligned"
    align = truth["alignment"]
    plot_localization(
        path,
        align.apply_xy(est),
        align.apply_xy(trunks) if len(trunks) else trunks,
        truth["dead_alignment"].apply_xy(dr),
        title,
        truth["truth"].poses_xyyaw[:, :2],
        truth["trunk_xy"],
        estimate_aligned=not in_map_frame,
    )
