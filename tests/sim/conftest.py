"""Fixtures of the sim tests: one real PyBullet world per test module (reset per test)."""
from __future__ import annotations

import pytest

from services.sim.settings import SimSettings
from services.sim.world import SimWorld

SNACKS = ("chocolate", "apple", "granola", "pasta")


@pytest.fixture(scope="module")
def world():
    # Building a world costs ~0.1 s; each test resets it to the seed it needs.
    with SimWorld(SimSettings(record=False)) as w:
        yield w
