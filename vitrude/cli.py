"""The ``vitrude`` command. The only module that prints or exits.

Heavy imports happen inside the commands so that ``vitrude --help`` is instant. User errors
(:class:`vitrude.errors.VitrudeError`, :class:`slam.errors.SlamError`) become one line on stderr
and a nonzero exit; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import logging
import sys
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer

from slam.errors import SlamError
from vitrude.errors import VitrudeError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="vitrude: GPS-free localization of vineyard robots from vine trunks (ViTruDe + GTSAM).",
)

_STATE: dict[str, Any] = {"quiet": False}


class BagFormatOpt(StrEnum):
    mcap = "mcap"
    sqlite3 = "sqlite3"
    ros1 = "ros1"


class CameraProfileOpt(StrEnum):
    rgb = "rgb"
    noir = "noir"
    noir_filter = "noir-filter"


@app.callback()
def _main(
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bars, warnings only.")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug logging.")] = False,
) -> None:
    _STATE["quiet"] = quiet
    level = logging.DEBUG if verbose else (logging.WARNING if quiet else logging.INFO)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)


def _echo(text: str) -> None:
    typer.echo(text)


def _progress(total: int, unit: str, desc: str) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, desc=desc, disable=_STATE["quiet"], dynamic_ncols=True, file=sys.stderr)


@app.command()
def simulate(
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder (bag, truth/, scene.yaml).")],
    scene: Annotated[str, typer.Option(help="Scene name in datasets/scenes, or a YAML file.")] = "default",
    format: Annotated[BagFormatOpt, typer.Option("--format", help="Bag format.")] = BagFormatOpt.mcap,
    camera: Annotated[CameraProfileOpt | None, typer.Option(help="Camera profile (overrides the scene).")] = None,
    duration_s: Annotated[
        float | None, typer.Option("--duration-s", min=0.2, help="Seconds to record (default: the whole route).")
    ] = None,
    seed: Annotated[int | None, typer.Option(help="Random seed (overrides the scene).")] = None,
    raw: Annotated[bool, typer.Option("--raw", help="Write sensor_msgs/Image rgb8 instead of JPEG.")] = False,
    workers: Annotated[int, typer.Option(min=0, max=64, help="Rendering processes (0: up to 2, one per core).")] = 0,
    overwrite: Annotated[bool, typer.Option(help="Replace an earlier simulation in --out.")] = False,
    pictures: Annotated[bool, typer.Option(help="Also write a top view and sample frames as PNG.")] = True,
) -> None:
    """Simulate a steep-slope vineyard run and write its ROS bag with ground truth."""
    from vitrude.sim.scene import load_scene
    from vitrude.sim.simulate import default_workers, plan_simulation, write_simulation

    overrides: dict[str, Any] = {}
    if seed is not None:
        overrides["seed"] = seed
    if duration_s is not None:
        overrides["duration_s"] = duration_s
    cam: dict[str, Any] = {}
    if camera is not None:
        cam["profile"] = camera.value
    if raw:
        cam["compressed"] = False
    if cam:
        overrides["camera"] = cam
    scene_cfg = load_scene(scene, overrides)
    sim = plan_simulation(scene_cfg)
    n = len(sim.frame_stamps_ns)
    with _progress(n, "frame", f"simulating {scene_cfg.name}") as bar:
        outputs = write_simulation(
            sim, out, format.value, workers or default_workers(), overwrite, on_frame=lambda _i: bar.update(1)
        )
    if pictures:
        from vitrude.plot import plot_scene_top_view

        plot_scene_top_view(sim, out / "top_view.png")
    _echo(f"bag:    {outputs.bag}  ({outputs.n_frames} frames, {outputs.n_odometry} odometry, {outputs.n_gnss} GNSS)")
    _echo(f"truth:  {outputs.truth_dir}/  (trunks.csv, trajectory.tum, visible.csv)")
    _echo(f"scene:  {outputs.scene_yaml}")
    _echo(f"route:  {sim.route.length_m:.1f} m in {sim.duration_s:.1f} s")
    if pictures:
        _echo(f"map:    {out / 'top_view.png'}")


@app.command()
def preview(
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for the PNGs.")],
    scene: Annotated[str, typer.Option(help="Scene name in datasets/scenes, or a YAML file.")] = "default",
    camera: Annotated[list[CameraProfileOpt] | None, typer.Option(help="Camera profile(s); default: all three.")] = None,
    at_s: Annotated[list[float] | None, typer.Option("--at-s", help="Scene time(s) of the frames, seconds.")] = None,
    seed: Annotated[int | None, typer.Option(help="Random seed (overrides the scene).")] = None,
    annotate: Annotated[bool, typer.Option(help="Also write frames with the ground-truth trunks marked.")] = True,
) -> None:
    """Render a few frames and the top view of a scene without writing a bag."""
    from vitrude.plot import annotate_truth, plot_scene_top_view, save_image
    from vitrude.sim.scene import load_scene
    from vitrude.sim.simulate import make_renderer, plan_simulation, render_frame

    overrides: dict[str, Any] = {"camera": {"compressed": False}}
    if seed is not None:
        overrides["seed"] = seed
    profiles = [c.value for c in camera] if camera else ["rgb", "noir", "noir-filter"]
    times = at_s or [20.0]
    written = []
    for profile in profiles:
        overrides["camera"]["profile"] = profile
        sim = plan_simulation(load_scene(scene, overrides))
        renderer = make_renderer(sim)
        for t in times:
            index = int(min(max(t, 0.0) * sim.scene.camera.rate_hz, len(sim.frame_stamps_ns) - 1))
            frame = render_frame(sim, renderer, index)
            assert frame.image is not None
            stem = f"{sim.scene.name}_{profile}_{t:g}s"
            save_image(out / f"{stem}.png", frame.image)
            written.append(out / f"{stem}.png")
            if annotate:
                save_image(out / f"{stem}_truth.png", annotate_truth(frame.image, frame.visible))
                written.append(out / f"{stem}_truth.png")
    plot_scene_top_view(sim, out / f"{sim.scene.name}_top_view.png")
    written.append(out / f"{sim.scene.name}_top_view.png")
    for path in written:
        _echo(str(path))


@app.command("bag-info")
def bag_info(
    bag: Annotated[Path, typer.Argument(help="A ROS 1 .bag, ROS 2 .mcap/.db3 file or ROS 2 bag folder.")],
    image_topic: Annotated[str | None, typer.Option(help="Image topic (default: found by type).")] = None,
    odom_topic: Annotated[str | None, typer.Option(help="Odometry topic (default: found by type).")] = None,
) -> None:
    """Topics, types, counts and duration of a bag, and what vitrude would use."""
    from vitrude.bags import BagReader, TopicChoice, bag_storage_kind

    with BagReader(bag, TopicChoice(image=image_topic, odometry=odom_topic)) as reader:
        duration = (reader.end_ns - reader.start_ns) / 1e9 if reader.message_count else 0.0
        _echo(f"bag:       {bag}  ({bag_storage_kind(bag)})")
        _echo(f"messages:  {reader.message_count}   duration: {duration:.2f} s")
        topics = reader.topics
        width = max([len(t.name) for t in topics] + [5])
        _echo("")
        _echo(f"{'topic':<{width}}  {'type':<34} {'count':>7} {'rate Hz':>8}")
        for t in topics:
            rate = (t.count - 1) / duration if duration > 0 and t.count > 1 else 0.0
            _echo(f"{t.name:<{width}}  {t.msgtype:<34} {t.count:>7} {rate:>8.2f}")
        _echo("")
        _echo("vitrude would use:")
        reader.require_messages()
        for label, finder in (
            ("images", reader.image_topic),
            ("odometry", reader.odometry_topic),
        ):
            try:
                _echo(f"  {label:<12} {finder(required=True)}")
            except VitrudeError as err:
                _echo(f"  {label:<12} -- {err}")
        info_topic = reader.camera_info_topic()
        intrinsics = reader.camera_intrinsics() if info_topic else None
        if intrinsics is not None:
            _echo(
                f"  {'intrinsics':<12} {info_topic}: {intrinsics.width_px}x{intrinsics.height_px}, fx {intrinsics.fx_px:.1f}, fy {intrinsics.fy_px:.1f}"
            )
        else:
            _echo(f"  {'intrinsics':<12} -- none in the bag: give them in the camera config")
        mount = reader.camera_mount()
        if mount is not None:
            _echo(
                f"  {'mount':<12} /tf_static: x {mount.x_m:.2f} y {mount.y_m:.2f} z {mount.z_m:.2f} m, "
                f"yaw {mount.yaw_deg:.1f} pitch {mount.pitch_deg:.1f} roll {mount.roll_deg:.1f} deg"
            )
        else:
            _echo(f"  {'mount':<12} -- no base_link -> camera chain in /tf_static: give it in the camera config")
        gnss = reader.gnss_topic()
        _echo(f"  {'gnss':<12} {gnss or '-- none (not needed)'}")


def main() -> None:
    """Entry point of the console script."""
    try:
        app()
    except (VitrudeError, SlamError) as err:
        typer.echo(f"vitrude: error: {err}", err=True)
        sys.exit(err.exit_code)
    except KeyboardInterrupt:
        typer.echo("vitrude: interrupted", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
