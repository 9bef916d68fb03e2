"""Procedural road networks: lanes with a lane graph, crosswalks and sidewalks, in the style of the AV2 map API.

A network is built from *arms*: reference lines that start near a junction centre and run outwards. Each arm carries
incoming lanes (towards the centre, on the arm's left when looking outwards, since traffic drives on the right) and
outgoing lanes, optionally a bike lane on each side. A junction joins the incoming lanes to the outgoing lanes of the
other arms with smooth connector lanes (cubic Bezier curves) that are flagged ``is_intersection``. A plain road
(straight or an arc) is a single arm with no junction.

All coordinates are in metres in a local frame whose origin is near the network centre; the AV2 writer moves them
into a city-like frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from typing import Optional

import numpy as np

#: Width of a vehicle lane and of a bike lane, metres.
LANE_WIDTH_M = 3.5
BIKE_LANE_WIDTH_M = 1.8
#: Target spacing of centerline samples, metres (AV2 centerlines are sampled about every 1-2 m).
SAMPLE_SPACING_M = 1.5
#: Distance from the road edge to the middle of the sidewalk, metres.
SIDEWALK_OFFSET_M = 2.0


class LaneKind(str, Enum):
    """Lane usage, with AV2's ``LaneType`` values."""

    VEHICLE = "VEHICLE"
    BIKE = "BIKE"
    BUS = "BUS"


class MarkType(str, Enum):
    """Lane boundary paint, with AV2's ``LaneMarkType`` values (the subset this generator draws)."""

    DASHED_WHITE = "DASHED_WHITE"
    SOLID_WHITE = "SOLID_WHITE"
    DOUBLE_SOLID_YELLOW = "DOUBLE_SOLID_YELLOW"
    DASHED_YELLOW = "DASHED_YELLOW"
    NONE = "NONE"


@dataclass
class Lane:
    """One lane segment: a directed piece of lane between two lane-graph nodes.

    Attributes
    ----------
    id : int
    centerline : (N, 2) float -- sampled every ~1.5 m, in driving direction.
    left_boundary, right_boundary : (N, 2) float -- the boundaries, same direction as the centerline.
    successors, predecessors : list[int] -- lane ids one may drive onto / come from.
    left_neighbor, right_neighbor : int or None -- adjacent lane in the same direction.
    is_intersection : bool -- the segment lies inside a junction (connector lane).
    kind : LaneKind
    left_mark, right_mark : MarkType
    width : float -- lane width, metres.
    """

    id: int
    centerline: np.ndarray
    left_boundary: np.ndarray
    right_boundary: np.ndarray
    successors: list[int] = field(default_factory=list)
    predecessors: list[int] = field(default_factory=list)
    left_neighbor: Optional[int] = None
    right_neighbor: Optional[int] = None
    is_intersection: bool = False
    kind: LaneKind = LaneKind.VEHICLE
    left_mark: MarkType = MarkType.NONE
    right_mark: MarkType = MarkType.NONE
    width: float = LANE_WIDTH_M

    @property
    def length(self) -> float:
        """Arc length of the centerline, metres."""
        return float(np.linalg.norm(np.diff(self.centerline, axis=0), axis=1).sum())


@dataclass
class Crosswalk:
    """A pedestrian crossing, as AV2 stores it: two parallel edges that run across the road.

    Attributes
    ----------
    id : int
    edge1, edge2 : (2, 2) float -- the two long sides, each from one kerb to the other.
    """

    id: int
    edge1: np.ndarray
    edge2: np.ndarray

    @property
    def polygon(self) -> np.ndarray:
        """(4, 2) corners in order (AV2's ``PedestrianCrossing.polygon`` without the repeated first vertex)."""
        return np.stack([self.edge1[0], self.edge1[1], self.edge2[1], self.edge2[0]])

    @property
    def centerline(self) -> np.ndarray:
        """(2, 2) the walking line across the road, from the ``[0]`` end to the ``[1]`` end of the edges."""
        return 0.5 * (self.edge1 + self.edge2)


