"""Generated recordings in the real inD format (IND_FORMAT.md), and the levelX writer it shares with rounD and exiD.

``out_dir/data/XX_{tracks,tracksMeta,recordingMeta}.csv`` at 25 Hz with every column, and one Lanelet2 OSM map per
location under ``out_dir/maps/lanelets/<location folder>/``, whose node lat/lon are the inverse UTM-32N of
(x + xUtmOrigin, y + yUtmOrigin) with the per-location constants of the real recordings. Traffic is one SUMO run per
recording at ``--step-length 0.04`` (25 Hz) on the location's unsignalised junction from the scenario library
(:mod:`datamodules.generate.networks`), with more pedestrians and cyclists and less through traffic than the AV2
generator, and no ego. The tracks are SUMO's exact states (a drone sees them sharply): no noise is added.
Everything is deterministic in ``seed``.

No real inD data is used or shipped: these files only share its layout.

rounD and exiD share inD's files, so the writer here is theirs too: what differs (classes, locations, map folder and
file name, exiD's extra columns) is a :class:`LevelXGenerator`, :data:`IND_GENERATOR` here and the others in
:mod:`datamodules.generate.round_format` and :mod:`datamodules.generate.exid_format`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Callable, Optional
from xml.sax.saxutils import quoteattr

import numpy as np
import polars as pl

from datamodules.generate.demand import DemandLevel
from datamodules.generate.networks import NetworkKind, NetworkSpec
from datamodules.generate.provenance import (
    demand_setting,
    finished_part,
    generating_into,
    record_finished,
    write_if_changed,
    write_summary,
)
from datamodules.generate.recording import AgentClass, Recording, RoadMap
from datamodules.generate.simulation import draw_network, run_sumo
from datamodules.ind_map import UTM_ZONE, local_to_latlon
from datamodules.levelx_formats import IND, LevelXFormat
from datamodules.parallel import parallel_map
from datamodules.scene import write_atomic

FRAME_RATE = 25
#: Simulated seconds before a recording starts, so the junction is already busy at frame 0.
WARMUP_S = 30.0
#: A generated recording's length by default (real ones are ~15-20 min; 120 s keeps tests fast).
DEFAULT_DURATION_S = 120.0
SPEED_LIMIT = 13.88889

#: locationId -> (folder, xUtmOrigin, yUtmOrigin, orthoPxToMeter, junction kind) from real recordingMeta files
#: (location 3 is never seen there, so it is not generated). inD's junctions have no traffic lights.
LOCATIONS = {
    4: ("04_aseag", 297631.31870, 5629917.34465, 0.0126999352667008, NetworkKind.FOUR_WAY_UNSIGNALISED),
    1: ("01_bendplatz", 293487.12240, 5629711.58163, 0.00814636091724916, NetworkKind.FOUR_WAY_UNSIGNALISED),
    2: ("02_frankenburg", 295620.95750, 5628102.04258, 0.00814636091724502, NetworkKind.T_UNSIGNALISED),
}
LOCATION_CYCLE = (4, 1, 2)

#: The recording frame puts the junction here (inD frames have their origin at the image corner: x > 0, y < 0).
JUNCTION_OFFSET = np.array([90.0, -70.0])

#: SUMO classes -> inD class (inD has no motorcycle class: they count as two-wheelers).
IND_CLASSES = {
    AgentClass.CAR: "car",
    AgentClass.TRUCK: "truck_bus",
    AgentClass.BUS: "truck_bus",
    AgentClass.PEDESTRIAN: "pedestrian",
    AgentClass.BICYCLE: "bicycle",
    AgentClass.MOTORCYCLE: "bicycle",
}
#: inD-like demand: an unsignalised junction with steady through traffic and many pedestrians and cyclists.
IND_DEMAND = DemandLevel(vehicles_per_source=(0.06, 0.12), pedestrians=(0.3, 0.6))
VRU_CLASSES = ("pedestrian", "bicycle")
WEEKDAYS = ("monday", "tuesday", "wednesday", "thursday", "friday", "saturday", "sunday")

TRACKS_FLOAT_COLUMNS = (
    "xCenter", "yCenter", "heading", "width", "length", "xVelocity", "yVelocity", "xAcceleration", "yAcceleration",
    "lonVelocity", "latVelocity", "lonAcceleration", "latAcceleration",
)  # fmt: skip


@dataclass(frozen=True)
class Site:
    """One generated location: its recordingMeta constants and the kind of road network it gets."""

    location_id: int
    x_utm_origin: float
    y_utm_origin: float
    ortho_px_to_meter: float
    kind: NetworkKind


#: ``extra_columns(recording, agent_of_row, step_of_row, track_of_row, road_map, offset)``: columns after inD's 17.
ExtraColumns = Callable[..., dict]


@dataclass(frozen=True)
class LevelXGenerator:
    """What one levelX dataset's generated files differ in; the writer below is the same for all.

    Attributes
    ----------
    fmt : the dataset's :class:`~datamodules.levelx_formats.LevelXFormat` (the readers' own): the map folder is
        its first ``maps_dirs``, the location folder its first ``location_folders`` entry.
    sites : the locations, in the order recordings cycle through them.
    classes : ``(AgentClass, class written)`` pairs; ``vru_classes`` count as VRUs (size 0, ``numVRUs``).
    demand : the traffic level; ``speed_limit`` in m/s (None: the network's fastest lane).
    map_file : the map's file name in its location folder (``{folder}`` and ``{location_id}`` are filled in).
    anchor_junction : the junction put at :data:`JUNCTION_OFFSET`; None places the whole network at x > 0,
        y < 0 (the image's top-left corner is the origin, as in every levelX frame) with :data:`FRAME_MARGIN_M`.
    recording_meta_extra : ``(column, value)`` after inD's 15 recordingMeta columns.
    lanes : the simulation reports lanes (vehicle-only networks) and ``extra_columns`` writes columns from them.
    drone_motion : continuous motion (smooth lane changes, boxes on their paths: ``run_sumo(drone_motion=True)``);
        inD keeps SUMO's raw motion, which the figures measured on it were made with.
    """

    fmt: LevelXFormat
    sites: tuple[Site, ...]
    classes: tuple[tuple[AgentClass, str], ...]
    vru_classes: tuple[str, ...]
    demand: DemandLevel
    speed_limit: Optional[float]
    map_file: str = "{folder}.osm"
    anchor_junction: Optional[str] = "c"
    recording_meta_extra: tuple[tuple[str, object], ...] = ()
    lanes: bool = False
    extra_columns: Optional[ExtraColumns] = None
    drone_motion: bool = False

    @property
    def class_of(self) -> dict[AgentClass, str]:
        return dict(self.classes)

    def site(self, location_id: int) -> Site:
        return next(s for s in self.sites if s.location_id == location_id)

    def map_path(self, out_dir: Path, location_id: int) -> Path:
        folder = self.fmt.folders[location_id][0]
        name = self.map_file.format(folder=folder, location_id=location_id)
        return Path(out_dir) / self.fmt.maps_dirs[0] / folder / name


#: With no anchor junction: the network's bounding box starts this far from the image corner.
FRAME_MARGIN_M = 20.0


# --------------------------------------------------------------------------------------------------------------------
# Map
# --------------------------------------------------------------------------------------------------------------------


def location_network(site: Site, seed: int) -> NetworkSpec:
    """The road network of one location: the same for every recording there."""
    return draw_network(site.kind, [int(seed), 1000 + int(site.location_id)])


def network_road_map(spec: NetworkSpec) -> RoadMap:
    """A network's map as SUMO builds it (netconvert only, no traffic)."""
    import tempfile

    from datamodules.generate.networks import build_network
    from datamodules.generate.recording import read_road_map

    with tempfile.TemporaryDirectory(prefix="vrd-sumo-") as tmp:
        return read_road_map(build_network(spec, Path(tmp)))


def map_bounds(road_map: RoadMap) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) corner of every lane boundary and crossing of the map."""
    points = [lane.left_boundary for lane in road_map.lanes.values()]
    points += [lane.right_boundary for lane in road_map.lanes.values()]
    points += [edge for crossing in road_map.crossings for edge in crossing.edges]
    stacked = np.concatenate(points)
    return stacked.min(axis=0), stacked.max(axis=0)


def site_centre(road_map: RoadMap, anchor_junction: str | None) -> np.ndarray:
    """The anchor junction, or the mean of the real junctions' centres (SUMO frame)."""
    if anchor_junction is not None:
        return road_map.junction_centres[anchor_junction]
    return np.mean(list(road_map.junction_centres.values()), axis=0)


def frame_offset(road_map: RoadMap, anchor_junction: str | None = "c") -> np.ndarray:
    """What to add to SUMO coordinates: the anchor junction to :data:`JUNCTION_OFFSET`, or, without one, the
    network's bounding box to x >= margin, y <= -margin (levelX frames: origin at the image's top-left corner)."""
    if anchor_junction is not None:
        return JUNCTION_OFFSET - road_map.junction_centres[anchor_junction]
    low, high = map_bounds(road_map)
    return np.array([FRAME_MARGIN_M - low[0], -FRAME_MARGIN_M - high[1]])


def osm_elements(road_map: RoadMap, offset) -> tuple[list, list, list, dict[str, int]]:
    """The OSM nodes ``(id, x, y)``, ways, lanelet relations of the map (plus ``offset``), and each SUMO lane's
    lanelet relation id. Ids are assigned in a fixed order, so the same map always gets the same ids.

    Each lane is a ``type=lanelet, subtype=road`` relation (``bicycle_lane`` for bike lanes) with its two bounds as
    ways; each SUMO crossing a ``subtype=crosswalk`` lanelet whose left/right are its two edges.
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

    lanelet_of_lane = {}
    for lane_id in sorted(road_map.lanes):
        lane = road_map.lanes[lane_id]
        left = add_way(lane.left_boundary, "line_thin", "dashed")
        right = add_way(lane.right_boundary, "line_thin", "solid")
        lanelet_of_lane[lane_id] = new_id()
        relations.append((lanelet_of_lane[lane_id], left, right, "bicycle_lane" if lane.kind == "BIKE" else "road"))
    for crossing in road_map.crossings:
        edge1, edge2 = crossing.edges
        relations.append((new_id(), add_way(edge1, "zebra_marking", ""), add_way(edge2, "zebra_marking", ""), "crosswalk"))
    return nodes, ways, relations, lanelet_of_lane


def write_lanelet_osm(
    path: Path, road_map: RoadMap, x_utm_origin: float, y_utm_origin: float, offset, zone: int = UTM_ZONE
) -> dict:
    """Write the map (:func:`osm_elements`) as a Lanelet2 OSM map, node lat/lon the inverse UTM (``zone``) of the
    coordinates plus (``x_utm_origin``, ``y_utm_origin``); returns counts."""
    nodes, ways, relations, _ = osm_elements(road_map, offset)
    ids = np.array([n[0] for n in nodes], dtype=np.int64)
    xs = np.array([n[1] for n in nodes])
    ys = np.array([n[2] for n in nodes])
    lat, lon = local_to_latlon(xs, ys, x_utm_origin, y_utm_origin, zone)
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
    write_if_changed(path, ("\n".join(lines) + "\n").encode())  # a rerun keeps the map's cache valid
    return {"nodes": len(nodes), "ways": len(ways), "lanelets": len(relations)}


# --------------------------------------------------------------------------------------------------------------------
# Traffic
# --------------------------------------------------------------------------------------------------------------------


def _contiguous_runs(valid_row: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive (first, last) step ranges of the True runs."""
    v = np.r_[False, valid_row, False].astype(np.int8)
    d = np.diff(v)
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1) - 1
    return list(zip(starts.tolist(), ends.tolist()))


