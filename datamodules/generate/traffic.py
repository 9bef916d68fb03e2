"""A small, vectorized microscopic traffic simulator on a :class:`~datamodules.generate.roads.RoadNetwork`.

Every moving agent follows a fixed *path* chosen when it spawns (a route of lanes for vehicles and cyclists, a
sidewalk/crosswalk polyline for pedestrians), so its state is just the arc length ``s`` and speed ``v`` along it. Each
step updates all agents at once with numpy:

* vehicles, buses, motorcyclists and cyclists accelerate with the Intelligent Driver Model (IDM) behind the nearest
  agent ahead on their own route (the ego "AV" included), slow for curves, stop before a junction when a conflicting
  movement has priority (first come, first served by arrival time; agents already committed keep going), and stop
  before crosswalks that pedestrians are using;
* pedestrians walk their paths, wait at the kerb while a vehicle is about to pass, then cross;
* agents spawn at the network entries (Poisson arrivals) and leave at the exits; parked cars and construction
  objects stand at the road side.

Positions are reconstructed from ``s`` after the run, and a separate step (:func:`apply_observation_noise`) adds
tracker-like noise, so the ground-truth kinematics stay smooth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Optional

import numpy as np

from datamodules.generate.roads import LaneKind, RoadNetwork, polyline_length, polyline_normals

# Agent classes inside the simulator (rows of the per-class parameter table below).
CAR, BUS, MOTORCYCLE, BICYCLE, WALKER, STATIC = range(6)
_OBJECT_TYPE = {CAR: "vehicle", BUS: "bus", MOTORCYCLE: "motorcyclist", BICYCLE: "cyclist", WALKER: "pedestrian"}

#: Per class: length range, width range (m), desired speed range (m/s), max acceleration (m/s^2), IDM jam gap (m).
_CLASS_PARAMS = {
    CAR: ((4.2, 5.2), (1.8, 2.1), None, (1.2, 2.2), 2.0),
    BUS: ((11.0, 13.0), (2.5, 2.6), (6.0, 10.0), (0.8, 1.2), 3.0),
    MOTORCYCLE: ((2.0, 2.3), (0.7, 0.9), (8.0, 15.0), (2.0, 3.0), 1.5),
    BICYCLE: ((1.7, 1.9), (0.6, 0.8), None, (0.8, 1.2), 1.0),
    WALKER: ((0.4, 0.6), (0.4, 0.6), None, (0.5, 0.8), 0.5),
}
_COMFORT_DECEL = 2.5  # IDM comfortable deceleration b, m/s^2
_MAX_DECEL = 8.0  # physical braking limit, m/s^2
_ROUTE_WINDOW = 4  # route lanes (from the current one) searched for a leader
_MAX_CROSSINGS = 4  # crosswalks remembered per route
_LANE_KEY = 1e4  # lane index scale in sort keys; lanes are far shorter than this


@dataclass
class TrafficConfig:
    """Parameters of :func:`simulate`. Rates are Poisson arrivals; initial densities fill the map at t=0.

    Attributes
    ----------
    vehicle_rate_per_lane : arrivals per second at each vehicle entry lane. The junction has no signals (first come,
        first served), so it serves roughly 0.3-0.6 vehicles/s in all; well above ~0.06 per lane on a 3-lane 4-way,
        queues grow over long runs (harmless for 11 s scenarios, visible over 10 minutes).
    vehicle_spacing_m : mean gap between vehicles placed along the lanes at the start.
    desired_speed_mps : range of vehicles' desired speeds.
    speed_change_interval_s : mean time between changes of a vehicle's desired speed (braking/speeding up).
    bus_fraction, motorcyclist_fraction : share of spawned vehicles that are buses / motorcyclists.
    turn_probability : chance of taking a turning connector rather than going straight at a junction.
    pedestrian_rate : arrivals per second over the whole network.
    pedestrians_per_100m : sidewalk density at the start (per 100 m of sidewalk).
    crossing_probability : share of pedestrians whose path crosses the road on a crosswalk.
    pedestrian_speed_mps : range of walking speeds.
    cyclist_rate : arrivals per second over the whole network.
    initial_cyclists : mean count placed at the start.
    cyclist_speed_mps : range of riding speeds.
    num_static : inclusive range of parked vehicles / construction objects.
    with_ego : add the "AV" that drives through the network for the whole run.
    warmup_s : simulated before the first recorded step so queues and gaps look settled.
    max_agents : capacity of moving agents at one time (spawns wait when full).
    observation_noise : apply :func:`apply_observation_noise` to the result.
    position_noise_m, heading_noise_rad, pedestrian_heading_noise_rad, velocity_noise_mps : noise standard deviations.
    noise_correlation_s : time constant of the (AR(1)) noise.
    lateral_wander_m : amplitude of slow weaving inside the lane (ground truth, not noise).
    sensor_range_m : with an ego, agents farther than this from it are not observed (None: no limit).
    """

    vehicle_rate_per_lane: float = 0.06
    vehicle_spacing_m: float = 40.0
    desired_speed_mps: tuple[float, float] = (5.0, 15.0)
    speed_change_interval_s: float = 10.0
    bus_fraction: float = 0.04
    motorcyclist_fraction: float = 0.03
    turn_probability: float = 0.45
    pedestrian_rate: float = 0.15
    pedestrians_per_100m: float = 1.5
    crossing_probability: float = 0.7
    pedestrian_speed_mps: tuple[float, float] = (1.0, 1.8)
    cyclist_rate: float = 0.05
    initial_cyclists: float = 1.5
    cyclist_speed_mps: tuple[float, float] = (3.0, 6.0)
    num_static: tuple[int, int] = (0, 6)
    with_ego: bool = True
    warmup_s: float = 2.0
    max_agents: int = 256
    observation_noise: bool = True
    position_noise_m: float = 0.1
    heading_noise_rad: float = 0.02
    pedestrian_heading_noise_rad: float = 0.15
    velocity_noise_mps: float = 0.15
    noise_correlation_s: float = 1.0
    lateral_wander_m: float = 0.2
    sensor_range_m: Optional[float] = 100.0


@dataclass
class Simulation:
    """Recorded tracks of one run, ``N`` tracks over ``S`` steps.

    Attributes
    ----------
    track_ids : list[str] -- "AV" for the ego, numeric strings otherwise.
    object_types : list[str] -- AV2 ``ObjectType`` values ("vehicle", "pedestrian", ...).
    positions : (N, S, 2) float32
    headings : (N, S) float32 -- radians.
    velocities : (N, S, 2) float32 -- m/s.
    valid : (N, S) bool -- the track is observed at the step; values elsewhere are 0.
    ego_index : int or None
    length, width : (N,) float32 -- bounding box size, metres.
    rate_hz : float
    network : RoadNetwork
    """

    track_ids: list[str]
    object_types: list[str]
    positions: np.ndarray
    headings: np.ndarray
    velocities: np.ndarray
    valid: np.ndarray
    ego_index: Optional[int]
    length: np.ndarray
    width: np.ndarray
    rate_hz: float
    network: Optional[RoadNetwork] = field(default=None, repr=False)

    @property
    def timestamps_s(self) -> np.ndarray:
        """(S,) seconds from the first recorded step."""
        return np.arange(self.valid.shape[1]) / self.rate_hz


# --------------------------------------------------------------------------------------------------------------------
# Static precomputation on the network
# --------------------------------------------------------------------------------------------------------------------


def _inside_quad(points: np.ndarray, quad: np.ndarray) -> np.ndarray:
    """Points (P, 2) inside a convex quadrilateral (4, 2), either winding."""
    edges = np.roll(quad, -1, axis=0) - quad
    rel = points[:, None, :] - quad[None, :, :]
    cross = edges[None, :, 0] * rel[..., 1] - edges[None, :, 1] * rel[..., 0]
    return np.all(cross >= 0, axis=1) | np.all(cross <= 0, axis=1)


class _NetworkIndex:
    """Per-lane data the simulator looks up every step, as arrays indexed by a dense lane index."""

    def __init__(self, network: RoadNetwork, lateral_accel: float = 2.5):
        self.network = network
        self.lane_ids = list(network.lanes)
        self.index_of = {lane_id: k for k, lane_id in enumerate(self.lane_ids)}
        lanes = [network.lanes[i] for i in self.lane_ids]
        self.centerlines = [lane.centerline for lane in lanes]
        self.lengths = np.array([polyline_length(c)[-1] for c in self.centerlines])
        self.is_connector = np.array([lane.is_intersection for lane in lanes])
        self.successors = [[self.index_of[s] for s in lane.successors] for lane in lanes]
        self.kinds = [lane.kind for lane in lanes]
        self.widths = np.array([lane.width for lane in lanes])
        self.has_right_neighbor = np.array([lane.right_neighbor is not None for lane in lanes])

        # Curve speed limit from the sharpest curvature along the lane (heading change over ~3 m windows).
        self.speed_limit = np.full(len(lanes), np.inf)
        for k, line in enumerate(self.centerlines):
            d = np.diff(line, axis=0)
            heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
            seg = np.linalg.norm(d, axis=1)
            if len(heading) >= 3:
                curvature = np.abs(heading[2:] - heading[:-2]) / np.maximum(seg[1:-1] + seg[2:], 1e-3)
                kappa = float(curvature.max())
                if kappa > 1e-3:
                    self.speed_limit[k] = math.sqrt(lateral_accel / kappa)

        # Turn class of each connector (heading change end vs start), for route choice.
        self.turn_angle = np.zeros(len(lanes))
        for k, line in enumerate(self.centerlines):
            a, b = line[1] - line[0], line[-1] - line[-2]
            self.turn_angle[k] = math.atan2(a[0] * b[1] - a[1] * b[0], a @ b)

        # Connector conflicts: paths that cross or merge. Diverging connectors (same start) share the entry point,
        # so they conflict too; that keeps a follower behind a turner until it has cleared the junction.
        connectors = np.flatnonzero(self.is_connector)
        self.conflict = np.zeros((len(lanes), len(lanes)), dtype=bool)
        # clear_at[a, b]: arc length on connector b beyond which an agent on b (its rear) no longer blocks a, so
        # traffic flows through a junction as soon as the shared area is free, not when the whole junction is.
        self.clear_at = np.zeros((len(lanes), len(lanes)))
        coarse = [self.centerlines[k] for k in connectors]
        coarse_s = [polyline_length(self.centerlines[k]) for k in connectors]
        boxes = np.array([[c[:, 0].min(), c[:, 1].min(), c[:, 0].max(), c[:, 1].max()] for c in coarse]).reshape(-1, 4)
        for a_pos, a in enumerate(connectors):
            for b_pos in range(a_pos + 1, len(connectors)):
                b = connectors[b_pos]
                # About a car width plus margin for two 3.5 m lanes: side-by-side connectors (3.5 m apart) do not
                # conflict, crossing or converging ones do.
                clearance = 0.35 * (self.widths[a] + self.widths[b]) + 0.2
                if set(self.successors[a]) & set(self.successors[b]):  # merging: shared until the end
                    self.conflict[a, b] = self.conflict[b, a] = True
                    self.clear_at[a, b], self.clear_at[b, a] = self.lengths[b], self.lengths[a]
                    continue
                ba, bb = boxes[a_pos], boxes[b_pos]
                if ba[0] - clearance > bb[2] or bb[0] - clearance > ba[2] or ba[1] - clearance > bb[3] or bb[1] - clearance > ba[3]:
                    continue
                diff = coarse[a_pos][:, None, :] - coarse[b_pos][None, :, :]
                close = np.einsum("ijk,ijk->ij", diff, diff) < clearance**2
                if close.any():
                    self.conflict[a, b] = self.conflict[b, a] = True
                    self.clear_at[a, b] = coarse_s[b_pos][close.any(axis=0)].max() + 1.5
                    self.clear_at[b, a] = coarse_s[a_pos][close.any(axis=1)].max() + 1.5

        # Where each lane passes each crosswalk: (crosswalk index, s_enter, s_exit) in lane coordinates.
        self.crossings: list[list[tuple[int, float, float]]] = [[] for _ in lanes]
        all_points = np.concatenate(self.centerlines)
        owner = np.repeat(np.arange(len(lanes)), [len(c) for c in self.centerlines])
        first_point = np.concatenate([[0], np.cumsum([len(c) for c in self.centerlines])[:-1]])
        cums = [polyline_length(c) for c in self.centerlines]
        for c, cw in enumerate(network.crosswalks):
            inside = np.flatnonzero(_inside_quad(all_points, cw.polygon))
            for k in np.unique(owner[inside]):
                s_inside = cums[k][inside[owner[inside] == k] - first_point[k]]
                self.crossings[k].append((c, float(s_inside.min()) - 1.0, float(s_inside.max()) + 1.0))

        self.entry_vehicle = [k for k, lane in enumerate(lanes) if not lane.predecessors and lane.kind == LaneKind.VEHICLE]
        self.entry_bike = [k for k, lane in enumerate(lanes) if not lane.predecessors and lane.kind == LaneKind.BIKE]
        # Cyclists without a bike lane ride at the right edge of the rightmost vehicle lane.
        self.entry_right_edge = [k for k in self.entry_vehicle if not self.has_right_neighbor[k]]
        self.pedestrian_paths = _pedestrian_paths(network)


def _pedestrian_paths(network: RoadNetwork) -> list[tuple[np.ndarray, int, float, float]]:
    """Candidate walking paths: (polyline, crosswalk index or -1, s where crossing starts, s where it ends).

    Plain sidewalk walks in both directions, and for each crosswalk the four ways of walking to it along one
    sidewalk, crossing, and walking away along the sidewalk on the other side (plus their reverses).
    """
    paths = []
    for walk in network.sidewalks:
        paths.append((walk, -1, np.inf, np.inf))
        paths.append((walk[::-1].copy(), -1, np.inf, np.inf))
    for c, (cw, (side_a, side_b)) in enumerate(zip(network.crosswalks, network.crosswalk_sidewalks)):
        walk_a, walk_b = network.sidewalks[side_a], network.sidewalks[side_b]
        line = cw.centerline
        ia = int(np.argmin(np.linalg.norm(walk_a - line[0], axis=1)))
        ib = int(np.argmin(np.linalg.norm(walk_b - line[1], axis=1)))
        approaches = [walk_a[ia:][::-1], walk_a[: ia + 1]]
        departures = [walk_b[ib:], walk_b[: ib + 1][::-1]]
        for before in approaches:
            for after in departures:
                if len(before) < 2 or len(after) < 2:
                    continue
                path = np.concatenate([before, line, after])
                cum = polyline_length(path)
                s0, s1 = cum[len(before)], cum[len(before) + 1]
                paths.append((path, c, s0, s1))
                reverse = path[::-1].copy()
                paths.append((reverse, c, cum[-1] - s1, cum[-1] - s0))
    return paths


# --------------------------------------------------------------------------------------------------------------------
# The simulator
# --------------------------------------------------------------------------------------------------------------------


@dataclass
class _Track:
    """One agent's life: its path and where it is stored."""

    agent_class: int
    path: np.ndarray  # (P, 2) centerline the agent follows
    lateral: float  # constant sideways offset from the path (cyclists ride at the lane edge)
    length: float
    width: float
    slot: int = -1
    start_step: int = 0
    end_step: int = -1  # exclusive; -1 while alive
    position: Optional[np.ndarray] = None  # static objects only
    heading: float = 0.0  # static objects only
    object_type: str = ""  # static objects only (moving ones take it from their class)


