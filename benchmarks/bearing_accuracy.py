"""Bearings and flat-ground ranges of `vitrude detect` against a simulated run's truth.

    vitrude detect RUN/default.mcap --model MODEL --out DET --truth RUN/truth
    python benchmarks/bearing_accuracy.py --detections DET/detections.csv --run RUN

Each detection is paired with the seen trunk (visible.csv, at most 90 % hidden) whose axis at
the detection's row is nearest its column, within half the trunk's width; its true bearing and
range are from the true base pose at the frame's stamp (truth/trajectory.tum, interpolated) to
the trunk's base (truth/trunks.csv). Prints medians, robust sigmas (1.4826 MAD) and tails, and
the errors in units of the sigma written to detections.csv; the bearings also by the trunk's
true distance, and bearings and widths by the robot's heading (the light turns with it).
Where detections.csv has them, the same for the bearings and ranges from the camera centre
(camera_bearing_rad, camera_range_m: the bag's mount).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np


def main() -> None:
    from slam.io import read_tum
    from vitrude.evaluate import detection_rows_truth_ids
    from vitrude.pipeline import camera_of_bag
    from vitrude.sim.simulate import read_truth_trunks, read_visible_by_stamp
    from vitrude.sim.truth_bearings import poses_at

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--detections", type=Path, required=True)
    parser.add_argument("--run", type=Path, required=True, help="the simulated run (its truth/ folder is read)")
    args = parser.parse_args()
    det = np.genfromtxt(args.detections, delimiter=",", names=True, dtype=None, encoding="utf-8")
    truth_dir = args.run / "truth"
    visible, empty = read_visible_by_stamp(truth_dir)
    ids, xy = read_truth_trunks(truth_dir)
    trunk_xy = {int(i): (float(x), float(y)) for i, (x, y) in zip(ids, xy, strict=True)}
    poses = poses_at(read_tum(truth_dir / "trajectory.tum"), det["stamp_ns"].astype(np.int64))
    true_ids = detection_rows_truth_ids(det, visible, empty)
    print(f"{args.detections}: {len(det)} detections")
    _table("from base_link (bearing_rad, range_m)", det, poses, true_ids, trunk_xy, (0.0, 0.0), "")
    _by_heading(det, poses, true_ids, trunk_xy, visible)
    if "camera_bearing_rad" in (det.dtype.names or ()):
        camera = camera_of_bag(next(args.run.glob("*.mcap")), None)
        mount = (float(camera.mount.x_m), float(camera.mount.y_m))
        _table(
            f"from the camera centre, {mount} m in base_link (camera_*)",
            det,
            poses,
            true_ids,
            trunk_xy,
            mount,
            "camera_",
        )


def _table(title, det, poses, true_ids, trunk_xy, origin_xy, prefix: str) -> None:
    """The errors of the ``prefix`` columns against the true bearing and range from
    ``origin_xy`` (base frame) at the true pose, by the trunk's true distance from there."""
    ranges, range_sigmas = det[f"{prefix}range_m"], det[f"{prefix}range_sigma_m"]
    every_err, every_range = _bearing_errors(det, poses, true_ids, trunk_xy, origin_xy, prefix)
    paired = np.isfinite(every_err)
    b_err, b_range = every_err[paired], every_range[paired]
    b_norm = b_err / det["sigma_rad"][paired]
    ranged = paired & np.isfinite(ranges)
    r_true = every_range[ranged]
    r_err = ranges[ranged] - r_true
    r_norm = r_err / range_sigmas[ranged]
    print()
    print(f"{title}: {len(b_err)} matched to a seen trunk, {len(r_err)} with a range")
    print()
    print(
        "| quantity | n | median error | robust sigma | 90 % of abs within | abs error / written sigma: median, 90 % |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    bands = (("", np.ones(len(b_err), bool)),) + tuple(
        (f", true range {lo:g}-{hi:g} m" if hi < 1e9 else f", true range >= {lo:g} m", (b_range >= lo) & (b_range < hi))
        for lo, hi in ((0.0, 2.0), (2.0, 4.0), (4.0, 8.0), (8.0, 1e9))
    )
    for band, sel in bands:  # the whole, then by the trunk's distance (near ones: the mount offset)
        if np.any(sel):
            e, n = b_err[sel], b_norm[sel]
            print(
                f"| bearing (deg){band} | {int(sel.sum())} | {math.degrees(np.median(e)):+.2f} | "
                f"{math.degrees(_robust_sigma(e)):.2f} | {math.degrees(np.quantile(np.abs(e), 0.9)):.2f} | "
                f"{np.median(np.abs(n)):.2f}, {np.quantile(np.abs(n), 0.9):.2f} |"
            )
    for lo, hi in ((0.0, 4.0), (4.0, 8.0), (8.0, 1e9)):
        sel = (r_true >= lo) & (r_true < hi)
        if np.any(sel):
            label = f"range (m), true {lo:g}-{hi:g} m" if hi < 1e9 else f"range (m), true >= {lo:g} m"
            print(
                f"| {label} | {int(sel.sum())} | {np.median(r_err[sel]):+.2f} | {_robust_sigma(r_err[sel]):.2f} | "
                f"{np.quantile(np.abs(r_err[sel]), 0.9):.2f} | {np.median(np.abs(r_norm[sel])):.2f}, "
                f"{np.quantile(np.abs(r_norm[sel]), 0.9):.2f} |"
            )