def simulation_to_tables(
    sim: Recording,
    recording_id: int,
    offset,
    min_frames: int = 2,
    generator: "LevelXGenerator | None" = None,
    road_map: RoadMap | None = None,
):
    """A 25 Hz :class:`Recording` as the tracks and tracksMeta tables of one recording (positions plus ``offset``),
    with ``generator``'s classes and extra columns (default inD's).

    An agent with gaps in ``valid`` becomes one track per contiguous run.
    """
    generator = generator or IND_GENERATOR
    class_of, vru_classes = generator.class_of, generator.vru_classes
    agent_rows, step_rows = [], []
    positions, headings, velocities, valid = sim.positions, sim.headings, sim.velocities, sim.valid
    lengths, widths = sim.lengths, sim.widths
    dt = 1.0 / FRAME_RATE
    cols: dict[str, list[np.ndarray]] = {c: [] for c in ("trackId", "frame", "trackLifetime", *TRACKS_FLOAT_COLUMNS)}
    meta_rows = []
    track_id = 0
    for agent in range(positions.shape[0]):
        cls = class_of[sim.agent_classes[agent]]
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
            vru = cls in vru_classes
            width = 0.0 if vru else float(widths[agent])
            length = 0.0 if vru else float(lengths[agent])
            agent_rows.append(np.full(n, agent))
            step_rows.append(frames)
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
    columns = {k: np.concatenate(v) for k, v in cols.items()}
    if generator.extra_columns is not None:
        agent_of_row, step_of_row = np.concatenate(agent_rows), np.concatenate(step_rows)
        columns.update(generator.extra_columns(sim, agent_of_row, step_of_row, columns["trackId"], road_map, offset))
    tracks = pl.DataFrame({"recordingId": np.full(len(columns["frame"]), recording_id, dtype=np.int64), **columns})
    meta_rows = [(*r[:5], round(r[5], 5), round(r[6], 5), r[7]) for r in meta_rows]
    meta = pl.DataFrame(
        meta_rows,
        schema=["recordingId", "trackId", "initialFrame", "finalFrame", "numFrames", "width", "length", "class"],
        orient="row",
    )
    return tracks, meta


