"""Argoverse 2 Motion Forecasting: one scenario folder to one :class:`~datamodules.scene.SceneArrays`.

The layout is AV2's own: ``<split>/<scenario_id>/scenario_<scenario_id>.parquet`` and
``<split>/<scenario_id>/log_map_archive_<scenario_id>.json``.

* Tracks: a columnar read (pyarrow) of the same parquet that
  :func:`av2.datasets.motion_forecasting.scenario_serialization.load_argoverse_scenario_parquet` reads, scattered
  into a ``(num_tracks, 110)`` grid in one numpy pass (the av2 loader builds one Python object per state: ~25 ms).
  A step is valid when the track has a row there (AV2 writes rows only for steps where the object was tracked; the
  ``observed`` column only says whether the step is in the first 5 s, so it is not a validity flag).
* Kept agents: every track with a row in the observation window ``[49 - num_history_steps + 1, 49]``, whatever
  its type (static, background, unknown included; :class:`~datamodules.vocabulary.AgentType`). Rows keep the
  parquet's first-appearance order; the ego is the ``AV`` track (``ego_index``).
* Scored agents: ``SCORED_TRACK`` and ``FOCAL_TRACK`` tracks observed at the present (index 49) with every step of
  the horizon present. On a split without ground truth (AV2 test: no row after 49 in the whole scenario) the scene
  has ``has_future=False``, all future masks are False, and the scored agents are the scored/focal tracks observed
  at the present (the ones AV2's test server asks predictions for).
* Map: read with :meth:`av2.map.map_api.ArgoverseStaticMap.from_json` (never by hand). A lane segment or a
  pedestrian crossing is *nearby* with av2's own definition (:meth:`ArgoverseStaticMap.get_nearby_lane_segments`):
  some point of one of its two lines, resampled at 50 points by arc length, lies within ``map_radius_m`` of the
  ego at the present by the L-infinity norm. Every nearby lane gives its centerline (av2's
  :meth:`get_lane_segment_centerline`: the mean of both boundaries resampled at 10 points, computed here for all
  lanes at once; identical values) and, with ``include_lane_boundaries``, its left and right boundaries; every
  nearby crossing gives its two edges (``edge1``, ``edge2``). The lines are kept whole (not clipped) and split by
  :func:`~datamodules.scene.make_scene` into pieces of at most ``max_polyline_points`` points.
* Bad input raises :class:`~datamodules.errors.DataError` naming the file and the problem.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from datamodules.bounds import MAX_COORDINATE_M, MAX_SPEED_MPS, OutOfBounds, first_out_of_bounds
from datamodules.cache import Source
from datamodules.errors import DataError
from datamodules.json_text import utf16_or_32, without_bom
from datamodules.scene import SceneArrays, make_scene
from datamodules.vocabulary import AgentType, PolylineType, agent_type_names

#: AV2 scenarios: 11 s at 10 Hz, the present is the last of the first 50 steps.
NUM_STEPS = 110
PRESENT_INDEX = 49
MAX_FUTURE_STEPS = NUM_STEPS - PRESENT_INDEX - 1
EGO_TRACK_ID = "AV"
#: ``object_category`` values (``av2.datasets.motion_forecasting.data_schema.TrackCategory``).
SCORED_CATEGORIES = (2, 3)  # SCORED_TRACK, FOCAL_TRACK
TRACK_CATEGORIES = (0, 1, 2, 3)  # TRACK_FRAGMENT, UNSCORED_TRACK, SCORED_TRACK, FOCAL_TRACK
#: av2's resampling for its nearby query (``WPT_INFINITY_NORM_INTERP_NUM``) and centerlines
#: (``NUM_CENTERLINE_INTERP_PTS``).
NEARBY_INTERP_POINTS = 50
CENTERLINE_POINTS = 10
#: How far outside its points' bounding box a line's resampled point may be found by rounding, at most (far more
#: than float64's error on coordinates within datamodules.bounds' 1e7 m): lines farther are not resampled.
BOX_MARGIN_M = 1.0
#: Bump when this module changes what it extracts (it keys the cache).
EXTRACTOR_VERSION = 1
#: An AV2 map JSON of nothing: what the extractor is given for a model trained on scenes without map polylines
#: (an export's ``inputs.use_map`` false), so that its scenes have none.
EMPTY_MAP_JSON = b'{"lane_segments": {}, "pedestrian_crossings": {}, "drivable_areas": {}}'

#: The parquet columns this reader needs (a subset of what av2's serializer writes).
REQUIRED_COLUMNS = (
    "track_id",
    "object_type",
    "object_category",
    "timestep",
    "position_x",
    "position_y",
    "heading",
    "velocity_x",
    "velocity_y",
    "scenario_id",
)
STATE_COLUMNS = ("position_x", "position_y", "heading", "velocity_x", "velocity_y")
#: The state columns' physical bounds (:mod:`datamodules.bounds`; the heading is wrapped, not bounded).
STATE_BOUNDS = {"position_x": MAX_COORDINATE_M, "position_y": MAX_COORDINATE_M, "velocity_x": MAX_SPEED_MPS,
                "velocity_y": MAX_SPEED_MPS}
#: The string columns. They are read dictionary-encoded, as AV2 writes them, so that a value repeated on every row
#: is decoded once (a 20,000-character object_type on 28,000 rows, a 0.09 MB file, once took 1.5 GB to read).
STRING_COLUMNS = ("track_id", "object_type", "scenario_id")
#: The longest track_id, object_type or scenario_id read (AV2's longest is a 36-character UUID scenario id).
MAX_STRING_CHARS = 128
#: The uncompressed bytes a row of the columns read may take, by the page headers (a real AV2 parquet takes about
#: 120). A compressed column of long distinct strings is refused before it is decompressed.
MAX_BYTES_PER_ROW = 512
#: The most rows read where the caller sets no ``max_rows``: 10,000 whole tracks, far above any AV2 scenario's (the
#: real one here has 58 tracks in 2,434 rows). pyarrow allocates a row group's declared rows before reading it, so a
#: 0.1 MB file that declares 4e9 rows asked for 8.6 GB a column.
MAX_SCENARIO_ROWS = NUM_STEPS * 10_000

def scenario_files(scenario_dir: str | Path) -> tuple[Path, Path]:
    """The parquet and map JSON of a scenario folder, by AV2's naming."""
    scenario_dir = Path(scenario_dir)
    scenario_id = scenario_dir.name
    return (
        scenario_dir / f"scenario_{scenario_id}.parquet",
        scenario_dir / f"log_map_archive_{scenario_id}.json",
    )


