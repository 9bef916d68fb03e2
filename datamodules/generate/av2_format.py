"""Write SUMO traffic as an Argoverse 2 motion-forecasting dataset (same files, same layout, same schema).

Layout::

    out_dir/{train,val,test}/<scenario_id>/scenario_<scenario_id>.parquet
    out_dir/{train,val,test}/<scenario_id>/log_map_archive_<scenario_id>.json

Scenarios come in runs: scenario ``i`` is scene ``i % SCENES_PER_RUN`` of SUMO run ``i // SCENES_PER_RUN``. A run
simulates one network of the library (:mod:`datamodules.generate.networks`, the kind cycling with the run index, the
geometry and demand drawn from ``(seed, run)``) and is cut into consecutive 11 s windows at 10 Hz (110 steps, the
present at index 49), each giving ``AVS_PER_WINDOW`` scenes with a different vehicle as the AV. So scenario ``i``
depends only on ``(seed, i)``. This writer adds what a real log has and a simulation lacks: a city frame, the AV's
sensor range, tracker noise and track dropouts.

Scenarios are av2 ``ArgoverseScenario`` objects written by :func:`serialize_scenario_parquet`, whose bytes equal av2's
``serialize_argoverse_scenario_parquet`` (a test checks) at a fraction of its cost; the map JSON loads with
``ArgoverseStaticMap.from_json``. As in the official release, the test split stops at the present: its tracks have no
future, so only ``vrd predict`` runs on it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import time
import uuid
from pathlib import Path
from typing import Optional

import numpy as np

from datamodules.parallel import parallel_map
from datamodules.generate.networks import NetworkKind
from datamodules.generate.provenance import generating_into, write_summary
from datamodules.generate.recording import AgentClass, Recording, RoadMap
from datamodules.generate.simulation import SimulationRun, draw_network, run_sumo
from datamodules.scene import remove_stale_temp_files, write_atomic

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
#: Tracks farther than this from the AV are not observed (AV2's tracker sees about this far).
SENSOR_RANGE_M = 100.0
#: Lanes, crossings and drivable areas within this distance of the AV's path are in the scenario's map.
MAP_RADIUS_M = 150.0
#: Longest lane segment written, metres (real AV2 segments are mostly 10-40 m long).
LANE_SEGMENT_M = 25.0
#: Scenes cut from one SUMO run, and how many of them share one 11 s window (each with its own AV).
SCENES_PER_RUN = 16
AVS_PER_WINDOW = 2
#: Simulated time before the first window, so the network has filled with traffic.
WARMUP_S = 40.0
#: The network kind of run ``r`` is ``RUN_KINDS[r % len(RUN_KINDS)]``: every kind appears, urban ones most.
RUN_KINDS = (
    NetworkKind.FOUR_WAY_SIGNALISED,
    NetworkKind.T_UNSIGNALISED,
    NetworkKind.ARTERIAL,
    NetworkKind.ROUNDABOUT,
    NetworkKind.FOUR_WAY_UNSIGNALISED,
    NetworkKind.HIGHWAY_RAMPS,
    NetworkKind.T_SIGNALISED,
    NetworkKind.MERGE,
)
#: Tracker noise (standard deviations): position (m), heading (rad), velocity (m/s); the AV's pose is exact.
POSITION_NOISE_M = 0.05
HEADING_NOISE_RAD = 0.01
VELOCITY_NOISE_MPS = 0.08
#: Chance that a track other than the AV's and the focal one loses a few consecutive detections.
DROPOUT_PROBABILITY = 0.15
DROPOUT_STEPS = (2, 10)
#: SUMO classes -> AV2 ``ObjectType`` values.
AV2_OBJECT_TYPES = {
    AgentClass.CAR: "vehicle",
    AgentClass.TRUCK: "vehicle",
    AgentClass.BUS: "bus",
    AgentClass.MOTORCYCLE: "motorcyclist",
    AgentClass.BICYCLE: "cyclist",
    AgentClass.PEDESTRIAN: "pedestrian",
}
_WINDOWS_PER_RUN = SCENES_PER_RUN // AVS_PER_WINDOW
_WINDOW_S = NUM_STEPS / RATE_HZ
#: AV2 timestamps are GPS nanoseconds around 3.16e17.
_EPOCH_NS = 315_966_000_000_000_000


def scenario_seed(seed: int, index: int) -> np.random.SeedSequence:
    """The seed of scenario ``index``: independent of how many scenarios are generated or which worker runs it."""
    return np.random.SeedSequence([int(seed), int(index)])


def _run_seed(seed: int, run: int, stream: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([int(seed), 0x5C3E, int(run), int(stream)])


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
# One run
# --------------------------------------------------------------------------------------------------------------------


class _CityFrame:
    """A rigid transform from SUMO's frame into a city-like frame (kilometres from the origin)."""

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


