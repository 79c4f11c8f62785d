"""A slip mid-run against a survey: the wheels read further than the robot went, once, after
the particle filter's scheduled checks are over, and whether the filter's trigger
(``ParticleSettings.reseed_trigger_nats``) brings the run back.

    python benchmarks/localize_slip.py [--duration-s 300] [--slip-at-s 150] [--slips-m 0 1 1.5 2.5]
        [--plot FILE.png]

The run: `localize_scaling.py`'s long vineyard cut at ``--duration-s`` (truth bearings of the
trunks within 8 m, 0.5 deg, 10 % false; its 5 cm survey; the vineyard defaults of `vitrude
localize --prior-map`), the odometry after ``--slip-at-s`` moved by each slip along the
robot's heading there (a slip the driver does not report: its covariance unchanged). Each
slip is localized with the trigger (the default) and without it. Prints, per case, the ATE
(unaligned), the largest error over the run's last minute, the median from 30 s after the
slip, the keyframes re-seeded at and checked because of the trigger, and the wall time;
``--plot`` draws each case's position error over time.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from localize_scaling import long_run  # noqa: E402


def slipped(at_s: float, slip_m: float):
    """``long_run``'s odometry change: from the first stamp at or after ``at_s`` into the run
    on, every pose moved ``slip_m`` further along the heading of the pose before it."""
    from slam.types import Pose2D

    def change(start_ns, stamps_ns, poses):
        k0 = int(np.searchsorted(stamps_ns, start_ns + int(at_s * 1e9)))
        before = Pose2D(*poses[k0 - 1])
        jump = before.compose(Pose2D(slip_m, 0.0, 0.0)).compose(before.inverse())
        out = np.array(poses, np.float64)
        out[k0:] = [jump.compose(Pose2D(*p)).as_array() for p in out[k0:]]
        return out

    return change


def one_case(run, slip_at_s: float, slip_m: float, trigger: bool) -> dict:
    """Localize ``run`` (``long_run``'s, with ``slip_m`` at ``slip_at_s``), the trigger on or
    off: the row."""
    from slam.localize import localize
    from slam.metrics import ate
    from vitrude.pipeline import localize_settings

    settings = localize_settings()
    if not trigger:
        pm = settings.prior_map
        settings = replace(settings, prior_map=replace(pm, particles=replace(pm.particles, reseed_trigger_nats=None)))
    t0 = time.perf_counter()
    result = localize(
        run.odometry, run.observations, settings, run.start_xyyaw, prior_map=run.survey, sensor_xy_m=run.mount_xy_m
    )
    wall_s = time.perf_counter() - t0
    error = np.hypot(*(result.trajectory.poses_xyyaw[:, :2] - run.truth.poses_xyyaw[:, :2]).T)
    t_s = (result.trajectory.stamps_ns - run.start_ns) / 1e9
    p = result.diagnostics["prior_map"]
    return {
        "slip_m": slip_m,
        "trigger": trigger,
        "ate_m": ate(result.trajectory, run.truth, align=False).rmse_m,
        "last_minute_max_m": float(error[t_s >= t_s[-1] - 60.0].max()),
        "after_median_m": float(np.median(error[t_s >= slip_at_s + 30.0])),
        "reseeds": list(p["particle_reseeds"]),
        "triggered": list(p["particle_reseed_checks_triggered"]),
        "wall_s": wall_s,
        "t_s": t_s,
        "error_m": error,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=300.0)
    parser.add_argument("--slip-at-s", type=float, default=150.0)
    parser.add_argument("--slips-m", type=float, nargs="+", default=[0.0, 1.0, 1.5, 2.5])
    parser.add_argument("--plot", type=Path, default=None, help="draw each case's position error over time here")
    args = parser.parse_args()
    if not 0 < args.slip_at_s < args.duration_s - 60.0:
        raise SystemExit(
            f"localize_slip: --slip-at-s {args.slip_at_s:g} must lie within the run and a minute before its "
            f"end (--duration-s {args.duration_s:g})"
        )
    print(
        "| slip m | trigger | ATE m | last minute max m | median from 30 s after m | re-seeded at | triggered | wall s |"
    )
    print("|---:|---|---:|---:|---:|---|---|---:|")
    curves = {}
    for slip_m in args.slips_m:
        # planned once per slip: the two cases localize the same run
        run = long_run(args.duration_s, slipped(args.slip_at_s, slip_m) if slip_m else None)
        for trigger in (True, False):
            r = one_case(run, args.slip_at_s, slip_m, trigger)
            curves[f"slip {slip_m:g} m, trigger {'on' if trigger else 'off'}"] = (r["t_s"], r["error_m"])
            print(
                f"| {slip_m:g} | {'on' if trigger else 'off'} | {r['ate_m']:.3f} | {r['last_minute_max_m']:.3f} | "
                f"{r['after_median_m']:.3f} | {', '.join(map(str, r['reseeds'])) or '-'} | "
                f"{len(r['triggered'])} | {r['wall_s']:.1f} |",
                flush=True,
            )
    if args.plot is not None:
        from vitrude.plot import plot_position_errors

        plot_position_errors(
            args.plot,
            curves,
            f"against a 5 cm survey, the wheels reading a slip too far at {args.slip_at_s:g} s",
            [(args.slip_at_s, "the slip")],
        )


if __name__ == "__main__":
    main()
