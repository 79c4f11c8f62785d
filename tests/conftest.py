"""Shared fixtures: small simulated runs written to real bags in temporary folders."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vitrude.sim.scene import SceneConfig, load_scene
from vitrude.sim.simulate import Simulation, SimulationOutputs, plan_simulation, write_simulation

REPO = Path(__file__).resolve().parents[1]
SHARED_REAL = REPO.parent / "shared" / "data" / "real"


def side_lit_trunk_scene(
    h: int = 240,
    w: int = 160,
    lit: tuple[int, int, int] = (150, 112, 82),
    shadow: tuple[int, int, int] = (52, 40, 30),
    seed: int = 0,
) -> np.ndarray:
    """(h, w, 3) RGB uint8: a smooth grey-green bank (noise 3) behind a 16 px trunk at columns
    72..88 lit from its right: a dark strip 4 px wide on its left (``shadow``), then 12 px of
    spotted bark (``lit``, spots +- 35 grey levels, 2 px wide) about as bright as the bank."""
    rng = np.random.default_rng(seed)
    img = np.empty((h, w, 3), np.float64)
    img[:] = (118, 126, 108)
    img += rng.normal(0, 3, (h, w, 1))
    img[:, 72:76] = shadow
    img[:, 76:88] = np.asarray(lit, np.float64) + np.repeat(rng.normal(0, 35, (h, 6)), 2, axis=1)[:, :, None]
    return np.clip(img, 0, 255).astype(np.uint8)


def tiny_scene(**overrides) -> SceneConfig:
    """The tiny scene, shortened to a few seconds unless told otherwise."""
    data = {"duration_s": 3.0}
    data.update(overrides)
    return load_scene("tiny", data)


@pytest.fixture(scope="session")
def tiny_sim() -> Simulation:
    return plan_simulation(tiny_scene())


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory) -> tuple[Simulation, SimulationOutputs]:
    """3 s of the tiny scene (15 frames) as an mcap bag with its truth."""
    sim = plan_simulation(tiny_scene())
    out = tmp_path_factory.mktemp("tiny_run")
    return sim, write_simulation(sim, out, "mcap", workers=1)


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory):
    """A 4-class patch dataset cut from 40 s of the tiny scene (80 patches per class)."""
    from vitrude.data.simulated import DatasetRecipe, build_simulated_dataset

    recipe = DatasetRecipe(
        name="tiny_4",
        classes=4,
        scene="tiny",
        seed=5,
        duration_s=40.0,
        per_class=80,
        test_per_class=20,
        n_blocks=6,
        test_blocks=1,
    )
    return build_simulated_dataset(recipe, tmp_path_factory.mktemp("sim_cache"), workers=1)
