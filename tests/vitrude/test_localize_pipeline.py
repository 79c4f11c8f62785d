"""vitrude.pipeline's localize half: detections.csv in, a complete results folder or nothing out."""

import math

import pytest

from slam.errors import SlamError
from vitrude.errors import VitrudeError
from vitrude.pipeline import LOCALIZE_FILES, localize_to_folder, read_detection_bearings

HEADER = "source,stamp_ns,u_px,v_base_px,score,bearing_rad,sigma_rad,range_m,range_sigma_m,v_px,width_px\n"


def _write(path, rows):
    path.write_text(HEADER + "".join(rows))
    return path


def test_bearings_ranges_and_rows_are_read_as_written(tmp_path):
    csv = _write(
        tmp_path / "d.csv",
        [
            "/cam,100,10.0,300.0,1.2,0.50000,0.01000,3.500,0.400,290.0,12.0\n",
            "/cam,100,20.0,,1.1,,,,,,\n",  # no bearing: left out
            "/cam,200,30.0,300.0,1.0,-0.25000,0.01000,6.000,1.000,280.0,8.0\n",
        ],
    )
    obs, rows, n = read_detection_bearings(csv, ranges_within_m=4.0)
    assert n == 3 and list(rows) == [0, 2]
    assert [o.stamp_ns for o in obs] == [100, 200]
    assert obs[0].bearing_rad == pytest.approx(0.5) and obs[0].range_m == pytest.approx(3.5)
    assert obs[1].range_m is None and obs[1].range_sigma_m is None  # beyond 4 m: bearing only
    bearing_only, _, _ = read_detection_bearings(csv, ranges_within_m=None)
    assert all(o.range_m is None for o in bearing_only)


def test_widths_are_read_where_the_file_has_them(tmp_path):
    """detections.csv's width_rad column (files written before it have none: no widths)."""
    header = HEADER.replace("range_sigma_m,", "range_sigma_m,width_rad,")
    path = tmp_path / "d.csv"
    path.write_text(header + "/cam,100,10.0,,1.2,0.5,0.01,,,0.031250,290.0,12.0\n/cam,100,50.0,,1.2,0.2,0.01,,,,,\n")
    obs, _rows, _n = read_detection_bearings(path)
    assert [o.width_rad for o in obs] == [pytest.approx(0.03125), None]
    path.write_text(header + "/cam,100,10.0,,1.2,0.5,0.01,,,-0.1,290.0,12.0\n")
    with pytest.raises(VitrudeError, match="line 2: width_rad must be within"):
        read_detection_bearings(path)
    old = _write(tmp_path / "old.csv", ["/cam,100,10.0,,1.2,0.5,0.01,,,290.0,12.0\n"])
    assert read_detection_bearings(old)[0][0].width_rad is None


def test_bearings_from_the_camera_centre_are_read_from_their_own_columns(tmp_path):
    """``from_camera``: camera_bearing_rad, camera_range_m, camera_range_sigma_m instead of the
    base_link columns; a file written before them says so."""
    header = HEADER.replace("\n", ",camera_bearing_rad,camera_range_m,camera_range_sigma_m\n")
    path = tmp_path / "d.csv"
    path.write_text(header + "/cam,100,10.0,300.0,1.2,0.50000,0.01000,3.500,0.400,290.0,12.0,0.52000,3.300,0.380\n")
    base, _, _ = read_detection_bearings(path, ranges_within_m=4.0)
    camera, _, _ = read_detection_bearings(path, ranges_within_m=4.0, from_camera=True)
    assert (base[0].bearing_rad, base[0].range_m, base[0].range_sigma_m) == pytest.approx((0.5, 3.5, 0.4))
    assert (camera[0].bearing_rad, camera[0].range_m, camera[0].range_sigma_m) == pytest.approx((0.52, 3.3, 0.38))
    assert camera[0].sigma_rad == pytest.approx(0.01)
    old = _write(tmp_path / "old.csv", ["/cam,100,10.0,,1.2,0.5,0.01,,,290.0,12.0\n"])
    with pytest.raises(VitrudeError, match="no camera_bearing_rad column .*detect again"):
        read_detection_bearings(old, from_camera=True)


