"""A whole simulated run: plan it (world, route, sensors), render its frames, write bag and truth.

Randomness is split by purpose with ``numpy.random.SeedSequence(seed, spawn_key=...)``: the
world, the route, the odometry, the GNSS, the textures and each frame have streams of their own,
so changing the camera profile or the duration never changes the vineyard, and frames render
identically whether one process or several render them.
"""

from __future__ import annotations

import datetime as dt
import logging
import multiprocessing
import os
import shutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from slam.io import format_tum, local_to_geodetic
from slam.types import Trajectory2D
from vitrude.bags import TOPIC_GROUND_TRUTH, TOPIC_ODOM, BagFormat, BagWriter
from vitrude.config import dump_yaml, from_mapping, to_mapping
from vitrude.errors import ConfigError, OutputError, VitrudeError
from vitrude.sim.render import Renderer, VisibleTrunks
from vitrude.sim.route import Route, build_route
from vitrude.sim.scene import SceneConfig
from vitrude.sim.sensors import (
    GnssStream,
    OdometryStream,
    sensor_stamps_ns,
    simulate_gnss,
    simulate_odometry,
)
from vitrude.sim.world import KIND_NAMES, World, build_world

log = logging.getLogger(__name__)

CAMERA_FRAME = "camera_optical"
BASE_FRAME = "base_link"
ODOM_FRAME = "odom"
MAP_FRAME = "map"

_STREAM_WORLD, _STREAM_ROUTE, _STREAM_ODOM, _STREAM_GNSS, _STREAM_TEXTURES, _STREAM_FRAME = range(6)


