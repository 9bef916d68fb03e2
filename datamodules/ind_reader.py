"""Reading and validating levelX recording files (``XX_tracks.csv``, ``XX_tracksMeta.csv``, ``XX_recordingMeta.csv``).

One reader for the levelX family, inD, rounD, exiD and highD: what differs between them (column names, classes,
where the map lives, highD's corner positions and downward y) is data, a :class:`LevelXFormat` per dataset
(:mod:`datamodules.levelx_formats`), and every function takes one (inD's by default).

The layout and the columns are those of the real download (``shared/data/IND_FORMAT.md``, ``LEVELX_FORMAT.md``).
The tracks are read with
pyarrow's multi-threaded CSV reader, only the columns the loader needs; every problem is a
:class:`datamodules.errors.DataError` that names the file and, where there is one, the data row (``row 1`` is the
first line after the header, i.e. file line 2).
"""

from __future__ import annotations

import csv
import io
import re
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv

from datamodules.bounds import MAX_COORDINATE_M, MAX_SPEED_MPS, first_out_of_bounds, first_size_problem
from datamodules.errors import DataError
from datamodules.levelx_formats import IND, LevelXFormat

#: inD ``class`` values and the shared vocabulary they map to.
CLASS_TO_AGENT_TYPE = IND.class_map

#: Every column of each inD file, in the order of the real files (rounD's are the same; exiD appends columns).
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

#: Optional recordingMeta values, parsed leniently (exiD's encoding of "no speed limit" is unverified); the format's
#: :attr:`~datamodules.levelx_formats.LevelXFormat.track_count_column` is read with them.
_OPTIONAL_RECORDING_META = ("latLocation", "lonLocation", "orthoPxToMeter", "duration", "speedLimit")

#: The frame rates a recording's ``frameRate`` may have (Hz). Every levelX recording is at 25 Hz (IND_FORMAT.md,
#: LEVELX_FORMAT.md); the bounds are those of cameras filming traffic: below 1 fps a car moves tens of metres between
#: frames (nothing to interpolate on the 10 Hz grid), and no drone camera films faster than 240 fps. A value outside
#: them is corrupt: 1e9 made every recording a few grid steps long, so it yielded no scene and said nothing.
FRAME_RATE_RANGE_HZ = (1.0, 240.0)

#: How far (a fraction either way) the frame rate that a recording's tracks imply may lie from its ``frameRate``
#: however many tracks move: the tracks' own rate (:func:`frame_rate_from_motion`) is within 0.6 % of the true one on
#: every generated recording (inD, rounD, exiD, highD; seeds 0-2, 10 s and 60 s; 3 cm of white position noise too),
#: and a tracker's velocities are smoothed (lxd-io's highD sample, the first frames of two tracks, moves 10 % less than
#: its velocities say, but a median over a recording is mostly mid-track).
FRAME_RATE_MARGIN = 0.05
#: How far one track's own rate may lie from the recording's: single tracks of the generated recordings imply 0.86 to
#: 1.18 times the true rate (curving, braking, a track's ends). The tolerance is ``1 + FRAME_RATE_MARGIN +
#: TRACK_RATE_SPREAD / sqrt(moving tracks)``: a factor 1.25 on one track (a factor 2 or 10 is still refused), 1.15 on
#: four, 1.10 on sixteen, so 30 Hz for 25 (a factor 1.2, every time 20 % off) is refused wherever two tracks move.
TRACK_RATE_SPREAD = 0.2
#: Frames over which a track's displacement is compared with its speed (0.2 s at 25 Hz): over one frame a slow
#: pedestrian's step is a few centimetres, and position noise lengthens it (3 cm of white noise made the one-frame
#: estimate 18 % slow on a generated inD recording, mostly pedestrians); over five the noise is a fifth as large next
#: to the step (0.6 % there) and a turn bends nothing (chord = arc to 0.1 %).
RATE_BASELINE_FRAMES = 5
#: Slower baselines (m/s) carry no rate: a standing vehicle's motion is its position noise, not its velocity.
MIN_RATE_SPEED_MPS = 1.0
#: Fewer moving baselines than this (about two seconds of one agent) are too few to tell a rate: the check is skipped.
MIN_RATE_STEPS = 50
#: The most baselines the frame-rate check looks at (every k-th of a recording's).
MAX_RATE_STEPS = 100_000
#: Seconds a recording's tracks may outlast its ``duration`` (which end of a frame it counts is not in the notes); a
#: ``frameRate`` too low makes them outlast it by its factor (25 for 30 Hz: a 120 s recording spans 144 s).
DURATION_SLACK_S = 1.0

#: Rows at least this fast (m/s) have a direction of travel that their heading follows (forwards, or backwards when
#: reversing): the heading-unit check (:func:`heading_unit`) looks at them alone, as a standing agent's velocity is
#: its position noise.
HEADING_CHECK_SPEED_MPS = 2.0
#: A row tells the unit only where its value read as degrees and read as radians point at least this far apart
#: (degrees): below it, either reading is the other to within a tracker's heading noise. Traffic along +x is such a
#: case for most rows (0.02 rad is 0.02 deg or 1.1 deg), but not for all: -0.07 rad (a car 4 deg to the right of +x)
#: is -0.07 deg or -4 deg, and written as 6.21 rad (a 0..2 pi column) it is 6.2 deg.
HEADING_READINGS_DIFFER_DEG = 2.0
#: A reading agrees with a moving row's direction of travel where they are at most this far apart (degrees); a row
#: that neither reading agrees with (a car reversing) says nothing about the unit.
HEADING_AGREES_DEG = 20.0
#: Fewer telling rows than this (0.4 s of one agent at 25 Hz) cannot tell the unit.
HEADING_MIN_VOTES = 10
#: The share of the telling rows on which one reading must be the nearer to the direction of travel for it to win:
#: on a closed-form scene it is every row; the rest is left to rows whose heading is off their velocity (sideslip, a
#: tracker's smoothing) by more than the two readings differ.
HEADING_MAJORITY = 0.8

#: Location folders under ``maps/lanelets`` per inD ``locationId``, first match wins.
DEFAULT_LOCATION_FOLDERS: dict[int, tuple[str, ...]] = IND.folders


def required_recording_meta(fmt: LevelXFormat) -> tuple[str, ...]:
    cols = (fmt.recording_id_column, "locationId", "frameRate")
    if fmt.utm_origin:
        cols += ("xUtmOrigin", "yUtmOrigin")
    if fmt.lane_markings:
        cols += ("upperLaneMarkings", "lowerLaneMarkings")
    return cols


def required_tracks_meta(fmt: LevelXFormat) -> tuple[str, ...]:
    return (fmt.track_id_column, "initialFrame", "finalFrame", "class")


def required_tracks(fmt: LevelXFormat) -> tuple[str, ...]:
    cols = (fmt.track_id_column, "frame", fmt.x_column, fmt.y_column)
    if fmt.heading_column:
        cols += (fmt.heading_column,)
    cols += ("xVelocity", "yVelocity")
    if fmt.corner_position:
        cols += ("width", "height")
    return cols


#: The inD columns the loader reads (and so requires); the others may be absent.
REQUIRED_RECORDING_META = required_recording_meta(IND)
REQUIRED_TRACKS_META = required_tracks_meta(IND)
REQUIRED_TRACKS = required_tracks(IND)

