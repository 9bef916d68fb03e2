"""Request and response bodies of the forecast service (pydantic v2)."""

from __future__ import annotations

import operator
from itertools import chain, repeat
from typing import Annotated, Any, NamedTuple, Optional, Union

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

from datamodules.bounds import MAX_COORDINATE_M, MAX_HEADING_RAD, MAX_SPEED_MPS, OutOfBounds
from datamodules.vocabulary import AgentType

#: A finite float: NaN and +-inf are rejected with a 422 naming the field. Strict: a JSON number only (an integer
#: too), not ``true`` or ``"3"``, which pydantic's lax mode would take for 1.0 and 3.0.
Finite = Annotated[float, Field(allow_inf_nan=False, strict=True)]

# Physical bounds (datamodules.bounds, which the dataset readers hold files to): past them a request is a 422 naming
# the field, never a forecast that overflows.
#: History rows and ego-plan points farther than this from the ego's present position are refused.
MAX_DISTANCE_FROM_EGO_M = 1000.0

Coordinate = Annotated[Finite, Field(ge=-MAX_COORDINATE_M, le=MAX_COORDINATE_M)]
Speed = Annotated[Finite, Field(ge=-MAX_SPEED_MPS, le=MAX_SPEED_MPS)]
Heading = Annotated[Finite, Field(ge=-MAX_HEADING_RAD, le=MAX_HEADING_RAD)]
#: Whether an agent is the ego: JSON ``true`` or ``false`` only (pydantic's lax mode took ``"yes"`` and ``1``).
EgoFlag = Annotated[bool, Field(strict=True)]
#: One 10 Hz history row: x, y, heading (rad), vx, vy, in the caller's metric frame.
StateRow = tuple[Coordinate, Coordinate, Heading, Speed, Speed]
#: A map point: x, y, and optionally z (AV2 maps give z; it enters the arc length of av2's centerline resampling).
#: One list of 2 or 3 rather than a union of two tuples: a union validates each point twice, and maps are thousands.
Point = Annotated[list[Coordinate], Field(min_length=2, max_length=3)]
Point2 = tuple[Coordinate, Coordinate]


def _no_nul(value: str) -> str:
    # The scene keeps ids in a numpy string array, which drops trailing NULs: "car\x00" was answered as "car", and
    # "car" and "car\x00", two agents to the request, as two agents of one id.
    if "\x00" in value:
        raise ValueError(f"{value!r} holds a NUL character (\\u0000), which an agent id cannot hold")
    return value


#: An agent's id: 1 to 128 characters, none of them NUL.
AgentId = Annotated[str, Field(min_length=1, max_length=128, description="1 to 128 characters, no NUL (\\u0000)"),
                    AfterValidator(_no_nul)]


#: The columns of a state row and the bound on each (a plan point has the first two).
ROW_COLUMNS = ("x", "y", "heading", "vx", "vy")
ROW_BOUNDS = (MAX_COORDINATE_M, MAX_COORDINATE_M, MAX_HEADING_RAD, MAX_SPEED_MPS, MAX_SPEED_MPS)


class Unphysical(NamedTuple):
    """A row that :func:`first_unphysical_row` refuses: its index, what is wrong, and whether it is within every
    bound but too far from the ego (the problem then reads after "is": ``5000 m from the ego's ...``)."""

    row: int
    problem: str
    far: bool


def first_unphysical_row(rows, ego_xy, columns=ROW_COLUMNS) -> Unphysical | None:
    """The one definition of a physically plausible row: the first of the (N, C) rows ``rows`` outside the bounds
    above (each column's, C = ``len(columns)``, the first C of :data:`ROW_BOUNDS`), then farther than
    :data:`MAX_DISTANCE_FROM_EGO_M` from ``ego_xy``; NaN is outside every bound. None when every row is plausible.

    ``columns`` names the columns in the problem: the JSON fields' ``x``..``vy``, an AV2 parquet's
    ``position_x``..``velocity_y``."""
    columns = tuple(columns)
    rows = np.asarray(rows, dtype=np.float64).reshape(-1, len(columns))
    limits = np.asarray(ROW_BOUNDS[: len(columns)])
    within = np.abs(rows) <= limits  # False for NaN too
    distance = np.hypot(rows[:, 0] - ego_xy[0], rows[:, 1] - ego_xy[1])
    bad = np.flatnonzero(~within.all(axis=1) | ~(distance <= MAX_DISTANCE_FROM_EGO_M))
    if not len(bad):
        return None
    i = int(bad[0])
    if within[i].all():
        far = f"{distance[i]:.4g} m from the ego's present position; at most {MAX_DISTANCE_FROM_EGO_M:g} m"
        return Unphysical(i, far, True)
    c = int(np.argmin(within[i]))
    return Unphysical(i, OutOfBounds(i, columns[c], float(rows[i, c]), float(limits[c])).problem, False)