class _Points(list):
    """A JSON point list that carries its own JSON text, so a run renders each polyline once for all its scenes."""

    json: str


def _point_list_text(points) -> str:
    """``json.dumps`` of ``[{"x":..,"y":..,"z":..}, ...]`` without spaces (``%r`` of a float is what ``json`` writes)."""
    return "[" + ",".join('{"x":%r,"y":%r,"z":%r}' % (p["x"], p["y"], p["z"]) for p in points) + "]"


def _xyz(points: np.ndarray, frame: _CityFrame) -> _Points:
    city = frame.points(np.asarray(points, dtype=np.float64))
    # Centimetres, like the real files; rounding in numpy keeps this cheap for thousands of points.
    xyz = np.round(np.concatenate([city, frame.height(city)[:, None]], axis=1), 2).tolist()
    out = _Points({"x": x, "y": y, "z": z} for x, y, z in xyz)
    out.json = _point_list_text(out)
    return out


def _mark_types(road_map: RoadMap, lane) -> tuple[str, str]:
    """AV2 paint of the lane's left and right boundary."""
    if lane.is_intersection:
        return "NONE", "NONE"
    left = "DASHED_WHITE" if lane.left_neighbor else "DOUBLE_SOLID_YELLOW"
    right = "DASHED_WHITE" if lane.right_neighbor else "SOLID_WHITE"
    if not lane.left_neighbor:
        # A road without an opposite direction (highway, ramp) has a solid white left edge.
        start, end = lane.edge.split("_", 1) if "_" in lane.edge else (lane.edge, "")
        if f"{end}_{start}_0" not in road_map.lanes:
            left = "SOLID_WHITE"
    return left, right


@dataclasses.dataclass
class _RunMap:
    """A run's whole map in the city frame, ready to be cropped per scene."""

    lanes: dict[int, dict]
    lane_points: dict[int, np.ndarray]
    crossings: dict[int, dict]
    crossing_points: dict[int, np.ndarray]
    areas: dict[int, dict]
    area_points: dict[int, np.ndarray]


def _pieces(points: np.ndarray, num: int) -> list[np.ndarray]:
    """``points`` cut into ``num`` consecutive pieces of (about) equal point count, sharing their end points."""
    cuts = np.linspace(0, len(points) - 1, num + 1).round().astype(int)
    return [points[a : b + 1] for a, b in zip(cuts[:-1], cuts[1:])]


def _num_pieces(lane) -> int:
    length = float(np.linalg.norm(np.diff(lane.centerline, axis=0), axis=1).sum())
    return max(1, min(len(lane.centerline) - 1, int(math.ceil(length / LANE_SEGMENT_M))))


