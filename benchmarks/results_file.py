"""The one way a benchmark saves its JSON: under ``benchmarks/results/`` by default, written atomically."""

from __future__ import annotations

import json
from pathlib import Path

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def save_results(data: dict, path: str | Path) -> Path:
    """Write ``data`` as indented JSON to ``path`` through the project's one atomic writer (no half-written file)."""
    from datamodules.scene import write_atomic  # the project is installed (or on sys.path) when a benchmark saves

    path = Path(path)
    write_atomic(path, lambda handle: handle.write((json.dumps(data, indent=2) + "\n").encode()))
    return path
