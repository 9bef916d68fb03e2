"""Fixtures shared by the test suite (keep them small and generic)."""

from __future__ import annotations

from pathlib import Path

import pytest

#: ``<repo>/../shared/data``: real data files shared by the project, never copied into the repository.
SHARED_DATA_DIR = (Path(__file__).resolve().parent / ".." / ".." / "shared" / "data").resolve()


@pytest.fixture(scope="session")
def shared_data_dir() -> Path:
    """The shared data folder; skips the test when it is absent."""
    if not SHARED_DATA_DIR.is_dir():
        pytest.skip(f"shared data folder {SHARED_DATA_DIR} is absent (it lives beside the repository)")
    return SHARED_DATA_DIR


@pytest.fixture(scope="session")
def real_av2_dir(shared_data_dir: Path) -> Path:
    """``../shared/data/av2``: real Argoverse 2 scenario folders (``<scenario_id>/scenario_<id>.parquet`` ...)."""
    path = shared_data_dir / "av2"
    if not path.is_dir() or not any(p.is_dir() for p in path.iterdir()):
        pytest.skip(f"real Argoverse 2 scenarios are absent: expected folders under {path}")
    return path
