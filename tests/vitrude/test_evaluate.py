import numpy as np
import pytest

from vitrude.evaluate import (
    InstanceScores,
    detection_rows_truth_ids,
    detection_truth_ids,
    seen_trunks,
    truth_axis_columns,
    truth_widths_px,
)

_COLUMNS = ("u_px", "v_base_px", "v_top_px", "width_px", "occluded_fraction", "u_base_px", "u_top_px")


def _rows(*trunks):
    rows = np.zeros(len(trunks), [(n, float) for n in _COLUMNS])
    for i, t in enumerate(trunks):
        for n, v in zip(_COLUMNS, t, strict=True):
            rows[n][i] = v
    return rows


def test_a_detection_on_a_near_trunk_is_not_taken_by_a_hidden_one_behind_it():
    # near trunk at 100 (required), a far one hidden behind it at 101, one half hidden at 140
    rows = _rows(
        (100, 400, 100, 20, 0.0, 100, 100),
        (101, 250, 200, 4, 1.0, 101, 101),
        (140, 250, 200, 4, 0.5, 140, 140),
    )
    required = np.array([True, False, False])
    s = InstanceScores()
    s.add_frame(np.array([101.0, 140.5, 300.0]), rows["u_px"], rows["width_px"], required, seen_trunks(rows))
    assert (s.detections, s.detections_matched, s.required, s.required_matched) == (3, 2, 1, 1)
    # without the 'seen' rule the hidden trunk would explain the first detection (old behaviour)
    old = InstanceScores()
    old.add_frame(np.array([101.0]), rows["u_px"], rows["width_px"], np.array([True, False, False]))
    assert old.required_matched == 1  # required trunks are matched first in any case


def test_one_detection_matches_one_trunk():
    rows = _rows((100, 400, 100, 20, 0.0, 100, 100))
    s = InstanceScores()
    s.add_frame(np.array([99.0, 102.0]), rows["u_px"], rows["width_px"], np.array([True]), seen_trunks(rows))
    assert s.detections_matched == 1 and s.precision == 0.5 and s.recall == 1.0


def test_leaning_trunks_are_scored_at_the_detection_row():
    # axis from (u 90, v 400) at the base to (u 130, v 100) at the top; mid-height column 110
    rows = _rows((110, 400, 100, 10, 0.0, 90, 130))
    at = truth_axis_columns(rows, np.array([400.0, 250.0, np.nan]))
    np.testing.assert_allclose(at[:, 0], [90.0, 110.0, 110.0])
    s = InstanceScores()
    s.add_frame(np.array([91.0]), truth_axis_columns(rows, np.array([400.0])), rows["width_px"], np.array([True]))
    assert s.required_matched == 1
    s = InstanceScores()
    s.add_frame(np.array([91.0]), rows["u_px"], rows["width_px"], np.array([True]))  # at mid-height: 19 px off
    assert s.required_matched == 0


def test_each_detection_gets_the_seen_trunk_whose_axis_is_nearest_within_half_its_width():
    def frame(*trunks):  # (trunk id, u, width, occluded, u at the base, u at the top)
        rows = np.zeros(len(trunks), [(n, float) for n in ("trunk_id", *_COLUMNS)])
        for i, (tid, u, w, occ, ub, ut) in enumerate(trunks):
            rows[i] = (tid, u, 400, 100, w, occ, ub, ut)
        return rows

    visible = {
        10: frame((7, 100, 20, 0.0, 100, 100), (8, 112, 6, 0.95, 112, 112)),  # 8: hidden
        20: frame((9, 110, 10, 0.0, 90, 130)),  # leaning: u 90 at the base row 400
    }
    empty = frame()[:0]
    ids = detection_truth_ids(
        np.array([10, 10, 10, 20, 20, 30]),
        np.array([109.0, 95.0, 140.0, 91.0, 110.0, 50.0]),
        np.array([np.nan, np.nan, np.nan, 400.0, 400.0, np.nan]),
        visible,
        empty,
    )
    # 109: 7 (the hidden 8 is nearer but not seen); 95: 7; 140: beyond half a width; 91 at
    # the base row: 9's axis there; 110 at the base row: 20 px off its axis; stamp 30: no truth
    assert ids.tolist() == [7, 7, -1, 9, -1, -1]


