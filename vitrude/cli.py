"""The ``vitrude`` command. The only module that prints or exits.

Heavy imports happen inside the commands so that ``vitrude --help`` is instant. User errors
(:class:`vitrude.errors.VitrudeError`, :class:`slam.errors.SlamError`) become one line on stderr
and a nonzero exit; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import logging
import math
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


class DescriptorOpt(StrEnum):
    by_colour = "by-colour"
    plus_colour = "plus-colour"


class KernelOpt(StrEnum):
    linear = "linear"
    rbf = "rbf"
    poly = "poly"


class RobustKernelOpt(StrEnum):
    none = "none"
    huber = "huber"
    cauchy = "cauchy"


class BearingsFromOpt(StrEnum):
    auto = "auto"
    base_link = "base_link"
    camera = "camera"


class ImportFormatOpt(StrEnum):
    folders = "folders"
    yolo = "yolo"
    masks = "masks"


dataset_app = typer.Typer(
    no_args_is_help=True, help="Patch datasets: build the paper's from simulation, import real ones."
)
app.add_typer(dataset_app, name="dataset")


@app.callback()
def _main(
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bars, warnings only.")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug logging.")] = False,
) -> None:
    _STATE["quiet"] = quiet
    level = logging.DEBUG if verbose else (logging.WARNING if quiet else logging.INFO)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    for name in ("vitrude", "slam"):  # our own messages at the chosen level, others' warnings only
        logging.getLogger(name).setLevel(level)


def _echo(text: str) -> None:
    typer.echo(text)


def _progress(total: int, unit: str, desc: str) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, desc=desc, disable=_STATE["quiet"], dynamic_ncols=True, file=sys.stderr)


def _set_option(help_text: str) -> Any:
    """The repeatable ``--set KEY=VALUE`` option of a command (``vitrude.config.with_assignments``)."""
    return typer.Option("--set", metavar="KEY=VALUE", help=help_text)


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
    pictures: Annotated[bool, typer.Option(help="Also write a top view as PNG.")] = True,
    labels: Annotated[
        bool, typer.Option(help="Also write per-pixel material labels (truth/labels/<stamp_ns>.png).")
    ] = False,
    settings_set: Annotated[
        list[str] | None,
        _set_option("Change the scene (a dotted path into its recipe, e.g. world.stake_fraction=0.7); repeatable."),
    ] = None,
) -> None:
    """Simulate a steep-slope vineyard run and write its ROS bag with ground truth."""
    from vitrude.config import with_assignments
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
    scene_cfg = with_assignments(load_scene(scene, overrides), settings_set or [])
    sim = plan_simulation(scene_cfg)
    n = len(sim.frame_stamps_ns)
    with _progress(n, "frame", f"simulating {scene_cfg.name}") as bar:
        outputs = write_simulation(
            sim,
            out,
            format.value,
            workers or default_workers(),
            overwrite,
            on_frame=lambda _i: bar.update(1),
            labels=labels,
        )
    if pictures:
        from vitrude.plot import plot_scene_top_view

        plot_scene_top_view(sim, out / "top_view.png")
    _echo(f"bag:    {outputs.bag}  ({outputs.n_frames} frames, {outputs.n_odometry} odometry, {outputs.n_gnss} GNSS)")
    stakes = ", stakes.csv" if sim.world.plants.is_stake.any() else ""
    _echo(f"truth:  {outputs.truth_dir}/  (trunks.csv{stakes}, trajectory.tum, visible.csv)")
    _echo(f"scene:  {outputs.scene_yaml}")
    _echo(f"route:  {sim.route.length_m:.1f} m in {sim.duration_s:.1f} s")
    if pictures:
        _echo(f"map:    {out / 'top_view.png'}")


@app.command()
def preview(
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for the PNGs.")],
    scene: Annotated[str, typer.Option(help="Scene name in datasets/scenes, or a YAML file.")] = "default",
    camera: Annotated[
        list[CameraProfileOpt] | None, typer.Option(help="Camera profile(s); default: all three.")
    ] = None,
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


@dataset_app.command("build")
def dataset_build(
    name: Annotated[str, typer.Argument(help="Recipe name in datasets/paper (e.g. RGB_4) or a recipe YAML.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for NAME.npz.")] = Path("build/datasets"),
    cache: Annotated[Path, typer.Option(help="Where simulated runs are cached.")] = Path("build/sim-cache"),
    workers: Annotated[int, typer.Option(min=0, help="Rendering processes (0: up to 2).")] = 0,
) -> None:
    """Build one of the paper's patch datasets (Table I) from a simulated run."""
    from vitrude.data.patches import save_dataset
    from vitrude.data.simulated import build_simulated_dataset, load_recipe
    from vitrude.sim.simulate import default_workers

    recipe = load_recipe(name)
    dataset = build_simulated_dataset(recipe, cache, workers or default_workers())
    path = out / f"{recipe.name}.npz"
    save_dataset(dataset, path)
    _echo(f"dataset: {path}")
    for split, counts in dataset.counts().items():
        _echo(f"  {split:<6} " + "  ".join(f"{c} {n}" for c, n in counts.items()))


