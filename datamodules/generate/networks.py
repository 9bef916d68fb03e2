"""The scenario library: road networks written as plain SUMO node and edge files and built by ``netconvert``.

Every kind is drawn from a seed, which jitters its geometry (arm angles, lengths, curvature, lane counts): the same
``(kind, seed)`` always gives the same network. Junction centres sit at the origin of SUMO's frame
(``--offset.disable-normalization``), so writers can place them where their dataset's frame wants them.

A :class:`NetworkSpec` also says where traffic enters and leaves (``sources``/``sinks``), and where pedestrians walk,
which is what :mod:`datamodules.generate.demand` needs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from datamodules.generate import sumo_engine

URBAN_SPEED = 13.89  # 50 km/h
SIDEWALK_WIDTH_M = 2.5
LANE_WIDTH_M = 3.3


class NetworkKind(str, Enum):
    FOUR_WAY_SIGNALISED = "4way_signalised"
    FOUR_WAY_UNSIGNALISED = "4way_unsignalised"
    T_SIGNALISED = "T_signalised"
    T_UNSIGNALISED = "T_unsignalised"
    ARTERIAL = "curved_arterial"
    ROUNDABOUT = "roundabout"
    HIGHWAY_RAMPS = "highway_exit_entry"
    MERGE = "merge"
    STRAIGHT_HIGHWAY = "straight_highway"


#: Kinds with sidewalks and crossings (pedestrians and cyclists are generated there only).
URBAN_KINDS = (
    NetworkKind.FOUR_WAY_SIGNALISED,
    NetworkKind.FOUR_WAY_UNSIGNALISED,
    NetworkKind.T_SIGNALISED,
    NetworkKind.T_UNSIGNALISED,
    NetworkKind.ARTERIAL,
    NetworkKind.ROUNDABOUT,
)


@dataclass
class NetworkSpec:
    """Plain-XML content of one network plus where its traffic starts and ends.

    ``nodes``: ``(id, x, y, type)``; ``edges``: attribute dicts of ``<edge>`` (``shape`` as an (N, 2) array).
    """

    kind: NetworkKind
    nodes: list[tuple[str, float, float, str]] = field(default_factory=list)
    edges: list[dict] = field(default_factory=list)
    sources: list[str] = field(default_factory=list)
    sinks: list[str] = field(default_factory=list)
    urban: bool = True
    options: list[str] = field(default_factory=list)
    #: Explicit (source, sink) routes where not every sink is reachable from every source.
    pairs: list[tuple[str, str]] = field(default_factory=list)

    def routes(self) -> list[tuple[str, str]]:
        """The (source, sink) pairs that get traffic: ``pairs``, or every pair but a U-turn."""
        if self.pairs:
            return list(self.pairs)
        reverse = {e["id"]: f"{e['end']}_{e['start']}" for e in self.edges}
        return [(a, b) for a in self.sources for b in self.sinks if b != reverse.get(a)]

    def add_node(self, node_id: str, xy, node_type: str = "priority") -> None:
        self.nodes.append((node_id, float(xy[0]), float(xy[1]), node_type))

    def add_edge(self, edge_id: str, start: str, end: str, lanes: int, speed: float, shape=None, **extra) -> None:
        self.edges.append(dict(id=edge_id, start=start, end=end, lanes=lanes, speed=speed, shape=shape, **extra))


def _arc(a: np.ndarray, b: np.ndarray, bend_m: float, num: int = 9) -> np.ndarray:
    """Points from ``a`` to ``b`` bowed sideways by ``bend_m`` in the middle (a quadratic Bezier)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    normal = np.array([-d[1], d[0]]) / max(np.linalg.norm(d), 1e-9)
    control = (a + b) / 2 + 2 * bend_m * normal
    t = np.linspace(0.0, 1.0, num)[:, None]
    return (1 - t) ** 2 * a + 2 * (1 - t) * t * control + t**2 * b


def _two_way(spec: NetworkSpec, a: str, b: str, shape: np.ndarray, lanes_ab: int, lanes_ba: int, speed: float,
             *, source_at_a: bool = False, source_at_b: bool = False) -> None:  # fmt: skip
    """Edges ``a_b`` and ``b_a`` along ``shape`` (from a to b); fringe ends become sources and sinks."""
    walk = {"sidewalkWidth": SIDEWALK_WIDTH_M} if spec.urban else {}
    spec.add_edge(f"{a}_{b}", a, b, lanes_ab, speed, shape, **walk)
    spec.add_edge(f"{b}_{a}", b, a, lanes_ba, speed, shape[::-1], **walk)
    if source_at_a:
        spec.sources.append(f"{a}_{b}")
        spec.sinks.append(f"{b}_{a}")
    if source_at_b:
        spec.sources.append(f"{b}_{a}")
        spec.sinks.append(f"{a}_{b}")


