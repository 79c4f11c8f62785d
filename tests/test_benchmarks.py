"""The benchmark that prints the docs' localization tables runs end to end (its no-map table
failed to print for ten sessions unnoticed: docs/benchmarks.md, session 20)."""

from __future__ import annotations

import importlib
import json
import math
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
HEADER = "source,stamp_ns,u_px,v_base_px,score,bearing_rad,sigma_rad,range_m,range_sigma_m,width_rad,v_px,width_px\n"


def _benchmark(name: str):
    """A benchmarks/ script as a module (they import each other by file name)."""
    if str(BENCHMARKS) not in sys.path:
        sys.path.insert(0, str(BENCHMARKS))
    return importlib.import_module(name)


def _truth_detections(truth_dir: Path, path: Path, diameter_m: float = 0.1) -> int:
    """A detections.csv (base_link columns only, as written before the camera's) of the true
    trunks 1-8 m ahead within +- 0.6 rad, from the true poses: the rows written."""
    from slam.io import read_tum
    from vitrude.sim.simulate import read_truth_trunks

    truth = read_tum(truth_dir / "trajectory.tum")
    _ids, trunks = read_truth_trunks(truth_dir)
    rows = []
    for stamp, (x, y, yaw) in zip(truth.stamps_ns[::2], truth.poses_xyyaw[::2], strict=True):
        d = np.hypot(trunks[:, 0] - x, trunks[:, 1] - y)
        bearing = np.arctan2(trunks[:, 1] - y, trunks[:, 0] - x) - yaw
        bearing = (bearing + math.pi) % (2 * math.pi) - math.pi
        ahead = (d > 1) & (d < 8) & (np.abs(bearing) < 0.6)
        for b, r in zip(bearing[ahead], d[ahead], strict=True):
            rows.append(f"/cam,{int(stamp)},0.0,,1.0,{b:.6f},0.01,,,{diameter_m / r:.6f},,\n")
    path.write_text(HEADER + "".join(rows))
    return len(rows)


def test_localize_vineyards_prints_its_no_map_and_survey_tables(tiny_run, tmp_path, monkeypatch, capsys):
    _sim, outputs = tiny_run
    out = tmp_path / "lv"
    shutil.copytree(Path(outputs.bag).parent, out / "default" / "run")  # reused: not simulated again
    (out / "default" / "detections").mkdir(parents=True)
    assert _truth_detections(outputs.truth_dir, out / "default" / "detections" / "detections.csv") > 20
    bench = _benchmark("localize_vineyards")
    args = ["localize_vineyards.py", "--model", str(tmp_path / "unused.npz"), "--out", str(out), "--seeds", "default"]
    monkeypatch.setattr(sys, "argv", [*args, "--draws", "1"])
    bench.main()
    table = capsys.readouterr().out
    assert "| vineyard | dead reckoning ATE m | draws: ATE SE(2) m |" in table
    (row,) = [line for line in table.splitlines() if line.startswith("| default |")]
    assert row.endswith(" of 1 |") and len(row.split("|")) == 7
    assert (out / "default" / "localize_auto" / "draw_0" / "summary.json").exists()
    monkeypatch.setattr(sys, "argv", [*args, "--survey-sigma-m", "0.05"])
    bench.main()
    table = capsys.readouterr().out
    assert "against the true trunks as a 0.05 m survey, bearings from auto" in table
    (row,) = [line for line in table.splitlines() if line.startswith("| default |")]
    assert float(row.split("|")[2]) < 0.05  # true bearings against the true trunks, 3 s of driving (8 mm)
    assert "median " in table and " m, max " in table
    summary = json.loads((out / "default" / "survey_pf_auto" / "summary.json").read_text())
    # a file without the camera's columns: its base_link bearings, and why
    assert summary["bearings_from"] == "base_link" and "no camera_bearing_rad column" in summary["bearings_from_why"]


def test_localize_scaling_prints_its_table(monkeypatch, capsys, tmp_path):
    bench = _benchmark("localize_scaling")
    rows_json = tmp_path / "rows.json"
    monkeypatch.setattr(
        sys, "argv", ["localize_scaling.py", "--durations", "8", "--modes", "survey", "--json", str(rows_json)]
    )
    bench.main()
    table = capsys.readouterr().out
    (row,) = [line for line in table.splitlines() if line.startswith("| survey |")]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == "8" and int(cells[3]) > 10 and int(cells[4]) > 100  # keyframes, observations
    assert float(cells[8]) < 0.1  # 8 s of true bearings against a 5 cm survey
    (saved,) = json.loads(rows_json.read_text())
    assert saved["mode"] == "survey" and len(saved["trajectory_sha1"]) == 16


