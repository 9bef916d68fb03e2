"""Write simulated traffic as an Argoverse 2 motion-forecasting dataset (same files, same layout, same schema).

Layout::

    out_dir/{train,val,test}/<scenario_id>/scenario_<scenario_id>.parquet
    out_dir/{train,val,test}/<scenario_id>/log_map_archive_<scenario_id>.json

Each scenario is 11 s at 10 Hz (110 steps, the present at index 49), built as av2's ``ArgoverseScenario`` and written
by :func:`serialize_scenario_parquet`, whose bytes equal av2's ``serialize_argoverse_scenario_parquet`` (a test
checks) at a fraction of its cost; the map JSON loads with ``ArgoverseStaticMap.from_json``. As in the official
release, the test split stops at the present: its tracks have no future, so only ``vrd predict`` runs on it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import time
import uuid
from pathlib import Path
from typing import Optional

import numpy as np

from datamodules.parallel import parallel_map
from datamodules.generate.roads import RoadNetwork, random_network
from datamodules.generate.traffic import Simulation, TrafficConfig, simulate

NUM_STEPS = 110
PRESENT_INDEX = 49
RATE_HZ = 10.0
SPLITS = ("train", "val", "test")
#: City names as they appear in the ``city`` column of the real AV2 motion-forecasting parquet files.
CITIES = ("austin", "dearborn", "miami", "palo-alto", "pittsburgh", "washington-dc")
#: Tracks seen for fewer steps are dropped (the shortest AV2 tracks have about 10 states).
MIN_TRACK_STEPS = 10
#: Fully observed movers closer than this to the AV at the present step are SCORED_TRACKs.
SCORED_RADIUS_M = 50.0
_DYNAMIC = {"vehicle", "pedestrian", "cyclist", "bus", "motorcyclist"}
#: AV2 timestamps are GPS nanoseconds around 3.16e17.
_EPOCH_NS = 315_966_000_000_000_000


def scenario_seed(seed: int, index: int) -> np.random.SeedSequence:
    """The seed of scenario ``index``: independent of how many scenarios are generated or which worker runs it."""
    return np.random.SeedSequence([int(seed), int(index)])


def assign_splits(num_scenarios: int, seed: int, split_fractions=(0.7, 0.15, 0.15)) -> list[str]:
    """Split name of every scenario index (a seeded shuffle, so splits do not follow the index order)."""
    fractions = np.asarray(split_fractions, dtype=float)
    if len(fractions) != 3 or np.any(fractions < 0) or fractions.sum() <= 0:
        raise ValueError(f"split_fractions must be three non-negative numbers, got {split_fractions}")
    fractions = fractions / fractions.sum()
    counts = np.floor(fractions * num_scenarios).astype(int)
    counts[0] += num_scenarios - counts.sum()  # rounding leftovers go to train
    labels = np.repeat(np.arange(3), counts)
    order = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5B117])).permutation(num_scenarios)
    out = [""] * num_scenarios
    for position, index in enumerate(order):
        out[index] = SPLITS[labels[position]]
    return out


# --------------------------------------------------------------------------------------------------------------------
# One scenario
# --------------------------------------------------------------------------------------------------------------------


class _CityFrame:
    """A rigid transform from the simulator's local frame into a city-like frame (kilometres from the origin)."""

    def __init__(self, rng: np.random.Generator):
        self.angle = float(rng.uniform(-math.pi, math.pi))
        self.offset = rng.uniform(-4000.0, 6000.0, size=2)
        c, s = math.cos(self.angle), math.sin(self.angle)
        self.rotation = np.array([[c, -s], [s, c]])
        # A gently sloped ground plane, so map heights are plausible rather than all zero.
        self.ground = (float(rng.uniform(0.0, 250.0)), rng.normal(0.0, 0.01, size=2))

    def points(self, xy: np.ndarray) -> np.ndarray:
        return xy @ self.rotation.T + self.offset

    def vectors(self, v: np.ndarray) -> np.ndarray:
        return v @ self.rotation.T

    def height(self, xy_city: np.ndarray) -> np.ndarray:
        return self.ground[0] + (xy_city - self.offset) @ self.ground[1]