class _Simulator:
    def __init__(self, network: RoadNetwork, rng: np.random.Generator, config: TrafficConfig, dt: float):
        self.net = _NetworkIndex(network)
        self.rng, self.config, self.dt = rng, config, dt
        cap = config.max_agents
        self.capacity = cap
        R, K = 12, _MAX_CROSSINGS
        self.active = np.zeros(cap, dtype=bool)
        self.on_lanes = np.zeros(cap, dtype=bool)  # vehicles and cyclists (IDM agents); else pedestrians
        self.is_ego = np.zeros(cap, dtype=bool)
        self.edge_rider = np.zeros(cap, dtype=bool)  # cyclists at the edge of a vehicle lane: cars pass them
        self.track = np.full(cap, -1)
        self.s = np.zeros(cap)
        self.v = np.zeros(cap)
        self.v0 = np.ones(cap)
        self.v0_base = np.ones(cap)
        self.length = np.ones(cap)
        self.a_max = np.ones(cap)
        self.headway = np.ones(cap)
        self.jam_gap = np.ones(cap)
        self.path_end = np.zeros(cap)
        # Route arrays carry _ROUTE_WINDOW padding columns so "the next few lanes" is a plain slice-free gather.
        self.route_lane = np.full((cap, R + _ROUTE_WINDOW), -1)
        self.route_start = np.full((cap, R + _ROUTE_WINDOW), np.inf)
        self.route_limit = np.full((cap, R + _ROUTE_WINDOW), np.inf)  # curve speed limit squared, (m/s)^2
        # Route position of the first junction connector at or after each route position (R: none ahead).
        self.next_connector = np.full((cap, R + _ROUTE_WINDOW), R)
        # Where to wait for the connector at each route position: before the crosswalk in front of the junction if
        # there is one (so waiting cars leave it free), else at the junction edge.
        self.junction_stop = np.full((cap, R + _ROUTE_WINDOW), np.inf)
        self.cross_cw = np.full((cap, K), -1)
        self.cross_enter = np.full((cap, K), np.inf)
        self.cross_exit = np.full((cap, K), np.inf)
        # Pedestrians: the crosswalk of their path and where on the path it starts/ends.
        self.walk_cw = np.full(cap, -1)
        self.waited = np.zeros(cap)  # seconds a pedestrian has waited at the kerb
        self.patience = np.zeros(cap)  # after this, a pedestrian no longer lets waiting cars go first
        self.walk_s0 = np.full(cap, np.inf)
        self.walk_s1 = np.full(cap, np.inf)
        self.tracks: list[_Track] = []
        self.ego_track: Optional[_Track] = None
        self.ego_slot = -1
        self._member_cache: Optional[_Members] = None
        self.route_slots = R
        self.cur = np.zeros(cap, dtype=np.int64)  # route position of the lane each agent is on

    # ---- spawning ---------------------------------------------------------------------------------------------

    def _free_slot(self) -> int:
        free = np.flatnonzero(~self.active)
        return int(free[0]) if len(free) else -1

    def _route_from(self, lane: int, turn_probability: float) -> list[int]:
        route = [lane]
        while self.net.successors[route[-1]] and len(route) < self.route_slots:
            options = self.net.successors[route[-1]]
            if len(options) > 1:
                straight = [o for o in options if abs(self.net.turn_angle[o]) < math.radians(30)]
                turning = [o for o in options if o not in straight]
                pool = turning if (turning and (not straight or self.rng.random() < turn_probability)) else straight
                route.append(pool[int(self.rng.integers(len(pool)))])
            else:
                route.append(options[0])
        return route

    def _spawn_lane_agent(self, agent_class: int, route: list[int], s: float, step: int, ego: bool = False) -> int:
        slot = self._free_slot()
        if slot < 0:
            return -1
        cfg, rng, net = self.config, self.rng, self.net
        (l_lo, l_hi), (w_lo, w_hi), speed_range, (a_lo, a_hi), jam = _CLASS_PARAMS[agent_class]
        if agent_class == BICYCLE:
            speed_range = cfg.cyclist_speed_mps
        elif speed_range is None:
            speed_range = cfg.desired_speed_mps
        lines = [net.centerlines[route[0]]] + [net.centerlines[k][1:] for k in route[1:]]
        path = np.concatenate(lines)
        starts = np.concatenate([[0.0], np.cumsum(net.lengths[route])[:-1]])
        lateral = 0.0
        if agent_class == BICYCLE and net.kinds[route[0]] == LaneKind.VEHICLE:
            lateral = -(0.5 * net.widths[route[0]] - 0.4)  # keep right, so cars can pass in the lane
        length, width = rng.uniform(l_lo, l_hi), rng.uniform(w_lo, w_hi)
        self._member_cache = None
        track = _Track(agent_class, path, lateral, length, width, slot=slot, start_step=step)
        self.tracks.append(track)
        n = len(route)
        self.active[slot], self.on_lanes[slot], self.is_ego[slot] = True, True, ego
        self.edge_rider[slot] = lateral != 0.0
        self.track[slot] = len(self.tracks) - 1
        v0 = rng.uniform(*speed_range)
        self.v0[slot] = self.v0_base[slot] = v0
        self.s[slot], self.v[slot] = s, v0 * rng.uniform(0.6, 1.0)
        self.cur[slot] = int(np.searchsorted(starts, s, side="right") - 1)
        self.length[slot] = length
        self.a_max[slot] = rng.uniform(a_lo, a_hi)
        self.headway[slot] = rng.uniform(1.0, 1.8)
        self.jam_gap[slot] = jam
        self.path_end[slot] = starts[-1] + net.lengths[route[-1]]
        self.route_lane[slot] = -1
        self.route_lane[slot, :n] = route
        self.route_start[slot] = np.inf
        self.route_start[slot, :n] = starts
        # Drivers differ in how fast they take curves.
        self.route_limit[slot] = np.inf
        self.route_limit[slot, :n] = (net.speed_limit[route] * rng.uniform(0.85, 1.15)) ** 2  # stored squared
        self.next_connector[slot] = self.route_slots
        self.junction_stop[slot] = np.inf
        following = self.route_slots
        for r in range(n - 1, -1, -1):
            if net.is_connector[route[r]]:
                following = r
                stop = starts[r]
                if r > 0:
                    before = [starts[r - 1] + a for _, a, _ in net.crossings[route[r - 1]] if starts[r] - (starts[r - 1] + a) < 12.0]
                    stop = min([stop] + [b - 0.5 for b in before])
                self.junction_stop[slot, r] = stop
            self.next_connector[slot, r] = following
        crossings = [(c, starts[r] + a, starts[r] + b) for r, k in enumerate(route) for c, a, b in net.crossings[k]]
        crossings = crossings[:_MAX_CROSSINGS]
        self.cross_cw[slot], self.cross_enter[slot], self.cross_exit[slot] = -1, np.inf, np.inf
        for q, (c, a, b) in enumerate(crossings):
            self.cross_cw[slot, q], self.cross_enter[slot, q], self.cross_exit[slot, q] = c, a, b
        return slot

    def _spawn_vehicle(self, lane: int, s: float, step: int) -> int:
        draw = self.rng.random()
        cfg = self.config
        agent_class = BUS if draw < cfg.bus_fraction else MOTORCYCLE if draw < cfg.bus_fraction + cfg.motorcyclist_fraction else CAR
        return self._spawn_lane_agent(agent_class, self._route_from(lane, cfg.turn_probability), s, step)

    def _spawn_cyclist(self, step: int, s: Optional[float] = None) -> None:
        entries = self.net.entry_bike or self.net.entry_right_edge
        if not entries:
            return
        lane = entries[int(self.rng.integers(len(entries)))]
        route = self._route_from(lane, self.config.turn_probability * 0.5)
        start = 0.0 if s is None else self.rng.uniform(0.0, 0.6) * float(self.net.lengths[route].sum())
        self._spawn_lane_agent(BICYCLE, route, start, step)

    def _spawn_pedestrian(self, step: int, s: Optional[float] = None) -> None:
        paths = self.net.pedestrian_paths
        crossing = [p for p in paths if p[1] >= 0]
        walking = [p for p in paths if p[1] < 0]
        pool = crossing if (crossing and self.rng.random() < self.config.crossing_probability) or not walking else walking
        path, cw, s0, s1 = pool[int(self.rng.integers(len(pool)))]
        slot = self._free_slot()
        if slot < 0:
            return
        rng = self.rng
        cum = polyline_length(path)
        if s is None:
            start = 0.0
        elif cw >= 0 and rng.random() < 0.6:
            start = max(0.0, s0 - rng.uniform(0.0, 15.0))  # many start close to the kerb, so crossings happen
        else:
            start = rng.uniform(0.0, cum[-1] * 0.8)
        self._member_cache = None
        (l_lo, l_hi), (w_lo, w_hi), _, (a_lo, a_hi), jam = _CLASS_PARAMS[WALKER]
        self.tracks.append(_Track(WALKER, path, 0.0, rng.uniform(l_lo, l_hi), rng.uniform(w_lo, w_hi), slot, step))
        self.active[slot], self.on_lanes[slot], self.is_ego[slot] = True, False, False
        self.edge_rider[slot] = False
        self.track[slot] = len(self.tracks) - 1
        v0 = rng.uniform(*self.config.pedestrian_speed_mps)
        self.v0[slot] = self.v0_base[slot] = v0
        self.s[slot], self.v[slot] = start, v0
        self.length[slot] = self.tracks[-1].length
        self.a_max[slot] = rng.uniform(a_lo, a_hi)
        self.path_end[slot] = cum[-1]
        self.route_lane[slot] = -1
        self.route_start[slot] = np.inf
        self.cross_cw[slot] = -1
        self.walk_cw[slot], self.walk_s0[slot], self.walk_s1[slot] = cw, s0, s1
        self.waited[slot], self.patience[slot] = 0.0, rng.uniform(2.0, 8.0)

    def _spawn_ego(self, step: int) -> None:
        net, rng = self.net, self.rng
        # Prefer entries whose route meets a junction, so the AV drives through it.
        entries = net.entry_vehicle
        lane = entries[int(rng.integers(len(entries)))]
        route = self._route_from(lane, max(self.config.turn_probability, 0.5))
        starts = np.concatenate([[0.0], np.cumsum(net.lengths[route])[:-1]])
        v0 = rng.uniform(8.0, 13.0)
        connectors = [r for r, k in enumerate(route) if net.is_connector[k]]
        if connectors:
            # Reach the junction 2-7 s into the recording, typically around the AV2 "present" step.
            s = starts[connectors[0]] - v0 * (self.config.warmup_s + rng.uniform(2.0, 7.0))
        else:
            s = rng.uniform(0.0, 30.0)
        slot = self._spawn_lane_agent(CAR, route, max(0.0, s), step, ego=True)
        self.v0[slot] = self.v0_base[slot] = v0
        self.ego_track = self.tracks[-1]
        self.ego_slot = slot

    def populate(self) -> None:
        """Fill the map at t=0: vehicles spread along the non-junction vehicle lanes, pedestrians on sidewalks."""
        cfg, rng, net = self.config, self.rng, self.net
        if cfg.with_ego:
            self._spawn_ego(0)
        ego_slot = int(np.flatnonzero(self.is_ego)[0]) if cfg.with_ego else -1
        for k in range(len(net.lane_ids)):
            if net.is_connector[k] or net.kinds[k] != LaneKind.VEHICLE:
                continue
            s = rng.exponential(cfg.vehicle_spacing_m) * 0.5
            while s < net.lengths[k] - 2.0:
                clear = True
                if ego_slot >= 0 and self.route_lane[ego_slot, 0] == k and abs(self.s[ego_slot] - s) < 15.0:
                    clear = False  # keep the AV's start free
                if clear:
                    self._spawn_vehicle(k, s, 0)
                s += 12.0 + rng.exponential(max(cfg.vehicle_spacing_m - 12.0, 1.0))
        sidewalk_m = sum(polyline_length(w)[-1] for w in net.network.sidewalks)
        for _ in range(rng.poisson(cfg.pedestrians_per_100m * sidewalk_m / 100.0)):
            self._spawn_pedestrian(0, s=0.0)
        for _ in range(rng.poisson(cfg.initial_cyclists)):
            self._spawn_cyclist(0, s=0.0)

    def add_static_objects(self) -> None:
        """Parked cars and construction objects just beyond the right boundary of outer lanes, off the junction."""
        cfg, rng, net = self.config, self.rng, self.net
        candidates = [k for k in range(len(net.lane_ids)) if not net.is_connector[k] and not net.has_right_neighbor[k]]
        for _ in range(int(rng.integers(cfg.num_static[0], cfg.num_static[1] + 1)) if candidates else 0):
            k = candidates[int(rng.integers(len(candidates)))]
            line = net.centerlines[k]
            i = int(rng.integers(len(line)))
            normal = polyline_normals(line)[i]
            tangent = np.array([normal[1], -normal[0]])
            kind = rng.choice(["static", "static", "construction", "riderless_bicycle"])
            size = {"static": (4.5, 1.9), "construction": (0.5, 0.5), "riderless_bicycle": (1.8, 0.6)}[kind]
            offset = 0.5 * net.widths[k] + 0.3 + size[1] / 2 + (1.5 if kind == "riderless_bicycle" else 0.0)
            track = _Track(STATIC, line, 0.0, size[0], size[1], position=line[i] - offset * normal)
            track.heading = float(math.atan2(tangent[1], tangent[0]) + (math.pi if rng.random() < 0.1 else 0.0))
            track.object_type = str(kind)
            self.tracks.append(track)

    def spawn_arrivals(self, step: int) -> None:
        cfg, rng, net, dt = self.config, self.rng, self.net, self.dt
        entries = net.entry_vehicle
        draws = rng.random(len(entries) + 2)  # one draw per entry lane, one for pedestrians, one for cyclists
        fires = draws[:-2] < cfg.vehicle_rate_per_lane * dt
        for lane in np.asarray(entries)[fires]:
            # Only enter when the lane start is clear, at a speed that lets the newcomer stop behind what is there.
            on_lane = self.active & self.on_lanes & (self.route_lane[:, 0] == lane) & (self.s < net.lengths[lane])
            free = float(self.s[on_lane].min() - 0.5 * self.length[on_lane].max()) if on_lane.any() else 100.0
            if free < 12.0:
                continue
            slot = self._spawn_vehicle(int(lane), 0.0, step)
            if slot >= 0:
                self.v[slot] = min(self.v[slot], math.sqrt(2 * 2.0 * max(free - 10.0, 0.0)))
        if draws[-2] < cfg.pedestrian_rate * dt:
            self._spawn_pedestrian(step)
        if draws[-1] < cfg.cyclist_rate * dt:
            self._spawn_cyclist(step)

    # ---- one step ---------------------------------------------------------------------------------------------

    @staticmethod
    def _nearest_ahead(key, query, w_lane, w_start, s, v_c, half, lane_c, rows, subset=None):
        """Gap to and speed of the nearest candidate ahead along each agent's route window.

        Candidates (``key``, ``v_c``, ``lane_c``: all agents or the ``subset`` rows) sorted by (lane, position in
        lane) turn "first candidate on lane q beyond x" into one searchsorted per window lane.
        """
        if len(key) == 0:
            return np.full(len(rows), np.inf), np.zeros(len(rows))
        order = np.argsort(key)
        pos = np.minimum(np.searchsorted(key[order], query), len(key) - 1)
        cand = order[pos]  # index into the candidates
        agent = cand if subset is None else subset[cand]  # index into all agents
        found = (lane_c[cand] == w_lane) & (w_lane >= 0) & (agent != rows[:, None])
        s_in_lane_c = key[cand] - lane_c[cand] * _LANE_KEY
        gaps = np.where(found, w_start + s_in_lane_c - (s + half)[:, None] - half[agent], np.inf)
        best = gaps.argmin(axis=1)
        return gaps[rows, best], v_c[cand[rows, best]]

    def _members(self) -> "_Members":
        """Per-agent constants of the active agents, gathered once per change of membership (spawn or exit)."""
        if self._member_cache is None:
            self._member_cache = _Members(self)
        return self._member_cache

    def step(self, step: int) -> None:
        dt, cfg, rng, net = self.dt, self.config, self.rng, self.net
        g = self._members()
        idx, walkers = g.idx, g.walkers
        crosswalk_busy = np.zeros(len(net.network.crosswalks) + 1, dtype=bool)  # last entry: "no crosswalk"

        # Pedestrians on (or stepping onto) a crosswalk make it busy for vehicles.
        near_kerb = False
        if len(walkers):
            ws = self.s[walkers]
            to_kerb = g.walk_s0 - 0.6 - ws
            on_cw = (to_kerb < 0) & (ws < g.walk_s1)
            crosswalk_busy[g.walk_cw[on_cw]] = True
            near_kerb = bool(np.any((to_kerb >= 0) & (to_kerb < 4.0)))

        crosswalk_threat = np.zeros(len(crosswalk_busy), dtype=bool)
        crosswalk_waiting = np.zeros(len(crosswalk_busy), dtype=bool)
        if len(idx):
            n, rows, half = len(idx), g.rows, g.half
            s, v = self.s[idx], self.v[idx]
            starts_all = g.starts
            cur = self.cur[idx]
            # The current and the next few route lanes of every agent, gathered once and reused below.
            window = cur[:, None] + np.arange(_ROUTE_WINDOW)[None, :]
            w_lane = g.route_lane[rows[:, None], window]
            w_start = starts_all[rows[:, None], window]
            lane_now = w_lane[:, 0]
            s_in_lane = s - w_start[:, 0]

            # Leader: the nearest agent ahead on my current lane or, failing that, on one of my next route lanes.
            # Agents sorted by (lane, position in lane) turn "first agent on lane q beyond x" into one searchsorted.
            key = lane_now * _LANE_KEY + s_in_lane
            query = w_lane * _LANE_KEY + np.where(g.first_window, s_in_lane[:, None] + 1e-6, -1.0)
            leader_gap, leader_v = self._nearest_ahead(key, query, w_lane, w_start, s, v, half, lane_now, rows)
            if g.edge_riders.any():
                # Cars and buses overtake cyclists riding at the lane edge: search again without those cyclists.
                keep = np.flatnonzero(~g.edge_riders)
                gap_k, v_k = self._nearest_ahead(key[keep], query, w_lane, w_start, s, v[keep], half, lane_now[keep], rows, keep)
                passes = ~g.edge_riders
                leader_gap = np.where(passes, gap_k, leader_gap)
                leader_v = np.where(passes, v_k, leader_v)

            # Crosswalks: stop before a busy one (unless already on it).
            cross_cw = g.cross_cw
            any_crossing = g.any_crossing
            crosswalk_gap = np.full(n, np.inf)
            if any_crossing:
                enter_gap = g.cross_enter - (s + half)[:, None]
                busy = crosswalk_busy[cross_cw] & (enter_gap > -0.5) & (enter_gap < 40.0)
                crosswalk_gap = np.where(busy, np.maximum(enter_gap - 1.0, 0.0), np.inf).min(axis=1)

            # Junction priority: first come, first served by arrival time; agents inside or too close to stop go on.
            first_conn = g.next_connector[rows, cur]
            has_conn = first_conn < self.route_slots
            dist_entry = g.junction_stop[rows, first_conn] - s - half  # inf when there is no connector ahead
            inside = first_conn == cur
            dist_entry = np.where(inside, 0.0, dist_entry)
            committed = inside | (dist_entry < v * v * (1 / 8.0) + 0.5)
            eta = np.where(committed, 0.0, dist_entry / np.maximum(v, 1.0))
            part = np.flatnonzero(has_conn & (eta < 6.0))
            stop_gap = crosswalk_gap.copy()
            yielding = np.zeros(n, dtype=bool)
            if len(part) > 1:
                conn_lane = g.route_lane[part, first_conn[part]]
                conflict = net.conflict[conn_lane[:, None], conn_lane[None, :]]
                e = eta[part]
                # Whoever cannot go anyway (a busy crosswalk first, or a stopped queue just past the junction) claims
                # no priority; otherwise one waiting car would hold up the whole junction.
                pd_gap, pd_entry = leader_gap[part], dist_entry[part]
                blocked = (crosswalk_gap[part] < pd_entry + 0.5) | ((pd_gap < pd_entry + 8.0) & (leader_v[part] < 1.0))
                claims = committed[part] | ~blocked
                earlier = (e[None, :] < e[:, None]) | ((e[None, :] == e[:, None]) & (part[None, :] < part[:, None]))
                # An agent already on its connector blocks only until its rear has left the shared area.
                not_clear = (s_in_lane[part] - half[part])[None, :] < net.clear_at[conn_lane[:, None], conn_lane[None, :]]
                yields = np.zeros(len(part), dtype=bool)
                # Two passes: an agent that itself has to wait claims nothing, so a car whose path crosses only the
                # waiting one may go (otherwise waits chain across the whole junction).
                for _ in range(2):
                    ahead_in_order = committed[part][None, :] | ((claims & ~yields)[None, :] & earlier)
                    blocks = conflict & np.where(inside[part][None, :], not_clear, ahead_in_order)
                    yields = ~committed[part] & np.any(blocks, axis=1)
                yielding[part] = yields
                stop_gap[yielding] = np.minimum(stop_gap[yielding], np.maximum(dist_entry[yielding] - 1.0, 0.0))

            if any_crossing and near_kerb:
                # Tell pedestrians which crosswalks are unsafe: moving vehicles about to pass (always respected), and
                # vehicles waiting at the line (respected for a few seconds of patience: a car waiting for both the
                # junction and the crosswalk would otherwise never find both free, and pedestrians must not starve
                # either). Cars queued on the crosswalk are walked around. Vehicles only ever wait for pedestrians
                # already crossing, who always finish, so nothing deadlocks.
                threat = (cross_cw >= 0) & (enter_gap < (2.5 * v + 3.0)[:, None]) & (g.cross_exit > (s - half)[:, None])
                moving_threat = threat & (v[:, None] > 0.5)
                waiting = threat & ~moving_threat & (enter_gap > -0.5) & (enter_gap < 3.0)
                crosswalk_threat[cross_cw[moving_threat]] = True
                crosswalk_waiting[cross_cw[waiting]] = True
            if g.ego_row >= 0:
                row = g.ego_row
                stop_gap[row] = min(stop_gap[row], self.path_end[self.ego_slot] - 2.0 - s[row] - half[row])

            # Curves ahead: the speed that still allows braking to each lane's curve limit at comfortable decel.
            ahead = np.maximum(w_start - s[:, None], 0.0)
            allowed = np.sqrt((g.route_limit[rows[:, None], window] + (2 * _COMFORT_DECEL) * ahead).min(axis=1))
            v0 = np.minimum(self.v0[idx], allowed)

            a_max, headway, jam = g.a_max, g.headway, g.jam_gap
            # One IDM evaluation against whichever obstacle is more restrictive: the leader or a stopped virtual one.
            acc = np.minimum(
                _idm(v, v0, leader_gap, leader_v, a_max, headway, jam),
                _idm(v, v0, stop_gap, 0.0, a_max, headway, jam * 0.25),
            )
            acc = np.clip(acc, -_MAX_DECEL, a_max)
            v_new = np.maximum(v + acc * dt, 0.0)
            s_new = s + 0.5 * (v + v_new) * dt
            self.s[idx] = s_new
            self.v[idx] = v_new
            # Lanes are >= 10 m and agents move < 2 m per step, so at most one lane boundary is crossed per step.
            self.cur[idx] = cur + (s_new >= starts_all[rows, cur + 1])

        if len(walkers):
            ws, wv = self.s[walkers], self.v[walkers]
            cw = g.walk_cw
            kerb = g.walk_s0 - 0.6
            # Wait at the kerb while a vehicle is about to pass; once on the crosswalk, keep going.
            at_kerb = (cw >= 0) & (ws <= kerb) & (ws > kerb - 4.0)
            cw_safe = np.where(cw >= 0, cw, -1)
            patient = self.waited[walkers] < self.patience[walkers]
            hold = at_kerb & (crosswalk_threat[cw_safe] | (crosswalk_waiting[cw_safe] & patient))
            self.waited[walkers] += np.where(hold, dt, 0.0)
            target = np.where(hold, 0.0, self.v0[walkers])
            wv_new = wv + np.clip(target - wv, -1.5 * dt, g.walker_a_max * dt)
            ws_new = ws + wv_new * dt
            ws_new = np.where(hold, np.minimum(ws_new, kerb), ws_new)
            wv_new = np.where(hold & (ws_new >= kerb), 0.0, wv_new)
            self.s[walkers], self.v[walkers] = ws_new, wv_new

        # Occasional changes of desired speed (a driver easing off or speeding up; a walker slowing down).
        moving = np.flatnonzero(self.active & ~self.is_ego)
        changes = rng.binomial(len(moving), dt / cfg.speed_change_interval_s) if len(moving) else 0
        if changes:
            change = rng.choice(moving, size=changes, replace=False)
            self.v0[change] = self.v0_base[change] * rng.uniform(0.55, 1.15, changes)

        # Leave at the end of the path (the AV stops there instead).
        gone = np.flatnonzero(self.active & ~self.is_ego & (self.s >= self.path_end))
        for slot in gone:
            self.tracks[self.track[slot]].end_step = step + 1
        if len(gone):
            self.active[gone] = False
            self._member_cache = None


