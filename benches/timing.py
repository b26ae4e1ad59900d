"""The one timer the benchmarks share: best wall time and best process CPU time of a call.

On a shared machine the CPU time (all threads of the process) is the steadier figure.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any


def best(fn: Callable[[], Any], repeat: int = 5, *, warmup: bool = False) -> tuple[float, float, Any]:
    """(best wall s, best CPU s, last result) over ``repeat`` calls, after one untimed call
    if ``warmup``."""
    if warmup:
        fn()
    walls, cpus = [], []
    out = None
    for _ in range(repeat):
        w, c = time.perf_counter(), time.process_time()
        result = fn()
        cpus.append(time.process_time() - c)
        walls.append(time.perf_counter() - w)
        # Rebinding frees the previous call's result: outside the timing, as a single call
        # does not pay for it.
        out = result
    return min(walls), min(cpus), out
