"""A slip mid-run against a survey: the wheels read further (or turned further) than the robot
went, once, after the particle filter's scheduled checks are over, and whether the filter's
trigger (``ParticleSettings.reseed_trigger_nats``) brings the run back.

    python benchmarks/localize_slip.py [--duration-s 300] [--slip-at-s 150 [S ...]]
        [--slips-m 0 1 1.5 2.5] [--slips-deg D [D ...]] [--narrow] [--turns] [--plot FILE.png]

The run: `localize_scaling.py`'s long vineyard cut at ``--duration-s`` (truth bearings of the
trunks within 8 m, 0.5 deg, 10 % false; its 5 cm survey; the vineyard defaults of `vitrude
localize --prior-map`), the odometry after each ``--slip-at-s`` moved by each slip: ``--slips-m``
along the robot's heading there, ``--slips-deg`` a turn about the robot there (a skid in a
headland turn); a slip the driver does not report: its covariance unchanged. Each case is
localized with the trigger (the default: its checks search both narrow and as wide as a start's)
and without it (``--narrow``: also with the triggered checks searching only narrow,
``reseed_trigger_wide`` off, as before session 34). Prints, per case, the ATE
(unaligned), the largest error over the run's last minute, the median from 30 s after the
slip, the keyframes re-seeded at and checked because of the trigger, and the wall time;
``--turns`` prints when the run's headland turns are (to put a slip in one); ``--plot`` draws
each case's position error over time.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from localize_scaling import long_run  # noqa: E402


@dataclass(frozen=True)
class Slip:
    """One slip the wheels do not report: at ``at_s`` into the run, ``along_m`` further along
    the robot's heading and ``turn_deg`` further about it than the robot went."""

    at_s: float
    along_m: float = 0.0
    turn_deg: float = 0.0

    @property
    def label(self) -> str:
        if self.turn_deg and self.along_m:
            return f"{self.along_m:g} m, {self.turn_deg:g} deg"
        return f"{self.turn_deg:g} deg" if self.turn_deg else f"{self.along_m:g} m"

    @property
    def is_none(self) -> bool:
        return not (self.along_m or self.turn_deg)


def slipped(slip: Slip):
    """``long_run``'s odometry change: from the first stamp at or after ``slip.at_s`` into the
    run on, every pose moved as if the pose before it had been ``slip.along_m`` further along
    its heading and turned ``slip.turn_deg`` further (about itself)."""
    from slam.types import Pose2D

    def change(start_ns, stamps_ns, poses):
        k0 = int(np.searchsorted(stamps_ns, start_ns + int(slip.at_s * 1e9)))
        before = Pose2D(*poses[k0 - 1])
        step = Pose2D(slip.along_m, 0.0, math.radians(slip.turn_deg))
        jump = before.compose(step).compose(before.inverse())
        out = np.array(poses, np.float64)
        out[k0:] = [jump.compose(Pose2D(*p)).as_array() for p in out[k0:]]
        return out

    return change


def one_case(run, slip: Slip, trigger: str) -> dict:
    """Localize ``run`` (``long_run``'s, with ``slip``), the trigger ``on`` (the defaults),
    ``narrow`` (its checks searching only narrow: ``reseed_trigger_wide`` off) or ``off``: the row."""
    from slam.localize import localize
    from slam.metrics import ate
    from vitrude.pipeline import localize_settings

    settings = localize_settings()
    pm = settings.prior_map
    if trigger != "on":
        change = {"reseed_trigger_nats": None} if trigger == "off" else {"reseed_trigger_wide": False}
        settings = replace(settings, prior_map=replace(pm, particles=replace(pm.particles, **change)))
    t0 = time.perf_counter()
    result = localize(
        run.odometry, run.observations, settings, run.start_xyyaw, prior_map=run.survey, sensor_xy_m=run.mount_xy_m
    )
    wall_s = time.perf_counter() - t0
    error = np.hypot(*(result.trajectory.poses_xyyaw[:, :2] - run.truth.poses_xyyaw[:, :2]).T)
    t_s = (result.trajectory.stamps_ns - run.start_ns) / 1e9
    p = result.diagnostics["prior_map"]
    return {
        "slip": slip,
        "trigger": trigger,
        "ate_m": ate(result.trajectory, run.truth, align=False).rmse_m,
        "last_minute_max_m": float(error[t_s >= t_s[-1] - 60.0].max()),
        "after_median_m": float(np.median(error[t_s >= slip.at_s + 30.0])),
        "reseeds": list(p["particle_reseeds"]),
        "triggered": list(p["particle_reseed_checks_triggered"]),
        "wall_s": wall_s,
        "t_s": t_s,
        "error_m": error,
    }