def _junction(kind: NetworkKind, rng: np.random.Generator, num_arms: int, signalised: bool) -> NetworkSpec:
    spec = NetworkSpec(kind)
    spec.add_node("c", (0.0, 0.0), "traffic_light" if signalised else "priority")
    base = rng.uniform(0, 2 * math.pi)
    # A T junction: a through road (arms 0 and 1, opposite) and a side road (arm 2).
    offsets = [0.0, math.pi / 2, math.pi, 3 * math.pi / 2] if num_arms == 4 else [0.0, math.pi, math.pi / 2]
    main_lanes = int(rng.integers(1, 3))
    for k, offset in enumerate(offsets):
        angle = base + offset + rng.normal(0.0, 0.12)
        length = rng.uniform(120.0, 170.0)
        end = length * np.array([math.cos(angle), math.sin(angle)])
        arm = f"a{k}"
        # The side arms are the minor road of an unsignalised junction: fewer lanes, lower priority.
        major = k in (0, 2) if num_arms == 4 else k in (0, 1)
        lanes = main_lanes if major else max(1, main_lanes - int(rng.integers(0, 2)))
        spec.add_node(arm, end)
        shape = _arc(np.zeros(2), end, rng.normal(0.0, 6.0))
        _two_way(spec, "c", arm, shape, lanes, lanes, URBAN_SPEED, source_at_b=True)
        if not major:
            for edge in spec.edges[-2:]:
                edge["priority"] = 1
    return spec


def _arterial(rng: np.random.Generator) -> NetworkSpec:
    """A curved two-by-two-lane road through two signalised junctions with side streets."""
    spec = NetworkSpec(NetworkKind.ARTERIAL)
    radius = rng.uniform(250.0, 500.0) * rng.choice([-1, 1])
    heading = rng.uniform(0, 2 * math.pi)
    # Points along a circular arc: start, junction 1, junction 2, end (junction 1 at the origin).
    spacing = [0.0, rng.uniform(130, 170), rng.uniform(130, 180), rng.uniform(120, 160)]
    arc_positions = np.cumsum(spacing) - spacing[1]
    centre = np.array([-math.sin(heading), math.cos(heading)]) * radius

    def on_arc(s: np.ndarray) -> np.ndarray:
        phi = np.asarray(s) / radius
        start = -centre
        c, si = np.cos(phi), np.sin(phi)
        return centre + np.stack([c * start[0] - si * start[1], si * start[0] + c * start[1]], axis=-1)

    names = ["w", "j1", "j2", "e"]
    for name, s in zip(names, arc_positions):
        spec.add_node(name, on_arc(s), "traffic_light" if name.startswith("j") else "priority")
    lanes = int(rng.integers(2, 4))
    for k in range(3):
        s = np.linspace(arc_positions[k], arc_positions[k + 1], 12)
        _two_way(spec, names[k], names[k + 1], on_arc(s), lanes, lanes, URBAN_SPEED,
                 source_at_a=k == 0, source_at_b=k == 2)  # fmt: skip
    for j, s in (("j1", arc_positions[1]), ("j2", arc_positions[2])):
        position = on_arc(s)
        tangent = on_arc(s + 1.0) - position
        normal = np.array([-tangent[1], tangent[0]]) / np.linalg.norm(tangent)
        for side, sign in (("n", 1.0), ("s", -1.0)):
            end = position + sign * normal * rng.uniform(90, 130)
            spec.add_node(f"{j}{side}", end)
            shape = _arc(position, end, rng.normal(0, 4.0))
            _two_way(spec, j, f"{j}{side}", shape, 1, 1, URBAN_SPEED, source_at_b=True)
    return spec


