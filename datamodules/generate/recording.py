"""What one SUMO run becomes in memory: a :class:`RoadMap` and a :class:`Recording`. Format writers read only these.

A writer for a new dataset (rounD, exiD, highD, INTERACTION, ...) needs nothing from SUMO or the engine: it gets

* :class:`RoadMap` (from the ``.net.xml`` through ``sumolib``), in SUMO's metric frame (x east, y north, metres):

  - ``lanes``: ``{sumo lane id: MapLane}`` for every lane that vehicles or bicycles use, normal and junction-internal
    (``is_intersection``). Each has ``centerline`` (N, 2), resampled every ~2 m in driving direction, ``width``,
    ``left_boundary``/``right_boundary`` (the centerline offset by half the width), ``successors``/``predecessors``
    (lane ids, from SUMO's connections, through the internal lanes), ``left_neighbor``/``right_neighbor`` (same
    edge, same direction), ``kind`` (``VEHICLE``, ``BIKE``, ``BUS``), ``speed_limit`` and ``edge`` / ``index``
    (SUMO's edge id and lane index, 0 = rightmost), ``length`` (SUMO's nominal length, which its ``pos`` counts).
  - ``crossings``: pedestrian crossings, each a :class:`MapCrossing` with its ``centerline`` across the road,
    ``width`` and the two long ``edges`` (``edge1``, ``edge2``).
  - ``junctions``: junction outlines (closed polygons) and ``road_areas``: one outline per road (the union of its
    lanes); together they are the drivable area.
  - ``junction_centres``: ``{junction id: (x, y)}`` of the real (non-fringe) junctions.

* :class:`Recording`: every vehicle and person on a fixed time grid, ``N`` agents over ``T`` steps of ``step_s``:

  - ``agent_ids`` (SUMO ids), ``agent_classes`` (:class:`AgentClass`: car, truck, bus, motorcycle, bicycle,
    pedestrian), ``lengths``/``widths`` (N,);
  - ``positions`` (N, T, 2): the box centre (SUMO reports the front bumper; it is moved back by half the length);
  - ``headings`` (N, T): radians, counter-clockwise from +x (SUMO's angle is degrees clockwise from north);
  - ``velocities`` (N, T, 2) and ``speeds`` (N, T); ``valid`` (N, T): the agent exists at that step (values are 0
    elsewhere). Each agent exists over one contiguous run of steps.
  - ``lane_ids`` (N, T) SUMO lane ids (``""`` where invalid) and ``lane_positions`` (N, T): the front bumper's
    distance along that lane, in metres; only for runs that asked SUMO for lanes (vehicle-only networks), else None.

  Everything in it is exact simulation output: sensor range, tracker noise and dropouts belong to the writers.
  :meth:`Recording.window` cuts a scene out of it.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import Enum
from pathlib import Path
from typing import Optional

import numpy as np

#: Spacing of resampled lane centerlines, metres (AV2 centerlines are sampled about every 1-2 m).
SAMPLE_SPACING_M = 2.0


class AgentClass(str, Enum):
    """What a simulated agent is (each writer maps these onto its dataset's classes)."""

    CAR = "car"
    TRUCK = "truck"
    BUS = "bus"
    MOTORCYCLE = "motorcycle"
    BICYCLE = "bicycle"
    PEDESTRIAN = "pedestrian"


@dataclass
class MapLane:
    id: str
    edge: str
    index: int
    centerline: np.ndarray
    width: float
    speed_limit: float
    kind: str
    is_intersection: bool
    successors: list[str] = field(default_factory=list)
    predecessors: list[str] = field(default_factory=list)
    left_neighbor: Optional[str] = None
    right_neighbor: Optional[str] = None
    #: SUMO's nominal length of the lane (what its ``pos`` counts), which can differ from the drawn centerline's.
    length: float = 0.0

    @property
    def left_boundary(self) -> np.ndarray:
        return offset_polyline(self.centerline, self.width / 2)

    @property
    def right_boundary(self) -> np.ndarray:
        return offset_polyline(self.centerline, -self.width / 2)


@dataclass
class MapCrossing:
    id: str
    centerline: np.ndarray
    width: float

    @property
    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        return offset_polyline(self.centerline, self.width / 2), offset_polyline(self.centerline, -self.width / 2)


@dataclass
class RoadMap:
    lanes: dict[str, MapLane]
    crossings: list[MapCrossing]
    junctions: list[np.ndarray]
    road_areas: list[np.ndarray]
    junction_centres: dict[str, np.ndarray]


@dataclass
class Recording:
    step_s: float
    agent_ids: list[str]
    agent_classes: list[AgentClass]
    lengths: np.ndarray
    widths: np.ndarray
    positions: np.ndarray
    headings: np.ndarray
    velocities: np.ndarray
    speeds: np.ndarray
    valid: np.ndarray
    lane_ids: Optional[np.ndarray] = None
    lane_positions: Optional[np.ndarray] = None

    @property
    def num_steps(self) -> int:
        return int(self.valid.shape[1])

    def window(self, first_step: int, num_steps: int) -> "Recording":
        """Steps ``[first_step, first_step + num_steps)``, keeping only agents present in them."""
        cut = slice(first_step, first_step + num_steps)
        keep = np.flatnonzero(self.valid[:, cut].any(axis=1))
        return replace(
            self,
            agent_ids=[self.agent_ids[i] for i in keep],
            agent_classes=[self.agent_classes[i] for i in keep],
            lengths=self.lengths[keep],
            widths=self.widths[keep],
            positions=self.positions[keep, cut],
            headings=self.headings[keep, cut],
            velocities=self.velocities[keep, cut],
            speeds=self.speeds[keep, cut],
            valid=self.valid[keep, cut],
            lane_ids=None if self.lane_ids is None else self.lane_ids[keep, cut],
            lane_positions=None if self.lane_positions is None else self.lane_positions[keep, cut],
        )


# --------------------------------------------------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------------------------------------------------


def resample_polyline(points: np.ndarray, spacing: float = SAMPLE_SPACING_M) -> np.ndarray:
    """``points`` resampled at (about) even ``spacing``, keeping both ends."""
    points = np.asarray(points, dtype=np.float64)
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.r_[True, steps > 1e-6]
    points, steps = points[keep], np.r_[0.0, steps][keep]
    if len(points) < 2:
        return np.repeat(points[:1], 2, axis=0)
    arc = np.cumsum(steps)
    num = max(2, int(np.ceil(arc[-1] / spacing)) + 1)
    s = np.linspace(0.0, arc[-1], num)
    return np.stack([np.interp(s, arc, points[:, 0]), np.interp(s, arc, points[:, 1])], axis=1)


def offset_polyline(points: np.ndarray, distance: float) -> np.ndarray:
    """``points`` moved sideways by ``distance`` (left of the direction of travel when positive)."""
    points = np.asarray(points, dtype=np.float64)
    tangent = np.gradient(points, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    return points + distance * np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)


# --------------------------------------------------------------------------------------------------------------------
# Readers
# --------------------------------------------------------------------------------------------------------------------


def _lane_kind(lane) -> str:
    if not lane.allows("passenger") and lane.allows("bicycle"):
        return "BIKE"
    if not lane.allows("passenger") and lane.allows("bus"):
        return "BUS"
    return "VEHICLE"


def read_road_map(net_file: Path) -> RoadMap:
    """The network in ``net_file`` (a ``.net.xml``) as a :class:`RoadMap`."""
    import sumolib

    net = sumolib.net.readNet(str(net_file), withInternal=True, withPedestrianConnections=True)
    lanes: dict[str, MapLane] = {}
    crossings: list[MapCrossing] = []
    road_areas: list[np.ndarray] = []
    for edge in sorted(net.getEdges(withInternal=True), key=lambda e: e.getID()):
        function = edge.getFunction()
        if function == "crossing":
            for lane in edge.getLanes():
                crossings.append(MapCrossing(lane.getID(), np.array(lane.getShape(), float), float(lane.getWidth())))
            continue
        if function not in ("", "normal", "internal"):
            continue  # walking areas
        driven = [lane for lane in edge.getLanes() if lane.allows("passenger") or lane.allows("bicycle") or lane.allows("bus")]
        for lane in driven:
            lanes[lane.getID()] = MapLane(
                id=lane.getID(),
                edge=edge.getID(),
                index=int(lane.getIndex()),
                centerline=resample_polyline(lane.getShape()),
                width=float(lane.getWidth()),
                speed_limit=float(lane.getSpeed()),
                kind=_lane_kind(lane),
                is_intersection=function == "internal",
                length=float(lane.getLength()),
            )
        if function != "internal" and driven:
            # The road's outline: the left side of its leftmost lane and the right side of its rightmost.
            left = lanes[driven[-1].getID()].left_boundary
            right = lanes[driven[0].getID()].right_boundary
            road_areas.append(np.concatenate([right, left[::-1]]))
    for lane_id in sorted(lanes):
        sumo_lane = net.getLane(lane_id)
        for connection in sumo_lane.getOutgoing():
            target = connection.getViaLaneID() or connection.getToLane().getID()
            if target in lanes and target not in lanes[lane_id].successors:
                lanes[lane_id].successors.append(target)
                lanes[target].predecessors.append(lane_id)
        lane = lanes[lane_id]
        if not lane.is_intersection:
            for neighbour_index, side in ((lane.index + 1, "left_neighbor"), (lane.index - 1, "right_neighbor")):
                neighbour = f"{lane.edge}_{neighbour_index}"
                if neighbour in lanes and lanes[neighbour].kind == lane.kind:
                    setattr(lane, side, neighbour)
    junctions, centres = [], {}
    for node in sorted(net.getNodes(), key=lambda n: n.getID()):
        shape = np.array(node.getShape(), float)
        if node.getType() in ("dead_end",) or len(shape) < 3:
            continue
        junctions.append(shape)
        if len(node.getIncoming()) + len(node.getOutgoing()) > 2:
            centres[node.getID()] = np.array(node.getCoord()[:2], float)
    return RoadMap(lanes=lanes, crossings=crossings, junctions=junctions, road_areas=road_areas, junction_centres=centres)


def read_recording(fcd: dict[str, np.ndarray], step_s: float, vehicle_types: dict) -> Recording:
    """Arrays of :func:`datamodules.generate.sumo_engine.read_fcd` on a grid of ``step_s``.

    ``vehicle_types`` maps SUMO type id -> ``(AgentClass, length, width)``.
    """
    steps = np.rint(fcd["time"] / step_s).astype(np.int64)
    ids, agent_of_row = np.unique(fcd["id"].astype(str), return_inverse=True)
    # Agents in order of appearance (then id), so indices do not depend on how ids sort.
    first_step = np.full(len(ids), np.iinfo(np.int64).max)
    np.minimum.at(first_step, agent_of_row, steps)
    order = np.lexsort((np.arange(len(ids)), first_step))
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    agent = rank[agent_of_row]
    num_agents, num_steps = len(ids), int(steps.max()) + 1 if len(steps) else 0
    type_of_agent = np.empty(num_agents, dtype=object)
    type_of_agent[agent] = fcd["type"]
    classes, lengths, widths = [], np.zeros(num_agents), np.zeros(num_agents)
    for i, type_id in enumerate(type_of_agent):
        agent_class, lengths[i], widths[i] = vehicle_types[type_id]
        classes.append(agent_class)
    heading = np.radians(90.0 - fcd["angle"])
    heading = (heading + np.pi) % (2 * np.pi) - np.pi
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=1)
    front = np.stack([fcd["x"], fcd["y"]], axis=1)
    is_person = np.array([c == AgentClass.PEDESTRIAN for c in classes])[agent]
    # SUMO places vehicles by their front bumper, persons by their centre.
    centre = front - np.where(is_person, 0.0, lengths[agent] / 2)[:, None] * direction
    positions = np.zeros((num_agents, num_steps, 2))
    headings = np.zeros((num_agents, num_steps))
    speeds = np.zeros((num_agents, num_steps))
    valid = np.zeros((num_agents, num_steps), dtype=bool)
    positions[agent, steps] = centre
    headings[agent, steps] = heading
    speeds[agent, steps] = fcd["speed"]
    valid[agent, steps] = True
    lanes = {}
    if "lane" in fcd and "pos" in fcd:
        lane_ids = np.full((num_agents, num_steps), "", dtype=object)
        lane_positions = np.zeros((num_agents, num_steps))
        lane_ids[agent, steps] = fcd["lane"]
        lane_positions[agent, steps] = fcd["pos"]
        lanes = dict(lane_ids=lane_ids, lane_positions=lane_positions)
    return Recording(
        step_s=float(step_s),
        agent_ids=[str(ids[i]) for i in order],
        agent_classes=classes,
        lengths=lengths,
        widths=widths,
        positions=positions,
        headings=headings,
        velocities=speeds[..., None] * np.stack([np.cos(headings), np.sin(headings)], axis=-1) * valid[..., None],
        speeds=speeds,
        valid=valid,
        **lanes,
    )