@dataclass
class RoadNetwork:
    """A small road network.

    Attributes
    ----------
    lanes : dict[int, Lane]
    crosswalks : list[Crosswalk]
    sidewalks : list[(N, 2) float] -- walking lines along the road edges (not part of the AV2 map).
    drivable_areas : list[(N, 2) float] -- closed polygons (first vertex not repeated).
    center : (2,) float -- the junction centre, or the middle of a plain road.
    layout : str -- "4way", "T", "straight" or "curve".
    crosswalk_sidewalks : list[tuple[int, int]] -- for each crosswalk, the sidewalk indices at its ``[0]`` and
        ``[1]`` ends (pedestrians walk along one, cross, and walk away along the other).
    """

    lanes: dict[int, Lane]
    crosswalks: list[Crosswalk]
    sidewalks: list[np.ndarray]
    drivable_areas: list[np.ndarray]
    center: np.ndarray
    layout: str
    crosswalk_sidewalks: list[tuple[int, int]] = field(default_factory=list)

    def entry_lanes(self, kind: Optional[LaneKind] = None) -> list[int]:
        """Ids of lanes without predecessors (where traffic enters the map), optionally of one kind."""
        return [i for i, lane in self.lanes.items() if not lane.predecessors and (kind is None or lane.kind == kind)]

    def exit_lanes(self) -> list[int]:
        """Ids of lanes without successors (where traffic leaves the map)."""
        return [i for i, lane in self.lanes.items() if not lane.successors]


# --------------------------------------------------------------------------------------------------------------------
# Geometry helpers
# --------------------------------------------------------------------------------------------------------------------


