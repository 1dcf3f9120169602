"""Test configuration: float64 available, strict rank promotion, shared fixtures.

The tolerance table is per dtype; tests that claim float64 round-off use ``TOL``.
"""
import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
# the CLI's persistent compilation cache stays out of the user's home in tests (test_cli tests it in a tmp folder)
os.environ.setdefault("VSPH_COMPILATION_CACHE", "off")

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import jax.numpy as jnp  # noqa: E402
import pytest  # noqa: E402

TOL = {
    jnp.float64: {"roundoff": 1e-10, "rel": 1e-10},
    jnp.float32: {"roundoff": 1e-4, "rel": 1e-4},
}


@pytest.fixture(scope="session")
def tol():
    return TOL
