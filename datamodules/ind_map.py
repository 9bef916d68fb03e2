"""Lanelet2 maps (OSM XML) of the levelX datasets and INTERACTION as polylines in a recording's local frame.

A map node at (lat, lon) goes to the tracks' frame by projecting to UTM and subtracting an origin. levelX: zone 32N
minus the recording's (``xUtmOrigin``, ``yUtmOrigin``) (IND_FORMAT.md, LEVELX_FORMAT.md). INTERACTION: zone 31
minus UTM31 of (0, 0) (INTERACTION_FORMAT.md): :func:`interaction_origin`. Two back ends give the same result
(they agree to micrometres):

- ``"lanelet2"``: ``lanelet2.io.load`` with a ``UtmProjector`` whose origin is the inverse-UTM of
  (``xUtmOrigin``, ``yUtmOrigin``), so that its local frame is the recording frame; centerlines are Lanelet2's.
- ``"xml"``: the OSM XML parsed with ``xml.etree`` and projected with ``utm``; centerlines are the mean of the two
  bounds resampled by arc length.

``"auto"`` uses Lanelet2 when it imports, else the XML parser.

Output: each lanelet's centerline (LANE_CENTERLINE), each bound once (LANE_BOUNDARY, deduplicated by way id), and
each crosswalk lanelet as its closed outline (CROSSWALK) instead of a centerline and bounds. Every other lanelet's
outline (left bound, then the right bound reversed) is a drivable-area polygon.
"""

from __future__ import annotations

import functools
import logging
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
import utm

from datamodules.cache import source_fingerprint
from datamodules.errors import DataError
from datamodules.vocabulary import PolylineType

log = logging.getLogger(__name__)

UTM_ZONE = 32
UTM_LETTER = "N"  # only the hemisphere matters for the projection (and INTERACTION's nodes sit at latitude ~0)
#: INTERACTION's maps: UTM zone 31 with the origin at (lat 0, lon 0) (INTERACTION_FORMAT.md, verified).
INTERACTION_UTM_ZONE = 31
#: The eastings a UTM zone's projection covers, as lanelet2 (GeographicLib) allows them: 100-900 km and 100 km of
#: slop. A node past them is off the map's zone, and lanelet2 cannot project it.
UTM_EASTING_RANGE_M = (0.0, 1_000_000.0)
#: How far a map node may lie from the map's projection origin (a levelX recording's UTM origin, the image's corner;
#: INTERACTION's (0, 0)). A drone films a few hundred metres (exiD's highway sites included); 50 km is no node of a
#: site's map, but a typo in its lat/lon (a degree of longitude is 70 km here) or lat and lon swapped.
MAX_NODE_DISTANCE_M = 50_000.0
CROSSWALK_SUBTYPES = ("crosswalk",)
#: Lanelets that are no drivable area (INTERACTION and levelX tag sidewalks and crossings so).
NOT_DRIVABLE_SUBTYPES = ("crosswalk", "walkway", "sidewalk", "stairs")


@dataclass
class LaneletMap:
    """Polylines of one map in one recording frame."""

    polylines: list[np.ndarray] = field(default_factory=list)  # (N_i, 2) float64
    types: list[int] = field(default_factory=list)  # PolylineType
    centerlines: list[np.ndarray] = field(default_factory=list)
    crosswalks: list[np.ndarray] = field(default_factory=list)
    drivable: list[np.ndarray] = field(default_factory=list)  # closed outlines of the drivable lanelets
    path: str = ""

    def center(self) -> np.ndarray:
        """Mean of the lanelet (centerline) points, the intersection centre used for ego selection."""
        pts = np.concatenate(self.centerlines) if self.centerlines else np.concatenate(self.polylines)
        return pts.mean(axis=0)

    def centerline_points(self) -> np.ndarray:
        return np.concatenate(self.centerlines) if self.centerlines else np.zeros((0, 2))


def lanelet2_available() -> bool:
    try:
        import lanelet2  # noqa: F401
        import lanelet2.io  # noqa: F401
        import lanelet2.projection  # noqa: F401
    except Exception:  # ImportError, or a broken binary wheel
        return False
    return True


