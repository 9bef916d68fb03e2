"""Pin a benchmark to one core without turning off onnxruntime's AMX int8 kernels.

onnxruntime chooses its int8 matrix kernels when it loads, and takes AMX only after a check that moves a thread
between two CPUs; ``taskset -c N`` runs the whole process on one CPU, so the check fails and the served runtime's
kernels (AMX, where the CPU has it) are not the ones measured. Loading onnxruntime first and pinning after keeps
them (``benchmarks/bench_amx.py`` measures both).
"""

from __future__ import annotations

import argparse
import os


def pin_to_core(core: int) -> None:
    """Load onnxruntime, then run this thread (and the threads it starts later) on ``core`` only."""
    import onnxruntime  # noqa: F401  (loaded before the pinning: see the module's docstring)

    os.sched_setaffinity(0, {core})


def add_core_option(parser: argparse.ArgumentParser) -> None:
    """``--core N``: the benchmark runs on core N only, pinned by :func:`pin_to_core` (see :func:`apply_core_option`)."""
    parser.add_argument("--core", type=int, default=None,
                        help="run on this core only, pinned after onnxruntime loads (not taskset: see pinning.py)")


def apply_core_option(opts: argparse.Namespace) -> None:
    """Pin as ``--core`` asks, before the benchmark loads anything else."""
    if opts.core is not None:
        pin_to_core(opts.core)
