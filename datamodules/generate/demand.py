"""Traffic demand by seed: SUMO vehicle types and flows of cars, trucks, buses, motorcycles, bicycles and pedestrians.

Every source edge sends a seeded rate of vehicles to every sink but its own reverse (no U-turns), with seeded turn
weights; pedestrians walk between random sidewalk edges and cross at the junctions. Rates are high enough that
vehicles queue, yield and follow each other most of the time.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datamodules.generate.networks import NetworkSpec
from datamodules.generate.recording import AgentClass


@dataclass(frozen=True)
class VehicleType:
    id: str
    agent_class: AgentClass
    vclass: str
    length: float
    width: float
    attributes: str = ""


#: The SUMO vehicle types; IDM car following gives smooth speed profiles (Krauss' default dawdling jitters).
VEHICLE_TYPES = (
    VehicleType("car", AgentClass.CAR, "passenger", 4.6, 1.9, 'accel="2.6" decel="4.5" tau="1.2"'),
    VehicleType("truck", AgentClass.TRUCK, "truck", 9.0, 2.5, 'accel="1.2" decel="4.0" tau="1.5"'),
    VehicleType("bus", AgentClass.BUS, "bus", 12.0, 2.55, 'accel="1.2" decel="4.0" tau="1.5"'),
    VehicleType("motorcycle", AgentClass.MOTORCYCLE, "motorcycle", 2.2, 0.9, 'accel="3.5" decel="6.0"'),
    VehicleType("bicycle", AgentClass.BICYCLE, "bicycle", 1.8, 0.65, 'accel="1.2" decel="3.0"'),
)
PEDESTRIAN_TYPE = VehicleType("pedestrian", AgentClass.PEDESTRIAN, "pedestrian", 0.5, 0.5, "")
#: Shares of the vehicle flows (urban; trucks and buses only on other kinds, no bicycles there).
URBAN_MIX = {"car": 0.78, "truck": 0.04, "bus": 0.04, "motorcycle": 0.04, "bicycle": 0.10}
ROAD_MIX = {"car": 0.84, "truck": 0.10, "bus": 0.02, "motorcycle": 0.04}


def type_table() -> dict[str, tuple[AgentClass, float, float]]:
    """SUMO type id -> (class, length, width), what :func:`recording.read_recording` needs."""
    return {t.id: (t.agent_class, t.length, t.width) for t in (*VEHICLE_TYPES, PEDESTRIAN_TYPE)}


@dataclass(frozen=True)
class DemandLevel:
    """Vehicles per second entering at each source, and pedestrians per second in the whole network."""

    vehicles_per_source: tuple[float, float] = (0.12, 0.25)
    pedestrians: tuple[float, float] = (0.15, 0.4)
    #: Roads without junctions (highway, merge) carry more vehicles per entry.
    road_vehicles_per_source: tuple[float, float] = (0.5, 0.9)


def write_routes(spec: NetworkSpec, rng: np.random.Generator, out: Path, end_s: float, level=DemandLevel()) -> Path:
    """The route file of one run: vehicle types, then one flow per (source, sink, type), then person flows."""
    lines = ["<routes>"]
    for t in (*VEHICLE_TYPES, PEDESTRIAN_TYPE):
        model = ' carFollowModel="IDM"' if t.agent_class != AgentClass.PEDESTRIAN else ""
        lines.append(
            f'  <vType id="{t.id}" vClass="{t.vclass}" length="{t.length}" width="{t.width}"{model} '
            f'speedDev="0.1" {t.attributes}/>'
        )
    mix = URBAN_MIX if spec.urban else ROAD_MIX
    reverse = {e["id"]: f"{e['end']}_{e['start']}" for e in spec.edges}
    routes = spec.routes()
    for source in spec.sources:
        sinks = [b for a, b in routes if a == source]
        if not sinks:
            continue
        rate = rng.uniform(*(level.vehicles_per_source if spec.urban else level.road_vehicles_per_source))
        turn_weights = rng.dirichlet(np.full(len(sinks), 2.0))
        for sink, weight in zip(sinks, turn_weights):
            for type_id, share in mix.items():
                probability = rate * weight * share
                lines.append(
                    f'  <flow id="{source}.{sink}.{type_id}" type="{type_id}" begin="0" end="{end_s:.1f}" '
                    f'probability="{probability:.5f}" from="{source}" to="{sink}" departLane="best" '
                    'departSpeed="desired"/>'
                )
    if spec.urban:
        walkable = sorted({e["id"] for e in spec.edges if "sidewalkWidth" in e})
        rate = rng.uniform(*level.pedestrians)
        pairs = [(a, b) for a in walkable for b in walkable if a != b and reverse.get(a) != b]
        chosen = rng.choice(len(pairs), size=min(len(pairs), 12), replace=False)
        for k in sorted(chosen.tolist()):
            a, b = pairs[k]
            lines.append(
                f'  <personFlow id="p.{a}.{b}" type="pedestrian" begin="0" end="{end_s:.1f}" '
                f'probability="{rate / len(chosen):.5f}"><walk from="{a}" to="{b}"/></personFlow>'
            )
    out.write_text("\n".join(lines + ["</routes>"]) + "\n")
    return out
