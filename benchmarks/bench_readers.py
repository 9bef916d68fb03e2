"""Benchmark of the drone-dataset readers: rows per second of each tracks reader on a recording of realistic size.

One recording of each dataset is written by its own generator (``vrd generate ind|round|exid|highd|interaction``,
``--duration-s`` long, 600 s by default: real levelX recordings run 15-20 min): inD, rounD (a roundabout), exiD
(a highway with ramps, its 36 columns), highD (a straight highway, corner positions, y down) and INTERACTION
(10 Hz, ``vehicle_tracks_000.csv`` of its roundabout). Each reader is timed on its tracks file (best of
``--repeats``), and, for each dataset but inD, the whole extraction of one split (reading every file, the map where
there is one, resampling, windowing) in scenes per second.

Run: ``python benchmarks/bench_readers.py [--duration-s 600] [--repeats 3] [--work-dir DIR]``; prints JSON and
writes ``benchmarks/results/readers.json``.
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
DATASETS = ("ind", "round", "exid", "highd", "interaction")


def generate(root: Path, duration_s: float, seed: int) -> dict[str, Path]:
    """One recording of each dataset from its own generator (``vrd generate <name>``), reused if present."""
    from vrd_lightning.cli import recording_generator

    roots = {}
    for name in DATASETS:
        roots[name] = root / name
        if not (roots[name] / "generation.json").exists():
            recording_generator(name)(roots[name], 1, seed, duration_s=duration_s, num_workers=1, progress=False)
    return roots


def _best(fn, repeats: int) -> tuple[float, object]:
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return min(times), result


def bench(work_dir: Path | None, duration_s: float, repeats: int, seed: int = 0) -> dict:
    from datamodules.ind_reader import read_tracks
    from datamodules.interaction_datamodule import InteractionDataModule
    from datamodules.interaction_reader import read_interaction_csv
    from datamodules.levelx_datamodule import ExiDDataModule, HighDDataModule, RounDDataModule
    from datamodules.levelx_formats import EXID, HIGHD, IND, ROUND

    own = work_dir is None
    root = Path(tempfile.mkdtemp(prefix="vrd_bench_readers_")) if own else Path(work_dir)
    try:
        start = time.perf_counter()
        roots = generate(root, duration_s, seed)
        generate_s = time.perf_counter() - start
        files = {
            "ind": (roots["ind"] / "data" / "00_tracks.csv", lambda p: read_tracks(p, IND)),
            "round": (roots["round"] / "data" / "00_tracks.csv", lambda p: read_tracks(p, ROUND)),
            "exid": (roots["exid"] / "data" / "00_tracks.csv", lambda p: read_tracks(p, EXID)),
            "highd": (roots["highd"] / "data" / "01_tracks.csv", lambda p: read_tracks(p, HIGHD)),
            "interaction": (
                next((roots["interaction"] / "recorded_trackfiles").glob("*/vehicle_tracks_000.csv")),
                lambda p: read_interaction_csv(p, "vehicle"),
            ),
        }
        modules = {
            "round": lambda c: RounDDataModule(str(roots["round"]), cache_dir=c, preprocess_workers=1),
            "exid": lambda c: ExiDDataModule(str(roots["exid"]), cache_dir=c, preprocess_workers=1),
            "highd": lambda c: HighDDataModule(str(roots["highd"]), cache_dir=c, preprocess_workers=1),
            "interaction": lambda c: InteractionDataModule(
                str(roots["interaction"]), cache_dir=c, preprocess_workers=1, layout="recordings"
            ),
        }
        results = {}
        for name, (path, read) in files.items():
            seconds, tracks = _best(lambda: read(path), repeats)
            rows = tracks.num_rows
            entry = {
                "file": path.name, "rows": rows, "megabytes": round(path.stat().st_size / 2**20, 1),
                "read_s": round(seconds, 3), "rows_per_s": round(rows / seconds),
            }  # fmt: skip
            if name in modules:
                cache = root / f"cache_{name}"
                shutil.rmtree(cache, ignore_errors=True)
                dm = modules[name](str(cache))
                start = time.perf_counter()
                scenes = len(dm.scene_files("train"))
                took = time.perf_counter() - start
                entry.update(train_split_scenes=scenes, train_split_s=round(took, 2),
                             scenes_per_s=round(scenes / took, 1))  # fmt: skip
            results[name] = entry
        return {
            "benchmark": "readers",
            "duration_s": duration_s,
            "seed": seed,
            "repeats": repeats,
            "generate_s": round(generate_s, 1),
            "cpu_count": os.cpu_count(),
            "platform": platform.platform(),
            "note": "one generated recording per dataset (its own generator); timed on a shared machine (under contention)",
            "results": results,
        }
    finally:
        if own:
            shutil.rmtree(root, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=600.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--work-dir", default=None, help="keep (and reuse) the files here")
    args = parser.parse_args()
    out = bench(Path(args.work_dir) if args.work_dir else None, args.duration_s, args.repeats, args.seed)
    print(json.dumps(out, indent=2))
    save_results(out, RESULTS / "readers.json")


if __name__ == "__main__":
    main()