def _choose_focal(sim: Simulation, rng: np.random.Generator) -> Optional[int]:
    """The most "interesting" fully observed non-AV vehicle: turning, changing speed, and near the AV."""
    full = sim.valid.all(axis=1)
    candidates = [
        i for i in range(len(sim.track_ids)) if full[i] and i != sim.ego_index and sim.object_types[i] in ("vehicle", "bus")
    ]
    if not candidates:
        return None
    scores = []
    for i in candidates:
        heading_change = abs(float(np.diff(np.unwrap(sim.headings[i].astype(np.float64))).sum()))
        speed = np.linalg.norm(sim.velocities[i], axis=1)
        distance = 0.0
        if sim.ego_index is not None:
            distance = float(np.linalg.norm(sim.positions[i, PRESENT_INDEX] - sim.positions[sim.ego_index, PRESENT_INDEX]))
        moving = 1.0 if speed.mean() > 1.0 else 0.0
        scores.append(heading_change + 0.3 * (speed.max() - speed.min()) + moving - distance / 60.0 + rng.uniform(0, 0.3))
    return candidates[int(np.argmax(scores))]


def build_scenario(seed: int, index: int, config: Optional[TrafficConfig] = None):
    """Simulate scenario ``index`` of the dataset seeded ``seed``.

    Returns
    -------
    scenario : av2.datasets.motion_forecasting.data_schema.ArgoverseScenario
    map_json : dict
        Ready for ``json.dump``, in the ``log_map_archive_*.json`` format.
    """
    from av2.datasets.motion_forecasting.data_schema import ArgoverseScenario, ObjectState, ObjectType, Track, TrackCategory

    rng = np.random.default_rng(scenario_seed(seed, index))
    scenario_id = str(uuid.UUID(bytes=rng.bytes(16), version=4))
    config = config or TrafficConfig(with_ego=True)
    for _attempt in range(10):
        network = random_network(rng)
        sim = simulate(network, rng, duration_s=NUM_STEPS / RATE_HZ, rate_hz=RATE_HZ, config=config)
        focal = _choose_focal(sim, rng)
        if focal is not None and sim.ego_index is not None:
            break
    else:  # pragma: no cover - every layout yields fully observed vehicles in practice
        raise RuntimeError(f"scenario {index} of seed {seed}: no fully observed vehicle for the focal track")

    frame = _CityFrame(rng)
    positions = frame.points(sim.positions.astype(np.float64))
    velocities = frame.vectors(sim.velocities.astype(np.float64))
    headings = (sim.headings.astype(np.float64) + frame.angle + math.pi) % (2 * math.pi) - math.pi
    ego_present = positions[sim.ego_index, PRESENT_INDEX]

    tracks = []
    for i, track_id in enumerate(sim.track_ids):
        steps = np.flatnonzero(sim.valid[i])
        if len(steps) < MIN_TRACK_STEPS:
            continue
        object_type = sim.object_types[i]
        full = len(steps) == NUM_STEPS
        if i == focal:
            category = TrackCategory.FOCAL_TRACK
        elif i == sim.ego_index or not full:
            category = TrackCategory.UNSCORED_TRACK if full else TrackCategory.TRACK_FRAGMENT
        elif object_type in _DYNAMIC and np.linalg.norm(positions[i, PRESENT_INDEX] - ego_present) < SCORED_RADIUS_M:
            category = TrackCategory.SCORED_TRACK
        else:
            category = TrackCategory.UNSCORED_TRACK
        xy, vel, yaw = positions[i, steps].tolist(), velocities[i, steps].tolist(), headings[i, steps].tolist()
        states = [
            ObjectState(
                observed=bool(t <= PRESENT_INDEX),
                timestep=int(t),
                position=(xy[k][0], xy[k][1]),
                heading=yaw[k],
                velocity=(vel[k][0], vel[k][1]),
            )
            for k, t in enumerate(steps.tolist())
        ]
        tracks.append(Track(track_id=track_id, object_states=states, object_type=ObjectType(object_type), category=category))

    start_ns = _EPOCH_NS + int(rng.integers(0, 30_000_000)) * 1_000_000_000 + int(rng.integers(0, 10)) * 10_000_000
    timestamps = start_ns + np.arange(NUM_STEPS, dtype=np.int64) * int(1e9 / RATE_HZ)
    scenario = ArgoverseScenario(
        scenario_id=scenario_id,
        timestamps_ns=timestamps,
        tracks=tracks,
        focal_track_id=sim.track_ids[focal],
        city_name=CITIES[int(rng.integers(len(CITIES)))],
        map_id=int(rng.integers(10_000, 100_000)),
        slice_id=str(uuid.UUID(bytes=rng.bytes(16), version=4)),
    )
    return scenario, map_to_json(network, frame)


