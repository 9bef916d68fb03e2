"""Generated exiD recordings (LEVELX_FORMAT.md): inD's files plus exiD's 19 lane columns, on a highway with an exit
and an entry ramp.

``out_dir/data/XX_{tracks,tracksMeta,recordingMeta}.csv`` at 25 Hz (recordingMeta adds ``exportVersion``) and the
map ``out_dir/maps/lanelet2/0_cologne_butzweiler/location0.osm`` (exiD v2.1's layout). The writer is
:mod:`datamodules.generate.ind_format`'s; the lane columns come from SUMO's own lane of each vehicle (``--fcd-output``
``lane``/``pos``, lane changes taking :data:`~datamodules.generate.sumo_engine.SMOOTH_LANE_CHANGE_S`):

- ``laneletId`` is the map's lanelet of that SUMO lane, ``laneWidth`` / ``laneletLength`` its width and length;
  ``lonLaneletPos`` the front bumper's distance along it (SUMO's ``pos``, scaled from the lane's nominal length
  to its drawn one, which netconvert's cuts at junctions make differ) and ``latLaneCenterOffset`` the front
  bumper's signed distance left of its centerline; ``laneChange`` is 1 on the frame where SUMO moves the vehicle to
  another lane of the same road;
- ``lead*`` / ``rear*`` / ``left*`` / ``right*`` are the neighbours on the same and the adjacent lanes of the same road
  (:func:`datamodules.generate.lane_neighbours.lane_neighbours`); ``leadDHW`` is the bumper-to-bumper gap,
  ``leadDV`` own minus lead speed, ``leadTHW`` = gap / speed, ``leadTTC`` = gap / leadDV while closing.
- "None" is -1 for ids (as lxd pads) and 0 for the lead values (as highD): exiD's own encoding is unverified.
- Every list-valued column holds one value (a list of one).

The UTM origin is not a real recording's (the notes give none for exiD): a point near Cologne in zone 32N.
"""

from __future__ import annotations

import numpy as np

from datamodules.generate.demand import DemandLevel
from datamodules.generate.ind_format import LevelXGenerator, Site, osm_elements
from datamodules.generate.lane_neighbours import lane_neighbours
from datamodules.generate.networks import NetworkKind
from datamodules.generate.recording import AgentClass, Recording, RoadMap
from datamodules.levelx_formats import EXID

#: exiD's columns after inD's 17, in the order of real v2.1 files (LEVELX_FORMAT.md).
EXID_LANE_COLUMNS = (
    "traveledDistance", "latLaneCenterOffset", "laneWidth", "laneletId", "laneChange", "lonLaneletPos",
    "laneletLength", "leadDHW", "leadDV", "leadTHW", "leadTTC", "leadId", "rearId", "leftLeadId", "leftRearId",
    "leftAlongsideId", "rightLeadId", "rightRearId", "rightAlongsideId",
)  # fmt: skip
NO_NEIGHBOUR = -1
#: Lanes per road at most (lane keys are road * this + SUMO's lane index).
_MAX_LANES = 64


def _arc_length(line: np.ndarray) -> np.ndarray:
    return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))]


def _lateral_offsets(road_map: RoadMap, lane: np.ndarray, pos: np.ndarray, front_xy: np.ndarray) -> np.ndarray:
    """Signed distance (left positive) of each front bumper from its lane's centerline at its ``pos``."""
    out = np.zeros(len(lane))
    for lane_id in np.unique(lane):
        rows = np.flatnonzero(lane == lane_id)
        line = road_map.lanes[lane_id].centerline
        s = _arc_length(line)
        if s[-1] <= 0:
            continue
        at = np.clip(pos[rows], 0.0, s[-1])
        point = np.stack([np.interp(at, s, line[:, 0]), np.interp(at, s, line[:, 1])], axis=1)
        segment = np.clip(np.searchsorted(s, at, side="right") - 1, 0, len(s) - 2)
        tangent = line[segment + 1] - line[segment]
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
        d = front_xy[rows] - point
        out[rows] = tangent[:, 0] * d[:, 1] - tangent[:, 1] * d[:, 0]
    return out


