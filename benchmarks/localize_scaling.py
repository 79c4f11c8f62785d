"""How the back end's time and memory grow with the run's length: `slam.localize` on runs of a
long vineyard cut to several durations, against a survey and without a map.

    python benchmarks/localize_scaling.py [--durations 300 600 1200 2400] [--modes survey none]

The vineyard: the default scene widened to 6 terraces of 100 m rows, the route up and down
their alleys (about 110 m an alley with its turn), planned without rendering: the wheel
odometry is the simulator's (as its bag would hold it), the bearings those of the trunks and
masts within 8 m and the camera's field of view from the camera's true pose (no occlusion), with
the simulator check's noise: 0.5 deg, 10 % false bearings, the detector's width error
(`vitrude.sim.truth_bearings`). `survey`: against the true trunks moved by 5 cm of noise (the
particle filter beside the graph, as `vitrude localize --prior-map`); `none`: no map. The
vineyard defaults of `vitrude localize` otherwise. Each case runs in its own process, so that
its peak resident memory is its own. Prints, per case, the path, keyframes, observations,
wall time, time per keyframe, peak memory and the ATE (unaligned against the survey, SE(2)-
aligned without a map) beside dead reckoning's.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import resource
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ALLEYS = (0, 1, 2, 3, 4, 5, 4, 3, 2, 1, 0, 1, 2, 3, 4, 5, 4, 3, 2, 1, 0)
SURVEY_SIGMA_M = 0.05


def long_scene(duration_s: float):
    """The long vineyard's scene, its route cut at ``duration_s``."""
    from vitrude.sim.scene import load_scene

    return load_scene(
        "default",
        {
            "world": {"n_terraces": 6, "row_length_m": 100.0},
            "route": {"alleys": list(ALLEYS)},
            "duration_s": float(duration_s),
        },
    )


@dataclass(frozen=True)
class LongRun:
    """The long vineyard's run cut at a duration, as ``localize`` takes it: the odometry
    records, the truth bearings, the 5 cm survey of its trunks, the true trajectory, the true
    pose at the first frame, the camera's mount (m, base frame) and the stamp (ns) the run's
    time counts from."""

    odometry: list
    observations: list
    survey: object
    truth: object
    start_xyyaw: tuple[float, float, float]
    mount_xy_m: tuple[float, float]
    start_ns: int


def long_run(duration_s: float, odometry_poses=None) -> LongRun:
    """The run of ``duration_s`` (planned, not rendered); ``odometry_poses(start_ns, stamps_ns,
    poses)`` may change the wheel odometry's (N, 3) poses before they become records."""
    from sim_bearing_slam import survey_map

    from slam.keyframes import sensor_pose
    from slam.types import Odometry, Pose2D
    from vitrude.sim.simulate import plan_simulation
    from vitrude.sim.truth_bearings import TruthBearingSettings, bearings_from_truth, seen_by_geometry

    sim = plan_simulation(long_scene(duration_s))
    stream = sim.odometry
    poses = stream.poses_xyyaw
    if odometry_poses is not None:
        poses = odometry_poses(int(sim.start_ns), stream.stamps_ns, poses)
    odometry = [
        Odometry(int(s), Pose2D(*(float(v) for v in p)), c)
        for s, p, c in zip(stream.stamps_ns, poses, stream.covariances, strict=True)
    ]
    plants = sim.world.plants
    keep = ~plants.is_stake
    ids, xy, diameters = plants.ids[keep], plants.xyz_m[keep, :2], plants.diameter_m[keep]
    frames = sim.frame_stamps_ns
    true_at_frames = sim.route.pose_at((frames - sim.start_ns) / 1e9)
    mount = tuple(float(v) for v in sim.scene.camera.mount.translation_base_m[:2])
    sensor_at_frames = np.array([sensor_pose(p, mount) for p in true_at_frames])
    seen = seen_by_geometry(sensor_at_frames, ids, xy)
    observations, _truth = bearings_from_truth(
        frames, sensor_at_frames, seen, ids, xy, TruthBearingSettings(), diameters
    )
    return LongRun(
        odometry,
        observations,
        survey_map(ids, xy, diameters, SURVEY_SIGMA_M),
        sim.truth,  # a property that computes the poses: once
        tuple(float(v) for v in true_at_frames[0]),
        (mount[0], mount[1]),
        int(sim.start_ns),
    )


def one_case(duration_s: float, mode: str) -> dict:
    """Localize the run of ``duration_s`` (``mode`` 'survey' or 'none'): the table's numbers."""
    from slam.keyframes import dead_reckoning
    from slam.localize import localize
    from slam.metrics import ate, path_m
    from vitrude.pipeline import localize_settings

    run = long_run(duration_s)
    odometry, observations, truth, mount = run.odometry, run.observations, run.truth, run.mount_xy_m
    prior = run.survey if mode == "survey" else None
    t0 = time.perf_counter()
    result = localize(odometry, observations, localize_settings(), run.start_xyyaw, prior_map=prior, sensor_xy_m=mount)
    wall_s = time.perf_counter() - t0
    travelled_m = float(path_m(truth.poses_xyyaw[:, :2])[-1])
    return {
        "duration_s": duration_s,
        "mode": mode,
        "path_m": travelled_m,
        "keyframes": int(result.diagnostics["keyframes"]),
        "observations": len(observations),
        "wall_s": wall_s,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "ate_m": ate(result.trajectory, truth, align=mode != "survey").rmse_m,
        "dead_reckoning_ate_m": ate(dead_reckoning(odometry), truth, align=True).rmse_m,
        # the estimate's fingerprint: two versions of the code that should agree can be compared
        "trajectory_sha1": hashlib.sha1(result.trajectory.poses_xyyaw.tobytes()).hexdigest()[:16],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--durations", type=float, nargs="+", default=[300.0, 600.0, 1200.0, 2400.0])
    parser.add_argument("--modes", nargs="+", choices=("survey", "none"), default=["survey", "none"])
    parser.add_argument("--one", nargs=2, metavar=("DURATION_S", "MODE"), help=argparse.SUPPRESS)
    parser.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one_case(float(args.one[0]), args.one[1])))
        return
    rows = []
    for mode in args.modes:
        for duration in args.durations:
            child = subprocess.run(
                [sys.executable, __file__, "--one", str(duration), mode], capture_output=True, text=True, check=False
            )
            if child.returncode != 0:
                raise SystemExit(f"localize_scaling: the {duration:g} s {mode} case failed:\n{child.stderr}")
            rows.append(json.loads(child.stdout.strip().splitlines()[-1]))
            print(f"  {mode} {duration:g} s done in {rows[-1]['wall_s']:.0f} s", file=sys.stderr)
    print(
        "| map | run s | path m | keyframes | observations | wall s | ms per keyframe | peak memory MB "
        "| ATE m | dead reckoning ATE SE(2) m |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['mode']} | {r['duration_s']:.0f} | {r['path_m']:.0f} | {r['keyframes']} | {r['observations']} | "
            f"{r['wall_s']:.1f} | {1000 * r['wall_s'] / max(r['keyframes'], 1):.1f} | {r['peak_rss_mb']:.0f} | "
            f"{r['ate_m']:.3f} | {r['dead_reckoning_ate_m']:.3f} |"
        )
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
