"""Reading and validating INTERACTION track CSVs (``shared/data/INTERACTION_FORMAT.md``), both layouts.

- Layout A, full recordings: ``recorded_trackfiles/<SCENARIO>/vehicle_tracks_NNN.csv`` (+ the optional
  ``pedestrian_tracks_NNN.csv``, which has no ``psi_rad``, ``length`` or ``width``).
- Layout B, the challenge's cases: ``{train,val}/<SCENARIO>_{train,val}.csv`` and
  ``test_multi-agent/<SCENARIO>_obs.csv``, with a ``case_id`` (written as a float) and, in test files,
  ``track_to_predict`` and ``interesting_agent``.

The frame rate is read from the files: the step is the timestamps' common difference (100 ms in every file the
notes know of), and a timestamp off that grid is a :class:`DataError` naming the file and the row (``row 1`` is the
first line after the header, file line 2). Columns are read with pyarrow's CSV reader, only those needed.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from datamodules.bounds import MAX_COORDINATE_M, MAX_SPEED_MPS, first_out_of_bounds, first_size_problem
from datamodules.errors import DataError
from datamodules.ind_reader import (
    HEADING_READINGS_DIFFER_DEG,
    MAX_EXACT_WHOLE,
    Tracks,
    _check_columns,
    _header,
    _numeric,
    _read_csv,
    clipped,
    frame_rate_from_motion,
    heading_example,
    heading_undecided,
    heading_unit,
    heading_votes,
    velocity_against_motion,
    velocity_sign_problem,
    whole_numbers,
)
from datamodules.vocabulary import AgentType

#: INTERACTION ``agent_type`` values. ``pedestrian/bicycle`` does not say which; it is read as a pedestrian (as
#: dronalize does). Other values are unverified (trajdata raises on them).
CLASS_TO_AGENT_TYPE = {"car": AgentType.VEHICLE, "pedestrian/bicycle": AgentType.PEDESTRIAN}
EGO_CLASSES = ("car",)
VEHICLE_COLUMNS = (
    "track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", "vx", "vy", "psi_rad", "length", "width",
)  # fmt: skip
PEDESTRIAN_COLUMNS = VEHICLE_COLUMNS[:8]
CASE_COLUMNS = ("case_id",) + VEHICLE_COLUMNS
TEST_COLUMNS = ("track_to_predict", "interesting_agent")
#: The largest ``case_id`` magnitude read (2**31 - 1): real files number their cases in the thousands.
MAX_CASE_ID = 2**31 - 1
#: Integer ids given to the tracks of a pedestrian file (their ids are strings such as ``P1``), above any vehicle's.
PEDESTRIAN_ID_BASE = 1_000_000


@dataclass
class InteractionTracks:
    """Rows sorted by (case, track, step), the track's name as in the file, every track's class and size.

    ``step`` is ``timestamp_ms / step_ms``; ``track`` an integer id unique in the file (pedestrians from
    :data:`PEDESTRIAN_ID_BASE`); ``case`` 0 in layout A.
    """

    case: np.ndarray  # (R,) int64
    track: np.ndarray  # (R,) int64
    step: np.ndarray  # (R,) int64
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray  # radians
    vx: np.ndarray
    vy: np.ndarray
    agent_type: np.ndarray  # (R,) int64 AgentType
    is_car: np.ndarray  # (R,) bool
    length: np.ndarray  # (R,) float64, 0 where the file has none
    width: np.ndarray
    name: np.ndarray  # (R,) str, the file's track_id
    step_ms: int
    to_predict: np.ndarray | None = None  # (R,) bool, test files
    interesting: np.ndarray | None = None  # (R,) bool, test files

    @property
    def num_rows(self) -> int:
        return int(self.step.shape[0])

    @property
    def frame_rate(self) -> float:
        return 1000.0 / self.step_ms


def _classes(path: Path, table: pa.Table) -> tuple[np.ndarray, np.ndarray]:
    """Per row: AgentType and whether it is a car; the class strings are matched once per distinct value."""
    encoded = pc.dictionary_encode(pc.utf8_lower(pc.utf8_trim_whitespace(table.column("agent_type")))).combine_chunks()
    values = encoded.dictionary.to_pylist()
    codes = encoded.indices.to_numpy(zero_copy_only=False)
    table_kinds = np.array([int(CLASS_TO_AGENT_TYPE.get(v, -1)) for v in values], dtype=np.int64)
    kinds = table_kinds[codes]
    if (kinds < 0).any():
        row = int(np.argmax(kinds < 0))
        raise DataError(
            path, f"row {row + 1} (line {row + 2}): unknown agent_type {clipped(values[codes[row]])}; expected one of "
            f"{sorted(CLASS_TO_AGENT_TYPE)} (INTERACTION_FORMAT.md knows only these; others are unverified)"
        )
    return kinds, np.array([v == "car" for v in values], dtype=bool)[codes]


def _optional_floats(path: Path, table: pa.Table, name: str, required: np.ndarray) -> np.ndarray:
    """A float column that may be empty where ``required`` is False (non-cars' psi_rad/length/width)."""
    if name not in table.column_names:
        if required.any():
            raise DataError(path, f"header (line 1) lacks column {name!r}, which car rows need")
        return np.full(len(required), np.nan)
    column = table.column(name)
    values = column.to_numpy(zero_copy_only=False).astype(np.float64)
    bad = (~np.isfinite(values)) & required
    if bad.any():
        row = int(np.argmax(bad))
        raise DataError(path, f"row {row + 1} (line {row + 2}): missing or non-finite value in column {name!r}")
    return values


def _check_psi_in_radians(path: Path, psi: np.ndarray, vx: np.ndarray, vy: np.ndarray, is_car: np.ndarray) -> None:
    """A DataError where ``psi_rad`` holds degrees (a re-export): read as radians, a car heading 90 deg pointed to
    116.6 deg (90 rad) without a word.

    The unit is told as levelX's heading is (:func:`~datamodules.ind_reader.heading_unit`), on the cars' rows alone:
    whether the others' psi_rad is filled, and with what, is unverified (trajdata replaces it). A value beyond +-2 pi
    is no proof, as a yaw may be counted on past 2 pi (the notes give psi_rad's unit, not its range), but one that
    the tracks cannot tell as radians is refused."""
    rows = np.flatnonzero(np.isfinite(psi) & is_car)
    if not rows.size:
        return
    found = heading_unit(psi[rows], vx[rows], vy[rows])
    beyond = rows[np.abs(psi[rows]) > 2.0 * np.pi + 1e-6]

    def where(row: int) -> str:
        return heading_example("psi_rad", float(psi[row]), float(vx[row]), float(vy[row]), int(row))

    fix = "convert the column to radians (counter-clockwise from +x), INTERACTION's unit of psi_rad"
    if found.unit == "degrees":
        example = int(rows[found.telling[np.argmin(found.radians_nearer)]])
        raise DataError(
            path, f"column 'psi_rad' holds degrees, not radians: {heading_votes(found, 'degrees')} "
            f"({where(example)}); {fix}"
        )
    if found.unit == "ambiguous" and beyond.size:
        # The example: a row that points along its velocity read as degrees, where one does.
        degrees_nearer = rows[found.telling[~found.radians_nearer]]
        example = int(degrees_nearer[0]) if degrees_nearer.size else int(beyond[0])
        raise DataError(
            path, f"column 'psi_rad' may hold degrees: {beyond.size} values lie beyond +-2 pi "
            f"({where(example)}), and the tracks do not tell the unit: on {found.differing.size} rows the "
            f"values read as degrees and as radians point {HEADING_READINGS_DIFFER_DEG:g} deg or more apart, but "
            f"{heading_undecided(found)}; {fix}"
        )


def _flag(path: Path, table: pa.Table, name: str) -> np.ndarray:
    return _numeric(path, table, name, np.float64) != 0


def read_interaction_csv(path: str | Path, kind: str = "vehicle", id_base: int = 0) -> InteractionTracks:
    """Read one INTERACTION CSV: ``kind`` is ``vehicle`` or ``pedestrian`` (layout A), ``case`` (layout B) or
    ``test`` (layout B's test files, which must have ``track_to_predict`` and ``interesting_agent``: their cases
    hold the observed frames alone, so the ego and the scored agents can come from nowhere else).

    Raises
    ------
    DataError
        Missing columns, unparsable values, NaNs, unknown classes, timestamps off the grid, duplicate or missing
        steps inside a track, a track whose rows are not contiguous (the official reader's rule); the message names
        the file and the data row. A pedestrian file of its header alone is no error: it is read as no tracks.
    """
    path = Path(path)
    header = _header(path)
    base = {"vehicle": VEHICLE_COLUMNS, "pedestrian": PEDESTRIAN_COLUMNS, "case": CASE_COLUMNS,
            "test": CASE_COLUMNS + TEST_COLUMNS}[kind]  # fmt: skip
    required = tuple(c for c in base if c not in ("psi_rad", "length", "width"))
    _check_columns(path, header, required)
    optional = tuple(c for c in ("psi_rad", "length", "width") + TEST_COLUMNS if c in header and c not in required)
    types = {c: pa.float64() for c in ("x", "y", "vx", "vy", "psi_rad", "length", "width", "case_id") + TEST_COLUMNS}
    # Integers read as floats, so that a whole-number float (100.0) is its integer (whole_numbers).
    types.update(frame_id=pa.float64(), timestamp_ms=pa.float64(), agent_type=pa.string(), track_id=pa.string())
    table = _read_csv(path, required + optional, types)
    if table.num_rows == 0:
        if kind == "pedestrian":
            # A recording in which nobody walked: its pedestrian file is its header alone (the file is optional, and
            # a tool that writes one per recording writes it so). Refusing it lost the recording's vehicles.
            return _no_tracks()
        raise DataError(path, "no data rows")
    encoded = pc.dictionary_encode(table.column("track_id")).combine_chunks()
    dictionary = np.asarray(encoded.dictionary.to_pylist(), dtype=object)
    codes = encoded.indices.to_numpy(zero_copy_only=False).astype(np.int64)
    empty = np.array([len(str(v).strip()) == 0 for v in dictionary], dtype=bool)[codes]
    if empty.any():
        row = int(np.argmax(empty))
        raise DataError(path, f"row {row + 1} (line {row + 2}): empty track_id")
    dictionary, codes = _whole_number_names(path, dictionary, codes)
    agent_type, is_car = _classes(path, table)
    timestamp = whole_numbers(path, table, "timestamp_ms")
    x, y = _numeric(path, table, "x", np.float64), _numeric(path, table, "y", np.float64)
    vx, vy = _numeric(path, table, "vx", np.float64), _numeric(path, table, "vy", np.float64)
    psi = _optional_floats(path, table, "psi_rad", is_car)
    length = np.nan_to_num(_optional_floats(path, table, "length", is_car), nan=0.0)
    width = np.nan_to_num(_optional_floats(path, table, "width", is_car), nan=0.0)
    found = first_out_of_bounds({"x": (x, MAX_COORDINATE_M), "y": (y, MAX_COORDINATE_M), "vx": (vx, MAX_SPEED_MPS),
                                 "vy": (vy, MAX_SPEED_MPS)})  # fmt: skip
    if found is not None:
        raise DataError(path, f"row {found.row + 1} (line {found.row + 2}): {found.problem}")
    problem = first_size_problem({"length": length, "width": width})
    if problem is not None:
        raise DataError(path, problem)
    # Non-cars' yaw: the velocity's direction where the file gives none (as trajdata does).
    heading = np.where(np.isfinite(psi), psi, np.arctan2(vy, vx))

    case = np.zeros(len(codes), dtype=np.int64)
    if kind in ("case", "test"):
        case = whole_numbers(path, table, "case_id")
        # A whole float past int64 (1e308) became -9223372036854775808 and named its scenes so; the bound also keeps
        # the (case, track) key below from overflowing.
        bad = np.abs(case) > MAX_CASE_ID
        if bad.any():
            row = int(np.argmax(bad))
            raise DataError(
                path, f"row {row + 1} (line {row + 2}): case_id {float(case[row]):g} is beyond +-{MAX_CASE_ID} (the "
                f"challenge numbers its cases from 1)"
            )
    # One integer per (case, track), in order of first appearance; rows of a track must be contiguous.
    key = case * (len(dictionary) + 1) + codes
    change = np.r_[True, key[1:] != key[:-1]]
    run_keys = key[change]
    uniq, first = np.unique(run_keys, return_index=True)
    if len(uniq) != len(run_keys):
        dup = np.ones(len(run_keys), bool)
        dup[first] = False
        row = int(np.flatnonzero(change)[int(np.argmax(dup))])
        raise DataError(
            path, f"row {row + 1} (line {row + 2}): track {str(dictionary[codes[row]])!r} comes back after another "
            f"track (INTERACTION's rows of a track are contiguous)"
        )
    track = id_base + np.cumsum(change) - 1
    if kind == "vehicle":
        # Vehicle ids are integers unique in the file: keep them as the track's integer id, where they stay unique as
        # integers ("1" and "01" do not) and below the pedestrians' ids (a vehicle 1000000 and pedestrian P1 became
        # one track when the recording's files were merged); else number the tracks as above.
        try:
            as_int = np.asarray(dictionary, dtype=np.int64)
        except (ValueError, OverflowError):  # an id past int64 crashed the read with an OverflowError
            as_int = None
        below_pedestrians = as_int is not None and ((as_int >= 0) & (as_int < PEDESTRIAN_ID_BASE)).all()
        if below_pedestrians and len(np.unique(as_int)) == len(as_int):
            track = id_base + as_int[codes]
    names = dictionary.astype(str)[codes]
    step_ms = _step_ms(path, timestamp, change)
    off = timestamp % step_ms != 0
    if off.any():
        row = int(np.argmax(off))
        raise DataError(
            path, f"row {row + 1} (line {row + 2}): timestamp_ms {timestamp[row]} is not a multiple of the "
            f"{step_ms} ms step of this file"
        )
    step = timestamp // step_ms
    same = ~change[1:]
    diff = step[1:] - step[:-1]
    bad = same & (diff != 1)
    if bad.any():
        i = int(np.argmax(bad)) + 1
        what = "duplicate timestamp" if diff[i - 1] == 0 else f"gap in timestamps ({timestamp[i - 1]} -> {timestamp[i]})"
        raise DataError(path, f"row {i + 1} (line {i + 2}): {what} in track {str(names[i])!r}")
    out = InteractionTracks(
        case=case, track=track, step=step, x=x, y=y, heading=heading, vx=vx, vy=vy, agent_type=agent_type,
        is_car=is_car, length=length, width=width, name=names, step_ms=int(step_ms),
        to_predict=_flag(path, table, "track_to_predict") if "track_to_predict" in table.column_names else None,
        interesting=_flag(path, table, "interesting_agent") if "interesting_agent" in table.column_names else None,
    )  # fmt: skip
    _check_motion(path, out)
    # After the velocity's sign: the yaw's unit is told by the velocity's direction.
    _check_psi_in_radians(path, psi, vx, vy, is_car)
    return out


def _whole_number_names(path: Path, dictionary: np.ndarray, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The file's distinct ``track_id`` strings (``dictionary``, indexed by each row's ``codes``) with a whole-number
    float (``1.0``, as pandas writes an integer column that held a NaN) as its integer (``1``), and the codes on them.

    INTERACTION's vehicle and case track_ids are integers: written as floats, they named the scene's agents ``1.0``,
    lost their ids (the tracks were numbered in order instead), and a fraction (``2.5``) was a track of its own. A
    fraction, or a float past 2**53, is a DataError naming its first row; other strings (a pedestrian's ``P1``), and
    integers however long, are kept as written."""
    names = [str(value) for value in dictionary]
    for i, text in enumerate(names):
        if _INTEGER_LITERAL.fullmatch(text.strip()):
            continue
        try:
            number = float(text)
        except ValueError:
            continue
        if not np.isfinite(number) or number != round(number) or abs(number) > MAX_EXACT_WHOLE:
            row = int(np.argmax(codes == i))
            problem = ("is beyond +-2**53, past which the file's number is not read exactly"
                       if np.isfinite(number) and number == round(number) else "must be a whole number")  # fmt: skip
            raise DataError(path, f"row {row + 1} (line {row + 2}): track_id {problem}, got {clipped(text)}")
        names[i] = str(int(number))
    canonical = {name: j for j, name in enumerate(dict.fromkeys(names))}
    if len(canonical) == len(names):
        return np.asarray(names, dtype=object), codes
    # "1" and "1.0" in one file are one track, written two ways.
    return np.asarray(list(canonical), dtype=object), np.asarray([canonical[n] for n in names], dtype=np.int64)[codes]


_INTEGER_LITERAL = re.compile(r"[+-]?\d+")


def _check_motion(path: Path, tracks: InteractionTracks) -> None:
    """levelX's motion checks on the file's rows (a track's rows are contiguous and its steps consecutive, as the
    checks need): the step (:func:`_check_step_against_motion`), then the velocity columns' signs
    (:func:`~datamodules.ind_reader.velocity_against_motion`)."""
    levelx = Tracks(
        track_id=tracks.track, frame=tracks.step, x=tracks.x, y=tracks.y, heading_deg=np.rad2deg(tracks.heading),
        vx=tracks.vx, vy=tracks.vy,
    )  # fmt: skip
    _check_step_against_motion(path, tracks, levelx)
    found = velocity_against_motion(levelx, tracks.frame_rate)
    if found is not None:
        column = ("vx", "vy")[found.axis]
        where = f"row {found.row + 1} (line {found.row + 2}): track {str(tracks.name[found.row])!r}"
        raise DataError(path, f"{velocity_sign_problem(found, column, where)}; correct the sign of {column}")


def _check_step_against_motion(path: Path, tracks: InteractionTracks, levelx: Tracks) -> None:
    """A DataError where the timestamps' step contradicts the tracks' motion (levelX's frame-rate check,
    :func:`~datamodules.ind_reader.frame_rate_from_motion`, on ``levelx``, the same rows): the step is read from the
    file (INTERACTION records at 100 ms), and one that is wrong (timestamps written at 40 ms for 10 Hz rows, say)
    made every speed, time and horizon wrong by its factor, without a word. Nothing is checked where too few rows
    move."""
    implied = frame_rate_from_motion(levelx)
    if implied is None:
        return
    stated, tolerance = tracks.frame_rate, implied.tolerance
    if implied.disagrees_with(stated):
        raise DataError(
            path, f"column 'timestamp_ms': its step of {tracks.step_ms} ms ({stated:g} Hz) disagrees with the "
            f"positions, which move between rows as far as vx, vy say at {implied.rate_hz:.3g} Hz (measured on "
            f"{implied.num_tracks} moving tracks, which allow a factor {tolerance:.3g}); INTERACTION records at "
            f"10 Hz (100 ms): correct timestamp_ms, or, if it is right, vx and vy are not the positions' speed in m/s"
        )


def _no_tracks() -> InteractionTracks:
    """A file of no rows; its step is the notes' 100 ms, which :func:`merge_tracks` ignores (it has no rows)."""
    floats, ints = np.zeros(0), np.zeros(0, dtype=np.int64)
    return InteractionTracks(
        case=ints, track=ints, step=ints, x=floats, y=floats, heading=floats, vx=floats, vy=floats, agent_type=ints,
        is_car=np.zeros(0, dtype=bool), length=floats, width=floats, name=np.zeros(0, dtype=str), step_ms=100,
    )  # fmt: skip


def _step_ms(path: Path, timestamp: np.ndarray, new_track: np.ndarray) -> int:
    """The file's time step: the most common timestamp difference inside a track (100 ms in INTERACTION)."""
    diff = timestamp[1:] - timestamp[:-1]
    inside = diff[~new_track[1:]]
    positive = inside[inside > 0]
    if positive.size == 0:
        return 100  # one row per track: nothing in the file says otherwise, and the notes give 100 ms
    values, counts = np.unique(positive, return_counts=True)
    return int(values[np.argmax(counts)])


def merge_tracks(parts: list[InteractionTracks]) -> InteractionTracks:
    """Concatenate the vehicle and pedestrian files of one recording (same step); a file of no rows (a pedestrian
    file of its header alone) has no step to agree with and is left out."""
    parts = [p for p in parts if p.num_rows] or parts[:1]
    if len(parts) == 1:
        return parts[0]
    steps = {p.step_ms for p in parts}
    if len(steps) != 1:
        raise ValueError(f"the vehicle and pedestrian files of a recording have different steps {sorted(steps)} ms")
    fields = ("case", "track", "step", "x", "y", "heading", "vx", "vy", "agent_type", "is_car", "length", "width",
              "name")  # fmt: skip
    merged = {f: np.concatenate([getattr(p, f) for p in parts]) for f in fields}
    return InteractionTracks(**merged, step_ms=parts[0].step_ms)


def pedestrian_file(vehicle: Path) -> Path:
    """Layout A: the pedestrian file beside a recording's ``vehicle_tracks_NNN.csv`` (which may not exist)."""
    return vehicle.with_name(f"pedestrian_tracks_{vehicle.stem.rsplit('_', 1)[-1]}.csv")


def vehicle_file(pedestrian: Path) -> Path:
    """Layout A: the vehicle file beside a recording's ``pedestrian_tracks_NNN.csv``."""
    return pedestrian.with_name(f"vehicle_tracks_{pedestrian.stem.rsplit('_', 1)[-1]}.csv")


def recording_files(root: str | Path) -> list[tuple[str, Path, Path | None]]:
    """Layout A: (``<SCENARIO>_<NNN>``, vehicle file, pedestrian file or None), sorted.

    A recording with a pedestrian file but no vehicle file is listed too (its vehicle file named, absent), so that
    reading it says what is missing: listed by their vehicle files alone, such recordings were left out silently.
    A hidden folder is no scenario: the official scripts' repository, whose folders the data is copied into,
    holds ``recorded_trackfiles/.TestScenarioForScripts/`` (a 100 m toy road), which pathlib's glob matches.
    """
    base = Path(root) / "recorded_trackfiles"
    files = [*base.glob("*/vehicle_tracks_*.csv"), *base.glob("*/pedestrian_tracks_*.csv")]
    files = [p for p in files if not p.parent.name.startswith(".")]
    _check_recording_numbers(files)
    vehicles = {p if p.name.startswith("vehicle_") else vehicle_file(p) for p in files}
    out = []
    for vehicle in sorted(vehicles):
        number = vehicle.stem.rsplit("_", 1)[-1]
        pedestrian = pedestrian_file(vehicle)
        out.append((f"{vehicle.parent.name}_{number}", vehicle, pedestrian if pedestrian.exists() else None))
    return out


def _check_recording_numbers(files: list[Path]) -> None:
    """A DataError for a track file whose ``NNN`` is not a number (``vehicle_tracks_000 (1).csv``, a copy) or names
    the recording of another file of its folder (``vehicle_tracks_7.csv`` beside ``vehicle_tracks_007.csv``): each
    was read as a recording of its own, so the same frames were trained on twice and could land in two splits."""
    by_number: dict[tuple[Path, str, int], list[Path]] = {}
    for path in sorted(files):
        kind, _, number = path.stem.partition("_tracks_")
        if not (number.isascii() and number.isdigit()):
            raise DataError(
                path, f"its name is not {kind}_tracks_NNN.csv (NNN the recording's number, 000, 001, ...: "
                f"INTERACTION_FORMAT.md); rename it, or move it out of {path.parent.name}/ if it is a copy"
            )
        by_number.setdefault((path.parent, kind, int(number)), []).append(path)
    for (folder, kind, number), named in by_number.items():
        if len(named) > 1:
            raise DataError(
                folder, f"recording {number} has {len(named)} {kind} files ({', '.join(p.name for p in named)}); "
                f"keep one (INTERACTION numbers its files 000, 001, ...)"
            )


#: Layout B: split -> (folder, file suffix).
CASE_FOLDERS = {"train": ("train", "_train.csv"), "val": ("val", "_val.csv"), "test": ("test_multi-agent", "_obs.csv")}
#: Layout B's conditional test cases, which are not read: what their condition is, is unverified
#: (INTERACTION_FORMAT.md), and read as multi-agent cases its rows became observed or future frames without a word.
CONDITIONAL_TEST_FOLDER = "test_conditional-multi-agent"


def case_files(root: str | Path, split: str) -> list[tuple[str, Path]]:
    """Layout B: (scenario, file) of a split, sorted; hidden files (macOS's ``._<name>`` AppleDouble files, which
    ``*_train.csv`` matches) are none.

    Raises
    ------
    DataError
        A CSV of the split's folder not named ``<SCENARIO><suffix>`` (``X_val.csv`` in ``train/``, ``X_train
        (1).csv``): it was left out without a word.
    """
    folder, suffix = CASE_FOLDERS[split]
    paths = sorted(p for p in (Path(root) / folder).glob("*.csv") if not p.name.startswith("."))
    for path in paths:
        if not path.name.endswith(suffix) or path.name == suffix:
            raise DataError(
                path, f"its name is not <SCENARIO>{suffix}, as the {split} files of {folder}/ are named "
                f"(INTERACTION_FORMAT.md); rename it, or move it out of {folder}/"
            )
    return [(p.name[: -len(suffix)], p) for p in paths]


def map_candidates(maps_dir: Path, scenario: str) -> list[Path]:
    """The map files a scenario may use, first existing wins: ``maps/<SCENARIO>.osm``; for a split scenario such as
    ``DR_CHN_Merging_ZS0`` also ``..._ZS.osm`` (which file the multi-agent release names so is unverified)."""
    tried = [maps_dir / f"{scenario}.osm"]
    if scenario[-1:].isdigit():
        tried.append(maps_dir / f"{scenario.rstrip('0123456789')}.osm")
    return tried


def find_interaction_map(maps_dir: Path, scenario: str) -> Path:
    """The first of :func:`map_candidates` that exists."""
    tried = map_candidates(maps_dir, scenario)
    for path in tried:
        if path.is_file():
            return path
    local = [p.with_suffix(".osm_xy") for p in tried if p.with_suffix(".osm_xy").is_file()]
    note = (f"; {local[0].name} is here, but this reader reads the Lanelet2 .osm (lat/lon) alone: the .osm_xy's "
            f"local x/y attributes are unverified (INTERACTION_FORMAT.md)") if local else ""  # fmt: skip
    raise DataError(maps_dir, f"no map for scenario {scenario!r}: looked for {[p.name for p in tried]}{note}")