class StackedRows(NamedTuple):
    """Every row of some row lists in one array: ``rows`` (N, W) float64, zeros where a row is ``None``;
    ``observed`` (N,) bool, False there; list ``i`` is ``rows[starts[i]:starts[i + 1]]``."""

    rows: np.ndarray
    observed: np.ndarray
    starts: np.ndarray

    def of_list(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """List ``i``'s rows and observed mask (views)."""
        start, stop = self.starts[i], self.starts[i + 1]
        return self.rows[start:stop], self.observed[start:stop]


def numbers_array(rows: list, width: int) -> np.ndarray:
    """(N, ``width``) float64 of N rows of ``width`` numbers each (lists or tuples): numpy's ``np.array`` of them,
    read in one pass over the numbers (``np.fromiter``, twice as fast as ``np.array`` on nested lists; a request
    holds thousands of rows). Rows of other widths go to ``np.array``, which refuses them as it always did."""
    if set(map(len, rows)) == {width}:
        return np.fromiter(chain.from_iterable(rows), np.float64, len(rows) * width).reshape(len(rows), width)
    return np.array(rows, dtype=np.float64).reshape(-1, width)


def stack_rows(row_lists) -> StackedRows | None:
    """:class:`StackedRows` of ``row_lists`` (lists of [x, y, ...] rows of one width, ``None`` where unobserved);
    None when no row is observed. The one conversion of a request's histories: the validators read it, and
    :func:`serve.featurize.request_to_scene` reuses it (:func:`validate_forecast_json`)."""
    flat = [row for rows in row_lists for row in rows]
    observed = np.fromiter(map(operator.is_not, flat, repeat(None)), bool, len(flat))
    if not observed.any():
        return None
    starts = np.cumsum([0, *map(len, row_lists)])
    if observed.all():
        return StackedRows(numbers_array(flat, len(flat[0])), observed, starts)
    given = [row for row in flat if row is not None]
    rows = np.zeros((len(flat), len(given[0])))
    rows[observed] = numbers_array(given, len(given[0]))
    return StackedRows(rows, observed, starts)


def check_near_ego(row_lists, ego_xy, names) -> StackedRows | None:
    """ValueError naming the first row of ``row_lists`` (lists of [x, y, ...] rows of one width, ``None`` where
    unobserved) that :func:`first_unphysical_row` refuses; ``names[i]`` names list ``i`` (e.g.
    ``agents[3].history``). All rows are tested in one array: a request holds thousands. Returns that array
    (:func:`stack_rows`)."""
    stacked = stack_rows(row_lists)
    if stacked is None:
        return None
    rows = stacked.rows if stacked.observed.all() else stacked.rows[stacked.observed]
    found = first_unphysical_row(rows, ego_xy, ROW_COLUMNS[: rows.shape[1]])
    if found is None:
        return stacked
    # Back from the observed rows to (list, row): null rows keep their place in the index.
    position = int(np.flatnonzero(stacked.observed)[found.row])
    starts = stacked.starts
    i = int(np.searchsorted(starts, position, side="right") - 1)
    where = f"{names[i]}[{position - starts[i]}]"
    raise ValueError(f"{where} is {found.problem}" if found.far else f"{where}: {found.problem}")


class AgentIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    id: AgentId
    type: str = Field(default="vehicle", description="an AgentType name, e.g. vehicle, pedestrian, cyclist")
    is_ego: EgoFlag = False
    history: list[Optional[StateRow]] = Field(
        min_length=1,
        description="10 Hz rows [x, y, heading, vx, vy], oldest first; the last row is the present; null where the "
        "agent was not observed at that step",
    )

    @field_validator("type")
    @classmethod
    def _known_type(cls, value: str) -> str:
        AgentType.from_name(value)  # AV2's name exactly; a ValueError (-> 422) lists the valid names
        return value


class LaneIn(BaseModel):
    """A lane: its centerline, its two boundaries, or both.

    Given both boundaries, the lane is near the ego by the boundaries (AV2's rule), and a missing centerline is
    computed from them as av2 does (both resampled at 10 points by 3D arc length, averaged); for a model of the
    Euclidean rule, as the lanelet datasets do (``datamodules.ind_map.centerline_from_bounds``).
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


def _horizon_on_grid(value: float) -> float:
    # The upper bound is the served model's horizon (serve.featurize_pool.check_forecast_options), not a constant:
    # a model trained over 3 s or 8 s is served over its own.
    if not value >= 0.1 - 1e-9:
        raise ValueError("horizon_s must be at least 0.1")
    if abs(value * 10 - round(value * 10)) > 1e-6:
        raise ValueError("horizon_s must be a multiple of 0.1 s")
    return round(value * 10) / 10


#: Forecast options shared by ``POST /v1/forecast`` and a session's frame.
#: ``horizon_s`` None (not given): the served model's horizon (:func:`serve.featurize_pool.resolve_horizon`).
Horizon = Annotated[
    Optional[Annotated[Finite, AfterValidator(_horizon_on_grid)]],
    Field(default=None, description="seconds forecast, a multiple of 0.1 up to the model's horizon (default: the "
                                    "model's horizon)"),
]
#: The upper bound is the served model's worlds, its ``num_targets`` (serve.featurize_pool.check_forecast_options), not
#: a constant: a model of 8 targets dreams 8 worlds (a bound of 6 here refused them).
NumWorlds = Annotated[int, Field(ge=1, strict=True,
                                 description="worlds dreamed, 1 up to the model's (/v1/model limits.max_num_worlds)")]
EgoPlan = Annotated[
    Optional[list[Point2]],
    Field(default=None, min_length=1, description="the ego's future at 10 Hz after the present, same frame as agents"),
]


def check_agents(agents, rows_of, what: str) -> StackedRows | None:
    """Exactly one ego, unique ids, and every row of ``rows_of(agent)`` near the ego's present; ValueError else.
    Returns the rows as one array (:func:`check_near_ego`)."""
    egos = [i for i, a in enumerate(agents) if a.is_ego]
    if len(egos) != 1:  # which ones: in a list of hundreds, "found 2" alone left the client to search
        which = f" ({', '.join(f'agents[{i}]' for i in egos[:5])}{', ...' if len(egos) > 5 else ''})" if egos else ""
        raise ValueError(f"exactly one agent must have is_ego=true, found {len(egos)}{which}")
    ego = agents[egos[0]]
    if rows_of(ego)[-1] is None:
        raise ValueError(f"the ego {ego.id!r} must be observed at the present (its last history row)")
    first_with: dict = {}
    for i, agent in enumerate(agents):
        if agent.id in first_with:
            raise ValueError(f"duplicate agent id {agent.id!r}: agents[{i}] and agents[{first_with[agent.id]}]")
        first_with[agent.id] = i
    ego_xy = rows_of(ego)[-1]
    return check_near_ego([rows_of(agent) for agent in agents], ego_xy,
                          [f"agents[{i}].{what}" for i in range(len(agents))])


def check_plan(plan, info, rows_of):
    agents = info.data.get("agents")
    if plan is not None and agents:
        check_near_ego([plan], rows_of(next(a for a in agents if a.is_ego))[-1], ["ego_plan"])
    return plan


class ForecastRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    scenario_id: Optional[str] = Field(default=None, max_length=256)
    agents: list[AgentIn] = Field(min_length=1)
    lanes: list[LaneIn] = Field(default_factory=list)
    crosswalks: list[CrosswalkIn] = Field(default_factory=list)
    horizon_s: Horizon = None
    num_worlds: NumWorlds = 1
    ego_plan: EgoPlan = None

    @field_validator("agents")
    @classmethod
    def _one_ego_unique_ids_near(cls, agents: list[AgentIn], info: ValidationInfo) -> list[AgentIn]:
        stacked = check_agents(agents, lambda a: a.history, "history")
        if isinstance(info.context, dict):  # converted once: see validate_forecast_json
            info.context[HISTORIES] = stacked
        return agents

    @field_validator("ego_plan")
    @classmethod
    def _plan_near_ego(cls, plan, info):
        return check_plan(plan, info, lambda a: a.history)


#: The key of a validation context dict under which :class:`ForecastRequest` leaves its agents' histories as
#: :class:`StackedRows` (:func:`validate_forecast_json`).
HISTORIES = "histories"


def validate_forecast_json(raw: bytes | str) -> tuple[ForecastRequest, StackedRows | None]:
    """A ``POST /v1/forecast`` body validated (:class:`ForecastRequest`; pydantic's ValidationError else), with its
    agents' histories as the validator converted them to check them (:func:`stack_rows`, None when no row is
    observed): :func:`serve.featurize.request_to_scene` reads them instead of converting the histories again."""
    context: dict = {}
    request = ForecastRequest.model_validate_json(raw, context=context)
    return request, context.get(HISTORIES)


# --- streaming sessions ------------------------------------------------------------------------------------------
class SessionCreate(BaseModel):
    """A session's map: JSON lanes and crosswalks (as in ``POST /v1/forecast``), or an AV2 map JSON object."""

    model_config = ConfigDict(extra="forbid")

    lanes: list[LaneIn] = Field(default_factory=list)
    crosswalks: list[CrosswalkIn] = Field(default_factory=list)
    av2_map: Optional[dict] = Field(
        default=None, description="the content of an AV2 log_map_archive_<id>.json (instead of lanes and crosswalks)"
    )


class SessionCreated(BaseModel):
    session_id: str
    expires_at: float = Field(description="Unix time (s) at which the session expires unless a frame comes first")


class FrameAgent(BaseModel):
    model_config = ConfigDict(extra="forbid")

    id: AgentId
    type: str = Field(default="vehicle", description="an AgentType name, e.g. vehicle, pedestrian, cyclist")
    is_ego: EgoFlag = False
    state: StateRow = Field(description="[x, y, heading, vx, vy] now, in the session's fixed metric frame")

    _known_type = field_validator("type")(AgentIn._known_type.__func__)


class ObserveRequest(BaseModel):
    """One 10 Hz frame of a session; an agent left out is unobserved in this frame."""

    model_config = ConfigDict(extra="forbid")

    agents: list[FrameAgent] = Field(min_length=1)
    horizon_s: Horizon = None
    num_worlds: NumWorlds = 1
    ego_plan: EgoPlan = None

    @field_validator("agents")
    @classmethod
    def _one_ego_unique_ids_near(cls, agents: list[FrameAgent]) -> list[FrameAgent]:
        check_agents(agents, lambda a: [a.state], "state")
        return agents

    @field_validator("ego_plan")
    @classmethod
    def _plan_near_ego(cls, plan, info):
        return check_plan(plan, info, lambda a: [a.state])


# --- responses ---------------------------------------------------------------------------------------------------
class ErrorBody(BaseModel):
    """The body of a 400, 401, 404, 408, 413 or 503; a 408 and a 503 also say ``reason``, and a 503 carries
    ``Retry-After``."""

    detail: Any
    reason: Optional[str] = None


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


class SceneAgent(BaseModel):
    id: str
    type: str = Field(description="an AgentType name in lower case")
    is_ego: bool
    scored: bool
    history: list[tuple[float, float]] = Field(description="the observed rows' [x, y], oldest first, city frame")


class ScenePolyline(BaseModel):
    type: str = Field(description="a PolylineType name in lower case")
    points: list[tuple[float, float]]


class SceneView(BaseModel):
    """What ``POST /v1/forecast/av2`` read from the upload (``include_scene``): see :func:`serve.scene_view.scene_view`."""

    agents: list[SceneAgent]
    map: list[ScenePolyline]


class Av2ForecastResponse(ForecastResponse):
    """The answer of ``POST /v1/forecast/av2``: a forecast, AV2's scored tracks and, on request, what was read."""

    scored_track_ids: list[str] = Field(description="the parquet's scored and focal tracks")
    scene: Optional[SceneView] = Field(default=None, description="with include_scene=true: the histories, types and "
                                                                 "map that were read")


class ValidationIssue(BaseModel):
    loc: list[Union[str, int]]
    msg: str
    type: str


class ValidationErrorBody(BaseModel):
    """The body of a 422: each problem with the location of the field it concerns."""

    detail: list[ValidationIssue]