def _bearing_errors(det, poses, true_ids, trunk_xy, origin_xy, prefix: str) -> tuple[np.ndarray, np.ndarray]:
    """(n,) each row's ``prefix`` bearing error (rad) against the true bearing from ``origin_xy``
    (base frame) at the true pose, and the trunk's true distance from there (m); NaN where the
    row has no bearing or no true trunk."""
    bearings = det[f"{prefix}bearing_rad"]
    err, distance = np.full(len(det), np.nan), np.full(len(det), np.nan)
    for k in np.flatnonzero(np.isfinite(bearings) & (true_ids >= 0)):
        x, y, yaw = poses[k]
        ox = x + math.cos(yaw) * origin_xy[0] - math.sin(yaw) * origin_xy[1]
        oy = y + math.sin(yaw) * origin_xy[0] + math.cos(yaw) * origin_xy[1]
        tx, ty = trunk_xy[int(true_ids[k])]
        err[k] = math.remainder(bearings[k] - (math.atan2(ty - oy, tx - ox) - yaw), 2 * math.pi)
        distance[k] = math.hypot(tx - ox, ty - oy)
    return err, distance


def _by_heading(det, poses, true_ids, trunk_xy, visible) -> None:
    """The base_link bearings' errors and the widths' (log measured / true width in px, from
    visible.csv) by the robot's true heading in the world (within 45 deg of east, north, west,
    south): the light on the trunks turns with it (lit trunks look narrow, their axes move)."""
    from vitrude.evaluate import truth_widths_px

    heading = np.full(len(det), "", dtype=object)
    for name, centre in (("east", 0.0), ("north", 90.0), ("west", 180.0), ("south", -90.0)):
        off = np.abs(np.remainder(np.degrees(poses[:, 2]) - centre + 180.0, 360.0) - 180.0)
        heading[off <= 45.0] = name
    b_err, dist = _bearing_errors(det, poses, true_ids, trunk_xy, (0.0, 0.0), "")
    true_px = truth_widths_px(det["stamp_ns"].astype(np.int64), true_ids, visible)
    with np.errstate(divide="ignore", invalid="ignore"):
        log_w = np.where(det["width_px"] > 0, np.log(det["width_px"] / true_px), np.nan)
    print()
    print(
        "by the robot's true heading: bearing robust sigma (median) in deg by the true range; width log(measured / true)"
    )
    print()
    print("| heading | n | 0-4 m | 4-8 m | >= 8 m | width: median | 5 %, 95 % |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name in ("east", "north", "west", "south"):
        sel = (heading == name) & np.isfinite(b_err)
        if not np.any(sel):
            continue
        cells = []
        for lo, hi in ((0.0, 4.0), (4.0, 8.0), (8.0, 1e9)):
            e = b_err[sel & (dist >= lo) & (dist < hi)]
            cells.append(f"{math.degrees(_robust_sigma(e)):.2f} ({math.degrees(np.median(e)):+.2f})" if len(e) else "-")
        w = log_w[sel & np.isfinite(log_w)]
        width = f"{np.median(w):+.2f} | {np.quantile(w, 0.05):+.2f}, {np.quantile(w, 0.95):+.2f}" if len(w) else "- | -"
        print(f"| {name} | {int(sel.sum())} | {' | '.join(cells)} | {width} |")


def _robust_sigma(x: np.ndarray) -> float:
    return float(1.4826 * np.median(np.abs(x - np.median(x))))


if __name__ == "__main__":
    main()
