"""Shared test setup: float64 (via ``import jslug``), a fixed numpy seed, permissive rank promotion."""
import jax
import numpy as np
import pytest

import jslug  # noqa: F401  (enables jax_enable_x64)

jax.config.update("jax_numpy_rank_promotion", "allow")


@pytest.fixture
def rng():
    """A numpy Generator with a fixed seed (and the legacy global seed fixed too)."""
    np.random.seed(12345)
    return np.random.default_rng(12345)


@pytest.fixture(autouse=True)
def _fixed_seed():
    np.random.seed(2024)
    yield
