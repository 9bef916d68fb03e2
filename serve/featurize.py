"""A forecast request to the scene arrays the encoder reads, with the very code the datasets use (numpy only).

The settings come from the export's manifest (:class:`serve.runtime.InputSettings`, the training DataModule's):
history steps, map radius and rule, lane boundaries, polyline points. Tracks go through
:func:`datamodules.scene.make_scene`, as every extractor's do; with the AV2 map rule the map goes through
:func:`datamodules.av2_extractor.nearby_map_polylines`, the function the AV2 extractor runs on av2's map objects.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datamodules.scene import (
    MAP_RULE_AV2_NEARBY,
    SceneArrays,
    make_scene,
    pad_scenes,
    polyline_pieces,
    to_dataset_frame,
    to_scene_frame,
)
from datamodules.vocabulary import AgentType, PolylineType
from serve.runtime import InputSettings, encoder_inputs, observable_steps
from serve.schemas import CrosswalkIn, ForecastRequest, StackedRows, numbers_array, stack_rows


class RequestError(ValueError):
    """A request that validates field by field but not as a whole; ``loc`` names the field (422)."""

    def __init__(self, loc: tuple, message: str):
        self.loc = loc
        self.message = message
        super().__init__(f"{'.'.join(map(str, loc))}: {message}")


def as_request_error(error: ValueError, what: str) -> RequestError:
    """``error``, raised while featurizing ``what`` (e.g. "the request"), as a 422: a :class:`RequestError` as it is;
    any other ValueError, which no check located, at the body as a whole and saying what failed, rather than at a
    field that may be fine."""
    if isinstance(error, RequestError):
        return error
    return RequestError(("body",), f"cannot featurize {what}: {error}")


def _xyz(points) -> np.ndarray:
    """(N, 2 or 3) request points -> (N, 3) float64, z = 0 where not given."""
    out = np.zeros((len(points), 3))
    try:  # one conversion for the usual case, every point of one length (numbers_array: one pass over the numbers)
        given = numbers_array(points, len(points[0])) if len(points) else np.asarray(points, dtype=np.float64)
    except ValueError:  # points of 2 and of 3 mixed
        for i, point in enumerate(points):
            out[i, : len(point)] = point
        return out
    out[:, : given.shape[1]] = given
    return out


def crosswalk_edges(crosswalk: CrosswalkIn) -> tuple[np.ndarray, np.ndarray]:
    """AV2's two edges of a crosswalk; a polygon's first n // 2 corners are edge1, the rest reversed edge2."""
    if crosswalk.edges is not None:
        return _xyz(crosswalk.edges[0]), _xyz(crosswalk.edges[1])
    ring = _xyz(crosswalk.polygon)
    if len(ring) > 3 and np.array_equal(ring[0], ring[-1]):
        ring = ring[:-1]
    half = len(ring) // 2
    return ring[:half], ring[half:][::-1]


@dataclass(frozen=True)
class LaneArrays:
    """A lane's lines as (N, 3) float64 arrays (``None`` where not given), as :class:`serve.schemas.LaneIn`."""

    centerline: np.ndarray | None
    left_boundary: np.ndarray | None
    right_boundary: np.ndarray | None


@dataclass(frozen=True)
class CrosswalkEdges:
    """A crosswalk's two edges as (N, 3) float64 arrays, as :class:`serve.schemas.CrosswalkIn` gives them."""

    edges: tuple[np.ndarray, np.ndarray]
    polygon: None = None


@dataclass(frozen=True)
class MapArrays:
    """A map's ``lanes`` and ``crosswalks`` as arrays: what a session keeps. The parsed JSON (Python floats) takes
    about five times the memory (39 MB for a map of 7.4 MB, times the sessions open), and would be converted again
    for every frame."""

    lanes: list[LaneArrays]
    crosswalks: list[CrosswalkEdges]

    @classmethod
    def of(cls, body) -> "MapArrays":
        """``body``: anything with the ``lanes`` and ``crosswalks`` of a request (e.g. :class:`SessionCreate`)."""

        def arrays(points):
            return None if points is None else _xyz(points)

        lanes = [LaneArrays(arrays(lane.centerline), arrays(lane.left_boundary), arrays(lane.right_boundary))
                 for lane in body.lanes]
        return cls(lanes, [CrosswalkEdges(crosswalk_edges(c)) for c in body.crosswalks])

    @property
    def nbytes(self) -> int:
        """Bytes of the map's arrays (numpy's ``nbytes``): what a session's map holds."""
        lines = [line for lane in self.lanes for line in (lane.centerline, lane.left_boundary, lane.right_boundary)]
        lines += [edge for crosswalk in self.crosswalks for edge in crosswalk.edges]
        return sum(line.nbytes for line in lines if line is not None)