def _write_csv(df: pl.DataFrame, path: Path, float_precision: int | None = None) -> None:
    write_atomic(path, lambda handle: df.write_csv(handle, float_precision=float_precision))


def recording_files(out_dir: str | Path, recording_id: int) -> tuple[str, list[Path]]:
    """A levelX recording's file prefix (``"07"``) and its three files under ``out_dir/data``: the tracks' meta,
    the recording's meta and the tracks, in the order they are written (the tracks last)."""
    data = Path(out_dir) / "data"
    prefix = f"{recording_id:02d}"
    return prefix, [data / f"{prefix}_{name}.csv" for name in ("tracksMeta", "recordingMeta", "tracks")]


def write_recording(
    out_dir: Path, recording_id: int, location_id: int, seed: int, duration_s: float, level=None, generator=None
) -> dict:
    """Simulate (one SUMO run) and write one recording's three CSVs; returns its summary.

    The tracks file is written last: a recording is only listed (``*_tracks.csv``) once all three files exist, and
    each file appears whole (written aside, then renamed). A recording an earlier run of the same settings finished
    (killed later) is not simulated again: its recorded summary is returned
    (:func:`~datamodules.generate.provenance.finished_part`).
    """
    prefix, files = recording_files(out_dir, recording_id)
    finished = finished_part(out_dir, prefix)
    if finished is not None:
        return finished
    generator = generator or IND_GENERATOR
    site = generator.site(location_id)
    rng = np.random.default_rng([int(seed), int(recording_id)])
    num_frames = int(round(duration_s * FRAME_RATE))
    run = run_sumo(
        location_network(site, seed),
        [int(seed), int(recording_id), 1],
        end_s=WARMUP_S + duration_s,
        step_s=1.0 / FRAME_RATE,
        level=level or generator.demand,
        lanes=generator.lanes,
        drone_motion=generator.drone_motion,
    )
    # The recording starts once the junction is busy, as a real one does.
    sim = run.recording.window(int(round(WARMUP_S * FRAME_RATE)), num_frames)
    offset = frame_offset(run.road_map, generator.anchor_junction)
    tracks, meta = simulation_to_tables(sim, recording_id, offset, generator=generator, road_map=run.road_map)
    classes = meta["class"].to_list()
    num_vrus = sum(c in generator.vru_classes for c in classes)
    centre = site_centre(run.road_map, generator.anchor_junction) + offset
    lat, lon = local_to_latlon(centre[0], centre[1], site.x_utm_origin, site.y_utm_origin)
    speed_limit = generator.speed_limit
    if speed_limit is None:
        speed_limit = max(lane.speed_limit for lane in run.road_map.lanes.values())
    rec = pl.DataFrame(
        {
            "recordingId": [recording_id],
            "locationId": [location_id],
            "frameRate": [FRAME_RATE],
            "speedLimit": [round(float(speed_limit), 5)],
            "weekday": [WEEKDAYS[int(rng.integers(0, 5))]],
            "startTime": [int(rng.integers(7, 19))],
            "duration": [round(num_frames / FRAME_RATE, 2)],
            "numTracks": [len(classes)],
            "numVehicles": [len(classes) - num_vrus],
            "numVRUs": [num_vrus],
            "latLocation": [float(lat)],
            "lonLocation": [float(lon)],
            "xUtmOrigin": [site.x_utm_origin],
            "yUtmOrigin": [site.y_utm_origin],
            "orthoPxToMeter": [site.ortho_px_to_meter],
            **{name: [value] for name, value in generator.recording_meta_extra},
        }
    )
    files[0].parent.mkdir(parents=True, exist_ok=True)
    _write_csv(meta, files[0])
    _write_csv(rec, files[1], float_precision=None)
    _write_csv(tracks, files[2], float_precision=5)
    summary = {
        "recording_id": recording_id,
        "location_id": location_id,
        "num_frames": num_frames,
        "num_tracks": len(classes),
        "num_vrus": num_vrus,
        "num_rows": tracks.height,
    }
    return record_finished(out_dir, prefix, summary, files)