class _Members:
    """Compressed copies of the constant per-agent arrays for the agents active now (rows follow ``idx``)."""

    def __init__(self, sim: "_Simulator"):
        idx = np.flatnonzero(sim.active & sim.on_lanes)
        self.idx, self.rows = idx, np.arange(len(idx))
        self.walkers = np.flatnonzero(sim.active & ~sim.on_lanes)
        self.half = 0.5 * sim.length[idx]
        self.starts = sim.route_start[idx]
        self.route_lane = sim.route_lane[idx]
        self.route_limit = sim.route_limit[idx]
        self.next_connector = sim.next_connector[idx]
        self.junction_stop = sim.junction_stop[idx]
        self.cross_cw = sim.cross_cw[idx]
        self.cross_enter = sim.cross_enter[idx]
        self.cross_exit = sim.cross_exit[idx]
        self.any_crossing = bool(np.any(self.cross_cw >= 0))
        self.a_max, self.headway, self.jam_gap = sim.a_max[idx], sim.headway[idx], sim.jam_gap[idx]
        self.ego_row = int(np.searchsorted(idx, sim.ego_slot)) if sim.ego_slot >= 0 else -1
        w = self.walkers
        self.walk_cw, self.walk_s0, self.walk_s1 = sim.walk_cw[w], sim.walk_s0[w], sim.walk_s1[w]
        self.walker_a_max = sim.a_max[w]
        self.edge_riders = sim.edge_rider[idx]
        self.first_window = np.arange(_ROUTE_WINDOW) == 0


