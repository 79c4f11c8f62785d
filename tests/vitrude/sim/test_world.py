import numpy as np
import pytest

from vitrude.sim.scene import WorldConfig
from vitrude.sim.world import KIND_MAST, KIND_TRUNK, build_world


def _world(seed=0, **kw):
    return build_world(WorldConfig(**kw), np.random.default_rng(seed))


def test_ground_profile_is_flat_floors_joined_by_banks():
    w = _world()
    cfg = w.config
    p, b, h = cfg.terrace_pitch_m, cfg.bank_width_m, cfg.bank_height_m
    assert w.ground_height_m(0.0) == pytest.approx(0.0)
    assert w.ground_height_m(p) == pytest.approx(h)
    assert w.ground_height_m(2 * p) == pytest.approx(2 * h)
    assert w.ground_height_m(-p) == pytest.approx(-h)
    # the bank rises linearly between the floors and is continuous
    c = np.linspace(p / 2 - b / 2, p / 2 + b / 2, 11)
    z = w.ground_height_m(c)
    assert z == pytest.approx(np.linspace(0, h, 11), abs=1e-9)
    fine = np.linspace(-6, 12, 20001)
    assert np.max(np.abs(np.diff(w.ground_height_m(fine)))) < 0.01


def test_rows_follow_the_contour_with_vines_and_masts():
    w = _world(n_terraces=2, row_length_m=30.0, missing_vine_fraction=0.0)
    pl = w.plants
    assert set(np.unique(pl.row)) == {0, 1, 2, 3}
    for row in range(4):
        sel = pl.row == row
        c = w.contour.c_of(pl.xyz_m[sel, 0], pl.xyz_m[sel, 1])
        assert np.abs(c - w.row_c_m(row)).max() < 0.2  # on the curved row line, with jitter
        trunks = sel & (pl.kind == KIND_TRUNK)
        xs = np.sort(pl.xyz_m[trunks, 0])
        assert np.median(np.diff(xs)) == pytest.approx(w.config.vine_spacing_m, abs=0.05)
        masts = np.sort(pl.xyz_m[sel & (pl.kind == KIND_MAST), 0])
        assert masts[0] < xs[0] and masts[-1] > xs[-1]  # end posts
        assert len(masts) >= 2 + len(xs) // w.config.mast_every_n_vines - 1
    # rows curve: the contour offset spans more than a metre over the rows
    assert np.ptp(w.contour.offset(np.linspace(0, 30, 50))) > 0.5
    assert pl.xyz_m[pl.terrace == 1, 2] == pytest.approx(w.config.bank_height_m)


def test_missing_vines_and_variation():
    w = _world(missing_vine_fraction=0.2)
    pl = w.plants
    trunks = pl.kind == KIND_TRUNK
    n_slots = 2 * w.config.n_terraces * (int(w.config.row_length_m // w.config.vine_spacing_m) + 1)
    assert 0.7 * n_slots < trunks.sum() < 0.9 * n_slots
    assert np.ptp(pl.diameter_m[trunks]) > 0.04 and np.ptp(pl.height_m[trunks]) > 0.15
    assert np.max(np.hypot(*pl.lean_xy[trunks].T)) > 0.05


def test_same_seed_same_world_other_seed_other_world():
    a, b, c = _world(3), _world(3), _world(4)
    assert np.array_equal(a.plants.xyz_m, b.plants.xyz_m)
    assert a.plants.xyz_m.shape != c.plants.xyz_m.shape or not np.allclose(a.plants.xyz_m, c.plants.xyz_m)


def test_stakes_stand_beside_trunks_and_leave_the_rest_of_the_world_as_it_was():
    plain, staked = _world(5), _world(5, stake_fraction=0.7)
    n = len(plain.plants)
    pl = staked.plants
    assert not plain.plants.is_stake.any()
    # trunks, masts and canopy are the world without stakes, with the same ids; stakes come last
    assert np.array_equal(pl.xyz_m[:n], plain.plants.xyz_m) and np.array_equal(pl.ids[:n], plain.plants.ids)
    assert [s.start_xy_m.tolist() for s in staked.canopy] == [s.start_xy_m.tolist() for s in plain.canopy]
    assert np.all(pl.is_stake[n:]) and not pl.is_stake[:n].any()
    trunks = np.nonzero(pl.kind == KIND_TRUNK)[0]
    stakes = np.nonzero(pl.is_stake)[0]
    assert 0.6 * len(trunks) < len(stakes) < 0.8 * len(trunks)
    cfg = staked.config
    gaps = np.hypot(*(pl.xyz_m[stakes, None, :2] - pl.xyz_m[None, trunks, :2]).transpose(2, 0, 1))
    nearest = trunks[np.argmin(gaps, axis=1)]
    gap = gaps.min(axis=1)
    assert np.all(gap >= cfg.stake_offset_m[0] - 0.07) and np.all(gap <= np.hypot(cfg.stake_offset_m[1], 0.1))
    assert np.array_equal(pl.row[stakes], pl.row[nearest]) and np.array_equal(pl.xyz_m[stakes, 2], pl.xyz_m[nearest, 2])
    # along the row, either side of the trunk; thin rods, upright
    side = np.sign(pl.xyz_m[stakes, 0] - pl.xyz_m[nearest, 0])
    assert 0.3 < np.mean(side > 0) < 0.7
    lo, hi = cfg.stake_diameter_m
    assert np.all((pl.diameter_m[stakes] >= lo) & (pl.diameter_m[stakes] <= hi))
    assert np.max(np.hypot(*pl.lean_xy[stakes].T)) <= np.tan(np.radians(2.0)) + 1e-12


def test_stake_settings_are_checked():
    from vitrude.errors import ConfigError

    with pytest.raises(ConfigError, match="stake_fraction"):
        WorldConfig(stake_fraction=1.5)
    with pytest.raises(ConfigError, match="stake_diameter_m"):
        WorldConfig(stake_diameter_m=(0.03, 0.01))