def map_lines(request, center: np.ndarray, settings: InputSettings) -> tuple[list, list]:
    """The request's map polylines (dataset frame) and types, selected and ordered as the DataModule does (none
    for a model trained without maps, as its DataModule's scenes had none)."""
    if not settings.use_map:
        return [], []
    crossings = [crosswalk_edges(c) for c in request.crosswalks]
    if settings.map_rule == MAP_RULE_AV2_NEARBY:
        from datamodules.av2_extractor import lane_centerlines, nearby_lines, nearby_map_polylines

        with_bounds = [i for i, lane in enumerate(request.lanes) if lane.left_boundary is not None]
        bounds = {i: (_xyz(request.lanes[i].left_boundary), _xyz(request.lanes[i].right_boundary)) for i in with_bounds}
        if all(lane.centerline is None for lane in request.lanes) and len(with_bounds) == len(request.lanes):
            # Lanes as AV2 gives them: the extractor's own function, whole.
            lines = nearby_map_polylines(
                [bounds[i] for i in range(len(request.lanes))], crossings, center, settings.map_radius_m,
                settings.include_lane_boundaries,
            )
            return lines.polylines, lines.types
        # Lanes by centerline, with or without boundaries: near by their boundaries where given (AV2's rule), else
        # by their centerline; then the crossings, as the extractor orders them.
        computed = dict(zip(with_bounds, lane_centerlines([bounds[i] for i in with_bounds])))
        centerlines = [_xyz(lane.centerline)[:, :2] if lane.centerline is not None else computed[i]
                       for i, lane in enumerate(request.lanes)]
        tested = [list(bounds[i]) if i in bounds else [centerlines[i]] for i in range(len(request.lanes))]
        # One test of every lane's lines (av2's rule is per line; a lane is near if any of its lines is).
        near = np.split(nearby_lines([line for lines in tested for line in lines], center, settings.map_radius_m),
                        np.cumsum([len(lines) for lines in tested])[:-1])
        polylines, types = [], []
        for i, centerline in enumerate(centerlines):
            if not near[i].any():
                continue
            polylines.append(centerline)
            types.append(int(PolylineType.LANE_CENTERLINE))
            if settings.include_lane_boundaries and i in bounds:
                polylines += [line[:, :2] for line in bounds[i]]
                types += [int(PolylineType.LANE_BOUNDARY)] * 2
        crossing_lines = nearby_map_polylines([], crossings, center, settings.map_radius_m)
        return polylines + crossing_lines.polylines, types + crossing_lines.types
    return _lanelet_lines(request.lanes, crossings, settings.include_lane_boundaries)


def _lanelet_lines(lanes, crossings: list, include_lane_boundaries: bool) -> tuple[list, list]:
    """The Euclidean rule's map lines as the datasets that follow it build them from their Lanelet2 maps
    (``datamodules.ind_map``: levelX, INTERACTION): each lane's centerline (where not given, the mean of its two
    boundaries resampled, ``centerline_from_bounds``), then each boundary not already given by another lane (a way
    two lanelets share is one line there), and each crosswalk as one closed outline (``lanelet_outline`` of its
    edges). Every line goes to make_scene, which keeps those with a point within the radius."""
    from datamodules.ind_map import centerline_from_bounds, lanelet_outline

    polylines, types, seen = [], [], set()
    for lane in lanes:
        bounds = None if lane.left_boundary is None else (_xyz(lane.left_boundary)[:, :2], _xyz(lane.right_boundary)[:, :2])
        polylines.append(_xyz(lane.centerline)[:, :2] if lane.centerline is not None else centerline_from_bounds(*bounds))
        types.append(int(PolylineType.LANE_CENTERLINE))
        for bound in bounds if include_lane_boundaries and bounds is not None else ():
            if bound.tobytes() in seen:  # given by an earlier lane, either way round
                continue
            seen.update((bound.tobytes(), bound[::-1].tobytes()))
            polylines.append(bound)
            types.append(int(PolylineType.LANE_BOUNDARY))
    for edge1, edge2 in crossings:
        polylines.append(lanelet_outline(edge1[:, :2], edge2[:, :2]))
        types.append(int(PolylineType.CROSSWALK))
    return polylines, types


