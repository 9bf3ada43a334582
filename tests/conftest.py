"""Shared fixtures.  Tests run in float32 by default; x64 tests enter
``jax.enable_x64(True)`` themselves."""

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def uniform_cloud(rng, n, d, size=0.3, offset=0.5):
    """A metre-scale cloud away from the origin (like a robot's table scene)."""
    pts = rng.uniform(0.0, size, size=(n, d))
    pts[:, 0] += offset
    return pts