@pytest.mark.parametrize(
    "text, message",
    [
        ("stamp_ns,u_px\n1,2\n", "not a vitrude detections.csv"),
        (HEADER + "/cam,1,2.0,,1.0,,,,,,\n", "no detection has a bearing"),
        (HEADER + "/cam,1,2.0,,1.0,abc,0.01,,,,\n", "line 2"),
    ],
)
def test_bad_detections_files_say_what_is_wrong(tmp_path, text, message):
    path = tmp_path / "d.csv"
    path.write_text(text)
    with pytest.raises(VitrudeError, match=message):
        read_detection_bearings(path)
    with pytest.raises(VitrudeError, match="no such detections file"):
        read_detection_bearings(tmp_path / "missing.csv")


def test_a_binary_file_given_as_detections_says_so(tmp_path):
    path = tmp_path / "d.csv"
    path.write_bytes(b"\xff\xfe\x00\x01 not text")
    with pytest.raises(VitrudeError, match="not a vitrude detections.csv .not a text CSV"):
        read_detection_bearings(path)


def test_a_failed_localization_writes_nothing(tiny_run, tmp_path):
    _sim, outputs = tiny_run
    # stamps long after the run: no observation falls inside the odometry
    csv = _write(tmp_path / "d.csv", [f"/cam,{10**19},10.0,,1.0,{math.pi / 4:.5f},0.01,,,,\n"])
    out = tmp_path / "loc"
    with pytest.raises(SlamError, match="odometry's time span"):
        localize_to_folder(outputs.bag, out, csv)
    assert not out.exists() or not any(out.iterdir())
    assert not any((out / name).exists() for name in LOCALIZE_FILES)


def test_the_heading_error_is_the_turn_gained_per_5_m_and_none_on_a_shorter_run():
    import numpy as np

    from slam.types import Trajectory2D
    from vitrude.pipeline import heading_error_deg

    # 20 m straight along x, a pose every 0.1 m; the estimate's heading drifts 1 deg per 5 m
    x = np.arange(201) * 0.1
    stamps = np.arange(201, dtype=np.int64) * 100_000_000
    truth = Trajectory2D(stamps, np.column_stack([x, np.zeros_like(x), np.zeros_like(x)]))
    yaw = np.radians(x / 5.0)
    estimate = Trajectory2D(stamps, np.column_stack([x, np.zeros_like(x), yaw]))
    assert heading_error_deg(estimate, truth) == pytest.approx(1.0, abs=1e-6)
    assert heading_error_deg(truth, truth) == pytest.approx(0.0, abs=1e-9)
    short = Trajectory2D(stamps[:40], truth.poses_xyyaw[:40])  # 3.9 m of path
    assert heading_error_deg(short, short) is None


def test_the_unassociated_line_says_where_each_bearing_went_most_common_reason_first():
    from vitrude.pipeline import unassociated_line

    diagnostics = {
        "observations_skipped_between_keyframes": 120,
        "observations_outside_odometry": 0,
        "association": {"dropped_detections": 40, "dropped_detections_by_reason": {"short": 9, "rays_disagree": 31}},
    }
    line = unassociated_line(diagnostics)
    assert line.startswith("not associated: 120 bearings between keyframes, 40 in tracks that never became trunks (")
    assert line.index("31 rays miss one point") < line.index("9 fewer sightings")
    assert "outside the odometry" not in line
    diagnostics["observations_outside_odometry"] = 7
    assert "between keyframes, 7 outside the odometry's time span, 40 in tracks" in unassociated_line(diagnostics)
    assert "9 fewer sightings than association.min_sightings" in line


def test_the_settings_the_drop_reasons_name_are_the_ones_set_changes():
    """A reason names its setting as `vitrude localize --set` takes it: each such path exists."""
    import re

    from slam.association import DROP_REASONS
    from vitrude.config import with_assignments
    from vitrude.pipeline import localize_settings

    named = [m for text in DROP_REASONS.values() for m in re.findall(r"\b((?:association|prior_map)\.\w+)", text)]
    assert len(named) == 5
    settings = localize_settings()
    for path in named:
        section, name = path.split(".")
        value = getattr(getattr(settings, section), name)
        assert with_assignments(settings, [f"{path}={str(value).lower()}"]) == settings


