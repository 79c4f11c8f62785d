import numpy as np
import pytest

from slam.errors import RecordError
from slam.map_refinement import SplitSettings, null_threshold, passes, split_merged_trunks


def _sightings(rng, centre, first_pose, n_passes, pass_sigma=0.3, per_pass=5):
    """Pose indices and world points of one tree seen on ``n_passes`` passes 100 poses apart:
    each pass's mean moved by ``pass_sigma`` (m), each sighting by 5 cm about it."""
    index, points = [], []
    for k in range(n_passes):
        offset = rng.normal(0.0, pass_sigma, 2)
        for j in range(per_pass):
            index.append(first_pose + 100 * k + j)
            points.append(np.asarray(centre) + offset + rng.normal(0.0, 0.05, 2))
    return index, points


def _map(rng, merged_apart_m):
    """20 single trees (ids 0-19, 5-8 passes) and one trunk (id 20) holding two trees
    ``merged_apart_m`` apart, 7 passes each, interleaved in time."""
    ids, index, points, truth = [], [], [], []
    for t in range(20):
        i, p = _sightings(rng, (10.0 * t, 0.0), 0, 5 + t % 4)
        ids += [t] * len(i)
        truth += [t] * len(i)
        index += i
        points += p
    for tree, (x, first) in enumerate([(0.0, 50), (merged_apart_m, 1050)]):
        i, p = _sightings(rng, (x, 30.0), first, 7)
        ids += [20] * len(i)
        truth += [100 + tree] * len(i)
        index += i
        points += p
    return np.array(ids), np.array(index), np.array(points), np.array(truth)


def test_a_trunk_holding_two_trees_is_split_along_its_passes():
    rng = np.random.default_rng(0)
    ids, index, points, truth = _map(rng, 1.5)
    result = split_merged_trunks(ids, index, points)
    assert result.pass_sigma_m == pytest.approx(0.3, rel=0.3)
    merged = [s for s in result.splits if s[0] == 20]
    assert len(merged) == 1, result.splits
    two = truth >= 100
    # each tree's sightings under one id, the two ids different
    for tree in (100, 101):
        assert len(np.unique(result.trunk_ids[truth == tree])) == 1
    assert len(np.unique(result.trunk_ids[two])) == 2
    # single trees: at most one false split among 20 (1 % each by design)
    assert len(result.splits) - 1 <= 1
    assert np.mean(result.trunk_ids[~two] == ids[~two]) >= 0.9


def test_two_trees_closer_than_the_pass_scatter_stay_one_trunk():
    rng = np.random.default_rng(1)
    ids, index, points, truth = _map(rng, 0.2)
    result = split_merged_trunks(ids, index, points)
    assert not [s for s in result.splits if s[0] == 20]


def test_passes_and_the_null_threshold():
    groups = passes(np.array([5, 1, 2, 40, 41, 100]), gap=25)
    assert [g.tolist() for g in groups] == [[1, 2, 0], [3, 4], [5]]  # indices, in time order
    # the threshold grows with the number of passes (more ways to split) and is deterministic
    s = SplitSettings()
    assert null_threshold(4, s) < null_threshold(12, s) < null_threshold(24, s)
    assert null_threshold(8, s) == null_threshold(8, s)
    # a heavy tail in the map's own pass scatter (10 % of passes 6 sigma out) raises the bar
    heavy = (0.8,) * 90 + (6.0,) * 10
    assert null_threshold(8, s, heavy) > 1.2 * null_threshold(8, s)
    with pytest.raises(RecordError):
        split_merged_trunks(np.array([0, 0]), np.array([1]), np.zeros((2, 2)))