def _roundabout(rng: np.random.Generator) -> NetworkSpec:
    spec = NetworkSpec(NetworkKind.ROUNDABOUT)
    radius = rng.uniform(16.0, 26.0)
    num_arms = int(rng.choice([3, 4, 4]))
    base = rng.uniform(0, 2 * math.pi)
    angles = sorted(base + 2 * math.pi * k / num_arms + rng.normal(0, 0.15) for k in range(num_arms))
    for k, angle in enumerate(angles):
        spec.add_node(f"r{k}", radius * np.array([math.cos(angle), math.sin(angle)]))
    ring_lanes = int(rng.integers(1, 3))
    for k, angle in enumerate(angles):
        nxt = angles[(k + 1) % num_arms] + (2 * math.pi if k == num_arms - 1 else 0.0)
        phi = np.linspace(angle, nxt, 10)
        shape = radius * np.stack([np.cos(phi), np.sin(phi)], axis=1)
        # Counter-clockwise: right-hand traffic.
        spec.add_edge(f"r{k}_r{(k + 1) % num_arms}", f"r{k}", f"r{(k + 1) % num_arms}", ring_lanes, 8.0, shape,
                      sidewalkWidth=SIDEWALK_WIDTH_M)  # fmt: skip
        end = (radius + rng.uniform(110, 160)) * np.array([math.cos(angle), math.sin(angle)])
        spec.add_node(f"a{k}", end)
        start = radius * np.array([math.cos(angle), math.sin(angle)])
        _two_way(spec, f"r{k}", f"a{k}", _arc(start, end, rng.normal(0, 5.0)), 1, 1, URBAN_SPEED, source_at_b=True)
    spec.options += ["--roundabouts.guess", "true"]
    return spec