@dataset_app.command("import")
def dataset_import(
    src: Annotated[Path, typer.Argument(help="Folder of labelled images.")],
    format: Annotated[ImportFormatOpt, typer.Option("--format", help="How the images are labelled.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Dataset file to write (.npz).")],
    name: Annotated[str | None, typer.Option(help="Dataset name (default: the folder's).")] = None,
) -> None:
    """Import real labelled data (class folders, YOLO boxes, or segmentation masks)."""
    from vitrude.data.importers import import_dataset
    from vitrude.data.patches import save_dataset

    dataset = import_dataset(format.value, src, name)  # type: ignore[arg-type]
    save_dataset(dataset, out)
    _echo(f"dataset: {out}")
    for split, counts in dataset.counts().items():
        _echo(f"  {split:<6} " + "  ".join(f"{c} {n}" for c, n in counts.items()))


@app.command()
def train(
    dataset: Annotated[Path, typer.Argument(help="Patch dataset (.npz).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Model file to write.")],
    descriptor: Annotated[
        DescriptorOpt, typer.Option(help="hLBP by colour (472 bins) or plus colour (264).")
    ] = DescriptorOpt.plus_colour,
    kernel: Annotated[KernelOpt, typer.Option(help="SVM kernel.")] = KernelOpt.linear,
    coef0: Annotated[float, typer.Option(help="coef0 of the polynomial kernel (the paper: 0 or 100).")] = 0.0,
    c: Annotated[float, typer.Option("--C", help="SVM C.")] = 1.0,
    split: Annotated[str, typer.Option(help="Split to train on.")] = "train",
) -> None:
    """Train a ViTruDe detector (descriptor + SVM) on a patch dataset."""
    from vitrude.data.patches import load_dataset
    from vitrude.detect.descriptors import DescriptorSettings
    from vitrude.detect.detector import DetectorSettings, TrunkDetector
    from vitrude.detect.svm import SvmSettings

    data = load_dataset(dataset).subset(split)
    settings = DetectorSettings(
        descriptor=DescriptorSettings(name=descriptor.value), svm=SvmSettings(kernel=kernel.value, coef0=coef0, C=c)
    )  # type: ignore[arg-type]
    detector = TrunkDetector.fit(
        data.patches,
        data.labels,
        data.classes,
        data.margin_px,
        settings,
        {"dataset": data.name, "split": split, "fingerprint": data.fingerprint()},
    )
    detector.save(out)
    _echo(
        f"model: {out}  ({descriptor.value}, {settings.svm.label}, {detector.model.n_support_vectors} support vectors, "
        f"{len(data)} patches, classes {', '.join(data.classes)})"
    )