#: The name of any of a recording's three files: its prefix is the recording's id.
_RECORDING_FILE_RE = re.compile(r"^(\d+)_(?:tracks|tracksMeta|recordingMeta)\.csv$")


def file_recording_id(path: str | Path) -> int | None:
    """The recording id that a recording file's name gives (7 for ``07_tracks.csv``), or None for another name."""
    match = _RECORDING_FILE_RE.match(Path(path).name)
    return int(match.group(1)) if match else None


def recording_id_column(fmt: LevelXFormat, kind: str) -> str | None:
    """The column of ``kind``'s file (``tracks``, ``tracksMeta`` or ``recordingMeta``) that holds the recording's id,
    or None where it has none (highD's tracks files: their ``id`` is the track's)."""
    if kind != "recordingMeta" and fmt.recording_id_column == fmt.track_id_column:
        return None
    return fmt.recording_id_column


def _check_recording_id(path: Path, table: pa.Table, column: str | None) -> None:
    """A DataError naming the first row whose recording id is not the one of the file's name.

    A renamed file, or one of another recording's (a mixed-up or concatenated download), was read as this recording:
    its scenes carried the name's id and were cut into that recording's time blocks. Nothing is checked for a file
    without the column (uniD's columns are unverified, LEVELX_FORMAT.md) or whose name is not ``XX_<kind>.csv``.
    """
    expected = file_recording_id(path)
    if expected is None or column is None or column not in table.column_names:
        return
    ids = _numeric(path, table, column, np.float64)
    bad = ids != expected
    if bad.any():
        row = int(np.argmax(bad))
        raise DataError(
            path, f"row {row + 1} (line {row + 2}): {column} {ids[row]:g}, but the file name {path.name} says "
            f"recording {expected}: the file belongs to another recording (renamed, or mixed up with another "
            f"download); rename it, or download the recording again"
        )


def _with_recording_id(header: list[str], columns: tuple[str, ...], column: str | None) -> tuple[str, ...]:
    """``columns`` plus the recording-id ``column`` where the header has it (and it is not among them already)."""
    return columns + ((column,) if column and column in header and column not in columns else ())


def _read_recording_csv(
    path: Path, kind: str, header: list[str], columns: tuple[str, ...], types: dict[str, pa.DataType],
    fmt: LevelXFormat,
) -> pa.Table:
    """``columns`` of a recording's ``kind`` file (``tracks`` or ``tracksMeta``) as ``types``, with its recording-id
    column where the header has one, checked against the file's name (:func:`_check_recording_id`)."""
    recording_column = recording_id_column(fmt, kind)
    columns = _with_recording_id(header, columns, recording_column)
    if recording_column:
        types = {**types, recording_column: pa.float64()}  # a float: only compared with the file name's id
    table = _read_csv(path, columns, types)
    _check_recording_id(path, table, recording_column)
    return table


@dataclass(frozen=True)
class RecordingFiles:
    recording_id: int
    tracks: Path
    tracks_meta: Path
    recording_meta: Path


def recording_files(data_dir: str | Path) -> list[RecordingFiles]:
    """The recordings under ``data_root/data``, sorted by id: every ``XX`` that names one of its three files
    (``XX_tracks.csv``, ``XX_tracksMeta.csv``, ``XX_recordingMeta.csv``).

    A recording that lacks one of them is still listed: reading it raises the DataError
    (:func:`check_recording_files`), so that ``skip_bad`` skips that recording alone. Listed by its tracks files
    alone, a download that lost the biggest file of a recording left it out without a word.
    """
    data_dir = Path(data_dir)
    prefixes = {match.group(1) for path in data_dir.glob("*.csv") if (match := _RECORDING_FILE_RE.match(path.name))}
    _check_one_prefix_per_recording(data_dir, prefixes)
    out = [
        RecordingFiles(
            int(prefix), data_dir / f"{prefix}_tracks.csv", data_dir / f"{prefix}_tracksMeta.csv",
            data_dir / f"{prefix}_recordingMeta.csv",
        )
        for prefix in sorted(prefixes)
    ]  # fmt: skip
    return sorted(out, key=lambda f: f.recording_id)


def _check_one_prefix_per_recording(data_dir: Path, prefixes: set[str]) -> None:
    """A DataError naming the files of a recording id that two prefixes give (``7_tracks.csv`` and
    ``07_tracks.csv``). Each prefix was listed as a recording of its own with the same id: the recording's scenes
    were extracted twice and could land in two splits."""
    by_id: dict[int, list[str]] = {}
    for prefix in sorted(prefixes):
        by_id.setdefault(int(prefix), []).append(prefix)
    for recording_id, named in sorted(by_id.items()):
        if len(named) > 1:
            names = sorted(
                path.name for path in data_dir.glob("*.csv")
                if (match := _RECORDING_FILE_RE.match(path.name)) and match.group(1) in named
            )  # fmt: skip
            raise DataError(
                data_dir, f"recording {recording_id} is named by {len(named)} prefixes "
                f"({', '.join(repr(p) for p in named)}): {', '.join(names)}; keep one set of files per recording "
                f"(remove or rename the others)"
            )


def check_recording_files(files: tuple[Path, ...]) -> None:
    """A DataError for the first of a recording's ``files`` (tracks, tracksMeta, recordingMeta) that does not exist,
    naming those it has."""
    present = [path.name for path in files if path.exists()]
    for path in files:
        if not path.exists():
            raise DataError(
                path, f"missing (recording {path.name.split('_')[0]} has {', '.join(present)} but not this file)"
            )


@dataclass
class RecordingMeta:
    recording_id: int
    location_id: int
    frame_rate: float
    x_utm_origin: float = 0.0
    y_utm_origin: float = 0.0
    lat_location: float = float("nan")
    lon_location: float = float("nan")
    ortho_px_to_meter: float = float("nan")
    duration: float = float("nan")
    speed_limit: float = float("nan")
    #: The format's track count (``numTracks``; highD's ``numVehicles``): NaN where absent or not a number.
    num_tracks: float = float("nan")
    #: highD: lane-marking y values (metres, in the file's downward y), upper and lower carriageway.
    upper_lane_markings: tuple[float, ...] = ()
    lower_lane_markings: tuple[float, ...] = ()


@dataclass
class TracksMeta:
    track_id: np.ndarray  # (N,) int64
    initial_frame: np.ndarray  # (N,) int64
    final_frame: np.ndarray  # (N,) int64
    width: np.ndarray  # (N,) float64 (0 where absent)
    length: np.ndarray  # (N,) float64
    agent_type: np.ndarray  # (N,) int64 AgentType
    class_name: np.ndarray  # (N,) str, lower case


@dataclass
class Tracks:
    """Rows of ``XX_tracks.csv`` sorted by (track, frame), as float64/int64 columns, box centres in a y-up frame."""

    track_id: np.ndarray  # (R,) int64
    frame: np.ndarray  # (R,) int64
    x: np.ndarray
    y: np.ndarray
    heading_deg: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    #: (R,) int64: each row's data row in the file (0-based) where the reader sorted them (highD's files are sorted by
    #: frame); None when row i is the file's row i.
    file_rows: np.ndarray | None = None

    @property
    def num_rows(self) -> int:
        return int(self.frame.shape[0])

    def file_row(self, i: int) -> int:
        """The file's data row (0-based) of row ``i``."""
        return int(i if self.file_rows is None else self.file_rows[i])


