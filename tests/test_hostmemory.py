"""vsph_jax.hostmemory: glibc keeps XLA's freed host buffers, so a compiled function's large temporary
buffer does not come back as fresh pages (page faults) at every call."""
import os
import subprocess
import sys

import pytest

from vsph_jax import hostmemory

# one compiled function with a 64 MiB temporary (a tiled (262144, 64) float32 array, gathered from; XLA's
# memory_analysis: temp 64.0 MiB), called 30 times after 3 warm calls; prints how many of those calls met fresh
# pages (over 1,000 minor page faults; the temporary is 16,384 pages) and the median of the calls' faults. Kept, the
# heap still grows a few times before it holds enough free blocks (presumably a freed temporary is not yet free, or is
# split, when the next call asks): measured 2026-12-22, 30 or 60 calls in 40 processes, two or four of them at once,
# one or two host devices: 1 to 7 such calls a process (median 3.5), most within the first 15, one at call 56; in four
# processes of 200 calls, 1-6 such calls each and none after call 36 (resident 350-810 MB at the end). Off, every call.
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
for _ in range(30):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    jax.block_until_ready(f(x))
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(kept, sum(f > 1000 for f in faults), sorted(faults)[15])
"""


def _probe(keep: str):
    env = dict(os.environ, VSPH_KEEP_FREED_MEMORY=keep)
    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, env=env, timeout=300,
                         check=True).stdout.split()
    return out[-3] == "True", int(out[-2]), float(out[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_buffers_are_kept_and_not_faulted_in_again():
    """Off (VSPH_KEEP_FREED_MEMORY=0), each call faults the 64 MiB temporary in again (measured 2026-12-18:
    16,386 faults a call, one per 4 KiB page); on, most calls fault nothing new (measured 2026-12-22: a median of
    0, and 1-7 of 30 or 60 calls that met fresh pages while the heap grew, in 40 processes)."""
    kept_off, fresh_off, median_off = _probe("0")
    kept_on, fresh_on, median_on = _probe("1")
    assert not kept_off and kept_on
    assert fresh_off >= 27 and median_off > 8000, (fresh_off, median_off)  # (nearly) every call, most of its pages
    assert fresh_on <= 10 and median_on < 500, (fresh_on, median_on)  # a few calls while the heap grows


def test_keep_freed_memory_is_idempotent():
    first = hostmemory.keep_freed_memory()
    assert hostmemory.keep_freed_memory() is first
    assert sys.platform.startswith("linux") or not first  # glibc's mallopt only