def _named_by_another_id(path: Path) -> str:
    """What to add to "``path`` not found" where its folder holds a file of the same kind named by another id (a
    renamed folder, or files copied from another scenario): AV2 names both of a scenario's files by its folder's id,
    so such a file is not read. Empty where there is none."""
    prefix = "scenario_" if path.name.startswith("scenario_") else "log_map_archive_"
    try:
        others = sorted(p.name for p in path.parent.glob(f"{prefix}*{path.suffix}") if p.is_file())
    except OSError:
        return ""
    if not others:
        return ""
    listed = ", ".join(others[:3]) + (f" and {len(others) - 3} more" if len(others) > 3 else "")
    return f"; the folder holds {listed}: AV2 names a scenario's files by its folder's id, {path.parent.name!r}"


# --- tracks ------------------------------------------------------------------------------------------------------
@dataclass
class Av2Tracks:
    """All tracks of a scenario on the 10 Hz grid, in the dataset (city) frame."""

    scenario_id: str
    track_ids: np.ndarray  # (N,) str, first-appearance order
    states: np.ndarray  # (N, 110, 5) float64: x, y, heading, vx, vy (zeros where invalid)
    valid: np.ndarray  # (N, 110) bool: the track has a row at that step
    object_type: np.ndarray  # (N,) int64 AgentType
    category: np.ndarray  # (N,) int64 TrackCategory value


def read_tracks(parquet_path: str | Path, max_rows: int | None = None, max_tracks: int | None = None) -> Av2Tracks:
    """Read a scenario parquet into a track grid, validating it.

    Parameters
    ----------
    max_rows : refuse a file of more rows (in all or in a row group, by its footer), or of more than
        ``MAX_BYTES_PER_ROW`` uncompressed bytes a row in the columns read (by its page headers, which pyarrow holds
        the pages to), before reading them. The grid takes 110 steps per track, so a small compressed file of many
        short tracks can ask for GBs (the server bounds uploads). None: ``MAX_SCENARIO_ROWS``.
    max_tracks : refuse a file of more distinct tracks, before the grid is built.

    Raises
    ------
    DataError
        Missing or unreadable (truncated, corrupt) file, missing columns, no rows, more than ``max_rows`` rows or
        ``max_tracks`` tracks, strings longer than ``MAX_STRING_CHARS`` or holding a NUL, non-finite states, steps outside
        ``[0, 110)``, duplicated (track, step) rows, or unknown object types.
    """
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    path = Path(parquet_path)
    if not path.is_file():
        raise DataError(path, f"scenario parquet not found{_named_by_another_id(path)}")
    try:
        parquet = pq.ParquetFile(path)
        names = set(parquet.schema_arrow.names)
        missing = [c for c in REQUIRED_COLUMNS if c not in names]
        if missing:
            raise DataError(path, f"missing column(s) {missing}; this is not an AV2 scenario parquet")
        _check_declared_sizes(path, parquet.metadata, MAX_SCENARIO_ROWS if max_rows is None else max_rows)
        # Opened again (a footer parse), now that the columns are known to be there: read_dictionary needs them.
        parquet = pq.ParquetFile(path, read_dictionary=list(STRING_COLUMNS))
        table = parquet.read(columns=list(REQUIRED_COLUMNS), use_threads=False)
    except DataError:
        raise
    except (OSError, pa.ArrowException, ValueError) as error:
        # pyarrow's text may span lines ("...: Invalid data\n"): the error is one line.
        reason = " ".join(str(error).split())
        raise DataError(path, f"cannot read the parquet (truncated or corrupt?): {reason}") from error
    if table.num_rows == 0:
        raise DataError(path, "empty scene: the parquet has no track rows")

    for name in REQUIRED_COLUMNS:
        column = table.column(name)
        if column.null_count:
            row = int(np.argmax(column.is_null().to_numpy(zero_copy_only=False)))
            raise DataError(path, f"row {row}: null {name} ({column.null_count} null value(s) in that column)")
    strings = [name for name in STRING_COLUMNS if _is_string_like(table.schema.field(name).type)]
    for name in strings:  # checked on the dictionaries, then decoded: at most MAX_STRING_CHARS a row, no NUL
        _check_string_lengths(path, name, table.column(name))
        _check_no_nul(path, name, table.column(name))
        column = table.column(name)
        table = table.set_column(table.column_names.index(name), name, column.cast(column.type.value_type))
    timestep_type = table.schema.field("timestep").type
    if not (pa.types.is_integer(timestep_type) or pa.types.is_floating(timestep_type)):
        raise DataError(path, f"column 'timestep' holds {timestep_type}, not integers")
    _check_number_columns(path, table.schema)
    try:
        ids = table.column("track_id").combine_chunks().dictionary_encode()
    except (pa.ArrowException, TypeError, ValueError) as error:
        raise DataError(path, f"unexpected column types: {error}") from error
    if max_tracks is not None and len(ids.dictionary) > max_tracks:
        raise DataError(path, f"{len(ids.dictionary)} distinct track_id values; at most {max_tracks} are read")
    try:
        track_index = ids.indices.to_numpy(zero_copy_only=False).astype(np.int64)
        track_ids = np.asarray(ids.dictionary.to_pylist(), dtype=str)
        timestep_values = table.column("timestep").to_numpy()
        timestep = timestep_values.astype(np.int64)
        values = np.stack([table.column(c).to_numpy().astype(np.float64) for c in STATE_COLUMNS], axis=-1)
        scenario_values = pc.unique(table.column("scenario_id")).to_pylist()
        type_names = table.column("object_type").to_numpy(zero_copy_only=False)
        category_values = table.column("object_category").to_numpy()
    except (pa.ArrowException, TypeError, ValueError) as error:
        raise DataError(path, f"unexpected column types: {error}") from error
    fractional = timestep != timestep_values
    if fractional.any():
        row = int(np.argmax(fractional))
        raise DataError(path, f"row {row}: timestep {timestep_values[row]} is not a whole number")
    _check_categories(path, category_values)
    if len(scenario_values) != 1:
        raise DataError(path, f"expected one scenario_id, found {scenario_values[:5]}")

    if not np.isfinite(values).all():
        row = int(np.argwhere(~np.isfinite(values).all(axis=-1))[0, 0])
        bad_cols = [c for c, ok in zip(STATE_COLUMNS, np.isfinite(values[row])) if not ok]
        raise DataError(
            path,
            f"non-finite {bad_cols} for track {str(track_ids[track_index[row]])!r} at timestep {timestep[row]}",
        )
    found = first_out_of_bounds({c: (values[:, STATE_COLUMNS.index(c)], b) for c, b in STATE_BOUNDS.items()})
    if found is not None:
        track = str(track_ids[track_index[found.row]])
        raise DataError(path, f"track {track!r} at timestep {timestep[found.row]}: {found.problem}")
    outside = (timestep < 0) | (timestep >= NUM_STEPS)
    if outside.any():  # the first row, as the other checks name it (the span named neither row nor track)
        row = int(np.argmax(outside))
        raise DataError(path, f"row {row} (track {str(track_ids[track_index[row]])!r}): timestep {timestep[row]} is "
                              f"outside [0, {NUM_STEPS}) (AV2's 11 s at 10 Hz)")

    num_tracks = len(track_ids)
    flat = track_index * NUM_STEPS + timestep
    valid_flat = np.zeros(num_tracks * NUM_STEPS, dtype=bool)
    valid_flat[flat] = True
    if int(valid_flat.sum()) != len(flat):
        counts = np.bincount(flat, minlength=num_tracks * NUM_STEPS)
        dup = int(np.argmax(counts > 1))
        first, second = np.flatnonzero(flat == dup)[:2]
        raise DataError(path, f"duplicate rows for track {str(track_ids[dup // NUM_STEPS])!r} at timestep "
                              f"{dup % NUM_STEPS} (rows {first} and {second})")
    states = np.zeros((num_tracks * NUM_STEPS, 5))
    states[flat] = values

    # Per-track attributes from each track's first row.
    first_row = np.full(num_tracks, len(flat), dtype=np.int64)
    np.minimum.at(first_row, track_index, np.arange(len(flat)))
    _check_object_types(path, table.column("object_type"), type_names, track_ids[track_index])
    object_type = np.array([int(AgentType.from_name(str(type_names[r]))) for r in first_row], dtype=np.int64)
    category = np.asarray(category_values[first_row], dtype=np.int64)

    return Av2Tracks(
        scenario_id=str(scenario_values[0]),
        track_ids=track_ids,
        states=states.reshape(num_tracks, NUM_STEPS, 5),
        valid=valid_flat.reshape(num_tracks, NUM_STEPS),
        object_type=object_type,
        category=category,
    )