def _run_map(road_map: RoadMap, frame: _CityFrame, first_id: int) -> _RunMap:
    """The run's map in AV2 terms. SUMO lanes are whole edges long; AV2 lane segments are short (av2 samples their
    centerlines at a fixed number of points), so each lane is cut into pieces of at most ``LANE_SEGMENT_M``."""
    names = sorted(road_map.lanes)
    counts = {name: _num_pieces(road_map.lanes[name]) for name in names}
    piece_ids, next_id = {}, first_id
    for name in names:
        piece_ids[name] = list(range(next_id, next_id + counts[name]))
        next_id += counts[name]
    lanes, lane_points = {}, {}
    for name in names:
        lane = road_map.lanes[name]
        left_mark, right_mark = _mark_types(road_map, lane)
        ids = piece_ids[name]
        pieces = zip(_pieces(lane.centerline, len(ids)), _pieces(lane.left_boundary, len(ids)), _pieces(lane.right_boundary, len(ids)))

        def neighbour(other: Optional[str], k: int) -> Optional[int]:
            # Side by side only when the neighbour lane is cut the same way (lanes of one edge almost always are).
            return piece_ids[other][k] if other and counts[other] == len(ids) else None

        for k, (centre, left, right) in enumerate(pieces):
            lane_id = ids[k]
            lanes[lane_id] = {
                "centerline": _xyz(centre, frame),
                "id": lane_id,
                "is_intersection": lane.is_intersection,
                "lane_type": lane.kind,
                "left_lane_boundary": _xyz(left, frame),
                "left_lane_mark_type": left_mark,
                "left_neighbor_id": neighbour(lane.left_neighbor, k),
                "predecessors": [piece_ids[p][-1] for p in lane.predecessors] if k == 0 else [ids[k - 1]],
                "right_lane_boundary": _xyz(right, frame),
                "right_lane_mark_type": right_mark,
                "right_neighbor_id": neighbour(lane.right_neighbor, k),
                "successors": [piece_ids[n][0] for n in lane.successors] if k == len(ids) - 1 else [ids[k + 1]],
            }
            lane_points[lane_id] = frame.points(centre)
    next_id += 1000
    crossings, crossing_points = {}, {}
    for k, crossing in enumerate(road_map.crossings):
        edge1, edge2 = crossing.edges
        crossings[next_id + k] = {"edge1": _xyz(edge1, frame), "edge2": _xyz(edge2, frame), "id": next_id + k}
        crossing_points[next_id + k] = frame.points(crossing.centerline)
    next_id += len(road_map.crossings) + 1000
    areas, area_points = {}, {}
    for k, polygon in enumerate([*road_map.junctions, *road_map.road_areas]):
        areas[next_id + k] = {"area_boundary": _xyz(polygon, frame), "id": next_id + k}
        area_points[next_id + k] = frame.points(polygon)
    return _RunMap(lanes, lane_points, crossings, crossing_points, areas, area_points)


def _near(points: dict[int, np.ndarray], path: np.ndarray, radius: float) -> list[int]:
    """Ids whose polyline comes within ``radius`` of the (subsampled) ``path``."""
    return [k for k, p in points.items() if (np.linalg.norm(p[:, None] - path[None], axis=2) < radius).any()]


def _scene_map(run_map: _RunMap, av_path: np.ndarray) -> dict:
    """The map JSON of one scene: what lies near the AV's path, with the lane graph cut to the kept lanes."""
    path = av_path[::10]
    kept = set(_near(run_map.lane_points, path, MAP_RADIUS_M))
    lanes = {}
    for lane_id in sorted(kept):
        lane = run_map.lanes[lane_id]
        lanes[str(lane_id)] = {
            **lane,
            "predecessors": [p for p in lane["predecessors"] if p in kept],
            "successors": [s for s in lane["successors"] if s in kept],
            "left_neighbor_id": lane["left_neighbor_id"] if lane["left_neighbor_id"] in kept else None,
            "right_neighbor_id": lane["right_neighbor_id"] if lane["right_neighbor_id"] in kept else None,
        }
    crossings = {str(k): run_map.crossings[k] for k in sorted(_near(run_map.crossing_points, path, MAP_RADIUS_M))}
    areas = {str(k): run_map.areas[k] for k in sorted(_near(run_map.area_points, path, MAP_RADIUS_M))}
    return {"drivable_areas": areas, "lane_segments": lanes, "pedestrian_crossings": crossings}


