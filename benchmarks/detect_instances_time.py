"""Frame time of the whole detector, windows to trunk instances (`TrunkDetector.detect`: what
`vitrude detect` runs per frame), with the instance steps that cost per trunk turned on and
off: the lit side (`grouping.extent_from_texture`) and the stake test
(`grouping.stake_width_ratio`).

    python benchmarks/detect_instances_time.py --model MODEL --run RUN [--frames 60] [--every 25]

Every ``--every``-th frame of the run's bag (a `vitrude simulate` folder), up to ``--frames``;
OpenCV and BLAS on one thread; the settings interleaved frame by frame (each frame detected
once per setting, in turn, so that a busy machine slows them alike; the first frame once
untimed before). Prints each setting's
median ms per frame and the median over frames of its time over the plain one's (both steps
off) on the same frame.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import cv2  # noqa: E402

from vitrude.bags import BagReader  # noqa: E402
from vitrude.detect.detector import TrunkDetector  # noqa: E402


def settings_variants(detector: TrunkDetector) -> dict[str, TrunkDetector]:
    """The detector with its grouping's per-trunk steps on and off, by name (the first, plain:
    both off)."""
    grouping = detector.settings.grouping

    def variant(**changes) -> TrunkDetector:
        settings = dataclasses.replace(detector.settings, grouping=dataclasses.replace(grouping, **changes))
        return TrunkDetector(settings, detector.classes, detector.model, detector.training)

    return {
        "plain (extent_from_texture off, stake_width_ratio 0)": variant(
            extent_from_texture=False, stake_width_ratio=0.0
        ),
        "+ lit side (extent_from_texture)": variant(extent_from_texture=True, stake_width_ratio=0.0),
        "+ stake test (stake_width_ratio 2)": variant(extent_from_texture=False, stake_width_ratio=2.0),
        "both (the default)": variant(extent_from_texture=True, stake_width_ratio=2.0),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, required=True, help="a `vitrude train` detector model")
    parser.add_argument("--run", type=Path, required=True, help="a `vitrude simulate` folder")
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--every", type=int, default=25, help="take every N-th frame of the bag")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    variants = settings_variants(TrunkDetector.load(args.model))
    times: dict[str, list[float]] = {name: [] for name in variants}
    found: dict[str, int] = dict.fromkeys(variants, 0)
    with BagReader(next(args.run.glob("*.mcap"))) as reader:
        for n, frame in enumerate(reader.frames()):
            if n % args.every:
                continue
            if n == 0:  # warm-up (first calls allocate), untimed
                for detector in variants.values():
                    detector.detect(frame.image, frame.stamp_ns)
            for name, detector in variants.items():
                t0 = time.perf_counter()
                found[name] += len(detector.detect(frame.image, frame.stamp_ns))
                times[name].append(time.perf_counter() - t0)
            if len(times["both (the default)"]) >= args.frames:
                break
    plain = times[next(iter(variants))]
    print(f"{len(plain)} frames of {args.run}, every {args.every}th, one thread")
    print("| instance steps | trunks found | ms per frame (median) | time / plain's, same frame (median) |")
    print("|---|---:|---:|---:|")
    for name, t in times.items():
        ratio = statistics.median(a / b for a, b in zip(t, plain, strict=True))
        print(f"| {name} | {found[name]} | {1000 * statistics.median(t):.1f} | {ratio:.3f} |")


if __name__ == "__main__":
    main()
