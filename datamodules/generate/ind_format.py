"""Generated recordings in the real inD format (IND_FORMAT.md), for tests, benchmarks and demos.

``out_dir/data/XX_{tracks,tracksMeta,recordingMeta}.csv`` at 25 Hz with every column, and one Lanelet2 OSM map per
location under ``out_dir/maps/lanelets/<location folder>/``, whose node lat/lon are the inverse UTM-32N of
(x + xUtmOrigin, y + yUtmOrigin) with the per-location constants of the real recordings. Traffic comes from the
shared simulator (:mod:`datamodules.generate.traffic`) on a junction from :mod:`datamodules.generate.roads`, with more
turning, pedestrians and cyclists than the AV2 generator, and no ego. Everything is deterministic in ``seed``.

No real inD data is used or shipped: these files only share its layout.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np
import polars as pl

from datamodules.ind_map import local_to_latlon
from datamodules.parallel import parallel_map

FRAME_RATE = 25
SPEED_LIMIT = 13.88889

#: locationId -> (folder, xUtmOrigin, yUtmOrigin, orthoPxToMeter, junction kind) from real recordingMeta files
#: (location 3 is never seen there, so it is not generated).
LOCATIONS = {
    4: ("04_aseag", 297631.31870, 5629917.34465, 0.0126999352667008, "4way"),
    1: ("01_bendplatz", 293487.12240, 5629711.58163, 0.00814636091724916, "4way"),
    2: ("02_frankenburg", 295620.95750, 5628102.04258, 0.00814636091724502, "T"),
}
LOCATION_CYCLE = (4, 1, 2)

#: The recording frame puts the junction here (inD frames have their origin at the image corner: x > 0, y < 0).
JUNCTION_OFFSET = np.array([90.0, -70.0])

#: AV2 object types of the simulator -> inD class.
AV2_TO_IND_CLASS = {
    "vehicle": "car",
    "bus": "truck_bus",
    "pedestrian": "pedestrian",
    "cyclist": "bicycle",
    "motorcyclist": "bicycle",
}
VRU_CLASSES = ("pedestrian", "bicycle")
WEEKDAYS = ("monday", "tuesday", "wednesday", "thursday", "friday", "saturday", "sunday")

TRACKS_FLOAT_COLUMNS = (
    "xCenter", "yCenter", "heading", "width", "length", "xVelocity", "yVelocity", "xAcceleration", "yAcceleration",
    "lonVelocity", "latVelocity", "lonAcceleration", "latAcceleration",
)  # fmt: skip


# --------------------------------------------------------------------------------------------------------------------
# Map
# --------------------------------------------------------------------------------------------------------------------


def location_network(location_id: int, seed: int):
    """The (shared) road network of one location: the same for every recording there."""
    from datamodules.generate.roads import intersection_network

    kind = LOCATIONS[location_id][4]
    return intersection_network(np.random.default_rng([int(seed), 1000 + int(location_id)]), kind=kind)


def write_lanelet_osm(path: Path, network, x_utm_origin: float, y_utm_origin: float, offset=JUNCTION_OFFSET) -> dict:
    """Write the network as a Lanelet2 OSM map; returns counts. Coordinates are the network's plus ``offset``.

    Each lane is a ``type=lanelet, subtype=road`` relation (``bicycle_lane`` for bike lanes) with its two bounds as
    ways; each crosswalk a ``subtype=crosswalk`` lanelet whose left/right are its two edges.
    """
    nodes: list[tuple[float, float]] = []
    ways: list[tuple[int, list[int], str, str]] = []
    relations: list[tuple[int, int, int, str]] = []
    next_id = [1]

    def new_id() -> int:
        next_id[0] += 1
        return next_id[0] - 1

    def add_way(points: np.ndarray, kind: str, subtype: str) -> int:
        refs = []
        for p in np.asarray(points, dtype=np.float64) + offset:
            refs.append(new_id())
            nodes.append((refs[-1], p[0], p[1]))
        way_id = new_id()
        ways.append((way_id, refs, kind, subtype))
        return way_id

    for lane_id in sorted(network.lanes):
        lane = network.lanes[lane_id]
        left = add_way(lane.left_boundary, "line_thin", "dashed")
        right = add_way(lane.right_boundary, "line_thin", "solid")
        subtype = "bicycle_lane" if str(getattr(lane.kind, "value", lane.kind)) == "BIKE" else "road"
        relations.append((new_id(), left, right, subtype))
    for cw in network.crosswalks:
        left = add_way(cw.edge1, "zebra_marking", "")
        right = add_way(cw.edge2, "zebra_marking", "")
        relations.append((new_id(), left, right, "crosswalk"))

    ids = np.array([n[0] for n in nodes], dtype=np.int64)
    xs = np.array([n[1] for n in nodes])
    ys = np.array([n[2] for n in nodes])
    lat, lon = local_to_latlon(xs, ys, x_utm_origin, y_utm_origin)
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', '<osm version="0.6" generator="vrd-lightning ind_format">']
    for nid, la, lo in zip(ids, lat, lon):
        lines.append(f'  <node id="{nid}" visible="true" version="1" lat="{la:.11f}" lon="{lo:.11f}"/>')
    for way_id, refs, kind, subtype in ways:
        lines.append(f'  <way id="{way_id}" visible="true" version="1">')
        lines.extend(f'    <nd ref="{r}"/>' for r in refs)
        lines.append(f'    <tag k="type" v={quoteattr(kind)}/>')
        if subtype:
            lines.append(f'    <tag k="subtype" v={quoteattr(subtype)}/>')
        lines.append("  </way>")
    for rel_id, left, right, subtype in relations:
        lines.append(f'  <relation id="{rel_id}" visible="true" version="1">')
        lines.append(f'    <member type="way" ref="{left}" role="left"/>')
        lines.append(f'    <member type="way" ref="{right}" role="right"/>')
        lines.append('    <tag k="type" v="lanelet"/>')
        lines.append(f'    <tag k="subtype" v={quoteattr(subtype)}/>')
        lines.append('    <tag k="location" v="urban"/>')
        lines.append('    <tag k="one_way" v="yes"/>')
        lines.append("  </relation>")
    lines.append("</osm>")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)
    return {"nodes": len(nodes), "ways": len(ways), "lanelets": len(relations)}


# --------------------------------------------------------------------------------------------------------------------
# Traffic
# --------------------------------------------------------------------------------------------------------------------


def ind_traffic_config(**overrides):
    """The simulator settings for inD-like junction traffic: more turning and more VRUs than AV2, no ego.

    inD is filmed from a drone over one junction, so there is no ego and no sensor range, no parked objects (inD has
    no static class), and many more pedestrians and cyclists.
    """
    from datamodules.generate.traffic import TrafficConfig

    values = dict(
        with_ego=False,
        sensor_range_m=None,
        num_static=(0, 0),
        motorcyclist_fraction=0.0,  # inD has no motorcycle class
        # An unsignalised junction clears about 0.3-0.6 vehicles/s: higher arrival rates build queues that grow
        # without bound over a long recording, unlike inD's steady ~35 agents.
        vehicle_rate_per_lane=0.04,
        vehicle_spacing_m=60.0,
        turn_probability=0.7,  # AV2 generator: 0.45
        pedestrian_rate=0.3,  # AV2: 0.15
        pedestrians_per_100m=2.0,
        crossing_probability=0.85,
        cyclist_rate=0.06,  # AV2: 0.05, and cyclists queue with the cars
        initial_cyclists=3.0,
    )
    values.update(overrides)
    return TrafficConfig(**values)


def _contiguous_runs(valid_row: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive (first, last) step ranges of the True runs."""
    v = np.r_[False, valid_row, False].astype(np.int8)
    d = np.diff(v)
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1) - 1
    return list(zip(starts.tolist(), ends.tolist()))


