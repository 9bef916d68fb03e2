"""Pin a benchmark to one core without turning off onnxruntime's AMX int8 kernels.

onnxruntime chooses its int8 matrix kernels when it loads, and takes AMX only after a check that moves a thread
between two CPUs; ``taskset -c N`` runs the whole process on one CPU, so the check fails and the served runtime's
kernels (AMX, where the CPU has it) are not the ones measured. Loading onnxruntime first and pinning after keeps
them (``benchmarks/bench_amx.py`` measures both).
"""

from __future__ import annotations

import os


def pin_to_core(core: int) -> None:
    """Load onnxruntime, then run this thread (and the threads it starts later) on ``core`` only."""
    import onnxruntime  # noqa: F401  (loaded before the pinning: see the module's docstring)

    os.sched_setaffinity(0, {core})
