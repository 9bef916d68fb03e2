"""inD Lanelet2 maps (OSM XML) as polylines in a recording's local frame.

A map node at (lat, lon) goes to the tracks' frame by projecting to UTM zone 32N and subtracting the recording's
(``xUtmOrigin``, ``yUtmOrigin``) (IND_FORMAT.md). Two back ends give the same result (they agree to micrometres):

- ``"lanelet2"``: ``lanelet2.io.load`` with a ``UtmProjector`` whose origin is the inverse-UTM of
  (``xUtmOrigin``, ``yUtmOrigin``), so that its local frame is the recording frame; centerlines are Lanelet2's.
- ``"xml"``: the OSM XML parsed with ``xml.etree`` and projected with ``utm``; centerlines are the mean of the two
  bounds resampled by arc length.

``"auto"`` uses Lanelet2 when it imports, else the XML parser.

Output: each lanelet's centerline (LANE_CENTERLINE), each bound once (LANE_BOUNDARY, deduplicated by way id), and
each crosswalk lanelet as its closed outline (CROSSWALK) instead of a centerline and bounds.
"""

from __future__ import annotations

import functools
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import utm

from datamodules.errors import DataError
from datamodules.vocabulary import PolylineType

UTM_ZONE = 32
UTM_LETTER = "U"  # latitude band of Aachen (50.7 N); only the hemisphere matters for the projection
CROSSWALK_SUBTYPES = ("crosswalk",)


@dataclass
class LaneletMap:
    """Polylines of one map in one recording frame."""

    polylines: list[np.ndarray] = field(default_factory=list)  # (N_i, 2) float64
    types: list[int] = field(default_factory=list)  # PolylineType
    centerlines: list[np.ndarray] = field(default_factory=list)
    crosswalks: list[np.ndarray] = field(default_factory=list)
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


def local_to_latlon(x: np.ndarray, y: np.ndarray, x_utm_origin: float, y_utm_origin: float):
    """Recording-frame metres to (lat, lon) degrees, by inverse UTM 32N of (x + xUtmOrigin, y + yUtmOrigin)."""
    return utm.to_latlon(
        np.asarray(x, dtype=np.float64) + x_utm_origin,
        np.asarray(y, dtype=np.float64) + y_utm_origin,
        UTM_ZONE,
        northern=True,
        strict=False,
    )


def latlon_to_local(lat: np.ndarray, lon: np.ndarray, x_utm_origin: float, y_utm_origin: float) -> np.ndarray:
    """(lat, lon) degrees to the recording frame: UTM 32N minus (xUtmOrigin, yUtmOrigin). Returns (N, 2)."""
    e, n, _, _ = utm.from_latlon(np.asarray(lat, dtype=np.float64), np.asarray(lon, dtype=np.float64),
                                 force_zone_number=UTM_ZONE, force_zone_letter=UTM_LETTER)
    return np.stack([np.asarray(e) - x_utm_origin, np.asarray(n) - y_utm_origin], axis=-1)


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