#: A line break as pyarrow reads one: ``\n``, ``\r\n`` or a lone ``\r`` (Excel for Mac's "CSV (Macintosh)").
_LINE_BREAK = re.compile(rb"\r\n|\r|\n")


#: The most bytes read looking for the header's line break: a levelX or INTERACTION header is under 1 KB, and a file
#: without a break in its first MiB (zero-filled by a copy that never finished, binary, compressed) is no CSV file.
MAX_HEADER_BYTES = 1 << 20
#: pyarrow's CSV block (its ``ReadOptions.block_size`` default): a row longer than it cannot be read.
CSV_BLOCK_BYTES = 1 << 20


def _first_line(handle, limit: int | None = None) -> bytes:
    """Line 1 of a binary file open at its start, with its line break (none if the file is that one line, or if
    none comes in the first ``limit`` bytes: then at least that many are returned); the file is left at the start
    of line 2. ``readline`` knows only ``\n``: it read a file of ``\r`` breaks whole."""
    data = bytearray()
    while True:
        chunk = handle.read(1 << 16)
        # Search the new bytes alone (and a "\r" that ended the last read): searching from the start each time was
        # quadratic, 40 s for a 20 MB file without a break.
        start = max(0, len(data) - 1)
        data += chunk
        match = _LINE_BREAK.search(data, start)
        # A "\r" that ends what was read may be the first half of "\r\n": read on to see.
        if match and (match.end() < len(data) or data.endswith(b"\n") or not chunk):
            handle.seek(match.end())
            return bytes(data[: match.end()])
        if not chunk or (limit is not None and len(data) >= limit):
            return bytes(data)


def clipped(text: str, limit: int = 80) -> str:
    """``repr`` of ``text``, cut to its first ``limit`` characters and followed by its length where it is longer: an
    error quotes a damaged file's value, which may be megabytes long."""
    if len(text) <= limit:
        return repr(text)
    return f"{text[:limit]!r}... ({len(text)} characters)"


def _header(path: Path) -> list[str]:
    """The column names of line 1, parsed as CSV (quotes allowed), stripped, a UTF-8 byte-order mark dropped."""
    try:
        with open(path, "rb") as handle:
            raw = _first_line(handle, MAX_HEADER_BYTES)
    except OSError as error:
        raise DataError(path, f"cannot read: {error}") from None
    if len(raw) >= MAX_HEADER_BYTES and not raw.endswith((b"\n", b"\r")):
        raise DataError(
            path, f"line 1 (the header) has no line break in its first {MAX_HEADER_BYTES} bytes (it begins "
            f"{raw[:8].decode('latin-1')!r}): no CSV file of this dataset (zero-filled, binary or compressed?); "
            f"download the file again"
        )
    try:
        line = raw.decode("utf-8-sig")
    except UnicodeDecodeError as error:
        raise DataError(path, f"header (line 1) is not UTF-8 text (byte {error.start}: {raw[error.start:error.start + 1]!r})") from None
    if not line.strip():
        raise DataError(path, "empty file (no header row)")
    if not raw.endswith((b"\n", b"\r")):
        # The file is one line without a break: a download cut inside its header, whose last name may be cut short
        # (pyarrow said "Could not skip initial 1 rows", or the names after the cut were missing columns).
        _check_ends_with_newline(path, 0)
    try:
        return [c.strip() for c in next(csv.reader([line.rstrip("\r\n")]))]
    except csv.Error as error:  # a name of more than 128 KiB (a zero-filled or binary start)
        raise DataError(path, f"header (line 1) is not a CSV line ({error}) (it begins {line[:8]!r})") from None


def _check_columns(path: Path, header: list[str], required: tuple[str, ...]) -> None:
    missing = [c for c in required if c not in header]
    if missing:
        found = "[" + ", ".join(clipped(name) for name in header) + "]"  # a damaged header's names may be long
        hint = _separator_hint(header, missing)
        raise DataError(path, f"header (line 1) is missing column(s) {missing}; found {found}{hint}")


def _separator_hint(header: list[str], missing: list[str]) -> str:
    """Why the columns are missing where the header is one field that another separator splits into them: a file
    saved by a spreadsheet in a locale whose list separator is ';' (German Excel), or tab-separated."""
    if len(header) != 1:
        return ""
    for separator, name in ((";", "';'"), ("\t", "tab")):
        if set(missing) <= {field.strip() for field in header[0].split(separator)}:
            return f" (one field: the file is {name}-separated, as a spreadsheet may save it; the readers need ',')"
    return ""


def _check_unique_columns(path: Path, header: list[str], columns: tuple[str, ...]) -> None:
    """A DataError for a column to be read that the header names twice: pyarrow silently read the first, whichever
    of them holds the data."""
    for name in columns:
        fields = [i + 1 for i, c in enumerate(header) if c == name]
        if len(fields) > 1:
            raise DataError(
                path, f"header (line 1) names column {name!r} {len(fields)} times (fields {fields}), so which holds "
                f"its values is ambiguous; rename or remove the others"
            )


def _read_options(header: list[str], use_threads: bool = True) -> pacsv.ReadOptions:
    # pyarrow is given the header as _header read it, so that a name padded with spaces or behind a byte-order mark
    # is the same column for both.
    return pacsv.ReadOptions(column_names=header, skip_rows=1, use_threads=use_threads)


def _read_csv(path: Path, columns: tuple[str, ...], types: dict[str, pa.DataType]) -> pa.Table:
    header = _header(path)
    _check_columns(path, header, columns)
    _check_unique_columns(path, header, columns)
    convert = pacsv.ConvertOptions(
        include_columns=list(columns),
        column_types={k: v for k, v in types.items() if k in columns},
        strings_can_be_null=False,
    )
    try:
        table = pacsv.read_csv(path, read_options=_read_options(header), convert_options=convert)
    except (pa.ArrowInvalid, pa.ArrowTypeError) as error:
        # pyarrow names the column but not the row: find it (only on this failure path) and name it.
        located = (
            _locate_overlong_line(path)
            or _locate_bad_row(path, header)
            or _locate_bad_value(path, header, columns, types)
        )
        raise DataError(path, located or f"unreadable value: {error}") from None
    _check_ends_with_newline(path, table.num_rows)
    _check_quotes_end_on_their_line(path, table.num_rows)
    return table


def _check_quotes_end_on_their_line(path: Path, num_rows: int) -> None:
    """A DataError when a quote joined lines: pyarrow reads a quoted value across line breaks, so one stray ``"``
    (a hand edit, a cut line) swallowed the rows after it into one value in a file of more than one 1 MB block: 8,226
    of a generated rounD file's 19,993 rows, fourteen whole tracks, were gone without a word. A file without a quote
    in its data lines costs a scan for the character (0.02-0.05 s against 1.5 s to read a 150 MB tracks file)."""
    with open(path, "rb") as handle:
        _first_line(handle)  # the header may be quoted: _header parses it on its own
        if not any(b'"' in chunk for chunk in iter(lambda: handle.read(1 << 22), b"")):
            return
        handle.seek(0)
        _first_line(handle)
        first_quote, lines = None, 0
        # Universal newlines: lines end as pyarrow ends them (latin-1 decodes any byte, and keeps '"' as it is).
        text = io.TextIOWrapper(handle, encoding="latin-1", newline=None)
        for number, line in enumerate(text, start=2):
            if line == "\n":  # pyarrow skips empty lines
                continue
            lines += 1
            if first_quote is None and '"' in line:
                first_quote = number
    if lines != num_rows:
        raise DataError(
            path, f"line {first_quote}: a '\"' here (or after) opens a quoted value that runs past the end of its "
            f"line, so {lines - num_rows} of the file's {lines} data lines were read into it and lost; remove the "
            f"stray quote"
        )