def print_turns(duration_s: float) -> None:
    """When the run of ``duration_s`` turns at the headlands (``sim_bearing_slam.turning_stretches_m``), s."""
    from localize_scaling import long_scene
    from sim_bearing_slam import turning_stretches_m

    from slam.metrics import path_m as travelled_m
    from vitrude.sim.simulate import plan_simulation

    sim = plan_simulation(long_scene(duration_s))
    truth = sim.truth
    path_m = travelled_m(truth.poses_xyyaw[:, :2])
    t_s = (truth.stamps_ns - sim.start_ns) / 1e9
    for a_m, b_m in turning_stretches_m(truth):
        print(f"headland turn: {np.interp(a_m, path_m, t_s):.1f}-{np.interp(b_m, path_m, t_s):.1f} s into the run")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=300.0)
    parser.add_argument("--slip-at-s", type=float, nargs="+", default=[150.0])
    parser.add_argument("--slips-m", type=float, nargs="*", default=[0.0, 1.0, 1.5, 2.5])
    parser.add_argument("--slips-deg", type=float, nargs="*", default=[], help="turns about the robot, deg")
    parser.add_argument("--turns", action="store_true", help="print when the run turns at the headlands, then stop")
    parser.add_argument(
        "--narrow", action="store_true", help="a third case per slip: the triggered checks searching only narrow"
    )
    parser.add_argument("--plot", type=Path, default=None, help="draw each case's position error over time here")
    args = parser.parse_args()
    if args.turns:
        print_turns(args.duration_s)
        return
    for at_s in args.slip_at_s:
        if not 0 < at_s < args.duration_s - 60.0:
            raise SystemExit(
                f"localize_slip: --slip-at-s {at_s:g} must lie within the run and a minute before its "
                f"end (--duration-s {args.duration_s:g})"
            )
    slips = [Slip(at_s, along_m=m) for at_s in args.slip_at_s for m in args.slips_m]
    slips += [Slip(at_s, turn_deg=d) for at_s in args.slip_at_s for d in args.slips_deg]
    if not slips:
        raise SystemExit("localize_slip: no slip to run: give --slips-m or --slips-deg a value")
    print(
        "| at s | slip | trigger | ATE m | last minute max m | median from 30 s after m | re-seeded at | triggered "
        "| wall s |"
    )
    print("|---:|---|---|---:|---:|---:|---|---|---:|")
    curves = {}
    for slip in slips:
        # planned once per slip: its cases (the trigger on, narrow, off) localize the same run
        run = long_run(args.duration_s, None if slip.is_none else slipped(slip))
        for trigger in ("on", "narrow", "off") if args.narrow else ("on", "off"):
            r = one_case(run, slip, trigger)
            curves[f"{slip.label} at {slip.at_s:g} s, trigger {trigger}"] = (r["t_s"], r["error_m"])
            print(
                f"| {slip.at_s:g} | {slip.label} | {trigger} | {r['ate_m']:.3f} | "
                f"{r['last_minute_max_m']:.3f} | {r['after_median_m']:.3f} | "
                f"{', '.join(map(str, r['reseeds'])) or '-'} | {len(r['triggered'])} | {r['wall_s']:.1f} |",
                flush=True,
            )
    if args.plot is not None:
        from vitrude.plot import plot_position_errors

        at = sorted(set(args.slip_at_s))
        plot_position_errors(
            args.plot,
            curves,
            f"against a 5 cm survey, the wheels reading a slip at {', '.join(f'{a:g}' for a in at)} s",
            [(a, "the slip") for a in at],
        )


if __name__ == "__main__":
    main()