def write_recordings(
    write: Callable[..., dict], jobs: list[tuple], *, desc: str, num_workers: int | None, progress: bool
) -> list[dict]:
    """The recordings of a generator's run: ``write(*job)`` for each job, over ``num_workers`` processes.

    Parameters
    ----------
    write : a recording writer (``write_recording`` of a format module); module-level, as each job is pickled to
        a spawned worker.
    jobs : its arguments, one tuple per recording.
    desc, num_workers, progress : as :func:`datamodules.parallel.parallel_map`'s.

    Returns
    -------
    list[dict]
        ``write``'s summaries, in the order of ``jobs``.
    """
    # One job per chunk: a recording is a whole SUMO run, so a worker handed several would leave the others idle.
    return list(
        parallel_map(partial(_write_job, write), jobs, num_workers=num_workers, desc=desc, progress=progress, chunksize=1)
    )


def _write_job(write: Callable[..., dict], job: tuple) -> dict:
    return write(*job)


def generate_ind_dataset(out_dir: str | Path, num_recordings: int, seed: int, **kwargs) -> dict:
    """Write ``num_recordings`` inD-format recordings (ids 0..N-1, locations cycling 4, 1, 2) and their maps
    (:func:`generate_levelx_dataset` with :data:`IND_GENERATOR`)."""
    return generate_levelx_dataset(IND_GENERATOR, out_dir, num_recordings, seed, **kwargs)