def resolve_map_backend(backend: str) -> str:
    """The map back end ``backend`` names on this machine: ``"auto"`` is lanelet2 where it imports, else XML.

    The two build other centerlines (Lanelet2's own, or the mean of the resampled bounds: other points, so other
    polyline pieces), so a DataModule records the back end it resolved, not ``"auto"``: a checkpoint then reads its
    maps as in training on a machine that would resolve ``"auto"`` otherwise."""
    if backend == "auto":
        return "lanelet2" if lanelet2_available() else "xml"
    return backend


def local_to_latlon(x: np.ndarray, y: np.ndarray, x_utm_origin: float, y_utm_origin: float, zone: int = UTM_ZONE):
    """Recording-frame metres to (lat, lon) degrees, by inverse UTM (32N) of (x + xUtmOrigin, y + yUtmOrigin)."""
    return utm.to_latlon(
        np.asarray(x, dtype=np.float64) + x_utm_origin,
        np.asarray(y, dtype=np.float64) + y_utm_origin,
        zone,
        northern=True,
        strict=False,
    )


def utm_origin_problem(x_utm_origin: float, y_utm_origin: float, zone: int = UTM_ZONE) -> str | None:
    """Why (``xUtmOrigin``, ``yUtmOrigin``) is no position in UTM zone ``zone`` N (utm's range check), or None."""
    try:
        utm.to_latlon(float(x_utm_origin), float(y_utm_origin), zone, northern=True, strict=True)
    except utm.error.OutOfRangeError as error:
        return str(error)
    return None


def distance_to_map(lmap: LaneletMap, x: np.ndarray, y: np.ndarray) -> float:
    """The gap in metres between the bounding boxes of the map's polylines and of the points (x, y); 0 if they meet."""
    if not lmap.polylines:
        return 0.0
    points = np.concatenate(lmap.polylines)
    low = np.maximum(points.min(axis=0), [np.min(x), np.min(y)])
    high = np.minimum(points.max(axis=0), [np.max(x), np.max(y)])
    return float(np.hypot(*np.maximum(low - high, 0.0)))


def latlon_to_local(
    lat: np.ndarray, lon: np.ndarray, x_utm_origin: float, y_utm_origin: float, zone: int = UTM_ZONE
) -> np.ndarray:
    """(lat, lon) degrees to the recording frame: UTM (32N) minus (xUtmOrigin, yUtmOrigin). Returns (N, 2)."""
    e, n, _, _ = utm.from_latlon(np.asarray(lat, dtype=np.float64), np.asarray(lon, dtype=np.float64),
                                 force_zone_number=zone, force_zone_letter=UTM_LETTER)
    return np.stack([np.asarray(e) - x_utm_origin, np.asarray(n) - y_utm_origin], axis=-1)


def interaction_origin() -> tuple[float, float]:
    """INTERACTION's (x, y) UTM origin: UTM31 of (lat 0, lon 0), i.e. (166021.443..., 0)."""
    e, n, _, _ = utm.from_latlon(0.0, 0.0, force_zone_number=INTERACTION_UTM_ZONE, force_zone_letter=UTM_LETTER)
    return float(e), float(n)


def _resample(line: np.ndarray, num: int) -> np.ndarray:
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(seg)]
    if s[-1] <= 0:
        return np.repeat(line[:1], num, axis=0)
    t = np.linspace(0.0, s[-1], num)
    return np.stack([np.interp(t, s, line[:, 0]), np.interp(t, s, line[:, 1])], axis=-1)


