"""Victoria Park (real: a vehicle among trees; gtsam's victoria_park.txt): slam on real data.

Case (a): range + bearing with the file's associations, the file's noise models, a tight prior
on pose 0; LandmarkSlam (iSAM2, one update per pose, then an LM polish) beside a bare gtsam
iSAM2 loop over the same factors, timed in the same run.
Case (b): bearing only with the file's associations: delayed initialisation (>= 3 sightings,
5 deg parallax), Huber kernel, weak (50 m) landmark priors, bearing sigma 0.05 rad (the file's
0.2 rad is ~4x pessimistic: the robust spread of the residuals at the optimum is 0.034 rad).
Case (c), our own data association, is not written yet (issue 4).

    python benchmarks/victoria_park.py --out DIR
writes DIR/summary.json and, per case, DIR/<case>/trajectory.tum (one row per pose, timestamp =
the pose's id in seconds) and DIR/<case>/trunks.csv.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gtsam

from slam.graph import (
    between_factor,
    landmark_from_observation,
    landmark_key,
    observation_factor,
    pose_key,
    prior_factor,
)
from slam.io import format_trunk_map_csv, write_tum
from slam.metrics import ate
from slam.smoother import SlamSettings
from slam.types import Trajectory2D, TrunkMap
from slam.victoria_park import load_victoria_park, run_landmark_slam

KNOWN_OPTIMUM = 2339.22


def run_ours(vp) -> tuple[object, float]:
    t0 = time.perf_counter()
    slam = run_landmark_slam(vp, SlamSettings(robust_kernel="none", landmark_prior_sigma_m=None))
    return slam.estimate(polish=True), time.perf_counter() - t0


def run_bearing_only(vp, sigma_rad: float = 0.05) -> tuple[object, float]:
    t0 = time.perf_counter()
    settings = SlamSettings(robust_kernel="huber", landmark_prior_sigma_m=50.0, min_sightings=3, min_parallax_deg=5.0)
    slam = run_landmark_slam(vp, settings, with_range=False, bearing_sigma_rad=sigma_rad)
    return slam.estimate(polish=True), time.perf_counter() - t0


def write_case(out: Path, est) -> None:
    out.mkdir(parents=True, exist_ok=True)
    write_tum(out / "trajectory.tum", Trajectory2D(est.pose_ids * 1_000_000_000, est.poses_xyyaw))
    (out / "trunks.csv").write_text(
        format_trunk_map_csv(TrunkMap(est.landmark_ids, est.landmarks_xy_m, est.landmark_covariances))
    )


def run_bare(vp) -> tuple[float, float]:
    """The same factors in a plain gtsam iSAM2 loop, then the same LM polish."""
    t0 = time.perf_counter()
    isam = gtsam.ISAM2(gtsam.ISAM2Params())
    graph = gtsam.NonlinearFactorGraph()
    new = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    prior = prior_factor(0, (0, 0, 0), (1e-6, 1e-6, 1e-8))
    new.add(prior)
    graph.add(prior)
    values.insert(pose_key(0), gtsam.Pose2())
    current = gtsam.Pose2()
    seen: set[int] = set()
    by_pose = vp.observations_by_pose()
    for a, b, inc, cov in zip(vp.odom_from, vp.odom_to, vp.odom_xyyaw, vp.odom_covariance, strict=True):
        f = between_factor(int(a), int(b), inc, cov)
        new.add(f)
        graph.add(f)
        pose = current.compose(f.measured())
        values.insert(pose_key(int(b)), pose)
        for k in by_pose.get(int(b), []):
            j = int(vp.obs_tree[k])
            g = observation_factor(
                int(b),
                j,
                vp.obs_bearing_rad[k],
                vp.obs_sigma_bearing_rad[k],
                vp.obs_range_m[k],
                vp.obs_sigma_range_m[k],
                "none",
                1.0,
            )
            new.add(g)
            graph.add(g)
            if j not in seen:
                seen.add(j)
                xy = landmark_from_observation(
                    (pose.x(), pose.y(), pose.theta()), vp.obs_bearing_rad[k], vp.obs_range_m[k]
                )
                values.insert(landmark_key(j), gtsam.Point2(*xy))
        isam.update(new, values)
        new = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        current = isam.calculateEstimatePose2(pose_key(int(b)))
    result = gtsam.LevenbergMarquardtOptimizer(
        graph, isam.calculateEstimate(), gtsam.LevenbergMarquardtParams()
    ).optimize()
    return float(graph.error(result)), time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("build/victoria_park"))
    args = parser.parse_args()
    vp = load_victoria_park()
    est, ours_s = run_ours(vp)
    bare_chi2, bare_s = run_bare(vp)
    est_b, b_s = run_bearing_only(vp)
    d = est.diagnostics
    rows = {
        "a": {
            "half_chi2_incremental": d.half_chi2_incremental,
            "half_chi2_final": d.half_chi2_final,
            "known_optimum": KNOWN_OPTIMUM,
            "relative_gap": abs(d.half_chi2_final - KNOWN_OPTIMUM) / KNOWN_OPTIMUM,
            "time_s": ours_s,
            "bare_gtsam_time_s": bare_s,
            "bare_gtsam_half_chi2": bare_chi2,
            "time_ratio": ours_s / bare_s,
            "n_poses": int(len(est.pose_ids)),
            "n_trees": int(len(est.landmark_ids)),
        }
    }
    traj_a = Trajectory2D(est.pose_ids * 1_000_000_000, est.poses_xyyaw)
    rms_b = ate(Trajectory2D(est_b.pose_ids * 1_000_000_000, est_b.poses_xyyaw), traj_a, align=False)
    rows["b"] = {
        "pose_rms_vs_a_m": rms_b.rmse_m,
        "pose_max_vs_a_m": rms_b.max_m,
        "time_s": b_s,
        "n_trees": int(len(est_b.landmark_ids)),
        "n_never_triangulated": est_b.diagnostics.n_pending_bearing_only,
        "half_chi2_final": est_b.diagnostics.half_chi2_final,
    }
    write_case(args.out / "a", est)
    write_case(args.out / "b", est_b)
    (args.out / "summary.json").write_text(json.dumps(rows, indent=2))
    r, rb = rows["a"], rows["b"]
    print("| case | 0.5 chi2 after iSAM2 | after LM polish | known optimum | gap | ours s | bare gtsam s | ratio |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    print(
        f"| a (range+bearing, file's ids) | {r['half_chi2_incremental']:.2f} | {r['half_chi2_final']:.2f} | {KNOWN_OPTIMUM} | "
        f"{100 * r['relative_gap']:.3f} % | {ours_s:.1f} | {bare_s:.1f} | {r['time_ratio']:.2f} |"
    )
    print()
    print("| case | pose RMS vs (a) m | max m | trees mapped | never triangulated | time s |")
    print("|---|---:|---:|---:|---:|---:|")
    print(
        f"| b (bearing only, file's ids) | {rb['pose_rms_vs_a_m']:.3f} | {rb['pose_max_vs_a_m']:.2f} | {rb['n_trees']} | "
        f"{rb['n_never_triangulated']} | {rb['time_s']:.1f} |"
    )


if __name__ == "__main__":
    main()