def _av_candidates(window: Recording, used: set[str], rng: np.random.Generator) -> list[int]:
    """Vehicles seen over the whole window, best first, each tier in seeded order.

    Tiers: moving cars not yet an AV in this run, then standing ones, then cars that were an AV in an earlier window,
    then trucks (a quiet window may have no fresh car).
    """
    full = window.valid.all(axis=1)
    moving = window.speeds.mean(axis=1) > 2.0
    order = rng.permutation(len(window.agent_ids))

    def tier(i: int) -> int:
        agent_class, fresh = window.agent_classes[i], window.agent_ids[i] not in used
        if agent_class == AgentClass.CAR:
            return (0 if moving[i] else 1) if fresh else 2
        return 3 if agent_class == AgentClass.TRUCK else 4  # the AV's track is an AV2 "vehicle"

    candidates = [int(i) for i in order if full[i] and tier(int(i)) < 4]
    return sorted(candidates, key=tier)  # stable: the seeded order holds within a tier


def _choose_focal(window: Recording, visible: np.ndarray, av: int, rng: np.random.Generator) -> Optional[int]:
    """The most "interesting" fully observed non-AV vehicle (else cyclist): turning, changing speed, near the AV."""
    observed = [i for i in range(len(window.agent_ids)) if visible[i].all() and i != av]
    candidates = [i for i in observed if AV2_OBJECT_TYPES[window.agent_classes[i]] in ("vehicle", "bus")]
    candidates = candidates or [i for i in observed if AV2_OBJECT_TYPES[window.agent_classes[i]] in ("cyclist", "motorcyclist")]
    if not candidates:
        return None
    scores = []
    for i in candidates:
        heading_change = abs(float(np.diff(np.unwrap(window.headings[i])).sum()))
        speed = window.speeds[i]
        distance = float(np.linalg.norm(window.positions[i, PRESENT_INDEX] - window.positions[av, PRESENT_INDEX]))
        moving = 1.0 if speed.mean() > 1.0 else 0.0
        scores.append(heading_change + 0.3 * (speed.max() - speed.min()) + moving - distance / 60.0 + rng.uniform(0, 0.3))
    return candidates[int(np.argmax(scores))]


def _simulate_run(seed: int, run: int, num_windows: int) -> SimulationRun:
    """SUMO run ``run`` of dataset ``seed``, simulated far enough for its first ``num_windows`` windows.

    The flows always last the whole run, so a run simulated for fewer windows is an exact prefix of a longer one.
    """
    kind = RUN_KINDS[run % len(RUN_KINDS)]
    spec = draw_network(kind, _run_seed(seed, run, 0))
    full_s = WARMUP_S + _WINDOWS_PER_RUN * _WINDOW_S
    end_s = WARMUP_S + num_windows * _WINDOW_S
    return run_sumo(spec, _run_seed(seed, run, 1), end_s=end_s, step_s=1.0 / RATE_HZ, demand_end_s=full_s)