def generate_levelx_dataset(
    generator: LevelXGenerator,
    out_dir: str | Path,
    num_recordings: int,
    seed: int,
    *,
    duration_s: float = DEFAULT_DURATION_S,
    num_workers: int | None = None,
    progress: bool = True,
    level: DemandLevel | None = None,
) -> dict:
    """Write ``num_recordings`` recordings of ``generator``'s dataset (ids 0..N-1, cycling its sites) and their maps.

    Parameters
    ----------
    out_dir : the dataset root (gets ``data/`` and the maps folder).
    duration_s : length of each recording (default :data:`DEFAULT_DURATION_S`).
    num_workers : processes for the recordings (default: CPU count); 0 or 1 runs in this process.
    level : the demand (:class:`datamodules.generate.demand.DemandLevel`); default the generator's.

    Returns
    -------
    dict
        ``out_dir``, ``seed``, ``duration_s``, ``num_recordings``, ``num_rows``, ``seconds``, ``maps`` and per
        recording summaries (also written to ``out_dir/generation.json``).

    Raises
    ------
    DataError
        If ``out_dir`` was generated with other settings (:func:`~datamodules.generate.provenance.claim_folder`).
    """
    start = time.perf_counter()
    out = Path(out_dir)
    with generating_into(out, recording_settings(generator.fmt.name, num_recordings, seed, duration_s, level)):
        sites = generator.sites
        locations = [sites[i % len(sites)].location_id for i in range(num_recordings)]
        maps = {}
        for loc in sorted(set(locations)):
            site = generator.site(loc)
            path = generator.map_path(out, loc)
            road_map = network_road_map(location_network(site, seed))
            offset = frame_offset(road_map, generator.anchor_junction)
            maps[path.parent.name] = write_lanelet_osm(path, road_map, site.x_utm_origin, site.y_utm_origin, offset)
        jobs = [(out, i, loc, seed, duration_s, level, generator) for i, loc in enumerate(locations)]
        desc = f"{generator.fmt.title} recordings"
        recordings = write_recordings(write_recording, jobs, desc=desc, num_workers=num_workers, progress=progress)
        return write_generation_summary(out, generator.fmt.name, seed, duration_s, recordings, start, maps=maps)