def body_on_path(recording: Recording) -> Recording:
    """Each vehicle's box put on its own path: the rear where the front bumper was one length of path earlier.

    SUMO reports the front bumper (exact, continuous along the lanes) with the angle of the lane segment it is on,
    which is constant along a segment and jumps at the polyline's corners; a centre placed half a length behind the
    front along that angle jumps too (decimetres on a roundabout). Here the heading is the direction from the rear
    point to the front, and the centre their midpoint, as for a body whose both ends follow the path; before the
    front has covered one length (a track's start), the missing part of the path is SUMO's first angle extended
    backwards.

    Speeds are the front's speed along its drawn path (the derivative of its arc length), not SUMO's ``speed``: SUMO
    advances a vehicle by its lane's nominal length, which differs from the drawn shape's where netconvert cuts
    lanes at junctions (up to ~20 % on a small roundabout's ring), so its speed is not how fast the box moves.
    Velocities are that speed along the new heading. Persons are unchanged.
    """
    positions, headings = recording.positions.copy(), recording.headings.copy()
    speeds = recording.speeds.copy()
    for i, agent_class in enumerate(recording.agent_classes):
        steps = np.flatnonzero(recording.valid[i])
        if agent_class == AgentClass.PEDESTRIAN or len(steps) < 2:
            continue
        length = recording.lengths[i]
        h0 = recording.headings[i, steps]
        front = recording.positions[i, steps] + 0.5 * length * np.stack([np.cos(h0), np.sin(h0)], axis=1)
        arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(front, axis=0), axis=1))]
        target = arc - length
        rear = np.stack([np.interp(target, arc, front[:, 0]), np.interp(target, arc, front[:, 1])], axis=1)
        before = target < 0
        back = np.stack([np.cos(h0[0]), np.sin(h0[0])])
        rear[before] = front[0] + target[before, None] * back
        chord = front - rear
        ok = np.linalg.norm(chord, axis=1) > 0.5 * length
        heading = np.where(ok, np.arctan2(chord[:, 1], chord[:, 0]), h0)
        headings[i, steps] = heading
        positions[i, steps] = front - 0.5 * length * np.stack([np.cos(heading), np.sin(heading)], axis=1)
        speeds[i, steps] = np.gradient(arc, recording.step_s)
    direction = np.stack([np.cos(headings), np.sin(headings)], axis=-1)
    velocities = speeds[..., None] * direction * recording.valid[..., None]
    return replace(recording, positions=positions, headings=headings, speeds=speeds, velocities=velocities)
