"""Giving a long-running coordinator's freed heap back to the operating system (glibc).

A coordinator decodes and stores tile results of tens of MB each (a 2,048² SISO tile is
37 MB), in Zenoh's callback threads.  glibc gives each thread its own arena and keeps what
is freed there.  In the 20,000-controller benchmark (benchmarks/README.md) this kept
about 500 MB resident after the precompute.  Two glibc calls bound that:

* ``mallopt(M_ARENA_MAX, 2)`` at start-up, so that few arenas exist (the effect of
  ``MALLOC_ARENA_MAX=2``, which must otherwise be set before the process starts);
* ``malloc_trim(0)`` after a large result, which returns the free pages of every arena.

Hand-written on purpose: no maintained library wraps these two calls.  Elsewhere than
glibc both are no-ops that return False.
"""

from __future__ import annotations

import ctypes
import sys
from functools import cache

#: results at least this large are followed by a trim
LARGE_RESULT_BYTES = 8 * 2**20
#: glibc's <malloc.h> M_ARENA_MAX, and the arenas a coordinator keeps
M_ARENA_MAX = -8
ARENA_MAX = 2


@cache
def _libc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.malloc_trim  # noqa: B018 - glibc only (musl has no malloc_trim)
        return libc
    except (OSError, AttributeError):
        return None


def limit_arenas(n: int = ARENA_MAX) -> bool:
    """At most ``n`` malloc arenas for threads created from now on; True if applied."""
    libc = _libc()
    return bool(libc is not None and libc.mallopt(M_ARENA_MAX, n) == 1)


def release_free_heap() -> bool:
    """Return the free pages of every arena to the OS; True if any memory was released."""
    libc = _libc()
    return bool(libc is not None and libc.malloc_trim(0) == 1)
