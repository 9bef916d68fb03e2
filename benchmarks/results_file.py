"""The one way a benchmark saves its JSON: under ``benchmarks/results/`` by default, written atomically."""

from __future__ import annotations

import json
import os
from pathlib import Path

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def save_results(data: dict, path: str | Path) -> Path:
    """Write ``data`` as indented JSON to ``path`` (a temp file renamed into place, so no half-written file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    partial.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(partial, path)
    return path