def map_json_text(map_json: dict) -> str:
    """``json.dumps(map_json, separators=(",", ":"))``, identical output, ~3x faster for the long point lists.

    Point lists are formatted directly (``%r`` of a float is exactly what ``json`` writes) and spliced into the
    dump of the remaining structure.
    """
    pieces: list[str] = []

    def mark(points: list[dict]) -> str:
        pieces.append("[" + ",".join('{"x":%r,"y":%r,"z":%r}' % (p["x"], p["y"], p["z"]) for p in points) + "]")
        return f"@@{len(pieces) - 1}@@"

    skeleton = {
        "drivable_areas": {
            k: {**area, "area_boundary": mark(area["area_boundary"])} for k, area in map_json["drivable_areas"].items()
        },
        "lane_segments": {
            k: {
                **lane,
                **{key: mark(lane[key]) for key in ("centerline", "left_lane_boundary", "right_lane_boundary")},
            }
            for k, lane in map_json["lane_segments"].items()
        },
        "pedestrian_crossings": {
            k: {**cw, "edge1": mark(cw["edge1"]), "edge2": mark(cw["edge2"])}
            for k, cw in map_json["pedestrian_crossings"].items()
        },
    }
    text = json.dumps(skeleton, separators=(",", ":"))
    return re.sub(r'"@@(\d+)@@"', lambda m: pieces[int(m.group(1))], text)


def _xyz(points: np.ndarray, frame: _CityFrame) -> list[dict]:
    city = frame.points(points)
    # Centimetres, like the real files; rounding in numpy keeps this cheap for thousands of points.
    xyz = np.round(np.concatenate([city, frame.height(city)[:, None]], axis=1), 2).tolist()
    return [{"x": x, "y": y, "z": z} for x, y, z in xyz]


def map_to_json(network: RoadNetwork, frame: _CityFrame) -> dict:
    """The network in the ``log_map_archive_*.json`` schema (keys as in real AV2 files, including ``centerline``)."""
    lanes = {}
    for lane in network.lanes.values():
        lanes[str(lane.id)] = {
            "centerline": _xyz(lane.centerline, frame),
            "id": lane.id,
            "is_intersection": lane.is_intersection,
            "lane_type": lane.kind.value,
            "left_lane_boundary": _xyz(lane.left_boundary, frame),
            "left_lane_mark_type": lane.left_mark.value,
            "left_neighbor_id": lane.left_neighbor,
            "predecessors": list(lane.predecessors),
            "right_lane_boundary": _xyz(lane.right_boundary, frame),
            "right_lane_mark_type": lane.right_mark.value,
            "right_neighbor_id": lane.right_neighbor,
            "successors": list(lane.successors),
        }
    crossings = {
        str(cw.id): {"edge1": _xyz(cw.edge1, frame), "edge2": _xyz(cw.edge2, frame), "id": cw.id} for cw in network.crosswalks
    }
    first_area_id = max(network.lanes) + 10_000
    areas = {
        str(first_area_id + k): {"area_boundary": _xyz(polygon, frame), "id": first_area_id + k}
        for k, polygon in enumerate(network.drivable_areas)
    }
    return {"drivable_areas": areas, "lane_segments": lanes, "pedestrian_crossings": crossings}


# --------------------------------------------------------------------------------------------------------------------
# The dataset
# --------------------------------------------------------------------------------------------------------------------


def serialize_scenario_parquet(save_path: Path, scenario) -> None:
    """Write ``scenario`` exactly as av2's ``serialize_argoverse_scenario_parquet`` does, about 20 times faster.

    av2 builds one small DataFrame per track and concatenates them, which costs ~200 ms per scenario with pandas'
    Arrow-backed strings; this builds the same columns (same order, dtypes and values) in one go. The tests check
    that both functions write identical files, so readers cannot tell them apart.
    """
    import pandas as pd

    counts = [len(track.object_states) for track in scenario.tracks]
    # One pass over the states into a float table (bools and step indices are exact in float64).
    table = np.array(
        [
            (s.observed, s.timestep, s.position[0], s.position[1], s.heading, s.velocity[0], s.velocity[1])
            for track in scenario.tracks
            for s in track.object_states
        ],
        dtype=np.float64,
    ).reshape(-1, 7)
    columns = {
        "observed": table[:, 0].astype(bool),
        "track_id": np.repeat(np.array([track.track_id for track in scenario.tracks], dtype=object), counts),
        "object_type": np.repeat(np.array([track.object_type.value for track in scenario.tracks], dtype=object), counts),
        "object_category": np.repeat(np.array([track.category.value for track in scenario.tracks], dtype=np.int64), counts),
        "timestep": table[:, 1].astype(np.int64),
        "position_x": table[:, 2].copy(),
        "position_y": table[:, 3].copy(),
        "heading": table[:, 4].copy(),
        "velocity_x": table[:, 5].copy(),
        "velocity_y": table[:, 6].copy(),
    }
    frame = pd.DataFrame({name: pd.Series(values) for name, values in columns.items()})
    # The scenario-level columns, assigned as scalars in av2's order so their dtypes match.
    frame["scenario_id"] = scenario.scenario_id
    frame["start_timestamp"] = scenario.timestamps_ns[0]
    frame["end_timestamp"] = scenario.timestamps_ns[-1]
    frame["num_timestamps"] = len(scenario.timestamps_ns)
    frame["focal_track_id"] = scenario.focal_track_id
    frame["city"] = scenario.city_name
    if scenario.map_id is not None:
        frame["map_id"] = scenario.map_id
    if scenario.slice_id is not None:
        frame["slice_id"] = scenario.slice_id
    frame.to_parquet(save_path)