def request_to_scene(request: ForecastRequest, settings: InputSettings, *, max_polylines: int = 1024,
                     histories: StackedRows | None = None) -> SceneArrays:
    """Tracks and map of a request (any fixed metric frame) to a scene in the ego-centred frame.

    Histories are right-aligned on the present (the last row of each) and keep their last ``num_history_steps``
    rows; null rows and missing steps are masked. As in the DataModules, an agent with no observed row in that
    window is left out. ``histories``: this request's agents' histories as its validator converted them
    (:func:`serve.schemas.validate_forecast_json`); without them, they are converted here.
    """
    steps = settings.num_history_steps
    states = np.zeros((len(request.agents), steps, 5), dtype=np.float64)
    valid = np.zeros((len(request.agents), steps), dtype=bool)
    lengths = [len(agent.history) for agent in request.agents]
    if histories is None or not np.array_equal(np.diff(histories.starts), lengths):
        histories = stack_rows([agent.history for agent in request.agents])
    if histories is not None:  # else no row is observed (the validator refuses that request: the ego is observed)
        for i, length in enumerate(lengths):
            rows, observed = histories.of_list(i)
            kept = min(length, steps)
            states[i, steps - kept:] = rows[length - kept:]  # zeros where a row is null, as states was
            valid[i, steps - kept:] = observed[length - kept:]
    return tracks_to_scene(request.scenario_id or "request", request.agents, states, valid, request, settings,
                           max_polylines=max_polylines)


def tracks_to_scene(
    scenario_id: str, agents, states: np.ndarray, valid: np.ndarray, map_source, settings: InputSettings, *,
    max_polylines: int = 1024, map_loc: tuple = ("body",),
) -> SceneArrays:
    """(A, T, 5) tracks whose last step is the present (``agents``: their ids, types and ego flag) and the map of
    ``map_source`` (its ``lanes`` and ``crosswalks``) to the scene; agents with no observed row are left out.
    ``map_loc`` locates the map in the request (the body, or a session's id) for a 422 about the map."""
    steps = valid.shape[1]
    # Rows older than the training scenes could observe (INTERACTION's cases: 1 s) are not read, as in training.
    valid = valid & observable_steps(steps, settings.observed_history_steps)
    keep = np.flatnonzero(valid.any(axis=1))
    agents = [agents[i] for i in keep]
    ego_index = next(i for i, a in enumerate(agents) if a.is_ego)
    center = states[keep[ego_index], -1, :2]
    try:
        polylines, types = map_lines(map_source, center, settings)
    except ValueError as error:  # the map's lines go through as a whole: which lane or crosswalk is not known here
        raise RequestError(map_loc, f"the map's lanes and crosswalks cannot be featurized: {error}") from error
    if settings.map_rule == MAP_RULE_AV2_NEARBY:
        # The lines near the ego are kept whole: their pieces are known before the scene is built. A session frame
        # on a map too dense near the ego once built the whole scene (0.4 s) to be refused every time.
        lengths = np.array([len(line) for line in polylines], dtype=np.int64)
        pieces = int(polyline_pieces(lengths[lengths > 0], settings.max_polyline_points).sum())
        if pieces > max_polylines:
            raise _too_many_polylines(map_loc, pieces, settings, max_polylines)

    scene = make_scene(
        scenario_id=scenario_id,
        track_ids=[a.id for a in agents],
        states=states[keep],
        valid=valid[keep],
        agent_type=np.array([int(AgentType.from_name(a.type)) for a in agents], dtype=np.int64),
        scored_mask=np.ones(len(agents), dtype=bool),
        ego_index=ego_index,
        present_index=steps - 1,
        num_history_steps=steps,
        num_future_steps=0,
        polylines=polylines,
        polyline_types=types,
        # With the AV2 rule the lines are already selected and kept whole, as the extractor does.
        map_radius_m=float("inf") if settings.map_rule == MAP_RULE_AV2_NEARBY else settings.map_radius_m,
        max_polyline_points=settings.max_polyline_points,
        has_future=False,
    )
    if scene.num_polylines > max_polylines:
        raise _too_many_polylines(map_loc, scene.num_polylines, settings, max_polylines)
    return scene


def _too_many_polylines(map_loc: tuple, count: int, settings: InputSettings, max_polylines: int) -> RequestError:
    return RequestError(map_loc, f"the map gives {count} polylines of at most {settings.max_polyline_points} points "
                                 f"within {settings.map_radius_m:g} m of the ego; at most {max_polylines} are served")


def scene_feeds(scene: SceneArrays) -> dict[str, np.ndarray]:
    """One scene as a batch of one: the encoder's feeds."""
    return encoder_inputs(pad_scenes([scene]))


def plan_to_scene(ego_plan, scene: SceneArrays) -> np.ndarray:
    """(H, 2) points in the request frame -> (1, H, 2) float32 in the scene frame."""
    return to_scene_frame(np.asarray(ego_plan, dtype=np.float64), scene.origin, scene.rotation)[None].astype(np.float32)


def trajectories_to_request_frame(positions: np.ndarray, scene: SceneArrays) -> np.ndarray:
    """Scene-frame (..., 2) -> the request's frame, float64."""
    return to_dataset_frame(positions.astype(np.float64), scene.origin, scene.rotation)
