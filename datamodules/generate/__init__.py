"""Synthetic datasets: procedural road networks, a small traffic simulator and writers in real dataset formats."""

from datamodules.generate.roads import (
    Crosswalk,
    Lane,
    LaneKind,
    MarkType,
    RoadNetwork,
    intersection_network,
    random_network,
    road_network,
)
from datamodules.generate.traffic import Simulation, TrafficConfig, apply_observation_noise, simulate
from datamodules.generate.av2_format import generate_av2_dataset  # noqa: E402  (imports av2 only when called)

__all__ = [
    "Crosswalk",
    "Lane",
    "LaneKind",
    "MarkType",
    "RoadNetwork",
    "Simulation",
    "TrafficConfig",
    "apply_observation_noise",
    "generate_av2_dataset",
    "intersection_network",
    "random_network",
    "road_network",
    "simulate",
]