def simulation_to_tables(sim, recording_id: int, offset=JUNCTION_OFFSET, min_frames: int = 2):
    """The simulator's arrays (at 25 Hz) as the tracks and tracksMeta tables of one recording.

    An agent with gaps in ``valid`` becomes one track per contiguous run; agents of classes inD lacks are dropped.
    """
    positions = np.asarray(sim.positions, dtype=np.float64)
    headings = np.asarray(sim.headings, dtype=np.float64)
    velocities = np.asarray(sim.velocities, dtype=np.float64)
    valid = np.asarray(sim.valid, dtype=bool)
    types = [str(getattr(t, "value", t)).lower() for t in sim.object_types]
    lengths = np.asarray(sim.length, dtype=np.float64)
    widths = np.asarray(sim.width, dtype=np.float64)
    dt = 1.0 / FRAME_RATE
    cols: dict[str, list[np.ndarray]] = {c: [] for c in ("trackId", "frame", "trackLifetime", *TRACKS_FLOAT_COLUMNS)}
    meta_rows = []
    track_id = 0
    for agent in range(positions.shape[0]):
        cls = AV2_TO_IND_CLASS.get(types[agent])
        if cls is None:
            continue
        for first, last in _contiguous_runs(valid[agent]):
            n = last - first + 1
            if n < min_frames:
                continue
            frames = np.arange(first, last + 1)
            xy = positions[agent, first : last + 1] + offset
            v = velocities[agent, first : last + 1]
            h = headings[agent, first : last + 1]
            acc = np.gradient(v, dt, axis=0) if n > 1 else np.zeros_like(v)
            c, s = np.cos(h), np.sin(h)
            vru = cls in VRU_CLASSES
            width = 0.0 if vru else float(widths[agent])
            length = 0.0 if vru else float(lengths[agent])
            cols["trackId"].append(np.full(n, track_id))
            cols["frame"].append(frames)
            cols["trackLifetime"].append(frames - first)
            cols["xCenter"].append(xy[:, 0])
            cols["yCenter"].append(xy[:, 1])
            cols["heading"].append(np.degrees(np.mod(h, 2 * np.pi)))
            cols["width"].append(np.full(n, width))
            cols["length"].append(np.full(n, length))
            cols["xVelocity"].append(v[:, 0])
            cols["yVelocity"].append(v[:, 1])
            cols["xAcceleration"].append(acc[:, 0])
            cols["yAcceleration"].append(acc[:, 1])
            cols["lonVelocity"].append(v[:, 0] * c + v[:, 1] * s)
            cols["latVelocity"].append(-v[:, 0] * s + v[:, 1] * c)
            cols["lonAcceleration"].append(acc[:, 0] * c + acc[:, 1] * s)
            cols["latAcceleration"].append(-acc[:, 0] * s + acc[:, 1] * c)
            meta_rows.append((recording_id, track_id, first, last, n, width, length, cls))
            track_id += 1
    if not meta_rows:
        raise RuntimeError(f"recording {recording_id}: the simulation produced no track")
    tracks = pl.DataFrame(
        {
            "recordingId": np.full(sum(len(a) for a in cols["frame"]), recording_id, dtype=np.int64),
            **{k: np.concatenate(v) for k, v in cols.items()},
        }
    )
    meta_rows = [(*r[:5], round(r[5], 5), round(r[6], 5), r[7]) for r in meta_rows]
    meta = pl.DataFrame(
        meta_rows,
        schema=["recordingId", "trackId", "initialFrame", "finalFrame", "numFrames", "width", "length", "class"],
        orient="row",
    )
    return tracks, meta


