"""Process-level tuning while a stack is fused: glibc made to reuse freed pages (no page faults
on every frame-sized array) and OpenBLAS held to one thread (the stacker runs its own). The
glibc switch is process-wide and counted here, so overlapping stacks in one process share it."""

from __future__ import annotations

import ctypes
import threading
from contextlib import contextmanager
from functools import lru_cache

from threadpoolctl import threadpool_limits


_GLIBC_LOCK = threading.Lock()
_GLIBC_USERS = [0]


@lru_cache(maxsize=1)
def _glibc():
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return None
    return libc if hasattr(libc, "mallopt") and hasattr(libc, "malloc_trim") else None


@contextmanager
def _freed_pages_reused():
    """While stacking, glibc serves every allocation from its heap and keeps what is freed.

    By default each frame-sized array (a decoded slice, a warped box) is a fresh mmap that is
    unmapped when freed, so every pass over it faults its pages in again: 1.2 million faults,
    a quarter of the CPU time, at 20 MP x 30. Afterwards the defaults come back and the kept
    memory is returned. Elsewhere than glibc this does nothing.
    """
    libc = _glibc()
    if libc is None:
        yield
        return
    M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4
    with _GLIBC_LOCK:
        _GLIBC_USERS[0] += 1
        if _GLIBC_USERS[0] == 1:
            libc.mallopt(M_MMAP_MAX, 0)
            libc.mallopt(M_TRIM_THRESHOLD, 1 << 30)
    try:
        yield
    finally:
        with _GLIBC_LOCK:
            _GLIBC_USERS[0] -= 1
            if _GLIBC_USERS[0] == 0:
                libc.mallopt(M_MMAP_MAX, 65536)  # glibc's defaults
                libc.mallopt(M_TRIM_THRESHOLD, 128 * 1024)
                libc.malloc_trim(0)


@contextmanager
def tuned():
    """The process tuned for a stack: one OpenBLAS thread, freed pages reused (see above)."""
    # The stacker runs its own threads; OpenBLAS's (the alignment's small products) would
    # only spin on the cores they need.
    with threadpool_limits(limits=1, user_api="blas"), _freed_pages_reused():
        yield
