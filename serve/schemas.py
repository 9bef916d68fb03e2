"""Request and response bodies of the forecast service (pydantic v2)."""

from __future__ import annotations

from typing import Annotated, Optional

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from datamodules.vocabulary import AgentType

#: A finite float: NaN and +-inf are rejected with a 422 naming the field.
Finite = Annotated[float, Field(allow_inf_nan=False)]
#: One 10 Hz history row: x, y, heading (rad), vx, vy, in the caller's metric frame.
StateRow = tuple[Finite, Finite, Finite, Finite, Finite]
#: A map point: x, y, and optionally z (AV2 maps give z; it enters the arc length of av2's centerline resampling).
Point = tuple[Finite, Finite] | tuple[Finite, Finite, Finite]
Point2 = tuple[Finite, Finite]


class AgentIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    id: str = Field(min_length=1, max_length=128)
    type: str = Field(default="vehicle", description="an AgentType name, e.g. vehicle, pedestrian, cyclist")
    is_ego: bool = False
    history: list[Optional[StateRow]] = Field(
        min_length=1,
        description="10 Hz rows [x, y, heading, vx, vy], oldest first; the last row is the present; null where the "
        "agent was not observed at that step",
    )

    @field_validator("type")
    @classmethod
    def _known_type(cls, value: str) -> str:
        return AgentType.from_name(value).name.lower()  # ValueError (-> 422) lists the valid names


class LaneIn(BaseModel):
    """A lane: its centerline, its two boundaries, or both.

    Given both boundaries, the lane is near the ego by the boundaries (AV2's rule), and a missing centerline is
    computed from them as av2 does (both resampled at 10 points by 3D arc length, averaged).
    """

    model_config = ConfigDict(extra="forbid")

    id: Optional[str] = None
    centerline: Optional[list[Point]] = Field(default=None, min_length=2, max_length=10_000)
    left_boundary: Optional[list[Point]] = Field(default=None, min_length=1, max_length=10_000)
    right_boundary: Optional[list[Point]] = Field(default=None, min_length=1, max_length=10_000)

    @model_validator(mode="after")
    def _centerline_or_boundaries(self) -> "LaneIn":
        if (self.left_boundary is None) != (self.right_boundary is None):
            raise ValueError("give both left_boundary and right_boundary, or neither")
        if self.centerline is None and self.left_boundary is None:
            raise ValueError("a lane needs a centerline or both boundaries")
        return self


class CrosswalkIn(BaseModel):
    """A crosswalk as AV2 gives it, two ``edges`` (edge1, edge2), or as a ``polygon``.

    A polygon of n corners (closed or not) becomes the edges AV2 would give: its first n // 2 corners are edge1,
    and the others, reversed, are edge2 (the inverse of av2's ``PedestrianCrossing.polygon``).
    """

    model_config = ConfigDict(extra="forbid")

    polygon: Optional[list[Point]] = Field(default=None, min_length=3, max_length=10_000)
    edges: Optional[tuple[list[Point], list[Point]]] = None

    @model_validator(mode="after")
    def _one_form(self) -> "CrosswalkIn":
        if (self.polygon is None) == (self.edges is None):
            raise ValueError("give a crosswalk either as polygon or as edges, not both or neither")
        if self.edges is not None and not all(1 <= len(edge) <= 10_000 for edge in self.edges):
            raise ValueError("each edge needs 1 to 10000 points")
        return self


class ForecastRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    scenario_id: Optional[str] = Field(default=None, max_length=256)
    agents: list[AgentIn] = Field(min_length=1)
    lanes: list[LaneIn] = Field(default_factory=list)
    crosswalks: list[CrosswalkIn] = Field(default_factory=list)
    horizon_s: Finite = 6.0
    num_worlds: int = Field(default=1, ge=1, le=6)
    ego_plan: Optional[list[Point2]] = Field(
        default=None, min_length=1, description="the ego's future at 10 Hz after the present, same frame as agents"
    )

    @field_validator("horizon_s")
    @classmethod
    def _horizon_on_grid(cls, value: float) -> float:
        if not 0.1 - 1e-9 <= value <= 6.0 + 1e-9:
            raise ValueError("horizon_s must be in [0.1, 6.0]")
        if abs(value * 10 - round(value * 10)) > 1e-6:
            raise ValueError("horizon_s must be a multiple of 0.1 s")
        return round(value * 10) / 10

    @field_validator("agents")
    @classmethod
    def _one_ego_unique_ids(cls, agents: list[AgentIn]) -> list[AgentIn]:
        egos = [a for a in agents if a.is_ego]
        if len(egos) != 1:
            raise ValueError(f"exactly one agent must have is_ego=true, found {len(egos)}")
        if egos[0].history[-1] is None:
            raise ValueError(f"the ego {egos[0].id!r} must be observed at the present (its last history row)")
        seen = set()
        for agent in agents:
            if agent.id in seen:
                raise ValueError(f"duplicate agent id {agent.id!r}")
            seen.add(agent.id)
        return agents


class AgentTrajectory(BaseModel):
    id: str
    trajectory: list[tuple[float, float]]
    scored: Optional[bool] = None


class World(BaseModel):
    probability: float
    agents: list[AgentTrajectory]


class ForecastResponse(BaseModel):
    scenario_id: Optional[str]
    horizon_s: float
    timestep_s: float = 0.1
    worlds: list[World]
    model: dict
    timing_ms: dict
