"""Benchmark of the drone-dataset readers: rows per second of each tracks reader on a recording of realistic size.

One generated inD recording (``generate_ind_dataset``, about 10^6 rows at ``--duration-s 300``) is rewritten in
each layout: rounD (inD's columns), exiD (plus its 19 lane columns, ``;`` lists included), highD (``id`` columns,
corner positions, y down) and INTERACTION (10 Hz, its 11 columns, ``vehicle_tracks_000.csv``). Each reader is timed
on its file (best of ``--repeats``), and, for each, the whole extraction of one split (reading every file, the map
where there is one, resampling, windowing) in scenes per second.

Run: ``python benchmarks/bench_readers.py [--duration-s 300] [--repeats 3]``; prints JSON and writes
``benchmarks/results/readers.json``.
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
EXID_EXTRA = (
    "traveledDistance", "latLaneCenterOffset", "laneWidth", "laneletId", "laneChange", "lonLaneletPos",
    "laneletLength", "leadDHW", "leadDV", "leadTHW", "leadTTC", "leadId", "rearId", "leftLeadId", "leftRearId",
    "leftAlongsideId", "rightLeadId", "rightRearId", "rightAlongsideId",
)  # fmt: skip


def convert(ind_root: Path, out: Path) -> dict[str, Path]:
    """The inD recording ``00`` rewritten in the other layouts; returns each dataset's root."""
    import polars as pl

    data = ind_root / "data"
    tracks = pl.read_csv(data / "00_tracks.csv")
    meta = pl.read_csv(data / "00_tracksMeta.csv")
    rec = pl.read_csv(data / "00_recordingMeta.csv")
    roots = {}
    for name, classes in (("round", {"truck_bus": "bus"}), ("exid", {"truck_bus": "truck", "bicycle": "motorcycle",
                                                                    "pedestrian": "car"})):  # fmt: skip
        root = out / name
        (root / "data").mkdir(parents=True, exist_ok=True)
        t = tracks
        if name == "exid":
            t = t.with_columns([pl.lit(0.0).alias(c) for c in EXID_EXTRA]).with_columns(
                pl.lit("1001;1002").alias("laneletId"), pl.lit("0.1;-3.4").alias("latLaneCenterOffset")
            )
        t.write_csv(root / "data" / "00_tracks.csv")
        meta.with_columns(pl.col("class").replace(classes)).write_csv(root / "data" / "00_tracksMeta.csv")
        rec.with_columns(pl.lit(0).alias("locationId")).write_csv(root / "data" / "00_recordingMeta.csv")
        folder = {"round": "maps/lanelets/0_neuweiler", "exid": "maps/lanelet2/0_cologne_butzweiler"}[name]
        (root / folder).mkdir(parents=True, exist_ok=True)
        shutil.copy(next((ind_root / "maps" / "lanelets" / "04_aseag").glob("*.osm")), root / folder / "location0.osm")
        roots[name] = root
    # highD: corner positions, y down, id columns, lane markings in recordingMeta (the map is not inD's junction).
    root = out / "highd"
    (root / "data").mkdir(parents=True, exist_ok=True)
    length = pl.when(pl.col("length") > 0).then(pl.col("length")).otherwise(0.6)
    width = pl.when(pl.col("width") > 0).then(pl.col("width")).otherwise(0.6)
    tracks.select(
        (pl.col("frame") + 1).alias("frame"), (pl.col("trackId") + 1).alias("id"),
        (pl.col("xCenter") - length / 2).alias("x"), (-pl.col("yCenter") - width / 2).alias("y"),
        length.alias("width"), width.alias("height"), pl.col("xVelocity"), (-pl.col("yVelocity")).alias("yVelocity"),
        pl.col("xAcceleration"), (-pl.col("yAcceleration")).alias("yAcceleration"),
        *[pl.lit(0.0).alias(c) for c in ("frontSightDistance", "backSightDistance", "dhw", "thw", "ttc",
                                         "precedingXVelocity")],
        *[pl.lit(0).alias(c) for c in ("precedingId", "followingId", "leftPrecedingId", "leftAlongsideId",
                                       "leftFollowingId", "rightPrecedingId", "rightAlongsideId", "rightFollowingId")],
        pl.lit(2).alias("laneId"),
    ).write_csv(root / "data" / "01_tracks.csv")  # fmt: skip
    meta.select(
        (pl.col("trackId") + 1).alias("id"), pl.lit(4.5).alias("width"), pl.lit(1.9).alias("height"),
        (pl.col("initialFrame") + 1).alias("initialFrame"), (pl.col("finalFrame") + 1).alias("finalFrame"),
        pl.col("numFrames"), pl.when(pl.col("class") == "truck_bus").then(pl.lit("Truck")).otherwise(pl.lit("Car"))
        .alias("class"), pl.lit(2).alias("drivingDirection"),
    ).write_csv(root / "data" / "01_tracksMeta.csv")  # fmt: skip
    pl.DataFrame({"id": [1], "frameRate": [25.0], "locationId": [2], "upperLaneMarkings": ["8.51;12.59;16.43"],
                  "lowerLaneMarkings": ["21.00;24.96;28.80"]}).write_csv(root / "data" / "01_recordingMeta.csv")
    roots["highd"] = root
    # INTERACTION: every 2.5th frame is not a frame; take the 10 Hz grid frames (multiples of 5 frames = 200 ms)
    # and write them as 100 ms steps, which only relabels time; vehicles and VRUs in one file with their classes.
    root = out / "interaction"
    folder = root / "recorded_trackfiles" / "DR_USA_Roundabout_FT"
    folder.mkdir(parents=True, exist_ok=True)
    kinds = meta.select(pl.col("trackId"), pl.when(pl.col("class").is_in(["pedestrian", "bicycle"]))
                        .then(pl.lit("pedestrian/bicycle")).otherwise(pl.lit("car")).alias("agent_type"))  # fmt: skip
    ten = tracks.filter(pl.col("frame") % 5 == 0).join(kinds, on="trackId")
    ten.select(
        (pl.col("trackId") + 1).alias("track_id"), (pl.col("frame") // 5 + 1).alias("frame_id"),
        ((pl.col("frame") // 5 + 1) * 100).alias("timestamp_ms"), pl.col("agent_type"),
        pl.col("xCenter").alias("x"), pl.col("yCenter").alias("y"), pl.col("xVelocity").alias("vx"),
        pl.col("yVelocity").alias("vy"), (pl.col("heading").radians()).alias("psi_rad"),
        pl.when(pl.col("length") > 0).then(pl.col("length")).otherwise(4.5).alias("length"),
        pl.when(pl.col("width") > 0).then(pl.col("width")).otherwise(1.9).alias("width"),
    ).write_csv(folder / "vehicle_tracks_000.csv")  # fmt: skip
    (root / "maps").mkdir(parents=True, exist_ok=True)
    roots["interaction"] = root
    return roots


def _best(fn, repeats: int) -> tuple[float, object]:
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return min(times), result


def bench(work_dir: Path | None, duration_s: float, repeats: int) -> dict:
    from datamodules.generate.ind_format import generate_ind_dataset
    from datamodules.ind_reader import read_tracks
    from datamodules.interaction_datamodule import InteractionDataModule
    from datamodules.interaction_reader import read_interaction_csv
    from datamodules.levelx_datamodule import ExiDDataModule, HighDDataModule, RounDDataModule
    from datamodules.levelx_formats import EXID, HIGHD, IND, ROUND

    own = work_dir is None
    root = Path(tempfile.mkdtemp(prefix="vrd_bench_readers_")) if own else Path(work_dir)
    try:
        ind_root = root / "ind"
        if not (ind_root / "data" / "00_tracks.csv").exists():
            generate_ind_dataset(ind_root, 1, 0, duration_s=duration_s, num_workers=1, progress=False)
        roots = convert(ind_root, root / "converted")
        files = {
            "ind": (ind_root / "data" / "00_tracks.csv", lambda p: read_tracks(p, IND)),
            "round": (roots["round"] / "data" / "00_tracks.csv", lambda p: read_tracks(p, ROUND)),
            "exid": (roots["exid"] / "data" / "00_tracks.csv", lambda p: read_tracks(p, EXID)),
            "highd": (roots["highd"] / "data" / "01_tracks.csv", lambda p: read_tracks(p, HIGHD)),
            "interaction": (
                roots["interaction"] / "recorded_trackfiles" / "DR_USA_Roundabout_FT" / "vehicle_tracks_000.csv",
                lambda p: read_interaction_csv(p, "vehicle"),
            ),
        }
        modules = {
            "round": lambda c: RounDDataModule(str(roots["round"]), cache_dir=c, preprocess_workers=1),
            "exid": lambda c: ExiDDataModule(str(roots["exid"]), cache_dir=c, preprocess_workers=1),
            "highd": lambda c: HighDDataModule(str(roots["highd"]), cache_dir=c, preprocess_workers=1),
            "interaction": lambda c: InteractionDataModule(
                str(roots["interaction"]), cache_dir=c, preprocess_workers=1, use_map=False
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
            "repeats": repeats,
            "cpu_count": os.cpu_count(),
            "platform": platform.platform(),
            "note": "inD generated recording rewritten in each layout; timed on a shared machine (under contention)",
            "results": results,
        }
    finally:
        if own:
            shutil.rmtree(root, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=300.0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--work-dir", default=None, help="keep (and reuse) the files here")
    args = parser.parse_args()
    out = bench(Path(args.work_dir) if args.work_dir else None, args.duration_s, args.repeats)
    print(json.dumps(out, indent=2))
    save_results(out, RESULTS / "readers.json")


if __name__ == "__main__":
    main()