def _run_scenes(seed: int, run: int, scene_indices: list[int]) -> dict[int, tuple]:
    """Scenes ``scene_indices`` (within the run) as ``{scene: (ScenarioTable, map_json)}``."""
    windows_needed = max(scene_indices) // AVS_PER_WINDOW + 1
    sim = _simulate_run(seed, run, windows_needed)
    rng = np.random.default_rng(_run_seed(seed, run, 2))
    frame = _CityFrame(rng)
    city_name = CITIES[int(rng.integers(len(CITIES)))]
    map_id = int(rng.integers(10_000, 100_000))
    run_start_ns = _EPOCH_NS + int(rng.integers(0, 30_000_000)) * 1_000_000_000
    run_map = _run_map(sim.road_map, frame, first_id=int(rng.integers(10_000, 90_000)) * 1000)
    # Track ids: the agent's number in the run (AV2 ids are numeric strings), the same in every scene of the run.
    track_numbers = {agent_id: k + 1 for k, agent_id in enumerate(sim.recording.agent_ids)}
    warmup_steps = int(round(WARMUP_S * RATE_HZ))
    used: set[str] = set()
    out = {}
    # Every scene of the needed windows is drawn, in order, so a scene's AV does not depend on which scenes are asked.
    for scene in range(windows_needed * AVS_PER_WINDOW):
        window_index, slot = divmod(scene, AVS_PER_WINDOW)
        first_step = warmup_steps + window_index * NUM_STEPS
        window = sim.recording.window(first_step, NUM_STEPS)
        scene_rng = np.random.default_rng(_run_seed(seed, run, 1000 + scene))
        # The AV: the first candidate that has a fully observed vehicle around it to be the focal track.
        for av in _av_candidates(window, used, scene_rng):
            distance = np.linalg.norm(window.positions - window.positions[av][None], axis=2)
            visible = window.valid & (distance <= SENSOR_RANGE_M)
            focal = _choose_focal(window, visible, av, scene_rng)
            if focal is not None:
                break
        else:
            raise RuntimeError(
                f"seed {seed} run {run} ({sim.kind.value}) window {window_index}: no vehicle seen throughout with "
                "another fully observed vehicle near it"
            )
        used.add(window.agent_ids[av])
        if scene not in scene_indices:
            continue
        out[scene] = _scene(window, visible, av, focal, frame, run_map, scene_rng, first_step,
                            dict(city_name=city_name, map_id=map_id, start_ns=run_start_ns, track_numbers=track_numbers))  # fmt: skip
    return out


def _scene(window: Recording, visible: np.ndarray, av: int, focal: int, frame: _CityFrame, run_map: _RunMap,
           rng: np.random.Generator, first_step: int, meta: dict):  # fmt: skip
    """One :class:`ScenarioTable` plus its map JSON: city frame, tracker noise, dropouts and AV2 track categories."""
    from av2.datasets.motion_forecasting.data_schema import TrackCategory

    num_agents = len(window.agent_ids)
    visible = visible.copy()
    for i in range(num_agents):
        if i not in (av, focal) and rng.random() < DROPOUT_PROBABILITY:
            steps = np.flatnonzero(visible[i])
            if len(steps) > MIN_TRACK_STEPS:
                gap = int(rng.integers(DROPOUT_STEPS[0], DROPOUT_STEPS[1] + 1))
                start = int(rng.integers(steps[0], steps[-1] + 1))
                visible[i, start : start + gap] = False
    noisy = np.ones(num_agents)
    noisy[av] = 0.0
    positions = frame.points(window.positions) + noisy[:, None, None] * rng.normal(0.0, POSITION_NOISE_M, window.positions.shape)
    velocities = frame.vectors(window.velocities) + noisy[:, None, None] * rng.normal(0.0, VELOCITY_NOISE_MPS, window.velocities.shape)
    headings = window.headings + frame.angle + noisy[:, None] * rng.normal(0.0, HEADING_NOISE_RAD, window.headings.shape)
    headings = (headings + math.pi) % (2 * math.pi) - math.pi
    ego_present = positions[av, PRESENT_INDEX]

    track_ids, object_types, categories, counts, rows = [], [], [], [], []
    for i in [av, *[j for j in range(num_agents) if j != av]]:
        steps = np.flatnonzero(visible[i])
        if len(steps) < MIN_TRACK_STEPS:
            continue
        full = len(steps) == NUM_STEPS
        if i == focal:
            category = TrackCategory.FOCAL_TRACK
        elif i == av or not full:
            category = TrackCategory.UNSCORED_TRACK if full else TrackCategory.TRACK_FRAGMENT
        elif np.linalg.norm(positions[i, PRESENT_INDEX] - ego_present) < SCORED_RADIUS_M:
            category = TrackCategory.SCORED_TRACK
        else:
            category = TrackCategory.UNSCORED_TRACK
        track_ids.append("AV" if i == av else str(meta["track_numbers"][window.agent_ids[i]]))
        object_types.append(AV2_OBJECT_TYPES[window.agent_classes[i]])
        categories.append(int(category.value))
        counts.append(len(steps))
        rows.append(
            np.column_stack([steps <= PRESENT_INDEX, steps, positions[i, steps], headings[i, steps], velocities[i, steps]])
        )
    start_ns = meta["start_ns"] + int(round(first_step * 1e9 / RATE_HZ))
    table = ScenarioTable(
        scenario_id="",
        timestamps_ns=start_ns + np.arange(NUM_STEPS, dtype=np.int64) * int(1e9 / RATE_HZ),
        track_ids=track_ids,
        object_types=object_types,
        categories=categories,
        counts=counts,
        states=np.concatenate(rows).astype(np.float64),
        focal_track_id=str(meta["track_numbers"][window.agent_ids[focal]]),
        city_name=meta["city_name"],
        map_id=meta["map_id"],
        slice_id=str(uuid.UUID(bytes=rng.bytes(16), version=4)),
    )
    return table, _scene_map(run_map, positions[av])