def test_a_detections_files_rows_are_paired_by_their_columns_and_without_v_px_at_mid_height():
    rows = np.zeros(1, [(n, float) for n in ("trunk_id", *_COLUMNS)])
    rows[0] = (9, 110, 400, 100, 10, 0.0, 90, 130)  # leaning: u 90 at the base row 400, 110 at mid-height
    visible, empty = {20: rows}, rows[:0]
    with_v = np.array([(20, 91.0, 400.0), (20, 110.0, 400.0)], [("stamp_ns", int), ("u_px", float), ("v_px", float)])
    without_v = np.array([(20, 91.0), (20, 110.0)], [("stamp_ns", int), ("u_px", float)])
    assert detection_rows_truth_ids(with_v, visible, empty).tolist() == [9, -1]
    assert detection_rows_truth_ids(without_v, visible, empty).tolist() == [-1, 9]


def test_a_detections_true_width_is_its_true_trunks_in_its_own_frame():
    def frame(*trunks):  # (trunk id, width px)
        rows = np.zeros(len(trunks), [(n, float) for n in ("trunk_id", *_COLUMNS)])
        for i, (tid, w) in enumerate(trunks):
            rows[i] = (tid, 100, 400, 100, w, 0.0, 100, 100)
        return rows

    visible = {10: frame((7, 20.0), (8, 6.0)), 20: frame((7, 25.0))}  # trunk 7 nearer in frame 20
    widths = truth_widths_px(np.array([10, 10, 20, 20]), np.array([8, 7, 7, -1]), visible)
    np.testing.assert_array_equal(widths[:3], [6.0, 20.0, 25.0])
    assert np.isnan(widths[3])  # no true trunk


def _mask(h=100, w=60, left=20, width=10, slope=0.0):
    mask = np.zeros((h, w), bool)
    for v in range(h):
        a = int(round(left + slope * v))
        mask[v, a : a + width] = True
    return mask


def test_a_masks_trunk_is_read_row_by_row_where_it_is_one_run():
    from vitrude.evaluate import MaskTrunk

    mask = _mask()
    mask[10, 40:45] = True  # a second run in row 10: that row is left out
    trunk = MaskTrunk.of(mask)
    assert trunk is not None and len(trunk.rows) == 99 and 10 not in trunk.rows
    assert np.all(trunk.centres_px == 24.5) and np.all(trunk.widths_px == 10)
    assert MaskTrunk.of(_mask(slope=0.3)) is None  # leans too far
    assert MaskTrunk.of(_mask(h=50)) is None  # too few rows


def test_an_axis_is_scored_against_the_masks_width_and_column():
    from vitrude.evaluate import MaskTrunk

    trunk = MaskTrunk.of(_mask())
    on, log_ratio, error = trunk.against(26.5, 80.0, 20.0, 5.0)
    assert on and log_ratio == pytest.approx(np.log(0.5)) and error == pytest.approx(0.2)
    assert not trunk.against(30.5, 80.0, 20.0, 10.0)[0]  # 6 px off a 10 px trunk: another object


def test_the_axis_finds_the_real_trunks_of_the_thumbnail_masks():
    """Real trunks (vine-trunk-thumbnails, CC BY 4.0): the detector's axis searched about each
    mask's column lands on the trunk and measures its width (benchmarks/real_axis_widths.py,
    the default settings: 93 of 100 found, 79 on the trunk, widths -0.19 in log median,
    columns 0.09 widths off; the bounds fail with 'bright' pairs, without the blur, without
    the width tolerance or without the stake test, 73 on the trunk)."""
    from tests.conftest import SHARED_REAL
    from vitrude.evaluate import axes_against_masks, mask_trunk_images

    thumbnails = mask_trunk_images(SHARED_REAL / "vine-trunk-thumbnails")
    assert len(thumbnails) == 100
    scored = [a for a in axes_against_masks(thumbnails) if a is not None]
    on = [(r, e) for hit, r, e in scored if hit]
    assert len(scored) >= 88 and len(on) >= 77
    assert np.median([r for r, _ in on]) >= -0.3
    assert np.median([abs(e) for _, e in on]) <= 0.12


def test_a_folder_without_thumbnails_is_one_error_naming_it(tmp_path):
    from vitrude.errors import VitrudeError
    from vitrude.evaluate import mask_trunk_images

    (tmp_path / "train").mkdir()
    (tmp_path / "train" / "notes.txt").write_text("no images here")
    with pytest.raises(VitrudeError, match=f"{tmp_path}: no thumbnails"):
        mask_trunk_images(tmp_path)
