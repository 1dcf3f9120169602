"""Test configuration: float64 available, strict rank promotion, shared fixtures.

The tolerance table is per dtype; tests that claim float64 round-off use ``TOL``.
"""
import os
import shutil
import tempfile

# Two host devices in every test process, so that test_rollout shards an ensemble over them in the worker itself
# (issue 4) instead of a subprocess that imports everything again; a computation not sharded runs on the first as
# before (measured 2026-12-22: a rollout gradient's compile and run times alike with one device and with two).
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()

# One persistent compilation cache for the whole test run, in a fresh temporary folder: the process that
# starts pytest makes it and removes it at the end; xdist's workers, the CLI's and notebooks' subprocesses
# inherit it through the environment. Most of the suite's time is XLA compiling (measured 2026-12-17: 1,402
# of 2,345 s of test time in backend compiles, 421 s more in tracing and lowering); a program that two tests
# build alike is then compiled once (the same day: 40 hits in the two workers, 26 s of compiling saved; the
# subprocesses' hits not counted). It starts empty every run: nothing from an earlier run or the user's cache.
_OWN_CACHE = "VSPH_TEST_XLA_CACHE" not in os.environ
if _OWN_CACHE:
    os.environ["VSPH_TEST_XLA_CACHE"] = tempfile.mkdtemp(prefix="vsph_jax_test_xla_")
os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ["VSPH_TEST_XLA_CACHE"]
os.environ["VSPH_COMPILATION_CACHE"] = os.environ["VSPH_TEST_XLA_CACHE"]  # the CLI's own setting (test_cli: a tmp one)

from vsph_jax.hostmemory import keep_freed_memory  # noqa: E402

keep_freed_memory()  # as the vsph command and the scripts do: before the first computation of each worker

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_compilation_cache_dir", os.environ["VSPH_TEST_XLA_CACHE"])


def pytest_unconfigure(config):
    if _OWN_CACHE and not hasattr(config, "workerinput"):
        shutil.rmtree(os.environ["VSPH_TEST_XLA_CACHE"], ignore_errors=True)

import jax.numpy as jnp  # noqa: E402
import pytest  # noqa: E402

TOL = {
    jnp.float64: {"roundoff": 1e-10, "rel": 1e-10},
    jnp.float32: {"roundoff": 1e-4, "rel": 1e-4},
}


@pytest.fixture(scope="session")
def tol():
    return TOL