def _idm(v, v0, gap, v_lead, a_max, headway, jam_gap):
    """Intelligent Driver Model acceleration; ``gap`` may be inf (free road)."""
    desired_gap = jam_gap + np.maximum(v * headway + v * (v - v_lead) / (2 * np.sqrt(a_max * _COMFORT_DECEL)), 0.0)
    free = 1.0 - (v / np.maximum(v0, 0.1)) ** 4
    interaction = (desired_gap / np.maximum(gap, 0.1)) ** 2
    return a_max * (free - interaction)


# --------------------------------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------------------------------


def simulate(
    network: RoadNetwork,
    rng: np.random.Generator,
    *,
    duration_s: float,
    rate_hz: float = 10.0,
    config: Optional[TrafficConfig] = None,
) -> Simulation:
    """Simulate traffic on ``network`` and record every agent at ``rate_hz``.

    Parameters
    ----------
    network : RoadNetwork
    rng : numpy.random.Generator
        The only source of randomness: the same seed gives the same result.
    duration_s : float
        Recorded time; ``round(duration_s * rate_hz)`` steps.
    rate_hz : float
        Simulation and recording rate.
    config : TrafficConfig, optional

    Returns
    -------
    Simulation
        With observation noise unless ``config.observation_noise`` is False.
    """
    config = config or TrafficConfig()
    dt = 1.0 / rate_hz
    num_steps = int(round(duration_s * rate_hz))
    # The warm-up only has to settle gaps and queues, so it runs at a coarser step (IDM is stable at 0.2 s).
    warmup_dt = max(dt, 0.2)
    warmup = int(round(config.warmup_s / warmup_dt))
    sim = _Simulator(network, rng, config, warmup_dt)
    sim.populate()
    sim.add_static_objects()

    total = warmup + num_steps
    s_log = np.zeros((num_steps, sim.capacity))
    v_log = np.zeros((num_steps, sim.capacity))
    for step in range(total):
        record = step - warmup
        if record == 0:
            sim.dt = dt
        if record >= 0:
            s_log[record] = sim.s
            v_log[record] = sim.v
        sim.step(record)
        sim.spawn_arrivals(record + 1)
    for track in sim.tracks:
        if track.end_step == -1:
            track.end_step = num_steps
    result = _assemble(sim, s_log, v_log, num_steps, rate_hz, rng)
    if config.observation_noise:
        result = apply_observation_noise(result, rng, config)
    if config.with_ego and config.sensor_range_m is not None and result.ego_index is not None:
        ego_xy = result.positions[result.ego_index]
        far = np.linalg.norm(result.positions - ego_xy[None], axis=2) > config.sensor_range_m
        result.valid &= ~far
        result.positions[~result.valid] = 0.0
        result.velocities[~result.valid] = 0.0
        result.headings[~result.valid] = 0.0
    return result