@app.command()
def test(
    dataset: Annotated[Path, typer.Argument(help="Patch dataset (.npz).")],
    model: Annotated[Path, typer.Option(help="Model file from `vitrude train`.")],
    split: Annotated[str, typer.Option(help="Split to test on.")] = "test",
) -> None:
    """Confusion matrix and the paper's T/TN/(F/FN/S/SN)/O/ON row of a model on a dataset."""
    from vitrude.data.patches import load_dataset
    from vitrude.detect.descriptors import patch_descriptors
    from vitrude.detect.detector import ModelError, TrunkDetector
    from vitrude.evaluate import confusion_matrix, paper_row

    detector = TrunkDetector.load(model)
    data = load_dataset(dataset).subset(split)
    if tuple(data.classes) != detector.classes:
        raise ModelError(f"{model}: trained for classes {detector.classes}, the dataset has {data.classes}")
    predicted, _ = detector.predict_features(
        patch_descriptors(data.patches, data.margin_px, detector.settings.descriptor)
    )
    cm = confusion_matrix(data.labels, predicted, len(data.classes))
    row = paper_row(cm, data.classes)
    width = max(len(c) for c in data.classes) + 2
    _echo("confusion matrix (rows: truth, columns: predicted)")
    _echo(" " * width + "".join(f"{c:>{width}}" for c in data.classes))
    for i, name in enumerate(data.classes):
        _echo(f"{name:<{width}}" + "".join(f"{v:>{width}}" for v in cm[i]))
    _echo("  ".join(f"{k} {int(v) if k != 'accuracy_pct' else v}" for k, v in row.items() if k != "accuracy_pct"))
    _echo(f"accuracy {row['accuracy_pct']:.2f} %  ({len(data)} patches, {split} split)")


@app.command()
def tables(
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for tables.md and tables.csv.")] = Path(
        "build/tables"
    ),
    datasets: Annotated[Path, typer.Option(help="Folder of built datasets (missing ones are built).")] = Path(
        "build/datasets"
    ),
    cache: Annotated[Path, typer.Option(help="Where simulated runs are cached.")] = Path("build/sim-cache"),
    only: Annotated[list[str] | None, typer.Option(help="Only these datasets (e.g. RGB_4).")] = None,
    workers: Annotated[int, typer.Option(min=0, help="Rendering processes (0: up to 2).")] = 0,
) -> None:
    """Reproduce Tables II and III: 6 datasets x 2 descriptors x 4 kernels, beside the paper's."""
    from vitrude.sim.simulate import default_workers
    from vitrude.tables import PAPER_DATASETS, reproduce_tables, write_tables

    names = tuple(only) if only else PAPER_DATASETS
    with _progress(len(names) * 8, "config", "training and testing") as bar:
        rows, baseline = reproduce_tables(
            datasets, cache, workers or default_workers(), names, on_row=lambda _r: bar.update(1)
        )
    md, csv_path = write_tables(rows, baseline, out)
    for r in rows:
        _echo(
            f"{r.dataset:<8} {r.descriptor:<12} {r.kernel:<10} {r.accuracy_pct:6.2f} %  {1000 * r.sec_per_frame:6.1f} ms/frame"
        )
    _echo(f"tables: {md}  {csv_path}")


@app.command()
def detect(
    source: Annotated[Path, typer.Argument(help="A bag, an image, or a folder of images.")],
    model: Annotated[Path, typer.Option(help="Model file from `vitrude train`.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for detections.csv and annotated images.")],
    image_topic: Annotated[str | None, typer.Option(help="Image topic of a bag (default: found by type).")] = None,
    annotate_every: Annotated[
        int, typer.Option(min=0, help="Write every n-th annotated frame of a bag (0: none).")
    ] = 25,
    truth: Annotated[Path | None, typer.Option(help="truth/ folder of a simulated run: score the detections.")] = None,
    ground_slope_deg: Annotated[
        float, typer.Option(min=0.0, max=30.0, help="Local ground slope the ranges' sigmas allow for (0: flat).")
    ] = 3.0,
    settings_set: Annotated[
        list[str] | None,
        _set_option(
            "Change how windows become trunk instances (a dotted path into the model's "
            "GroupingSettings, e.g. grouping.extent_from_texture=false); repeatable."
        ),
    ] = None,
    jobs: Annotated[
        int, typer.Option(min=1, help="Frames detected in this many processes at once (the same files as with 1).")
    ] = 1,
) -> None:
    """Detect trunks: detections.csv (one row per trunk instance) and annotated images (Fig. 7)."""
    from vitrude.pipeline import detect_to_folder

    n_images, n_detections, scores = detect_to_folder(
        source, model, out, image_topic, annotate_every, progress=_progress, truth_dir=truth,
        ground_slope_deg=ground_slope_deg, grouping_set=settings_set or [], jobs=jobs,
    )  # fmt: skip
    _echo(f"detections: {out / 'detections.csv'}  ({n_detections} trunks in {n_images} images)")
    if scores is not None:
        _echo(
            f"against the truth: precision {100 * scores.precision:.1f} % ({scores.detections_matched}/{scores.detections}), "
            f"recall {100 * scores.recall:.1f} % ({scores.required_matched}/{scores.required} near, unoccluded trunks)"
        )


