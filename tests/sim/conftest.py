"""Simulated scenes shared by the simulator tests: a few of each recipe, with the worlds behind them."""

from __future__ import annotations

import pytest

from ofmpnet.data import Scene
from ofmpnet.sim.world import RECIPES, World, generate_worlds


@pytest.fixture(scope="session")
def sim_worlds() -> list[tuple[Scene, World]]:
    """(scene, world) pairs: 8 of the default recipe, 6 of junctions only (signals and stop signs)."""
    pairs = list(generate_worlds(5, "training", range(8), RECIPES["default"]))
    return pairs + list(generate_worlds(6, "training", range(6), RECIPES["junctions"]))
