"""Preprocessing speed: ms per scenario in one process, and scenarios/s on all cores through the cache build.

    python benchmarks/bench_preprocess.py                       # AV2 (real + generated) [+ inD if its bench exists]
    python benchmarks/bench_preprocess.py --num-generated 200 --repeats 50

Prints a JSON summary and writes it to ``benchmarks/results/bench_preprocess.json``.

Generated AV2 data comes from ``datamodules.generate.av2_format.generate_av2_dataset`` when that module exists;
otherwise the real scenario is copied under several ids (same content, so only throughput is meaningful).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from results_file import save_results  # noqa: E402

DEFAULT_REAL_AV2 = REPO.parent / "shared" / "data" / "av2"
RESULTS = REPO / "benchmarks" / "results" / "bench_preprocess.json"


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm-up (imports, caches)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def _scenario_dirs(root: Path) -> list[Path]:
    return sorted(p.parent for p in root.rglob("scenario_*.parquet"))


def _stage_times(scenario_dir: Path, repeats: int) -> dict:
    """Median ms of each stage of :func:`extract_scenario` on one scenario."""
    from datamodules import av2_extractor as x

    parquet, map_json = x.scenario_files(scenario_dir)
    tracks = x.read_tracks(parquet)
    static_map = x.load_static_map(map_json)
    ego = tracks.states[list(tracks.track_ids).index("AV"), x.PRESENT_INDEX, :2]
    return {
        "read_tracks_ms": _median_ms(lambda: x.read_tracks(parquet), repeats),
        "map_from_json_ms": _median_ms(lambda: x.load_static_map(map_json), repeats),
        "map_polylines_ms": _median_ms(lambda: x.map_polylines(static_map, ego, 150.0), repeats),
        "num_tracks": int(len(tracks.track_ids)),
        "num_lane_segments": len(static_map.vector_lane_segments),
    }


def _scaled_copy(scenario_dir: Path, dest_split: Path, scenario_id: str, factor: int) -> Path:
    """A copy with ``factor`` times the tracks (shifted duplicates) and the lane segments (shifted, new ids)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    from datamodules.av2_extractor import scenario_files, write_scenario_copy

    def more_tracks(table: pa.Table) -> pa.Table:
        parts = [table]
        for k in range(1, factor):
            part = table.filter(pc.not_equal(table.column("track_id"), "AV"))
            ids = pc.binary_join_element_wise(part.column("track_id"), pa.scalar(f"-{k}"), "")
            part = part.set_column(part.column_names.index("track_id"), "track_id", ids)
            x = part.column("position_x").to_numpy() + 0.5 * k
            part = part.set_column(part.column_names.index("position_x"), "position_x", pa.array(x))
            parts.append(part)
        return pa.concat_tables(parts)

    folder = write_scenario_copy(scenario_dir, dest_split, scenario_id, edit=more_tracks)
    map_path = scenario_files(folder)[1]
    # Writing a scaled test map (not reading one for the extractor, which only uses av2's API).
    data = json.loads(map_path.read_text())
    originals = list(data["lane_segments"].values())
    next_id = max(int(lane["id"]) for lane in originals) + 1
    for k in range(1, factor):
        for lane in originals:
            copy = json.loads(json.dumps(lane))
            copy["id"] = next_id
            next_id += 1
            for side in ("left_lane_boundary", "right_lane_boundary"):
                for point in copy[side]:
                    point["x"] += 3.0 * k
            data["lane_segments"][str(copy["id"])] = copy
    map_path.write_text(json.dumps(data))
    return folder


