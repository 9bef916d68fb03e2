"""The one way a benchmark saves its JSON: under ``benchmarks/results/`` by default, written atomically, with the
CPU that measured it (timings from different CPUs are not comparable)."""

from __future__ import annotations

import json
from pathlib import Path

RESULTS_DIR = Path(__file__).resolve().parent / "results"


#: The CPU flags that decide which onnxruntime and torch kernels run (int8 and bf16 matrix products).
KERNEL_FLAG_PREFIXES = ("amx", "avx512_bf16", "avx512_vnni", "avx_vnni", "avx512f", "avx2")


def cpu_description(cpuinfo: str | None = None) -> dict:
    """The CPU's vendor, model name, family and model number (a hypervisor may shorten the name, e.g. to
    "AMD EPYC", but not the numbers) and the flags in :data:`KERNEL_FLAG_PREFIXES`, from ``/proc/cpuinfo`` (or
    ``cpuinfo``). Each entry is None (flags empty) where the file is absent (not Linux)."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            cpuinfo = ""
    fields = {}
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())  # the first processor's entry: every core lists the same
    flags = fields.get("flags", "").split()
    return {
        "vendor": fields.get("vendor_id"),
        "model": fields.get("model name"),
        "family": fields.get("cpu family"),
        "model_number": fields.get("model"),
        "flags": sorted(f for f in set(flags) if f.startswith(KERNEL_FLAG_PREFIXES)),
    }


def save_results(data: dict, path: str | Path) -> Path:
    """Write ``data`` as indented JSON to ``path`` through the project's one atomic writer (no half-written file).

    ``data`` gains a ``cpu`` entry (:func:`cpu_description`) unless it has one.
    """
    from datamodules.scene import write_atomic  # the project is installed (or on sys.path) when a benchmark saves

    data = {**data, "cpu": data.get("cpu") or cpu_description()}
    path = Path(path)
    write_atomic(path, lambda handle: handle.write((json.dumps(data, indent=2) + "\n").encode()))
    return path