def _check_number_columns(path: Path, schema) -> None:
    """A DataError naming the first state column whose arrow type is not a number (``object_category`` has its own
    check, :func:`_check_categories`; ``timestep`` too): numpy's
    cast read a string column's "3.5" as 3.5 and a boolean's True as 1.0, silently, and a list or struct column
    failed as "unexpected column types: setting an array element with a sequence", naming no column."""
    import pyarrow as pa

    for name in STATE_COLUMNS:
        arrow_type = schema.field(name).type
        if not (pa.types.is_integer(arrow_type) or pa.types.is_floating(arrow_type) or pa.types.is_decimal(arrow_type)):
            raise DataError(path, f"column {name!r} holds {arrow_type}, not numbers")


def _check_object_types(path: Path, column, type_names: np.ndarray, row_track_ids: np.ndarray) -> None:
    """A DataError naming the first row whose ``object_type`` (``column``, decoded: ``type_names``) is not AV2's name
    of an :class:`AgentType`, by the one rule a JSON request's types follow (:meth:`AgentType.from_name`): every
    row, though a track's type is read from its first (a later row's was never looked at)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    if _is_text(column.type):  # compared by arrow, exactly (numpy's strings would drop a trailing NUL)
        known = pc.is_in(column, value_set=pa.array(agent_type_names())).to_numpy(zero_copy_only=False)
    else:
        known = np.zeros(len(column), dtype=bool)
    if not known.all():
        row = int(np.argmin(known))
        try:
            AgentType.from_name(type_names[row] if isinstance(type_names[row], str) else str(type_names[row]))
        except ValueError as error:
            raise DataError(path, f"row {row} (track {str(row_track_ids[row])!r}): object_type: {error}") from None


def _check_categories(path: Path, values: np.ndarray) -> None:
    """A DataError naming the first row whose ``object_category`` is not a TrackCategory value (0-3). A category of
    7 was read as unscored and 2.5 as scored, silently; text ("SCORED") crashed the per-track lookup."""
    if values.dtype.kind not in "iuf":
        raise DataError(path, f"column 'object_category' holds {values.dtype} values, not AV2's TrackCategory "
                              f"integers {TRACK_CATEGORIES}")
    bad = ~np.isin(values, TRACK_CATEGORIES)
    if bad.any():
        row = int(np.argmax(bad))
        raise DataError(path, f"row {row}: object_category {values[row]} is not a TrackCategory value "
                              f"{TRACK_CATEGORIES}")


def _is_string_like(arrow_type) -> bool:
    """A dictionary of strings or bytes: what parquet's ``read_dictionary`` makes of a string or binary column."""
    import pyarrow as pa

    if not pa.types.is_dictionary(arrow_type):
        return False
    arrow_type = arrow_type.value_type
    return any(check(arrow_type) for check in (pa.types.is_string, pa.types.is_large_string, pa.types.is_binary,
                                               pa.types.is_large_binary))


def _check_declared_sizes(path: Path, metadata, max_rows: int) -> None:
    """Refuse a parquet that declares more than ``max_rows`` rows (in all or in any row group, whose rows pyarrow
    allocates up front), row groups that do not add up to the file's rows, or pages of the columns read that
    decompress to more than ``MAX_BYTES_PER_ROW`` bytes a row: every size that pyarrow would allocate by, before it
    does. The footer's ``total_uncompressed_size`` is not one of them (pyarrow never checks it), so the page headers
    are read instead."""
    if metadata.num_rows > max_rows:
        raise DataError(path, f"{metadata.num_rows} rows; at most {max_rows} are read")
    group_rows = [metadata.row_group(g).num_rows for g in range(metadata.num_row_groups)]
    for g, rows in enumerate(group_rows):
        if not 0 <= rows <= max_rows:
            raise DataError(path, f"row group {g} declares {rows} rows; at most {max_rows} are read")
    if sum(group_rows) != metadata.num_rows:
        raise DataError(path, f"the row groups declare {sum(group_rows)} rows but the footer's num_rows is "
                              f"{metadata.num_rows} (truncated or corrupt?)")
    size = _pages_uncompressed_size(path, metadata)
    max_bytes = max_rows * MAX_BYTES_PER_ROW
    if size > max_bytes:
        raise DataError(path, f"the columns read take {size} bytes uncompressed; at most {max_bytes} "
                              f"({MAX_BYTES_PER_ROW} a row)")


