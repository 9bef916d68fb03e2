"""One SUMO run: draw a network and its demand from a seed, build, simulate, and read back a map and a recording.

The files SUMO needs and writes live in a temporary folder that is removed afterwards; writers get only the
in-memory :class:`~datamodules.generate.recording.RoadMap` and :class:`~datamodules.generate.recording.Recording`.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datamodules.generate import demand, networks, sumo_engine
from datamodules.generate.networks import NetworkKind
from datamodules.generate.recording import Recording, RoadMap, body_on_path, read_recording, read_road_map


@dataclass
class SimulationRun:
    kind: NetworkKind
    road_map: RoadMap
    recording: Recording


def draw_network(kind: NetworkKind, network_seed) -> networks.NetworkSpec:
    """The network of ``kind`` drawn from ``network_seed`` (anything ``np.random.default_rng`` takes)."""
    return networks.network_spec(kind, np.random.default_rng(network_seed))


def run_sumo(
    spec: networks.NetworkSpec,
    demand_seed,
    *,
    end_s: float,
    step_s: float,
    demand_end_s: float | None = None,
    level: demand.DemandLevel = demand.DemandLevel(),
    lanes: bool = False,
    drone_motion: bool = False,
) -> SimulationRun:
    """Simulate ``spec`` from 0 to ``end_s`` at ``step_s``.

    ``lanes`` (vehicle-only networks): the recording also gets each vehicle's lane and position along it.

    ``drone_motion``: motion as a camera above the road records it, continuous: lane changes take
    :data:`~datamodules.generate.sumo_engine.SMOOTH_LANE_CHANGE_S` instead of one step, and the vehicles' boxes
    follow their paths (:func:`recording.body_on_path`) instead of SUMO's per-segment angle.

    ``demand_end_s`` (default ``end_s``) is when the flows stop; keeping it fixed while ``end_s`` varies makes a
    shorter run an exact prefix of a longer one, so a scene does not depend on how many scenes are cut from a run.
    """
    rng = np.random.default_rng(demand_seed)
    sumo_seed = int(rng.integers(0, 2**31 - 1))
    with tempfile.TemporaryDirectory(prefix="vrd-sumo-") as tmp:
        folder = Path(tmp)
        net_file = networks.build_network(spec, folder)
        routes = demand.write_routes(spec, rng, folder / "demand.rou.xml", demand_end_s or end_s, level)
        fcd_file = sumo_engine.simulate(
            net_file, routes, folder / "fcd.parquet", step_s=step_s, end_s=end_s, seed=sumo_seed, lanes=lanes,
            smooth_lane_changes=drone_motion,
        )
        road_map = read_road_map(net_file)
        fcd = sumo_engine.read_fcd(fcd_file)
    recording = read_recording(fcd, step_s, demand.type_table())
    if drone_motion:
        recording = body_on_path(recording)
    return SimulationRun(spec.kind, road_map, recording)
