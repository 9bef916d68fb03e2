"""What differs between the levelX datasets (inD, rounD, exiD, highD), as data for the one reader.

Every fact comes from ``shared/data/IND_FORMAT.md`` and ``shared/data/LEVELX_FORMAT.md``; where those notes mark a fact
unverified, the format says so in :attr:`LevelXFormat.class_note` (or elsewhere below), and the reader repeats it in
the error it raises, so that a user with a real download learns which assumption the file broke.
"""

from __future__ import annotations

from dataclasses import dataclass

from datamodules.vocabulary import AgentType


@dataclass(frozen=True)
class LevelXFormat:
    """One levelX dataset's file conventions.

    Attributes
    ----------
    name : short name (cache folders, scenario ids): ``ind``, ``round``, ``exid``, ``highd``.
    title : the dataset's own spelling, for messages.
    classes : ``(class, AgentType)`` pairs; classes are matched case-insensitively.
    ego_classes : classes an ego may have (the segmenter's ego rule).
    class_note : said in the unknown-class error (what the notes leave unverified).
    recording_id_column, track_id_column : ``recordingId``/``trackId``, highD's ``id``.
    x_column, y_column, heading_column : position and heading (degrees) columns; highD has no heading.
    length_column, width_column : tracksMeta columns of the box's length and width (highD: ``width`` is the extent
        along x, i.e. the length, and ``height`` the width).
    corner_position : x, y is the box's upper-left corner in an image-aligned frame (highD), not its centre.
    y_down : the file's y axis points down (highD); the reader negates y and vy so that every dataset is y-up.
    utm_origin : recordingMeta gives ``xUtmOrigin``/``yUtmOrigin`` and maps are Lanelet2 in UTM ``utm_zone``.
    maps_dirs : folders (relative to the root) that may hold the maps, first existing wins.
    location_folders : ``(locationId, (folder, ...))``; the first folder that holds a map wins. A location not listed
        is searched for as ``<locationId>_*`` / ``<locationId:02d>_*`` folders and ``location<N>.osm`` files.
    lane_markings : the map is recordingMeta's ``upperLaneMarkings``/``lowerLaneMarkings`` (highD).
    first_frame : the number of a recording's first frame in the format's notes (0; highD 1). A file whose frames
        start elsewhere (a recording cut from a longer flight) is renumbered to start there.
    track_count_column : the recordingMeta column that counts the recording's tracks, checked against tracksMeta:
        ``numTracks``; highD has none and counts them in ``numVehicles`` (its tracks are all Car or Truck; inD's
        ``numVehicles`` leaves out the VRUs, so it is no track count there).
    """

    name: str
    title: str
    classes: tuple[tuple[str, AgentType], ...]
    ego_classes: tuple[str, ...]
    class_note: str = ""
    recording_id_column: str = "recordingId"
    track_id_column: str = "trackId"
    x_column: str = "xCenter"
    y_column: str = "yCenter"
    heading_column: str | None = "heading"
    length_column: str = "length"
    width_column: str = "width"
    corner_position: bool = False
    y_down: bool = False
    utm_origin: bool = True
    utm_zone: int = 32
    maps_dirs: tuple[str, ...] = ("maps/lanelets",)
    location_folders: tuple[tuple[int, tuple[str, ...]], ...] = ()
    map_file_pattern: str = "*.osm"
    lane_markings: bool = False
    first_frame: int = 0
    track_count_column: str = "numTracks"

    @property
    def class_map(self) -> dict[str, AgentType]:
        return {name.lower(): kind for name, kind in self.classes}

    @property
    def folders(self) -> dict[int, tuple[str, ...]]:
        return {int(k): tuple(v) for k, v in self.location_folders}


