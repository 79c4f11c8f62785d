import numpy as np
import pytest

from vitrude.sim.render import ID_BACKGROUND, ID_CANOPY
from vitrude.sim.scene import load_scene
from vitrude.sim.simulate import make_renderer, plan_simulation, render_frame


@pytest.fixture(scope="module")
def sim():
    return plan_simulation(load_scene("tiny", {"duration_s": 30.0, "camera": {"compressed": False}}))


@pytest.fixture(scope="module")
def renderer(sim):
    return make_renderer(sim)


def _render(sim, renderer, index):
    from vitrude.sim.simulate import _STREAM_FRAME, rng_for

    stamp = int(sim.frame_stamps_ns[index])
    t = (stamp - sim.start_ns) / 1e9
    pose = sim.route.pose_at(np.array([t]))[0]
    return renderer.render(pose, t, 0.0, rng_for(sim.scene.seed, _STREAM_FRAME, index))


def test_frame_shape_and_content(sim, renderer):
    out = _render(sim, renderer, 20)
    assert out.image.shape == (480, 640, 3) and out.image.dtype == np.uint8
    assert out.ids.shape == (480, 640)
    # sky on top, ground at the bottom, trunks and canopy in between
    top, bottom = out.image[:40].astype(float), out.image[-40:].astype(float)
    assert top[..., 2].mean() > top[..., 0].mean()  # blue sky
    assert np.count_nonzero(out.ids >= 0) > 2000
    assert np.count_nonzero(out.ids == ID_CANOPY) > 10000
    assert np.count_nonzero(out.ids == ID_BACKGROUND) > 50000
    assert bottom.std() > 5  # textured floor, not a flat colour


def test_visible_truth_agrees_with_the_id_buffer(sim, renderer):
    checked = 0
    for index in (5, 20, 60, 110):
        out = _render(sim, renderer, index)
        vis = out.visible
        assert np.all((vis.u_px >= 0) & (vis.u_px < 640))
        assert np.all((vis.occluded_fraction >= 0) & (vis.occluded_fraction <= 1))
        for j in np.nonzero((vis.occluded_fraction < 0.05) & (vis.width_px > 6))[0]:
            v_mid = 0.5 * (vis.v_base_px[j] + vis.v_top_px[j])
            if not 0 <= v_mid < 480:
                continue
            u = int(round(vis.u_px[j]))
            window = out.ids[int(v_mid) - 1 : int(v_mid) + 2, max(u - 1, 0) : u + 2]
            assert vis.trunk_id[j] in window, f"frame {index}: trunk {vis.trunk_id[j]} not at its truth pixel"
            checked += 1
    assert checked >= 10


def test_truth_axis_runs_along_the_rendered_trunk(sim, renderer):
    """u_base_px/u_top_px give the (leaning) axis: at rows near the base and the top of an
    unoccluded trunk its pixels straddle the axis column, not the mid-height one."""
    from vitrude.evaluate import truth_axis_columns

    checked = 0
    for index in (5, 20, 60, 110):
        out = _render(sim, renderer, index)
        vis = out.visible
        for j in np.nonzero((vis.occluded_fraction < 0.05) & (vis.width_px > 8))[0]:
            for frac in (0.15, 0.5, 0.85):
                v = vis.v_base_px[j] + frac * (vis.v_top_px[j] - vis.v_base_px[j])
                if not 0 <= v < 480:
                    continue
                rows = np.zeros(1, [(n, float) for n in ("u_px", "u_base_px", "u_top_px", "v_base_px", "v_top_px")])
                for n in rows.dtype.names:
                    rows[n] = getattr(vis, n)[j]
                u_axis = truth_axis_columns(rows, np.array([v]))[0, 0]
                cols = np.nonzero(out.ids[int(v)] == vis.trunk_id[j])[0]
                if len(cols) < 4:
                    continue  # cordon arm or canopy in front at this row
                assert abs(0.5 * (cols.min() + cols.max()) - u_axis) <= 2.0, f"frame {index}, trunk {vis.trunk_id[j]}"
                checked += 1
    assert checked >= 15


def test_occlusion_is_measured(sim, renderer):
    fractions = np.concatenate([_render(sim, renderer, i).visible.occluded_fraction for i in (10, 30, 50, 70)])
    assert (fractions > 0.5).any() and (fractions < 0.05).any()


def test_same_seed_same_pixels(sim, renderer):
    again = make_renderer(plan_simulation(sim.scene))
    a = render_frame(sim, renderer, 12)
    b = render_frame(sim, again, 12)
    assert np.array_equal(a.image, b.image)
    assert np.array_equal(a.visible.u_px, b.visible.u_px)


def test_camera_profiles_see_vegetation_differently():
    means = {}
    for profile in ("rgb", "noir", "noir-filter"):
        s = plan_simulation(load_scene("tiny", {"duration_s": 5.0, "camera": {"profile": profile}}))
        out = _render(s, make_renderer(s), 10)
        canopy = out.image[out.ids == ID_CANOPY].astype(float)
        means[profile] = canopy.mean(axis=0)
    r, g, b = means["rgb"]
    assert g > r and g > b  # green leaves
    r, g, b = means["noir-filter"]
    assert r > 1.3 * g  # NIR in the red channel: leaves turn orange-red
    r, g, b = means["noir"]
    assert r > means["rgb"][0] + 20  # NIR leaks into red without the filter


def test_motion_blur_smears_when_turning(sim, renderer):
    from vitrude.sim.simulate import _STREAM_FRAME, rng_for

    t = 10.0
    pose = sim.route.pose_at(np.array([t]))[0]
    sharp = renderer.render(pose, t, 0.0, rng_for(1, _STREAM_FRAME, 0)).image.astype(float)
    blurred = renderer.render(pose, t, 1.5, rng_for(1, _STREAM_FRAME, 0)).image.astype(float)
    grad = lambda im: np.abs(np.diff(im.mean(axis=2), axis=1)).mean()  # noqa: E731
    assert grad(blurred) < 0.8 * grad(sharp)


def test_stakes_are_drawn_and_hide_what_is_behind_them_but_are_not_trunks_of_the_truth(sim, renderer):
    from vitrude.sim.render import M_STAKE

    staked = plan_simulation(
        load_scene("tiny", {"duration_s": 30.0, "camera": {"compressed": False}, "world": {"stake_fraction": 0.8}})
    )
    plain_renderer, staked_renderer = renderer, make_renderer(staked)  # the module's plain renderer
    is_stake = staked.world.plants.is_stake
    stake_px = more_hidden = 0
    for index in (5, 20, 60):
        a, b = _render(sim, plain_renderer, index), _render(staked, staked_renderer, index)
        assert np.array_equal(a.visible.trunk_id, b.visible.trunk_id)  # the same trunks listed
        assert np.array_equal(a.visible.u_px, b.visible.u_px)
        assert np.all(b.visible.occluded_fraction >= a.visible.occluded_fraction - 1e-12)
        on_stake = (b.ids >= 0) & is_stake[np.maximum(b.ids, 0)]
        assert np.array_equal(b.labels == M_STAKE, on_stake)
        assert not np.any(a.labels == M_STAKE)
        stake_px += int(on_stake.sum())
        more_hidden += int(np.sum(b.visible.occluded_fraction > a.visible.occluded_fraction + 0.01))
        # where a stake is drawn the picture differs from the plain one
        differs = np.abs(a.image.astype(int) - b.image.astype(int)).max(axis=2) > 0
        assert differs[on_stake].mean() > 0.9
    assert stake_px > 300 and more_hidden >= 1