@app.command()
def localize(
    bag: Annotated[Path, typer.Argument(help="The run's bag (wheel odometry; camera for detecting).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for the trajectory, trunk map and plots.")],
    model: Annotated[
        Path | None, typer.Option(help="Detector model: detect first (writes OUT/detections.csv).")
    ] = None,
    detections: Annotated[
        Path | None, typer.Option(help="detections.csv of `vitrude detect BAG` (instead of --model).")
    ] = None,
    ranges_within_m: Annotated[
        float, typer.Option(min=0.0, help="Use the detector's flat-ground ranges up to this far (0: bearings only).")
    ] = 0.0,
    odometry_scale: Annotated[
        float | None,
        typer.Option(
            min=1.0,
            help="Inflate the odometry's covariance by this factor (default: the vineyard default; see summary.json).",
        ),
    ] = None,
    max_range_m: Annotated[float, typer.Option(min=1.0, help="Trunks farther than this are not mapped.")] = 8.0,
    estimate_scale: Annotated[
        bool | None,
        typer.Option(
            "--estimate-scale/--no-estimate-scale", help="Estimate the odometry's scale (default: with ranges)."
        ),
    ] = None,
    robust_kernel: Annotated[
        RobustKernelOpt, typer.Option(help="Robust kernel of the observations.")
    ] = RobustKernelOpt.huber,
    loop_closures: Annotated[
        bool,
        typer.Option(
            "--loop-closures/--no-loop-closures",
            help="After the run, close loops by registering stretches of the trunk map onto the older map "
            "(trunks with ranges only: give --ranges-within-m).",
        ),
    ] = False,
    bearings_from: Annotated[
        BearingsFromOpt,
        typer.Option(
            help="Where the bearings are measured from: the camera centre (detections.csv's camera_* columns; "
            "the graph then knows the mount), base_link (moved there at the distance the width gives), or auto: "
            "the camera's where the file has them and the bag its camera mount, else base_link's.",
        ),
    ] = BearingsFromOpt.auto,
    truth: Annotated[Path | None, typer.Option(help="truth/ folder of a simulated run: score the result.")] = None,
    image_topic: Annotated[
        str | None,
        typer.Option(help="Image topic of the bag: its frames (--model) and camera (default: found by type)."),
    ] = None,
    odom_topic: Annotated[str | None, typer.Option(help="Odometry topic of the bag (default: found by type).")] = None,
    prior_map: Annotated[
        Path | None,
        typer.Option(
            help="Localize against this trunk map (a trunks.csv of an earlier run, or a survey: id,x_m,y_m columns).",
        ),
    ] = None,
    prior_map_sigma_m: Annotated[
        float | None,
        typer.Option(
            min=0.001, help="One position sigma for every trunk of --prior-map (default: the file's covariances)."
        ),
    ] = None,
    start_pose: Annotated[
        str | None,
        typer.Option(metavar="X,Y,YAW_DEG", help="The run's start in the frame of --prior-map (default: 0,0,0)."),
    ] = None,
    particle_filter: Annotated[
        bool | None,
        typer.Option(
            "--particle-filter/--no-particle-filter",
            help="With --prior-map: a particle filter against the map beside the graph, the detections assigned "
            "from its pose where more of them fit there: the graph, once lost in a turn, comes back "
            "(default: on, prior_map.particle_filter).",
        ),
    ] = None,
    settings_set: Annotated[
        list[str] | None,
        _set_option(
            "Change a back-end setting (a dotted path into slam.localize.LocalizeSettings, "
            "e.g. association.gate_probability=0.99; a loop_closure.* one turns loop closures on); repeatable."
        ),
    ] = None,
    jobs: Annotated[int, typer.Option(min=1, help="With --model: frames detected in this many processes.")] = 1,
) -> None:
    """Localize a run: trunk bearings + wheel odometry -> trajectory.tum, trunks.csv/.geojson,
    associations.csv, summary.json, map.png. With --prior-map, against a known trunk map."""
    from slam.smoother import COVARIANCES_BATCH, COVARIANCES_ISAM2_SOME_MISSING, SlamSettings
    from vitrude.bags import BagReader, TopicChoice
    from vitrude.config import with_assignments
    from vitrude.pipeline import (
        DEFAULT_ODOMETRY_COVARIANCE_SCALE,
        ODOMETRY_SCALE_PRIOR_SIGMA,
        detect_to_folder,
        localize_settings,
        localize_to_folder,
        lost_on_map_line,
        prior_map_line,
        restarted_line,
        unassociated_line,
    )

    if (model is None) == (detections is None):
        raise VitrudeError("give either --model (detect, then localize) or --detections (a detections.csv)")
    if detections is not None and jobs != 1:
        raise VitrudeError(f"--jobs {jobs}: nothing is detected with --detections (--jobs is for --model)")
    with_assignments(localize_settings(), settings_set or [])  # a wrong --set fails before detecting
    prior = _prior_map_choice(prior_map, prior_map_sigma_m, start_pose, loop_closures, particle_filter)
    topics = TopicChoice(image=image_topic, odometry=odom_topic)
    if detections is None:
        assert model is not None  # exactly one of the two was given
        with BagReader(bag, topics) as reader:
            reader.odometry_topic()  # a bag without one (or with several) fails before detecting
        detect_to_folder(bag, model, out, image_topic, annotate_every=0, progress=_progress, jobs=jobs)
        detections = out / "detections.csv"
    summary = localize_to_folder(
        bag,
        out,
        detections,
        truth,
        ranges_within_m or None,
        DEFAULT_ODOMETRY_COVARIANCE_SCALE if odometry_scale is None else odometry_scale,
        max_range_m,
        estimate_scale,
        robust_kernel.value,
        loop_closures,
        settings_set or [],
        topics,
        prior,
        bearings_from.value,
    )
    if summary["odometry_scale_rejected"] is not None:
        _echo(
            f"odometry scale: the estimate {summary['odometry_scale_rejected']:.4f} is beyond "
            f"{SlamSettings().odometry_scale_max_sigmas:g} sigmas of its {100 * ODOMETRY_SCALE_PRIOR_SIGMA:g} % prior "
            "(the ranges disagree with the wheels): not used, the odometry's scale kept"
        )
    elif summary["odometry_scale"] is not None:
        _echo(f"odometry scale: {summary['odometry_scale']:.4f} (estimated from the ranges)")
    if summary["bearings_from_why"]:
        _echo(f"bearings from base_link, not the camera centre: {summary['bearings_from_why']}")
    if summary["with_width"] == 0 and summary["settings"]["association"]["width_log_sigma"] is not None:
        _echo(
            f"widths: none in {detections} (a file written before vitrude detect wrote width_rad has none): "
            "the width cue is off"
        )
    covariances = summary["diagnostics"]["landmark_covariances"]
    if covariances != COVARIANCES_BATCH:
        _echo(
            "trunk covariances: iSAM2's at its own linearisation point (the final estimate's system is "
            "singular there, as after a wrong association)"
            + ("; some missing (NaN in trunks.csv)" if covariances == COVARIANCES_ISAM2_SOME_MISSING else "")
        )
    rebuilds = summary["diagnostics"]["isam2_rebuilds"]
    if rebuilds:
        _echo(
            f"iSAM2 could not solve {len(rebuilds)} update(s) incrementally (keyframe(s) "
            f"{', '.join(map(str, rebuilds[:5]))}{', ...' if len(rebuilds) > 5 else ''}): solved again from every factor"
        )
    for k, r in enumerate(summary["diagnostics"].get("loop_closure_rounds", [])):
        _echo(
            f"loop closure, round {k + 1}: {r['closed']} of {r['stretches']} stretches registered onto the older map, "
            f"{r['merged_trunks']} trunks merged"
        )
    _echo(
        f"localized: {out / 'trajectory.tum'}  ({summary['keyframes']} keyframes, {summary['trunks']} trunks "
        f"({summary['trunks_with_diameter']} with a diameter), "
        f"{summary['bearings_associated']}/{summary['bearings']} bearings associated)"
    )
    _echo(unassociated_line(summary["diagnostics"]))
    prior_line = prior_map_line(summary["diagnostics"])
    if prior_line is not None:
        _echo(prior_line)
    for warning in (restarted_line(summary), lost_on_map_line(summary)):
        if warning is not None:
            logging.getLogger("vitrude.localize").warning(warning)
    if summary["diameters_camera_unread"]:
        _echo(
            f"trunk diameters from every width, seen from base_link (no camera from the bag: "
            f"{summary['diameters_camera_unread']})"
        )
    if "truth" in summary:
        t = summary["truth"]
        if t["ate_unaligned_rmse_m"] is not None:
            _echo(f"against the truth, in the prior map's frame: ATE {t['ate_unaligned_rmse_m']:.3f} m (unaligned)")
        _echo(
            f"against the truth: ATE {t['ate_rmse_m']:.3f} m (Sim(2) {t['ate_sim2_rmse_m']:.3f} m), dead reckoning "
            f"{t['dead_reckoning_ate_rmse_m']:.3f} m; map recall {100 * t['map_recall']:.1f} %, "
            f"precision {100 * t['map_precision']:.1f} %, RMSE {t['map_rmse_m']:.3f} m"
        )
        if t["map_diameter_ratio_median"] is not None:
            _echo(
                f"trunk diameters: {100 * t['map_diameter_error_median']:.0f} % off (median over the "
                f"{t['map_diameter_trunks']} matched trunks with one; estimated / true "
                f"{t['map_diameter_ratio_median']:.2f}, the detector's widths included)"
            )
        if t["rpe_rot_deg"] is not None:
            _echo(
                f"heading error over {t['rpe_delta_m']:g} m of path: {t['rpe_rot_deg']:.3f} deg, "
                f"dead reckoning {t['dead_reckoning_rpe_rot_deg']:.3f} deg"
            )


def _prior_map_choice(
    path: Path | None,
    sigma_m: float | None,
    start_pose: str | None,
    loop_closures: bool,
    particle_filter: bool | None,
):
    """`vitrude localize`'s prior-map options as a ``PriorMapChoice`` (None: no map), checked
    before anything runs."""
    from vitrude.pipeline import PriorMapChoice

    if path is None:
        if sigma_m is not None or start_pose is not None or particle_filter is not None:
            raise VitrudeError("--prior-map-sigma-m, --start-pose and --particle-filter need --prior-map")
        return None
    if loop_closures:
        raise VitrudeError("--loop-closures with --prior-map: not supported (the map closes the loops)")
    if not path.is_file():
        raise VitrudeError(f"{path}: no such trunk map (--prior-map)")
    start = (0.0, 0.0, 0.0)
    if start_pose is not None:
        try:
            x, y, yaw_deg = (float(v) for v in start_pose.split(","))
        except ValueError:
            raise VitrudeError(f"--start-pose {start_pose!r}: expected X,Y,YAW_DEG (metres, metres, degrees)") from None
        start = (x, y, math.radians(yaw_deg))
    return PriorMapChoice(path, sigma_m, start, particle_filter)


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
