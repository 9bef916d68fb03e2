"""Benchmark of inD preprocessing: reading ``XX_tracks.csv`` and segmenting a recording into scenes.

One generated recording of about 10^6 rows (``generate_ind_dataset`` at location 4, ``duration_s`` seconds) is
read with :func:`datamodules.ind_reader.read_tracks` (rows/s; the bar is >= 10^6 rows/s), loaded whole (three CSVs,
validation, Lanelet2 map), and segmented into windows (windows/s), both in memory and through the DataModule's cache
(extraction plus writing the ``.npz`` files).

Run: ``python benchmarks/bench_preprocess_ind.py [--duration-s 300] [--work-dir DIR]``; prints JSON and writes
``benchmarks/results/preprocess_ind.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path
from results_file import save_results

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

RESULTS = Path(__file__).resolve().parent / "results"


def _best(fn, repeats: int) -> tuple[float, float, object]:
    """(first run seconds, best seconds, last result)."""
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return times[0], min(times), result


def bench_ind(
    work_dir: str | Path | None = None,
    *,
    duration_s: float = 300.0,
    seed: int = 0,
    repeats: int = 3,
    preprocess_workers: int | None = None,
    keep: bool = False,
) -> dict:
    """Generate (or reuse) one ~10^6-row recording and time reading and segmenting it. Returns the numbers."""
    from datamodules.generate.ind_format import generate_ind_dataset
    from datamodules.ind_extractor import IndSettings, load_recording, window_scenes
    from datamodules.ind_reader import read_tracks

    own = work_dir is None
    root = Path(tempfile.mkdtemp(prefix="vrd_bench_ind_")) if own else Path(work_dir)
    try:
        tracks_path = root / "data" / "00_tracks.csv"
        gen_s = None
        if not tracks_path.exists():
            start = time.perf_counter()
            generate_ind_dataset(root, 1, seed, duration_s=duration_s, num_workers=1, progress=False)
            gen_s = time.perf_counter() - start
        size_mb = tracks_path.stat().st_size / 2**20

        first_s, best_s, tracks = _best(lambda: read_tracks(tracks_path), repeats)
        rows = tracks.num_rows

        settings = IndSettings(maps_dir=str(root / "maps" / "lanelets"))
        load_first_s, load_best_s, rec = _best(lambda: load_recording(tracks_path, settings), repeats)

        def segment():
            return sum(len(window_scenes(rec, split, settings)) for split in ("train", "val", "test"))

        seg_first_s, seg_best_s, windows = _best(segment, max(1, min(repeats, 2)))

        from datamodules.ind_datamodule import InDDataModule

        cache = root / ".bench_cache"
        shutil.rmtree(cache, ignore_errors=True)
        dm = InDDataModule(str(root), cache_dir=str(cache), preprocess_workers=preprocess_workers)
        start = time.perf_counter()
        cached = sum(len(dm.scene_files(split)) for split in ("train", "val", "test"))
        cache_s = time.perf_counter() - start
        shutil.rmtree(cache, ignore_errors=True)

        return {
            "benchmark": "preprocess_ind",
            "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
            "recording": {"rows": rows, "duration_s": duration_s, "csv_mb": round(size_mb, 1), "generate_s": gen_s},
            "read_tracks": {
                "first_s": round(first_s, 4),
                "best_s": round(best_s, 4),
                "rows_per_s_first": round(rows / first_s),
                "rows_per_s_best": round(rows / best_s),
                "s_per_million_rows_best": round(best_s / rows * 1e6, 4),
            },
            "load_recording": {"first_s": round(load_first_s, 4), "best_s": round(load_best_s, 4)},
            "segment_in_memory": {
                "windows": windows,
                "best_s": round(seg_best_s, 3),
                "windows_per_s": round(windows / seg_best_s, 1),
            },
            "datamodule_cache_build": {
                "scenes": cached,
                "seconds": round(cache_s, 3),
                "scenes_per_s": round(cached / cache_s, 1),
                "preprocess_workers": preprocess_workers if preprocess_workers is not None else os.cpu_count(),
            },
            "settings": {"window_s": 11.0, "window_stride_s": 1.0, "ego_selection": "nearest_center"},
        }
    finally:
        if own and not keep:
            shutil.rmtree(root, ignore_errors=True)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=300.0)
    parser.add_argument("--work-dir", default=None, help="reuse/keep the generated recording here")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--preprocess-workers", type=int, default=None)
    args = parser.parse_args(argv)
    result = bench_ind(
        args.work_dir, duration_s=args.duration_s, repeats=args.repeats, preprocess_workers=args.preprocess_workers
    )
    save_results(result, RESULTS / "preprocess_ind.json")
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
