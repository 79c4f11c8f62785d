"""The trunk axis's column and width on real trunks: vine-trunk-thumbnails' masks (CC BY 4.0;
see ../shared/data/real/README.md) as the truth.

    python benchmarks/real_axis_widths.py [--src THUMBNAILS]

Every thumbnail (all splits) whose mask is one near-vertical trunk 5-38 px wide
(``vitrude.evaluate.mask_trunk_images``: at least 60 rows of a single run, leaning at most
0.25 px per px; the search of +- 20 px takes pairs up to 40 px) is measured as the detector
measures a trunk (``trunk_axis_at``: the edge-pair axis searched +- 20 px about the mask's
median column, over all rows), once per setting. An axis is on the trunk when its column is within half the mask's
width at its lowest band's row; off it, the fit found another object in the search (a stake, a
wire, the next trunk). On the trunk: log(width / mask width) and the column error in mask
widths. No classifier is involved: the column comes from the mask.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from vitrude.detect.detector import GroupingSettings
from vitrude.errors import VitrudeError
from vitrude.evaluate import axes_against_masks, mask_trunk_images

THUMBS = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "vine-trunk-thumbnails"


def measure(thumbnails, grouping: GroupingSettings) -> dict[str, float]:
    """The table's row for one setting: counts, and the width and column statistics of the axes
    on their trunks."""
    found = [a for a in axes_against_masks(thumbnails, grouping) if a is not None]
    on = [(log_ratio, error) for hit, log_ratio, error in found if hit]
    log_ratios, errors = [r for r, _ in on], [e for _, e in on]
    r, e = np.array(log_ratios), np.abs(np.array(errors))
    q1, q2, q3 = np.percentile(r, [25, 50, 75])
    return {
        "thumbnails": len(thumbnails),
        "found": len(found),
        "on": len(on),
        "median": q2,
        "q1": q1,
        "q3": q3,
        "within25": 100 * float(np.mean(np.abs(r) <= np.log(1.25))),
        "col_median": float(np.median(e)),
        "col_quarter": 100 * float(np.mean(e <= 0.25)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--src", type=Path, default=THUMBS, help="vine-trunk-thumbnails' folder")
    args = parser.parse_args()
    try:
        thumbnails = mask_trunk_images(args.src)
    except VitrudeError as err:
        raise SystemExit(f"real_axis_widths: {err}") from None
    if not thumbnails:
        raise SystemExit(f"real_axis_widths: {args.src}: no thumbnail's mask is one trunk 5-38 px wide")
    default = GroupingSettings()
    plain = dataclasses.replace(default, extent_from_texture=False, stake_width_ratio=0.0)
    settings = {
        "edge pair (extent_from_texture off, stake_width_ratio 0)": plain,
        "+ lit side from texture and colour (extent_from_texture)": dataclasses.replace(
            plain, extent_from_texture=True
        ),
        "+ a stake beside a trunk 2 times as wide on the same ground is passed over (stake_width_ratio 2)": (
            dataclasses.replace(plain, stake_width_ratio=2.0)
        ),
        "... the two lowest bands level only (stake_base_gap_px 0)": dataclasses.replace(
            plain, stake_width_ratio=2.0, stake_base_gap_px=0.0
        ),
        "both (the default)": default,
    }
    print(
        "| axis | thumbnails | axis found | on the trunk | log(width / mask) median [quartiles] "
        "| width within 25 % | abs column error (mask widths): median | within 0.25 |"
    )
    print("|---|---:|---:|---:|---|---:|---:|---:|")
    for name, grouping in settings.items():
        m = measure(thumbnails, grouping)
        print(
            f"| {name} | {m['thumbnails']} | {m['found']} | {m['on']} | {m['median']:+.2f} "
            f"[{m['q1']:+.2f}, {m['q3']:+.2f}] | {m['within25']:.0f} % | {m['col_median']:.2f} | {m['col_quarter']:.0f} % |"
        )


if __name__ == "__main__":
    main()
