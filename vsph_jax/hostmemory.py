r"""Host memory: keep the memory XLA frees on the CPU for its next execution (glibc's ``mallopt``).

Contract: :func:`keep_freed_memory` sets, once per process, four of glibc's malloc parameters so that
freed blocks stay mapped in the process and are reused; it returns whether they are in force. It is
called at the edges (the ``vsph`` command, the example and benchmark scripts, the test suite), before
the first computation, never on import of the package. Elsewhere than glibc (macOS, musl) it does
nothing and returns False; ``VSPH_KEEP_FREED_MEMORY=0`` turns it off.

Why. XLA on the CPU allocates each execution's temporary buffer (one block of the size that
``compiled.memory_analysis().temp_size_in_bytes`` reports) and its outputs with ``malloc``. glibc serves a
block above its mmap threshold (at most 32 MiB) with a fresh ``mmap`` and returns it to the kernel on
``free``; a thread's own arena likewise lives in mmap'ed heaps that shrink. So every call of a compiled
chunk of steps whose working set exceeds that size touches new pages, one minor page fault (and the
zeroing of 4 KiB) per page: measured on this project's CPU (2026-12-18, WCSPH dam break from rest,
float32, one process sampling a compiled chunk for 4 s) 31,800 faults per 5-step chunk at 56,498 particles,
the whole 130 MiB temporary buffer at each call, and 115,800 per 3-step chunk at 210,158. The settings:

* ``M_ARENA_MAX = 1``: XLA's worker threads allocate from the main arena, not from mmap'ed thread heaps;
* ``M_MMAP_MAX = 0``: no block is mmap'ed on its own (large ones come from the heap too);
* ``M_TRIM_THRESHOLD = -1``: the heap's free top is never returned to the kernel;
* ``M_TOP_PAD = 64 MiB``: the heap grows in steps of at least that.

Measured the same day (the same runs, in turn): no page faults per call at 56,498 and 210,158 particles,
and a WCSPH particle-step 0.71 -> 0.62 us and 0.92 -> 0.77 us (median over the samples); at 1,058 and
12,443 particles, where the working set stays in blocks below the threshold, no change (0.52 / 0.53 us,
bimodal 0.5-0.8 / 0.50 us). The heap still grows a few times in a process's first calls before it
holds enough free blocks (presumably a freed temporary is not free yet, or is split, when the next call asks),
and those calls fault their new pages in: measured 2026-12-22 with a 64 MiB temporary, 1 to 7 of a process's
first 30 or 60 calls (40 processes, median 3.5; the latest at call 56; ``tests/test_hostmemory.py``). The price:
the process keeps its peak memory until it exits (its resident size never falls back), which a simulation or
benchmark process does not mind; a long-lived process that runs one large job and then small ones may prefer to
leave this off.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os

__all__ = ["keep_freed_memory"]

# glibc's malloc.h
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_MAX, _M_ARENA_MAX = -1, -2, -4, -8
_SETTINGS = ((_M_ARENA_MAX, 1), (_M_MMAP_MAX, 0), (_M_TRIM_THRESHOLD, -1), (_M_TOP_PAD, 64 << 20))
_state = {"done": None}


def keep_freed_memory() -> bool:
    """Set glibc's malloc to keep freed memory for reuse (module docstring); idempotent.

    Call it before the first jax computation of the process (XLA's worker threads take their malloc arena
    when they start). Returns True when the settings are in force, False where they cannot be set (not
    glibc) or ``VSPH_KEEP_FREED_MEMORY=0`` turns them off."""
    if _state["done"] is not None:
        return _state["done"]
    ok = False
    if os.environ.get("VSPH_KEEP_FREED_MEMORY", "1") != "0":
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            mallopt = libc.mallopt
        except (OSError, AttributeError):
            mallopt = None
        if mallopt is not None:
            mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
            ok = all(mallopt(param, value) == 1 for param, value in _SETTINGS)
    _state["done"] = ok
    return ok