def test_a_bag_whose_camera_cannot_be_read_localizes_with_the_diameters_from_every_width(tmp_path):
    """Localizing from a detections.csv needs no camera: a bag with two image topics (which
    camera?) gives no camera for the diameters instead of an error."""
    from vitrude.bags import BagReader, BagWriter
    from vitrude.pipeline import _diameters_camera, camera_of_bag, localize_settings

    path = tmp_path / "two.mcap"
    jpeg = b"\xff\xd8\xff\xd9"  # never decoded here
    with BagWriter(path, "mcap") as writer:
        writer.write_compressed_image(5, jpeg, "cam", topic="/left/image/compressed")
        writer.write_compressed_image(6, jpeg, "cam", topic="/right/image/compressed")
    with pytest.raises(VitrudeError, match="several image topics fit"):
        camera_of_bag(path, None)
    with BagReader(path) as reader:
        camera, unread = _diameters_camera(reader)
    assert camera is None and unread is not None and "several image topics fit" in unread
    assert "\n" not in unread  # one line, for `vitrude localize` to print
    assert localize_settings(camera=camera).diameters.min_width_rad == 0.0


def test_a_bag_with_one_odometry_message_is_one_error_naming_the_bag(tmp_path):
    import numpy as np

    from vitrude.bags import BagWriter

    bag = tmp_path / "short.mcap"
    with BagWriter(bag, "mcap") as writer:
        writer.write_odometry("/odom", 0, np.zeros(3), np.eye(3) * 1e-4, (0.0, 0.0), "odom")
    csv = _write(tmp_path / "detections.csv", ["/cam,0,10.0,,1.0,0.1,0.008,,,,\n"])
    out = tmp_path / "out"
    with pytest.raises(VitrudeError, match=r"short\.mcap: 1 odometry message\(s\); localizing needs a run"):
        localize_to_folder(bag, out, csv)
    assert not out.exists()


def _alley_run(tmp_path):
    """An alley of trunks 1 m apart either side, driven 20 m along x with exact wheels, bearings
    from base_link (0.008 rad noise): the bag, detections.csv, a survey of the trunks and each
    row's trunk id."""
    import numpy as np

    from vitrude.bags import BagWriter

    rng = np.random.default_rng(3)
    xs = np.arange(0.0, 24.0, 1.0)
    trunks = np.vstack([np.column_stack([xs, np.full(24, 1.4)]), np.column_stack([xs + 0.5, np.full(24, -1.4)])])
    bag, rows, ids = tmp_path / "robot.mcap", [], []
    with BagWriter(bag, "mcap") as writer:
        for k in range(200):
            stamp, x = k * 100_000_000, 0.1 * k
            writer.write_odometry("/odom", stamp, np.array([x, 0.0, 0.0]), np.eye(3) * 1e-4, (1.0, 0.0), "odom")
            for t, (tx, ty) in enumerate(trunks):
                b = math.atan2(ty, tx - x)
                if 1.0 < math.hypot(tx - x, ty) < 10.0 and abs(b) < 0.8:
                    rows.append(f"/cam,{stamp},0.0,,1.0,{b + rng.normal(0, 0.008):.6f},0.008,,,,\n")
                    ids.append(t)
    survey = tmp_path / "survey.csv"
    survey.write_text("id,x_m,y_m\n" + "".join(f"{k},{x:.3f},{y:.3f}\n" for k, (x, y) in enumerate(trunks)))
    return bag, _write(tmp_path / "d.csv", rows), survey, np.array(ids, np.int64)


