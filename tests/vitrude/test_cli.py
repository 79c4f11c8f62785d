"""The console script as a user runs it: exit codes, one-line errors, no tracebacks."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from vitrude.pipeline import MIN_DIAMETER_WIDTH_PX, camera_of_bag

VITRUDE = str(Path(sys.executable).with_name("vitrude"))


def run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([VITRUDE, *args], capture_output=True, text=True, cwd=cwd, timeout=300)


def test_help_lists_commands_and_imports_nothing_heavy():
    result = run("--help")
    assert result.returncode == 0
    assert "simulate" in result.stdout and "bag-info" in result.stdout
    probe = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys, vitrude.cli; print(sorted({'gtsam','cv2','sklearn','rosbags','matplotlib'} & set(sys.modules)))",
        ],
        capture_output=True,
        text=True,
    )
    assert probe.stdout.strip() == "[]"


def test_simulate_then_bag_info(tmp_path):
    out = tmp_path / "run"
    result = run(
        "--quiet",
        "simulate",
        "--scene",
        "tiny",
        "--duration-s",
        "1.2",
        "--out",
        str(out),
        "--format",
        "sqlite3",
        "--camera",
        "noir",
    )
    assert result.returncode == 0, result.stderr
    assert (out / "tiny" / "metadata.yaml").exists()
    assert (out / "truth" / "visible.csv").exists() and (out / "top_view.png").exists()
    assert "6 frames" in result.stdout
    info = run("bag-info", str(out / "tiny"))
    assert info.returncode == 0, info.stderr
    assert "/camera/image_raw/compressed" in info.stdout and "sensor_msgs/msg/CompressedImage" in info.stdout
    assert "images       /camera/image_raw/compressed" in info.stdout
    assert "odometry     /odom" in info.stdout  # the ground-truth odometry is not picked
    again = run(
        "--quiet", "simulate", "--scene", "tiny", "--duration-s", "1.2", "--out", str(out), "--format", "sqlite3"
    )
    assert again.returncode == 4
    assert "already exist" in again.stderr and "--overwrite" in again.stderr


@pytest.mark.parametrize(
    ("args", "code", "message"),
    [
        (["bag-info", "/nonexistent/run.mcap"], 3, "no such bag"),
        (["simulate", "--scene", "atlantis", "--out", "x"], 2, "unknown scene 'atlantis'"),
        (["simulate", "--set", "world.stake_fraction=2", "--out", "x"], 2, "world.stake_fraction must be within 0-1"),
        (["simulate", "--set", "world.stakes=0.5", "--out", "x"], 2, "world.stakes: unknown key"),
        (["localize", "run.mcap", "--detections", "d.csv", "--jobs", "2", "--out", "x"], 2, "--jobs 2: nothing is"),
    ],
)
def test_user_errors_are_one_line(args, code, message, tmp_path):
    result = run(*args, cwd=tmp_path)
    assert result.returncode == code
    assert message in result.stderr
    assert "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_simulate_with_stakes_keeps_them_out_of_the_trunks_truth(tmp_path):
    out = tmp_path / "run"
    args = ("--quiet", "simulate", "--scene", "tiny", "--duration-s", "1.2", "--no-pictures")
    result = run(*args, "--set", "world.stake_fraction=0.8", "--out", str(out))
    assert result.returncode == 0, result.stderr
    plain = run(*args, "--out", str(tmp_path / "plain"))
    assert plain.returncode == 0, plain.stderr
    trunks = (out / "truth" / "trunks.csv").read_text()
    assert trunks == (tmp_path / "plain" / "truth" / "trunks.csv").read_text()  # the same trunks and ids
    stakes = (out / "truth" / "stakes.csv").read_text().splitlines()
    assert stakes[0] == trunks.splitlines()[0] and len(stakes) > 20
    assert all(",stake," in line for line in stakes[1:]) and ",stake," not in trunks
    assert not (tmp_path / "plain" / "truth" / "stakes.csv").exists()
    assert "stake_fraction: 0.8" in (out / "scene.yaml").read_text()


def test_scene_typo_is_reported_with_file_and_key(tmp_path):
    scene = tmp_path / "mine.yaml"
    scene.write_text("seed: 3\nroute:\n  speed_row_mp: 0.5\n")
    result = run("simulate", "--scene", str(scene), "--out", str(tmp_path / "o"))
    assert result.returncode == 2
    assert "mine.yaml: route.speed_row_mp: unknown key (did you mean 'speed_row_mps'?)" in result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "o").exists()  # nothing written


def test_corrupt_bag_info(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + bytes(300))
    result = run("bag-info", str(bad))
    assert result.returncode == 3
    assert "cannot read this bag" in result.stderr and "Traceback" not in result.stderr


def test_train_test_detect_on_small_data(small_dataset, tiny_run, tmp_path):
    from vitrude.data.patches import save_dataset

    data = tmp_path / "tiny_4.npz"
    save_dataset(small_dataset, data)
    model = tmp_path / "m.npz"
    result = run(
        "train", str(data), "--descriptor", "by-colour", "--kernel", "poly", "--coef0", "100", "--out", str(model)
    )
    assert result.returncode == 0, result.stderr
    assert "POLY_C_100" in result.stdout and model.exists()
    bad = tmp_path / "bad.npz"
    result = run("train", str(data), "--C", "0", "--out", str(bad))
    assert result.returncode == 2 and "C must be > 0" in result.stderr and "Traceback" not in result.stderr
    assert not bad.exists()
    result = run("test", str(data), "--model", str(model))
    assert result.returncode == 0, result.stderr
    assert "T " in result.stdout and "FN " in result.stdout and "accuracy" in result.stdout
    accuracy = float(result.stdout.split("accuracy ")[1].split(" %")[0])
    assert accuracy > 60.0
    _sim, outputs = tiny_run
    out = tmp_path / "det"
    result = run(
        "--quiet",
        "detect",
        str(outputs.bag),
        "--model",
        str(model),
        "--out",
        str(out),
        "--truth",
        str(outputs.truth_dir),
        "--annotate-every",
        "5",
    )
    assert result.returncode == 0, result.stderr
    assert "precision" in result.stdout and "recall" in result.stdout
    lines = (out / "detections.csv").read_text().splitlines()
    assert (
        lines[0] == "source,stamp_ns,u_px,v_base_px,score,bearing_rad,sigma_rad,range_m,range_sigma_m,width_rad,v_px,"
        "width_px,u_base_px,camera_bearing_rad,camera_range_m,camera_range_sigma_m"
    )
    if len(lines) > 1:  # the bag has CameraInfo and /tf_static: every detection has a bearing
        assert all(row.split(",")[5] != "" for row in lines[1:])
    assert len(list(out.glob("*_detections.png"))) == 3  # frames 0, 5, 10 of 15
    # two worker processes write the same files, in the same order
    out2 = tmp_path / "det_jobs2"
    result2 = run(
        "--quiet", "detect", str(outputs.bag), "--model", str(model), "--out", str(out2),
        "--truth", str(outputs.truth_dir), "--annotate-every", "5", "--jobs", "2",
    )  # fmt: skip
    assert result2.returncode == 0, result2.stderr
    assert result2.stdout == result.stdout.replace(str(out), str(out2))
    assert (out2 / "detections.csv").read_bytes() == (out / "detections.csv").read_bytes()
    for png in out.glob("*_detections.png"):
        assert (out2 / png.name).read_bytes() == png.read_bytes()
    # the model's instance settings can change when detecting, nothing else of it
    plain = tmp_path / "det_plain"
    args = ("--quiet", "detect", str(outputs.bag), "--model", str(model), "--annotate-every", "0")
    result = run(*args, "--out", str(plain), "--set", "grouping.extent_from_texture=false")
    assert result.returncode == 0, result.stderr
    assert len((plain / "detections.csv").read_text().splitlines()) == len(lines)  # the same instances
    wrong = tmp_path / "det_wrong"
    for bad, says in (
        ("svm.c=5", "only grouping.* settings"),
        ("grouping.no_such=1", "no_such"),
        ("grouping.axis_search_px=-5", "grouping: scan_step_px and axis_search_px must be >= 1"),
        ("grouping.axis.polarity=dim", "grouping.axis: polarity must be"),
        ("grouping.stake_width_ratio=0.5", "stake_width_ratio must be 0 (no stake test) or >= 1"),
    ):
        result = run(*args, "--out", str(wrong), "--set", bad)
        assert result.returncode != 0 and says in result.stderr and "Traceback" not in result.stderr
        assert not wrong.exists()
    # localize the run from these detections: every file, scored against the truth
    loc = tmp_path / "loc"
    result = run(
        "--quiet", "localize", str(outputs.bag), "--detections", str(out / "detections.csv"), "--out", str(loc),
        "--truth", str(outputs.truth_dir),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "keyframes" in result.stdout and "ATE" in result.stdout
    from vitrude.pipeline import LOCALIZE_FILES

    assert sorted(p.name for p in loc.iterdir()) == sorted(LOCALIZE_FILES)
    summary = json.loads((loc / "summary.json").read_text())
    assert summary["keyframes"] >= 2 and summary["bearings"] == len(lines) - 1
    # every bearing is in the map, between keyframes, outside the odometry or in a track that
    # never became a trunk (counted by why); the CLI says where they went
    d = summary["diagnostics"]
    dropped = d["association"]["dropped_detections"]
    assert summary["bearings"] == (
        summary["bearings_associated"]
        + d["observations_skipped_between_keyframes"]
        + d["observations_outside_odometry"]
        + dropped
    )
    assert sum(d["association"]["dropped_detections_by_reason"].values()) == dropped
    assert f"{d['observations_skipped_between_keyframes']} bearings between keyframes, {dropped} in tracks" in (
        result.stdout
    )
    assert 0 <= summary["truth"]["ate_rmse_m"] < 1.0  # 3 s of driving
    assert summary["truth"]["rpe_rot_deg"] is None  # 2.4 m of path: no 5 m segment to measure
    assoc = (loc / "associations.csv").read_text().splitlines()
    assert assoc[0] == "measurement_index,trunk_id" and len(assoc) == len(lines)
    assert (loc / "trajectory.tum").read_text().count("\n") > 10
    assert summary["odometry_scale"] is None  # bearings only: nothing metric to estimate it from
    # the trunks' widths, the association's second cue, on by default
    assert summary["settings"]["association"]["width_log_sigma"] == pytest.approx(0.17)
    assert summary["with_width"] == sum(row.split(",")[9] != "" for row in lines[1:])
    assert "width cue is off" not in result.stdout
    # and the map's trunks their diameters from the widths, scored against the truth's
    assert (loc / "trunks.csv").read_text().splitlines()[0].endswith(",n_observations,diameter_m")
    ratio = summary["truth"]["map_diameter_ratio_median"]
    assert ratio is None or (0.5 < ratio < 2.0 and "trunk diameters:" in result.stdout)
    trunk_rows = (loc / "trunks.csv").read_text().splitlines()[1:]
    assert summary["trunks_with_diameter"] == sum(not r.endswith(",") for r in trunk_rows)
    assert f"({summary['trunks_with_diameter']} with a diameter)" in result.stdout
    assert summary["diameters_camera_unread"] is None and "trunk diameters from every width" not in result.stdout
    # ... read off the sightings at least 8 px wide, seen from the bag's camera mount
    camera = camera_of_bag(str(outputs.bag), None)  # a str names a bag too
    diameters = summary["settings"]["diameters"]
    assert diameters["min_width_rad"] == pytest.approx(MIN_DIAMETER_WIDTH_PX / camera.intrinsics.fx_px)
    assert diameters["viewpoint_xy_m"] == pytest.approx(list(camera.mount.translation_base_m[:2]))
    # the bearings from the camera centre by default (the file has its columns, the bag its
    # mount), the graph's poses then the camera's (the results the base's); from base_link on
    # request
    assert summary["bearings_from"] == "camera" and summary["bearings_from_why"] is None
    assert summary["sensor_xy_m"] == pytest.approx(list(camera.mount.translation_base_m[:2]))
    assert "bearings from base_link" not in result.stdout
    base = run(
        "--quiet", "localize", str(outputs.bag), "--detections", str(out / "detections.csv"), "--out",
        str(tmp_path / "loc1"), "--bearings-from", "base_link", "--truth", str(outputs.truth_dir),
    )  # fmt: skip
    assert base.returncode == 0, base.stderr
    summary1 = json.loads((tmp_path / "loc1" / "summary.json").read_text())
    assert summary1["bearings_from"] == "base_link" and summary1["sensor_xy_m"] == [0.0, 0.0]
    assert summary1["bearings"] == summary["bearings"] and 0 <= summary1["truth"]["ate_rmse_m"] < 1.0
    assert (tmp_path / "loc1" / "trajectory.tum").read_text() != (loc / "trajectory.tum").read_text()
    # a detections.csv written before the camera columns: from base_link by default, and said;
    # asked for the camera's, one line saying why not, nothing written
    older = tmp_path / "older.csv"
    older.write_text("".join(",".join(r.split(",")[:13]) + "\n" for r in lines))
    fallback = run(
        "--quiet", "localize", str(outputs.bag), "--detections", str(older), "--out", str(tmp_path / "loc4"),
    )  # fmt: skip
    assert fallback.returncode == 0, fallback.stderr
    summary4 = json.loads((tmp_path / "loc4" / "summary.json").read_text())
    assert summary4["bearings_from"] == "base_link" and "no camera_bearing_rad column" in summary4["bearings_from_why"]
    assert "bearings from base_link, not the camera centre: " in fallback.stdout
    refused = run(
        "--quiet", "localize", str(outputs.bag), "--detections", str(older), "--out", str(tmp_path / "loc3"),
        "--bearings-from", "camera",
    )  # fmt: skip
    assert refused.returncode != 0 and "no camera_bearing_rad column" in refused.stderr, refused.stderr
    assert "Traceback" not in refused.stderr and not (tmp_path / "loc3" / "summary.json").exists()
    if summary["with_width"]:  # a detections.csv written before the width column: said, and localized
        old = tmp_path / "old.csv"
        old.write_text("".join(",".join(r.split(",")[:9] + r.split(",")[10:]) + "\n" for r in lines))
        plain = run("--quiet", "localize", str(outputs.bag), "--detections", str(old), "--out", str(tmp_path / "loc0"))
        assert plain.returncode == 0 and "width cue is off" in plain.stdout, plain.stderr
        assert json.loads((tmp_path / "loc0" / "summary.json").read_text())["with_width"] == 0
    ranged = run(
        "--quiet", "localize", str(outputs.bag), "--detections", str(out / "detections.csv"), "--out",
        str(tmp_path / "loc2"), "--ranges-within-m", "8", "--robust-kernel", "cauchy", "--loop-closures",
        "--set", "association.min_sightings=3", "--set", "slam.relinearize_skip=1",
    )  # fmt: skip
    assert ranged.returncode == 0, ranged.stderr
    summary2 = json.loads((tmp_path / "loc2" / "summary.json").read_text())
    assert summary2["settings_set"] == ["association.min_sightings=3", "slam.relinearize_skip=1"]
    assert summary["settings_set"] == []
    assert (
        summary2["settings"]["association"]["min_sightings"] == 3
        and summary2["settings"]["slam"]["relinearize_skip"] == 1
    )
    assert (
        summary["settings"]["association"]["min_sightings"] == 4
        and summary["settings"]["slam"]["relinearize_skip"] == 5
    )
    assert summary["settings"]["loop_closure"] is None and summary2["settings"]["loop_closure"]["search_m"] == 2.0
    # a setting that does not exist, or out of its range (a relinearisation skip of 0 would
    # kill GTSAM with a division by zero): one line naming it, before anything is read or written
    for setting, message in (
        ("association.gate=0.9", "association.gate: unknown key"),
        ("slam.relinearize_skip=0", "relinearize_skip must be >= 1"),
    ):
        bad = run(
            "localize", str(outputs.bag), "--detections", str(out / "detections.csv"), "--out",
            str(tmp_path / "no"), "--set", setting,
        )  # fmt: skip
        assert bad.returncode == 2 and message in bad.stderr, bad.stderr
        assert "Traceback" not in bad.stderr and not (tmp_path / "no").exists()
    assert summary2["robust_kernel"] == "cauchy" and summary2["ranges_within_m"] == 8.0
    assert summary2["loop_closures"] is True and summary["loop_closures"] is False
    # loops closed after the run: one round tried (3 s of driving: nothing older to register onto)
    assert len(summary2["diagnostics"]["loop_closure_rounds"]) == 1 and "loop closure, round 1" in ranged.stdout
    assert "loop_closure_rounds" not in summary["diagnostics"]
    assert summary["odometry_covariance_scale"] == 3.0  # the vineyard default (docs/benchmarks.md)
    if summary2["with_range"]:
        assert 0.9 < summary2["odometry_scale"] < 1.1 and "odometry scale" in ranged.stdout
    # both inputs, or neither: one line, nothing written
    both = run(
        "localize", str(outputs.bag), "--detections", "x.csv", "--model", str(model), "--out", str(tmp_path / "no")
    )
    assert both.returncode != 0 and "either --model" in both.stderr and "Traceback" not in both.stderr
    assert not (tmp_path / "no").exists()


def test_localize_takes_the_bags_topics_by_name_and_says_where_the_diameters_come_from(tmp_path):
    """A bag as robots record them: two odometry topics (wheels, and a filter's), two cameras.
    `vitrude localize --detections` asks which odometry (one line, nothing written), takes it
    by name, and, needing no camera, localizes with the diameters from every width seen from
    base_link, saying why in one line."""
    import math

    import numpy as np

    from vitrude.bags import BagWriter
    from vitrude.pipeline import LOCALIZE_FILES

    bag = tmp_path / "robot.mcap"
    trunks = [(3.0, 1.0), (4.0, -1.0), (5.0, 1.0), (6.0, -1.0)]
    rows = []
    with BagWriter(bag, "mcap") as writer:
        for k in range(40):  # 4 s along x at 0.5 m/s; the filter's odometry is 10 % short
            stamp, x = k * 100_000_000, 0.05 * k
            writer.write_odometry("/odom", stamp, np.array([x, 0.0, 0.0]), np.eye(3) * 1e-4, (0.5, 0.0), "odom")
            writer.write_odometry(
                "/odometry/filtered", stamp, np.array([0.9 * x, 0.0, 0.0]), np.eye(3) * 1e-4, (0.45, 0.0), "odom"
            )
            rows += [
                f"/cam,{stamp},0.0,,1.0,{math.atan2(ty, tx - x):.6f},0.008,,,0.03,,,\n" for tx, ty in trunks if tx > x
            ]
        writer.write_compressed_image(5, b"\xff\xd8\xff\xd9", "cam", topic="/left/image/compressed")
        writer.write_compressed_image(6, b"\xff\xd8\xff\xd9", "cam", topic="/right/image/compressed")
    csv = tmp_path / "detections.csv"
    header = "source,stamp_ns,u_px,v_base_px,score,bearing_rad,sigma_rad,range_m,range_sigma_m,width_rad,v_px,width_px,"
    csv.write_text(header + "u_base_px\n" + "".join(rows))
    command = ("--quiet", "localize", str(bag), "--detections", str(csv), "--out")
    which = run(*command, str(tmp_path / "no"))
    assert which.returncode != 0 and "Traceback" not in which.stderr and not (tmp_path / "no").exists()
    assert "several odometry topics fit: /odom" in which.stderr and "choose one with --odom-topic" in which.stderr
    result = run(*command, str(tmp_path / "loc"), "--odom-topic", "/odom")
    assert result.returncode == 0, result.stderr
    assert sorted(p.name for p in (tmp_path / "loc").iterdir()) == sorted(LOCALIZE_FILES)
    summary = json.loads((tmp_path / "loc" / "summary.json").read_text())
    assert summary["odometry_topic"] == "/odom"
    last = (tmp_path / "loc" / "trajectory.tum").read_text().splitlines()[-1].split()
    assert float(last[1]) == pytest.approx(0.05 * 39, abs=0.05)  # the wheels' 1.95 m, not the filter's
    assert "several image topics fit" in summary["diameters_camera_unread"]
    assert summary["settings"]["diameters"] == {"min_width_rad": 0.0, "viewpoint_xy_m": [0.0, 0.0]}
    said = [line for line in result.stdout.splitlines() if "trunk diameters from every width" in line]
    assert len(said) == 1 and "several image topics fit" in said[0], result.stdout
    # ... and the bearings from base_link (auto: no mount to take the camera's from), said once
    assert summary["bearings_from"] == "base_link" and "several image topics fit" in summary["bearings_from_why"]
    assert result.stdout.count("bearings from base_link, not the camera centre: no camera mount") == 1
    # the camera named: it has no CameraInfo (nor a mount), said so
    named = run(*command, str(tmp_path / "loc2"), "--odom-topic", "/odom", "--image-topic", "/left/image/compressed")
    assert named.returncode == 0, named.stderr
    assert "no CameraInfo, or no camera mount in /tf_static" in named.stdout
    wrong = run(*command, str(tmp_path / "no"), "--odom-topic", "/tf")
    assert wrong.returncode != 0 and "no topic '/tf' (odometry)" in wrong.stderr and not (tmp_path / "no").exists()


def test_model_and_dataset_errors_are_one_line(tmp_path):
    (tmp_path / "junk.npz").write_bytes(b"junk")
    result = run("test", str(tmp_path / "junk.npz"), "--model", str(tmp_path / "junk.npz"))
    assert (
        result.returncode == 2 and "not a readable vitrude model" in result.stderr and "Traceback" not in result.stderr
    )
    result = run("dataset", "build", "NoSuchSet")
    assert result.returncode == 2 and "unknown dataset recipe 'NoSuchSet'" in result.stderr
    result = run("detect", str(tmp_path / "nothing"), "--model", "m.npz", "--out", str(tmp_path / "o"))
    assert result.returncode == 2 and "no such bag, image or folder" in result.stderr


def _alley_drive(tmp_path, trunks, rng, wheel_scale=1.0):
    """A robot driving 20 m along x at 1 m/s from (-1, 0.2), past ``trunks`` (T, 2): a bag of
    its wheel odometry (reading ``wheel_scale`` of the way), the bearings (0.46 deg noise) of the
    trunks 1-10 m away and within 0.8 rad of the heading as a detections.csv, and a survey of
    the trunks (id, x_m, y_m): (bag, detections, survey, the true start (3,))."""
    import math

    import numpy as np

    from vitrude.bags import BagWriter

    bag, rows = tmp_path / "robot.mcap", []
    start = np.array([-1.0, 0.2, 0.0])
    with BagWriter(bag, "mcap") as writer:
        for k in range(200):
            stamp, x = k * 100_000_000, start[0] + 0.1 * k
            wheels = np.array([0.1 * wheel_scale * k, 0.0, 0.0])  # in the odometry frame, from (0, 0, 0)
            covariance = np.eye(3) * 1e-4 * (1 + k)  # grows
            writer.write_odometry("/odom", stamp, wheels, covariance, (wheel_scale, 0.0), "odom")
            for tx, ty in trunks:
                b = math.atan2(ty - start[1], tx - x)
                if 1.0 < math.hypot(tx - x, ty - start[1]) < 10.0 and abs(b) < 0.8:
                    rows.append(f"/cam,{stamp},0.0,,1.0,{b + rng.normal(0, 0.008):.6f},0.008,,,,,,\n")
    csv = tmp_path / "detections.csv"
    header = "source,stamp_ns,u_px,v_base_px,score,bearing_rad,sigma_rad,range_m,range_sigma_m,width_rad,v_px,width_px,"
    csv.write_text(header + "u_base_px\n" + "".join(rows))
    survey = tmp_path / "survey.csv"
    survey.write_text("id,x_m,y_m\n" + "".join(f"{k},{x:.3f},{y:.3f}\n" for k, (x, y) in enumerate(trunks)))
    return bag, csv, survey, start


def test_localize_against_a_prior_map_holds_the_wheels_scale_and_says_what_it_saw(tmp_path):
    """Wheels reading 10 % short down an alley of trunks, bearings only: against a survey of
    the trunks (id, x_m, y_m; one sigma given), started where the survey's frame says, the
    trajectory ends where the robot did, not where the wheels say; bad prior-map options are
    one line each, nothing written."""

    import numpy as np

    rng = np.random.default_rng(2)
    xs = np.arange(0.0, 24.0, 1.0)
    trunks = np.vstack(
        [np.column_stack([xs, np.full(len(xs), 1.4)]), np.column_stack([xs + 0.5, np.full(len(xs), -1.4)])]
    )
    bag, csv, survey, start = _alley_drive(tmp_path, trunks, rng, wheel_scale=0.9)  # the wheels read 10 % short
    command = ("--quiet", "localize", str(bag), "--detections", str(csv), "--out")
    for bad, said in (
        (("--prior-map", str(tmp_path / "none.csv")), "no such trunk map (--prior-map)"),
        (("--start-pose", "1,2,3"), "--prior-map-sigma-m, --start-pose and --particle-filter need --prior-map"),
        (("--particle-filter",), "--prior-map-sigma-m, --start-pose and --particle-filter need --prior-map"),
        (("--prior-map", str(survey), "--start-pose", "1,2"), "expected X,Y,YAW_DEG"),
        (
            ("--prior-map", str(survey)),
            "give every trunk one sigma (prior_map.sigma_m; vitrude localize --prior-map-sigma-m)",
        ),
        (("--prior-map", str(csv), "--prior-map-sigma-m", "0.02"), "the header has no id, x_m, y_m column"),
    ):
        failed = run(*command, str(tmp_path / "no"), *bad)
        assert failed.returncode != 0 and "Traceback" not in failed.stderr, failed.stderr
        assert said in failed.stderr and len(failed.stderr.strip().splitlines()) == 1, failed.stderr
        assert not (tmp_path / "no").exists()
    out = tmp_path / "loc"
    done = run(
        *command, str(out), "--prior-map", str(survey), "--prior-map-sigma-m", "0.02", "--start-pose", "-1,0.2,0"
    )
    assert done.returncode == 0, done.stderr
    last = (out / "trajectory.tum").read_text().splitlines()[-1].split()
    assert float(last[1]) == pytest.approx(start[0] + 19.9, abs=0.1)  # the wheels say 17.9 m
    assert float(last[2]) == pytest.approx(0.2, abs=0.1)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["prior_map"] == str(survey) and summary["start_pose_xyyaw"] == [-1.0, 0.2, 0.0]
    assert summary["settings"]["prior_map"]["sigma_m"] == 0.02
    seen = summary["diagnostics"]["prior_map"]["trunks_seen"]
    assert seen > 0.8 * len(trunks)
    assert f"against the prior map: {seen} of its {len(trunks)} trunks seen" in done.stdout
    searched = summary["diagnostics"]["association"]
    assert searched["pose_searches"] >= searched["pose_searches_fitted"] >= 0
    said = f"searched for at {searched['pose_searches']} keyframes, fixed after {searched['pose_searches_fitted']}"
    assert said in done.stdout
    assert summary["settings"]["prior_map"]["particle_filter"] is True  # the default
    taken, apart = searched["pose_hints_taken"], searched["pose_hints_apart"]
    assert f"the particle filter's pose taken at {taken} (apart from the graph's at {apart}; " in done.stdout
    cloud = summary["diagnostics"]["prior_map"]
    assert f"its cloud {cloud['particles_median']} particles, median of the keyframes, at most " in done.stdout
    assert 250 <= cloud["particles_median"] <= cloud["particles_max"] <= 1000
    assert summary["diagnostics"]["isam2_optimizer"] == "gauss-newton"  # against a map
    assert "likely lost" not in done.stderr  # the graph and the filter agree (lost_on_map_line)
    without = run(
        *command, str(tmp_path / "nopf"), "--prior-map", str(survey), "--prior-map-sigma-m", "0.02",
        "--start-pose", "-1,0.2,0", "--no-particle-filter",
    )  # fmt: skip
    assert without.returncode == 0, without.stderr
    summary = json.loads((tmp_path / "nopf" / "summary.json").read_text())
    assert summary["settings"]["prior_map"]["particle_filter"] is False
    assert "particle filter" not in without.stdout and "particle_resamples" not in summary["diagnostics"]["prior_map"]
    last = (tmp_path / "nopf" / "trajectory.tum").read_text().splitlines()[-1].split()
    assert float(last[1]) == pytest.approx(start[0] + 19.9, abs=0.1)
    # set down 0.4 m aside and 4 deg off, said to within 0.5 m and 5 deg: the first keyframes wait
    # for the filter's pose, and their bearings are assigned from it afterwards
    rough = run(
        *command, str(tmp_path / "rough"), "--prior-map", str(survey), "--prior-map-sigma-m", "0.02",
        "--start-pose", "-1,0.6,4", "--set", "prior_map.start_sigma_m=0.5", "--set", "prior_map.start_sigma_deg=5",
    )  # fmt: skip
    assert rough.returncode == 0, rough.stderr
    waited = json.loads((tmp_path / "rough" / "summary.json").read_text())["diagnostics"]["association"]
    assert waited["prior_waits"] > 0 and waited["prior_backfilled"] > 0, waited
    said = f"{waited['prior_waits']} keyframes at the start waited for the pose ({waited['prior_backfilled']} of"
    assert said in rough.stdout
    last = (tmp_path / "rough" / "trajectory.tum").read_text().splitlines()[-1].split()
    assert float(last[1]) == pytest.approx(start[0] + 19.9, abs=0.1)


def test_localize_from_a_start_said_tighter_than_it_is_known_finds_it_and_warns(tmp_path):
    """An irregular alley (vines 0.6-1.4 m apart), bearings only, against a survey; the start
    given 2.15 m and 8 deg from where the robot is, said to the default 0.2 m and 2 deg: the
    particle filter is seeded again where the bearings fit the map, the run solved again from
    the start that gives, and one warning line says where it was found; the files are written
    and the run ends where the robot did (exit 0)."""
    import math

    import numpy as np

    rng = np.random.default_rng(5)
    xs = np.cumsum(rng.uniform(0.6, 1.4, 40)) - 1.0
    xs = xs[xs < 24.0]
    trunks = np.vstack([np.column_stack([xs, np.full(len(xs), 1.4)]), np.column_stack([xs, np.full(len(xs), -1.4)])])
    trunks[len(xs) :, 0] += rng.uniform(0.2, 0.6, len(xs))  # the other row not opposite
    bag, csv, survey, start = _alley_drive(tmp_path, trunks, rng)
    out = tmp_path / "loc"
    done = run(
        "--quiet", "localize", str(bag), "--detections", str(csv), "--out", str(out), "--prior-map", str(survey),
        "--prior-map-sigma-m", "0.02", "--start-pose", "1.0,1.0,8",
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    warned = [line for line in done.stderr.splitlines() if "the start was not where --start-pose says" in line]
    assert len(warned) == 1 and "the run was solved again from there" in warned[0], done.stderr
    summary = json.loads((out / "summary.json").read_text())
    found = summary["diagnostics"]["prior_map"]["restarts"][-1]["start_pose_xyyaw"]
    assert math.hypot(found[0] - start[0], found[1] - start[1]) < 0.3, found
    assert "likely lost" not in done.stderr
    last = (out / "trajectory.tum").read_text().splitlines()[-1].split()
    assert float(last[1]) == pytest.approx(start[0] + 19.9, abs=0.1) and float(last[2]) == pytest.approx(0.2, abs=0.1)
    assert (out / "map.png").exists() and (out / "trunks.csv").exists()