def _pages_uncompressed_size(path: Path, metadata) -> int:
    """The bytes the pages of the columns read decompress to, by their headers."""
    from datamodules.parquet_pages import MalformedPage, chunk_pages

    names = [metadata.schema.column(i).path for i in range(metadata.num_columns)]
    data = path.read_bytes()  # a scenario's parquet is small, and its size is already the file's
    size = 0
    for g in range(metadata.num_row_groups):
        group = metadata.row_group(g)
        if group.num_rows == 0:  # pyarrow reads no page of it (writers leave its data_page_offset 0)
            continue
        for i, name in enumerate(names):
            if name not in REQUIRED_COLUMNS:
                continue
            chunk = group.column(i)
            # Where pyarrow starts the chunk: its dictionary page, where the footer places one before the data.
            start = chunk.data_page_offset
            if chunk.has_dictionary_page and 0 < chunk.dictionary_page_offset < start:
                start = chunk.dictionary_page_offset
            try:
                size += chunk_pages(data, start, chunk.total_compressed_size).uncompressed_bytes
            except MalformedPage as error:
                raise DataError(path, f"cannot read the parquet (truncated or corrupt?): row group {g}, column "
                                      f"{name}: {error}") from error
    return size


def _first_flagged_row(column, flags_of) -> tuple[int, object] | None:
    """The first row of the dictionary-encoded ``column`` (no nulls) whose value ``flags_of`` flags, and that value
    (the dictionary's scalar), or None. ``flags_of(dictionary)`` is a (K,) bool array over a chunk's dictionary:
    only the dictionaries are looked at, so a value repeated on every row costs its length once."""
    offset = 0
    for chunk in column.chunks:
        flagged = np.flatnonzero(flags_of(chunk.dictionary))
        if len(flagged):
            rows = np.flatnonzero(np.isin(chunk.indices.to_numpy(zero_copy_only=False), flagged))
            if len(rows):  # a dictionary may hold a value that no row uses
                row = int(rows[0])
                return offset + row, chunk.dictionary[chunk.indices[row].as_py()]
        offset += len(chunk)
    return None


def _check_string_lengths(path: Path, name: str, column) -> None:
    """Refuse a value of the dictionary-encoded ``column`` longer than ``MAX_STRING_CHARS``, naming its first row."""
    import pyarrow.compute as pc

    def measure(values):
        length_of = pc.utf8_length if _is_text(values.type) else pc.binary_length
        return length_of(values).to_numpy(zero_copy_only=False)

    found = _first_flagged_row(column, lambda values: measure(values) > MAX_STRING_CHARS)
    if found is not None:
        row, value = found
        length = len(value.as_py())  # characters of a string, bytes of a binary value: as measured
        raise DataError(path, f"row {row}: {name} of {length} characters; at most {MAX_STRING_CHARS}")


def _check_no_nul(path: Path, name: str, column) -> None:
    """Refuse a value of the dictionary-encoded string ``column`` (track_id, object_type, scenario_id) that holds a
    NUL character, naming its first row and the value. The values are kept in numpy string arrays (the scene's and
    the cache's), which drop trailing NULs: a track "AV\\x00" was read as a second ego "AV", silently, and two ids
    "7" and "7\\x00" became one."""
    import pyarrow.compute as pc

    found = _first_flagged_row(
        column, lambda values: pc.match_substring(values, "\x00").to_numpy(zero_copy_only=False)
    )
    if found is not None:
        row, value = found
        label = name.replace("_", " ")
        article = "an" if label[0] in "aeiou" else "a"
        raise DataError(path, f"row {row}: {name} {value.as_py()!r} holds a NUL character (\\u0000), which "
                              f"{article} {label} cannot hold")


def _is_text(arrow_type) -> bool:
    import pyarrow as pa

    return pa.types.is_string(arrow_type) or pa.types.is_large_string(arrow_type)


# --- map ---------------------------------------------------------------------------------------------------------
class MapContentError(DataError):
    """A map JSON entry that is not as AV2 writes it: ``loc`` is its place in the JSON (section, entry key, field,
    point, coordinate), ``detail`` what is wrong there; the message says both after the file."""

    def __init__(self, path: object, loc: tuple, detail: str):
        self.loc, self.detail = tuple(loc), detail
        super().__init__(path, f"{'.'.join(map(str, self.loc))}: {detail}" if self.loc else detail)

    def __reduce__(self):
        return (type(self), (self.path, self.loc, self.detail), self.__dict__)


#: A map JSON's sections (in av2's ``from_json``) -> their entries' point lists and the fewest points each needs.
#: A lane boundary or crossing edge of one point is read (av2's pivot arc); an empty one failed deep in the nearby
#: test with an IndexError. A drivable area is a polygon: at least 3 points.
MAP_SECTION_LINES = {
    "lane_segments": {"left_lane_boundary": 1, "right_lane_boundary": 1},
    "pedestrian_crossings": {"edge1": 1, "edge2": 1},
    "drivable_areas": {"area_boundary": 3},
}


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _point_problem(point, axes: tuple[str, ...], bound: float | None) -> tuple[tuple, str] | None:
    """Where (the axis, or nothing) and what is wrong with a map point: an object of finite numbers ``axes``, of
    magnitude at most ``bound`` where one is given (past it, a point was ``inf`` in the scene's float32 map)."""
    if not isinstance(point, dict):
        return (), f"is {_json_kind(point)}, not a point object"
    for axis in ("x", "y", "z"):
        if axis not in point:
            if axis in axes:
                return (), f"has no {axis!r}"
            continue  # a session's z may be left out, but is a number where given
        value = point[axis]
        if not _is_number(value):
            return (axis,), f"is {value!r}, not a number"
        if not math.isfinite(value):
            return (axis,), f"is {value!r}, not a finite number"
        if bound is not None and abs(value) > bound:
            return (axis,), OutOfBounds(0, axis, float(value), bound).problem
    return None


def _json_kind(value) -> str:
    """What JSON calls ``value``'s type (the message is read by whoever wrote the JSON, not by a Python reader)."""
    kinds = {dict: "an object", list: "a list", str: "a string", bool: "a boolean", type(None): "null"}
    return next((name for kind, name in kinds.items() if isinstance(value, kind)), "a number")


def _line_problem(line, fewest: int, axes: tuple[str, ...], bound: float | None) -> tuple[tuple, str] | None:
    if not isinstance(line, list):
        return (), f"is {_json_kind(line)}, not a list of points"
    if len(line) < fewest:
        return (), ("has no points" if not line else f"has {len(line)} point(s); at least {fewest} are needed")
    for index, point in enumerate(line):
        found = _point_problem(point, axes, bound)
        if found is not None:
            return (index, *found[0]), found[1]
    return None