def _random_axes(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A random unit direction and its left normal."""
    heading = rng.uniform(0, 2 * math.pi)
    u = np.array([math.cos(heading), math.sin(heading)])
    return u, np.array([-u[1], u[0]])


def _highway(rng: np.random.Generator) -> NetworkSpec:
    """A two- or three-lane carriageway with an exit ramp, then an entry ramp (``--ramps.guess`` adds the extra lanes)."""
    spec = NetworkSpec(NetworkKind.HIGHWAY_RAMPS, urban=False)
    u, n = _random_axes(rng)
    lengths = [rng.uniform(350, 450), rng.uniform(250, 350), rng.uniform(300, 400)]
    s = np.concatenate([[0.0], np.cumsum(lengths)]) - lengths[0]
    names = ["h0", "h1", "h2", "h3"]
    bend = rng.normal(0.0, 10.0)
    for name, position in zip(names, s):
        spec.add_node(name, u * position + n * bend * (position / 600.0) ** 2)
    lanes = int(rng.integers(2, 4))
    speed = rng.uniform(27.0, 33.0)
    nodes = {name: np.array([x, y]) for name, x, y, _ in spec.nodes}
    for k in range(3):
        a, b = names[k], names[k + 1]
        spec.add_edge(f"{a}_{b}", a, b, lanes, speed, _arc(nodes[a], nodes[b], rng.normal(0, 3.0)))
    exit_end = nodes["h1"] + u * 180 - n * rng.uniform(60, 90)
    entry_start = nodes["h2"] - u * 180 - n * rng.uniform(60, 90)
    spec.add_node("x", exit_end)
    spec.add_node("y", entry_start)
    spec.add_edge("h1_x", "h1", "x", 1, 20.0, _arc(nodes["h1"], exit_end, -8.0))
    spec.add_edge("y_h2", "y", "h2", 1, 20.0, _arc(entry_start, nodes["h2"], -8.0))
    spec.sources += ["h0_h1", "y_h2"]
    spec.sinks += ["h2_h3", "h1_x"]
    spec.pairs += [("h0_h1", "h2_h3"), ("h0_h1", "h1_x"), ("y_h2", "h2_h3")]
    spec.options += ["--ramps.guess", "true"]
    return spec


def _merge(rng: np.random.Generator) -> NetworkSpec:
    """Two roads that become one: a two-lane road and a one-lane road join into two lanes (zipper merge)."""
    spec = NetworkSpec(NetworkKind.MERGE, urban=False)
    u, n = _random_axes(rng)
    spec.add_node("m", (0.0, 0.0), "zipper")
    a = -u * rng.uniform(250, 350)
    b = -u * rng.uniform(200, 300) - n * rng.uniform(40, 80)
    e = u * rng.uniform(300, 400)
    speed = rng.uniform(16.0, 25.0)
    for name, xy in (("a", a), ("b", b), ("e", e)):
        spec.add_node(name, xy)
    spec.add_edge("a_m", "a", "m", 2, speed, _arc(a, np.zeros(2), rng.normal(0, 4.0)))
    spec.add_edge("b_m", "b", "m", 1, speed, _arc(b, np.zeros(2), -10.0))
    spec.add_edge("m_e", "m", "e", 2, speed, _arc(np.zeros(2), e, rng.normal(0, 4.0)))
    spec.sources += ["a_m", "b_m"]
    spec.sinks += ["m_e"]
    return spec


#: Length of the straight highway, metres (longer than the ~420 m a highD drone sees, so traffic enters it moving).
STRAIGHT_HIGHWAY_LENGTH_M = 800.0


def _straight_highway(rng: np.random.Generator) -> NetworkSpec:
    """Two separated carriageways along x (eastbound below, westbound above a median), 2 or 3 lanes each.

    Axis-aligned on purpose: highD's frame is the image's, with the road along x. Each carriageway has a node in
    the middle (x = 0), so that, as in every kind, some lanes are junction-internal.
    """
    spec = NetworkSpec(NetworkKind.STRAIGHT_HIGHWAY, urban=False)
    half = STRAIGHT_HIGHWAY_LENGTH_M / 2
    median = rng.uniform(1.0, 2.5)
    lanes = int(rng.integers(2, 4))
    speed = rng.uniform(30.0, 36.0)
    # Edges spread their lanes to their right: eastbound lanes lie below y = -median, westbound above +median.
    for prefix, y, xs in (("e", -median, (-half, 0.0, half)), ("w", median, (half, 0.0, -half))):
        for k, x in enumerate(xs):
            spec.add_node(f"{prefix}{k}", (x, y))
        for k in range(2):
            a, b = f"{prefix}{k}", f"{prefix}{k + 1}"
            spec.add_edge(f"{a}_{b}", a, b, lanes, speed, np.array([[xs[k], y], [xs[k + 1], y]]))
        spec.sources.append(f"{prefix}0_{prefix}1")
        spec.sinks.append(f"{prefix}1_{prefix}2")
        spec.pairs.append((f"{prefix}0_{prefix}1", f"{prefix}1_{prefix}2"))
    return spec


def network_spec(kind: NetworkKind, rng: np.random.Generator) -> NetworkSpec:
    """Draw one network of ``kind``."""
    kind = NetworkKind(kind)
    if kind in (NetworkKind.FOUR_WAY_SIGNALISED, NetworkKind.FOUR_WAY_UNSIGNALISED):
        return _junction(kind, rng, 4, kind == NetworkKind.FOUR_WAY_SIGNALISED)
    if kind in (NetworkKind.T_SIGNALISED, NetworkKind.T_UNSIGNALISED):
        return _junction(kind, rng, 3, kind == NetworkKind.T_SIGNALISED)
    if kind == NetworkKind.ARTERIAL:
        return _arterial(rng)
    if kind == NetworkKind.ROUNDABOUT:
        return _roundabout(rng)
    if kind == NetworkKind.HIGHWAY_RAMPS:
        return _highway(rng)
    if kind == NetworkKind.STRAIGHT_HIGHWAY:
        return _straight_highway(rng)
    return _merge(rng)


def _shape_text(shape: np.ndarray) -> str:
    return " ".join(f"{x:.2f},{y:.2f}" for x, y in np.asarray(shape, float))


def write_plain_xml(spec: NetworkSpec, folder: Path) -> tuple[Path, Path]:
    """``folder/net.nod.xml`` and ``folder/net.edg.xml`` of ``spec``."""
    node_file, edge_file = folder / "net.nod.xml", folder / "net.edg.xml"
    lines = ["<nodes>"]
    for node_id, x, y, node_type in spec.nodes:
        lines.append(f'  <node id={quoteattr(node_id)} x="{x:.2f}" y="{y:.2f}" type="{node_type}"/>')
    node_file.write_text("\n".join(lines + ["</nodes>"]) + "\n")
    lines = ["<edges>"]
    for edge in spec.edges:
        attributes = [
            f"id={quoteattr(edge['id'])}", f'from="{edge["start"]}"', f'to="{edge["end"]}"',
            f'numLanes="{edge["lanes"]}"', f'speed="{edge["speed"]:.2f}"', f'width="{LANE_WIDTH_M}"',
        ]  # fmt: skip
        if edge.get("shape") is not None:
            attributes.append(f'shape="{_shape_text(edge["shape"])}"')
        for key in ("sidewalkWidth", "priority"):
            if key in edge:
                attributes.append(f'{key}="{edge[key]}"')
        if not spec.urban:
            attributes.append('disallow="pedestrian bicycle"')
        lines.append("  <edge " + " ".join(attributes) + "/>")
    edge_file.write_text("\n".join(lines + ["</edges>"]) + "\n")
    return node_file, edge_file


def build_network(spec: NetworkSpec, folder: Path) -> Path:
    """Write ``spec`` as plain XML in ``folder`` and build ``folder/net.net.xml`` with ``netconvert``."""
    node_file, edge_file = write_plain_xml(spec, folder)
    options = ["--offset.disable-normalization", "true", "--no-turnarounds", "true", "--junctions.corner-detail", "5"]
    if spec.urban:
        options += ["--crossings.guess", "true", "--walkingareas", "true"]
    return sumo_engine.netconvert(node_file, edge_file, folder / "net.net.xml", options + spec.options)