IND = LevelXFormat(
    name="ind",
    title="inD",
    classes=(
        ("car", AgentType.VEHICLE),
        ("truck_bus", AgentType.BUS),
        ("pedestrian", AgentType.PEDESTRIAN),
        ("bicycle", AgentType.CYCLIST),
    ),
    ego_classes=("car", "truck_bus"),
    # v1.0 has lanelets/ at the root, as rounD v1.0 (LEVELX_FORMAT.md); later releases maps/lanelets/<folder>/.
    maps_dirs=("maps/lanelets", "lanelets"),
    # One release misspells "construction"; which location-1 recordings use the construction map is not in the
    # files, so the folder order is a setting of the DataModule.
    location_folders=(
        (1, ("01_bendplatz", "01_bendplatz_construction", "01_bendplatz_constuction")),
        (2, ("02_frankenburg",)),
        (3, ("03_heckstrasse",)),
        (4, ("04_aseag",)),
    ),
)

ROUND = LevelXFormat(
    name="round",
    title="rounD",
    classes=(
        ("car", AgentType.VEHICLE),
        ("van", AgentType.VEHICLE),
        ("truck", AgentType.BUS),
        ("bus", AgentType.BUS),
        # A trailer is its own track behind its tractor: it moves, but is never chosen as the ego.
        ("trailer", AgentType.VEHICLE),
        ("motorcycle", AgentType.MOTORCYCLIST),
        ("bicycle", AgentType.CYCLIST),
        ("pedestrian", AgentType.PEDESTRIAN),
    ),
    ego_classes=("car", "van", "truck", "bus"),
    # v1.1 has maps/lanelets/<N>_<name>/location<N>.osm; v1.0 has lanelets/location0.osm at the root.
    maps_dirs=("maps/lanelets", "lanelets"),
    location_folders=((0, ("0_neuweiler",)), (1, ("1_kackertstrasse",)), (2, ("2_thiergarten",))),
    class_note="rounD's classes per LEVELX_FORMAT.md",
)

EXID = LevelXFormat(
    name="exid",
    title="exiD",
    classes=(
        ("car", AgentType.VEHICLE),
        ("truck", AgentType.BUS),
        ("bus", AgentType.BUS),
        ("motorcycle", AgentType.MOTORCYCLIST),
        # Not confirmed for exiD (LEVELX_FORMAT.md: "whether van or trailer occur: unverified"); read as rounD's.
        ("van", AgentType.VEHICLE),
        ("trailer", AgentType.VEHICLE),
    ),
    ego_classes=("car", "van", "truck", "bus"),
    class_note="exiD's documented classes are car, truck, bus, motorcycle; van and trailer are accepted as in rounD, "
    "and any other class is unverified for exiD (LEVELX_FORMAT.md)",
    # v2.1: maps/lanelet2/<N>_<name>/location<N>.osm; v2.0: maps/lanelet2/<N>_<name>.osm; v1.x has no Lanelet2 map.
    maps_dirs=("maps/lanelet2", "maps/lanelets"),
    location_folders=(
        (0, ("0_cologne_butzweiler",)),
        (1, ("1_cologne_fortiib",)),
        (2, ("2_aachen_brand",)),
        (3, ("3_bergheim_roemer",)),
        (4, ("4_cologne_klettenberg",)),
        (5, ("5_aachen_laurensberg",)),
        (6, ("6_merzenich_rather",)),
    ),
)

HIGHD = LevelXFormat(
    name="highd",
    title="highD",
    classes=(("car", AgentType.VEHICLE), ("truck", AgentType.BUS)),
    ego_classes=("car", "truck"),
    class_note="highD's classes are Car and Truck",
    recording_id_column="id",
    track_id_column="id",
    x_column="x",
    y_column="y",
    heading_column=None,
    length_column="width",
    width_column="height",
    corner_position=True,
    y_down=True,
    utm_origin=False,
    maps_dirs=(),
    lane_markings=True,
    first_frame=1,
    track_count_column="numVehicles",
)

FORMATS: dict[str, LevelXFormat] = {f.name: f for f in (IND, ROUND, EXID, HIGHD)}


def levelx_format(name: str) -> LevelXFormat:
    try:
        return FORMATS[name]
    except KeyError:
        raise ValueError(f"unknown levelX dataset {name!r}; expected one of {sorted(FORMATS)}") from None
