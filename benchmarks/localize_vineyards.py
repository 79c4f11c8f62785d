"""`vitrude localize` on several simulated vineyards, end to end: the table of docs/benchmarks.md.

    vitrude train build/datasets/RGB_4.npz --descriptor plus-colour --kernel linear --out MODEL
    python benchmarks/localize_vineyards.py --model MODEL --out DIR [--seeds default 11 12]
    python benchmarks/localize_vineyards.py --model MODEL --out DIR --survey-sigma-m 0.05 \
        --seeds default 11 12 13 14 [--no-particle-filter] [--bearings-from base_link] [--set KEY=VALUE]

For each vineyard (the default scene, or the default scene with `--seed N`) this runs what a
user would: `vitrude simulate` (DIR/<name>/run), `vitrude detect` on its bag with the truth
(DIR/<name>/detections), then `vitrude localize` over near-identical draws
(`localize_draws.py`: the default odometry covariance factor times 1, 1.001, 0.999 ...;
DIR/<name>/localize_<bearings-from>[_<set>]/draw_K; `--bearings-from` and `--set` as
`vitrude localize`'s).
`--scene-set KEY=VALUE` simulates every vineyard so (`vitrude simulate --set`, e.g.
`world.stake_fraction=0.7`: give it its own DIR), `--jobs N` detects in N processes.
A vineyard already simulated or detected in DIR is reused. Prints, per vineyard, dead
reckoning's ATE, each draw's and how many draws beat dead reckoning.

With ``--survey-sigma-m S`` each vineyard is instead localized once against its true trunks
as a survey with that sigma would state them (`vitrude localize --prior-map truth/trunks.csv
--prior-map-sigma-m S --start-pose` the true start; DIR/<name>/survey_<tag>): the ATE that
counts is then the unaligned one, in the map's frame. Prints, per vineyard, that ATE, dead
reckoning's, how often the pose was searched for and, with ``--particle-filter``, how often
the filter's pose was taken. ``--oracle ids`` gives the back end each detection's true trunk
(paired as `bearing_accuracy.py` pairs them) instead of its own association: the floor the
detector's bearings allow; ``--oracle widths`` keeps the association but gives each paired
detection its true width (truth/visible.csv's width_px; DIR/<name>/detections_true_widths.csv):
what the detector's widths cost.
"""

from __future__ import annotations

import argparse
import math
import statistics
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from localize_draws import localize_draws

from vitrude.pipeline import BEARINGS_FROM

if TYPE_CHECKING:
    import numpy as np


def _vitrude(*args: str) -> None:
    """Run a vitrude command as a user would (the same interpreter's console entry)."""
    subprocess.run([sys.executable, "-m", "vitrude.cli", *args], check=True)


def prepare(name: str, out: Path, model: Path, scene_set: Sequence[str] = (), jobs: int = 1) -> tuple[Path, Path]:
    """Simulate (``scene_set``: `vitrude simulate --set` assignments) and detect (in ``jobs``
    processes) one vineyard, unless done in ``out`` before: (run folder, detections.csv)."""
    run, det = out / name / "run", out / name / "detections"
    if not any(run.glob("*.mcap")):
        seed = [] if name == "default" else ["--seed", name.removeprefix("seed_")]
        sets = [arg for assignment in scene_set for arg in ("--set", assignment)]
        _vitrude("simulate", "--out", str(run), "--overwrite", *seed, *sets)
    if not (det / "detections.csv").exists():
        bag = next(run.glob("*.mcap"))
        truth = ("--truth", str(run / "truth"))
        _vitrude("detect", str(bag), "--model", str(model), "--out", str(det), *truth, "--jobs", str(jobs))
    return run, det / "detections.csv"