def _check_ends_with_newline(path: Path, num_rows: int) -> None:
    """A DataError when ``path`` does not end with a line break: its last line may be cut inside a number.

    A partial download cut inside the last value has every field and parses, with a wrong value (0.0101 for
    0.01016015136165888). The real files end with a newline (rounD's recordingMeta, INTERACTION's test tracks), so
    the file is refused rather than its last row dropped: only the user can tell a cut file from one saved without
    its final newline, and a dropped row would then be data lost.
    """
    with open(path, "rb") as handle:
        handle.seek(0, 2)
        size = handle.tell()
        handle.seek(max(0, size - 4096))
        tail = handle.read()
        if tail.endswith((b"\n", b"\r")):
            return
        handle.seek(0)
        # Only on this failure path: count the lines to name the last one.
        line = 1 + _count_line_breaks(handle)
    text = tail[max(tail.rfind(b"\n"), tail.rfind(b"\r")) + 1 :][-60:].decode("utf-8", "replace")
    where = f"row {num_rows} (line {line})" if num_rows else f"line {line} (the header)"
    raise DataError(
        path, f"{where}: the file ends inside this line, without a newline, so its last value may be cut short (a "
        f"partial download?): {text!r}; download the file again, or, if it is complete, end it with a newline"
    )


def _count_line_breaks(handle) -> int:
    """The line breaks (:data:`_LINE_BREAK`) from the position of a binary file to its end."""
    count, pending_cr = 0, False
    for chunk in iter(lambda: handle.read(1 << 20), b""):
        if pending_cr and chunk.startswith(b"\n"):
            chunk = chunk[1:]  # the second half of a "\r\n" cut between two chunks, counted with its "\r"
        count += len(_LINE_BREAK.findall(chunk))
        pending_cr = chunk.endswith(b"\r")
    return count


def _locate_overlong_line(path: Path) -> str | None:
    """The first line longer than pyarrow's block (:data:`CSV_BLOCK_BYTES`), which it cannot read ("straddling object
    straddles two block boundaries", without a row): a zero-filled region of a copy that never finished."""
    line, length, begins = 1, 0, b""
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            start = 0
            while True:
                # A "\r\n" cut between two chunks counts as two breaks: at worst the line is named one too late.
                match = _LINE_BREAK.search(chunk, start)
                end = match.start() if match else len(chunk)
                begins = begins or chunk[start : start + 8]
                length += end - start
                if length > CSV_BLOCK_BYTES:
                    return (
                        f"line {line} is longer than {CSV_BLOCK_BYTES} bytes (it begins {begins.decode('latin-1')!r}): "
                        f"no row of this dataset is (a zero-filled or corrupt region?); download the file again"
                    )
                if match is None:
                    break
                line, length, begins, start = line + 1, 0, b"", match.end()
    return None


def _locate_bad_row(path: Path, header: list[str]) -> str | None:
    """The file line and field count of the first row with another number of fields than the header (a truncated
    file's last line, a stray delimiter)."""
    bad: list = []

    def record(row) -> str:
        bad.append(row)
        return "skip"

    parse = pacsv.ParseOptions(invalid_row_handler=record)
    as_bytes = pacsv.ConvertOptions(column_types={name: pa.binary() for name in header})
    try:
        # One thread: only then does pyarrow know the rows' numbers.
        read = _read_options(header, use_threads=False)
        pacsv.read_csv(path, read_options=read, parse_options=parse, convert_options=as_bytes)
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        pass
    if not bad:
        return None
    row = bad[0]
    # pyarrow counts the rows it read, skipped header line included: its number is the file line.
    where = f"line {row.number}" if row.number is not None and row.number >= 1 else "a line"
    return (
        f"{where}: {row.actual_columns} fields where the header has {row.expected_columns} (truncated file?): "
        f"{row.text[:80]!r}"
    )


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