def _assemble(sim: _Simulator, s_log, v_log, num_steps: int, rate_hz: float, rng: np.random.Generator) -> Simulation:
    """Turn logged arc lengths into positions, headings and velocities per track (steps before warm-up dropped)."""
    tracks = [t for t in sim.tracks if t.end_step > max(t.start_step, 0)]
    n = len(tracks)
    positions = np.zeros((n, num_steps, 2), dtype=np.float32)
    headings = np.zeros((n, num_steps), dtype=np.float32)
    velocities = np.zeros((n, num_steps, 2), dtype=np.float32)
    valid = np.zeros((n, num_steps), dtype=bool)
    t_all = np.arange(num_steps) / rate_hz
    wander = sim.config.lateral_wander_m
    ego_index = None
    types = []
    for row, track in enumerate(tracks):
        a, b = max(track.start_step, 0), track.end_step
        valid[row, a:b] = True
        if track.agent_class == STATIC:
            positions[row, a:b] = track.position
            headings[row, a:b] = track.heading
            types.append(track.object_type)
            continue
        types.append(_OBJECT_TYPE[track.agent_class])
        if track is sim.ego_track:
            ego_index = row
        s, v = s_log[a:b, track.slot], v_log[a:b, track.slot]
        cum = polyline_length(track.path)
        d = np.gradient(track.path, axis=0)
        angle = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        theta = np.interp(s, cum, angle)
        tangent = np.stack([np.cos(theta), np.sin(theta)], axis=1)
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
        # Slow weaving inside the lane, a few tenths of a metre over several seconds.
        amplitude = rng.uniform(0.0, wander) * (2.0 if track.agent_class == WALKER else 1.0)
        lateral = track.lateral + amplitude * np.sin(2 * np.pi * t_all[a:b] / rng.uniform(4.0, 10.0) + rng.uniform(0, 6.3))
        xy = np.stack([np.interp(s, cum, track.path[:, 0]), np.interp(s, cum, track.path[:, 1])], axis=1)
        positions[row, a:b] = xy + lateral[:, None] * normal
        headings[row, a:b] = _wrap(theta)
        velocities[row, a:b] = v[:, None] * tangent
    ids = [str(x) for x in (int(rng.integers(10_000, 200_000)) + np.arange(n) * 1 + np.cumsum(rng.integers(0, 40, n)))]
    if ego_index is not None:
        ids[ego_index] = "AV"
    return Simulation(
        track_ids=ids,
        object_types=types,
        positions=positions,
        headings=headings,
        velocities=velocities,
        valid=valid,
        ego_index=ego_index,
        length=np.array([t.length for t in tracks], dtype=np.float32),
        width=np.array([t.width for t in tracks], dtype=np.float32),
        rate_hz=rate_hz,
        network=sim.net.network,
    )


