"""Frame time of the detector (Sobel + keypoints + LBP + colours + descriptors + SVM) on one
core, for every descriptor x kernel x classes configuration, beside the paper's sec/frame
(Tables II and III, i7-4700HQ). Target: at least 10x faster than the paper in every one.

Trains each configuration on the RGB datasets (built from their recipes if missing, under
build/), times `classify_windows` on 40 simulated 640x480 frames with OpenCV and BLAS limited
to one thread, and prints medians.

    python benchmarks/detector_frame_time.py [--frames 40]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vitrude.detect.detector import TrunkDetector, paper_configurations
from vitrude.evaluate import median_frame_time_s, read_paper_tables
from vitrude.tables import ensure_dataset, timing_frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--datasets", type=Path, default=Path("build/datasets"))
    parser.add_argument("--cache", type=Path, default=Path("build/sim-cache"))
    args = parser.parse_args()
    paper = read_paper_tables()
    print(
        "| classes | descriptor | kernel | windows/frame | ours ms/frame (median) | paper s/frame (NoIRI, NoIRF, RGB) | min speed-up |"
    )
    print("|---:|---|---|---:|---:|---|---:|")
    worst = float("inf")
    for n_classes in (2, 4):
        name = f"RGB_{n_classes}"
        data = ensure_dataset(name, args.datasets, args.cache, workers=2).subset("train")
        frames = timing_frames(name, args.cache, args.frames)
        for settings in paper_configurations():
            descriptor = settings.descriptor.name
            det = TrunkDetector.fit(data.patches, data.labels, data.classes, data.margin_px, settings)
            sec, windows = median_frame_time_s(det, frames, repeats=2)
            label = settings.svm.label
            theirs = [
                float(paper[(f"{cam}_{n_classes}", descriptor, label)]["sec_per_frame"])
                for cam in ("NoIRI", "NoIRF", "RGB")
            ]
            speed = min(theirs) / sec
            worst = min(worst, speed)
            print(
                f"| {n_classes} | {descriptor} | {label} | {windows:.0f} | {1000 * sec:.1f} | "
                f"{', '.join(f'{t:.3f}' for t in theirs)} | {speed:.0f}x |",
                flush=True,
            )
    print(f"\nsmallest speed-up over the paper: {worst:.0f}x (target 10x)")


if __name__ == "__main__":
    main()
