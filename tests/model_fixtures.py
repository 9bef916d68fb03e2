"""Small synthetic scenes with known geometry, for the model's unit tests."""

from __future__ import annotations

import numpy as np

from datamodules.batch import SceneBatch
from datamodules.scene import SceneArrays
from datamodules.vocabulary import AgentType, PolylineType


def straight_road_scene(num_agents: int = 5, num_lanes: int = 3, seed: int = 0, horizon: int = 60) -> SceneArrays:
    """Agents driving along +x at constant speeds on parallel straight lanes; agent 0 is the ego at the origin."""
    rng = np.random.default_rng(seed)
    steps = 40 + horizon
    t = (np.arange(steps) - 39) * 0.1
    states = np.zeros((num_agents, steps, 5), dtype=np.float32)
    for a in range(num_agents):
        speed = 8.0 if a == 0 else rng.uniform(3, 12)
        x0 = 0.0 if a == 0 else rng.uniform(-40, 40)
        lane_y = 0.0 if a == 0 else 3.5 * rng.integers(0, num_lanes)
        states[a, :, 0] = x0 + speed * t
        states[a, :, 1] = lane_y
        states[a, :, 3] = speed
    lanes = np.zeros((num_lanes * 5, 20, 2), dtype=np.float32)
    for lane in range(num_lanes):
        for piece in range(5):
            lanes[lane * 5 + piece, :, 0] = np.linspace(-100 + 40 * piece, -60 + 40 * piece, 20)
            lanes[lane * 5 + piece, :, 1] = 3.5 * lane
    return SceneArrays(
        scenario_id=f"straight-{seed}",
        track_ids=np.array(["AV"] + [str(i) for i in range(1, num_agents)]),
        agent_history=states[:, :40],
        agent_history_mask=np.ones((num_agents, 40), dtype=bool),
        agent_future=states[:, 40:],
        agent_future_mask=np.ones((num_agents, horizon), dtype=bool),
        agent_type=np.full(num_agents, int(AgentType.VEHICLE), dtype=np.int64),
        scored_mask=np.arange(num_agents) > 0,
        ego_index=0,
        map_points=lanes,
        map_point_mask=np.ones(lanes.shape[:2], dtype=bool),
        map_type=np.full(len(lanes), int(PolylineType.LANE_CENTERLINE), dtype=np.int64),
        origin=np.zeros(2),
        rotation=0.0,
    )


def straight_batch(sizes=((5, 3), (3, 2)), horizon: int = 60) -> SceneBatch:
    return SceneBatch.collate(
        [straight_road_scene(a, lanes, seed=i, horizon=horizon) for i, (a, lanes) in enumerate(sizes)]
    )