def exid_lane_columns(
    sim: Recording, agent: np.ndarray, step: np.ndarray, track: np.ndarray, road_map: RoadMap, offset
) -> dict:
    """exiD's 19 lane columns for the rows ``(agent, step)`` of the tracks table (``track``: each row's trackId)."""
    if sim.lane_ids is None:
        raise ValueError("exiD's lane columns need a run with lanes (run_sumo(..., lanes=True))")
    lane = sim.lane_ids[agent, step].astype(str)
    drawn = {k: _arc_length(road_map.lanes[k].centerline)[-1] for k in np.unique(lane)}
    scale = {k: drawn[k] / road_map.lanes[k].length if road_map.lanes[k].length > 0 else 1.0 for k in drawn}
    pos = sim.lane_positions[agent, step] * np.array([scale[k] for k in lane])
    length = sim.lengths[agent]
    speed = sim.speeds[agent, step]
    centre = sim.positions[agent, step]
    heading = sim.headings[agent, step]
    front_xy = centre + 0.5 * length[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    lanelet_of_lane = osm_elements(road_map, offset)[3]
    edges = np.array([road_map.lanes[k].edge for k in lane], dtype=object)
    index = np.array([road_map.lanes[k].index for k in lane], dtype=np.int64)
    _, edge_code = np.unique(edges.astype(str), return_inverse=True)
    lane_key = edge_code * _MAX_LANES + index

    new_track = np.r_[True, track[1:] != track[:-1]]
    step_length = np.r_[0.0, np.linalg.norm(np.diff(centre, axis=0), axis=1)]
    step_length[new_track] = 0.0
    starts = np.flatnonzero(new_track)
    travelled = np.cumsum(step_length)
    travelled -= np.repeat(travelled[starts], np.diff(np.r_[starts, len(track)]))
    changed = np.r_[False, (edges[1:] == edges[:-1]) & (index[1:] != index[:-1])] & ~new_track

    def ids(rows: np.ndarray) -> np.ndarray:
        return np.where(rows >= 0, track[np.maximum(rows, 0)], NO_NEIGHBOUR)

    same = lane_neighbours(step, lane_key, pos, length, 0)
    left = lane_neighbours(step, lane_key, pos, length, +1)
    right = lane_neighbours(step, lane_key, pos, length, -1)
    has_lead = same.lead >= 0
    lead = np.maximum(same.lead, 0)
    gap = np.where(has_lead, pos[lead] - length[lead] - pos, 0.0)
    dv = np.where(has_lead, speed - speed[lead], 0.0)
    thw = np.where(has_lead & (speed > 0.1), gap / np.maximum(speed, 0.1), 0.0)
    closing = has_lead & (dv > 1e-3)
    ttc = np.where(closing, gap / np.where(closing, dv, 1.0), 0.0)
    return {
        "traveledDistance": travelled,
        "latLaneCenterOffset": _lateral_offsets(road_map, lane, pos, front_xy),
        "laneWidth": np.array([road_map.lanes[k].width for k in lane]),
        "laneletId": np.array([lanelet_of_lane[k] for k in lane], dtype=np.int64),
        "laneChange": changed.astype(np.int64),
        "lonLaneletPos": pos,
        "laneletLength": np.array([drawn[k] for k in lane]),
        "leadDHW": gap,
        "leadDV": dv,
        "leadTHW": thw,
        "leadTTC": ttc,
        "leadId": ids(same.lead),
        "rearId": ids(same.rear),
        "leftLeadId": ids(left.lead),
        "leftRearId": ids(left.rear),
        "leftAlongsideId": ids(left.alongside),
        "rightLeadId": ids(right.lead),
        "rightRearId": ids(right.rear),
        "rightAlongsideId": ids(right.alongside),
    }


EXID_GENERATOR = LevelXGenerator(
    fmt=EXID,
    sites=(Site(0, 350000.0, 5650000.0, 0.0126999352667008, NetworkKind.HIGHWAY_RAMPS),),
    classes=(
        (AgentClass.CAR, "car"),
        (AgentClass.TRUCK, "truck"),
        (AgentClass.BUS, "bus"),
        (AgentClass.MOTORCYCLE, "motorcycle"),
    ),
    vru_classes=(),
    demand=DemandLevel(),
    speed_limit=None,
    map_file="location{location_id}.osm",
    anchor_junction=None,
    drone_motion=True,
    recording_meta_extra=(("exportVersion", "2.1"),),
    lanes=True,
    extra_columns=exid_lane_columns,
)
