"""Rendering throughput of the simulator at 640x480 (target: >= 20 frames/s on this machine).

Prints two tables:
1. per-stage time of one renderer in one process (median over frames spread along the route);
2. end-to-end simulation throughput (render + JPEG + bag write) with 1 and 2 worker processes,
   measured side by side in this run.

    python benchmarks/render_throughput.py [--scene default] [--frames 60] [--seconds 40]
"""

from __future__ import annotations

import argparse
import collections
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from vitrude.sim import render as R  # noqa: E402
from vitrude.sim.scene import load_scene  # noqa: E402
from vitrude.sim.simulate import make_renderer, plan_simulation, render_frame, write_simulation  # noqa: E402

STAGES = ["_cast_terrain", "_shade_background", "_draw_objects", "_sensor"]


def stage_table(scene_name: str, n_frames: int) -> None:
    cv2.setNumThreads(1)
    sim = plan_simulation(load_scene(scene_name))
    renderer = make_renderer(sim)
    timings: dict[str, list[float]] = collections.defaultdict(list)
    originals = {name: getattr(R.Renderer, name) for name in STAGES}

    def timed(name):
        original = originals[name]

        def wrapper(*args, **kwargs):
            t0 = time.perf_counter()
            out = original(*args, **kwargs)
            timings[name].append(time.perf_counter() - t0)
            return out

        return wrapper

    for name in STAGES:
        setattr(R.Renderer, name, timed(name))
    indices = np.linspace(0, len(sim.frame_stamps_ns) - 1, n_frames).astype(int)
    totals, jpeg, visible = [], [], []
    try:
        render_frame(sim, renderer, int(indices[0]))  # warm-up
        for name in STAGES:
            timings[name].clear()
        for i in indices:
            t0 = time.perf_counter()
            frame = render_frame(sim, renderer, int(i))
            totals.append(time.perf_counter() - t0)
            visible.append(len(frame.visible.trunk_id))
    finally:
        for name, fn in originals.items():
            setattr(R.Renderer, name, fn)
    for _ in range(10):
        img = renderer.render(sim.route.pose_at(np.array([1.0]))[0], 1.0, 0.0, np.random.default_rng(0)).image
        t0 = time.perf_counter()
        cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 88])
        jpeg.append(time.perf_counter() - t0)
    print(f"\n## One renderer, one process, scene '{scene_name}', {n_frames} frames along the route\n")
    print("| stage | median ms/frame |")
    print("|---|---:|")
    for name in STAGES:
        print(f"| {name.strip('_').replace('_', ' ')} | {1000 * statistics.median(timings[name]):.1f} |")
    print(f"| JPEG encode | {1000 * statistics.median(jpeg):.1f} |")
    med = statistics.median(totals)
    print(f"| **frame total (incl. JPEG)** | **{1000 * med:.1f}** ({1 / med:.1f} frames/s) |")
    print(f"\ntrunks and masts in view per frame: median {statistics.median(visible):.0f}, max {max(visible)}")


def end_to_end(scene_name: str, seconds: float, workers_list: list[int]) -> None:
    print(f"\n## End to end: simulate {seconds:.0f} s of '{scene_name}' to mcap (render + JPEG + bag)\n")
    print("| workers | frames | wall s | frames/s | 10-min run (3000 frames) |")
    print("|---:|---:|---:|---:|---:|")
    for workers in workers_list:
        scene = load_scene(scene_name, {"duration_s": seconds})
        sim = plan_simulation(scene)
        out = Path(tempfile.mkdtemp(prefix="vitrude-bench-"))
        try:
            t0 = time.perf_counter()
            result = write_simulation(sim, out, "mcap", workers=workers)
            wall = time.perf_counter() - t0
        finally:
            shutil.rmtree(out, ignore_errors=True)
        fps = result.n_frames / wall
        print(f"| {workers} | {result.n_frames} | {wall:.1f} | {fps:.1f} | {3000 / fps / 60:.1f} min |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="default")
    parser.add_argument("--frames", type=int, default=60, help="frames for the stage table")
    parser.add_argument("--seconds", type=float, default=120.0, help="simulated seconds for the end-to-end table")
    args = parser.parse_args()
    print(f"machine: {os.cpu_count()} cores; target: >= 20 frames/s at 640x480")
    stage_table(args.scene, args.frames)
    end_to_end(args.scene, args.seconds, [1, 2])


if __name__ == "__main__":
    main()
