"""vsph_jax.hostmemory: glibc keeps XLA's freed host buffers, so a compiled function's large temporary
buffer does not come back as fresh pages (page faults) at every call."""
import os
import subprocess
import sys

import pytest

from vsph_jax import hostmemory

# one compiled function with a 64 MiB temporary (a tiled (262144, 64) float32 array, gathered from; XLA's
# memory_analysis: temp 64.0 MiB), called 10 times after 3 warm calls; prints the median of its calls' minor page
# faults (kept, one of the first few calls still meets fresh pages while the heap grows: measured, 15 calls after one
# warm call, 1-2 such calls in each of three processes, all within the first four calls)
_PROBE = """
import os, resource, sys
from vsph_jax.hostmemory import keep_freed_memory
kept = keep_freed_memory()
import jax, jax.numpy as jnp
x = jnp.ones((4096, 8), jnp.float32)
f = jax.jit(lambda x: jnp.sum(jnp.tile(x, (64, 8))[jnp.arange(4096 * 64) % 2048] ** 2, axis=1))
for _ in range(3):  # warm: the heap settles in its first few calls
    jax.block_until_ready(f(x))
faults = []
for _ in range(10):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    jax.block_until_ready(f(x))
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(kept, sorted(faults)[5])
"""


def _probe(keep: str):
    env = dict(os.environ, VSPH_KEEP_FREED_MEMORY=keep)
    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, env=env, timeout=300,
                         check=True).stdout.split()
    return out[-2] == "True", float(out[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_buffers_are_kept_and_not_faulted_in_again():
    """Off (VSPH_KEEP_FREED_MEMORY=0), each call faults the 64 MiB temporary in again (measured 2026-12-18:
    16,386 faults a call, one per 4 KiB page); on, a call faults nothing new (measured: a median of 0)."""
    kept_off, faults_off = _probe("0")
    kept_on, faults_on = _probe("1")
    assert not kept_off and kept_on
    assert faults_off > 8000, faults_off  # the temporary's 16,384 pages, or most of them
    assert faults_on < 500, faults_on


def test_keep_freed_memory_is_idempotent():
    first = hostmemory.keep_freed_memory()
    assert hostmemory.keep_freed_memory() is first
    assert sys.platform.startswith("linux") or not first  # glibc's mallopt only
