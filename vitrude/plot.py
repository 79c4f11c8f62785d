"""Pictures: top views of scenes and runs, annotated frames. matplotlib with the Agg backend.

Plot functions take plain arrays and records (never gtsam or sklearn objects) and write PNGs
atomically (temporary name, then rename).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from vitrude.sim.simulate import Simulation


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path, dpi: int = 110) -> None:
    """Save a matplotlib figure to ``path`` via a temporary file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    fig.savefig(tmp, dpi=dpi, bbox_inches="tight")
    os.replace(tmp, path)


def save_image(path: Path, rgb: NDArray[np.uint8]) -> None:
    """Write an (H, W, 3) RGB image as PNG (or JPEG by suffix), atomically."""
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    if not cv2.imwrite(str(tmp), np.ascontiguousarray(rgb[:, :, ::-1])):
        raise OSError(f"cannot write {path}")
    os.replace(tmp, path)


def annotate_truth(rgb: NDArray[np.uint8], visible, max_occluded: float = 0.5) -> NDArray[np.uint8]:
    """A copy of ``rgb`` with each visible trunk's axis column (green, or orange when more than
    ``max_occluded`` of it is hidden) from its top to its base row, and its id."""
    import cv2

    out = np.ascontiguousarray(rgb.copy())
    h = out.shape[0]
    for j in range(len(visible.trunk_id)):
        u = int(round(visible.u_px[j]))
        v0 = int(np.clip(visible.v_top_px[j], 0, h - 1))
        v1 = int(np.clip(visible.v_base_px[j], 0, h - 1))
        hidden = visible.occluded_fraction[j] > max_occluded
        colour = (255, 150, 0) if hidden else (40, 255, 40)
        cv2.line(out, (u, v0), (u, v1), colour, 1)
        cv2.circle(out, (u, v1), 3, colour, 1)
        if visible.width_px[j] > 6:
            cv2.putText(
                out, str(int(visible.trunk_id[j])), (u + 3, max(v0, 10) + 10), cv2.FONT_HERSHEY_PLAIN, 0.8, colour, 1
            )
    return out


WINDOW_COLOURS = {"sky": (230, 40, 40), "trunk": (40, 220, 40), "floor": (40, 90, 255)}


def annotate_windows(rgb: NDArray[np.uint8], windows, classes: tuple[str, ...], detections=()) -> NDArray[np.uint8]:
    """The paper's Fig. 7: window rectangles coloured by class (red sky, green trunk, blue
    floor; others not drawn), and a yellow line on each detected trunk axis (a cross where its column
    was measured, a circle at its base row)."""
    import cv2

    out = np.ascontiguousarray(rgb.copy())
    h, w = out.shape[:2]
    from vitrude.detect.keypoints import WINDOW_HEIGHT_PX, WINDOW_WIDTH_PX

    for (top, left), cls in zip(windows.corners_rc, windows.classes, strict=True):
        colour = WINDOW_COLOURS.get(classes[int(cls)])
        if colour is not None:
            cv2.rectangle(
                out,
                (int(left), int(top)),
                (int(left) + WINDOW_WIDTH_PX - 1, int(top) + WINDOW_HEIGHT_PX - 1),
                colour,
                1,
            )
    for d in detections:
        u = int(round(d.u_px))
        cv2.line(out, (u, 0), (u, h - 1), (255, 230, 0), 1)
        if d.v_px is not None:  # where the column was measured on the fitted axis
            cv2.drawMarker(out, (u, int(d.v_px)), (255, 230, 0), cv2.MARKER_TILTED_CROSS, 9, 2)
        if d.v_base_px is not None:
            cv2.circle(out, (u, int(d.v_base_px)), 4, (255, 230, 0), 2)
    return out