def _victoria_park_cut(path: Path, poses: int) -> tuple[int, int]:
    """The gtsam wheel's victoria_park.txt up to pose id ``poses`` (its lines in order, while
    they are of earlier poses) written to ``path``: the poses and the LANDMARK lines kept."""
    import gtsam

    kept, ids, landmarks = [], {0}, 0
    for line in Path(gtsam.findExampleDataFile("victoria_park.txt")).read_text().splitlines():
        parts = line.split()
        pose = int(parts[2]) if parts[0] == "ODOMETRY" else int(parts[1])
        if pose >= poses:
            break
        kept.append(line)
        ids.add(pose)
        landmarks += parts[0] == "LANDMARK"
    path.write_text("\n".join(kept) + "\n")
    return len(ids), landmarks


def test_victoria_park_writes_its_summary_and_every_cases_files(monkeypatch, capsys, tmp_path):
    """The real file's poses up to id 1500 through all three cases: summary.json (its writing
    failed for seven sessions unnoticed: the front end's diagnostics had gained a dict,
    docs/benchmarks.md, session 31), each case's trajectory and trunks, (c)'s associations one
    row per LANDMARK line, and the tables printed."""
    data = tmp_path / "vp_cut.txt"
    poses, landmarks = _victoria_park_cut(data, 1500)
    out = tmp_path / "vp"
    monkeypatch.setattr(sys, "argv", ["victoria_park.py", "--out", str(out), "--data", str(data)])
    _benchmark("victoria_park").main()
    summary = json.loads((out / "summary.json").read_text())
    assert {"a", "b", "c", "c_online", "c_bound"} <= set(summary)
    assert summary["a"]["known_optimum"] is None and summary["a"]["n_poses"] == poses > 1000
    assert isinstance(summary["c_online"]["front_end"]["dropped_detections_by_reason"], dict)
    for case in "abc":
        assert (out / case / "trajectory.tum").read_text().count("\n") == poses + 1  # its header
        assert (out / case / "trunks.csv").exists()
    rows = (out / "c" / "associations.csv").read_text().splitlines()
    assert rows[0] == "measurement_index,trunk_id" and len(rows) == landmarks + 1
    table = capsys.readouterr().out
    assert "| a (range+bearing, file's ids) |" in table and "| n/a | n/a |" in table


def test_localize_slip_prints_a_row_for_each_slip_with_the_trigger_and_without(monkeypatch, capsys, tmp_path):
    bench = _benchmark("localize_slip")
    argv = ["localize_slip.py", "--duration-s", "70", "--slip-at-s", "5", "--slips-m", "0", "1.5"]
    monkeypatch.setattr(sys, "argv", [*argv, "--slips-deg", "10", "--narrow", "--plot", str(tmp_path / "slip.png")])
    bench.main()
    rows = [line.split("|") for line in capsys.readouterr().out.splitlines() if line.startswith("| 5 |")]
    assert [(r[2].strip(), r[3].strip()) for r in rows] == [
        (slip, trigger) for slip in ("0 m", "1.5 m", "10 deg") for trigger in ("on", "narrow", "off")
    ]
    ates = [float(r[4]) for r in rows]
    assert max(ates[:3]) < 0.1, rows  # no slip: against a 5 cm survey
    # 5 s in, the start's scheduled checks find a 1.5 m slip whatever the trigger, re-seeding
    # the filter; a 10 deg turn the filter follows by itself
    assert max(ates[3:]) < 0.5 and all(r[7].strip() != "-" for r in rows[3:6]), rows
    assert (tmp_path / "slip.png").stat().st_size > 10_000  # the nine cases' errors drawn
    monkeypatch.setattr(sys, "argv", ["localize_slip.py", "--duration-s", "70", "--slip-at-s", "5", "30"])
    with pytest.raises(SystemExit, match="a minute before its end"):
        bench.main()
    monkeypatch.setattr(sys, "argv", ["localize_slip.py", "--turns"])
    bench.main()
    assert capsys.readouterr().out.splitlines()[0].startswith("headland turn: 129.5-155.0 s")


def test_sim_draws_reads_seed_lists_and_ranges_and_refuses_a_malformed_one(tmp_path):
    bench = _benchmark("sim_draws")
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "default.mcap").write_bytes(b"")
    draws = bench.parse_draws([f"{tmp_path / 'run'}:0-2,7", f"{tmp_path / 'run'}:9"])
    assert [d.seed for d in draws] == [0, 1, 2, 7, 9]
    for bad in ("0-", "3-1", "a", ""):
        with pytest.raises(SystemExit, match="expected RUN:SEED"):
            bench.parse_draws([f"{tmp_path / 'run'}:{bad}"])
