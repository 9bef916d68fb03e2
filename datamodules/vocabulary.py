"""The type vocabularies shared by every dataset, the model and the exported graphs."""

from __future__ import annotations

from enum import IntEnum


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
        """Parse a lower-case name such as ``"vehicle"`` (Argoverse 2's ``ObjectType`` value).

        Raises
        ------
        ValueError
            If the name is not in the vocabulary; the message lists the valid names.
        """
        try:
            return cls[name.strip().upper()]
        except KeyError:
            raise ValueError(f"unknown agent type {name!r}; expected one of {agent_type_names()}") from None


#: Classes that move on their own; static and background objects are kept as context only.
DYNAMIC_AGENT_TYPES = frozenset(
    {AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.MOTORCYCLIST, AgentType.CYCLIST, AgentType.BUS}
)


class PolylineType(IntEnum):
    """Map polyline classes."""

    LANE_CENTERLINE = 0
    LANE_BOUNDARY = 1
    CROSSWALK = 2


def agent_type_names() -> list[str]:
    return [t.name.lower() for t in AgentType]


def polyline_type_names() -> list[str]:
    return [t.name.lower() for t in PolylineType]


NUM_AGENT_TYPES = len(AgentType)
NUM_POLYLINE_TYPES = len(PolylineType)
