"""The simulator check over several draws, side by side: how far one number can be trusted.

The back end with its own association is chaotic from draw to draw (docs/benchmarks.md: one
setting moves single draws by a metre either way), so a change is judged on the median of
several draws over several vineyards. This runs ``benchmarks/sim_bearing_slam.py`` once per
(run, seed), ``--jobs`` at a time, each with the same options, and prints one row per measure
with a column per draw and the median; ``DIR/draws.json`` holds every draw's summary.

    vitrude simulate --scene default --out RUN0            # and --seed 11 / 12 for RUN1 / RUN2
    python benchmarks/sim_draws.py --out DIR --draw RUN0:0,1,2 --draw RUN1:0,1 --draw RUN2:0,1 \\
        -- --ranges-within-m 8 --ranged-only --scale-prior 0.05 --loop-closures --decompose

The seven draws of docs/benchmarks.md are the ones above.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from vitrude.pipeline import RPE_DELTA_M

CHECK = Path(__file__).with_name("sim_bearing_slam.py")
HEADING = f"heading error over {RPE_DELTA_M:g} m, deg"

# (summary key, row label, percent): the rows printed when the draws have them
MEASURES = (
    ("ate_unaligned_rmse_m", "own association, ATE unaligned m (against a prior map)", False),
    ("known_ids_ate_unaligned_rmse_m", "known ids, ATE unaligned m (against a prior map)", False),
    ("ate_rmse_m", "own association, ATE SE(2) m", False),
    ("association_purity", "own association, purity", True),
    ("own_ids_mistakes_removed_ate_rmse_m", "own association, its mistakes removed, ATE m", False),
    ("known_ids_one_trunk_per_pass_ate_rmse_m", "known ids, one trunk per pass, ATE m", False),
    ("known_ids_ate_rmse_m", "known ids, ATE m", False),
    ("dead_reckoning_ate_rmse_m", "dead reckoning, ATE m", False),
    ("rpe_rot_deg", f"own association, {HEADING}", False),
    ("own_ids_mistakes_removed_rpe_rot_deg", f"own association, its mistakes removed, {HEADING}", False),
    ("known_ids_one_trunk_per_pass_rpe_rot_deg", f"known ids, one trunk per pass, {HEADING}", False),
    ("known_ids_rpe_rot_deg", f"known ids, {HEADING}", False),
    ("dead_reckoning_rpe_rot_deg", f"dead reckoning, {HEADING}", False),
)


@dataclass(frozen=True)
class Draw:
    """One run of the check: a `vitrude simulate` folder and the seed of its noise draw."""

    run: Path
    seed: int

    @property
    def name(self) -> str:
        return f"{self.run.name}-s{self.seed}"


def parse_seeds(seeds: str) -> list[int]:
    """``0,1,2`` or ``0-5`` or ``0-2,7`` -> the seeds, in order; ValueError when malformed."""
    numbers = []
    for part in seeds.split(","):
        first, dash, last = part.partition("-")
        if dash and int(last) < int(first):
            raise ValueError(part)
        numbers.extend(range(int(first), int(last) + 1) if dash else [int(part)])
    return numbers


def parse_draws(specs: list[str]) -> list[Draw]:
    """``RUN:0,1,2`` or ``RUN:0-5`` -> a draw per seed; exits with one message when a spec is
    malformed or a run folder has no bag."""
    draws = []
    for spec in specs:
        run, _, seeds = spec.rpartition(":")
        try:
            numbers = parse_seeds(seeds)
        except ValueError:
            sys.exit(f"sim_draws: --draw {spec!r}: expected RUN:SEED[,SEED...] or RUN:FIRST-LAST, e.g. build/run:0,1,2")
        if not run or not any(Path(run).glob("*.mcap")):
            sys.exit(f"sim_draws: --draw {spec!r}: {run or '(empty)'} is not a `vitrude simulate` folder (no .mcap)")
        draws.extend(Draw(Path(run), n) for n in numbers)
    names = [d.name for d in draws]
    if len(set(names)) != len(names):
        sys.exit("sim_draws: two draws share a run folder name and seed; give each run its own name")
    return draws


def run_draw(draw: Draw, out: Path, options: list[str]) -> dict:
    """The check on one draw (its output in OUT/<name>); its summary, or the error's tail."""
    folder = out / draw.name
    cmd = [sys.executable, str(CHECK), "--run", str(draw.run), "--out", str(folder), "--seed", str(draw.seed), *options]
    done = subprocess.run(cmd, capture_output=True, text=True)
    (out / f"{draw.name}.log").write_text(done.stdout + done.stderr)
    if done.returncode != 0:
        return {"error": (done.stderr.strip().splitlines() or [f"exit {done.returncode}"])[-1]}
    return json.loads((folder / "summary.json").read_text())


def table(draws: list[Draw], summaries: list[dict]) -> list[str]:
    """Markdown rows: a measure per row, a draw per column, then the median."""
    lines = ["| measure | " + " | ".join(d.name for d in draws) + " | median |"]
    lines.append("|---|" + "---:|" * (len(draws) + 1))
    for key, label, percent in MEASURES:
        values = [s.get(key) for s in summaries]
        if all(v is None for v in values):
            continue
        scale, fmt = (100.0, "{:.1f} %") if percent else (1.0, "{:.3f}")
        cells = ["" if v is None else fmt.format(scale * v) for v in values]
        present = [scale * v for v in values if v is not None]
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {fmt.format(statistics.median(present))} |")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("build/sim_draws"))
    parser.add_argument("--draw", action="append", required=True, metavar="RUN:SEEDS", help="e.g. build/run:0,1,2")
    parser.add_argument("--jobs", type=int, default=2, help="draws run at once (one core each)")
    parser.add_argument("options", nargs="*", help="after --: the options of sim_bearing_slam.py for every draw")
    args = parser.parse_args()
    draws = parse_draws(args.draw)
    args.out.mkdir(parents=True, exist_ok=True)
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        summaries = list(pool.map(lambda d: run_draw(d, args.out, args.options), draws))
    failed = [(d, s["error"]) for d, s in zip(draws, summaries, strict=True) if "error" in s]
    (args.out / "draws.json").write_text(
        json.dumps({d.name: s for d, s in zip(draws, summaries, strict=True)}, indent=2, default=float)
    )
    if failed:
        for d, err in failed:
            print(f"sim_draws: {d.name} failed: {err} (log: {args.out / (d.name + '.log')})", file=sys.stderr)
        sys.exit(1)
    print(f"sim_bearing_slam.py {' '.join(args.options)}")
    print()
    print("\n".join(table(draws, summaries)))


if __name__ == "__main__":
    main()
