"""Victoria Park (real: a vehicle among trees; gtsam's victoria_park.txt): slam on real data.

Case (a): range + bearing with the file's associations, the file's noise models, a tight prior
on pose 0; LandmarkSlam (iSAM2, one update per pose, then an LM polish) beside a bare gtsam
iSAM2 loop over the same factors, timed in the same run.
Case (b): bearing only with the file's associations: delayed initialisation (>= 3 sightings,
5 deg parallax), Huber kernel, weak (50 m) landmark priors, bearing sigma 0.05 rad (the file's
0.2 rad is ~4x pessimistic: the robust spread of the residuals at the optimum is 0.034 rad).
Case (c): range + bearing with the tree ids removed: slam.association's front end (continuity
gates from the sensor's noise, re-observations and loop closures gated with iSAM2's joint
marginals, Hungarian assignment, tentative tracks of >= 3 sightings) decides the associations
online, with the noise it assumes (slam.victoria_park.FrontEndNoise: sightings 0.07 rad /
0.3 m, odometry covariance x9); the map and trajectory written are then solved as in (a) with
the file's noise models and our associations, so that (c) and (a) differ by the associations
only. Then the trunks that are two are split (slam.map_refinement: a trunk whose passes form
two groups further apart than one tree's passes scatter) and the map re-solved: case (c) is
that refined map; the online one is printed beside it. Scored against the file's ids (purity,
trees recovered) and (a)'s poses. Beside them, the purity geometry allows: every sighting given
to the tree it fits best in (a)'s own map from (a)'s poses (slam.victoria_park.nearest_tree_ids),
the most favourable map and poses there are; where the file's ids disagree with that, no
association from the sightings' geometry can agree with them.

    python benchmarks/victoria_park.py --out DIR [--data FILE]
writes DIR/summary.json and, per case, DIR/<case>/trajectory.tum (one row per pose, timestamp =
the pose's id in seconds) and DIR/<case>/trunks.csv; DIR/c/associations.csv has one row per
LANDMARK line of the file: measurement_index, trunk_id (empty: rejected or never a trunk).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import gtsam

from slam.errors import SlamError
from slam.graph import (
    between_factor,
    landmark_from_observation,
    landmark_key,
    observation_factor,
    pose_key,
    prior_factor,
)
from slam.io import atomic_write_text, format_associations_csv, format_trunk_map_csv, write_tum
from slam.map_refinement import split_merged_trunks
from slam.metrics import association_scores, ate
from slam.smoother import SlamSettings
from slam.types import Trajectory2D, TrunkMap
from slam.victoria_park import (
    association_ids,
    file_slam_settings,
    load_victoria_park,
    nearest_tree_ids,
    run_associating_slam,
    run_landmark_slam,
    sighting_points,
)

KNOWN_OPTIMUM = 2339.22


def run_ours(vp) -> tuple[object, float]:
    t0 = time.perf_counter()
    slam = run_landmark_slam(vp, file_slam_settings())  # Gauss-Newton steps, as the bare loop
    return slam.estimate(polish=True), time.perf_counter() - t0


def run_bearing_only(vp, sigma_rad: float = 0.05) -> tuple[object, float]:
    t0 = time.perf_counter()
    # Gauss-Newton steps: dogleg gave 0.775 m instead of 0.764 m in 4x the time (235 s)
    settings = SlamSettings(
        robust_kernel="huber",
        landmark_prior_sigma_m=50.0,
        min_sightings=3,
        min_parallax_deg=5.0,
        isam2_optimizer="gauss-newton",
    )
    slam = run_landmark_slam(vp, settings, with_range=False, bearing_sigma_rad=sigma_rad)
    return slam.estimate(polish=True), time.perf_counter() - t0


def run_own_association(vp) -> tuple[object, object, float, float]:
    """Case (c) online: (front end, final estimate, front-end seconds, re-solve seconds)."""
    t0 = time.perf_counter()
    front = run_associating_slam(vp)
    front_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    ids = association_ids(front.associations, len(vp.obs_tree))
    slam = run_landmark_slam(vp, file_slam_settings(), tree_ids=ids)
    return front, slam.estimate(polish=True), front_s, time.perf_counter() - t1


def split_and_resolve(vp, ids, est) -> tuple[object, object, float]:
    """Case (c) refined: the trunks that are two split (slam.map_refinement, on the sightings'
    points from ``est``), re-solved: (SplitResult, estimate, seconds)."""
    t0 = time.perf_counter()
    split = split_merged_trunks(ids, vp.obs_pose, sighting_points(vp, est.pose_ids, est.poses_xyyaw))
    slam = run_landmark_slam(vp, file_slam_settings(), tree_ids=split.trunk_ids)
    return split, slam.estimate(polish=True), time.perf_counter() - t0


def near_duplicate_trees(est_a, radius_m: float = 1.05) -> dict[int, int]:
    """File trees closer than ``radius_m`` to another in (a)'s map: tree -> the lowest id of its group."""
    xy, ids = est_a.landmarks_xy_m, est_a.landmark_ids
    group = {int(i): int(i) for i in ids}
    for a in range(len(ids)):
        for b in range(a + 1, len(ids)):
            if math.dist(xy[a], xy[b]) < radius_m:
                lo = min(group[int(ids[a])], group[int(ids[b])])
                group[int(ids[a])] = group[int(ids[b])] = lo
    return group