def recording_settings(dataset: str, num_recordings: int, seed: int, duration_s: float, level) -> dict:
    """The settings of a recording generator's run, as :func:`~datamodules.generate.provenance.claim_folder` records
    them (every argument that changes what is written)."""
    return {"generator": dataset, "num_recordings": num_recordings, "seed": seed, "duration_s": duration_s,
            "level": demand_setting(level)}  # fmt: skip


def write_generation_summary(
    out: Path, dataset: str, seed: int, duration_s: float, recordings: list[dict], started: float, **extra
) -> dict:
    """A generated dataset's summary (its settings, rows, ``extra`` such as its maps, each recording's summary and
    the seconds since ``started``, a ``time.perf_counter()``), written atomically to ``out/generation.json``."""
    summary = {
        "dataset": dataset,
        "out_dir": str(out),
        "seed": seed,
        "duration_s": duration_s,
        "num_recordings": len(recordings),
        "num_rows": int(sum(r["num_rows"] for r in recordings)),
        **extra,
        "recordings": recordings,
        "seconds": round(time.perf_counter() - started, 3),
    }
    return write_summary(out, summary)


#: inD: its classes and locations (LOCATIONS), each junction at :data:`JUNCTION_OFFSET`.
IND_GENERATOR = LevelXGenerator(
    fmt=IND,
    sites=tuple(Site(loc, *LOCATIONS[loc][1:]) for loc in LOCATION_CYCLE),
    classes=tuple(IND_CLASSES.items()),
    vru_classes=VRU_CLASSES,
    demand=IND_DEMAND,
    speed_limit=SPEED_LIMIT,
)