def dead_reckoning_in_map(odom_xyyaw: NDArray[np.float64], start_pose_map: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, 3) odometry poses (odom frame, starting at the origin) placed at the true start pose."""
    c, s = np.cos(start_pose_map[2]), np.sin(start_pose_map[2])
    xy = odom_xyyaw[:, :2] @ np.array([[c, s], [-s, c]]) + start_pose_map[:2]
    return np.column_stack([xy, odom_xyyaw[:, 2] + start_pose_map[2]])


def plot_scene_top_view(sim: Simulation, path: Path, title: str | None = None) -> None:
    """Top view of a simulated run: terraces, trunks, masts, the route, dead reckoning, GNSS."""
    from vitrude.sim.world import KIND_MAST, KIND_TRUNK

    plt = _pyplot()
    world = sim.world
    cfg = world.config
    truth = sim.truth.poses_xyyaw
    xmin, xmax, ymin, ymax = world.extent_xy_m
    fig, ax = plt.subplots(figsize=(13, 5.2))
    xs = np.linspace(xmin - 6, xmax + 6, 300)
    # terraces: floor bands and banks, coloured by height
    for k in range(cfg.n_terraces):
        c_lo = world.alley_c_m(k) - cfg.terrace_pitch_m / 2 + cfg.bank_width_m / 2
        c_hi = world.alley_c_m(k) + cfg.terrace_pitch_m / 2 - cfg.bank_width_m / 2
        f = world.contour.offset(xs)
        ax.fill_between(xs, f + c_lo, f + c_hi, color=plt.cm.YlGn(0.15 + 0.12 * k), lw=0, zorder=0)
        ax.fill_between(xs, f + c_hi, f + c_hi + cfg.bank_width_m, color="#b89f7a", lw=0, zorder=0)
        ax.text(
            xmin - 5.5,
            float(world.contour.offset(xmin - 5.5)) + world.alley_c_m(k),
            f"terrace {k}\n+{k * cfg.bank_height_m:.1f} m",
            fontsize=7,
            va="center",
            color="#555",
        )
    pl = world.plants
    trunk, mast = pl.kind == KIND_TRUNK, pl.kind == KIND_MAST
    ax.scatter(pl.xyz_m[trunk, 0], pl.xyz_m[trunk, 1], s=7, c="#6b3e1f", label=f"vine trunks ({trunk.sum()})", zorder=3)
    ax.scatter(
        pl.xyz_m[mast, 0],
        pl.xyz_m[mast, 1],
        s=16,
        marker="s",
        c="#777",
        label=f"masts ({mast.sum()})",
        zorder=3,
    )
    if pl.is_stake.any():
        stake = pl.is_stake
        ax.scatter(pl.xyz_m[stake, 0], pl.xyz_m[stake, 1], s=2, c="#222", label=f"stakes ({stake.sum()})", zorder=3)
    ax.plot(
        truth[:, 0],
        truth[:, 1],
        "-",
        color="#1f5fbf",
        lw=1.6,
        label=f"route, truth ({sim.route.length_m:.0f} m)",
        zorder=4,
    )
    ax.plot(*truth[0, :2], "o", color="#1f5fbf", ms=7, zorder=5)
    ax.annotate("start", truth[0, :2], xytext=(-28, -14), textcoords="offset points", fontsize=8, color="#1f5fbf")
    dr = dead_reckoning_in_map(sim.odometry.poses_xyyaw, truth[0])
    final_err = float(np.hypot(*(dr[-1, :2] - truth[-1, :2])))
    ax.plot(
        dr[:, 0],
        dr[:, 1],
        "--",
        color="#d62728",
        lw=1.1,
        label=f"wheel odometry (end error {final_err:.1f} m)",
        zorder=4,
    )
    if sim.gnss is not None:
        ok = sim.gnss.status >= 0
        err = np.hypot(*(sim.gnss.xy_m[ok] - sim.route.pose_at((sim.gnss.stamps_ns[ok] - sim.start_ns) / 1e9)[:, :2]).T)
        ax.scatter(
            sim.gnss.xy_m[ok, 0],
            sim.gnss.xy_m[ok, 1],
            s=10,
            marker="x",
            c="#ff8c00",
            lw=0.8,
            label=f"GNSS fixes (median error {np.median(err):.1f} m, {100 * (~ok).mean():.0f}% no fix)",
            zorder=4,
        )
    ax.set_aspect("equal")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north, uphill (m)")
    ax.set_title(
        title
        or f"scene '{sim.scene.name}' (seed {sim.scene.seed}): {cfg.n_terraces} terraces, rows of {cfg.row_length_m:.0f} m"
    )
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=3, fontsize=8, frameon=False)
    ax.set_xlim(xmin - 7, xmax + 6)
    ax.grid(alpha=0.25)
    save_figure(fig, path)
    plt.close(fig)


def plot_localization(
    path: Path,
    estimate_xy: NDArray[np.float64],
    trunk_map_xy: NDArray[np.float64],
    dead_reckoning_xy: NDArray[np.float64],
    title: str | None = None,
    truth_xy: NDArray[np.float64] | None = None,
    true_trunks_xy: NDArray[np.float64] | None = None,
    required_trunks_xy: NDArray[np.float64] | None = None,
    estimate_aligned: bool = True,
) -> None:
    """Top view of a localized run: (N, 2) estimated trajectory, (M, 2) trunk map and (K, 2)
    dead reckoning (all already aligned on the truth when one is given; the estimate not with
    ``estimate_aligned`` False: localized against a map in the truth's frame), with the true
    trajectory, the true trunks and the ones a map should have when given. The view is the
    route plus 8 m, so far-off trunks do not shrink it."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(11, 7))
    aligned = " (aligned)" if truth_xy is not None else ""
    if true_trunks_xy is not None:
        ax.scatter(true_trunks_xy[:, 0], true_trunks_xy[:, 1], s=4, c="0.75", label="trunks (truth)")
    if required_trunks_xy is not None:
        ax.scatter(required_trunks_xy[:, 0], required_trunks_xy[:, 1], s=6, c="0.4", label="trunks a map should have")
    if truth_xy is not None:
        ax.plot(truth_xy[:, 0], truth_xy[:, 1], c="k", lw=1.0, label="truth")
    ax.plot(dead_reckoning_xy[:, 0], dead_reckoning_xy[:, 1], c="tab:orange", lw=0.8, label="dead reckoning" + aligned)
    label = "estimate" + (aligned if estimate_aligned else " (in the map's frame)")
    ax.plot(estimate_xy[:, 0], estimate_xy[:, 1], c="tab:blue", lw=0.9, ls="--", label=label)
    if len(trunk_map_xy):
        ax.scatter(trunk_map_xy[:, 0], trunk_map_xy[:, 1], s=12, marker="x", c="tab:red", label="trunk map")
    route = truth_xy if truth_xy is not None else estimate_xy
    lo, hi = route.min(axis=0) - 8.0, route.max(axis=0) + 8.0
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    _finish_plot(fig, ax, path, "x (m)", "y (m)", title)


def plot_heading_errors(
    path: Path,
    curves: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]],
    title: str | None = None,
    turns_m: Sequence[tuple[float, float]] = (),
) -> None:
    """The heading error of each estimate over consecutive segments of the true path:
    ``curves`` maps a label to ((n,) where each segment starts along the path, m; (n,) the
    error of its heading change over the segment, deg), drawn as steps with the RMS in the label;
    ``turns_m``: (start, end) stretches of the path shaded (the headland turns), m."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(11, 3.6))
    for k, (a, b) in enumerate(turns_m):
        ax.axvspan(a, b, color="0.9", lw=0, label="turning" if k == 0 else None)
    for label, (start_m, error_deg) in curves.items():
        rms = float(np.sqrt(np.mean(error_deg**2))) if len(error_deg) else float("nan")
        if len(start_m) > 1:  # the last segment drawn to its end, as long as the one before
            start_m = np.append(start_m, 2 * start_m[-1] - start_m[-2])
            error_deg = np.append(error_deg, error_deg[-1])
        ax.step(start_m, error_deg, where="post", lw=0.9, label=f"{label} (RMS {rms:.3f} deg)")
    ax.axhline(0.0, c="0.6", lw=0.6)
    _finish_plot(fig, ax, path, "along the true path (m)", "heading error per segment (deg)", title)


def plot_position_errors(
    path: Path,
    curves: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]],
    title: str | None = None,
    marks_s: Sequence[tuple[float, str]] = (),
) -> None:
    """The position error of each estimate over time, on a log scale: ``curves`` maps a label
    to ((n,) time into the run, s; (n,) the distance to the truth, m); ``marks_s``: (time,
    label) drawn as vertical lines (a slip, say)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(11, 3.6))
    labelled: set[str] = set()  # a label once in the legend
    for at_s, mark in marks_s:
        ax.axvline(at_s, c="0.5", lw=0.8, ls="--", label=None if mark in labelled else mark)
        labelled.add(mark)
    for label, (t_s, error_m) in curves.items():
        ax.plot(t_s, np.maximum(error_m, 1e-3), lw=0.9, label=label)
    ax.set_yscale("log")
    _finish_plot(fig, ax, path, "time into the run (s)", "position error (m)", title)


def _finish_plot(fig, ax, path: Path, xlabel: str, ylabel: str, title: str | None) -> None:
    """Axis labels, the legend beside the axes, the title when given; then saved."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    if title:
        ax.set_title(title)
    save_figure(fig, path)