def build_scenario(seed: int, index: int):
    """Scenario ``index`` of the dataset seeded ``seed``.

    Returns
    -------
    scenario : av2.datasets.motion_forecasting.data_schema.ArgoverseScenario
    map_json : dict
        Ready for ``json.dump``, in the ``log_map_archive_*.json`` format.
    """
    run, scene = divmod(int(index), SCENES_PER_RUN)
    table, map_json = _run_scenes(seed, run, [scene])[scene]
    return dataclasses.replace(table, scenario_id=_scenario_id(seed, index)).to_scenario(), map_json


def map_json_text(map_json: dict) -> str:
    """``json.dumps(map_json, separators=(",", ":"))``, identical output, ~3x faster for the long point lists.

    Point lists are formatted directly (``%r`` of a float is exactly what ``json`` writes) and spliced into the
    dump of the remaining structure.
    """
    pieces: list[str] = []

    def mark(points: list[dict]) -> str:
        pieces.append(getattr(points, "json", None) or _point_list_text(points))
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


# --------------------------------------------------------------------------------------------------------------------
# The dataset
# --------------------------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class ScenarioTable:
    """One scenario as the columns of its parquet file: what the writer builds, cheaper than av2's objects.

    ``states`` holds one row per (track, step), tracks in order, columns ``observed, timestep, position_x,
    position_y, heading, velocity_x, velocity_y`` (bools and steps are exact in float64); ``counts`` the rows per
    track. :meth:`to_scenario` gives the equivalent av2 ``ArgoverseScenario``.
    """

    scenario_id: str
    timestamps_ns: np.ndarray
    track_ids: list[str]
    object_types: list[str]
    categories: list[int]
    counts: list[int]
    states: np.ndarray
    focal_track_id: str
    city_name: str
    map_id: Optional[int] = None
    slice_id: Optional[str] = None

    @classmethod
    def from_scenario(cls, scenario) -> "ScenarioTable":
        states = np.array(
            [
                (s.observed, s.timestep, s.position[0], s.position[1], s.heading, s.velocity[0], s.velocity[1])
                for track in scenario.tracks
                for s in track.object_states
            ],
            dtype=np.float64,
        ).reshape(-1, 7)
        return cls(
            scenario_id=scenario.scenario_id,
            timestamps_ns=np.asarray(scenario.timestamps_ns),
            track_ids=[t.track_id for t in scenario.tracks],
            object_types=[t.object_type.value for t in scenario.tracks],
            categories=[int(t.category.value) for t in scenario.tracks],
            counts=[len(t.object_states) for t in scenario.tracks],
            states=states,
            focal_track_id=scenario.focal_track_id,
            city_name=scenario.city_name,
            map_id=scenario.map_id,
            slice_id=scenario.slice_id,
        )

    def to_scenario(self):
        """The av2 ``ArgoverseScenario`` with the same content."""
        from av2.datasets.motion_forecasting.data_schema import ArgoverseScenario, ObjectState, ObjectType, Track, TrackCategory

        tracks, start = [], 0
        for track_id, object_type, category, count in zip(self.track_ids, self.object_types, self.categories, self.counts):
            rows = self.states[start : start + count].tolist()
            start += count
            states = [ObjectState(bool(r[0]), int(r[1]), (r[2], r[3]), r[4], (r[5], r[6])) for r in rows]
            tracks.append(Track(track_id, states, ObjectType(object_type), TrackCategory(category)))
        return ArgoverseScenario(
            scenario_id=self.scenario_id,
            timestamps_ns=self.timestamps_ns,
            tracks=tracks,
            focal_track_id=self.focal_track_id,
            city_name=self.city_name,
            map_id=self.map_id,
            slice_id=self.slice_id,
        )

    def without_future(self) -> "ScenarioTable":
        """Cut at the present, as the official AV2 test split is: later states and emptied tracks go."""
        keep = self.states[:, 1] <= PRESENT_INDEX
        track_of_row = np.repeat(np.arange(len(self.counts)), self.counts)
        counts = np.bincount(track_of_row[keep], minlength=len(self.counts))
        kept = np.flatnonzero(counts > 0)
        return dataclasses.replace(
            self,
            track_ids=[self.track_ids[k] for k in kept],
            object_types=[self.object_types[k] for k in kept],
            categories=[self.categories[k] for k in kept],
            counts=counts[kept].tolist(),
            states=self.states[keep],
        )