def against_survey(
    run: Path,
    detections: Path,
    out: Path,
    sigma_m: float,
    particle_filter: bool = False,
    bearings_from: str = "auto",
    settings_set: Sequence[str] = (),
    known_trunk_ids: np.ndarray | None = None,
) -> dict:
    """`vitrude localize` of one vineyard against its true trunks as a survey (``sigma_m``), from
    the true start: the summary (its ``truth`` scores include ``ate_unaligned_rmse_m``) and the
    seconds it took, ``wall_s``."""
    from slam.io import read_tum
    from vitrude.pipeline import PriorMapChoice, localize_to_folder

    truth = read_tum(run / "truth" / "trajectory.tum")
    x, y, yaw = (float(v) for v in truth.poses_xyyaw[0])
    prior = PriorMapChoice(run / "truth" / "trunks.csv", sigma_m, (x, y, yaw), particle_filter)
    t0 = time.perf_counter()
    summary = localize_to_folder(
        next(run.glob("*.mcap")),
        out,
        detections,
        run / "truth",
        settings_set=settings_set,
        prior_map=prior,
        bearings_from=bearings_from,
        known_trunk_ids=known_trunk_ids,
    )
    summary["wall_s"] = time.perf_counter() - t0
    return summary


def _sets_tag(settings_set: Sequence[str]) -> str:
    """The ``--set`` changes as a folder-name suffix ("" without any)."""
    return "".join("_" + "".join(c if c.isalnum() or c in ".-" else "-" for c in kv) for kv in settings_set)


