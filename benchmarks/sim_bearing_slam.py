"""The SLAM back end on the simulator's truth (issue 4): bearings of the trunks visible.csv
says are seen, plus noise and 10 % false bearings, no detector, no ids (bearing only unless
--ranges-within-m), each with the trunk's apparent width given the detector's error (the
association's second cue; `--set association.width_log_sigma=null` turns it off); wheel
odometry from the run's bag, its covariance inflated as `vitrude localize` does. Scored
against truth/: ATE (SE(2)- and Sim(2)-aligned: bearings carry no scale, so the odometry's
scale error stays) and the heading error over 5 m of path (RPE: what the bearings do to the
trajectory's shape locally, whichever passes it links) beside dead reckoning's and beside the
same back end given the true ids, map recall / precision / RMSE (the trunks seen from >= 5
keyframes), association purity. With --decompose, two more solves
say where the gap to the true ids is: our ids with every sighting not of its trunk's majority
tree (and every false one) taken out (what the mistakes cost), and the true ids with each pass
over a trunk its own trunk (what linking passes, closing loops, is worth). With a prior map
(--survey-sigma-m: the true trunks, each moved by that much noise, as a survey would have them;
or --prior-map: a trunks.csv, e.g. an earlier run's, in the frame of the truth's start pose)
the run is localized against it (the known ids too, given the survey) and the unaligned ATE
is the one that counts: the map fixes the frame and the scale.

    vitrude simulate --scene default --out RUN      # once
    python benchmarks/sim_bearing_slam.py --run RUN --out DIR
    python benchmarks/sim_bearing_slam.py --run RUN --out DIR --ranges-within-m 5 --ranged-only \
        --scale-prior 0.05 --loop-closures               # near trunks ranged, loops closed after the run
    python benchmarks/sim_bearing_slam.py --run RUN --out DIR --set association.gate_probability=0.99
    python benchmarks/sim_bearing_slam.py --run RUN --out DIR --survey-sigma-m 0.05   # against a survey

(``--set``: any back-end setting, a dotted path into slam.localize.LocalizeSettings, applied to
the vineyard defaults; repeatable; what experiments change without editing the code.)

prints a table and writes DIR/summary.json, DIR/trajectory.tum, DIR/trunks.csv,
DIR/map.png (estimate aligned on the truth) and DIR/heading.png (the heading error per 5 m
of path of dead reckoning, ours and the true ids').
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np


def main() -> None:
    from slam.io import format_trunk_map_csv, read_tum, write_tum
    from slam.keyframes import dead_reckoning, sensor_pose
    from slam.localize import localize, observation_keyframes
    from slam.loop_closure import RegistrationSettings
    from slam.metrics import (
        IDENTITY,
        association_scores,
        ate,
        majority_only_ids,
        map_scores,
        per_pass_ids,
        relative_errors,
        rpe_from_errors,
        rpe_per_distance,
    )
    from slam.types import Trajectory2D
    from vitrude.bags import BagReader
    from vitrude.config import to_mapping, with_assignments
    from vitrude.pipeline import DEFAULT_ODOMETRY_COVARIANCE_SCALE, RPE_DELTA_M, localize_settings, unassociated_line
    from vitrude.plot import plot_heading_errors, plot_localization
    from vitrude.sim.simulate import read_truth_trunks_with_diameters
    from vitrude.sim.truth_bearings import (
        TruthBearingSettings,
        bearings_from_truth,
        poses_at,
        seen_in_visible_csv,
    )

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="a `vitrude simulate` output folder")
    parser.add_argument("--out", type=Path, default=Path("build/sim_bearing_slam"))
    parser.add_argument("--false-fraction", type=float, default=0.1)
    parser.add_argument("--sigma-deg", type=float, default=0.5)
    parser.add_argument("--frames", type=int, default=None, help="only the first N frames (and their odometry)")
    parser.add_argument(
        "--odometry-scale",
        type=float,
        default=DEFAULT_ODOMETRY_COVARIANCE_SCALE,
        help="odometry covariance multiplier (default: vitrude localize's)",
    )
    parser.add_argument("--max-range-m", type=float, default=12.0, help="trunks farther are not mapped")
    parser.add_argument("--ranges-within-m", type=float, default=None, help="give the near trunks a range too")
    parser.add_argument(
        "--min-width-px", type=float, default=TruthBearingSettings.min_width_px, help="nearer trunks only"
    )
    parser.add_argument(
        "--scale-prior", type=float, default=0.0, help="> 0: estimate the odometry scale (prior sigma); needs ranges"
    )
    parser.add_argument("--robust-kernel", choices=("none", "huber", "cauchy"), default="huber")
    parser.add_argument("--seed", type=int, default=0, help="the draw of bearing noise and false bearings")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a back-end setting (slam.localize.LocalizeSettings), e.g. association.gate_probability=0.99; repeatable",
    )
    parser.add_argument(
        "--ranged-only",
        action="store_true",
        help="only the trunks within --ranges-within-m are seen (false detections get a range too)",
    )
    parser.add_argument(
        "--loop-closures", action="store_true", help="close loops after the run (slam.loop_closure; ranged trunks)"
    )
    parser.add_argument(
        "--survey-sigma-m",
        type=float,
        default=None,
        help="localize against the true trunks as a survey with this sigma (m) would place them",
    )
    parser.add_argument("--survey-without-diameters", action="store_true", help="the survey has no diameters")
    parser.add_argument("--prior-map", type=Path, default=None, help="localize against this trunks.csv")
    parser.add_argument(
        "--width-narrow-fraction",
        type=float,
        default=0.0,
        help="this fraction of the true widths 2-6 times too narrow (the detector's: about 0.2)",
    )
    parser.add_argument(
        "--sensor-xy-m",
        type=float,
        nargs=2,
        default=(0.0, 0.0),
        metavar=("X", "Y"),
        help="the bearings measured from a sensor this far ahead and left of base_link (m), and localized so",
    )
    parser.add_argument(
        "--start-offset",
        type=float,
        nargs=3,
        default=(0.0, 0.0, 0.0),
        metavar=("DX_M", "DY_M", "DYAW_DEG"),
        help="the start given to the back end this far from the true one (map frame; see prior_map.start_sigma_m)",
    )
    parser.add_argument(
        "--decompose",
        action="store_true",
        help="also solve with our ids minus their mistakes, and with the true ids one trunk per pass",
    )
    args = parser.parse_args()
    settings = with_assignments(
        localize_settings(
            args.odometry_scale, args.max_range_m, args.scale_prior, args.robust_kernel, args.loop_closures
        ),
        args.set,
    )
    bag = next(args.run.glob("*.mcap"))
    truth_dir = args.run / "truth"
    with BagReader(bag) as reader:
        odometry = list(reader.odometry())
    truth = read_tum(truth_dir / "trajectory.tum")
    trunk_ids, trunk_xy, trunk_diameters = read_truth_trunks_with_diameters(truth_dir)
    visible = np.genfromtxt(truth_dir / "visible.csv", delimiter=",", names=True, usecols=(0,))
    frame_stamps = np.unique(np.atleast_1d(visible["stamp_ns"]).astype(np.int64))
    if args.frames is not None:
        frame_stamps = frame_stamps[: args.frames]
        odometry = [o for o in odometry if o.stamp_ns <= frame_stamps[-1]]
        truth = Trajectory2D(
            truth.stamps_ns[truth.stamps_ns <= frame_stamps[-1]], truth.poses_xyyaw[truth.stamps_ns <= frame_stamps[-1]]
        )
    bs = TruthBearingSettings(
        sigma_deg=args.sigma_deg,
        false_fraction=args.false_fraction,
        min_width_px=args.min_width_px,
        range_within_m=args.ranges_within_m,
        seed=args.seed,
        ranged_only=args.ranged_only,
        width_narrow_fraction=args.width_narrow_fraction,
    )
    seen = seen_in_visible_csv(truth_dir, frame_stamps, bs)
    true_at_frames = poses_at(truth, frame_stamps)
    sensor_xy_m = (float(args.sensor_xy_m[0]), float(args.sensor_xy_m[1]))
    sensor_at_frames = np.array([sensor_pose(p, sensor_xy_m) for p in true_at_frames])
    observations, obs_truth = bearings_from_truth(
        frame_stamps, sensor_at_frames, seen, trunk_ids, trunk_xy, bs, trunk_diameters
    )

    prior = prior_map(args, trunk_ids, trunk_xy, trunk_diameters)
    dx, dy, dyaw_deg = args.start_offset
    start = tuple(true_at_frames[0] + [dx, dy, math.radians(dyaw_deg)])
    result = localize(odometry, observations, settings, start, prior_map=prior, sensor_xy_m=sensor_xy_m)
    # the true ids are the survey's ids (an earlier run's map has its own)
    oracle_prior = prior if args.survey_sigma_m is not None else None
    oracle = localize(
        odometry, observations, settings, start, known_ids=obs_truth, prior_map=oracle_prior, sensor_xy_m=sensor_xy_m
    )
    est_unaligned = ate(result.trajectory, truth, align=False)
    oracle_unaligned = ate(oracle.trajectory, truth, align=False)
    est_ate = ate(result.trajectory, truth, align=True)
    est_sim = ate(result.trajectory, truth, align=True, with_scale=True)
    oracle_ate = ate(oracle.trajectory, truth, align=True)
    oracle_sim = ate(oracle.trajectory, truth, align=True, with_scale=True)
    real = obs_truth >= 0
    purity = association_scores(result.trunk_ids[real], obs_truth[real])
    dead = dead_reckoning(odometry)
    dead_ate = ate(dead, truth, align=True)
    dead_sim = ate(dead, truth, align=True, with_scale=True)
    # the local shape: how far the heading turns wrong over RPE_DELTA_M of path (ATE is decided
    # by the passes the estimate links; this by what the bearings hold locally)
    # (segment starts m, per-segment errors) once per trajectory: the table's RMSE and heading.png
    segments = {
        name: relative_errors(t, truth, RPE_DELTA_M)
        for name, t in (
            ("dead reckoning", dead),
            ("own association", result.trajectory),
            ("known ids", oracle.trajectory),
        )
    }
    dead_rpe, est_rpe, oracle_rpe = (rpe_from_errors(err, RPE_DELTA_M) for _start, err in segments.values())
    # the trunks a map should have: seen from >= 5 keyframes
    kf = set(result.keyframes.stamps_ns.tolist())
    counts: dict[int, int] = {}
    for ob, t in zip(observations, obs_truth, strict=True):
        if t >= 0 and ob.stamp_ns in kf:
            counts[int(t)] = counts.get(int(t), 0) + 1
    required = np.array(sorted(t for t, c in counts.items() if c >= 5), np.int64)
    index = {int(t): k for k, t in enumerate(trunk_ids)}
    required_xy = trunk_xy[[index[int(t)] for t in required]] if len(required) else np.zeros((0, 2))
    scores = map_scores(result.trunk_map, required_xy, radius_m=0.3, alignment=est_sim.alignment)
    oracle_scores = map_scores(oracle.trunk_map, required_xy, radius_m=0.3, alignment=oracle_sim.alignment)
    false_associated = float(np.mean(result.trunk_ids[~real] >= 0)) if np.any(~real) else 0.0
    summary = {
        "bag": str(bag),
        "frames": len(frame_stamps),
        "observations": len(observations),
        "false_observations": int(np.sum(~real)),
        "sigma_deg": args.sigma_deg,
        "seed": args.seed,
        "ranges_within_m": args.ranges_within_m,
        "odometry_covariance_scale": args.odometry_scale,
        "odometry_scale_prior": args.scale_prior,
        "robust_kernel": args.robust_kernel,
        "ranged_only": args.ranged_only,
        "loop_closures": args.loop_closures,
        "settings_set": args.set,
        "settings": to_mapping(settings),
        "odometry_scale_estimated": result.diagnostics["odometry_scale"],
        "known_ids_odometry_scale_estimated": oracle.diagnostics["odometry_scale"],
        "survey_sigma_m": args.survey_sigma_m,
        "prior_map": None if args.prior_map is None else str(args.prior_map),
        "ate_unaligned_rmse_m": est_unaligned.rmse_m,
        "known_ids_ate_unaligned_rmse_m": oracle_unaligned.rmse_m,
        "ate_rmse_m": est_ate.rmse_m,
        "ate_max_m": est_ate.max_m,
        "ate_sim2_rmse_m": est_sim.rmse_m,
        "dead_reckoning_ate_rmse_m": dead_ate.rmse_m,
        "dead_reckoning_ate_max_m": dead_ate.max_m,
        "dead_reckoning_ate_sim2_rmse_m": dead_sim.rmse_m,
        "rpe_delta_m": RPE_DELTA_M,
        "rpe_rot_deg": est_rpe.rot_rmse_deg,
        "rpe_trans_pct": est_rpe.trans_rmse_pct,
        "known_ids_rpe_rot_deg": oracle_rpe.rot_rmse_deg,
        "dead_reckoning_rpe_rot_deg": dead_rpe.rot_rmse_deg,
        "known_ids_ate_rmse_m": oracle_ate.rmse_m,
        "known_ids_ate_sim2_rmse_m": oracle_sim.rmse_m,
        "known_ids_map_recall": oracle_scores.recall,
        "known_ids_map_rmse_m": oracle_scores.rmse_m,
        "association_purity": purity.purity,
        "trunks_recovered": purity.recovered,
        "trunks_with_3_or_more": purity.eligible,
        "map_required_trunks": len(required),
        "map_trunks": len(result.trunk_map),
        "map_recall": scores.recall,
        "map_precision": scores.precision,
        "map_rmse_m": scores.rmse_m,
        "map_nees": scores.nees,
        "false_observations_associated": false_associated,
        "diagnostics": result.diagnostics,
    }
    references = []
    if args.decompose:
        keyframe = observation_keyframes(result, np.array([o.stamp_ns for o in observations], np.int64))
        pass_gap = RegistrationSettings().pass_gap_keyframes  # the loop closure's passes
        for key, label, ids in (
            (
                "own_ids_mistakes_removed",
                "own association, its mistakes removed",
                majority_only_ids(result.trunk_ids, obs_truth),
            ),
            (
                "known_ids_one_trunk_per_pass",
                "known ids, one trunk per pass (no pass linked)",
                per_pass_ids(obs_truth, keyframe, pass_gap),
            ),
        ):
            ref = localize(
                odometry, observations, settings, start, known_ids=ids, prior_map=oracle_prior, sensor_xy_m=sensor_xy_m
            )
            ref_ate = ate(ref.trajectory, truth, align=True)
            ref_sim = ate(ref.trajectory, truth, align=True, with_scale=True)
            summary[f"{key}_ate_rmse_m"] = ref_ate.rmse_m
            summary[f"{key}_ate_sim2_rmse_m"] = ref_sim.rmse_m
            summary[f"{key}_trunks"] = len(ref.trunk_map)
            summary[f"{key}_rpe_rot_deg"] = rpe_per_distance(ref.trajectory, truth, RPE_DELTA_M).rot_rmse_deg
            references.append(
                (
                    label,
                    ref_ate.rmse_m,
                    ref_sim.rmse_m,
                    summary[f"{key}_rpe_rot_deg"],
                    len(ref.trunk_map),
                    ref.diagnostics["total_s"],
                )
            )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    write_tum(args.out / "trajectory.tum", result.trajectory)
    (args.out / "trunks.csv").write_text(format_trunk_map_csv(result.trunk_map))
    kind = "range + bearing" if args.ranges_within_m else "bearing-only"
    title = f"{kind} SLAM on the simulator's truth (Sim(2)-aligned)"
    shown = est_sim.alignment
    if prior is not None:  # in the map's frame, the truth's: not aligned
        title = f"{kind}, against a prior map, on the simulator's truth: ATE {est_unaligned.rmse_m:.2f} m unaligned"
        shown = IDENTITY
    plot_localization(
        args.out / "map.png",
        shown.apply_xy(result.trajectory.poses_xyyaw[:, :2]),
        shown.apply_xy(result.trunk_map.positions_xy_m),
        dead_sim.alignment.apply_xy(dead.poses_xyyaw[:, :2]),
        title,
        truth.poses_xyyaw[:, :2],
        trunk_xy,
        required_xy,
        estimate_aligned=prior is None,
    )
    curves = {name: (start_m, np.degrees(err[:, 2])) for name, (start_m, err) in segments.items()}
    plot_heading_errors(
        args.out / "heading.png",
        curves,
        f"heading error over {RPE_DELTA_M:g} m of path (bearing-only SLAM on the simulator's truth)",
        turning_stretches_m(truth),
    )
    print(
        f"{bag.name}: {len(frame_stamps)} frames, {len(observations)} bearings ({int(np.sum(~real))} false), "
        f"{len(required)} trunks seen from >= 5 keyframes, odometry covariance x{args.odometry_scale:g}"
    )
    print()
    if prior is not None:
        print(
            f"prior map: {len(prior)} trunks ({args.prior_map or f'the truth, {args.survey_sigma_m:g} m noise'}); "
            f"ATE without alignment: own association {est_unaligned.rmse_m:.3f} m, "
            f"known ids {oracle_unaligned.rmse_m:.3f} m, dead reckoning {ate(dead, truth, align=False).rmse_m:.3f} m"
        )
    print(
        f"| estimate | ATE SE(2) m | ATE Sim(2) m | heading error over {RPE_DELTA_M:g} m, deg | "
        "map recall (0.3 m, Sim(2)) | precision | map RMSE m | purity | time s |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    print(f"| dead reckoning | {dead_ate.rmse_m:.3f} | {dead_sim.rmse_m:.3f} | {dead_rpe.rot_rmse_deg:.3f} | | | | | |")
    print(
        f"| known ids (no association) | {oracle_ate.rmse_m:.3f} | {oracle_sim.rmse_m:.3f} | "
        f"{oracle_rpe.rot_rmse_deg:.3f} | "
        f"{100 * oracle_scores.recall:.1f} % | {100 * oracle_scores.precision:.1f} % | {oracle_scores.rmse_m:.3f} | | "
        f"{oracle.diagnostics['total_s']:.1f} |"
    )
    print(
        f"| own association | {est_ate.rmse_m:.3f} | {est_sim.rmse_m:.3f} | {est_rpe.rot_rmse_deg:.3f} | "
        f"{100 * scores.recall:.1f} % | "
        f"{100 * scores.precision:.1f} % | {scores.rmse_m:.3f} | {100 * purity.purity:.1f} % | "
        f"{result.diagnostics['total_s']:.1f} |"
    )
    for label, ref_se2, ref_sim2, ref_rot, n_trunks, seconds in references:
        print(
            f"| {label} ({n_trunks} trunks) | {ref_se2:.3f} | {ref_sim2:.3f} | {ref_rot:.3f} | | | | | {seconds:.1f} |"
        )
    print(f"\nown association, {unassociated_line(result.diagnostics)}")


def prior_map(args, trunk_ids, trunk_xy, trunk_diameters):
    """The prior map the arguments ask for (None: none): the true trunks moved by
    ``--survey-sigma-m`` of noise (declared with that sigma, at least 1 cm; the true diameters
    unless --survey-without-diameters), or ``--prior-map``."""
    from slam.io import read_trunk_map_csv

    if args.survey_sigma_m is not None and args.prior_map is not None:
        raise SystemExit("give --survey-sigma-m or --prior-map, not both")
    if args.prior_map is not None:
        return read_trunk_map_csv(args.prior_map)
    if args.survey_sigma_m is None:
        return None
    diameters = np.full(len(trunk_ids), np.nan) if args.survey_without_diameters else trunk_diameters
    return survey_map(trunk_ids, trunk_xy, diameters, args.survey_sigma_m, args.seed)


def survey_map(trunk_ids, trunk_xy, trunk_diameters, sigma_m: float, seed: int = 0):
    """The true trunks as a survey with ``sigma_m`` of noise would state them (noise drawn from
    seed 1000 + ``seed``; declared with that sigma, at least 1 cm), with ``trunk_diameters``."""
    from slam.types import TrunkMap

    rng = np.random.default_rng(1000 + seed)
    xy = trunk_xy + rng.normal(0.0, sigma_m, trunk_xy.shape)
    sigma = max(sigma_m, 0.01)
    return TrunkMap(trunk_ids, xy, np.tile(np.eye(2) * sigma**2, (len(trunk_ids), 1, 1)), diameters_m=trunk_diameters)


def turning_stretches_m(truth, window_m: float = 5.0, min_deg: float = 45.0) -> list[tuple[float, float]]:
    """(start, end) along the true path, m, where its heading turns more than ``min_deg`` within
    ``window_m`` of path (the headland turns)."""
    from slam.metrics import path_m as travelled_m

    yaw = np.unwrap(truth.poses_xyyaw[:, 2])
    path_m = travelled_m(truth.poses_xyyaw[:, :2])
    ahead = np.interp(path_m + window_m, path_m, yaw)
    turning = np.abs(ahead - yaw) > np.radians(min_deg)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], turning.astype(np.int8), [0]])))
    return [
        (float(path_m[a]), float(path_m[min(b, len(path_m) - 1)] + window_m))
        for a, b in zip(edges[::2], edges[1::2], strict=True)
    ]


if __name__ == "__main__":
    from vitrude.errors import VitrudeError

    try:
        main()
    except VitrudeError as err:
        raise SystemExit(f"sim_bearing_slam.py: {err}") from None
