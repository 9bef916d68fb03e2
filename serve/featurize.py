"""A forecast request to the scene arrays the encoder reads, with the very code the datasets use (numpy only)."""

from __future__ import annotations

import numpy as np

from datamodules.scene import SceneArrays, make_scene, pad_scenes, to_dataset_frame, to_scene_frame
from datamodules.vocabulary import AgentType, PolylineType
from serve.runtime import encoder_inputs
from serve.schemas import ForecastRequest

NUM_HISTORY_STEPS = 40
MAX_POLYLINE_POINTS = 20


class RequestError(ValueError):
    """A request that validates field by field but not as a whole; ``loc`` names the field (422)."""

    def __init__(self, loc: tuple, message: str):
        self.loc = loc
        self.message = message
        super().__init__(f"{'.'.join(map(str, loc))}: {message}")


def request_to_scene(
    request: ForecastRequest,
    *,
    num_history_steps: int = NUM_HISTORY_STEPS,
    map_radius_m: float = 150.0,
    max_polylines: int = 1024,
) -> SceneArrays:
    """Tracks and map of a request (any fixed metric frame) to a scene in the ego-centred frame.

    Histories are right-aligned on the present (the last row of each); shorter ones are padded and masked, longer
    ones keep their last ``num_history_steps`` rows.
    """
    agents = request.agents
    num_agents = len(agents)
    states = np.zeros((num_agents, num_history_steps, 5), dtype=np.float64)
    valid = np.zeros((num_agents, num_history_steps), dtype=bool)
    for i, agent in enumerate(agents):
        rows = np.asarray(agent.history[-num_history_steps:], dtype=np.float64)
        states[i, num_history_steps - len(rows) :] = rows
        valid[i, num_history_steps - len(rows) :] = True
    polylines, types = map_polylines(request.lanes, request.crosswalks)
    return tracks_to_scene(
        scenario_id=request.scenario_id or "request",
        track_ids=[a.id for a in agents],
        agent_types=[a.type for a in agents],
        states=states,
        valid=valid,
        ego_index=next(i for i, a in enumerate(agents) if a.is_ego),
        polylines=polylines,
        polyline_types=types,
        map_radius_m=map_radius_m,
        max_polylines=max_polylines,
    )


def map_polylines(lanes, crosswalks) -> tuple[list[np.ndarray], list[int]]:
    """A request's lanes (centerline, then boundaries) and closed crosswalk rings, as polylines and their types."""
    polylines, types = [], []
    for lane in lanes:
        polylines.append(np.asarray(lane.centerline, dtype=np.float64))
        types.append(int(PolylineType.LANE_CENTERLINE))
        for boundary in (lane.left_boundary, lane.right_boundary):
            if boundary is not None:
                polylines.append(np.asarray(boundary, dtype=np.float64))
                types.append(int(PolylineType.LANE_BOUNDARY))
    for crosswalk in crosswalks:
        ring = np.asarray(crosswalk.polygon, dtype=np.float64)
        if len(ring) > 2 and not np.array_equal(ring[0], ring[-1]):
            ring = np.concatenate([ring, ring[:1]])
        polylines.append(ring)
        types.append(int(PolylineType.CROSSWALK))
    return polylines, types


def tracks_to_scene(
    *,
    scenario_id: str,
    track_ids: list[str],
    agent_types: list[str],
    states: np.ndarray,
    valid: np.ndarray,
    ego_index: int,
    polylines: list[np.ndarray],
    polyline_types: list[int],
    map_radius_m: float = 150.0,
    max_polylines: int = 1024,
) -> SceneArrays:
    """(A, T, 5) tracks whose last step is the present, and map polylines, to the scene the encoder reads."""
    num_agents, num_history_steps = valid.shape
    scene = make_scene(
        scenario_id=scenario_id,
        track_ids=track_ids,
        states=states,
        valid=valid,
        agent_type=np.array([int(AgentType.from_name(t)) for t in agent_types], dtype=np.int64),
        scored_mask=np.ones(num_agents, dtype=bool),
        ego_index=ego_index,
        present_index=num_history_steps - 1,
        num_history_steps=num_history_steps,
        num_future_steps=0,
        polylines=polylines,
        polyline_types=polyline_types,
        map_radius_m=map_radius_m,
        max_polyline_points=MAX_POLYLINE_POINTS,
        has_future=False,
    )
    if scene.num_polylines > max_polylines:
        raise RequestError(
            ("body", "lanes"),
            f"the map gives {scene.num_polylines} polylines of at most {MAX_POLYLINE_POINTS} points within "
            f"{map_radius_m:g} m of the ego; at most {max_polylines} are served",
        )
    return scene


def scene_feeds(scene: SceneArrays) -> dict[str, np.ndarray]:
    """One scene as a batch of one: the encoder's feeds."""
    return encoder_inputs(pad_scenes([scene]))


def plan_to_scene(ego_plan, scene: SceneArrays) -> np.ndarray:
    """(H, 2) points in the request frame -> (1, H, 2) float32 in the scene frame."""
    return to_scene_frame(np.asarray(ego_plan, dtype=np.float64), scene.origin, scene.rotation)[None].astype(np.float32)


def trajectories_to_request_frame(positions: np.ndarray, scene: SceneArrays) -> np.ndarray:
    """Scene-frame (..., 2) -> the request's frame, float64."""
    return to_dataset_frame(positions.astype(np.float64), scene.origin, scene.rotation)