def polyline_length(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length of a polyline, (N,) starting at 0."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def resample_polyline(points: np.ndarray, spacing: float = SAMPLE_SPACING_M) -> np.ndarray:
    """Resample a polyline at (nearly) equal arc-length steps, keeping both end points."""
    cum = polyline_length(points)
    n = max(2, int(math.ceil(cum[-1] / spacing)) + 1)
    s = np.linspace(0.0, cum[-1], n)
    return np.stack([np.interp(s, cum, points[:, 0]), np.interp(s, cum, points[:, 1])], axis=1)


def polyline_normals(points: np.ndarray) -> np.ndarray:
    """Unit left normals at every vertex (central differences), (N, 2)."""
    tangent = np.gradient(points, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    return np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)


def offset_polyline(points: np.ndarray, offset: float) -> np.ndarray:
    """Shift a polyline sideways; positive ``offset`` is to the left of its direction."""
    return points + offset * polyline_normals(points)


def cubic_bezier(p0: np.ndarray, t0: np.ndarray, p1: np.ndarray, t1: np.ndarray, spacing: float = 1.0) -> np.ndarray:
    """A smooth curve from ``p0`` leaving along unit tangent ``t0`` to ``p1`` arriving along unit tangent ``t1``.

    The control arms are 0.4 of the chord (close to a circular arc for 90-degree turns), which keeps the curvature
    continuous enough for vehicles to follow without visible kinks.
    """
    chord = float(np.linalg.norm(p1 - p0))
    arm = 0.4 * chord
    c0, c1 = p0 + arm * t0, p1 - arm * t1
    u = np.linspace(0.0, 1.0, 64)[:, None]
    curve = (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * c0 + 3 * (1 - u) * u**2 * c1 + u**3 * p1
    return resample_polyline(curve, spacing)


def arc_reference(start: np.ndarray, heading: float, length: float, curvature: float) -> np.ndarray:
    """A circular arc (a straight line when ``curvature`` is 0) of given length, sampled every ~1.5 m."""
    s = np.linspace(0.0, length, max(2, int(math.ceil(length / SAMPLE_SPACING_M)) + 1))
    if abs(curvature) < 1e-6:
        return start + s[:, None] * np.array([math.cos(heading), math.sin(heading)])
    theta = heading + curvature * s
    x = start[0] + (np.sin(theta) - math.sin(heading)) / curvature
    y = start[1] - (np.cos(theta) - math.cos(heading)) / curvature
    return np.stack([x, y], axis=1)


def _unit(angle: float) -> np.ndarray:
    return np.array([math.cos(angle), math.sin(angle)])


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


# --------------------------------------------------------------------------------------------------------------------
# Network building
# --------------------------------------------------------------------------------------------------------------------


@dataclass
class _ArmLanes:
    """Bookkeeping for one arm while the network is assembled."""

    reference: np.ndarray  # (N, 2) outward reference line (the road's centre line)
    incoming_inner: list[int]  # per incoming lane, from the centre line outwards: the segment at the junction
    outgoing_inner: list[int]  # per outgoing lane, from the centre line outwards: the segment at the junction
    incoming_bike: Optional[int]
    outgoing_bike: Optional[int]
    half_width: float  # centre line to the outer road edge


class _Builder:
    """Accumulates lanes with fresh ids and links them."""

    def __init__(self, rng: np.random.Generator):
        # AV2 lane ids are large integers; start at a random 9-digit base so ids look alike but differ per map.
        self.next_id = int(rng.integers(100_000_000, 900_000_000))
        self.lanes: dict[int, Lane] = {}

    def add(self, centerline: np.ndarray, width: float, **kwargs) -> int:
        lane_id = self.next_id
        self.next_id += int(1 + (lane_id % 7))  # irregular gaps, like real map ids
        self.lanes[lane_id] = Lane(
            id=lane_id,
            centerline=centerline,
            left_boundary=offset_polyline(centerline, width / 2),
            right_boundary=offset_polyline(centerline, -width / 2),
            width=width,
            **kwargs,
        )
        return lane_id

    def link(self, first: int, second: int) -> None:
        if second not in self.lanes[first].successors:
            self.lanes[first].successors.append(second)
            self.lanes[second].predecessors.append(first)


def _split_points(n_points: int, rng: np.random.Generator, segment_m: tuple[float, float]) -> list[int]:
    """Indices where a lane of ``n_points`` samples is cut into segments of random length (AV2 segments ~10-40 m)."""
    cuts = [0]
    while True:
        step = int(rng.uniform(*segment_m) / SAMPLE_SPACING_M)
        if cuts[-1] + step >= n_points - 1 - 5:
            break
        cuts.append(cuts[-1] + step)
    cuts.append(n_points - 1)
    return cuts


def _build_arm(
    builder: _Builder,
    reference: np.ndarray,
    n_incoming: int,
    n_outgoing: int,
    bike_lanes: bool,
    rng: np.random.Generator,
    segment_m: tuple[float, float] = (18.0, 35.0),
) -> _ArmLanes:
    """Lanes along one outward reference line, cut into segments and linked along and across.

    Outgoing lanes lie right of the reference (they drive outwards), incoming lanes left of it (they drive inwards,
    so their points are the reversed offset line).
    """
    cuts = _split_points(len(reference), rng, segment_m)

    def lane_chain(offset: float, width: float, inward: bool, kind: LaneKind, marks: tuple) -> list[int]:
        line = offset_polyline(reference, offset)
        ids = []
        for a, b in zip(cuts[:-1], cuts[1:]):
            piece = line[a : b + 1]
            if inward:
                piece = piece[::-1]
            ids.append(builder.add(resample_polyline(piece), width, kind=kind, left_mark=marks[0], right_mark=marks[1]))
        if inward:
            ids = ids[::-1]  # driving order: from the outer end towards the junction
        for first, second in zip(ids[:-1], ids[1:]):
            builder.link(first, second)
        return ids  # driving order

    def marks(index: int, count: int, has_bike: bool) -> tuple:
        left = MarkType.DOUBLE_SOLID_YELLOW if index == 0 else MarkType.DASHED_WHITE
        right = MarkType.SOLID_WHITE if index == count - 1 and not has_bike else MarkType.DASHED_WHITE
        return left, right

    outgoing_chains, incoming_chains = [], []
    for k in range(n_outgoing):
        outgoing_chains.append(
            lane_chain(-(k + 0.5) * LANE_WIDTH_M, LANE_WIDTH_M, False, LaneKind.VEHICLE, marks(k, n_outgoing, bike_lanes))
        )
    for k in range(n_incoming):
        incoming_chains.append(
            lane_chain((k + 0.5) * LANE_WIDTH_M, LANE_WIDTH_M, True, LaneKind.VEHICLE, marks(k, n_incoming, bike_lanes))
        )
    if bike_lanes:
        bike_marks = (MarkType.DASHED_WHITE, MarkType.SOLID_WHITE)
        out_off = -(n_outgoing * LANE_WIDTH_M + BIKE_LANE_WIDTH_M / 2)
        in_off = n_incoming * LANE_WIDTH_M + BIKE_LANE_WIDTH_M / 2
        outgoing_chains.append(lane_chain(out_off, BIKE_LANE_WIDTH_M, False, LaneKind.BIKE, bike_marks))
        incoming_chains.append(lane_chain(in_off, BIKE_LANE_WIDTH_M, True, LaneKind.BIKE, bike_marks))

    # Neighbours: same direction, adjacent, same segment index (the cuts are shared so segments line up).
    for chains in (outgoing_chains, incoming_chains):
        for inner, outer in zip(chains[:-1], chains[1:]):
            for a, b in zip(inner, outer):
                # Looking along the driving direction the outer lane is on the right for both directions.
                builder.lanes[a].right_neighbor = b
                builder.lanes[b].left_neighbor = a

    half_width = max(n_incoming, n_outgoing) * LANE_WIDTH_M + (BIKE_LANE_WIDTH_M if bike_lanes else 0.0)
    return _ArmLanes(
        reference=reference,
        incoming_inner=[chain[-1] for chain in incoming_chains[:n_incoming]],
        outgoing_inner=[chain[0] for chain in outgoing_chains[:n_outgoing]],
        incoming_bike=incoming_chains[-1][-1] if bike_lanes else None,
        outgoing_bike=outgoing_chains[-1][0] if bike_lanes else None,
        half_width=half_width,
    )


def _connect(builder: _Builder, from_id: int, to_id: int, kind: LaneKind, width: float) -> int:
    """A connector lane inside the junction from the end of ``from_id`` to the start of ``to_id``."""
    a, b = builder.lanes[from_id].centerline, builder.lanes[to_id].centerline
    t0 = (a[-1] - a[-2]) / np.linalg.norm(a[-1] - a[-2])
    t1 = (b[1] - b[0]) / np.linalg.norm(b[1] - b[0])
    curve = cubic_bezier(a[-1], t0, b[0], t1)
    lane_id = builder.add(curve, width, kind=kind, is_intersection=True)
    builder.link(from_id, lane_id)
    builder.link(lane_id, to_id)
    return lane_id


def _crosswalk_and_sidewalks(arm: _ArmLanes, distance: float, width: float, cw_id: int) -> tuple[Crosswalk, list]:
    """A crosswalk across an arm at ``distance`` metres along it, and the arm's two sidewalk lines.

    The ``[0]`` ends of the crosswalk edges lie on the arm's outgoing (right) side.
    """
    ref = arm.reference
    cum = polyline_length(ref)
    normals = polyline_normals(ref)
    reach = arm.half_width + 1.0

    def point(s: float, lateral: float) -> np.ndarray:
        x, y = np.interp(s, cum, ref[:, 0]), np.interp(s, cum, ref[:, 1])
        n = np.array([np.interp(s, cum, normals[:, 0]), np.interp(s, cum, normals[:, 1])])
        return np.array([x, y]) + lateral * n / np.linalg.norm(n)

    edge1 = np.stack([point(distance, -reach), point(distance, reach)])
    edge2 = np.stack([point(distance + width, -reach), point(distance + width, reach)])
    side = arm.half_width + SIDEWALK_OFFSET_M
    right_walk = offset_polyline(ref, -side)
    left_walk = offset_polyline(ref, side)
    return Crosswalk(id=cw_id, edge1=edge1, edge2=edge2), [right_walk, left_walk]


def _road_polygon(arm: _ArmLanes) -> np.ndarray:
    left = offset_polyline(arm.reference, arm.half_width)
    right = offset_polyline(arm.reference, -arm.half_width)
    return np.concatenate([right, left[::-1]])


def intersection_network(
    rng: np.random.Generator,
    kind: str = "4way",
    *,
    lanes_per_direction: Optional[int] = None,
    arm_length_m: Optional[float] = None,
    bike_lanes: Optional[bool] = None,
    curved_arms: bool = True,
) -> RoadNetwork:
    """A 4-way or T junction with turning connectors, crosswalks on every arm and sidewalks.

    Parameters
    ----------
    rng : numpy.random.Generator
    kind : {"4way", "T"}
    lanes_per_direction : int, optional
        1 to 3; random per arm when None (the main road of a T gets the same count on both arms).
    arm_length_m : float, optional
        Length of each arm from the junction edge outwards; random 60-100 m when None.
    bike_lanes : bool, optional
        Add a bike lane on each side of every arm; random when None.
    curved_arms : bool
        Let arms bend gently (random curvature up to 1/150 m).

    Returns
    -------
    RoadNetwork
        Centred on the junction (origin), with a random overall rotation.
    """
    if kind not in ("4way", "T"):
        raise ValueError(f"kind must be '4way' or 'T', got {kind!r}")
    builder = _Builder(rng)
    rotation = rng.uniform(-math.pi, math.pi)
    base_angles = [0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi] if kind == "4way" else [0.0, 0.5 * math.pi, math.pi]
    angles = [rotation + a + rng.normal(0.0, 0.08) for a in base_angles]
    if bike_lanes is None:
        bike_lanes = bool(rng.random() < 0.35)

    def draw_lanes() -> int:
        return lanes_per_direction or int(rng.choice([1, 2, 2, 3]))

    lane_counts = [draw_lanes() for _ in angles]
    if kind == "T":
        lane_counts[2] = lane_counts[0]  # the through road keeps its lane count
    # The junction box must fit the widest crossing road plus room for turning.
    max_half = max(lane_counts) * LANE_WIDTH_M + (BIKE_LANE_WIDTH_M if bike_lanes else 0.0)
    junction_radius = max_half + rng.uniform(3.0, 6.0)

    arms: list[_ArmLanes] = []
    for angle, n in zip(angles, lane_counts):
        length = arm_length_m or rng.uniform(60.0, 100.0)
        curvature = rng.uniform(-1 / 150, 1 / 150) if curved_arms and rng.random() < 0.5 else 0.0
        reference = arc_reference(junction_radius * _unit(angle), angle, length, curvature)
        arms.append(_build_arm(builder, reference, n, n, bike_lanes, rng))

    # Turning connectors. The turn is judged by the angle from the incoming direction to the outgoing direction.
    for i, arm_in in enumerate(arms):
        inward_heading = angles[i] + math.pi
        for j, arm_out in enumerate(arms):
            if i == j:
                continue
            turn = _wrap(angles[j] - inward_heading)
            movement = "straight" if abs(turn) < math.pi / 4 else ("left" if turn > 0 else "right")
            n_in, n_out = len(arm_in.incoming_inner), len(arm_out.outgoing_inner)
            if movement == "straight":
                pairs = [(k, min(k, n_out - 1)) for k in range(n_in)]
            elif movement == "left":
                pairs = [(0, 0)]  # the innermost lane turns left into the innermost lane
            else:
                pairs = [(n_in - 1, n_out - 1)]
            for a, b in pairs:
                _connect(builder, arm_in.incoming_inner[a], arm_out.outgoing_inner[b], LaneKind.VEHICLE, LANE_WIDTH_M)
            if bike_lanes and movement in ("straight", "right"):
                _connect(builder, arm_in.incoming_bike, arm_out.outgoing_bike, LaneKind.BIKE, BIKE_LANE_WIDTH_M)

    crosswalks, sidewalks, walk_pairs, areas = [], [], [], []
    cw_id = builder.next_id + 1000
    for arm in arms:
        cw, walks = _crosswalk_and_sidewalks(arm, rng.uniform(1.0, 3.0), rng.uniform(3.0, 4.5), cw_id)
        cw_id += 1 + int(rng.integers(1, 5))
        crosswalks.append(cw)
        walk_pairs.append((len(sidewalks), len(sidewalks) + 1))
        sidewalks.extend(walks)
        areas.append(_road_polygon(arm))
    # The junction box: the inner corners of all arms, ordered by angle around the centre.
    corners = np.concatenate([_road_polygon(arm)[[0, -1]] for arm in arms])
    order = np.argsort(np.arctan2(corners[:, 1], corners[:, 0]))
    areas.append(corners[order])
    return RoadNetwork(
        lanes=builder.lanes,
        crosswalks=crosswalks,
        sidewalks=sidewalks,
        drivable_areas=areas,
        center=np.zeros(2),
        layout=kind,
        crosswalk_sidewalks=walk_pairs,
    )


def road_network(rng: np.random.Generator, *, curved: bool = False, length_m: Optional[float] = None) -> RoadNetwork:
    """A plain two-way road (straight or a circular arc) with 1-3 lanes per direction and a mid-block crosswalk.

    Parameters
    ----------
    rng : numpy.random.Generator
    curved : bool
        Bend the road along an arc of radius 40-120 m (turning through up to ~120 degrees).
    length_m : float, optional
        Road length; random 140-200 m when None.

    Returns
    -------
    RoadNetwork
        Centred on the road's middle.
    """
    builder = _Builder(rng)
    length = length_m or rng.uniform(140.0, 200.0)
    curvature = rng.choice([-1, 1]) / rng.uniform(40.0, 120.0) if curved else 0.0
    curvature = float(np.clip(curvature, -2.1 / length, 2.1 / length))  # at most ~120 degrees of turning
    heading = rng.uniform(-math.pi, math.pi)
    reference = arc_reference(np.zeros(2), heading, length, curvature)
    reference -= reference[len(reference) // 2]
    n_fwd, n_bwd = int(rng.choice([1, 2, 2, 3])), int(rng.choice([1, 2, 2, 3]))
    bike = bool(rng.random() < 0.35)
    arm = _build_arm(builder, reference, n_bwd, n_fwd, bike, rng, segment_m=(20.0, 40.0))
    arm.half_width = max(n_fwd, n_bwd) * LANE_WIDTH_M + (BIKE_LANE_WIDTH_M if bike else 0.0)
    cw, walks = _crosswalk_and_sidewalks(arm, length * rng.uniform(0.35, 0.65), rng.uniform(3.0, 4.5), builder.next_id + 500)
    return RoadNetwork(
        lanes=builder.lanes,
        crosswalks=[cw],
        sidewalks=walks,
        drivable_areas=[_road_polygon(arm)],
        center=np.zeros(2),
        layout="curve" if curved else "straight",
        crosswalk_sidewalks=[(0, 1)],
    )


#: Layout draw weights for :func:`random_network`: junctions are where the interesting behaviour is.
LAYOUT_WEIGHTS = {"4way": 0.45, "T": 0.3, "curve": 0.15, "straight": 0.1}


def random_network(rng: np.random.Generator, kind: Optional[str] = None) -> RoadNetwork:
    """A random layout ("4way", "T", "curve" or "straight", weighted by :data:`LAYOUT_WEIGHTS`) or the one asked."""
    if kind is None:
        names = list(LAYOUT_WEIGHTS)
        kind = names[int(rng.choice(len(names), p=np.array(list(LAYOUT_WEIGHTS.values()))))]
    if kind in ("4way", "T"):
        return intersection_network(rng, kind)
    if kind in ("curve", "straight"):
        return road_network(rng, curved=kind == "curve")
    raise ValueError(f"unknown layout {kind!r}; expected one of {list(LAYOUT_WEIGHTS)}")