def _scenario_id(seed: int, index: int) -> str:
    """The id :func:`build_scenario` gives scenario ``index`` (its first draw), without simulating it."""
    rng = np.random.default_rng(scenario_seed(seed, index))
    return str(uuid.UUID(bytes=rng.bytes(16), version=4))


def _paths(out_dir: Path, split: str, scenario_id: str) -> tuple[Path, Path]:
    folder = out_dir / split / scenario_id
    return folder / f"scenario_{scenario_id}.parquet", folder / f"log_map_archive_{scenario_id}.json"


def without_future(scenario):
    """The scenario cut at the present, as the official AV2 test split is: later states and empty tracks go."""
    tracks = []
    for track in scenario.tracks:
        states = [state for state in track.object_states if state.timestep <= PRESENT_INDEX]
        if states:
            tracks.append(dataclasses.replace(track, object_states=states))
    return dataclasses.replace(scenario, tracks=tracks)


def _write_one(task: tuple[str, int, int, str]) -> bool:
    """Build and write one scenario; False when it was already complete on disk (resume)."""
    out_dir, seed, index, split = task
    out = Path(out_dir)
    parquet_path, map_path = _paths(out, split, _scenario_id(seed, index))
    if parquet_path.exists() and map_path.exists():
        return False
    scenario, map_json = build_scenario(seed, index)
    if split == "test":
        scenario = without_future(scenario)
    parquet_path.parent.mkdir(parents=True, exist_ok=True)
    for stale in parquet_path.parent.glob("*.tmp*"):  # left by an interrupted run
        stale.unlink(missing_ok=True)
    # Temp names in the same folder, then os.replace: a crash never leaves a half-written file under the real name.
    # The map goes first and the parquet last, so "both exist" means the scenario is complete.
    suffix = f".tmp{os.getpid()}"
    tmp_map = map_path.with_name(map_path.name + suffix)
    tmp_map.write_text(map_json_text(map_json))
    os.replace(tmp_map, map_path)
    tmp_parquet = parquet_path.with_name(parquet_path.name + suffix)
    serialize_scenario_parquet(tmp_parquet, scenario)
    os.replace(tmp_parquet, parquet_path)
    return True


def generate_av2_dataset(
    out_dir,
    num_scenarios: int,
    seed: int,
    *,
    split_fractions=(0.7, 0.15, 0.15),
    num_workers: Optional[int] = None,
    progress: bool = True,
) -> dict:
    """Generate ``num_scenarios`` simulated scenarios in the Argoverse 2 motion-forecasting layout.

    Parameters
    ----------
    out_dir : str or Path
    num_scenarios : int
    seed : int
        Scenario ``i`` depends only on ``(seed, i)``; the split assignment only on ``(seed, num_scenarios)``.
    split_fractions : (train, val, test)
    num_workers : int, optional
        Processes; ``os.cpu_count()`` when None, 0 or 1 runs in this process.
    progress : bool
        Show a tqdm bar.

    Returns
    -------
    dict
        ``out_dir``, ``num_scenarios``, ``written``, ``skipped`` (already complete), ``splits`` (count per split),
        ``seconds``.
    """
    started = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    splits = assign_splits(num_scenarios, seed, split_fractions)
    tasks = [(str(out), int(seed), i, splits[i]) for i in range(num_scenarios)]
    written = sum(parallel_map(_write_one, tasks, num_workers=num_workers, desc="generate av2", progress=progress))
    return {
        "out_dir": str(out),
        "num_scenarios": num_scenarios,
        "written": written,
        "skipped": num_scenarios - written,
        "splits": {name: splits.count(name) for name in SPLITS},
        "seconds": round(time.perf_counter() - started, 3),
    }