def _wrap(angle):
    return (angle + np.pi) % (2 * np.pi) - np.pi


def _ar1_noise(rng: np.random.Generator, shape: tuple, sigma: np.ndarray, rho: float) -> np.ndarray:
    """Zero-mean noise correlated over axis 1 (time): ``x_t = rho x_{t-1} + sqrt(1 - rho^2) e_t``, scaled per row.

    float32 throughout: a 600 s, 25 Hz run has ~500 tracks x 15,000 steps.
    """
    out = rng.standard_normal(shape, dtype=np.float32)
    gain = np.float32(math.sqrt(1 - rho**2))
    rho32 = np.float32(rho)
    for t in range(1, shape[1]):
        out[:, t] = rho32 * out[:, t - 1] + gain * out[:, t]
    out *= np.asarray(sigma, dtype=np.float32).reshape((-1,) + (1,) * (len(shape) - 1))
    return out


def apply_observation_noise(sim: Simulation, rng: np.random.Generator, config: TrafficConfig) -> Simulation:
    """Tracker-like noise: time-correlated position jitter, heading noise and velocity noise on observed steps.

    The jitter scales with the object (a bus' box centre wobbles more than a pedestrian's), between 0.5 and 2 times
    ``config.position_noise_m``.
    """
    n, steps = sim.valid.shape
    if n == 0:
        return sim
    rho = math.exp(-1.0 / (sim.rate_hz * config.noise_correlation_s))
    size_scale = np.clip(sim.length / 4.5, 0.5, 2.0)
    walker = np.array([t == "pedestrian" for t in sim.object_types])
    pos_sigma = config.position_noise_m * size_scale
    head_sigma = np.where(walker, config.pedestrian_heading_noise_rad, config.heading_noise_rad)
    vel_sigma = np.full(n, config.velocity_noise_mps)
    positions = sim.positions + _ar1_noise(rng, (n, steps, 2), pos_sigma, rho)
    headings = _wrap(sim.headings + _ar1_noise(rng, (n, steps), head_sigma, rho)).astype(np.float32)
    velocities = sim.velocities + _ar1_noise(rng, (n, steps, 2), vel_sigma, rho)
    static = np.array([t in ("static", "construction", "riderless_bicycle", "background") for t in sim.object_types])
    velocities[static] = sim.velocities[static] + 0.3 * (velocities[static] - sim.velocities[static])
    invalid = ~sim.valid
    positions[invalid], headings[invalid], velocities[invalid] = 0.0, 0.0, 0.0
    return replace(sim, positions=positions, headings=headings, velocities=velocities)