def serialize_scenario_parquet(save_path, scenario) -> None:
    """Write ``scenario`` (an ``ArgoverseScenario`` or a :class:`ScenarioTable`) to ``save_path`` (a path or a binary
    file) exactly as av2's ``serialize_argoverse_scenario_parquet`` does, about 20 times faster.

    av2 builds one small DataFrame per track and concatenates them, which costs ~200 ms per scenario with pandas'
    Arrow-backed strings; this builds the same columns (same order, dtypes and values) in one go. The tests check
    that both functions write identical files, so readers cannot tell them apart.
    """
    import pandas as pd

    table = scenario if isinstance(scenario, ScenarioTable) else ScenarioTable.from_scenario(scenario)
    counts, states = table.counts, table.states
    columns = {
        "observed": states[:, 0].astype(bool),
        "track_id": np.repeat(np.array(table.track_ids, dtype=object), counts),
        "object_type": np.repeat(np.array(table.object_types, dtype=object), counts),
        "object_category": np.repeat(np.array(table.categories, dtype=np.int64), counts),
        "timestep": states[:, 1].astype(np.int64),
        "position_x": states[:, 2].copy(),
        "position_y": states[:, 3].copy(),
        "heading": states[:, 4].copy(),
        "velocity_x": states[:, 5].copy(),
        "velocity_y": states[:, 6].copy(),
    }
    frame = pd.DataFrame({name: pd.Series(values) for name, values in columns.items()})
    # The scenario-level columns, assigned as scalars in av2's order so their dtypes match.
    frame["scenario_id"] = table.scenario_id
    frame["start_timestamp"] = table.timestamps_ns[0]
    frame["end_timestamp"] = table.timestamps_ns[-1]
    frame["num_timestamps"] = len(table.timestamps_ns)
    frame["focal_track_id"] = table.focal_track_id
    frame["city"] = table.city_name
    if table.map_id is not None:
        frame["map_id"] = table.map_id
    if table.slice_id is not None:
        frame["slice_id"] = table.slice_id
    frame.to_parquet(save_path)


def _scenario_id(seed: int, index: int) -> str:
    """The id :func:`build_scenario` gives scenario ``index`` (its first draw), without simulating it."""
    rng = np.random.default_rng(scenario_seed(seed, index))
    return str(uuid.UUID(bytes=rng.bytes(16), version=4))


def _paths(out_dir: Path, split: str, scenario_id: str) -> tuple[Path, Path]:
    folder = out_dir / split / scenario_id
    return folder / f"scenario_{scenario_id}.parquet", folder / f"log_map_archive_{scenario_id}.json"