def _write_csv(df: pl.DataFrame, path: Path, float_precision: int | None = None) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    df.write_csv(tmp, float_precision=float_precision)
    os.replace(tmp, path)


def write_recording(out_dir: Path, recording_id: int, location_id: int, seed: int, duration_s: float, config=None) -> dict:
    """Simulate and write one recording's three CSVs; returns its summary."""
    from datamodules.generate.traffic import simulate

    folder, x0, y0, px_to_m, _ = LOCATIONS[location_id]
    network = location_network(location_id, seed)
    rng = np.random.default_rng([int(seed), int(recording_id)])
    config = config if config is not None else ind_traffic_config()
    sim = simulate(network, rng, duration_s=duration_s, rate_hz=FRAME_RATE, config=config)
    tracks, meta = simulation_to_tables(sim, recording_id)
    num_frames = int(np.asarray(sim.valid).shape[1])
    classes = meta["class"].to_list()
    num_vrus = sum(c in VRU_CLASSES for c in classes)
    lat, lon = local_to_latlon(JUNCTION_OFFSET[0], JUNCTION_OFFSET[1], x0, y0)
    rec = pl.DataFrame(
        {
            "recordingId": [recording_id],
            "locationId": [location_id],
            "frameRate": [FRAME_RATE],
            "speedLimit": [SPEED_LIMIT],
            "weekday": [WEEKDAYS[int(rng.integers(0, 5))]],
            "startTime": [int(rng.integers(7, 19))],
            "duration": [round(num_frames / FRAME_RATE, 2)],
            "numTracks": [len(classes)],
            "numVehicles": [len(classes) - num_vrus],
            "numVRUs": [num_vrus],
            "latLocation": [float(lat)],
            "lonLocation": [float(lon)],
            "xUtmOrigin": [x0],
            "yUtmOrigin": [y0],
            "orthoPxToMeter": [px_to_m],
        }
    )
    data = out_dir / "data"
    data.mkdir(parents=True, exist_ok=True)
    prefix = f"{recording_id:02d}"
    _write_csv(meta, data / f"{prefix}_tracksMeta.csv")
    _write_csv(rec, data / f"{prefix}_recordingMeta.csv", float_precision=None)
    _write_csv(tracks, data / f"{prefix}_tracks.csv", float_precision=5)
    return {
        "recording_id": recording_id,
        "location_id": location_id,
        "num_frames": num_frames,
        "num_tracks": len(classes),
        "num_vrus": num_vrus,
        "num_rows": tracks.height,
    }