def _locate_bad_value(
    path: Path, header: list[str], columns: tuple[str, ...], types: dict[str, pa.DataType]
) -> str | None:
    """The row, line, column and value of the first value of ``path`` that pyarrow cannot convert (text that is
    not UTF-8 included)."""
    as_bytes = pacsv.ConvertOptions(
        include_columns=list(columns), column_types={name: pa.binary() for name in columns}, strings_can_be_null=True
    )
    try:
        table = pacsv.read_csv(path, read_options=_read_options(header), convert_options=as_bytes)
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        return None
    for name in columns:
        values = table.column(name).combine_chunks()
        row = _first_failing_cast(values, pa.string())
        if row is not None:
            value = values[row].as_py()
            quoted = repr(value) if len(value) <= 80 else f"{value[:80]!r}... ({len(value)} bytes)"
            return f"row {row + 1} (line {row + 2}): value {quoted} in column {name!r} is not UTF-8 text"
        if name not in types:
            continue
        text = values.cast(pa.string())
        row = _first_failing_cast(text, types[name])
        if row is not None:
            value = text[row].as_py()
            if value.strip() == name:
                # Two files joined with `cat` (each with its header): say so, not that a value is unreadable.
                return (
                    f"row {row + 1} (line {row + 2}): the header again ({name!r} in column {name!r}): two files were "
                    f"joined into one; split them, or remove this line if they are one recording's"
                )
            return (
                f"row {row + 1} (line {row + 2}): unreadable value {clipped(value)} in column {name!r} (expected "
                f"{types[name]})"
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


#: The largest whole number a float64 holds exactly, with all those below it: past it, ``2**53 + 1`` reads as
#: ``2**53``, so which integer the file meant is unknown.
MAX_EXACT_WHOLE = 2**53


def whole_numbers(path: Path, table: pa.Table, name: str) -> np.ndarray:
    """A column of integers (an id, a frame) read as float64, as int64.

    A whole-number float (``0.0``, as pandas writes an integer column that held a NaN) is its integer: it was
    refused as "unreadable value '0.0' ... (expected int64)". A fraction, or a value past :data:`MAX_EXACT_WHOLE`,
    is a DataError naming the row and column.

    Parameters
    ----------
    path : the file, for errors.
    table : the file's columns; ``name`` read as float64.
    name : the column.

    Returns
    -------
    (R,) int64 values.
    """
    values = _numeric(path, table, name, np.float64)
    fraction = values != np.round(values)
    if fraction.any():
        row = int(np.argmax(fraction))
        raise DataError(path, f"row {row + 1} (line {row + 2}): {name} must be a whole number, got {float(values[row])!r}")
    huge = np.abs(values) > MAX_EXACT_WHOLE
    if huge.any():
        row = int(np.argmax(huge))
        raise DataError(
            path, f"row {row + 1} (line {row + 2}): {name} {float(values[row]):g} is beyond +-2**53, past which the "
            f"file's number is not read exactly"
        )
    return values.astype(np.int64)


def _lenient_float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return float("nan")


def _markings(path: Path, name: str, text: str) -> tuple[float, ...]:
    """highD's ``;``-separated lane-marking y values (a trailing ``;`` is allowed).

    NaN, inf or a value past :data:`~datamodules.bounds.MAX_COORDINATE_M` passed the increasing check (NaN compares
    False) and became a lane line at NaN or inf in every scene; an empty value between two (``8.51;;16.43``) was
    skipped, merging two lanes without a word.
    """
    items = str(text).split(";")
    while len(items) > 1 and not items[-1].strip():
        items.pop()
    if not all(item.strip() for item in items):
        raise DataError(path, f"row 1 (line 2): {name} has an empty value between its ';'s, got {clipped(str(text))}")
    try:
        values = tuple(float(v) for v in items)
    except ValueError:
        problem = f"row 1 (line 2): {name} must be ';'-separated numbers, got {clipped(str(text))}"
        raise DataError(path, problem) from None
    if not all(abs(v) <= MAX_COORDINATE_M for v in values):  # False for NaN too
        raise DataError(
            path, f"row 1 (line 2): {name} must be finite y values within +-{MAX_COORDINATE_M:g} m, got "
            f"{clipped(str(text))}"
        )
    if len(values) < 2 or any(b <= a for a, b in zip(values, values[1:])):
        raise DataError(
            path, f"row 1 (line 2): {name} must hold at least two increasing y values, got {clipped(str(text))}"
        )
    return values


def read_recording_meta(path: str | Path, fmt: LevelXFormat = IND) -> RecordingMeta:
    """Read ``XX_recordingMeta.csv`` (one row). ``weekday`` and ``startTime`` are not parsed; the optional values
    (speed limit, duration, ...) become NaN where they are not numbers."""
    path = Path(path)
    header = _header(path)
    required = required_recording_meta(fmt)
    _check_columns(path, header, required)
    markings = ("upperLaneMarkings", "lowerLaneMarkings") if fmt.lane_markings else ()
    numeric = tuple(c for c in required if c not in markings)
    optional = tuple(c for c in _OPTIONAL_RECORDING_META + (fmt.track_count_column,) if c in header)
    types = {c: pa.float64() for c in numeric}
    types.update({c: pa.string() for c in optional + markings})
    table = _read_csv(path, numeric + optional + markings, types)
    if table.num_rows != 1:
        raise DataError(path, f"expected exactly one data row, found {table.num_rows}")
    value = {c: float(_numeric(path, table, c, np.float64)[0]) for c in numeric}
    extra = {c: _lenient_float(table.column(c)[0].as_py() or "") for c in optional}
    for name in (fmt.recording_id_column, "locationId"):
        if value[name] != round(value[name]):
            raise DataError(path, f"row 1 (line 2): {name} must be a whole number, got {value[name]}")
    _check_recording_id(path, table, recording_id_column(fmt, "recordingMeta"))
    low, high = FRAME_RATE_RANGE_HZ
    if not low <= value["frameRate"] <= high:
        raise DataError(
            path, f"row 1 (line 2): frameRate {value['frameRate']} is not a camera's frame rate in [{low:g}, "
            f"{high:g}] Hz (levelX records at 25 Hz)"
        )
    lanes = {}
    if fmt.lane_markings:
        lanes = {
            "upper_lane_markings": _markings(path, "upperLaneMarkings", table.column("upperLaneMarkings")[0].as_py()),
            "lower_lane_markings": _markings(path, "lowerLaneMarkings", table.column("lowerLaneMarkings")[0].as_py()),
        }
    return RecordingMeta(
        recording_id=int(value[fmt.recording_id_column]),
        location_id=int(value["locationId"]),
        frame_rate=value["frameRate"],
        x_utm_origin=value.get("xUtmOrigin", 0.0),
        y_utm_origin=value.get("yUtmOrigin", 0.0),
        lat_location=extra.get("latLocation", float("nan")),
        lon_location=extra.get("lonLocation", float("nan")),
        ortho_px_to_meter=extra.get("orthoPxToMeter", float("nan")),
        duration=extra.get("duration", float("nan")),
        speed_limit=extra.get("speedLimit", float("nan")),
        num_tracks=extra.get(fmt.track_count_column, float("nan")),
        **lanes,
    )


def read_tracks_meta(path: str | Path, fmt: LevelXFormat = IND) -> TracksMeta:
    """Read ``XX_tracksMeta.csv``; an unknown ``class`` or inconsistent frames is a DataError naming the row."""
    path = Path(path)
    header = _header(path)
    tid = fmt.track_id_column
    size_cols = tuple(dict.fromkeys(c for c in (fmt.width_column, fmt.length_column) if c in header))
    cols = required_tracks_meta(fmt) + size_cols + (("numFrames",) if "numFrames" in header else ())
    # Integers read as floats, so that a whole-number float (0.0) is its integer (whole_numbers).
    types = {tid: pa.float64(), "initialFrame": pa.float64(), "finalFrame": pa.float64(), "numFrames": pa.float64(),
             "class": pa.string()}  # fmt: skip
    types.update({c: pa.float64() for c in size_cols})
    table = _read_recording_csv(path, "tracksMeta", header, cols, types, fmt)
    track_id = whole_numbers(path, table, tid)
    initial = whole_numbers(path, table, "initialFrame")
    final = whole_numbers(path, table, "finalFrame")
    classes = np.asarray([str(c).strip().lower() for c in table.column("class").to_pylist()], dtype=object)
    class_map = fmt.class_map
    agent_type = np.empty(len(classes), dtype=np.int64)
    for row, name in enumerate(classes):
        kind = class_map.get(name)
        if kind is None:
            note = f" ({fmt.class_note})" if fmt.class_note else ""
            raise DataError(
                path, f"row {row + 1} (line {row + 2}): unknown class {clipped(table.column('class')[row].as_py())}; "
                f"expected one of {sorted(class_map)}{note}"
            )
        agent_type[row] = int(kind)
    bad = final < initial
    if bad.any():
        row = int(np.argmax(bad))
        raise DataError(path, f"row {row + 1} (line {row + 2}): finalFrame {final[row]} < initialFrame {initial[row]}")
    if "numFrames" in table.column_names:
        num = whole_numbers(path, table, "numFrames")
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
        raise DataError(path, f"row {row + 1} (line {row + 2}): duplicate {tid} {dup}")
    zeros = np.zeros(len(track_id))
    width = _numeric(path, table, fmt.width_column, np.float64) if fmt.width_column in size_cols else zeros
    length = _numeric(path, table, fmt.length_column, np.float64) if fmt.length_column in size_cols else zeros
    # A finite but corrupt size (1e308 m) was inf in every scene's agent_size; a negative one was read on as it is.
    problem = first_size_problem({fmt.width_column: width, fmt.length_column: length})
    if problem is not None:
        raise DataError(path, problem)
    return TracksMeta(track_id, initial, final, width, length, agent_type, classes.astype(str))


def _check_bounds(path: Path, floats: dict[str, np.ndarray], fmt: LevelXFormat) -> None:
    """A DataError naming the first row (in the file's order) whose position or velocity is past
    :mod:`datamodules.bounds` (finite but corrupt, 1e308 m, it would be ``inf`` in every scene that saw it), else
    the first whose size (highD's corner offsets) is (:func:`~datamodules.bounds.first_size_problem`)."""
    bounds = {fmt.x_column: MAX_COORDINATE_M, fmt.y_column: MAX_COORDINATE_M, "xVelocity": MAX_SPEED_MPS,
              "yVelocity": MAX_SPEED_MPS}  # fmt: skip
    found = first_out_of_bounds({c: (floats[c], bound) for c, bound in bounds.items() if c in floats})
    if found is not None:
        raise DataError(path, f"row {found.row + 1} (line {found.row + 2}): {found.problem}")
    problem = first_size_problem({c: floats[c] for c in ("width", "height") if c in floats})
    if problem is not None:
        raise DataError(path, problem)


def read_tracks(path: str | Path, fmt: LevelXFormat = IND) -> Tracks:
    """Read ``XX_tracks.csv`` (only :func:`required_tracks`), sorted by (track, frame).

    highD's rows are turned into the common convention here: the box centre ``(x + width/2, y + height/2)``, y and
    vy negated (the file's y points down), and a heading (it has none) of ``atan2(vy, vx)``, or, below 0.5 m/s,
    the direction of the track's mean x velocity.

    Raises
    ------
    DataError
        Missing columns, unparsable values, NaNs, duplicate frames or a gap in a track's frames, a heading column
        in radians or of a unit the tracks cannot tell (:func:`heading_unit`); the message names the file and the
        data row (as it is in the file).
    """
    path = Path(path)
    tid = fmt.track_id_column
    float_cols = tuple(c for c in required_tracks(fmt) if c not in (tid, "frame"))
    types = {c: pa.float64() for c in float_cols}
    types.update({tid: pa.float64(), "frame": pa.float64()})  # integers: whole_numbers
    table = _read_recording_csv(path, "tracks", _header(path), required_tracks(fmt), types, fmt)
    track_id = whole_numbers(path, table, tid)
    frame = whole_numbers(path, table, "frame")
    floats = {c: _numeric(path, table, c, np.float64) for c in float_cols}
    if track_id.size == 0:
        raise DataError(path, "no data rows")
    _check_bounds(path, floats, fmt)
    # Real files are sorted by track then frame (highD by frame); sort only when they are not (keeping the file's
    # row numbers).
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
    x, y = floats[fmt.x_column], floats[fmt.y_column]
    vx, vy = floats["xVelocity"], floats["yVelocity"]
    if fmt.corner_position:
        x, y = x + 0.5 * floats["width"], y + 0.5 * floats["height"]
    if fmt.y_down:
        y, vy = -y, -vy
    if fmt.heading_column:
        heading = floats[fmt.heading_column]
        _check_heading_in_degrees(path, fmt.heading_column, heading, vx, vy, order)
    else:
        starts = np.flatnonzero(np.r_[True, track_id[1:] != track_id[:-1]])
        mean_vx = np.add.reduceat(vx, starts) / np.diff(np.r_[starts, len(vx)])
        along = np.where(np.repeat(mean_vx, np.diff(np.r_[starts, len(vx)])) < 0, 180.0, 0.0)
        heading = np.where(np.hypot(vx, vy) >= 0.5, np.rad2deg(np.arctan2(vy, vx)), along)
    return Tracks(track_id=track_id, frame=frame, x=x, y=y, heading_deg=heading, vx=vx, vy=vy, file_rows=order)


def _angle_between_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| on the circle, in [0, 180] degrees."""
    return np.abs((a - b + 180.0) % 360.0 - 180.0)


class HeadingUnit(NamedTuple):
    """What a heading column's values and the velocity say about its unit (:func:`heading_unit`).

    ``unit`` is ``degrees``, ``radians``, ``either`` (the two readings agree on every row: the unit changes nothing)
    or ``ambiguous``; ``telling`` the rows (indices into the arrays given) that are fast, whose two readings differ
    by :data:`HEADING_READINGS_DIFFER_DEG` and agree with the direction of travel in at least one of them;
    ``radians_nearer`` which of them are nearer it read as radians; ``differing`` the rows, fast or not, whose two
    readings differ (the first one is the example an error names).
    """

    unit: str
    telling: np.ndarray
    radians_nearer: np.ndarray
    differing: np.ndarray

    @property
    def degrees_nearer(self) -> int:
        return int(self.telling.size - self.radians_nearer.sum())


def heading_unit(heading: np.ndarray, vx: np.ndarray, vy: np.ndarray) -> HeadingUnit:
    """Which unit a heading column (counter-clockwise from +x) is in: read both ways, which reading points along the
    velocity on the rows where the choice matters.

    ``either`` where every row's two readings point within :data:`HEADING_READINGS_DIFFER_DEG` of each other (all
    values near 0). Otherwise each row faster than :data:`HEADING_CHECK_SPEED_MPS` on which the readings differ,
    and one of them agrees with the direction of travel (:data:`HEADING_AGREES_DEG`), votes for the nearer; a unit
    wins with :data:`HEADING_MAJORITY` of at least :data:`HEADING_MIN_VOTES` votes, and anything else is
    ``ambiguous``. Counting rows, not comparing shares of rows within 20 degrees, is what tells a scene whose every
    vehicle drives along +x: both readings agree within 20 degrees there, and only which is nearer tells them apart.
    Angles are compared on the circle, so unwrapped radians (a yaw counted on past 2 pi) are told as radians.
    """
    as_radians = np.rad2deg(heading)
    differ = _angle_between_deg(heading, as_radians) >= HEADING_READINGS_DIFFER_DEG
    differing = np.flatnonzero(differ)
    if not differing.size:
        return HeadingUnit("either", differing, np.zeros(0, dtype=bool), differing)
    direction = np.rad2deg(np.arctan2(vy, vx))
    off_degrees = _angle_between_deg(heading, direction)
    off_radians = _angle_between_deg(as_radians, direction)
    fast = np.hypot(vx, vy) >= HEADING_CHECK_SPEED_MPS
    telling = np.flatnonzero(differ & fast & (np.minimum(off_degrees, off_radians) <= HEADING_AGREES_DEG))
    radians_nearer = off_radians[telling] < off_degrees[telling]
    unit = "ambiguous"
    if telling.size >= HEADING_MIN_VOTES:
        share = float(radians_nearer.mean())
        unit = "radians" if share >= HEADING_MAJORITY else "degrees" if share <= 1.0 - HEADING_MAJORITY else unit
    return HeadingUnit(unit, telling, radians_nearer, differing)


def heading_example(column: str, heading: float, vx: float, vy: float, row: int) -> str:
    """Where an error about a heading column's unit points: the file's data ``row`` (0-based), its value read both
    ways and its direction of travel."""
    direction, speed = np.rad2deg(np.arctan2(vy, vx)), np.hypot(vx, vy)
    motion = (
        f"its velocity points to {direction:.1f} deg at {speed:.3g} m/s" if speed >= HEADING_CHECK_SPEED_MPS
        else f"it moves at {speed:.3g} m/s, too slow to tell a direction of travel"
    )  # fmt: skip
    return (
        f"row {row + 1} (line {row + 2}): {column} {heading:g} is {heading:g} deg read as degrees, "
        f"{np.rad2deg(heading):.1f} deg read as radians, and {motion}"
    )


def heading_votes(found: HeadingUnit, nearer: str) -> str:
    """How the rows voted (:func:`heading_unit`), for an error: ``nearer`` is the unit named."""
    count = int(found.radians_nearer.sum()) if nearer == "radians" else found.degrees_nearer
    return (
        f"on {found.differing.size} rows the values read as degrees and as radians point "
        f"{HEADING_READINGS_DIFFER_DEG:g} deg or more apart, and of the {found.telling.size} of them faster than "
        f"{HEADING_CHECK_SPEED_MPS:g} m/s, {count} point nearer their velocity's direction read as {nearer}"
    )


def heading_undecided(found: HeadingUnit) -> str:
    """Why an ``ambiguous`` :func:`heading_unit` told no unit, for an error."""
    votes = int(found.telling.size)
    if votes < HEADING_MIN_VOTES:
        return (
            f"only {votes} of them move faster than {HEADING_CHECK_SPEED_MPS:g} m/s within "
            f"{HEADING_AGREES_DEG:g} deg of either reading ({HEADING_MIN_VOTES} are needed)"
        )
    return (
        f"of the {votes} of them faster than {HEADING_CHECK_SPEED_MPS:g} m/s, {int(found.radians_nearer.sum())} "
        f"point nearer their velocity's direction read as radians and {found.degrees_nearer} read as degrees"
    )


def _check_heading_in_degrees(
    path: Path, column: str, heading: np.ndarray, vx: np.ndarray, vy: np.ndarray, order: np.ndarray | None = None
) -> None:
    """A DataError where ``column`` holds radians, not the format's degrees (a third-party re-export: read as
    degrees, every agent pointed within 6.3 deg of +x, without a word), or where the tracks cannot tell which
    (:func:`heading_unit`); it names an example row as it is in the file (``order``: the file row of each row).
    A value beyond +-2 pi is degrees (the levelX files count them in [0, 360)): nothing more is checked."""
    if heading.size == 0 or np.abs(heading).max() > 2.0 * np.pi + 1e-6:
        return
    found = heading_unit(heading, vx, vy)
    if found.unit in ("degrees", "either"):
        return

    def where(i: int) -> str:
        row = int(i if order is None else order[i])
        return heading_example(column, float(heading[i]), float(vx[i]), float(vy[i]), row)

    fix = "convert the column to degrees (counter-clockwise from +x), as in the levelX download"
    if found.unit == "radians":
        example = int(found.telling[np.argmax(found.radians_nearer)])
        raise DataError(
            path, f"column {column!r} holds radians, not degrees: every value is within +-2 pi, and "
            f"{heading_votes(found, 'radians')} ({where(example)}); {fix}"
        )
    raise DataError(
        path, f"column {column!r} may hold degrees or radians, and the tracks do not tell which: every value is "
        f"within +-2 pi, and on {found.differing.size} rows the values read as degrees and as radians point "
        f"{HEADING_READINGS_DIFFER_DEG:g} deg or more apart ({where(int(found.differing[0]))}), but "
        f"{heading_undecided(found)}; {fix}"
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
    # A tracks file cut at a line break between two tracks (a partial download ending on a newline) lost the tracks
    # after it without a word: every track of tracksMeta must have rows.
    absent = np.flatnonzero(~np.isin(meta.track_id, ids))
    if len(absent):
        row = int(absent[0])
        raise DataError(
            tracks_path, f"has no rows of track {meta.track_id[row]} ({len(absent)} of the {len(meta.track_id)} "
            f"tracks of {meta_path.name} are missing, the first at its row {row + 1} (line {row + 2})): a cut or "
            f"incomplete file?"
        )
    return rows


def check_track_count(
    rec_path: Path, rec: RecordingMeta, meta_path: Path, meta: TracksMeta, fmt: LevelXFormat = IND
) -> None:
    """A DataError naming ``meta_path`` where its number of tracks is not recordingMeta's track count
    (``fmt.track_count_column``: ``numTracks``, highD's ``numVehicles``).

    A download cut at the same track in both the tracks file and tracksMeta (two partial files) passes
    :func:`check_against_meta`, and lost those tracks without a word; the track count is the one count written apart
    from them. Nothing is checked where the file has no whole number there (uniD's columns are unverified).
    """
    expected = rec.num_tracks
    if not np.isfinite(expected) or expected != round(expected):
        return
    found = len(np.unique(meta.track_id))
    if found != int(expected):
        raise DataError(
            meta_path, f"has {found} tracks, but {rec_path.name} says {fmt.track_count_column} {int(expected)}: a "
            f"cut or incomplete download (tracks and tracksMeta cut at the same track), or files of another "
            f"recording? Download the recording again"
        )


class MotionRate(NamedTuple):
    """The frame rate a recording's tracks imply, and how many tracks it was measured on."""

    rate_hz: float
    num_tracks: int

    @property
    def tolerance(self) -> float:
        """The factor either way by which ``frameRate`` may differ: narrower the more tracks agree (see
        :data:`TRACK_RATE_SPREAD`)."""
        return 1.0 + FRAME_RATE_MARGIN + TRACK_RATE_SPREAD / np.sqrt(self.num_tracks)

    def disagrees_with(self, stated_hz: float) -> bool:
        """Whether a stated frame rate is more than :attr:`tolerance` either way from this one."""
        return not 1.0 / self.tolerance <= stated_hz / self.rate_hz <= self.tolerance


def frame_rate_from_motion(tracks: Tracks) -> MotionRate | None:
    """The frame rate at which the velocity columns, integrated over :data:`RATE_BASELINE_FRAMES` frames, cover the
    positions' displacement over them.

    For each baseline of consecutive frames of one track (:func:`read_tracks` has checked that a track's frames are
    consecutive) at a mean speed of at least :data:`MIN_RATE_SPEED_MPS`, a frame's duration is the distance moved
    over the distance the speeds integrate to per frame; the rate is one over their median (robust to a tracker's
    jumps and to the smoothing at a track's ends). Speeds and distances, not signed velocities: which way each
    format's velocity columns point is partly inferred (highD's y, LEVELX_FORMAT.md), how fast they say the agent
    moves is not. The baselines start at every k-th row, at most :data:`MAX_RATE_STEPS` of them (a median of that
    many is exact to far below the tolerance), so that the check costs a few tens of ms on a file of a million rows.
    None where fewer than :data:`MIN_RATE_STEPS` baselines move (velocity columns all zero, standing agents).
    """
    k = RATE_BASELINE_FRAMES
    baselines = _baselines(tracks)
    if baselines is None:
        return None
    first, last, step_vx, step_vy = baselines
    # Each step's mean speed (m/s), summed over the k steps: the distance they cover is this times a frame's duration.
    speed_frames = np.hypot(step_vx, step_vy).sum(axis=1)
    moving = speed_frames >= k * MIN_RATE_SPEED_MPS
    if np.count_nonzero(moving) < MIN_RATE_STEPS:
        return None
    first, last = first[moving], last[moving]
    distance = np.hypot(tracks.x[last] - tracks.x[first], tracks.y[last] - tracks.y[first])
    seconds_per_frame = float(np.median(distance / speed_frames[moving]))
    if not seconds_per_frame > 0:
        return None
    return MotionRate(1.0 / seconds_per_frame, len(np.unique(tracks.track_id[first])))


def _baselines(tracks: Tracks) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """The motion checks' baselines: every k-th run of :data:`RATE_BASELINE_FRAMES` consecutive frames of one track
    (at most :data:`MAX_RATE_STEPS` of them), as their first and last rows and each of their steps' mean velocity
    ``(B, k)`` (m/s, x and y); None where the tracks have too few rows."""
    k = RATE_BASELINE_FRAMES
    if tracks.num_rows <= k:
        return None
    stride = max(1, (tracks.num_rows - k) // MAX_RATE_STEPS)
    first = np.arange(0, tracks.num_rows - k, stride)
    first = first[tracks.track_id[first] == tracks.track_id[first + k]]
    rows = first[:, None] + np.arange(k + 1)
    vx, vy = tracks.vx[rows], tracks.vy[rows]
    return first, first + k, 0.5 * (vx[:, :-1] + vx[:, 1:]), 0.5 * (vy[:, :-1] + vy[:, 1:])


class VelocitySign(NamedTuple):
    """A velocity column that points against its positions' motion (:func:`velocity_against_motion`)."""

    axis: int  # 0 for x, 1 for y
    opposite: int  # telling baselines on which the positions and the velocity move in opposite directions
    telling: int
    row: int  # an example baseline's first row (index into the tracks)
    last_row: int
    moved_m: float  # the positions' displacement along the axis over it
    integrated_m: float  # the velocity's, integrated at the stated frame rate


#: A baseline tells the sign of a velocity column where its positions and its velocity, integrated over it, move at
#: least this far along the axis (m): well above a tracker's position noise (a few cm), and a lane change's 0.2 m in
#: 0.2 s still counts.
SIGN_CHECK_MIN_M = 0.1


def velocity_against_motion(tracks: Tracks, frame_rate: float) -> VelocitySign | None:
    """The first axis whose velocity column points against the positions' motion on most of the baselines that
    tell (:data:`SIGN_CHECK_MIN_M`; at least :data:`MIN_RATE_STEPS` of them), or None.

    The frame-rate check compares speeds, not signed velocities, so a column of the wrong sign passed it: a
    re-export that flipped an axis (y up against y down), or a format fact that is only inferred (that highD's
    yVelocity is in the file's downward frame, LEVELX_FORMAT.md) made every heading and forecast point backwards
    along that axis, without a word. On real tracks the signs agree on nearly every telling baseline, and flipped
    they disagree on nearly every one: most is the boundary.
    """
    baselines = _baselines(tracks)
    if baselines is None:
        return None
    first, last, step_vx, step_vy = baselines
    for axis, (position, steps) in enumerate(((tracks.x, step_vx), (tracks.y, step_vy))):
        moved = position[last] - position[first]
        integrated = steps.sum(axis=1) / frame_rate
        telling = np.flatnonzero((np.abs(moved) >= SIGN_CHECK_MIN_M) & (np.abs(integrated) >= SIGN_CHECK_MIN_M))
        if telling.size < MIN_RATE_STEPS:
            continue
        against = telling[np.sign(moved[telling]) != np.sign(integrated[telling])]
        if 2 * against.size > telling.size:
            b = int(against[0])
            return VelocitySign(axis, int(against.size), int(telling.size), int(first[b]), int(last[b]),
                                float(moved[b]), float(integrated[b]))  # fmt: skip
    return None


def velocity_sign_problem(found: VelocitySign, column: str, where: str) -> str:
    """The message of a DataError for :func:`velocity_against_motion`'s finding; ``where`` names its example (the
    file's row and the track)."""
    axis = "xy"[found.axis]
    return (
        f"column {column!r} points against the positions' motion: on {found.opposite} of the "
        f"{found.telling} stretches of {RATE_BASELINE_FRAMES} frames over which both move {SIGN_CHECK_MIN_M:g} m or "
        f"more along {axis}, they move in opposite directions ({where} moves {found.moved_m:+.3g} m along {axis} "
        f"over {RATE_BASELINE_FRAMES} frames, and {column} integrates to {found.integrated_m:+.3g} m)"
    )


def check_velocity_signs(tracks_path: Path, tracks: Tracks, frame_rate: float, fmt: LevelXFormat = IND) -> None:
    """A DataError naming the tracks file, the velocity column and a row where the column points against the
    positions' motion (:func:`velocity_against_motion`)."""
    found = velocity_against_motion(tracks, frame_rate)
    if found is None:
        return
    column = ("xVelocity", "yVelocity")[found.axis]
    row = tracks.file_row(found.row)
    where = f"row {row + 1} (line {row + 2}): track {tracks.track_id[found.row]}"
    note = ""
    if fmt.y_down and found.axis == 1:
        # Said in the file's frame, whose values the user sees (the reader's y is the file's negated).
        found = found._replace(moved_m=-found.moved_m, integrated_m=-found.integrated_m)
        note = (
            f" ({fmt.title}'s y points down and the reader negates y and yVelocity together: LEVELX_FORMAT.md infers "
            f"that yVelocity is in the file's downward frame too, and this file's is not?)"
        )
    raise DataError(
        tracks_path, f"{velocity_sign_problem(found, column, where)}{note}; correct the sign of {column}"
    )


def check_frame_rate(meta_path: Path, meta: RecordingMeta, tracks_path: Path, tracks: Tracks) -> None:
    """A DataError (naming ``meta_path`` and ``frameRate``) when the tracks contradict the recording's frame rate.

    A wrong ``frameRate`` in [1, 240] Hz (2.5 or 50 for 25) is read as any other and makes every speed, time and
    horizon wrong by its factor. The tracks carry their own rate (:func:`frame_rate_from_motion`); where their
    velocities are all zero, ``duration`` bounds it from below: tracks cannot last longer than the recording (fewer
    frames than ``duration`` holds is a recording whose last seconds are empty, so a rate too high passes there).
    Without either, nothing is checked.
    """
    stated = meta.frame_rate
    fix = "set frameRate to the rate the recording was filmed at (levelX records at 25 Hz)"
    implied = frame_rate_from_motion(tracks)
    if implied is not None:
        tolerance = implied.tolerance
        if implied.disagrees_with(stated):
            raise DataError(
                meta_path, f"row 1 (line 2): frameRate {stated:g} Hz disagrees with {tracks_path.name}, whose "
                f"positions move between frames as far as its xVelocity, yVelocity say at {implied.rate_hz:.3g} Hz "
                f"(measured on {implied.num_tracks} moving tracks, which allow a factor {tolerance:.3g}); {fix} "
                f"(or, if it is right, the velocity columns are not the positions' speed in m/s)"
            )
        return
    if not meta.duration > 0:
        return
    frames = int(tracks.frame.max() - tracks.frame.min()) + 1
    if frames / stated > meta.duration + DURATION_SLACK_S:
        raise DataError(
            meta_path, f"row 1 (line 2): frameRate {stated:g} Hz disagrees with duration {meta.duration:g} s: "
            f"{tracks_path.name} spans {frames} frames, {frames / stated:.4g} s at {stated:g} Hz, so the rate is at "
            f"least {frames / meta.duration:.3g} Hz; {fix}"
        )