def test_known_trunk_ids_are_given_to_the_back_end_instead_of_its_association(tmp_path):
    """``known_trunk_ids`` (one per row): every row at a keyframe keeps the trunk it was given
    (none where < 0), against a prior map in its ids; a list of another length is one error,
    nothing written."""
    import numpy as np

    from vitrude.pipeline import PriorMapChoice

    bag, csv, survey, ids = _alley_run(tmp_path)
    given = ids.copy()
    given[::7] = -1  # some rows given no trunk
    prior = PriorMapChoice(survey, 0.02, (0.0, 0.0, 0.0), None)
    summary = localize_to_folder(bag, tmp_path / "loc", csv, prior_map=prior, known_trunk_ids=given)
    assert summary["known_trunk_ids"] is True
    table = np.genfromtxt(tmp_path / "loc" / "associations.csv", delimiter=",", names=True, filling_values=-1)
    assert list(table["measurement_index"]) == list(range(len(ids)))
    kept = table["trunk_id"] >= 0  # the rows at keyframes (0.3 m apart) that were given one
    np.testing.assert_array_equal(table["trunk_id"][kept], given[kept])
    assert np.all(table["trunk_id"][given < 0] < 0) and kept.sum() > 0.2 * len(ids), kept.sum()
    with pytest.raises(VitrudeError, match=f"{len(ids)} rows, but {len(ids) - 1} known trunk ids"):
        localize_to_folder(bag, tmp_path / "no", csv, prior_map=prior, known_trunk_ids=given[1:])
    assert not (tmp_path / "no").exists()


def test_a_run_whose_graph_and_filter_disagree_at_many_keyframes_is_said_to_be_lost():
    """The eighteen draws and ten vineyards that end within 10 cm disagree at 0-2 of ~730
    keyframes, the runs lost for good at 189-365 (session 26): only the latter are warned of,
    with the start's sigmas and how to widen them; without a filter nothing is said."""
    from vitrude.pipeline import lost_on_map_line

    def summary(apart, keyframes=736, with_filter=True):
        prior = {"trunks_seen": 300, **({"particle_resamples": 600} if with_filter else {})}
        return {
            "keyframes": keyframes,
            "diagnostics": {"association": {"pose_hints_apart": apart}, "prior_map": prior},
            "settings": {"prior_map": {"start_sigma_m": 0.2, "start_sigma_deg": 2.0}},
        }

    assert lost_on_map_line(summary(2)) is None
    assert lost_on_map_line(summary(36)) is None  # 4.9 % of the keyframes
    line = lost_on_map_line(summary(338))
    assert line is not None and line.startswith("the graph's pose and the particle filter's disagreed at 338 of 736")
    assert "said to within 0.2 m and 2 deg" in line and "--set prior_map.start_sigma_m=" in line
    assert lost_on_map_line(summary(9, keyframes=20)) is None  # a short run: at least 10
    assert lost_on_map_line(summary(338, with_filter=False)) is None
    assert lost_on_map_line({"keyframes": 736, "diagnostics": {"association": {"pose_hints_apart": 0}}}) is None


def test_a_run_solved_again_from_the_start_the_filter_found_is_one_warning_line():
    from vitrude.pipeline import restarted_line

    def summary(*restarts):
        return {
            "start_pose_xyyaw": [1.0, 2.0, 0.1],
            "diagnostics": {"prior_map": {"restarts": list(restarts)}},
            "settings": {"prior_map": {"start_sigma_m": 0.2, "start_sigma_deg": 2.0}},
        }

    found = {"found_at_keyframe": 19, "start_pose_xyyaw": [4.0, 6.0, 0.1 - math.radians(10.0)], "pass_s": 1.0}
    line = restarted_line(summary(found))
    assert line is not None and "\n" not in line
    assert line.startswith("the start was not where --start-pose says: by keyframe 19 the particle filter found")
    assert "a start 5.00 m and 10.0 deg from it, at (4.000, 6.000, -0.0745)" in line and "found 2 times" not in line
    assert "said to within 0.2 m and 2 deg" in line.lower() and "--set prior_map.start_sigma_m=" in line
    twice = restarted_line(summary({**found, "start_pose_xyyaw": [0.0, 0.0, 0.0]}, found))
    assert twice is not None and "(the start found 2 times)" in twice and "5.00 m" in twice  # the last found
    assert restarted_line(summary()) is None
    assert restarted_line({"diagnostics": {"association": {}}}) is None  # no prior map