def _survey_table(args: argparse.Namespace) -> None:
    """The ``--survey-sigma-m`` mode (see the module)."""
    tag = ("pf_" if args.particle_filter else "nopf_") + args.bearings_from
    tag += f"_true_{args.oracle}" if args.oracle else ""
    tag += _sets_tag(args.set)
    rows = []
    for seed in args.seeds:
        name = "default" if seed == "default" else f"seed_{int(seed)}"
        run, detections = prepare(name, args.out, args.model, args.scene_set, args.jobs)
        known = None
        if args.oracle == "ids":
            known = _true_ids(run, detections)[0]
        elif args.oracle == "widths":
            detections = _with_true_widths(run, detections, args.out / name / "detections_true_widths.csv")
        summary = against_survey(
            run, detections, args.out / name / f"survey_{tag}", args.survey_sigma_m, args.particle_filter,
            args.bearings_from, args.set, known,
        )  # fmt: skip
        rows.append((name, summary))
    print(
        f"against the true trunks as a {args.survey_sigma_m:g} m survey, bearings from {args.bearings_from}"
        + (f", the true {args.oracle} given" if args.oracle else "")
        + (", the particle filter beside the graph" if args.particle_filter and args.oracle != "ids" else "")
        + (", no particle filter" if not args.particle_filter or args.oracle == "ids" else "")
        + (f", {' '.join(args.set)}" if args.set else "")
    )
    print(
        "| vineyard | ATE unaligned m | dead reckoning ATE SE(2) m | pose searches (fitted) | filter's pose taken | s |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for name, summary in rows:
        t, a = summary["truth"], summary["diagnostics"]["association"]
        taken = a["pose_hints_taken"] if args.particle_filter else "-"
        print(
            f"| {name} | {t['ate_unaligned_rmse_m']:.3f} | {t['dead_reckoning_ate_rmse_m']:.3f} | "
            f"{a['pose_searches']} ({a['pose_searches_fitted']}) | {taken} | {summary['wall_s']:.0f} |"
        )
    errors = [summary["truth"]["ate_unaligned_rmse_m"] for _name, summary in rows]
    print(
        f"median {statistics.median(errors):.3f} m, max {max(errors):.3f} m, mean {math.fsum(errors) / len(errors):.3f} m"
    )


def _true_ids(run: Path, detections: Path) -> tuple[np.ndarray, np.ndarray, dict]:
    """Each detections.csv row's true trunk id (-1: a false detection), with the file's stamps
    and the run's visible.csv by stamp."""
    import numpy as np

    from vitrude.evaluate import detection_rows_truth_ids
    from vitrude.sim.simulate import read_visible_by_stamp

    det = np.genfromtxt(detections, delimiter=",", names=True, dtype=None, encoding="utf-8")
    visible, empty = read_visible_by_stamp(run / "truth")
    return detection_rows_truth_ids(det, visible, empty), det["stamp_ns"].astype(np.int64), visible


def _with_true_widths(run: Path, detections: Path, out: Path) -> Path:
    """``detections`` written to ``out`` with each paired row's width_rad and width_px the
    truth's (width_rad scaled by true / measured px, as the detector makes it from width_px)."""
    import csv

    from vitrude.evaluate import truth_widths_px

    ids, stamps, visible = _true_ids(run, detections)
    true_px = truth_widths_px(stamps, ids, visible)
    with open(detections, newline="") as f:
        rows = list(csv.reader(f))
    head = rows[0]
    w_rad, w_px = head.index("width_rad"), head.index("width_px")
    for row, px in zip(rows[1:], true_px, strict=True):
        if not math.isnan(px) and row[w_px] and float(row[w_px]) > 0 and row[w_rad]:
            row[w_rad] = repr(float(row[w_rad]) * (float(px) / float(row[w_px])))
            row[w_px] = f"{px:.2f}"
    with open(out, "w", newline="") as f:
        csv.writer(f).writerows(rows)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, required=True, help="a `vitrude train` detector model")
    parser.add_argument("--out", type=Path, default=Path("build/localize_vineyards"))
    parser.add_argument("--seeds", nargs="+", default=["default", "11", "12"], help="'default' or scene seeds")
    parser.add_argument("--draws", type=int, default=3)
    parser.add_argument(
        "--loop-closures", action="store_true", help="close loops after the run (slam.loop_closure; ranged trunks)"
    )
    parser.add_argument(
        "--survey-sigma-m", type=float, default=None, help="localize against the true trunks as a survey (see above)"
    )
    parser.add_argument(
        "--particle-filter",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="with --survey-sigma-m: the particle filter beside the graph (the default) or not",
    )
    parser.add_argument(
        "--bearings-from", choices=BEARINGS_FROM, default="auto", help="as `vitrude localize --bearings-from`"
    )
    parser.add_argument(
        "--oracle",
        choices=("ids", "widths"),
        default=None,
        help="with --survey-sigma-m: the truth's ids or widths given",
    )
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="as `vitrude localize --set`")
    parser.add_argument(
        "--scene-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="simulate the vineyards so (`vitrude simulate --set`, e.g. world.stake_fraction=0.7; give another --out)",
    )
    parser.add_argument("--jobs", type=int, default=1, help="detect in this many processes (`vitrude detect --jobs`)")
    args = parser.parse_args()
    if args.oracle and args.survey_sigma_m is None:
        parser.error("--oracle needs --survey-sigma-m")
    if args.survey_sigma_m is not None:
        _survey_table(args)
        return
    rows = []
    for seed in args.seeds:
        name = "default" if seed == "default" else f"seed_{int(seed)}"
        run, detections = prepare(name, args.out, args.model, args.scene_set, args.jobs)
        out = args.out / name / f"localize_{args.bearings_from}{_sets_tag(args.set)}"
        draws, dead = localize_draws(
            run,
            detections,
            out,
            args.draws,
            loop_closures=args.loop_closures,
            settings_set=args.set,
            bearings_from=args.bearings_from,
        )
        rows.append((name, dead["ate_m"], [d.ate_m for d in draws]))
    print("| vineyard | dead reckoning ATE m | draws: ATE SE(2) m | median m | draws better than dead reckoning |")
    print("|---|---:|---:|---:|---:|")
    for name, dead, errors in rows:
        print(
            f"| {name} | {dead:.3f} | {' / '.join(f'{e:.3f}' for e in errors)} | {statistics.median(errors):.3f} | "
            f"{sum(e < dead for e in errors)} of {len(errors)} |"
        )


if __name__ == "__main__":
    main()