def map_json_problem(vector_data, as_av2_reads: bool = True) -> tuple[tuple, str] | None:
    """The first place in a parsed AV2 map JSON that is not as AV2 writes it, and what is wrong there (None when
    none): ``(("lane_segments", "7", "left_lane_boundary", 0, "x"), "is 'a', not a number")``.

    Parameters
    ----------
    as_av2_reads : the map as av2's ``ArgoverseStaticMap.from_json`` reads it: ``drivable_areas`` required, points
        of ``x``, ``y`` and ``z`` within :data:`~datamodules.bounds.MAX_COORDINATE_M`, integer ids. False: only what
        a session's map takes (its lanes' boundaries and its crossings' edges, whose points' ``z`` may be left out;
        the bounds are the request model's).
    """
    if not isinstance(vector_data, dict):
        return (), f"the map is {_json_kind(vector_data)}, not an object of lane_segments, pedestrian_crossings ..."
    axes = ("x", "y", "z") if as_av2_reads else ("x", "y")
    for section, lines in MAP_SECTION_LINES.items():
        required = section == "lane_segments" or (as_av2_reads and section == "drivable_areas")
        if section not in vector_data:
            if required:
                return (section,), "is missing"
            continue
        if not as_av2_reads and section == "drivable_areas":
            continue  # a session does not read them
        entries = vector_data[section]
        if not isinstance(entries, dict):
            return (section,), f"is {_json_kind(entries)}, not an object of entries by id"
        seen_ids: dict = {}
        for key, entry in entries.items():
            found = _entry_problem(entry, lines, axes, as_av2_reads)
            if found is not None:
                return (section, key, *found[0]), found[1]
            if entry["id"] in seen_ids:  # av2 keys its objects by id: one of the two was silently dropped
                return (section, key, "id"), f"{entry['id']!r} is also the id of entry {seen_ids[entry['id']]!r}"
            seen_ids[entry["id"]] = key
    return None


def _entry_problem(entry, lines: dict, axes: tuple[str, ...], as_av2_reads: bool) -> tuple[tuple, str] | None:
    if not isinstance(entry, dict):
        return (), f"is {_json_kind(entry)}, not an object"
    if "id" not in entry:
        return (), "has no 'id'"
    entry_id = entry["id"]
    if as_av2_reads and not (isinstance(entry_id, int) and not isinstance(entry_id, bool)):
        return ("id",), f"is {entry_id!r}, not an integer"
    if not as_av2_reads and not isinstance(entry_id, (int, str)):
        return ("id",), f"is {_json_kind(entry_id)}, not an integer or a string"
    for name, fewest in lines.items():
        if name not in entry:
            return (), f"has no {name!r}"
        found = _line_problem(entry[name], fewest, axes, MAX_COORDINATE_M if as_av2_reads else None)
        if found is not None:
            return (name, *found[0]), found[1]
    return None


def _av2_object(path: Path, section: str, key, build, entry):
    """``build(entry)`` (an av2 ``from_dict``), a :class:`MapContentError` at the entry when av2 refuses a field
    the geometry check does not read (a missing ``lane_type``, an unknown ``LaneMarkType`` ...)."""
    try:
        return build(entry)
    except KeyError as error:
        raise MapContentError(path, (section, key), f"has no {error.args[0]!r}") from error
    except ValueError as error:  # av2's enums: "'FOO' is not a valid LaneType"
        raise MapContentError(path, (section, key), str(error)) from error


def _static_map_from_json_data(path: Path, vector_data: dict):
    """The body of :meth:`ArgoverseStaticMap.from_json` (av2 0.3.x) on the JSON already parsed (by orjson: ~8x
    faster than ``json``, half of ``from_json``'s time) and checked by :func:`map_json_problem`.

    Every object is built by av2's own constructors (``LaneSegment.from_dict`` ...), exactly as ``from_json`` does.
    """
    from av2.map.drivable_area import DrivableArea
    from av2.map.lane_segment import LaneSegment
    from av2.map.map_api import ArgoverseStaticMap
    from av2.map.pedestrian_crossing import PedestrianCrossing

    def build(section, cls):
        entries = vector_data.get(section, {}).items()
        return {entry["id"]: _av2_object(path, section, key, cls.from_dict, entry) for key, entry in entries}

    return ArgoverseStaticMap(
        log_id=path.stem.split("log_map_archive_")[1],
        vector_drivable_areas=build("drivable_areas", DrivableArea),
        vector_lane_segments=build("lane_segments", LaneSegment),
        vector_pedestrian_crossings=build("pedestrian_crossings", PedestrianCrossing),
        raster_drivable_area_layer=None,
        raster_roi_layer=None,
        raster_ground_height_layer=None,
    )


try:
    import orjson as _orjson  # noqa: F401

    HAVE_ORJSON = True
except ImportError:  # pragma: no cover - orjson is optional
    HAVE_ORJSON = False


