"""What the service read from an upload, in the caller's frame, for drawing it (the browser viewer asks for it).

``POST /v1/forecast/av2`` with ``include_scene=true`` adds this to its answer: a client that only holds the parquet
cannot draw histories or types without a parquet reader of its own.
"""

from __future__ import annotations

import numpy as np

from datamodules.scene import SceneArrays, to_dataset_frame
from datamodules.vocabulary import AgentType, PolylineType


def scene_view(scene: SceneArrays, rows: np.ndarray) -> dict:
    """Agents ``rows`` (their observed history, oldest first) and every map polyline, in the scene's dataset frame.

    Returns
    -------
    dict
        ``agents``: ``[{id, type, is_ego, scored, history: [[x, y], ...]}]`` in ``rows`` order;
        ``map``: ``[{type, points: [[x, y], ...]}]`` with ``type`` a :class:`PolylineType` name in lower case.
    """
    history = to_dataset_frame(scene.agent_history[..., :2], scene.origin, scene.rotation)
    agents = []
    for row in np.asarray(rows).tolist():
        observed = scene.agent_history_mask[row]
        agents.append(
            {
                "id": str(scene.track_ids[row]),
                "type": AgentType(int(scene.agent_type[row])).name.lower(),
                "is_ego": row == scene.ego_index,
                "scored": bool(scene.scored_mask[row]),
                "history": history[row, observed].tolist(),
            }
        )
    points = to_dataset_frame(scene.map_points, scene.origin, scene.rotation)
    polylines = [
        {"type": PolylineType(int(kind)).name.lower(), "points": points[p, scene.map_point_mask[p]].tolist()}
        for p, kind in enumerate(scene.map_type.tolist())
    ]
    return {"agents": agents, "map": polylines}