def centerline_from_bounds(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    num = max(len(left), len(right), 2)
    return 0.5 * (_resample(left, num) + _resample(right, num))


def lanelet_outline(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """The closed outline of a lanelet of bounds ``left`` and ``right``: a crosswalk's one polyline, a drivable area."""
    return np.concatenate([left, right[::-1], left[:1]])


class _Builder:
    def __init__(self, path: str):
        self.map = LaneletMap(path=path)
        self.seen_bounds: set[int] = set()

    def add(self, subtype: str, left_id: int, left: np.ndarray, right_id: int, right: np.ndarray, center=None):
        m = self.map
        if subtype in CROSSWALK_SUBTYPES:
            outline = lanelet_outline(left, right)
            m.polylines.append(outline)
            m.types.append(int(PolylineType.CROSSWALK))
            m.crosswalks.append(outline)
            return
        center = centerline_from_bounds(left, right) if center is None else center
        if subtype not in NOT_DRIVABLE_SUBTYPES:
            m.drivable.append(lanelet_outline(left, right))
        m.polylines.append(center)
        m.types.append(int(PolylineType.LANE_CENTERLINE))
        m.centerlines.append(center)
        for way_id, bound in ((left_id, left), (right_id, right)):
            if way_id not in self.seen_bounds:
                self.seen_bounds.add(way_id)
                m.polylines.append(bound)
                m.types.append(int(PolylineType.LANE_BOUNDARY))


def _parse_osm(path: Path) -> ET.Element:
    """The map's root element without deleted elements (:func:`_drop_deleted`), once every node, way and relation
    is known to have an id of its own."""
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as error:
        raise DataError(path, f"not a readable OSM XML file: {error}") from None
    _drop_deleted(root)
    _check_unique_ids(path, root)
    return root


def _drop_deleted(root: ET.Element) -> None:
    """Remove the nodes, ways and relations marked ``action="delete"``, as lanelet2's OSM parser skips them: JOSM
    saves a map edited locally with what was deleted kept so marked, and the XML back end read a deleted lanelet as
    a road (and refused a map for a deleted node that it could not read), so the two back ends read two maps."""
    for element in [e for e in root if e.tag in ("node", "way", "relation") and e.attrib.get("action") == "delete"]:
        root.remove(element)


def _check_unique_ids(path: Path, root: ET.Element) -> None:
    """A DataError for the first id that two elements of one kind share: of two nodes 5 (a hand-merged map), the
    XML back end kept the last and lanelet2 another, each building its own lanelet without a word."""
    for kind in ("node", "way", "relation"):
        seen: set[str] = set()
        for element in root.iter(kind):
            element_id = element.attrib.get("id")
            if element_id is None:
                continue  # named by the check that needs the id
            if element_id in seen:
                count = sum(1 for e in root.iter(kind) if e.attrib.get("id") == element_id)
                raise DataError(
                    path, f"{kind} {element_id} is defined {count} times{_lines_of(path, kind, element_id, count)}: "
                    f"OSM ids are unique per kind, so which one the map means is ambiguous (a merged map?); give the "
                    f"others new ids"
                )
            seen.add(element_id)


def _lines_of(path: Path, kind: str, element_id: str, count: int) -> str:
    """`` (lines [a, b])``: the file lines where the ``count`` elements ``<kind id=element_id`` start, or nothing
    where a scan of the lines does not find them all (an element's tag across lines). Only on a failure path."""
    start = re.compile(rf"<{kind}\s(?:[^>]*\s)?id=[\"']{re.escape(element_id)}[\"']")
    with open(path, "rb") as handle:
        text = handle.read().decode("utf-8", "replace")
    lines = [number for number, line in enumerate(text.splitlines(), start=1) if start.search(line)]
    return f" (lines {lines})" if len(lines) == count else ""


def _projected_nodes(path: Path, root: ET.Element, x0: float, y0: float, zone: int) -> tuple[list[int], np.ndarray]:
    """Every node's id and its (x, y) in the recording's frame; a DataError for the first without a numeric id,
    lat and lon, or off the UTM zone (``lat="nan"`` included)."""
    ids, lats, lons = [], [], []
    for node in root.iter("node"):
        try:
            ids.append(int(node.attrib["id"]))
            lats.append(float(node.attrib["lat"]))
            lons.append(float(node.attrib["lon"]))
        except (KeyError, ValueError):
            raise DataError(path, f"node {node.attrib.get('id')!r} lacks a numeric id/lat/lon") from None
    if not ids:
        raise DataError(path, "no nodes")
    try:
        xy = latlon_to_local(np.array(lats), np.array(lons), x0, y0, zone)
    except utm.error.OutOfRangeError as error:
        raise DataError(path, f"node {ids[_first_off_utm(lats, lons, zone)]}: {error}") from None
    problem = _implausible_node(xy, x0, y0, zone)
    if problem is not None:
        i, what = problem
        raise DataError(path, f"node {ids[i]} (lat {lats[i]}, lon {lons[i]}) lies {what}")
    return ids, xy


def _implausible_node(xy: np.ndarray, x0: float, y0: float, zone: int) -> tuple[int, str] | None:
    """The first node (index, what is wrong) that is off the map's UTM zone or too far from its projection origin
    (``xy`` is relative to it): utm projects any longitude into any zone, and such a node became a bound point
    hundreds of km away, bending its lanelet out of the site without a word."""
    low, high = UTM_EASTING_RANGE_M
    easting = xy[:, 0] + x0
    off_zone = (easting < low) | (easting > high)
    if off_zone.any():
        i = int(np.argmax(off_zone))
        return i, (
            f"outside UTM zone {zone}{UTM_LETTER}, the map's projection: its easting {easting[i]:.0f} m is outside "
            f"[{low:.0f}, {high:.0f}] m (the zone's range, as lanelet2 projects)"
        )
    distance = np.hypot(xy[:, 0], xy[:, 1])
    far = distance > MAX_NODE_DISTANCE_M
    if far.any():
        i = int(np.argmax(far))
        return i, (
            f"{distance[i] / 1000:.0f} km from the map's projection origin ({x0:.0f}, {y0:.0f}) in UTM zone {zone}"
            f"{UTM_LETTER}, farther than the {MAX_NODE_DISTANCE_M / 1000:g} km any node of a site's map lies from it: "
            f"a typo in its lat/lon?"
        )
    return None


def _load_xml(path: Path, x0: float, y0: float, zone: int) -> LaneletMap:
    root = _parse_osm(path)
    ids, xy = _projected_nodes(path, root, x0, y0, zone)
    ways = _lanelet_ways(path, root, xy, {nid: i for i, nid in enumerate(ids)})
    builder = _Builder(str(path))
    for rel in root.iter("relation"):
        tags = {t.attrib.get("k"): t.attrib.get("v") for t in rel.iter("tag")}
        if tags.get("type") != "lanelet":
            continue
        rel_id = rel.attrib.get("id")
        members = _lanelet_bounds(path, rel)
        try:
            left, right = ways[members["left"]], ways[members["right"]]
        except KeyError as error:
            raise DataError(path, f"lanelet relation {rel_id} refers to a missing way {error}") from None
        for role, bound in (("left", left), ("right", right)):
            if len(bound) == 0:
                raise DataError(path, f"lanelet relation {rel_id}: its {role} way {members[role]} has no nodes")
            _check_bound_is_a_line(path, rel_id, role, members[role], bound)
        # Lanelet2 inverts a bound whose direction opposes the other: align both with the left bound's direction.
        if np.linalg.norm(left[0] - right[0]) + np.linalg.norm(left[-1] - right[-1]) > np.linalg.norm(
            left[0] - right[-1]
        ) + np.linalg.norm(left[-1] - right[0]):
            right = right[::-1]
        builder.add(tags.get("subtype", "road"), members["left"], left, members["right"], right)
    return _with_lanelets(path, builder.map)


def _way_points(path: Path, way: ET.Element, xy: np.ndarray, node_index: dict[int, int]) -> tuple[int, np.ndarray]:
    """A way's id and its nodes' projected points; a DataError naming the way if it cannot be read."""
    try:
        way_id = int(way.attrib["id"])
        refs = [int(nd.attrib["ref"]) for nd in way.iter("nd")]
    except (KeyError, ValueError):
        raise DataError(path, f"way {way.attrib.get('id')!r} lacks a numeric id or a node ref") from None
    try:
        return way_id, xy[[node_index[r] for r in refs]].reshape(-1, 2)
    except KeyError as error:
        raise DataError(path, f"way {way_id} refers to a missing node {error}") from None


def _lanelet_ways(path: Path, root: ET.Element, xy: np.ndarray, node_index: dict[int, int]) -> dict[int, np.ndarray]:
    """The points of every way that a lanelet relation names as a member: a DataError for one that cannot be read.

    A way that no lanelet uses (a traffic sign's, a stray one) and cannot be read is left out with a warning, as
    lanelet2 does (:func:`_load_lanelet2`): refused here, one download was read on a machine with lanelet2 and
    refused on one without it (``map_backend="auto"``).
    """
    used = {m.attrib.get("ref") for rel in _lanelet_relations(root) for m in rel.iter("member")
            if m.attrib.get("type") == "way"}  # fmt: skip
    used_ids = {int(ref) for ref in used if ref is not None and ref.lstrip("-").isdigit()}
    ways: dict[int, np.ndarray] = {}
    unread: list[str] = []
    for way in root.iter("way"):
        try:
            way_id, points = _way_points(path, way, xy, node_index)
        except DataError as error:
            way_id = way.attrib.get("id", "")
            if way_id.lstrip("-").isdigit() and int(way_id) in used_ids:
                raise
            unread.append(error.problem)
            continue
        ways[way_id] = points
    if unread:
        log.warning("%s: %d way(s) that no lanelet uses cannot be read and are left out: %s", path, len(unread),
                    unread[:4])
    return ways


def _check_bound_is_a_line(path: Path, lanelet_id: object, role: str, way_id: int, bound: np.ndarray) -> None:
    """A DataError for a lanelet bound of one node (the others deleted from its way), or of nodes all at one point
    (their lat/lon cut to a few decimals, or all 0 with the positions in other tags): both back ends built a lanelet
    fanning out from that point to the other bound, a centerline and a drivable area of no real road."""
    if len(bound) == 1:
        raise DataError(
            path, f"lanelet relation {lanelet_id}: its {role} way {way_id} has 1 node; a lanelet's bound is a line of "
            f"at least 2 nodes"
        )
    if np.all(bound == bound[0]):
        raise DataError(
            path, f"lanelet relation {lanelet_id}: its {role} way {way_id}'s {len(bound)} nodes all lie at one point "
            f"({bound[0, 0]:.2f}, {bound[0, 1]:.2f}) m; a lanelet's bound is a line"
        )


def _lanelet_relations(root: ET.Element) -> list[ET.Element]:
    return [rel for rel in root.iter("relation")
            if any(t.attrib.get("k") == "type" and t.attrib.get("v") == "lanelet" for t in rel.iter("tag"))]  # fmt: skip


def _lanelet_bounds(path: Path, rel: ET.Element) -> dict[str, int]:
    """``{"left": way id, "right": way id}`` of a lanelet relation; a DataError unless it has exactly one way member
    of each role, each with a numeric ref (of two left members, a dict kept the last, the lanelet another one's)."""
    rel_id = rel.attrib.get("id")
    members: dict[str, list[int]] = {}
    for member in rel.iter("member"):
        if member.attrib.get("type") != "way":
            continue
        try:
            members.setdefault(member.attrib.get("role"), []).append(int(member.attrib["ref"]))
        except (KeyError, ValueError):
            raise DataError(path, f"lanelet relation {rel_id} has a way member without a numeric ref") from None
    if "left" not in members or "right" not in members:
        raise DataError(path, f"lanelet relation {rel_id} lacks a left or right way member")
    for role in ("left", "right"):
        if len(members[role]) > 1:
            raise DataError(
                path, f"lanelet relation {rel_id} has {len(members[role])} {role} way members "
                f"({', '.join(map(str, members[role]))}); a lanelet has one left and one right bound"
            )
    return {role: ids[0] for role, ids in members.items()}


def _first_off_utm(lats: list[float], lons: list[float], zone: int) -> int:
    """Index of the first node that utm cannot project (only called once it has refused the whole array)."""
    for i, (lat, lon) in enumerate(zip(lats, lons)):
        try:
            utm.from_latlon(lat, lon, force_zone_number=zone, force_zone_letter=UTM_LETTER)
        except utm.error.OutOfRangeError:
            return i
    return 0


def _with_lanelets(path: Path, lmap: LaneletMap) -> LaneletMap:
    if not lmap.polylines:
        raise DataError(path, "holds no lanelet (no relation tagged type=lanelet with a left and a right way)")
    return lmap


def _load_lanelet2(path: Path, x0: float, y0: float, zone: int) -> LaneletMap:
    import lanelet2
    from lanelet2.io import Origin
    from lanelet2.projection import UtmProjector

    lat0, lon0 = local_to_latlon(0.0, 0.0, x0, y0, zone)
    # Lanelet2's projector picks the zone of its origin, which is ``zone`` for every site these datasets have.
    projector = UtmProjector(Origin(float(lat0), float(lon0)))
    # The projector's local frame is UTM minus UTM(origin); UTM(origin) equals (x0, y0) up to the round trip.
    e0, n0, _, _ = utm.from_latlon(float(lat0), float(lon0), force_zone_number=zone, force_zone_letter=UTM_LETTER)
    shift = np.array([e0 - x0, n0 - y0])
    # lanelet2 reads a node it cannot project (lat="nan") as a warning and keeps its lanelets with a bound point
    # elsewhere (77 m off in a generated rounD map): the nodes are held to the XML back end's rules first.
    root = _parse_osm(path)
    _projected_nodes(path, root, x0, y0, zone)
    for rel in _lanelet_relations(root):
        _lanelet_bounds(path, rel)  # lanelet2 keeps such a lanelet with an empty bound, or refuses it in its words
    try:
        lmap, errors = lanelet2.io.loadRobust(str(path), projector)
    except Exception as error:  # lanelet2 raises its own exception types
        raise DataError(path, f"lanelet2 cannot load the map: {error}") from None
    if len(lmap.laneletLayer) == 0 and errors:
        raise DataError(path, f"lanelet2 found no lanelets: {errors[:3]}")

    def arr(line) -> np.ndarray:
        return np.array([(p.x, p.y) for p in line], dtype=np.float64) + shift

    builder = _Builder(str(path))
    for ll in sorted(lmap.laneletLayer, key=lambda ll: ll.id):
        # loadRobust keeps a lanelet whose way it could not read, with that bound empty; the XML back end refuses it.
        for role, bound in (("left", ll.leftBound), ("right", ll.rightBound)):
            if len(bound) == 0:
                raise DataError(path, f"lanelet {ll.id}: its {role} bound has no points; lanelet2: {errors[:4]}")
            _check_bound_is_a_line(path, ll.id, role, bound.id, arr(bound))
        subtype = ll.attributes["subtype"] if "subtype" in ll.attributes else "road"
        center = None if subtype in CROSSWALK_SUBTYPES else arr(ll.centerline)
        builder.add(subtype, ll.leftBound.id, arr(ll.leftBound), ll.rightBound.id, arr(ll.rightBound), center)
    # lanelet2's own projection refuses nodes that utm accepts (lon 1.5 in zone 32): a lanelet that uses one is kept
    # with its bound bent elsewhere, so a failed primitive that a lanelet uses is refused like the XML back end's.
    used = _lanelet_primitive_ids(root)
    for error in errors:
        hit = [int(i) for i in re.findall(r"Error parsing primitive (-?\d+)", error) if int(i) in used]
        if hit:
            raise DataError(path, f"lanelet2 cannot read primitive {hit[0]}, which a lanelet uses: {error.strip()}")
    if errors:
        # What it could not read is no lanelet this loader uses (a regulatory element, a stray way): say so, go on.
        log.warning("%s: lanelet2 reported problems while loading: %s", path, errors[:4])
    return _with_lanelets(path, builder.map)


def _lanelet_primitive_ids(root: ET.Element) -> set[int]:
    """The ids of the map's lanelet relations, of the ways they name and of those ways' nodes (OSM ids: a node, a
    way and a relation may share one, so the set can only say that a lanelet may use a primitive of that id)."""
    lanelets = _lanelet_relations(root)
    used = {rel.attrib.get("id") for rel in lanelets}
    way_ids = {m.attrib.get("ref") for rel in lanelets for m in rel.iter("member") if m.attrib.get("type") == "way"}
    used |= way_ids
    for way in root.iter("way"):
        if way.attrib.get("id") in way_ids:
            used |= {nd.attrib.get("ref") for nd in way.iter("nd")}
    return {int(i) for i in used if i is not None and i.lstrip("-").isdigit()}


@functools.lru_cache(maxsize=16)
def _load_cached(path: str, version: tuple, x0: float, y0: float, backend: str, zone: int) -> LaneletMap:
    """The map at ``path``; ``version`` is its size and mtime (:func:`datamodules.cache.source_fingerprint`), so that
    a map replaced in place is read again, as the preprocessing cache would."""
    backend = resolve_map_backend(backend)
    if backend == "lanelet2":
        return _load_lanelet2(Path(path), x0, y0, zone)
    if backend == "xml":
        return _load_xml(Path(path), x0, y0, zone)
    raise ValueError(f"map backend must be 'auto', 'lanelet2' or 'xml', got {backend!r}")


def load_lanelet_map(
    path: str | Path, x_utm_origin: float, y_utm_origin: float, backend: str = "auto", zone: int = UTM_ZONE
) -> LaneletMap:
    """Load a Lanelet2 map into the frame of a recording with the given UTM origin (memoised per process)."""
    path = Path(path)
    if not path.exists():
        raise DataError(path, "map file not found")
    version = tuple(tuple(entry) for entry in source_fingerprint(path))
    return _load_cached(str(path.resolve()), version, float(x_utm_origin), float(y_utm_origin), backend, int(zone))


def _map_search(
    dirs: list[Path], location_id: int, location_folders: dict, file_pattern: str
) -> Iterator[tuple[Path, Path | None]]:
    """:func:`find_map_file`'s search, in its order: each folder it looks in and the map it finds there (or None)."""
    candidates = location_folders.get(int(location_id), ())
    if isinstance(candidates, str):
        candidates = (candidates,)
    n = int(location_id)
    for root in dirs:  # a folder that does not exist holds nothing, but may appear later
        for folder in candidates:
            yield root / folder, _first_map(root / folder, file_pattern)
        for prefix in dict.fromkeys((f"{n}_", f"{n:02d}_")):
            for folder in sorted(p for p in root.glob(f"{prefix}*") if p.is_dir()):
                yield folder, _first_map(folder, file_pattern)
        found = None
        for pattern in (f"{n}_*.osm", f"{n:02d}_*.osm", f"location{n}.osm"):
            found = found or next(iter(sorted(p for p in root.glob(pattern) if p.is_file())), None)
        yield root, found


def _maps_in(folder: Path, file_pattern: str) -> list[Path]:
    """The files of ``folder`` matching ``file_pattern``, sorted, hidden files left out as the cache's fingerprint
    leaves them out: macOS writes ``._location0.osm`` (AppleDouble, not XML) beside a file it copies to a FAT/exFAT
    drive, and it sorted first."""
    return sorted(p for p in folder.glob(file_pattern) if not p.name.startswith(".") and p.is_file())


def _first_map(folder: Path, file_pattern: str) -> Path | None:
    return next(iter(_maps_in(folder, file_pattern)), None)


def _say_other_maps(folder: Path, file_pattern: str, found: Path) -> None:
    """A warning where ``folder`` holds more maps than the one read: the notes know one per location folder, and a
    second download saved as ``location0 (1).osm`` sorts first."""
    maps = _maps_in(folder, file_pattern)
    if len(maps) > 1:
        log.warning(
            "%s: %d files match %r (%s); reading the first, %r (move the others out, or set map_file_pattern)",
            folder, len(maps), file_pattern, ", ".join(repr(p.name) for p in maps), found.name,
        )


def _as_dirs(maps_dir: Path | list[Path]) -> list[Path]:
    return [Path(maps_dir)] if isinstance(maps_dir, (str, Path)) else [Path(d) for d in maps_dir]


def find_map_file(
    maps_dir: Path | list[Path],
    location_id: int,
    location_folders: dict[int, tuple[str, ...] | list[str] | str],
    file_pattern: str = "*.osm",
) -> Path:
    """The map of a location, searched in each of ``maps_dir`` (first existing wins), in this order:

    1. the first existing folder of ``location_folders[location_id]``, its first ``file_pattern`` match;
    2. any folder named ``<N>_*`` or ``<NN>_*`` (rounD/exiD v2.1: ``maps/lanelet2/<N>_<name>/location<N>.osm``);
    3. a file ``<N>_*.osm`` or ``location<N>.osm`` directly in the maps folder (exiD v2.0, rounD v1.0).
    """
    dirs = _as_dirs(maps_dir)
    existing = [d for d in dirs if d.is_dir()]
    if not existing:
        raise DataError(
            dirs[0] if dirs else Path("."), f"no maps folder (looked for {[str(d) for d in dirs]}){_no_map_hint(dirs)}"
        )
    for folder, found in _map_search(existing, location_id, location_folders, file_pattern):
        if found is not None:
            if folder not in existing:  # a location's folder; a maps folder holds every location's files
                _say_other_maps(folder, file_pattern, found)
            return found
    candidates = location_folders.get(int(location_id), ())
    candidates = (candidates,) if isinstance(candidates, str) else candidates
    n = int(location_id)
    raise DataError(
        existing[0], f"no map matching {file_pattern!r} for locationId {location_id} (looked in {list(candidates)}, "
        f"'{n}_*' folders and files, and location{n}.osm){_no_map_hint(dirs)}"
    )


def _no_map_hint(dirs: list[Path]) -> str:
    """What to do about a map not found, for its error: a download whose maps are OpenDRIVE alone (exiD v1.0-1.2's
    ``maps/opendrive``; LEVELX_FORMAT.md) has none this reader reads, and a site may have no Lanelet2 map at all
    (rounD's 2_thiergarten is unverified), so say so and how to read the recordings without one."""
    opendrive = sorted({d.parent / "opendrive" for d in dirs if (d.parent / "opendrive").is_dir()})
    note = (
        f"; {opendrive[0]} holds OpenDRIVE maps, which are not read (exiD v1.x has no Lanelet2 map: a v2.x download "
        f"has them)" if opendrive else ""
    )
    return f"{note}; or set use_map to false to read the recordings without a map"


def map_search_paths(
    maps_dir: Path | list[Path], location_id: int, location_folders: dict, file_pattern: str = "*.osm"
) -> list[Path]:
    """The folders :func:`find_map_file` looks in for a location, up to the one holding the map it picks (all of
    them when there is none), present or not, then that map: the files in them are what the map a recording reads
    depends on, so that a map edited, or one added where the search looks first, changes the cache's fingerprint
    (:attr:`datamodules.cache.Source.inputs`). The map is named too, in case ``file_pattern`` found it in a
    subfolder (``**/*.osm``), whose files a folder's fingerprint does not list."""
    paths = []
    for folder, found in _map_search(_as_dirs(maps_dir), location_id, location_folders, file_pattern):
        paths.append(folder)
        if found is not None:
            return paths + [found]
    return paths


def lane_marking_map(upper: tuple[float, ...], lower: tuple[float, ...], x_min: float, x_max: float) -> LaneletMap:
    """highD's map: straight lanes along x from the lane markings (y values in the file's downward frame).

    Every marking is a LANE_BOUNDARY at y = -marking (the reader's y-up frame) over ``[x_min, x_max]``; between
    consecutive markings of a carriageway runs a LANE_CENTERLINE, towards -x on the upper one (drivingDirection 1)
    and +x on the lower one (LEVELX_FORMAT.md); each carriageway, first to last marking, is a drivable polygon.
    """
    lmap = LaneletMap(path="lane markings")
    x = np.linspace(x_min, x_max, max(2, int(np.ceil((x_max - x_min) / 10.0)) + 1))
    for markings, direction in ((upper, -1.0), (lower, 1.0)):
        ys = -np.asarray(markings, dtype=np.float64)
        xs = x if direction > 0 else x[::-1]
        for y in ys:
            lmap.polylines.append(np.stack([xs, np.full_like(xs, y)], axis=-1))
            lmap.types.append(int(PolylineType.LANE_BOUNDARY))
        for y0, y1 in zip(ys[:-1], ys[1:]):
            center = np.stack([xs, np.full_like(xs, 0.5 * (y0 + y1))], axis=-1)
            lmap.polylines.append(center)
            lmap.types.append(int(PolylineType.LANE_CENTERLINE))
            lmap.centerlines.append(center)
        lmap.drivable.append(np.array([[x_min, ys[0]], [x_max, ys[0]], [x_max, ys[-1]], [x_min, ys[-1]]]))
    return lmap
