"""`vitrude localize` over several draws: how far one number can be trusted.

    vitrude detect RUN/default.mcap --model MODEL --out DET
    python benchmarks/localize_draws.py --run RUN --detections DET/detections.csv [--draws 5]

The back end with its own association can be chaotic (with online re-observation on, a handful
of association decisions flipped the error by half a metre, docs/benchmarks.md): this runs the
same localization with the odometry covariance scaled by 1 +- 0.001 k (k = 0, 1, -1, 2, -2, ...), which moves nothing a user could
see, and prints each draw's ATE (SE(2) aligned) beside dead reckoning's, then the median, the
spread and how many draws beat dead reckoning. Each draw is `vitrude localize` itself
(`vitrude.pipeline.localize_to_folder`, its results folder in DIR/draw_K); the options are its.
With --known-ids one more row: the same back end given the true trunk of each detection (the
seen trunk whose axis is nearest its column, within half a width: as bearing_accuracy.py), no
association: where the back end stands apart from the association, and not chaotic.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from vitrude.pipeline import BEARINGS_FROM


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


@dataclass(frozen=True)
class Draw:
    """One draw: its odometry covariance factor, ATE (SE(2), Sim(2)) m, the heading error over
    5 m of path (RPE, deg), bearings associated, s."""

    covariance_scale: float
    ate_m: float
    ate_sim2_m: float
    rpe_rot_deg: float | None  # None: a run shorter than the 5 m it is measured over
    associated: int
    seconds: float


def localize_draws(
    run: Path,
    detections: Path,
    out: Path,
    draws: int = 3,
    ranges_within_m: float | None = None,
    odometry_scale: float | None = None,
    max_range_m: float = 8.0,
    robust_kernel: str = "huber",
    loop_closures: bool = False,
    settings_set: Sequence[str] = (),
    bearings_from: str = "auto",
) -> tuple[list[Draw], dict[str, float]]:
    """`vitrude localize` over ``draws`` draws of one simulated run (results in out/draw_K):
    the draws and dead reckoning's scores (``ate_m``, ``rpe_rot_deg``). ``settings_set``: as
    `vitrude localize --set`; ``bearings_from``: as `--bearings-from`."""
    from vitrude.pipeline import DEFAULT_ODOMETRY_COVARIANCE_SCALE, localize_to_folder

    base = DEFAULT_ODOMETRY_COVARIANCE_SCALE if odometry_scale is None else odometry_scale
    bag = next(Path(run).glob("*.mcap"))
    out_draws: list[Draw] = []
    dead: dict[str, float | None] = {}
    for k, factor in enumerate(draw_scales(draws)):
        t0 = time.perf_counter()
        summary = localize_to_folder(  # exactly `vitrude localize BAG --detections CSV --truth ...`
            bag,
            Path(out) / f"draw_{k}",
            detections,
            Path(run) / "truth",
            ranges_within_m,
            base * factor,
            max_range_m,
            None,
            robust_kernel,
            loop_closures,
            settings_set,
            bearings_from=bearings_from,
        )
        scores = summary["truth"]
        dead = {"ate_m": scores["dead_reckoning_ate_rmse_m"], "rpe_rot_deg": scores["dead_reckoning_rpe_rot_deg"]}
        out_draws.append(
            Draw(
                base * factor,
                scores["ate_rmse_m"],
                scores["ate_sim2_rmse_m"],
                scores["rpe_rot_deg"],
                summary["bearings_associated"],
                time.perf_counter() - t0,
            )
        )
    return out_draws, dead


def known_ids_draw(
    run: Path,
    detections: Path,
    ranges_within_m: float | None = None,
    odometry_scale: float | None = None,
    max_range_m: float = 8.0,
    robust_kernel: str = "huber",
    settings_set: Sequence[str] = (),
) -> Draw:
    """The back end of `vitrude localize` with the options given, each detection's true trunk
    as its id (``vitrude.evaluate.detection_rows_truth_ids``; unmatched detections left out),
    the bearings from base_link whatever ``--bearings-from`` says."""
    import numpy as np

    from slam.io import read_tum
    from slam.localize import localize
    from slam.metrics import ate
    from vitrude.bags import BagReader
    from vitrude.config import with_assignments
    from vitrude.evaluate import detection_rows_truth_ids
    from vitrude.pipeline import (
        DEFAULT_ODOMETRY_COVARIANCE_SCALE,
        ODOMETRY_SCALE_PRIOR_SIGMA,
        heading_error_deg,
        localize_settings,
        read_detection_bearings,
    )
    from vitrude.sim.simulate import read_visible_by_stamp

    t0 = time.perf_counter()
    observations, rows, _n = read_detection_bearings(detections, ranges_within_m)
    det = np.atleast_1d(np.genfromtxt(detections, delimiter=",", names=True, dtype=None, encoding="utf-8"))[rows]
    ids = detection_rows_truth_ids(det, *read_visible_by_stamp(Path(run) / "truth"))
    with BagReader(next(Path(run).glob("*.mcap"))) as reader:
        odometry = list(reader.odometry())
    scale = DEFAULT_ODOMETRY_COVARIANCE_SCALE if odometry_scale is None else odometry_scale
    prior = ODOMETRY_SCALE_PRIOR_SIGMA if ranges_within_m is not None else 0.0
    settings = with_assignments(localize_settings(scale, max_range_m, prior, robust_kernel, False), settings_set)
    result = localize(odometry, observations, settings, known_ids=ids)
    truth = read_tum(Path(run) / "truth" / "trajectory.tum")
    return Draw(
        scale,
        ate(result.trajectory, truth, align=True).rmse_m,
        ate(result.trajectory, truth, align=True, with_scale=True).rmse_m,
        heading_error_deg(result.trajectory, truth),
        int(np.sum(result.trunk_ids >= 0)),
        time.perf_counter() - t0,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="a `vitrude simulate` folder (bag + truth/)")
    parser.add_argument("--detections", type=Path, required=True)
    parser.add_argument("--out", type=Path, default=Path("build/localize_draws"), help="DIR/draw_K per draw")
    parser.add_argument("--draws", type=int, default=3)
    parser.add_argument("--ranges-within-m", type=float, default=None)
    parser.add_argument("--odometry-scale", type=float, default=None, help="odometry covariance multiplier")
    parser.add_argument("--max-range-m", type=float, default=8.0)
    parser.add_argument("--robust-kernel", choices=("none", "huber", "cauchy"), default="huber")
    parser.add_argument(
        "--loop-closures", action="store_true", help="close loops after the run (slam.loop_closure; ranged trunks)"
    )
    parser.add_argument("--known-ids", action="store_true", help="also the back end given each detection's true trunk")
    parser.add_argument(
        "--bearings-from", choices=BEARINGS_FROM, default="auto", help="as `vitrude localize --bearings-from`"
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a back-end setting, as `vitrude localize --set`",
    )
    args = parser.parse_args()
    draws, dead = localize_draws(
        args.run,
        args.detections,
        args.out,
        args.draws,
        args.ranges_within_m,
        args.odometry_scale,
        args.max_range_m,
        args.robust_kernel,
        args.loop_closures,
        args.set,
        args.bearings_from,
    )
    print(
        "| draw | odometry covariance x | ATE SE(2) m | ATE Sim(2) m | heading error over 5 m, deg | associated | s |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for k, d in enumerate(draws):
        print(f"| {k} | {_row(d)} |")
    if args.known_ids:
        d = known_ids_draw(
            args.run,
            args.detections,
            args.ranges_within_m,
            args.odometry_scale,
            args.max_range_m,
            args.robust_kernel,
            args.set,
        )
        print(f"| known ids | {_row(d)} |")
    print(f"| dead reckoning | | {dead['ate_m']:.3f} | | {_cell(dead['rpe_rot_deg'])} | | |")
    errors = [d.ate_m for d in draws]
    print()
    print(
        f"{args.run}: median {statistics.median(errors):.3f} m, min {min(errors):.3f}, max {max(errors):.3f}; "
        f"{sum(e < dead['ate_m'] for e in errors)} of {len(errors)} draws better than dead reckoning "
        f"({dead['ate_m']:.3f} m)"
    )


def _cell(value: float | None) -> str:
    return "" if value is None else f"{value:.3f}"


def _row(d: Draw) -> str:
    """A draw's table cells after its label."""
    return (
        f"{d.covariance_scale:.4f} | {d.ate_m:.3f} | {d.ate_sim2_m:.3f} | {_cell(d.rpe_rot_deg)} | "
        f"{d.associated} | {d.seconds:.1f}"
    )


if __name__ == "__main__":
    from vitrude.errors import VitrudeError

    try:
        main()
    except VitrudeError as err:
        raise SystemExit(f"localize_draws.py: {err}") from None
