"""One BLAS thread inside the tokenizer's hot loops (encode, decode, fit), whatever the environment says.

Why: the CPU encode / decode / fit run many small numpy GEMMs (``[256, N+1] x [N+1, K]`` blocks of the nearest
codeword search, ``[B*D, T] x [T, N]`` spline fits). OpenBLAS hands each one to every core above its tiny threading
threshold, and on a loaded 2-core machine the threads contend: with N >= 16 an encode ran 3-10x slower in the
default environment than with ``OPENBLAS_NUM_THREADS=1`` (identical ids), and one fit took 413 s instead of 21 s.
Limiting BLAS to one thread for the duration of the call gives every user the fast number without setting anything.

Cost: ``threadpoolctl.threadpool_limits(1, "blas")`` rescans every loaded shared library on each entry (~240 us
measured here, more than a small encode itself). A :class:`threadpoolctl.ThreadpoolController` built once and
reused costs ~10 us per entry, and a nested entry (encode inside fit) costs nothing: :func:`one_blas_thread` counts
its depth and only the outermost call touches the thread pools.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

from threadpoolctl import ThreadpoolController

_lock = threading.Lock()
_controller: ThreadpoolController | None = None
_local = threading.local()
#: Whether :func:`one_blas_thread` limits anything (benchmarks turn it off to measure the environment's default).
ENABLED = True


def _get_controller() -> ThreadpoolController:
    """The controller, built on first use (after numpy and torch loaded their BLAS), then reused."""
    global _controller
    with _lock:
        if _controller is None:
            _controller = ThreadpoolController()
        return _controller


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """Run the block with BLAS limited to one thread; restores the previous limits on exit. Re-entrant."""
    depth = getattr(_local, "depth", 0)
    if depth or not ENABLED:
        _local.depth = depth + 1
        try:
            yield
        finally:
            _local.depth = depth
        return
    _local.depth = 1
    try:
        with _get_controller().limit(limits=1, user_api="blas"):
            yield
    finally:
        _local.depth = 0


@contextmanager
def limit_off() -> Iterator[None]:
    """Turn :func:`one_blas_thread` off for the block (the environment's BLAS threads, as before it existed): what the
    benchmarks compare the limit against."""
    global ENABLED
    ENABLED = False
    try:
        yield
    finally:
        ENABLED = True
