"""Reading and validating the inD recording files (``XX_tracks.csv``, ``XX_tracksMeta.csv``, ``XX_recordingMeta.csv``).

The layout and the columns are those of the real download (``shared/data/IND_FORMAT.md``). The tracks are read with
pyarrow's multi-threaded CSV reader, only the columns the loader needs; every problem is a
:class:`datamodules.errors.DataError` that names the file and, where there is one, the data row (``row 1`` is the
first line after the header, i.e. file line 2).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv

from datamodules.errors import DataError
from datamodules.vocabulary import AgentType

#: inD ``class`` values and the shared vocabulary they map to.
CLASS_TO_AGENT_TYPE = {
    "car": AgentType.VEHICLE,
    "truck_bus": AgentType.BUS,
    "pedestrian": AgentType.PEDESTRIAN,
    "bicycle": AgentType.CYCLIST,
}

#: Every column of each file, in the order of the real files.
RECORDING_META_COLUMNS = (
    "recordingId", "locationId", "frameRate", "speedLimit", "weekday", "startTime", "duration", "numTracks",
    "numVehicles", "numVRUs", "latLocation", "lonLocation", "xUtmOrigin", "yUtmOrigin", "orthoPxToMeter",
)  # fmt: skip
TRACKS_META_COLUMNS = (
    "recordingId", "trackId", "initialFrame", "finalFrame", "numFrames", "width", "length", "class",
)  # fmt: skip
TRACKS_COLUMNS = (
    "recordingId", "trackId", "frame", "trackLifetime", "xCenter", "yCenter", "heading", "width", "length",
    "xVelocity", "yVelocity", "xAcceleration", "yAcceleration", "lonVelocity", "latVelocity", "lonAcceleration",
    "latAcceleration",
)  # fmt: skip

#: The columns the loader reads (and so requires); the others may be absent.
REQUIRED_RECORDING_META = ("recordingId", "locationId", "frameRate", "xUtmOrigin", "yUtmOrigin")
REQUIRED_TRACKS_META = ("trackId", "initialFrame", "finalFrame", "class")
REQUIRED_TRACKS = ("trackId", "frame", "xCenter", "yCenter", "heading", "xVelocity", "yVelocity")
_TRACK_FLOATS = ("xCenter", "yCenter", "heading", "xVelocity", "yVelocity")

#: Location folders under ``maps/lanelets`` per ``locationId``, first match wins (one release misspells
#: ``construction``; which location-1 recordings use the construction map is not in the files, so it is a setting).
DEFAULT_LOCATION_FOLDERS: dict[int, tuple[str, ...]] = {
    1: ("01_bendplatz", "01_bendplatz_construction", "01_bendplatz_constuction"),
    2: ("02_frankenburg",),
    3: ("03_heckstrasse",),
    4: ("04_aseag",),
}

_FILE_RE = re.compile(r"^(\d+)_tracks\.csv$")


@dataclass(frozen=True)
class RecordingFiles:
    recording_id: int
    tracks: Path
    tracks_meta: Path
    recording_meta: Path


def recording_files(data_dir: str | Path) -> list[RecordingFiles]:
    """The recordings under ``data_root/data``, sorted by id; a recording with a missing file is a DataError."""
    data_dir = Path(data_dir)
    out = []
    for path in sorted(data_dir.glob("*_tracks.csv")):
        match = _FILE_RE.match(path.name)
        if not match:
            continue
        prefix = match.group(1)
        files = RecordingFiles(
            int(prefix), path, data_dir / f"{prefix}_tracksMeta.csv", data_dir / f"{prefix}_recordingMeta.csv"
        )
        for other in (files.tracks_meta, files.recording_meta):
            if not other.exists():
                raise DataError(other, f"missing (recording {prefix} has {path.name} but not this file)")
        out.append(files)
    return sorted(out, key=lambda f: f.recording_id)


@dataclass
class RecordingMeta:
    recording_id: int
    location_id: int
    frame_rate: float
    x_utm_origin: float
    y_utm_origin: float
    lat_location: float = float("nan")
    lon_location: float = float("nan")
    ortho_px_to_meter: float = float("nan")
    duration: float = float("nan")
    speed_limit: float = float("nan")


@dataclass
class TracksMeta:
    track_id: np.ndarray  # (N,) int64
    initial_frame: np.ndarray  # (N,) int64
    final_frame: np.ndarray  # (N,) int64
    width: np.ndarray  # (N,) float64 (0 where absent)
    length: np.ndarray  # (N,) float64
    agent_type: np.ndarray  # (N,) int64 AgentType
    class_name: np.ndarray  # (N,) str


@dataclass
class Tracks:
    """Rows of ``XX_tracks.csv`` sorted by (trackId, frame), as float64/int64 columns."""

    track_id: np.ndarray  # (R,) int64
    frame: np.ndarray  # (R,) int64
    x: np.ndarray
    y: np.ndarray
    heading_deg: np.ndarray
    vx: np.ndarray
    vy: np.ndarray

    @property
    def num_rows(self) -> int:
        return int(self.frame.shape[0])


def _header(path: Path) -> list[str]:
    try:
        with open(path, "r", newline="") as handle:
            line = handle.readline()
    except OSError as error:
        raise DataError(path, f"cannot read: {error}") from None
    if not line.strip():
        raise DataError(path, "empty file (no header row)")
    return [c.strip() for c in line.rstrip("\r\n").split(",")]


def _check_columns(path: Path, header: list[str], required: tuple[str, ...]) -> None:
    missing = [c for c in required if c not in header]
    if missing:
        raise DataError(path, f"header (line 1) is missing column(s) {missing}; found {header}")


def _read_csv(path: Path, columns: tuple[str, ...], types: dict[str, pa.DataType]) -> pa.Table:
    header = _header(path)
    _check_columns(path, header, columns)
    convert = pacsv.ConvertOptions(
        include_columns=list(columns),
        column_types={k: v for k, v in types.items() if k in columns},
        strings_can_be_null=False,
    )
    try:
        return pacsv.read_csv(path, convert_options=convert)
    except (pa.ArrowInvalid, pa.ArrowTypeError) as error:
        # pyarrow names the column but not the row: find it (only on this failure path) and name it.
        located = _locate_bad_value(path, columns, types)
        raise DataError(path, located or f"unreadable value: {error}") from None


def _first_failing_cast(values: pa.Array, dtype: pa.DataType) -> int | None:
    """Index of the first value of ``values`` (strings) that does not convert to ``dtype``; None if all do.

    A binary search over prefixes: O(log n) vectorised casts instead of a Python loop over a million rows.
    """

    def converts(array: pa.Array) -> bool:
        try:
            pc.cast(array, dtype)
        except (pa.ArrowInvalid, pa.ArrowTypeError, pa.ArrowNotImplementedError):
            return False
        return True

    if converts(values):
        return None
    low, high = 0, len(values) - 1  # the prefix [0, high] fails; find the shortest such prefix
    while low < high:
        middle = (low + high) // 2
        if converts(values.slice(0, middle + 1)):
            low = middle + 1
        else:
            high = middle
    return low


def _locate_bad_value(path: Path, columns: tuple[str, ...], types: dict[str, pa.DataType]) -> str | None:
    """The row, line, column and value of the first value of ``path`` that pyarrow cannot convert."""
    as_text = pacsv.ConvertOptions(
        include_columns=list(columns), column_types={name: pa.string() for name in columns}, strings_can_be_null=True
    )
    try:
        table = pacsv.read_csv(path, convert_options=as_text)
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        return None
    for name in columns:
        if name not in types:
            continue
        values = table.column(name).combine_chunks()
        row = _first_failing_cast(values, types[name])
        if row is not None:
            return (
                f"row {row + 1} (line {row + 2}): unreadable value {values[row].as_py()!r} in column {name!r} "
                f"(expected {types[name]})"
            )
    return None


def _first_null_row(column: pa.ChunkedArray) -> int:
    mask = column.is_null().to_numpy(zero_copy_only=False)
    return int(np.argmax(mask))


def _numeric(path: Path, table: pa.Table, name: str, dtype) -> np.ndarray:
    column = table.column(name)
    if column.null_count:
        row = _first_null_row(column)
        raise DataError(path, f"row {row + 1} (line {row + 2}): missing or NaN value in column {name!r}")
    values = column.to_numpy().astype(dtype, copy=False)
    if values.dtype.kind == "f":
        bad = ~np.isfinite(values)
        if bad.any():
            row = int(np.argmax(bad))
            raise DataError(path, f"row {row + 1} (line {row + 2}): non-finite value in column {name!r}")
    return values


def read_recording_meta(path: str | Path) -> RecordingMeta:
    """Read ``XX_recordingMeta.csv`` (one row). ``weekday`` and ``startTime`` are not parsed."""
    path = Path(path)
    header = _header(path)
    _check_columns(path, header, REQUIRED_RECORDING_META)
    wanted = tuple(
        c
        for c in REQUIRED_RECORDING_META
        + ("latLocation", "lonLocation", "orthoPxToMeter", "duration", "speedLimit")
        if c in header
    )
    table = _read_csv(path, wanted, {c: pa.float64() for c in wanted})
    if table.num_rows != 1:
        raise DataError(path, f"expected exactly one data row, found {table.num_rows}")
    value = {c: float(_numeric(path, table, c, np.float64)[0]) for c in REQUIRED_RECORDING_META}
    extra = {}
    for c in ("latLocation", "lonLocation", "orthoPxToMeter", "duration", "speedLimit"):
        if c in table.column_names and table.column(c).null_count == 0:
            extra[c] = float(table.column(c).to_numpy()[0])
    if value["frameRate"] <= 0:
        raise DataError(path, f"row 1 (line 2): frameRate must be positive, got {value['frameRate']}")
    return RecordingMeta(
        recording_id=int(value["recordingId"]),
        location_id=int(value["locationId"]),
        frame_rate=value["frameRate"],
        x_utm_origin=value["xUtmOrigin"],
        y_utm_origin=value["yUtmOrigin"],
        lat_location=extra.get("latLocation", float("nan")),
        lon_location=extra.get("lonLocation", float("nan")),
        ortho_px_to_meter=extra.get("orthoPxToMeter", float("nan")),
        duration=extra.get("duration", float("nan")),
        speed_limit=extra.get("speedLimit", float("nan")),
    )


def read_tracks_meta(path: str | Path) -> TracksMeta:
    """Read ``XX_tracksMeta.csv``; an unknown ``class`` or inconsistent frames is a DataError naming the row."""
    path = Path(path)
    header = _header(path)
    cols = REQUIRED_TRACKS_META + tuple(c for c in ("width", "length", "numFrames") if c in header)
    table = _read_csv(
        path,
        cols,
        {
            "trackId": pa.int64(),
            "initialFrame": pa.int64(),
            "finalFrame": pa.int64(),
            "numFrames": pa.int64(),
            "width": pa.float64(),
            "length": pa.float64(),
            "class": pa.string(),
        },
    )
    track_id = _numeric(path, table, "trackId", np.int64)
    initial = _numeric(path, table, "initialFrame", np.int64)
    final = _numeric(path, table, "finalFrame", np.int64)
    classes = np.asarray(table.column("class").to_pylist(), dtype=object)
    agent_type = np.empty(len(classes), dtype=np.int64)
    for row, name in enumerate(classes):
        kind = CLASS_TO_AGENT_TYPE.get(str(name).strip())
        if kind is None:
            raise DataError(
                path, f"row {row + 1} (line {row + 2}): unknown class {name!r}; expected one of "
                f"{sorted(CLASS_TO_AGENT_TYPE)}"
            )
        agent_type[row] = int(kind)
    bad = final < initial
    if bad.any():
        row = int(np.argmax(bad))
        raise DataError(path, f"row {row + 1} (line {row + 2}): finalFrame {final[row]} < initialFrame {initial[row]}")
    if "numFrames" in table.column_names:
        num = _numeric(path, table, "numFrames", np.int64)
        bad = num != final - initial + 1
        if bad.any():
            row = int(np.argmax(bad))
            raise DataError(
                path, f"row {row + 1} (line {row + 2}): numFrames {num[row]} != finalFrame - initialFrame + 1 "
                f"({final[row] - initial[row] + 1})"
            )
    uniq, counts = np.unique(track_id, return_counts=True)
    if (counts > 1).any():
        dup = uniq[counts > 1][0]
        row = int(np.argmax(track_id == dup))
        raise DataError(path, f"row {row + 1} (line {row + 2}): duplicate trackId {dup}")
    zeros = np.zeros(len(track_id))
    width = _numeric(path, table, "width", np.float64) if "width" in table.column_names else zeros
    length = _numeric(path, table, "length", np.float64) if "length" in table.column_names else zeros
    return TracksMeta(track_id, initial, final, width, length, agent_type, classes.astype(str))


def read_tracks(path: str | Path) -> Tracks:
    """Read ``XX_tracks.csv`` (only :data:`REQUIRED_TRACKS`), sorted by (trackId, frame).

    Raises
    ------
    DataError
        Missing columns, unparsable values, NaNs, duplicate frames or a gap in a track's frames; the message names
        the file and the data row (as it is in the file).
    """
    path = Path(path)
    types = {c: pa.float64() for c in _TRACK_FLOATS}
    types.update(trackId=pa.int64(), frame=pa.int64())
    table = _read_csv(path, REQUIRED_TRACKS, types)
    track_id = _numeric(path, table, "trackId", np.int64)
    frame = _numeric(path, table, "frame", np.int64)
    floats = {c: _numeric(path, table, c, np.float64) for c in _TRACK_FLOATS}
    if track_id.size == 0:
        raise DataError(path, "no data rows")
    # Real files are sorted by track then frame; sort only when they are not (keeping the file's row numbers).
    order = None
    same = track_id[1:] == track_id[:-1]
    if (track_id[1:] < track_id[:-1]).any() or (same & (frame[1:] < frame[:-1])).any():
        order = np.lexsort((frame, track_id))
        track_id, frame = track_id[order], frame[order]
        floats = {c: v[order] for c, v in floats.items()}
        same = track_id[1:] == track_id[:-1]
    step = frame[1:] - frame[:-1]
    bad = same & (step != 1)
    if bad.any():
        i = int(np.argmax(bad)) + 1
        row = int(order[i]) if order is not None else i
        what = "duplicate frame" if step[i - 1] == 0 else f"gap in frames ({frame[i - 1]} -> {frame[i]})"
        raise DataError(path, f"row {row + 1} (line {row + 2}): {what} in track {track_id[i]}")
    if (frame < 0).any():
        i = int(np.argmax(frame < 0))
        row = int(order[i]) if order is not None else i
        raise DataError(path, f"row {row + 1} (line {row + 2}): negative frame {frame[i]}")
    return Tracks(
        track_id=track_id,
        frame=frame,
        x=floats["xCenter"],
        y=floats["yCenter"],
        heading_deg=floats["heading"],
        vx=floats["xVelocity"],
        vy=floats["yVelocity"],
    )


def track_bounds(tracks: Tracks) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per track in ``tracks``: (track ids, first row, first frame, last frame)."""
    starts = np.flatnonzero(np.r_[True, tracks.track_id[1:] != tracks.track_id[:-1]])
    ends = np.r_[starts[1:], tracks.num_rows] - 1
    return tracks.track_id[starts], starts, tracks.frame[starts], tracks.frame[ends]


def check_against_meta(tracks_path: Path, tracks: Tracks, meta_path: Path, meta: TracksMeta) -> np.ndarray:
    """Check every track's frames against tracksMeta; return each track's row in ``meta`` (in track order)."""
    ids, starts, first, last = track_bounds(tracks)
    index = {int(t): i for i, t in enumerate(meta.track_id)}
    rows = np.empty(len(ids), dtype=np.int64)
    for k, tid in enumerate(ids):
        row = index.get(int(tid))
        if row is None:
            raise DataError(
                tracks_path, f"row {int(starts[k]) + 1} (line {int(starts[k]) + 2}): track {tid} is not in {meta_path.name}"
            )
        if first[k] != meta.initial_frame[row] or last[k] != meta.final_frame[row]:
            raise DataError(
                meta_path,
                f"row {row + 1} (line {row + 2}): track {tid} spans frames {meta.initial_frame[row]}.."
                f"{meta.final_frame[row]} but {tracks_path.name} has frames {first[k]}..{last[k]}",
            )
        rows[k] = row
    return rows