def _parse_map_json(path: Path, data: bytes, fast: bool):
    """The map JSON's content; a DataError naming the position of a syntax error once (orjson's error is a
    ``json.JSONDecodeError`` already: wrapped in another, its text said a second, wrong position)."""
    try:
        if fast and HAVE_ORJSON:
            import orjson

            return orjson.loads(data)
        return json.loads(data.decode("utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise _map_text_error(path, data, error) from error


def _map_text_error(path: Path, data: bytes, error: ValueError) -> DataError:
    """What is wrong with map text that a parser refused: a UTF-16 or UTF-32 file, which av2's ``json.load`` reads
    but JSON (RFC 8259 8.1) and the server's JSON text do not (it was "truncated or corrupt?" with orjson and "not
    UTF-8 text at byte 0" with json), bytes that are not UTF-8 (the first named, with either parser), or a syntax
    error at its position."""
    encoding = utf16_or_32(data)
    if encoding is not None:
        return DataError(path, f"cannot read the map JSON: it is {encoding.upper()} text, and JSON is UTF-8 "
                               f"(RFC 8259 8.1): save it as UTF-8")
    try:  # orjson says "str is not valid UTF-8 ... (char 0)" wherever the byte is: json's decode names it
        data.decode("utf-8")
    except UnicodeDecodeError as bad:
        return DataError(path, f"cannot read the map JSON: not UTF-8 text at byte {bad.start}")
    hint = ""
    if data[error.pos : error.pos + 9].lstrip(b"-").startswith((b"NaN", b"Infinity")):
        hint = " (NaN and Infinity are not JSON numbers)"
    return DataError(path, f"cannot read the map JSON (truncated or corrupt?): {error}{hint}")


def load_static_map(map_path: str | Path, fast: bool = True):
    """The scenario's ``ArgoverseStaticMap``, with failures as :class:`DataError` (a :class:`MapContentError`
    naming the entry, field and point of content that is not as AV2 writes it).

    ``fast`` (and orjson installed): av2's ``from_json`` construction with a faster JSON parser (same objects);
    otherwise :meth:`ArgoverseStaticMap.from_json` itself (on content that passed the same checks).
    """
    from av2.map.map_api import ArgoverseStaticMap

    path = Path(map_path)
    if not path.is_file():
        raise DataError(path, f"map JSON (log_map_archive_<id>.json) not found{_named_by_another_id(path)}")
    try:
        data = path.read_bytes()
    except OSError as error:
        raise DataError(path, f"cannot read the map JSON: {error.strerror or error}") from error
    # A leading byte-order mark is ignored (RFC 8259 8.1), as av2's from_json (json.load of bytes) and the server's
    # upload ignore it: the fast parser and json.loads of decoded text refused it.
    vector_data = _parse_map_json(path, without_bom(data), fast)
    found = map_json_problem(vector_data)
    if found is not None:
        raise MapContentError(path, *found)
    if fast and HAVE_ORJSON:
        static_map = _static_map_from_json_data(path, vector_data)
    else:
        try:
            static_map = ArgoverseStaticMap.from_json(path)
        except (KeyError, ValueError) as error:  # a field av2 reads that map_json_problem does not (lane_type ...)
            _static_map_from_json_data(path, vector_data)  # the same constructors, entry by entry: names the entry
            raise DataError(path, f"not an AV2 map JSON: {error}") from error
    return static_map


def _interp_arc_padded(points: np.ndarray, lengths: np.ndarray, num: int) -> np.ndarray:
    """av2's :func:`av2.geometry.interpolate.interp_arc` for many polylines at once.

    ``points`` (K, M, D) padded polylines of ``lengths`` (K,) >= 2 points; returns (K, num, D). Same arithmetic as
    av2 (chordal parameterization, ``np.digitize`` bins, the same end clamping), vectorized over K.
    """
    k, m, _ = points.shape
    seg_valid = np.arange(m - 1)[None, :] < (lengths - 1)[:, None]
    chord = np.where(seg_valid, np.linalg.norm(np.diff(points, axis=1), axis=-1), 0.0)
    total = chord.sum(axis=1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        chord = chord / total
    cumarc = np.zeros((k, m))
    cumarc[:, 1:] = np.cumsum(chord, axis=1)
    cumarc = np.where(np.arange(m)[None, :] < lengths[:, None], cumarc, np.inf)
    eq = np.linspace(0.0, 1.0, num)
    # np.digitize(eq, cumarc) == number of bins <= eq, for increasing bins.
    tbins = (cumarc[:, None, :] <= eq[None, :, None]).sum(axis=-1)
    n = lengths[:, None]
    tbins = np.where((tbins <= 0) | (eq[None, :] <= 0), 1, tbins)
    tbins = np.where((tbins >= n) | (eq[None, :] >= 1), n - 1, tbins)
    rows = np.arange(k)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (eq[None, :] - cumarc[rows, tbins - 1]) / chord[rows, tbins - 1]
    s = np.nan_to_num(s, nan=0.0, posinf=0.0, neginf=0.0)  # degenerate (zero-length) polylines
    anchors = points[rows, tbins - 1]
    return anchors + (points[rows, tbins] - anchors) * s[..., None]


def _interp_arc_lines(lines: list[np.ndarray], num: int) -> np.ndarray:
    """:func:`_interp_arc_padded` of ``lines`` (N_i, D) of any lengths >= 2: (K, num, D). Padded in groups of
    lengths within a factor of two, so that time and memory go with the points given rather than with the number of
    lines times the longest (one boundary of 10,000 points among 2,000 short ones once took 40 s and 2 GB)."""
    lengths = np.array([len(line) for line in lines], dtype=np.int64)
    out = np.empty((len(lines), num, lines[0].shape[1]))
    group = np.ceil(np.log2(lengths)).astype(np.int64)  # lengths in (2^(g-1), 2^g]
    for g in np.unique(group):
        members = np.flatnonzero(group == g)
        padded, padded_lengths = _pad([lines[i] for i in members])
        out[members] = _interp_arc_padded(padded, padded_lengths, num)
    return out


def _pad(lines: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    lengths = np.array([len(line) for line in lines], dtype=np.int64)
    dim = lines[0].shape[1]
    padded = np.zeros((len(lines), int(lengths.max()), dim))
    flat = np.concatenate(lines, axis=0)
    rows = np.repeat(np.arange(len(lines)), lengths)
    cols = np.arange(len(flat)) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    padded[rows, cols] = flat
    # Repeat the last point into the padding so that gathers past the end stay finite.
    last = padded[np.arange(len(lines)), lengths - 1]
    pad_mask = np.arange(padded.shape[1])[None, :] >= lengths[:, None]
    padded[pad_mask] = np.repeat(last, padded.shape[1] - lengths, axis=0)
    return padded, lengths


def _xyz(polyline) -> np.ndarray:
    """(N, 3) points of an av2 ``Polyline`` (its ``.xyz``, without one array per waypoint)."""
    return np.array([(p.x, p.y, p.z) for p in polyline.waypoints], dtype=np.float64).reshape(-1, 3)


@dataclass
class MapPolylines:
    """Map polylines near a query point, in the dataset frame, with where each came from (for checks)."""

    polylines: list[np.ndarray] = field(default_factory=list)  # (N_i, 2) each
    types: list[int] = field(default_factory=list)  # PolylineType
    source_ids: list[int] = field(default_factory=list)  # lane segment or pedestrian crossing id
    lane_ids: list[int] = field(default_factory=list)  # the nearby lane segments, av2 order
    crossing_ids: list[int] = field(default_factory=list)  # the nearby pedestrian crossings


def map_polylines(
    static_map, center: np.ndarray, radius_m: float, include_lane_boundaries: bool = True
) -> MapPolylines:
    """Centerlines (and boundaries) of the lanes and edges of the crossings near ``center``, av2's definition.

    A lane is nearby exactly when ``static_map.get_nearby_lane_segments(center, radius_m)`` returns it (L-infinity
    norm on both boundaries resampled at 50 points); crossings use the same test on their two edges.
    """
    lanes = list(static_map.vector_lane_segments.values())
    crossings = list(static_map.vector_pedestrian_crossings.values())
    return nearby_map_polylines(
        [(_xyz(lane.left_lane_boundary), _xyz(lane.right_lane_boundary)) for lane in lanes],
        [(_xyz(crossing.edge1), _xyz(crossing.edge2)) for crossing in crossings],
        center,
        radius_m,
        include_lane_boundaries,
        lane_ids=[int(lane.id) for lane in lanes],
        crossing_ids=[int(crossing.id) for crossing in crossings],
    )


def _box_distances(lines: list[np.ndarray], center: np.ndarray) -> np.ndarray:
    """(N,) the L-infinity distance from ``center`` (2,) to the bounding box of each of ``lines`` (N_i >= 1, 2) (0
    inside it), for all lines at once."""
    starts = np.cumsum([0] + [len(line) for line in lines[:-1]])
    flat = np.concatenate(lines)
    low, high = np.minimum.reduceat(flat, starts), np.maximum.reduceat(flat, starts)
    return np.maximum(np.maximum(low - center, center - high), 0.0).max(axis=1)


def nearby_lines(lines: list[np.ndarray], center: np.ndarray, radius_m: float) -> np.ndarray:
    """(N,) bool: av2's nearby test for each line (N_i, 2 or 3): resampled at 50 points by arc length in 2D, some
    point lies within ``radius_m`` of ``center`` by the L-infinity norm (a line of one point is tested as it is)."""
    if not lines:
        return np.zeros(0, dtype=bool)
    # The test is in 2D: z is dropped first, so that lines with and without z can be tested together.
    lines = [np.asarray(line, dtype=np.float64)[:, :2] for line in lines]
    center = np.asarray(center, dtype=np.float64).reshape(-1)[:2]
    regular = np.array([len(line) >= 2 for line in lines])
    near = np.zeros(len(lines), dtype=bool)
    # A resampled point lies on its line's segments, so within the box of its points: a line whose box is radius_m
    # or more away (with a metre for rounding) cannot be near, and is not resampled. A session's frame once
    # resampled every line of its map, near or not (a million points: 0.3 s of every frame).
    candidates = np.flatnonzero(regular)
    if len(candidates):
        candidates = candidates[_box_distances([lines[i] for i in candidates], center) < radius_m + BOX_MARGIN_M]
    if len(candidates):
        resampled = _interp_arc_lines([lines[i] for i in candidates], NEARBY_INTERP_POINTS)
        near[candidates] = (np.abs(resampled - center).max(axis=-1).min(axis=-1)) < radius_m
    for i in np.flatnonzero(~regular):
        near[i] = np.abs(lines[i][0] - center).max() < radius_m
    return near


def lane_centerlines(boundaries: list[tuple[np.ndarray, np.ndarray]]) -> list[np.ndarray]:
    """av2's lane centerline (:meth:`ArgoverseStaticMap.get_lane_segment_centerline`: both boundaries resampled at
    10 points by 3D arc length, averaged) of each (left, right) pair, as (10, 2); vectorized over the lanes."""
    from av2.geometry.interpolate import compute_midpoint_line

    out: list[np.ndarray | None] = [None] * len(boundaries)
    regular = [i for i, (left, right) in enumerate(boundaries) if len(left) >= 2 and len(right) >= 2]
    if regular:
        sides = [np.asarray(boundaries[i][side], np.float64) for side in (0, 1) for i in regular]
        resampled = _interp_arc_lines(sides, CENTERLINE_POINTS)
        mid = (resampled[: len(regular)] + resampled[len(regular) :]) / 2.0
        for j, i in enumerate(regular):
            out[i] = mid[j, :, :2]
    for i, (left, right) in enumerate(boundaries):
        if out[i] is None:  # a boundary of one point: av2's pivot arc
            centerline, _ = compute_midpoint_line(np.asarray(left), np.asarray(right), CENTERLINE_POINTS)
            out[i] = centerline[:, :2]
    return out


def nearby_map_polylines(
    lanes: list[tuple[np.ndarray, np.ndarray]],
    crossings: list[tuple[np.ndarray, np.ndarray]],
    center: np.ndarray,
    radius_m: float,
    include_lane_boundaries: bool = True,
    lane_ids: list[int] | None = None,
    crossing_ids: list[int] | None = None,
) -> MapPolylines:
    """The extractor's map rule on raw lines: lanes as (left, right) boundaries and crossings as (edge1, edge2),
    each (N_i, 2 or 3) in the dataset frame, in the map's order.

    A lane or crossing is nearby when one of its two lines passes :func:`nearby_lines`. Each nearby lane gives its
    :func:`lane_centerlines` centerline and, with ``include_lane_boundaries``, its boundaries; each nearby crossing
    its two edges. The serving process runs this same function on JSON requests.
    """
    out = MapPolylines()
    lane_ids = list(range(len(lanes))) if lane_ids is None else lane_ids
    crossing_ids = list(range(len(crossings))) if crossing_ids is None else crossing_ids
    lines = [line for pair in (*lanes, *crossings) for line in pair]
    if not lines:
        return out
    near_line = nearby_lines(lines, center, radius_m)
    near = near_line[0::2] | near_line[1::2]
    near_lanes = np.flatnonzero(near[: len(lanes)])
    near_crossings = np.flatnonzero(near[len(lanes) :])
    centerlines = lane_centerlines([lanes[i] for i in near_lanes])
    for i, centerline in zip(near_lanes, centerlines):
        lane_id = int(lane_ids[i])
        out.lane_ids.append(lane_id)
        out.polylines.append(centerline)
        out.types.append(int(PolylineType.LANE_CENTERLINE))
        out.source_ids.append(lane_id)
        if include_lane_boundaries:
            for line in lanes[i]:
                out.polylines.append(np.asarray(line)[:, :2])
                out.types.append(int(PolylineType.LANE_BOUNDARY))
                out.source_ids.append(lane_id)
    for i in near_crossings:
        crossing_id = int(crossing_ids[i])
        out.crossing_ids.append(crossing_id)
        for line in crossings[i]:
            out.polylines.append(np.asarray(line)[:, :2])
            out.types.append(int(PolylineType.CROSSWALK))
            out.source_ids.append(crossing_id)
    return out


# --- the scene ---------------------------------------------------------------------------------------------------
def observed_in_window(valid: np.ndarray, num_history_steps: int) -> np.ndarray:
    """(N,) bool: the tracks of a ``(N, 110)`` validity grid with a row in the observation window
    ``[49 - num_history_steps + 1, 49]``: the scene's agents."""
    return valid[:, PRESENT_INDEX - num_history_steps + 1 : PRESENT_INDEX + 1].any(axis=1)


def extract_scenario(
    scenario_dir: str | Path,
    *,
    num_history_steps: int = 40,
    num_future_steps: int = 60,
    map_radius_m: float = 150.0,
    max_polyline_points: int = 20,
    include_lane_boundaries: bool = True,
    include_drivable_area: bool = True,
    tracks: Av2Tracks | None = None,
) -> SceneArrays:
    """One AV2 scenario folder to its scene (see the module docstring for the rules).

    Parameters
    ----------
    tracks : the folder's parquet already read by :func:`read_tracks` (the server reads an upload once, with its
        bounds); None reads it here.
    include_drivable_area : the off-road metric's drivable-area polygons. The encoder does not read them, and the
        server leaves them out: padded to the longest ring, a map of many small rings and one long one costs GBs.

    Raises
    ------
    DataError
        On any bad input: the message names the file and the problem.
    """
    if not 1 <= num_history_steps <= PRESENT_INDEX + 1:
        raise ValueError(f"num_history_steps must be in [1, {PRESENT_INDEX + 1}] for AV2, got {num_history_steps}")
    if not 1 <= num_future_steps <= MAX_FUTURE_STEPS:
        raise ValueError(f"num_future_steps must be in [1, {MAX_FUTURE_STEPS}] for AV2, got {num_future_steps}")
    scenario_dir = Path(scenario_dir)
    parquet_path, map_path = scenario_files(scenario_dir)
    if not map_path.is_file():  # before the parquet read: a cheap check first
        raise DataError(map_path, f"map JSON (log_map_archive_<id>.json) not found{_named_by_another_id(map_path)}")
    if tracks is None:
        tracks = read_tracks(parquet_path)
    if tracks.scenario_id != scenario_dir.name:
        raise DataError(
            parquet_path, f"scenario_id {tracks.scenario_id!r} does not match its folder {scenario_dir.name!r}"
        )

    ego = np.flatnonzero(tracks.track_ids == EGO_TRACK_ID)
    if len(ego) == 0:
        raise DataError(parquet_path, f"empty scene: no ego track {EGO_TRACK_ID!r}")
    if not tracks.valid[ego[0], PRESENT_INDEX]:
        raise DataError(parquet_path, f"the ego track {EGO_TRACK_ID!r} is not observed at the present step {PRESENT_INDEX}")

    keep_idx = np.flatnonzero(observed_in_window(tracks.valid, num_history_steps))
    ego_index = int(np.searchsorted(keep_idx, ego[0]))
    valid = tracks.valid[keep_idx]
    has_future = bool(tracks.valid[:, PRESENT_INDEX + 1 :].any())
    scored = np.isin(tracks.category[keep_idx], SCORED_CATEGORIES) & valid[:, PRESENT_INDEX]
    if has_future:
        scored &= valid[:, PRESENT_INDEX + 1 : PRESENT_INDEX + 1 + num_future_steps].all(axis=1)

    static_map = load_static_map(map_path)
    ego_xy = tracks.states[ego[0], PRESENT_INDEX, :2]
    try:
        lines = map_polylines(static_map, ego_xy, map_radius_m, include_lane_boundaries)
        # The off-road rate's drivable area: av2's own drivable-area polygons (AV2 records no agent sizes, so the
        # boxes take the class defaults).
        areas = static_map.get_scenario_vector_drivable_areas() if include_drivable_area else []
        drivable = [np.asarray(area.xyz[:, :2], dtype=np.float64) for area in areas]
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as error:
        # map_json_problem has checked what these read: an error here is ours, not the map's; said without the
        # exception's name (a client reads it), and the traceback is chained for the server's log.
        raise DataError(map_path, f"malformed map content: {error}") from error

    try:
        return make_scene(
            scenario_id=tracks.scenario_id,
            track_ids=tracks.track_ids[keep_idx],
            states=tracks.states[keep_idx],
            valid=valid,
            agent_type=tracks.object_type[keep_idx],
            scored_mask=scored,
            ego_index=ego_index,
            present_index=PRESENT_INDEX,
            num_history_steps=num_history_steps,
            num_future_steps=num_future_steps,
            polylines=lines.polylines,
            polyline_types=lines.types,
            # Already cropped above with av2's nearby rule; whole lines are kept.
            map_radius_m=float("inf"),
            max_polyline_points=max_polyline_points,
            has_future=has_future,
            drivable_polygons=drivable,
        )
    except ValueError as error:
        raise DataError(parquet_path, str(error)) from error


@dataclass(frozen=True)
class Av2Extractor:
    """The picklable extractor the cache runs: a scenario :class:`Source` to its one scene."""

    num_history_steps: int = 40
    num_future_steps: int = 60
    map_radius_m: float = 150.0
    max_polyline_points: int = 20
    include_lane_boundaries: bool = True

    def __call__(self, source: Source) -> list[SceneArrays]:
        return [
            extract_scenario(
                source.path,
                num_history_steps=self.num_history_steps,
                num_future_steps=self.num_future_steps,
                map_radius_m=self.map_radius_m,
                max_polyline_points=self.max_polyline_points,
                include_lane_boundaries=self.include_lane_boundaries,
            )
        ]


# --- test and benchmark tooling ----------------------------------------------------------------------------------
def write_scenario_copy(source_dir: str | Path, dest_split_dir: str | Path, scenario_id: str | None = None, edit=None) -> Path:
    """Copy an AV2 scenario folder into ``dest_split_dir/<scenario_id>/`` under AV2's naming, optionally edited.

    The parquet is rewritten with pyarrow (its ``scenario_id`` column set to the new id); ``edit``, if given, maps
    the ``pyarrow.Table`` to the table to write (drop columns, truncate tracks ...). The map JSON is copied as is.
    Returns the new scenario folder.
    """
    import shutil

    import pyarrow as pa
    import pyarrow.parquet as pq

    source_dir = Path(source_dir)
    parquet_path, map_path = scenario_files(source_dir)
    scenario_id = scenario_id or source_dir.name
    dest = Path(dest_split_dir) / scenario_id
    dest.mkdir(parents=True, exist_ok=True)
    table = pq.read_table(parquet_path)
    if "scenario_id" in table.column_names:
        column = table.column_names.index("scenario_id")
        table = table.set_column(column, "scenario_id", pa.array([scenario_id] * table.num_rows, pa.string()))
    if edit is not None:
        table = edit(table)
    new_parquet, new_map = scenario_files(dest)
    pq.write_table(table, new_parquet)
    shutil.copyfile(map_path, new_map)
    return dest