def trajectory_of(est) -> Trajectory2D:
    """An estimate's poses as a trajectory, stamped with the file's pose id in seconds."""
    return Trajectory2D(est.pose_ids * 1_000_000_000, est.poses_xyyaw)


def write_associations(path: Path, ids) -> None:
    atomic_write_text(path, format_associations_csv(ids))


def write_case(out: Path, est) -> None:
    out.mkdir(parents=True, exist_ok=True)
    write_tum(out / "trajectory.tum", trajectory_of(est))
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
    parser.add_argument(
        "--data",
        type=Path,
        default=None,
        help="a file in victoria_park.txt's format (default: the gtsam wheel's; the known optimum is that file's)",
    )
    args = parser.parse_args()
    try:
        vp = load_victoria_park(args.data)
    except SlamError as err:
        raise SystemExit(f"victoria_park.py: {err}") from None
    optimum = KNOWN_OPTIMUM if args.data is None else None
    est, ours_s = run_ours(vp)
    bare_chi2, bare_s = run_bare(vp)
    est_b, b_s = run_bearing_only(vp)
    d = est.diagnostics
    rows = {
        "a": {
            "half_chi2_incremental": d.half_chi2_incremental,
            "half_chi2_final": d.half_chi2_final,
            "known_optimum": optimum,
            "relative_gap": None if optimum is None else abs(d.half_chi2_final - optimum) / optimum,
            "time_s": ours_s,
            "bare_gtsam_time_s": bare_s,
            "bare_gtsam_half_chi2": bare_chi2,
            "time_ratio": ours_s / bare_s,
            "n_poses": int(len(est.pose_ids)),
            "n_trees": int(len(est.landmark_ids)),
        }
    }
    traj_a = trajectory_of(est)
    rms_b = ate(trajectory_of(est_b), traj_a, align=False)
    rows["b"] = {
        "pose_rms_vs_a_m": rms_b.rmse_m,
        "pose_max_vs_a_m": rms_b.max_m,
        "time_s": b_s,
        "n_trees": int(len(est_b.landmark_ids)),
        "n_never_triangulated": est_b.diagnostics.n_pending_bearing_only,
        "half_chi2_final": est_b.diagnostics.half_chi2_final,
    }
    front, est_online, front_s, resolve_s = run_own_association(vp)
    ids_online = association_ids(front.associations, len(vp.obs_tree))
    split, est_c, split_s = split_and_resolve(vp, ids_online, est_online)
    ids_c = split.trunk_ids
    groups = near_duplicate_trees(est)
    merged_truth = [groups.get(int(t), int(t)) for t in vp.obs_tree]
    fd = front.diagnostics
    bound = nearest_tree_ids(vp, est.pose_ids, est.poses_xyyaw, est.landmark_ids, est.landmarks_xy_m)
    bound_scores = association_scores(bound, vp.obs_tree)
    rows["c_bound"] = {
        "what": "each sighting to the tree it fits best in (a)'s map from (a)'s poses (per pose, one to one)",
        "purity": bound_scores.purity,
        "agreement_with_file": float((bound == vp.obs_tree).mean()),
        "trees_recovered": bound_scores.recovered,
        "trees_with_3_or_more": bound_scores.eligible,
    }
    for key, ids, est_x in (("c_online", ids_online, est_online), ("c", ids_c, est_c)):
        scores = association_scores(ids, vp.obs_tree)
        rms = ate(trajectory_of(est_x), traj_a, align=False)
        rows[key] = {
            "purity": scores.purity,
            "purity_near_duplicate_trees_as_one": association_scores(ids, merged_truth).purity,
            "trees_with_3_or_more": scores.eligible,
            "trees_recovered": scores.recovered,
            "recovered_fraction": scores.recovered_fraction,
            "n_trunks": scores.n_trunks,
            "sightings": scores.detections,
            "sightings_associated": scores.associated,
            "pose_rms_vs_a_m": rms.rmse_m,
            "pose_max_vs_a_m": rms.max_m,
        }
    rows["c_online"].update(
        {
            "near_duplicate_tree_groups": sorted(
                {v for k, v in groups.items() if sum(1 for w in groups.values() if w == v) > 1}
            ),
            "front_end_time_s": front_s,
            "re_solve_time_s": resolve_s,
            "front_end": {k: dict(v) if isinstance(v, dict) else int(v) for k, v in vars(fd).items()},
        }
    )
    rows["c"].update(
        {
            "split_pass_sigma_m": split.pass_sigma_m,
            "splits": [{"trunk": t, "new": n, "z": z, "separation_m": d} for t, n, z, d in split.splits],
            "split_and_re_solve_time_s": split_s,
        }
    )
    write_case(args.out / "a", est)
    write_case(args.out / "b", est_b)
    write_case(args.out / "c", est_c)
    write_associations(args.out / "c" / "associations.csv", ids_c)
    (args.out / "summary.json").write_text(json.dumps(rows, indent=2))
    r, rb = rows["a"], rows["b"]
    gap = "n/a" if r["relative_gap"] is None else f"{100 * r['relative_gap']:.3f} %"
    print("| case | 0.5 chi2 after iSAM2 | after LM polish | known optimum | gap | ours s | bare gtsam s | ratio |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    print(
        f"| a (range+bearing, file's ids) | {r['half_chi2_incremental']:.2f} | {r['half_chi2_final']:.2f} | {optimum or 'n/a'} | "
        f"{gap} | {ours_s:.1f} | {bare_s:.1f} | {r['time_ratio']:.2f} |"
    )
    print()
    print("| case | pose RMS vs (a) m | max m | trees mapped | never triangulated | time s |")
    print("|---|---:|---:|---:|---:|---:|")
    print(
        f"| b (bearing only, file's ids) | {rb['pose_rms_vs_a_m']:.3f} | {rb['pose_max_vs_a_m']:.2f} | {rb['n_trees']} | "
        f"{rb['n_never_triangulated']} | {rb['time_s']:.1f} |"
    )
    print()
    print(
        "| case | purity | purity (trees < 1.05 m apart as one) | trees recovered (>= 3 sightings) | trunks | "
        "pose RMS vs (a) m | max m | s |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for key, label, seconds in (
        ("c_online", "c online (own associations)", front_s + resolve_s),
        ("c", f"c, {len(split.splits)} merged trunks split", split_s),
    ):
        rc = rows[key]
        print(
            f"| {label} | {100 * rc['purity']:.2f} % | {100 * rc['purity_near_duplicate_trees_as_one']:.2f} % | "
            f"{rc['trees_recovered']}/{rc['trees_with_3_or_more']} ({100 * rc['recovered_fraction']:.1f} %) | "
            f"{rc['n_trunks']} | {rc['pose_rms_vs_a_m']:.3f} | {rc['pose_max_vs_a_m']:.2f} | {seconds:.1f} |"
        )
    rb = rows["c_bound"]
    print(
        f"| bound: (a)'s map and poses, each sighting to its best-fitting tree | {100 * rb['purity']:.2f} % | | "
        f"{rb['trees_recovered']}/{rb['trees_with_3_or_more']} | {len(est.landmark_ids)} | (a)'s | (a)'s | |"
    )


if __name__ == "__main__":
    main()