def rng_for(seed: int, *key: int) -> np.random.Generator:
    """An independent random stream for one purpose of a seeded run."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=key))


@dataclass(frozen=True)
class Simulation:
    """Everything about a run except its images."""

    scene: SceneConfig
    world: World
    route: Route
    start_ns: int
    duration_s: float
    frame_stamps_ns: NDArray[np.int64]
    odometry: OdometryStream
    gnss: GnssStream | None

    @property
    def truth(self) -> Trajectory2D:
        """The exact base_link trajectory in the map frame at every odometry stamp."""
        t = (self.odometry.stamps_ns - self.start_ns) / 1e9
        poses = self.route.pose_at(t)
        poses[:, 2] = np.arctan2(np.sin(poses[:, 2]), np.cos(poses[:, 2]))
        return Trajectory2D(self.odometry.stamps_ns, poses)

    def truth_z_m(self) -> NDArray[np.float64]:
        poses = self.truth.poses_xyyaw
        return self.world.surface_height_m(poses[:, 0], poses[:, 1])


@dataclass(frozen=True)
class SimFrame:
    index: int
    stamp_ns: int
    image: NDArray[np.uint8] | None  # RGB (raw bags)
    jpeg: bytes | None  # JPEG bytes (compressed bags)
    visible: VisibleTrunks
    labels_png: bytes | None = None  # material labels as an 8-bit PNG (when asked for)


def start_stamp_ns(scene: SceneConfig) -> int:
    """Unix time of the start: ``start_date`` at ``time_of_day_h`` local time (UTC+1, Portugal summer)."""
    try:
        day = dt.date.fromisoformat(scene.start_date)
    except ValueError:
        raise ConfigError(f"start_date: {scene.start_date!r} is not a date like 2026-09-21") from None
    start = dt.datetime(day.year, day.month, day.day, tzinfo=dt.UTC) + dt.timedelta(
        hours=scene.render.time_of_day_h - 1.0
    )
    return int(round(start.timestamp())) * 1_000_000_000


def plan_simulation(scene: SceneConfig) -> Simulation:
    """World, route and the non-image sensors of ``scene`` (fast: no rendering)."""
    world = build_world(scene.world, rng_for(scene.seed, _STREAM_WORLD))
    route = build_route(world, scene.route, rng_for(scene.seed, _STREAM_ROUTE))
    duration = scene.duration_s if scene.duration_s is not None else route.duration_s
    start = start_stamp_ns(scene)
    frames = sensor_stamps_ns(start, duration, scene.camera.rate_hz)
    odom_stamps = sensor_stamps_ns(start, duration, scene.odometry.rate_hz)
    odometry = simulate_odometry(route, odom_stamps, start, scene.odometry, rng_for(scene.seed, _STREAM_ODOM))
    gnss = None
    if scene.gnss.enabled:
        gnss_stamps = sensor_stamps_ns(start, duration, scene.gnss.rate_hz)
        gnss = simulate_gnss(route, world, gnss_stamps, start, scene.gnss, rng_for(scene.seed, _STREAM_GNSS))
    return Simulation(scene, world, route, start, float(duration), frames, odometry, gnss)


# ---- rendering (optionally in worker processes) ----------------------------------------------

_WORKER: dict[str, object] = {}


def make_renderer(sim: Simulation) -> Renderer:
    return Renderer(sim.world, sim.scene.camera, sim.scene.render, rng_for(sim.scene.seed, _STREAM_TEXTURES))


def render_frame(sim: Simulation, renderer: Renderer, index: int, labels: bool = False) -> SimFrame:
    """Frame ``index`` of the run (deterministic: its own random stream); with ``labels`` also
    its per-pixel materials as PNG bytes."""
    stamp = int(sim.frame_stamps_ns[index])
    t = (stamp - sim.start_ns) / 1e9
    pose = sim.route.pose_at(np.array([t]))[0]
    yaw_rate = float(sim.route.yaw_rate_at(np.array([t]))[0])
    rendered = renderer.render(pose, t, yaw_rate, rng_for(sim.scene.seed, _STREAM_FRAME, index))
    cam = sim.scene.camera
    labels_png = None
    if labels:
        ok, png = cv2.imencode(".png", rendered.labels)
        assert ok
        labels_png = png.tobytes()
    if cam.compressed:
        ok, buf = cv2.imencode(".jpg", rendered.image[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, cam.jpeg_quality])
        assert ok
        return SimFrame(index, stamp, None, buf.tobytes(), rendered.visible, labels_png)
    return SimFrame(index, stamp, rendered.image, None, rendered.visible, labels_png)


def _worker_init(scene_mapping: dict, labels: bool = False) -> None:
    cv2.setNumThreads(1)
    scene = from_mapping(SceneConfig, scene_mapping)
    sim = plan_simulation(scene)
    _WORKER["sim"] = sim
    _WORKER["renderer"] = make_renderer(sim)
    _WORKER["labels"] = labels


def _worker_render(index: int) -> SimFrame:
    return render_frame(_WORKER["sim"], _WORKER["renderer"], index, bool(_WORKER["labels"]))  # type: ignore[arg-type]


def render_frames(sim: Simulation, workers: int = 1, labels: bool = False) -> Iterator[SimFrame]:
    """All frames of the run in order, rendered by ``workers`` processes (1: in this process)."""
    n = len(sim.frame_stamps_ns)
    if workers <= 1 or n < 8:
        renderer = make_renderer(sim)
        for i in range(n):
            yield render_frame(sim, renderer, i, labels)
        return
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(workers, initializer=_worker_init, initargs=(to_mapping(sim.scene), labels)) as pool:
        yield from pool.imap(_worker_render, range(n), chunksize=2)


def default_workers() -> int:
    return max(1, min(2, os.cpu_count() or 1))


# ---- writing a run ---------------------------------------------------------------------------


@dataclass(frozen=True)
class SimulationOutputs:
    bag: Path
    truth_dir: Path
    scene_yaml: Path
    n_frames: int
    n_odometry: int
    n_gnss: int


def bag_path_for(out_dir: Path, name: str, fmt: BagFormat) -> Path:
    return out_dir / {"mcap": f"{name}.mcap", "sqlite3": name, "ros1": f"{name}.bag"}[fmt]


def write_simulation(
    sim: Simulation,
    out_dir: Path,
    fmt: BagFormat = "mcap",
    workers: int = 1,
    overwrite: bool = False,
    on_frame: Callable[[int], None] | None = None,
    labels: bool = False,
) -> SimulationOutputs:
    """Render and write the run: ``<out>/<scene>.<ext>``, ``<out>/truth/``, ``<out>/scene.yaml``;
    with ``labels`` also ``<out>/truth/labels/<stamp_ns>.png`` (material per pixel, MATERIALS).

    Everything is written into ``<out>/.vitrude-partial/`` first and moved into place only when
    complete; an existing output is an error unless ``overwrite``.
    """
    out_dir = Path(out_dir)
    name = sim.scene.name
    final_bag = bag_path_for(out_dir, name, fmt)
    final_truth = out_dir / "truth"
    final_scene = out_dir / "scene.yaml"
    existing = [p for p in (final_bag, final_truth, final_scene) if p.exists()]
    if existing and not overwrite:
        raise OutputError(
            f"{', '.join(str(p) for p in existing)} already exist; pass --overwrite or choose another --out"
        )
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(f"cannot create output folder {out_dir}: {err.strerror}") from None
    staging = out_dir / ".vitrude-partial"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    try:
        bag = bag_path_for(staging, name, fmt)
        (staging / "truth").mkdir()
        if labels:
            (staging / "truth" / "labels").mkdir()
        n_frames = _write_bag_and_visibility(
            sim, bag, staging / "truth" / "visible.csv", fmt, workers, on_frame, labels
        )
        _write_truth_files(sim, staging / "truth")
        (staging / "scene.yaml").write_text(_scene_yaml(sim.scene), encoding="utf-8")
        for path in existing:
            shutil.rmtree(path) if path.is_dir() else path.unlink()
        bag.rename(final_bag)
        (staging / "truth").rename(final_truth)
        (staging / "scene.yaml").rename(final_scene)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return SimulationOutputs(
        final_bag,
        final_truth,
        final_scene,
        n_frames,
        len(sim.odometry.stamps_ns),
        0 if sim.gnss is None else len(sim.gnss.stamps_ns),
    )


def _scene_yaml(scene: SceneConfig) -> str:
    return "# effective scene: every setting, defaults filled in (vitrude simulate --scene this-file)\n" + dump_yaml(
        scene
    )


def _write_bag_and_visibility(
    sim: Simulation,
    bag: Path,
    visible_csv: Path,
    fmt: BagFormat,
    workers: int,
    on_frame: Callable[[int], None] | None,
    labels: bool = False,
) -> int:
    scene = sim.scene
    cam = scene.camera
    odo = sim.odometry
    truth = sim.truth
    truth_z = sim.truth_z_m()
    gnss = sim.gnss
    # merge the non-image streams into the frame loop by time, so the bag is written in order
    odo_i = gnss_i = 0
    n_odo = len(odo.stamps_ns)
    n_gnss = 0 if gnss is None else len(gnss.stamps_ns)
    if gnss is not None:
        lat, lon = local_to_geodetic(np.nan_to_num(gnss.xy_m), scene.gnss.origin_lat_deg, scene.gnss.origin_lon_deg)

    def flush_until(writer: BagWriter, stamp_ns: int) -> None:
        nonlocal odo_i, gnss_i
        while odo_i < n_odo and odo.stamps_ns[odo_i] <= stamp_ns:
            s = int(odo.stamps_ns[odo_i])
            v, w = odo.twist_v_w[odo_i]
            writer.write_odometry(
                TOPIC_ODOM, s, odo.poses_xyyaw[odo_i], odo.covariances[odo_i], (v, w), ODOM_FRAME, BASE_FRAME
            )
            writer.write_odometry(
                TOPIC_GROUND_TRUTH,
                s,
                truth.poses_xyyaw[odo_i],
                np.diag([1e-9, 1e-9, 1e-9]),
                (float(sim.route.speed_at(np.array([(s - sim.start_ns) / 1e9]))[0]), 0.0),
                MAP_FRAME,
                BASE_FRAME,
                z_m=float(truth_z[odo_i]),
            )
            odo_i += 1
        while gnss is not None and gnss_i < n_gnss and gnss.stamps_ns[gnss_i] <= stamp_ns:
            writer.write_navsat(
                int(gnss.stamps_ns[gnss_i]),
                lat[gnss_i],
                lon[gnss_i],
                float(gnss.alt_m[gnss_i]),
                float(gnss.sigma_m[gnss_i]),
                int(gnss.status[gnss_i]),
            )
            gnss_i += 1

    n_frames = 0
    tmp_csv = visible_csv.with_name(visible_csv.name + ".partial")
    with BagWriter(bag, fmt) as writer, tmp_csv.open("w", encoding="utf-8") as csv:
        csv.write("stamp_ns,trunk_id,u_px,v_base_px,v_top_px,width_px,occluded_fraction,u_base_px,u_top_px\n")
        mount = cam.mount
        writer.write_tf_static(
            sim.start_ns, BASE_FRAME, CAMERA_FRAME, mount.translation_base_m, mount.quaternion_xyzw()
        )
        for frame in render_frames(sim, workers, labels):
            flush_until(writer, frame.stamp_ns)
            if frame.labels_png is not None:
                (visible_csv.parent / "labels" / f"{frame.stamp_ns}.png").write_bytes(frame.labels_png)
            writer.write_camera_info(frame.stamp_ns, cam.intrinsics, CAMERA_FRAME)
            if frame.jpeg is not None:
                writer.write_compressed_image(frame.stamp_ns, frame.jpeg, CAMERA_FRAME)
            else:
                assert frame.image is not None
                writer.write_raw_image(frame.stamp_ns, frame.image, CAMERA_FRAME)
            vis = frame.visible
            for j in range(len(vis.trunk_id)):
                csv.write(
                    f"{frame.stamp_ns},{vis.trunk_id[j]},{vis.u_px[j]:.2f},{vis.v_base_px[j]:.2f},"
                    f"{vis.v_top_px[j]:.2f},{vis.width_px[j]:.2f},{vis.occluded_fraction[j]:.3f},"
                    f"{vis.u_base_px[j]:.2f},{vis.u_top_px[j]:.2f}\n"
                )
            n_frames += 1
            if on_frame is not None:
                on_frame(n_frames)
        flush_until(writer, np.iinfo(np.int64).max)
    tmp_csv.rename(visible_csv)
    return n_frames


def read_visible_by_stamp(truth_dir: Path) -> tuple[dict[int, NDArray], NDArray]:
    """``truth/visible.csv`` grouped by frame: {stamp_ns: rows} (one pass over the sorted
    stamps), and an empty table of the same columns for frames with no trunk in view."""
    path = Path(truth_dir) / "visible.csv"
    if not path.is_file():
        raise VitrudeError(f"{path}: no visibility truth (give the truth/ folder of a simulated run)")
    visible = np.atleast_1d(np.genfromtxt(path, delimiter=",", names=True))
    order = np.argsort(visible["stamp_ns"].astype(np.int64), kind="stable")
    visible = visible[order]
    stamps, starts = np.unique(visible["stamp_ns"].astype(np.int64), return_index=True)
    groups = np.split(visible, starts[1:])
    return {int(s): g for s, g in zip(stamps, groups, strict=True)}, visible[:0]


def read_truth_trunks(truth_dir: Path) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """``truth/trunks.csv``: (N,) trunk ids and (N, 2) their x, y in metres (map frame)."""
    ids, xy, _diameters = read_truth_trunks_with_diameters(truth_dir)
    return ids, xy


def read_truth_trunks_with_diameters(
    truth_dir: Path,
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """``truth/trunks.csv``, read once: (N,) trunk ids, (N, 2) x, y and (N,) diameters, metres."""
    path = Path(truth_dir) / "trunks.csv"
    if not path.is_file():
        raise VitrudeError(f"{path}: no trunk truth (give the truth/ folder of a simulated run)")
    trunks = np.atleast_1d(np.genfromtxt(path, delimiter=",", names=True, dtype=None, encoding="utf-8"))
    xy = np.column_stack([trunks["x_m"], trunks["y_m"]]).astype(np.float64)
    return trunks["id"].astype(np.int64), xy, trunks["diameter_m"].astype(np.float64)


def _write_truth_files(sim: Simulation, truth_dir: Path) -> None:
    """``trunks.csv`` (trunks and masts), ``stakes.csv`` (a world with stakes only) and
    ``trajectory.tum`` into ``truth_dir``."""
    pl = sim.world.plants
    header = "id,x_m,y_m,kind,z_m,diameter_m,height_m,terrace,row"

    def table(rows: NDArray[np.intp]) -> str:
        lines = [header]
        for i in rows:
            x, y, z = pl.xyz_m[i]
            lines.append(
                f"{pl.ids[i]},{x:.4f},{y:.4f},{KIND_NAMES[pl.kind[i]]},{z:.3f},{pl.diameter_m[i]:.4f},"
                f"{pl.height_m[i]:.3f},{pl.terrace[i]},{pl.row[i]}"
            )
        return "\n".join(lines) + "\n"

    (truth_dir / "trunks.csv").write_text(table(np.flatnonzero(~pl.is_stake)), encoding="utf-8")
    if pl.is_stake.any():
        (truth_dir / "stakes.csv").write_text(table(np.flatnonzero(pl.is_stake)), encoding="utf-8")
    (truth_dir / "trajectory.tum").write_text(format_tum(sim.truth, sim.truth_z_m()), encoding="utf-8")