def _write_job(job: tuple) -> dict:
    return write_recording(*job)


def generate_ind_dataset(
    out_dir: str | Path,
    num_recordings: int,
    seed: int,
    *,
    duration_s: float = 120.0,
    num_workers: int | None = None,
    progress: bool = True,
    config=None,
) -> dict:
    """Write ``num_recordings`` inD-format recordings (ids 0..N-1, locations cycling 4, 1, 2) and their maps.

    Parameters
    ----------
    out_dir : the dataset root (gets ``data/`` and ``maps/lanelets/``).
    duration_s : length of each recording (real ones are ~15-20 min; 120 s keeps tests fast).
    num_workers : processes for the recordings (default: CPU count); 0 or 1 runs in this process.
    config : a :class:`datamodules.generate.traffic.TrafficConfig`; default :func:`ind_traffic_config`.

    Returns
    -------
    dict
        ``out_dir``, ``seed``, ``duration_s``, ``num_recordings``, ``num_rows``, ``seconds``, ``maps`` and per
        recording summaries (also written to ``out_dir/generation.json``).
    """
    start = time.perf_counter()
    out = Path(out_dir)
    locations = [LOCATION_CYCLE[i % len(LOCATION_CYCLE)] for i in range(num_recordings)]
    maps = {}
    for loc in sorted(set(locations)):
        folder, x0, y0, _, _ = LOCATIONS[loc]
        path = out / "maps" / "lanelets" / folder / f"{folder}.osm"
        maps[folder] = write_lanelet_osm(path, location_network(loc, seed), x0, y0)
    jobs = [(out, i, loc, seed, duration_s, config) for i, loc in enumerate(locations)]
    recordings = list(
        parallel_map(_write_job, jobs, num_workers=num_workers, desc="inD recordings", progress=progress, chunksize=1)
    )
    summary = {
        "out_dir": str(out),
        "seed": seed,
        "duration_s": duration_s,
        "num_recordings": num_recordings,
        "num_rows": int(sum(r["num_rows"] for r in recordings)),
        "maps": maps,
        "recordings": recordings,
        "seconds": round(time.perf_counter() - start, 3),
    }
    (out / "generation.json").write_text(json.dumps(summary, indent=2))
    return summary
