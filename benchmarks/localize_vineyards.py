"""`vitrude localize` on several simulated vineyards, end to end: the table of docs/benchmarks.md.

    vitrude train build/datasets/RGB_4.npz --descriptor plus-colour --kernel linear --out MODEL
    python benchmarks/localize_vineyards.py --model MODEL --out DIR [--seeds default 11 12]

For each vineyard (the default scene, or the default scene with `--seed N`) this runs what a
user would: `vitrude simulate` (DIR/<name>/run), `vitrude detect` on its bag with the truth
(DIR/<name>/detections), then `vitrude localize` over near-identical draws
(`localize_draws.py`: the default odometry covariance factor times 1, 1.001, 0.999 ...;
DIR/<name>/localize/draw_K).
A vineyard already simulated or detected in DIR is reused. Prints, per vineyard, dead
reckoning's ATE, each draw's and how many draws beat dead reckoning.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
from pathlib import Path

from localize_draws import localize_draws


def _vitrude(*args: str) -> None:
    """Run a vitrude command as a user would (the same interpreter's console entry)."""
    subprocess.run([sys.executable, "-m", "vitrude.cli", *args], check=True)


def prepare(name: str, out: Path, model: Path) -> tuple[Path, Path]:
    """Simulate and detect one vineyard (unless done in ``out`` before): (run folder, detections.csv)."""
    run, det = out / name / "run", out / name / "detections"
    if not any(run.glob("*.mcap")):
        seed = [] if name == "default" else ["--seed", name.removeprefix("seed_")]
        _vitrude("simulate", "--out", str(run), "--overwrite", *seed)
    if not (det / "detections.csv").exists():
        bag = next(run.glob("*.mcap"))
        _vitrude("detect", str(bag), "--model", str(model), "--out", str(det), "--truth", str(run / "truth"))
    return run, det / "detections.csv"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, required=True, help="a `vitrude train` detector model")
    parser.add_argument("--out", type=Path, default=Path("build/localize_vineyards"))
    parser.add_argument("--seeds", nargs="+", default=["default", "11", "12"], help="'default' or scene seeds")
    parser.add_argument("--draws", type=int, default=3)
    parser.add_argument(
        "--loop-closures", action="store_true", help="close loops after the run (slam.loop_closure; ranged trunks)"
    )
    args = parser.parse_args()
    rows = []
    for seed in args.seeds:
        name = "default" if seed == "default" else f"seed_{int(seed)}"
        run, detections = prepare(name, args.out, args.model)
        draws, dead = localize_draws(
            run, detections, args.out / name / "localize", args.draws, loop_closures=args.loop_closures
        )
        rows.append((name, dead, [d.ate_m for d in draws]))
    print("| vineyard | dead reckoning ATE m | draws: ATE SE(2) m | median m | draws better than dead reckoning |")
    print("|---|---:|---:|---:|---:|")
    for name, dead, errors in rows:
        print(
            f"| {name} | {dead:.3f} | {' / '.join(f'{e:.3f}' for e in errors)} | {statistics.median(errors):.3f} | "
            f"{sum(e < dead for e in errors)} of {len(errors)} |"
        )


if __name__ == "__main__":
    main()
