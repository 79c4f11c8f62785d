"""`vitrude localize` over several draws: how far one number can be trusted.

    vitrude detect RUN/default.mcap --model MODEL --out DET
    python benchmarks/localize_draws.py --run RUN --detections DET/detections.csv [--draws 5]

The back end with its own association is chaotic (a handful of association decisions flips the
error by half a metre, docs/benchmarks.md): this runs the same localization with the odometry
covariance scaled by 1 +- 0.001 k (k = 0, 1, -1, 2, -2, ...), which moves nothing a user could
see, and prints each draw's ATE (SE(2) aligned) beside dead reckoning's, then the median, the
spread and how many draws beat dead reckoning. Each draw is `vitrude localize` itself
(`vitrude.pipeline.localize_to_folder`, its results folder in DIR/draw_K); the options are its.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path


def draw_scales(n: int, step: float = 0.001) -> list[float]:
    """1, 1 + step, 1 - step, 1 + 2 step, ... (n of them)."""
    out = [1.0]
    k = 1
    while len(out) < n:
        out.append(1.0 + k * step)
        if len(out) < n:
            out.append(1.0 - k * step)
        k += 1
    return out


def main() -> None:
    from vitrude.pipeline import DEFAULT_ODOMETRY_COVARIANCE_SCALE, localize_to_folder

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="a `vitrude simulate` folder (bag + truth/)")
    parser.add_argument("--detections", type=Path, required=True)
    parser.add_argument("--out", type=Path, default=Path("build/localize_draws"), help="DIR/draw_K per draw")
    parser.add_argument("--draws", type=int, default=3)
    parser.add_argument("--ranges-within-m", type=float, default=None)
    parser.add_argument(
        "--odometry-scale", type=float, default=DEFAULT_ODOMETRY_COVARIANCE_SCALE, help="odometry covariance multiplier"
    )
    parser.add_argument("--max-range-m", type=float, default=8.0)
    parser.add_argument("--robust-kernel", choices=("none", "huber", "cauchy"), default="huber")
    parser.add_argument("--loop-closures", action="store_true", help="re-observe trunks mapped earlier")
    args = parser.parse_args()
    bag = next(args.run.glob("*.mcap"))
    print("| draw | odometry covariance x | ATE SE(2) m | ATE Sim(2) m | associated | s |")
    print("|---:|---:|---:|---:|---:|---:|")
    errors, dead = [], float("nan")
    for k, factor in enumerate(draw_scales(args.draws)):
        t0 = time.perf_counter()
        summary = localize_to_folder(  # exactly `vitrude localize BAG --detections CSV --truth ...`
            bag,
            args.out / f"draw_{k}",
            args.detections,
            args.run / "truth",
            args.ranges_within_m,
            args.odometry_scale * factor,
            args.max_range_m,
            None,
            args.robust_kernel,
            args.loop_closures,
        )
        seconds = time.perf_counter() - t0
        scores = summary["truth"]
        dead = scores["dead_reckoning_ate_rmse_m"]
        errors.append(scores["ate_rmse_m"])
        print(
            f"| {k} | {args.odometry_scale * factor:.4f} | {scores['ate_rmse_m']:.3f} | "
            f"{scores['ate_sim2_rmse_m']:.3f} | {summary['bearings_associated']} | {seconds:.1f} |"
        )
    print()
    print(
        f"{bag}: median {statistics.median(errors):.3f} m, min {min(errors):.3f}, max {max(errors):.3f}; "
        f"{sum(e < dead for e in errors)} of {len(errors)} draws better than dead reckoning ({dead:.3f} m)"
    )


if __name__ == "__main__":
    main()
