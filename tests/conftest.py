"""Shared fixtures: small simulated runs written to real bags in temporary folders."""

from __future__ import annotations

from pathlib import Path

import pytest

from vitrude.sim.scene import SceneConfig, load_scene
from vitrude.sim.simulate import Simulation, SimulationOutputs, plan_simulation, write_simulation

REPO = Path(__file__).resolve().parents[1]
SHARED_REAL = REPO.parent / "shared" / "data" / "real"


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