def bench_av2(
    real_dir: str | Path = DEFAULT_REAL_AV2,
    num_generated: int = 64,
    repeats: int = 30,
    workers: int | None = None,
    seed: int = 0,
    scaling: tuple[int, ...] = (1, 2, 4),
) -> dict:
    """AV2 preprocessing: one-process ms per scenario (real, generated, scaled) and all-core throughput."""
    from datamodules.av2_datamodule import Av2DataModule
    from datamodules.av2_extractor import extract_scenario, write_scenario_copy

    real_dir = Path(real_dir)
    real = _scenario_dirs(real_dir)
    if not real:
        raise FileNotFoundError(f"no real AV2 scenario under {real_dir}")
    workers = workers or os.cpu_count() or 1
    out: dict = {"dataset": "av2", "repeats": repeats}

    out["real"] = {
        "scenario_id": real[0].name,
        "ms_per_scenario_median": _median_ms(lambda: extract_scenario(real[0]), repeats),
        **_stage_times(real[0], repeats),
    }

    with tempfile.TemporaryDirectory(prefix="bench_av2_") as tmp:
        tmp = Path(tmp)
        gen_root = tmp / "generated"
        try:
            from datamodules.generate.av2_format import generate_av2_dataset
        except ImportError:
            generate_av2_dataset = None
        if generate_av2_dataset is not None:
            generate_av2_dataset(gen_root, num_generated, seed, num_workers=workers, progress=False)
            source = "datamodules.generate.av2_format.generate_av2_dataset"
        else:
            for i in range(num_generated):
                write_scenario_copy(real[0], gen_root / "train", f"{real[0].name[:-8]}{i:08d}")
            source = "copies of the real scenario (generate_av2_dataset not available)"
        generated = _scenario_dirs(gen_root)
        per_scenario = []
        for folder in generated[: max(1, min(len(generated), 64))]:
            start = time.perf_counter()
            extract_scenario(folder)
            per_scenario.append(1e3 * (time.perf_counter() - start))
        out["generated"] = {
            "source": source,
            "num_scenarios": len(generated),
            "ms_per_scenario_median": statistics.median(per_scenario),
            "ms_per_scenario_max": max(per_scenario),
        }
        if generated:
            out["generated"].update(_stage_times(generated[0], max(3, repeats // 5)))

        # Throughput through the cache build (ProcessPool on all cores), per split folder present.
        start = time.perf_counter()
        built = 0
        for split_dir in sorted(p for p in gen_root.iterdir() if p.is_dir()):
            dm = Av2DataModule(str(gen_root), cache_dir=str(tmp / "cache"), preprocess_workers=workers)
            built += len(dm.scene_files(split_dir.name))
        elapsed = time.perf_counter() - start
        out["throughput"] = {
            "workers": workers,
            "scenarios": built,
            "seconds": elapsed,
            "scenarios_per_s": built / elapsed if elapsed else None,
        }

        # Scaling with tracks and lanes: the real scenario with k times its tracks and lane segments.
        rows = []
        for factor in scaling:
            folder = _scaled_copy(real[0], tmp / "scaled", f"scaled-{factor}", factor)
            scene = extract_scenario(folder)
            rows.append(
                {
                    "factor": factor,
                    "agents": scene.num_agents,
                    "polylines": scene.num_polylines,
                    "ms_per_scenario_median": _median_ms(lambda: extract_scenario(folder), max(3, repeats // 3)),
                }
            )
        out["scaling"] = rows
    return out


def _optional_bench_ind() -> dict | None:
    """``benchmarks/bench_preprocess_ind.py:bench_ind()`` when that file exists."""
    path = Path(__file__).with_name("bench_preprocess_ind.py")
    if not path.exists():
        return None
    spec = importlib.util.spec_from_file_location("bench_preprocess_ind", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.bench_ind()


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--real-av2", default=str(DEFAULT_REAL_AV2), help="folder of real AV2 scenario folders")
    parser.add_argument("--num-generated", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--workers", type=int, default=None, help="cache-build processes (default: all cores)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip-ind", action="store_true")
    parser.add_argument("--out", default=str(RESULTS))
    args = parser.parse_args(argv)

    results = {
        "machine": {"cpu_count": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "av2": bench_av2(args.real_av2, args.num_generated, args.repeats, args.workers, args.seed),
    }
    if not args.skip_ind:
        try:
            ind = _optional_bench_ind()
        except Exception as error:  # the inD bench is someone else's; never lose the AV2 numbers to it
            ind = {"error": f"{type(error).__name__}: {error}"}
        if ind is not None:
            results["ind"] = ind
    print(json.dumps(results, indent=2))
    save_results(results, args.out)  # the one writer: atomic, and it names the CPU, as every benchmark's JSON does
    return results


if __name__ == "__main__":
    main()
