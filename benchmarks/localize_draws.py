"""`vitrude localize` over several draws: how far one number can be trusted.

    vitrude detect RUN/default.mcap --model MODEL --out DET
    python benchmarks/localize_draws.py --run RUN --detections DET/detections.csv [--draws 5]

The back end with its own association is chaotic (a handful of association decisions flips the
error by half a metre, docs/benchmarks.md): this runs the same localization with the odometry
covariance scaled by 1 +- 0.001 k (k = 0, 1, -1, 2, -2, ...), which moves nothing a user could
see, and prints each draw's ATE (SE(2) aligned) beside dead reckoning's, then the median, the
spread and how many draws beat dead reckoning. Settings as `vitrude localize`'s options.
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
    from slam.io import read_tum
    from slam.keyframes import dead_reckoning
    from slam.localize import localize
    from slam.metrics import ate
    from vitrude.bags import BagReader
    from vitrude.pipeline import localize_settings, read_detection_bearings

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="a `vitrude simulate` folder (bag + truth/)")
    parser.add_argument("--detections", type=Path, required=True)
    parser.add_argument("--draws", type=int, default=3)
    parser.add_argument("--ranges-within-m", type=float, default=0.0)
    parser.add_argument("--odometry-scale", type=float, default=1.0, help="odometry covariance multiplier")
    parser.add_argument("--max-range-m", type=float, default=8.0)
    parser.add_argument("--scale-prior", type=float, default=0.0, help="> 0: estimate the odometry scale")
    parser.add_argument("--robust-kernel", choices=("none", "huber", "cauchy"), default="huber")
    args = parser.parse_args()
    bag = next(args.run.glob("*.mcap"))
    observations, _rows, _n = read_detection_bearings(args.detections, args.ranges_within_m or None)
    with BagReader(bag) as reader:
        odometry = list(reader.odometry())
    truth = read_tum(args.run / "truth" / "trajectory.tum")
    dead = ate(dead_reckoning(odometry), truth).rmse_m
    print(f"{bag}: {len(observations)} bearings; dead reckoning ATE {dead:.3f} m")
    print()
    print("| draw | odometry covariance x | ATE SE(2) m | ATE Sim(2) m | associated | s |")
    print("|---:|---:|---:|---:|---:|---:|")
    errors = []
    for k, factor in enumerate(draw_scales(args.draws)):
        settings = localize_settings(
            args.odometry_scale * factor, args.max_range_m, args.scale_prior, args.robust_kernel
        )
        t0 = time.perf_counter()
        result = localize(odometry, observations, settings)
        seconds = time.perf_counter() - t0
        e = ate(result.trajectory, truth)
        errors.append(e.rmse_m)
        associated = int((result.trunk_ids >= 0).sum())
        print(
            f"| {k} | {args.odometry_scale * factor:.4f} | {e.rmse_m:.3f} | "
            f"{ate(result.trajectory, truth, with_scale=True).rmse_m:.3f} | {associated} | {seconds:.1f} |"
        )
    print()
    print(
        f"median {statistics.median(errors):.3f} m, min {min(errors):.3f}, max {max(errors):.3f}; "
        f"{sum(e < dead for e in errors)} of {len(errors)} draws better than dead reckoning ({dead:.3f} m)"
    )


if __name__ == "__main__":
    main()
