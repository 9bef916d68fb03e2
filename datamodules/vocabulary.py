"""The type vocabularies shared by every dataset, the model and the exported graphs."""

from __future__ import annotations

from enum import IntEnum
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np


class AgentType(IntEnum):
    """Agent classes, in Argoverse 2's ``ObjectType`` order; other datasets map their classes onto these."""

    VEHICLE = 0
    PEDESTRIAN = 1
    MOTORCYCLIST = 2
    CYCLIST = 3
    BUS = 4
    STATIC = 5
    BACKGROUND = 6
    CONSTRUCTION = 7
    RIDERLESS_BICYCLE = 8
    UNKNOWN = 9

    @classmethod
    def from_name(cls, name: str) -> "AgentType":
        """Parse a name exactly as Argoverse 2's ``ObjectType`` value spells it, e.g. ``"vehicle"``.

        The one rule for every AV2 name, in a parquet and in a JSON request alike: lower case, nothing around it.
        ``" BUS\n"`` was read as a bus in a request while the parquet reader refused it; a name that is not AV2's is
        a mistake upstream, better named than guessed at. Other datasets map their own classes through their own
        tables (``datamodules.levelx_formats``, ``datamodules.interaction_reader``).

        Raises
        ------
        ValueError
            If the name is not in the vocabulary; the message lists the valid names.
        """
        found = _AGENT_TYPE_BY_NAME.get(name) if isinstance(name, str) else None
        if found is None:
            raise ValueError(f"unknown agent type {name!r}; expected one of {agent_type_names()}")
        return found


#: Classes that move on their own; static and background objects are kept as context only.
DYNAMIC_AGENT_TYPES = frozenset(
    {AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.MOTORCYCLIST, AgentType.CYCLIST, AgentType.BUS}
)


#: Box (length, width) in metres per class, for datasets (AV2) and agents (inD pedestrians) without a recorded size.
#: Typical values, not measured: a mid-size car, a city bus, an adult walking, a bicycle, a motorcycle; the overlap
#: rate uses them (vrd_lightning/metrics.py).
DEFAULT_AGENT_SIZE: dict[AgentType, tuple[float, float]] = {
    AgentType.VEHICLE: (4.5, 1.9),
    AgentType.PEDESTRIAN: (0.6, 0.6),
    AgentType.MOTORCYCLIST: (2.0, 0.8),
    AgentType.CYCLIST: (1.8, 0.6),
    AgentType.BUS: (12.0, 2.6),
    AgentType.STATIC: (1.0, 1.0),
    AgentType.BACKGROUND: (1.0, 1.0),
    AgentType.CONSTRUCTION: (1.0, 1.0),
    AgentType.RIDERLESS_BICYCLE: (1.8, 0.6),
    AgentType.UNKNOWN: (1.0, 1.0),
}

#: Classes whose centre must stay on the drivable area (the off-road rate scores these).
ROAD_VEHICLE_TYPES = frozenset({AgentType.VEHICLE, AgentType.BUS, AgentType.MOTORCYCLIST})


class PolylineType(IntEnum):
    """Map polyline classes."""

    LANE_CENTERLINE = 0
    LANE_BOUNDARY = 1
    CROSSWALK = 2


#: AV2 ``ObjectType`` value (the lower-case name) -> :class:`AgentType`: :meth:`AgentType.from_name`'s table.
_AGENT_TYPE_BY_NAME = {t.name.lower(): t for t in AgentType}


def agent_type_names() -> list[str]:
    return [t.name.lower() for t in AgentType]


def polyline_type_names() -> list[str]:
    return [t.name.lower() for t in PolylineType]


def default_agent_sizes(agent_type) -> "np.ndarray":
    """(A, 2) float32 (length, width) of :data:`DEFAULT_AGENT_SIZE` for an (A,) array of :class:`AgentType`."""
    import numpy as np

    table = np.array([DEFAULT_AGENT_SIZE[t] for t in AgentType], dtype=np.float32)
    return table[np.asarray(agent_type, dtype=np.int64)].reshape(-1, 2)


NUM_AGENT_TYPES = len(AgentType)
NUM_POLYLINE_TYPES = len(PolylineType)