def _outline(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    return np.concatenate([left, right[::-1], left[:1]])


class _Builder:
    def __init__(self, path: str):
        self.map = LaneletMap(path=path)
        self.seen_bounds: set[int] = set()

    def add(self, subtype: str, left_id: int, left: np.ndarray, right_id: int, right: np.ndarray, center=None):
        m = self.map
        if subtype in CROSSWALK_SUBTYPES:
            outline = _outline(left, right)
            m.polylines.append(outline)
            m.types.append(int(PolylineType.CROSSWALK))
            m.crosswalks.append(outline)
            return
        center = centerline_from_bounds(left, right) if center is None else center
        m.polylines.append(center)
        m.types.append(int(PolylineType.LANE_CENTERLINE))
        m.centerlines.append(center)
        for way_id, bound in ((left_id, left), (right_id, right)):
            if way_id not in self.seen_bounds:
                self.seen_bounds.add(way_id)
                m.polylines.append(bound)
                m.types.append(int(PolylineType.LANE_BOUNDARY))


def _load_xml(path: Path, x0: float, y0: float) -> LaneletMap:
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as error:
        raise DataError(path, f"not a readable OSM XML file: {error}") from None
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
    xy = latlon_to_local(np.array(lats), np.array(lons), x0, y0)
    node_index = {nid: i for i, nid in enumerate(ids)}
    ways: dict[int, np.ndarray] = {}
    for way in root.iter("way"):
        refs = [int(nd.attrib["ref"]) for nd in way.iter("nd")]
        try:
            ways[int(way.attrib["id"])] = xy[[node_index[r] for r in refs]]
        except KeyError as error:
            raise DataError(path, f"way {way.attrib.get('id')} refers to a missing node {error}") from None
    builder = _Builder(str(path))
    for rel in root.iter("relation"):
        tags = {t.attrib.get("k"): t.attrib.get("v") for t in rel.iter("tag")}
        if tags.get("type") != "lanelet":
            continue
        members = {m.attrib.get("role"): int(m.attrib["ref"]) for m in rel.iter("member") if m.attrib.get("type") == "way"}
        if "left" not in members or "right" not in members:
            raise DataError(path, f"lanelet relation {rel.attrib.get('id')} lacks a left or right way member")
        try:
            left, right = ways[members["left"]], ways[members["right"]]
        except KeyError as error:
            raise DataError(path, f"lanelet relation {rel.attrib.get('id')} refers to a missing way {error}") from None
        # Lanelet2 inverts a bound whose direction opposes the other: align both with the left bound's direction.
        if np.linalg.norm(left[0] - right[0]) + np.linalg.norm(left[-1] - right[-1]) > np.linalg.norm(
            left[0] - right[-1]
        ) + np.linalg.norm(left[-1] - right[0]):
            right = right[::-1]
        builder.add(tags.get("subtype", "road"), members["left"], left, members["right"], right)
    return builder.map


def _load_lanelet2(path: Path, x0: float, y0: float) -> LaneletMap:
    import lanelet2
    from lanelet2.io import Origin
    from lanelet2.projection import UtmProjector

    lat0, lon0 = local_to_latlon(0.0, 0.0, x0, y0)
    projector = UtmProjector(Origin(float(lat0), float(lon0)))
    # The projector's local frame is UTM minus UTM(origin); UTM(origin) equals (x0, y0) up to the round trip.
    e0, n0, _, _ = utm.from_latlon(float(lat0), float(lon0), force_zone_number=UTM_ZONE, force_zone_letter=UTM_LETTER)
    shift = np.array([e0 - x0, n0 - y0])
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
        subtype = ll.attributes["subtype"] if "subtype" in ll.attributes else "road"
        center = None if subtype in CROSSWALK_SUBTYPES else arr(ll.centerline)
        builder.add(subtype, ll.leftBound.id, arr(ll.leftBound), ll.rightBound.id, arr(ll.rightBound), center)
    return builder.map


@functools.lru_cache(maxsize=16)
def _load_cached(path: str, mtime: float, x0: float, y0: float, backend: str) -> LaneletMap:
    if backend == "auto":
        backend = "lanelet2" if lanelet2_available() else "xml"
    if backend == "lanelet2":
        return _load_lanelet2(Path(path), x0, y0)
    if backend == "xml":
        return _load_xml(Path(path), x0, y0)
    raise ValueError(f"map backend must be 'auto', 'lanelet2' or 'xml', got {backend!r}")


def load_lanelet_map(path: str | Path, x_utm_origin: float, y_utm_origin: float, backend: str = "auto") -> LaneletMap:
    """Load an inD Lanelet2 map into the frame of a recording with the given UTM origin (memoised per process)."""
    path = Path(path)
    if not path.exists():
        raise DataError(path, "map file not found")
    return _load_cached(str(path.resolve()), path.stat().st_mtime, float(x_utm_origin), float(y_utm_origin), backend)


def find_map_file(
    maps_dir: Path,
    location_id: int,
    location_folders: dict[int, tuple[str, ...] | list[str] | str],
    file_pattern: str = "*.osm",
) -> Path:
    """The map of a location: the first existing folder of ``location_folders[location_id]``, its one match."""
    candidates = location_folders.get(int(location_id))
    if candidates is None:
        raise DataError(maps_dir, f"no map folder is configured for locationId {location_id}")
    if isinstance(candidates, str):
        candidates = (candidates,)
    for folder in candidates:
        matches = sorted((maps_dir / folder).glob(file_pattern))
        if matches:
            return matches[0]
    raise DataError(
        maps_dir, f"no map matching {file_pattern!r} in any of {list(candidates)} for locationId {location_id}"
    )