def _write_scenario(parquet_path: Path, map_path: Path, scenario, map_json: dict) -> None:
    """Both files of one scenario, each written atomically (:func:`datamodules.scene.write_atomic`): never a
    half-written scenario.

    The map goes first and the parquet last, so "both exist" means the scenario is complete.
    """
    parquet_path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temp_files(parquet_path.parent)  # left by a killed run (a live writer's are kept)
    write_atomic(map_path, lambda handle: handle.write(map_json_text(map_json).encode()))
    write_atomic(parquet_path, lambda handle: serialize_scenario_parquet(handle, scenario))


def _write_run(task: tuple[str, int, int, list[tuple[int, str]]]) -> int:
    """Simulate one run and write its scenarios ``[(index, split), ...]``; returns how many were written.

    Scenarios already complete on disk are skipped (resume); a run whose scenarios all exist is not simulated.
    """
    out_dir, seed, run, wanted = task
    out = Path(out_dir)
    todo = {}
    for index, split in wanted:
        scenario_id = _scenario_id(seed, index)
        parquet_path, map_path = _paths(out, split, scenario_id)
        if not (parquet_path.exists() and map_path.exists()):
            todo[index - run * SCENES_PER_RUN] = (index, split, scenario_id, parquet_path, map_path)
    if not todo:
        return 0
    scenes = _run_scenes(seed, run, sorted(todo))
    for scene, (index, split, scenario_id, parquet_path, map_path) in sorted(todo.items()):
        scenario, map_json = scenes[scene]
        scenario = dataclasses.replace(scenario, scenario_id=scenario_id)
        if split == "test":
            scenario = scenario.without_future()
        _write_scenario(parquet_path, map_path, scenario, map_json)
    return len(todo)


def generate_av2_dataset(
    out_dir,
    num_scenarios: int,
    seed: int,
    *,
    split_fractions=(0.7, 0.15, 0.15),
    num_workers: Optional[int] = None,
    progress: bool = True,
) -> dict:
    """Generate ``num_scenarios`` SUMO scenarios in the Argoverse 2 motion-forecasting layout.

    Parameters
    ----------
    out_dir : str or Path
    num_scenarios : int
    seed : int
        Scenario ``i`` depends only on ``(seed, i)``; the split assignment only on ``(seed, num_scenarios)``.
    split_fractions : (train, val, test)
    num_workers : int, optional
        Processes, one SUMO run at a time each; ``os.cpu_count()`` when None, 0 or 1 runs in this process.
    progress : bool
        Show a tqdm bar.

    Returns
    -------
    dict
        ``out_dir``, ``num_scenarios``, ``written``, ``skipped`` (already complete), ``splits`` (count per split),
        ``seconds``; also written, last, to ``out_dir/generation.json`` (the generation is complete).

    Raises
    ------
    DataError
        If ``out_dir`` was generated with other settings (:func:`~datamodules.generate.provenance.claim_folder`).
    """
    started = time.perf_counter()
    out = Path(out_dir)
    splits = assign_splits(num_scenarios, seed, split_fractions)
    runs: dict[int, list[tuple[int, str]]] = {}
    for index in range(num_scenarios):
        runs.setdefault(index // SCENES_PER_RUN, []).append((index, splits[index]))
    # One task per SUMO run: each simulates once and writes all its scenes.
    tasks = [(str(out), int(seed), run, wanted) for run, wanted in sorted(runs.items())]
    # The split of every scenario depends on the count too: another count would put scenarios in two splits.
    settings = {"generator": "av2", "num_scenarios": num_scenarios, "seed": seed,
                "split_fractions": list(split_fractions)}  # fmt: skip
    with generating_into(out, settings):
        written = sum(
            parallel_map(_write_run, tasks, num_workers=num_workers, desc="generate av2 (SUMO runs)", progress=progress, chunksize=1)
        )
        return write_summary(out, {
            "out_dir": str(out),
            "num_scenarios": num_scenarios,
            "written": written,
            "skipped": num_scenarios - written,
            "splits": {name: splits.count(name) for name in SPLITS},
            "seconds": round(time.perf_counter() - started, 3),
        })  # fmt: skip
