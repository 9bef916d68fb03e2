"""Damaged and unusual dataset files: each is read as the clean file is, or fails with a DataError that names the
file and where (row, line, column); none crashes with another exception or loses a recording.

The fixtures are the hand-made recordings of :mod:`tests.drone_files` (pandas, not the project's writers), damaged
here the way real downloads and hand edits damage them.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest

import drone_files as files
from ci import skip_or_fail_in_ci
from datamodules.errors import DataError
from datamodules.ind_reader import read_recording_meta, read_tracks, read_tracks_meta
from datamodules.levelx_formats import ROUND


@pytest.fixture(scope="module")
def levelx_root(tmp_path_factory) -> Path:
    """A clean rounD recording 00 of 60 s (never edited: tests copy it)."""
    return files.write_levelx(tmp_path_factory.mktemp("round") / "round", "round", duration_s=60.0)


@pytest.fixture()
def copy_root(levelx_root, tmp_path) -> Path:
    root = tmp_path / "round"
    shutil.copytree(levelx_root, root)
    return root


def _data(root: Path, name: str) -> Path:
    return root / "data" / name


# --- scenes far from every map line --------------------------------------------------------------------------------


def test_scene_without_a_map_line_in_its_radius():
    from datamodules.scene import make_scene

    far = [np.array([[1000.0, 0.0], [1001.0, 0.0]]), np.array([[0.0, 900.0], [0.0, 950.0], [0.0, 990.0]])]
    scene = make_scene(
        scenario_id="far", track_ids=["a"], states=np.zeros((1, 3, 5)), valid=np.ones((1, 3), bool),
        agent_type=np.zeros(1, np.int64), scored_mask=np.ones(1, bool), ego_index=0, present_index=1,
        num_history_steps=2, num_future_steps=1, polylines=far, polyline_types=[1, 1], map_radius_m=100.0,
        max_polyline_points=4,
    )  # fmt: skip
    assert scene.map_points.shape == (0, 4, 2) and scene.map_point_mask.shape == (0, 4) and scene.map_type.shape == (0,)


def test_small_map_radius_keeps_the_recording(copy_root, tmp_path):
    """A radius that leaves some egos without map lines used to fail the whole recording (numpy broadcast error)."""
    from datamodules.levelx_datamodule import RounDDataModule

    dm = RounDDataModule(str(copy_root), cache_dir=str(tmp_path / "cache"), preprocess_workers=1, map_radius_m=5.0)
    scenes = dm.scene_files("train")
    assert scenes and dm.num_skipped == {"train": 0}


# --- CSV headers and bytes -----------------------------------------------------------------------------------------


def _rewrite_bytes(path: Path, edit) -> Path:
    path.write_bytes(edit(path.read_bytes()))
    return path


def _quote_header(data: bytes) -> bytes:
    head, rest = data.split(b"\n", 1)
    return b",".join(b'"' + c + b'"' for c in head.split(b",")) + b"\n" + rest


HEADER_VARIANTS = {
    "byte-order mark": lambda data: b"\xef\xbb\xbf" + data,
    "CRLF line ends": lambda data: data.replace(b"\n", b"\r\n"),
    # Excel for Mac's "CSV (Macintosh)": the header reader crashed (csv.Error: new-line character in unquoted field).
    "CR line ends": lambda data: data.replace(b"\n", b"\r"),
    "CR line ends and a quoted header": lambda data: _quote_header(data).replace(b"\n", b"\r"),
    "spaces after commas in the header": lambda data: data.replace(b",", b", ", data.index(b"\n")),
    "quoted header": _quote_header,
}


@pytest.mark.parametrize("variant", sorted(HEADER_VARIANTS))
def test_header_variants_read_as_the_clean_file(levelx_root, copy_root, variant):
    clean = (
        read_recording_meta(_data(levelx_root, "00_recordingMeta.csv"), ROUND),
        read_tracks_meta(_data(levelx_root, "00_tracksMeta.csv"), ROUND),
        read_tracks(_data(levelx_root, "00_tracks.csv"), ROUND),
    )
    for name in ("00_recordingMeta.csv", "00_tracksMeta.csv", "00_tracks.csv"):
        _rewrite_bytes(_data(copy_root, name), HEADER_VARIANTS[variant])
    meta = read_recording_meta(_data(copy_root, "00_recordingMeta.csv"), ROUND)
    tmeta = read_tracks_meta(_data(copy_root, "00_tracksMeta.csv"), ROUND)
    tracks = read_tracks(_data(copy_root, "00_tracks.csv"), ROUND)
    assert meta == clean[0]
    assert list(tmeta.class_name) == list(clean[1].class_name)
    np.testing.assert_array_equal(tmeta.track_id, clean[1].track_id)
    for field in ("track_id", "frame", "x", "y", "heading_deg", "vx", "vy"):
        np.testing.assert_array_equal(getattr(tracks, field), getattr(clean[2], field))


def test_non_utf8_bytes_name_the_file_row_and_column(copy_root):
    meta = _rewrite_bytes(_data(copy_root, "00_tracksMeta.csv"), lambda d: d.replace(b"pedestrian", b"pedestri\xe4n"))
    with pytest.raises(DataError) as info:
        read_tracks_meta(meta, ROUND)
    # The pedestrian is the 4th track: data row 4, file line 5.
    assert info.value.path == str(meta)
    assert info.value.problem == "row 4 (line 5): value b'pedestri\\xe4n' in column 'class' is not UTF-8 text"
    tracks = _rewrite_bytes(_data(copy_root, "00_tracks.csv"), lambda d: d.replace(b"trackLifetime", b"trackL\xe4fetime"))
    with pytest.raises(DataError, match=r"header \(line 1\) is not UTF-8 text") as info:
        read_tracks(tracks, ROUND)
    assert info.value.path == str(tracks)


def test_truncated_tracks_name_the_cut_line(copy_root):
    path = _data(copy_root, "00_tracks.csv")
    lines = path.read_bytes().split(b"\n")
    cut = 1000  # 0-based: file line 1001 loses its end, and the file ends there
    path.write_bytes(b"\n".join(lines[:cut]) + b"\n" + lines[cut][:30])
    with pytest.raises(DataError) as info:
        read_tracks(path, ROUND)
    assert info.value.path == str(path)
    assert info.value.problem.startswith(f"line {cut + 1}: ") and "fields where the header has 17" in info.value.problem


@pytest.mark.parametrize("name", ["00_tracks.csv", "00_recordingMeta.csv"])
def test_last_line_cut_inside_a_number_is_refused(copy_root, name):
    """A partial download whose last line ends inside its last number (0.0101 of 0.01016015136165888) has the right
    number of fields and was read silently with the wrong value."""
    path = _data(copy_root, name)
    data = path.read_bytes()
    assert data.endswith(b"\n")
    cut = data[:-1][: data[:-1].rindex(b",") + 5]  # the last field keeps its first 4 characters
    path.write_bytes(cut)
    lines = cut.split(b"\n")
    reader = read_tracks if name == "00_tracks.csv" else read_recording_meta
    with pytest.raises(DataError) as info:
        reader(path, ROUND)
    assert info.value.path == str(path)
    assert info.value.problem == (
        f"row {len(lines) - 1} (line {len(lines)}): the file ends inside this line, without a newline, so its last "
        f"value may be cut short (a partial download?): {lines[-1][-60:].decode()!r}; download the file again, or, "
        f"if it is complete, end it with a newline"
    )
    path.write_bytes(cut + b"\n")  # a complete last line reads
    reader(path, ROUND)


@pytest.mark.parametrize("name", ["00_tracks.csv", "00_tracksMeta.csv"])
@pytest.mark.parametrize("cut", ["after the required columns", "inside them"])
def test_file_cut_inside_its_header_is_refused_as_cut(copy_root, name, cut):
    """A download cut inside line 1 said "unreadable value: Could not skip initial 1 rows from CSV file" (pyarrow's
    words) or named the columns after the cut as missing, not that the file is cut."""
    path = _data(copy_root, name)
    header = path.read_bytes().split(b"\n", 1)[0]
    kept = header[: header.rindex(b",")] if cut == "after the required columns" else header[:13]
    path.write_bytes(kept)
    reader = read_tracks if name == "00_tracks.csv" else read_tracks_meta
    with pytest.raises(DataError) as info:
        reader(path, ROUND)
    assert info.value.path == str(path)
    assert info.value.problem == (
        f"line 1 (the header): the file ends inside this line, without a newline, so its last value may be cut short "
        f"(a partial download?): {kept[-60:].decode()!r}; download the file again, or, if it is complete, end it "
        f"with a newline"
    )


def test_interaction_last_line_cut_is_refused(tmp_path):
    from datamodules.interaction_reader import read_interaction_csv

    root = files.write_interaction_recording(tmp_path / "i", duration_s=10.0)
    path = root / "recorded_trackfiles" / files.SCENARIO / "vehicle_tracks_000.csv"
    data = path.read_bytes()
    path.write_bytes(data[:-3])  # "...,1.9" loses its last digit and the newline
    with pytest.raises(DataError) as info:
        read_interaction_csv(path)
    rows = data.count(b"\n") - 1
    assert info.value.path == str(path)
    assert info.value.problem.startswith(f"row {rows} (line {rows + 1}): the file ends inside this line")


# A copy interrupted on its way to a disk, or a preallocated download that never finished, leaves runs of NUL bytes
# with no line break in them.
ZEROED = {
    # where: (how the file is damaged, the problem, or its start when the rest names a length)
    "the whole file": (lambda data: b"\x00" * (8 << 20),
                       "line 1 (the header) has no line break in its first 1048576 bytes (it begins "
                       "'\\x00\\x00\\x00\\x00\\x00\\x00\\x00\\x00'): no CSV file of this dataset (zero-filled, "
                       "binary or compressed?); download the file again"),
    # csv.Error "field larger than field limit (131072)" escaped as a traceback.
    "its first 200 KB": (lambda data: b"\x00" * 200_000 + data,
                         "header (line 1) is not a CSV line (field larger than field limit (131072)) (it begins "
                         "'\\x00\\x00\\x00\\x00\\x00\\x00\\x00\\x00')"),
    # pyarrow's "straddling object straddles two block boundaries (try to increase block size?)", without a row.
    "2 MB after line 3": (lambda data: b"\n".join(data.split(b"\n", 3)[:3]) + b"\n" + b"\x00" * (2 << 20)
                          + data.split(b"\n", 3)[3],
                          "line 4 is longer than 1048576 bytes (it begins '\\x00\\x00\\x00\\x00\\x00\\x00\\x00\\x00'): "
                          "no row of this dataset is (a zero-filled or corrupt region?); download the file again"),
}  # fmt: skip


@pytest.mark.parametrize("where", sorted(ZEROED))
def test_zero_filled_region_is_refused_in_one_line(copy_root, where):
    """Besides the two crashes noted above, a tracks file of NULs alone was read in quadratic time looking for its
    header's end (40 s for 20 MB: half an hour for a real 150 MB file) before it was refused."""
    import time

    damage, problem = ZEROED[where]
    path = _data(copy_root, "00_tracks.csv")
    path.write_bytes(damage(path.read_bytes()))
    started = time.perf_counter()
    with pytest.raises(DataError) as info:
        read_tracks(path, ROUND)
    assert time.perf_counter() - started < 2.0
    assert info.value.path == str(path)
    assert info.value.problem == problem


def test_values_quoted_in_an_error_are_cut_short(copy_root):
    """The value an error quotes is at most 80 characters and its length: a class of 500,000 characters (a damaged
    file) was a message of half a megabyte."""
    path = _data(copy_root, "00_tracksMeta.csv")
    path.write_bytes(path.read_bytes().replace(b"pedestrian", b"p" * 500_000))
    with pytest.raises(DataError) as info:
        read_tracks_meta(path, ROUND)
    assert info.value.problem.startswith(f"row 4 (line 5): unknown class {'p' * 80!r}... (500000 characters); ")
    meta = _data(copy_root, "00_recordingMeta.csv")
    meta.write_bytes(b"\x00" * 100_000 + meta.read_bytes())  # the first name, recordingId, is lost in the NULs
    with pytest.raises(DataError) as info:
        read_recording_meta(meta, ROUND)
    assert info.value.problem.startswith(f"header (line 1) is missing column(s) ['recordingId']; found "
                                         f"[{chr(0) * 80!r}... (100011 characters), 'locationId', ")
    tracks = _data(copy_root, "00_tracks.csv")
    data = tracks.read_bytes()
    head, first, rest = data.split(b"\n", 2)
    fields = first.split(b",")
    fields[4] = b"9" * 80 + b"x" * 1000  # xCenter
    tracks.write_bytes(head + b"\n" + b",".join(fields) + b"\n" + rest)
    with pytest.raises(DataError) as info:
        read_tracks(tracks, ROUND)
    assert info.value.problem == (
        f"row 1 (line 2): unreadable value {'9' * 80!r}... (1080 characters) in column 'xCenter' (expected double)"
    )


@pytest.mark.parametrize("name", ["00_tracks.csv", "00_tracksMeta.csv"])
def test_two_files_joined_name_the_second_header(copy_root, name):
    """``cat`` of two CSV files keeps the second header as a data line: it was "unreadable value 'trackId' in column
    'trackId' (expected int64)", as if a value were damaged."""
    path = _data(copy_root, name)
    data = path.read_bytes()
    path.write_bytes(data + data)
    row = data.count(b"\n")  # data rows of the first file, plus one: the second header
    reader = read_tracks if name == "00_tracks.csv" else read_tracks_meta
    with pytest.raises(DataError) as info:
        reader(path, ROUND)
    assert info.value.path == str(path)
    assert info.value.problem == (
        f"row {row} (line {row + 1}): the header again ('trackId' in column 'trackId'): two files were joined into "
        f"one; split them, or remove this line if they are one recording's"
    )


def test_a_column_named_twice_is_refused(copy_root):
    """tracksMeta with a second ``class`` column (all pedestrians) was read from the first, without a word."""
    path = _data(copy_root, "00_tracksMeta.csv")
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    path.write_text("\n".join([lines[0] + ",class"] + [line + ",pedestrian" for line in lines[1:]]) + "\n")
    with pytest.raises(DataError) as info:
        read_tracks_meta(path, ROUND)
    assert info.value.path == str(path)
    assert info.value.problem == (
        f"header (line 1) names column 'class' 2 times (fields {[header.index('class') + 1, len(header) + 1]}), so "
        f"which holds its values is ambiguous; rename or remove the others"
    )


@pytest.mark.parametrize("reader", ["tracks", "interaction"])
def test_stray_quote_that_swallows_lines_is_refused(tmp_path, reader):
    """One '"' before a value: pyarrow read a quoted value across the line breaks after it, and in a file of more
    than one 1 MB block the swallowed rows (8,226 of a generated rounD file's 19,993, fourteen whole tracks) were lost
    without a word (in a smaller file pyarrow counts the fields and says so). INTERACTION's reader, which has no
    tracksMeta to compare with, read this file; levelX's found a gap in frames, or not, by where the swallow ended."""
    from datamodules.interaction_reader import read_interaction_csv

    if reader == "tracks":
        root = files.write_levelx(tmp_path / "round", "round", duration_s=120.0)
        path, read = _data(root, "00_tracks.csv"), lambda p: read_tracks(p, ROUND)
    else:
        root = files.write_interaction_recording(tmp_path / "i", duration_s=720.0)
        path, read = root / "recorded_trackfiles" / files.SCENARIO / "vehicle_tracks_000.csv", read_interaction_csv
    assert path.stat().st_size > 1.5e6
    lines = path.read_bytes().split(b"\n")
    line = len(lines) // 3
    cells = lines[line].split(b",")
    cells[4] = b'"' + cells[4]  # a position column in both layouts
    lines[line] = b",".join(cells)
    path.write_bytes(b"\n".join(lines))
    with pytest.raises(DataError) as info:
        read(path)
    data_lines = len(lines) - 2  # the header, and the empty string after the last newline
    match = re.fullmatch(
        rf"line {line + 1}: a '\"' here \(or after\) opens a quoted value that runs past the end of its line, so "
        rf"(\d+) of the file's {data_lines} data lines were read into it and lost; remove the stray quote",
        info.value.problem,
    )
    assert info.value.path == str(path) and match, info.value.problem
    assert 0 < int(match[1]) < data_lines


def test_tracks_file_cut_between_two_tracks_is_refused(copy_root):
    """A tracks file cut at the line break before its last track (a partial download ending on a newline) passed
    every check and lost that track."""
    path = _data(copy_root, "00_tracks.csv")
    lines = path.read_bytes().split(b"\n")[:-1]
    last = lines[-1].split(b",")[1]  # trackId
    kept = [line for line in lines if line.split(b",")[1] != last]
    path.write_bytes(b"\n".join(kept) + b"\n")
    with pytest.raises(DataError) as info:
        _load(copy_root)
    assert info.value.path == str(path)
    assert info.value.problem == (
        f"has no rows of track {int(last)} (1 of the 4 tracks of 00_tracksMeta.csv are missing, the first at its row "
        f"{int(last) + 1} (line {int(last) + 2})): a cut or incomplete file?"
    )


def _drop_track(path: Path, track_id: bytes) -> None:
    """``path`` without the rows of ``track_id`` (its second column), cut as a partial download on a newline."""
    lines = path.read_bytes().split(b"\n")[:-1]
    path.write_bytes(b"\n".join(line for line in lines if line.split(b",")[1] != track_id) + b"\n")


def test_tracks_and_tracks_meta_cut_at_the_same_track_are_refused(copy_root):
    """Both files cut before their last track agree with each other: the track was lost without a word.
    recordingMeta's numTracks (4, the tracks written) is the count that catches it."""
    import pandas as pd

    meta_path = _data(copy_root, "00_tracksMeta.csv")
    expected = int(pd.read_csv(_data(copy_root, "00_recordingMeta.csv")).numTracks[0])
    last = str(int(pd.read_csv(meta_path).trackId.max())).encode()
    for name in ("00_tracks.csv", "00_tracksMeta.csv"):
        _drop_track(_data(copy_root, name), last)
    with pytest.raises(DataError) as info:
        _load(copy_root)
    assert info.value.path == str(meta_path)
    assert info.value.problem.startswith(
        f"has {expected - 1} tracks, but 00_recordingMeta.csv says numTracks {expected}: a cut or incomplete download"
    )


def test_highd_tracks_and_tracks_meta_cut_at_the_same_track_are_refused(tmp_path):
    """highD's recordingMeta has no numTracks: it counts its tracks (every one a Car or a Truck) in numVehicles,
    which was not read, so both files cut before the same track were read without a word."""
    import pandas as pd

    from datamodules.ind_extractor import IndSettings, load_recording

    root = files.write_highd(tmp_path / "highd", duration_s=30.0)
    meta_path = _data(root, "01_tracksMeta.csv")
    expected = int(pd.read_csv(_data(root, "01_recordingMeta.csv")).numVehicles[0])
    assert expected == len(pd.read_csv(meta_path))
    last = int(pd.read_csv(meta_path).id.max())
    for name in ("01_tracks.csv", "01_tracksMeta.csv"):
        table = pd.read_csv(_data(root, name))
        table[table.id != last].to_csv(_data(root, name), index=False)
    with pytest.raises(DataError) as info:
        load_recording(_data(root, "01_tracks.csv"), IndSettings(maps_dir=str(root), dataset="highd"))
    assert info.value.path == str(meta_path)
    assert info.value.problem.startswith(
        f"has {expected - 1} tracks, but 01_recordingMeta.csv says numVehicles {expected}: a cut or incomplete download"
    )


@pytest.mark.parametrize("value", [None, "", "n/a"])
def test_recording_without_a_track_count_is_read(copy_root, value):
    """numTracks is absent from highD and unverified for uniD: a file without a number there is read as before."""
    path = _set_meta(copy_root, numTracks=value) if value is not None else _data(copy_root, "00_recordingMeta.csv")
    if value is None:
        import pandas as pd

        pd.read_csv(path).drop(columns="numTracks").to_csv(path, index=False)
    assert len(_load(copy_root).agent_type_per_track) == 4


def _angle_deg(a, b):
    return np.abs((np.asarray(a) - np.asarray(b) + 180.0) % 360.0 - 180.0)


@pytest.mark.parametrize("wrap", ["0..2pi", "-pi..pi"])
def test_heading_in_radians_is_refused(copy_root, wrap):
    """A third-party re-export with ``heading`` in radians was read as degrees: every agent pointed within 6.3 deg
    of +x, without a word."""
    import pandas as pd

    path = _data(copy_root, "00_tracks.csv")
    table = pd.read_csv(path)
    degrees = table.heading if wrap == "0..2pi" else (table.heading + 180.0) % 360.0 - 180.0
    value = np.deg2rad(degrees.to_numpy())
    table.assign(heading=value).to_csv(path, index=False)
    vx, vy = table.xVelocity.to_numpy(), table.yVelocity.to_numpy()
    differ = _angle_deg(value, degrees) >= 2.0  # the value read as degrees against the true heading
    telling = differ & (np.hypot(vx, vy) >= 2.0)  # the truth is the direction of travel on every moving row here
    first = int(np.argmax(telling))
    with pytest.raises(DataError) as info:
        read_tracks(path, ROUND)
    assert info.value.path == str(path)
    assert info.value.problem == (
        f"column 'heading' holds radians, not degrees: every value is within +-2 pi, and on {int(differ.sum())} rows "
        f"the values read as degrees and as radians point 2 deg or more apart, and of the {int(telling.sum())} of "
        f"them faster than 2 m/s, {int(telling.sum())} point nearer their velocity's direction read as radians "
        f"(row {first + 1} (line {first + 2}): heading {value[first]:g} is {value[first]:g} deg read as degrees, "
        f"{degrees[first]:.1f} deg read as radians, and its velocity points to "
        f"{np.rad2deg(np.arctan2(vy[first], vx[first])):.1f} deg at {np.hypot(vx[first], vy[first]):.3g} m/s); "
        f"convert the column to degrees (counter-clockwise from +x), as in the levelX download"
    )


#: The closed-form scene: every car drives straight at 10 m/s, 4 s at 25 Hz, a few degrees off +x (degrees).
ALONG_X_HEADINGS = (-4.0, -1.5, 1.5, 4.0)
ALONG_X_FRAMES, ALONG_X_SPEED = 100, 10.0


def _along_x_tracks(tmp_path: Path, written: list, speed: float = ALONG_X_SPEED) -> Path:
    """rounD's ``00_tracks.csv`` of cars driving straight at ``ALONG_X_HEADINGS`` (deg), the heading column of car k
    holding ``written[k]``; every column of the real files."""
    import pandas as pd

    from datamodules.ind_reader import TRACKS_COLUMNS

    t = np.arange(ALONG_X_FRAMES) / 25.0
    parts = []
    for tid, (theta, value) in enumerate(zip(ALONG_X_HEADINGS, written)):
        c, s = np.cos(np.deg2rad(theta)), np.sin(np.deg2rad(theta))
        part = pd.DataFrame({name: 0.0 for name in TRACKS_COLUMNS}, index=range(ALONG_X_FRAMES))
        part = part.assign(recordingId=0, trackId=tid, frame=np.arange(ALONG_X_FRAMES), xCenter=10.0 + speed * c * t,
                           yCenter=-50.0 - 5.0 * tid + speed * s * t, heading=value, width=1.9, length=4.6,
                           xVelocity=speed * c, yVelocity=speed * s, lonVelocity=speed)  # fmt: skip
        parts.append(part)
    path = tmp_path / "data" / "00_tracks.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    pd.concat(parts)[list(TRACKS_COLUMNS)].to_csv(path, index=False)
    return path


def _readings_differ_deg(theta_deg: float, wrap: str) -> float:
    """How far apart theta's radians, written with ``wrap``, point read as degrees and as radians (closed form):
    |theta| (1 - pi / 180), and 2 pi more for a negative theta written in 0..2 pi."""
    return abs(theta_deg) * (1.0 - np.pi / 180.0) + (2.0 * np.pi if wrap == "0..2pi" and theta_deg < 0 else 0.0)


def _as_radians(theta_deg: float, wrap: str) -> float:
    value = np.deg2rad(theta_deg)
    return value % (2.0 * np.pi) if wrap == "0..2pi" else value


@pytest.mark.parametrize("wrap", ["0..2pi", "-pi..pi"])
def test_heading_in_radians_of_traffic_along_x_is_refused(tmp_path, wrap):
    """Every car driving along +x: read as degrees, a radian column points within 20 deg of the velocity as well as
    read as radians, so the old rule (the share of rows within 20 deg) read it as degrees, each car up to 10 deg off
    (-4 deg written as 6.21 rad was read as 6.21 deg). Which reading is nearer tells them apart."""
    path = _along_x_tracks(tmp_path, [_as_radians(theta, wrap) for theta in ALONG_X_HEADINGS])
    telling = [theta for theta in ALONG_X_HEADINGS if _readings_differ_deg(theta, wrap) >= 2.0]
    rows = ALONG_X_FRAMES * len(telling)
    assert rows == ALONG_X_FRAMES * (3 if wrap == "0..2pi" else 2)
    value = _as_radians(ALONG_X_HEADINGS[0], wrap)
    with pytest.raises(DataError) as info:
        read_tracks(path, ROUND)
    assert info.value.path == str(path)
    assert info.value.problem == (
        f"column 'heading' holds radians, not degrees: every value is within +-2 pi, and on {rows} rows the values "
        f"read as degrees and as radians point 2 deg or more apart, and of the {rows} of them faster than 2 m/s, "
        f"{rows} point nearer their velocity's direction read as radians (row 1 (line 2): heading {value:g} is "
        f"{value:g} deg read as degrees, {np.rad2deg(value):.1f} deg read as radians, and its velocity points to "
        f"-4.0 deg at 10 m/s); convert the column to degrees (counter-clockwise from +x), as in the levelX download"
    )


def test_heading_in_degrees_of_traffic_along_x_is_read(tmp_path):
    """Degrees written in (-180, 180]: every value of traffic along +x is within +-2 pi, as radians are, and it is
    read as it is (read as radians, 4 deg would point 229 deg off the velocity)."""
    path = _along_x_tracks(tmp_path, list(ALONG_X_HEADINGS))
    np.testing.assert_array_equal(read_tracks(path, ROUND).heading_deg, np.repeat(ALONG_X_HEADINGS, ALONG_X_FRAMES))


def test_heading_whose_unit_changes_nothing_is_read(tmp_path):
    """Radians of cars within 1 deg of +x: read as degrees they point less than 2 deg from the truth, within a
    tracker's heading noise, so the unit cannot be told and does not matter: the file is read as it is."""
    headings = [-1.0, -0.5, 0.5, 1.0]
    path = _along_x_tracks(tmp_path, list(np.deg2rad(headings)))
    tracks = read_tracks(path, ROUND)
    np.testing.assert_array_equal(tracks.heading_deg, np.repeat(np.deg2rad(headings), ALONG_X_FRAMES))
    assert _angle_deg(tracks.heading_deg, np.repeat(headings, ALONG_X_FRAMES)).max() < 2.0


def test_heading_of_standing_agents_in_either_unit_is_refused_as_ambiguous(tmp_path):
    """Values within +-2 pi whose readings differ, on agents that do not move: the velocity cannot tell the unit,
    and degrees were read without a word."""
    value = np.deg2rad(ALONG_X_HEADINGS[0])
    path = _along_x_tracks(tmp_path, list(np.deg2rad(ALONG_X_HEADINGS)), speed=0.0)
    with pytest.raises(DataError) as info:
        read_tracks(path, ROUND)
    assert info.value.path == str(path)
    assert info.value.problem == (
        f"column 'heading' may hold degrees or radians, and the tracks do not tell which: every value is within "
        f"+-2 pi, and on 200 rows the values read as degrees and as radians point 2 deg or more apart (row 1 (line "
        f"2): heading {value:g} is {value:g} deg read as degrees, -4.0 deg read as radians, and it moves at 0 m/s, too "
        f"slow to tell a direction of travel), but only 0 of them move faster than 2 m/s within 20 deg of either reading (10 are "
        f"needed); convert the column to degrees (counter-clockwise from +x), as in the levelX download"
    )


def test_heading_of_mixed_units_is_refused_as_ambiguous(tmp_path):
    """Two cars written in radians and two in degrees (two re-exports joined): half the moving rows point along the
    velocity read as radians, half read as degrees; the file was read as degrees without a word."""
    written = [np.deg2rad(ALONG_X_HEADINGS[0]), ALONG_X_HEADINGS[1], ALONG_X_HEADINGS[2],
               np.deg2rad(ALONG_X_HEADINGS[3])]  # fmt: skip
    # -4 and 4 deg as radians differ by 3.9 deg read both ways; -1.5 and 1.5 as degrees by 84.4 deg.
    assert _angle_deg(np.rad2deg(1.5), 1.5) >= 2.0 and _readings_differ_deg(4.0, "-pi..pi") >= 2.0
    path = _along_x_tracks(tmp_path, written)
    with pytest.raises(DataError) as info:
        read_tracks(path, ROUND)
    assert info.value.problem == (
        f"column 'heading' may hold degrees or radians, and the tracks do not tell which: every value is within "
        f"+-2 pi, and on 400 rows the values read as degrees and as radians point 2 deg or more apart (row 1 (line "
        f"2): heading {written[0]:g} is {written[0]:g} deg read as degrees, -4.0 deg read as radians, and its "
        f"velocity points to -4.0 deg at 10 m/s), but of the 400 of them faster than 2 m/s, 200 point nearer their "
        f"velocity's direction read as radians and 200 read as degrees; convert the column to degrees "
        f"(counter-clockwise from +x), as in the levelX download"
    )


def test_heading_of_reversing_and_standing_agents_is_read_as_degrees(copy_root):
    """Degrees whose heading is not the velocity's direction (a car reversing, a standing pedestrian turning within
    a few degrees of +x) are the real files' own: read as they are."""
    import pandas as pd

    path = _data(copy_root, "00_tracks.csv")
    table = pd.read_csv(path)
    straight, standing = table.trackId == 2, table.trackId == 3
    table.loc[straight, "heading"] = 180.0  # moving along +x, pointing to -x
    table.loc[standing, ["xVelocity", "yVelocity"]] = 0.0
    table.loc[standing, "heading"] = np.linspace(0.0, 5.0, int(standing.sum()))
    table.to_csv(path, index=False)
    np.testing.assert_allclose(np.sort(read_tracks(path, ROUND).heading_deg), np.sort(table.heading.to_numpy()))


def _telling_baselines(table, track: str, position: str, velocity: str, rate: float) -> tuple[int, int]:
    """(baselines of 5 frames of one track on which the positions and the trapezoid-integrated velocity both move
    0.1 m or more along the axis, how many of them in opposite directions), counted with pandas per track."""
    telling = opposite = 0
    for _, rows in table.groupby(track, sort=False):
        pos, vel = rows[position].to_numpy(), rows[velocity].to_numpy()
        moved = pos[5:] - pos[:-5]
        steps = 0.5 * (vel[1:] + vel[:-1])
        integrated = np.convolve(steps, np.ones(5), mode="valid") / rate
        tells = (np.abs(moved) >= 0.1) & (np.abs(integrated) >= 0.1)
        telling += int(tells.sum())
        opposite += int((tells & (np.sign(moved) != np.sign(integrated))).sum())
    return telling, opposite


def test_velocity_of_the_wrong_sign_is_refused(copy_root):
    """The frame-rate check compares speeds: a yVelocity of the wrong sign (a re-export that flipped y) passed every
    check, and every heading and forecast pointed backwards along y. The first circle car (phase 0) starts moving
    along +y: over its first 5 frames it moves R sin(5 w / 25) m, and the flipped column integrates (trapezoids)
    to minus that, nearly."""
    import pandas as pd

    path = _data(copy_root, "00_tracks.csv")
    table = pd.read_csv(path)
    table = table.assign(yVelocity=-table.yVelocity)
    table.to_csv(path, index=False)
    telling, opposite = _telling_baselines(table, "trackId", "yCenter", "yVelocity", 25.0)
    assert opposite == telling > 50
    w = files.SPEED_MPS / files.RADIUS_M
    moved = files.RADIUS_M * np.sin(w * 5 / 25.0)
    t = np.arange(6) / 25.0
    integrated = -np.sum(0.5 * (np.cos(w * t[1:]) + np.cos(w * t[:-1]))) * files.SPEED_MPS / 25.0
    with pytest.raises(DataError) as info:
        _load(copy_root)
    assert info.value.path == str(path)
    assert info.value.problem == (
        f"column 'yVelocity' points against the positions' motion: on {opposite} of the {telling} stretches of 5 "
        f"frames over which both move 0.1 m or more along y, they move in opposite directions (row 1 (line 2): "
        f"track 0 moves {moved:+.3g} m along y over 5 frames, and yVelocity integrates to {integrated:+.3g} m); "
        f"correct the sign of yVelocity"
    )


def test_highd_y_velocity_is_in_the_files_downward_frame(tmp_path):
    """highD's y points down; that its yVelocity does too is inferred (LEVELX_FORMAT.md). A car drifting down the
    image (y growing) with a positive yVelocity is read; with a negative one the error says which inference the
    file breaks."""
    import pandas as pd

    from datamodules.ind_extractor import IndSettings, load_recording

    root = files.write_highd(tmp_path / "highd", duration_s=20.0)
    path = _data(root, "01_tracks.csv")
    table = pd.read_csv(path)
    drifting = table.id == 1
    frames = table.frame[drifting] - table.frame[drifting].min()
    table.loc[drifting, "y"] += 0.875 * frames / 25.0  # a lane change: 3.5 m in 4 s
    table.loc[drifting, "yVelocity"] = 0.875
    table.to_csv(path, index=False)
    settings = IndSettings(maps_dir=str(root), dataset="highd")
    recording = load_recording(path, settings)
    assert np.all(recording.tracks.vy[recording.tracks.track_id == 1] == -0.875)  # y up: drifting down
    table = table.assign(yVelocity=-table.yVelocity)
    table.to_csv(path, index=False)
    telling, opposite = _telling_baselines(table.sort_values(["id", "frame"]), "id", "y", "yVelocity", 25.0)
    first = int(np.flatnonzero(drifting)[0])  # the file is sorted by frame: track 1's first row
    with pytest.raises(DataError) as info:
        load_recording(path, settings)
    assert info.value.path == str(path)
    assert info.value.problem == (
        f"column 'yVelocity' points against the positions' motion: on {opposite} of the {telling} stretches of 5 "
        f"frames over which both move 0.1 m or more along y, they move in opposite directions (row {first + 1} "
        f"(line {first + 2}): track 1 moves {0.875 * 5 / 25:+.3g} m along y over 5 frames, and yVelocity integrates "
        f"to {-0.875 * 5 / 25:+.3g} m) (highD's y points down and the reader negates y and yVelocity together: "
        f"LEVELX_FORMAT.md infers that yVelocity is in the file's downward frame too, and this file's is not?); "
        f"correct the sign of yVelocity"
    )
    assert opposite == telling >= 50


# --- values past the physical bounds -------------------------------------------------------------------------------

#: (column, value, bound) of a levelX tracks file: finite, but corrupt.
PAST_THE_BOUNDS = [("xCenter", 1e308, 1e7), ("yCenter", -1e30, 1e7), ("xVelocity", 1e308, 100.0),
                   ("yVelocity", -250.0, 100.0)]  # fmt: skip


@pytest.mark.parametrize(("column", "value", "bound"), PAST_THE_BOUNDS)
def test_levelx_value_past_the_physical_bounds_names_the_row(copy_root, column, value, bound):
    """xCenter = 1e308 m in one row (finite, so every check passed) put inf in the float32 arrays of every scene that
    saw the row, and the cache kept them: the training loss then went NaN. Now the row is refused."""
    import pandas as pd

    path = _data(copy_root, "00_tracks.csv")
    table = pd.read_csv(path)
    row = len(table) // 2
    table.loc[row, column] = value
    table.to_csv(path, index=False)
    with pytest.raises(DataError) as info:
        _load(copy_root)
    assert info.value.path == str(path)
    assert info.value.problem == f"row {row + 1} (line {row + 2}): {column} is {value:.6g}; the bound is +-{bound:g}"


@pytest.mark.parametrize(("column", "value", "problem"), [
    ("width", 1e308, "width is 1e+308; the bound is +-100"),
    ("length", 500.0, "length is 500; the bound is +-100"),
    ("width", -2.0, "width is -2; a size is not negative"),
    ("length", -2.0, "length is -2; a size is not negative"),
])  # fmt: skip
def test_levelx_size_out_of_bounds_names_the_row(copy_root, column, value, problem):
    """A width of 1e308 m in tracksMeta was inf in the agent_size of every scene, and a negative one passed the
    magnitude bound (|-2| <= 100) and was each scene's agent size."""
    import pandas as pd

    path = _data(copy_root, "00_tracksMeta.csv")
    table = pd.read_csv(path)
    table.loc[2, column] = value
    table.to_csv(path, index=False)
    with pytest.raises(DataError) as info:
        _load(copy_root)
    assert info.value.path == str(path)
    assert info.value.problem == f"row 3 (line 4): {problem}"


@pytest.mark.parametrize("column", ["width", "height"])
def test_highd_negative_corner_offset_names_the_row(tmp_path, column):
    """highD's box centre is (x + width/2, y + height/2): a negative width or height moved it the wrong way, read on
    without a word."""
    import pandas as pd

    from datamodules.levelx_formats import HIGHD

    root = files.write_highd(tmp_path / "highd", duration_s=10.0)
    path = _data(root, "01_tracks.csv")
    table = pd.read_csv(path)
    row = len(table) // 2
    table.loc[row, column] = -4.5
    table.to_csv(path, index=False)
    with pytest.raises(DataError) as info:
        read_tracks(path, HIGHD)
    assert info.value.path == str(path)
    assert info.value.problem == f"row {row + 1} (line {row + 2}): {column} is -4.5; a size is not negative"


@pytest.mark.parametrize(("value", "what"), [
    ("nan;12.59;16.43", "must be finite y values within +-1e+07 m"),
    ("8.51;inf", "must be finite y values within +-1e+07 m"),
    ("8.51;1e300", "must be finite y values within +-1e+07 m"),
    ("8.51;;16.43", "has an empty value between its ';'s"),
])  # fmt: skip
def test_highd_lane_marking_that_is_no_finite_line_names_the_field(tmp_path, value, what):
    """NaN passed the increasing check (it compares False) and inf or 1e300 passed it too: each became a lane line
    at NaN or inf in every scene. An empty value between two was skipped, merging two lanes."""
    import pandas as pd

    from datamodules.levelx_formats import HIGHD

    root = files.write_highd(tmp_path / "highd", duration_s=10.0)
    path = _data(root, "01_recordingMeta.csv")
    table = pd.read_csv(path)
    table["upperLaneMarkings"] = value
    table.to_csv(path, index=False)
    with pytest.raises(DataError) as info:
        read_recording_meta(path, HIGHD)
    assert info.value.path == str(path)
    assert info.value.problem == f"row 1 (line 2): upperLaneMarkings {what}, got {value!r}"


def test_highd_lane_markings_with_a_trailing_separator_are_read(tmp_path):
    import pandas as pd

    from datamodules.levelx_formats import HIGHD

    root = files.write_highd(tmp_path / "highd", duration_s=10.0)
    path = _data(root, "01_recordingMeta.csv")
    table = pd.read_csv(path)
    table["upperLaneMarkings"] = "8.51;12.59;16.43;"
    table.to_csv(path, index=False)
    assert read_recording_meta(path, HIGHD).upper_lane_markings == files.HIGHD_UPPER


@pytest.mark.parametrize("column", ["length", "width"])
def test_interaction_negative_size_names_the_row(tmp_path, column):
    import pandas as pd

    from datamodules.interaction_reader import read_interaction_csv

    root = files.write_interaction_recording(tmp_path / "i", duration_s=10.0)
    path = root / "recorded_trackfiles" / files.SCENARIO / "vehicle_tracks_000.csv"
    table = pd.read_csv(path)
    row = len(table) - 3
    table.loc[row, column] = -1.9
    table.to_csv(path, index=False)
    with pytest.raises(DataError) as info:
        read_interaction_csv(path)
    assert info.value.path == str(path)
    assert info.value.problem == f"row {row + 1} (line {row + 2}): {column} is -1.9; a size is not negative"


@pytest.mark.parametrize(("column", "value", "bound"), [("x", 1e308, 1e7), ("vy", -1e5, 100.0), ("length", 1e308, 100.0)])
def test_interaction_value_past_the_physical_bounds_names_the_row(tmp_path, column, value, bound):
    import pandas as pd

    from datamodules.interaction_reader import read_interaction_csv

    root = files.write_interaction_recording(tmp_path / "i", duration_s=10.0)
    path = root / "recorded_trackfiles" / files.SCENARIO / "vehicle_tracks_000.csv"
    table = pd.read_csv(path)
    row = len(table) - 3
    table.loc[row, column] = value
    table.to_csv(path, index=False)
    with pytest.raises(DataError) as info:
        read_interaction_csv(path)
    assert info.value.path == str(path)
    assert info.value.problem == f"row {row + 1} (line {row + 2}): {column} is {value:.6g}; the bound is +-{bound:g}"


@pytest.mark.parametrize("value", [1e308, 2.0**31])
def test_interaction_case_id_past_int64_names_the_row(tmp_path, value):
    """case_id 1e308 (a whole number, as the challenge writes case ids as floats) was cast to -9223372036854775808
    and named its scenes so."""
    import pandas as pd

    from datamodules.interaction_reader import read_interaction_csv

    root = files.write_interaction_recording(tmp_path / "i", duration_s=10.0)
    path = tmp_path / "cases.csv"
    table = pd.read_csv(root / "recorded_trackfiles" / files.SCENARIO / "vehicle_tracks_000.csv")
    table.insert(0, "case_id", 1.0)
    table.loc[len(table) // 2 :, "case_id"] = value
    table.to_csv(path, index=False)
    with pytest.raises(DataError) as info:
        read_interaction_csv(path, "case")
    row = len(table) // 2
    assert info.value.path == str(path)
    # Past 2**53 a float holds no exact integer (the whole-number rule of every integer column says so first).
    bound = ("+-2**53, past which the file's number is not read exactly" if value > 2.0**53 else
             "+-2147483647 (the challenge numbers its cases from 1)")
    assert info.value.problem == f"row {row + 1} (line {row + 2}): case_id {value:g} is beyond {bound}"


@pytest.mark.parametrize("new_ids", [{1: "1000000"}, {1: "01", 2: "1"}])
def test_interaction_vehicle_ids_never_merge_two_tracks(tmp_path, new_ids):
    """A vehicle with id 1000000 got the integer id of the pedestrian file's first track, and "01" that of "1": the
    merged recording held one track fewer than the files. Every track keeps its own id (and its name)."""
    import pandas as pd

    from datamodules.interaction_reader import PEDESTRIAN_ID_BASE, merge_tracks, read_interaction_csv

    root = files.write_interaction_recording(tmp_path / "i", duration_s=10.0)
    folder = root / "recorded_trackfiles" / files.SCENARIO
    vehicle, pedestrian = folder / "vehicle_tracks_000.csv", folder / "pedestrian_tracks_000.csv"
    assert pedestrian.exists()
    table = pd.read_csv(vehicle, dtype={"track_id": str})
    old_ids = sorted(set(table.track_id), key=int)
    for k, name in new_ids.items():
        table.loc[table.track_id == old_ids[k - 1], "track_id"] = name
    table.to_csv(vehicle, index=False)
    names = list(dict.fromkeys(table.track_id))  # first appearance
    walkers = pd.read_csv(pedestrian, dtype={"track_id": str}).track_id.nunique()
    merged = merge_tracks([read_interaction_csv(vehicle, "vehicle"),
                           read_interaction_csv(pedestrian, "pedestrian", id_base=PEDESTRIAN_ID_BASE)])
    assert len(np.unique(merged.track)) == len(names) + walkers
    starts = np.flatnonzero(np.r_[True, merged.track[1:] != merged.track[:-1]])
    assert [str(n) for n in merged.name[starts][: len(names)]] == names


# --- frames that do not start at 0 ---------------------------------------------------------------------------------


def _shift_frames(root: Path, prefix: str, offset: int) -> None:
    """Add ``offset`` to every frame of recording ``prefix`` (tracks and tracksMeta), as a recording cut from a longer
    flight would number them."""
    import pandas as pd

    tracks, meta = _data(root, f"{prefix}_tracks.csv"), _data(root, f"{prefix}_tracksMeta.csv")
    table = pd.read_csv(tracks)
    table.assign(frame=table.frame + offset).to_csv(tracks, index=False)
    table = pd.read_csv(meta)
    shifted = table.assign(initialFrame=table.initialFrame + offset, finalFrame=table.finalFrame + offset)
    shifted.to_csv(meta, index=False)


def _levelx_scenes(root: Path, dataset: str, prefix: str) -> list:
    from datamodules.ind_extractor import IndSettings, load_recording, window_scenes

    maps = str(root / "maps" / "lanelets")
    settings = IndSettings(maps_dir=maps, dataset=dataset, window_stride_s=2.0)
    recording = load_recording(_data(root, f"{prefix}_tracks.csv"), settings)
    return [scene for split in ("train", "val", "test") for scene in window_scenes(recording, split, settings)]


@pytest.mark.parametrize("dataset", ["round", "highd"])
def test_levelx_frames_need_not_start_at_zero(levelx_root, tmp_path, dataset):
    """The time blocks and the grid were counted from frame 0: frames from 100000 put the whole recording in the
    last block (other scenes, other splits), after a loop over thousands of empty windows."""
    if dataset == "round":
        clean, prefix = levelx_root, "00"
    else:  # highD's frames count from 1 (LEVELX_FORMAT.md)
        clean, prefix = files.write_highd(tmp_path / "highd", duration_s=60.0), "01"
    shifted = tmp_path / "shifted"
    shutil.copytree(clean, shifted)
    _shift_frames(shifted, prefix, 100_000)
    expected = _levelx_scenes(clean, dataset, prefix)
    got = _levelx_scenes(shifted, dataset, prefix)
    assert expected and [s.scenario_id for s in got] == [s.scenario_id for s in expected]
    for a, b in zip(got, expected):
        for field in ("agent_history", "agent_history_mask", "agent_future", "agent_future_mask", "origin"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))


@pytest.mark.parametrize("dataset", ["round", "highd"])
def test_levelx_frame_a_month_late_is_refused(levelx_root, tmp_path, dataset):
    """One track's frames a month after the others' (tracks and tracksMeta agree) made time blocks of days and
    hours of empty windows. highD's file is sorted by frame: the row named is the file's, not the sorted one."""
    import pandas as pd

    from datamodules.ind_extractor import MAX_RECORDING_S

    if dataset == "round":
        root, prefix, tid = tmp_path / "round", "00", "trackId"
        shutil.copytree(levelx_root, root)
    else:
        root, prefix, tid = files.write_highd(tmp_path / "highd", duration_s=30.0), "01", "id"
    late = 30 * 24 * 3600 * 25  # frames at 25 Hz
    tracks, meta = _data(root, f"{prefix}_tracks.csv"), _data(root, f"{prefix}_tracksMeta.csv")
    table = pd.read_csv(tracks)
    moved = table[tid] == (3 if dataset == "round" else 1)
    table.loc[moved, "frame"] += late
    table.to_csv(tracks, index=False)
    table_meta = pd.read_csv(meta)
    first = table_meta[tid] == (3 if dataset == "round" else 1)
    table_meta.loc[first, ["initialFrame", "finalFrame"]] += late
    table_meta.to_csv(meta, index=False)
    row = int(np.flatnonzero(table.frame == table.frame.max())[0])  # the latest frame: farthest from the median
    span_h = (table.frame.max() - table.frame.min()) / 25 / 3600
    settings = dict(maps_dir=str(root / "maps" / "lanelets"), dataset=dataset)
    from datamodules.ind_extractor import IndSettings, load_recording

    with pytest.raises(DataError) as info:
        load_recording(tracks, IndSettings(**settings))
    assert info.value.path == str(tracks)
    assert info.value.problem == (
        f"row {row + 1} (line {row + 2}): track {table[tid][row]} at frame {table.frame.max()}: the recording would "
        f"span {span_h:.4g} h, more than the {MAX_RECORDING_S / 3600:g} h a recording can last; the value is corrupt "
        f"(correct or delete the row)"
    )


# --- recordingMeta values that cannot place the map ----------------------------------------------------------------


def _set_meta(root: Path, **values) -> Path:
    import pandas as pd

    path = _data(root, "00_recordingMeta.csv")
    pd.read_csv(path).assign(**values).to_csv(path, index=False)
    return path


def _load(root: Path, backend: str = "auto"):
    from datamodules.ind_extractor import IndSettings, load_recording

    settings = IndSettings(maps_dir=str(root / "maps" / "lanelets"), dataset="round", map_backend=backend)
    return load_recording(_data(root, "00_tracks.csv"), settings)


@pytest.mark.parametrize("backend", ["xml", "lanelet2"])
def test_utm_origin_off_the_zone_names_recording_meta(copy_root, backend):
    """lanelet2's projector used to raise a RuntimeError (latitude out of range); the XML path gave a map-less run."""
    from datamodules.ind_map import lanelet2_available

    if backend == "lanelet2" and not lanelet2_available():
        skip_or_fail_in_ci("lanelet2 is not installed (or its binary wheel does not load)")
    path = _set_meta(copy_root, xUtmOrigin=1e9)
    with pytest.raises(DataError) as info:
        _load(copy_root, backend)
    assert info.value.path == str(path)
    assert info.value.problem.startswith("row 1 (line 2): xUtmOrigin, yUtmOrigin (1000000000.0, 5641501.341) is no "
                                         "position in UTM zone 32N (easting out of range")  # fmt: skip


def test_map_of_another_place_names_the_map_and_the_origin(copy_root):
    """An origin 5 km off (or another site's map): no scene could see a map line, and the run went on without one."""
    _set_meta(copy_root, xUtmOrigin=files.X_UTM_ORIGIN + 5000.0)
    with pytest.raises(DataError) as info:
        _load(copy_root)
    assert info.value.path == str(copy_root / files.LEVELX_SITES["round"][2])
    # The lanelet spans x in [-50, 450] and the tracks x in [0, 220]; the map moves 5 km to -x: 4550 m apart.
    assert info.value.problem == (
        "lies 4550 m from every position in 00_tracks.csv: it is not the map of locationId 0, or "
        "xUtmOrigin/yUtmOrigin in 00_recordingMeta.csv are wrong"
    )


@pytest.mark.parametrize("column", ["recordingId", "locationId"])
def test_fractional_ids_are_refused(copy_root, column):
    path = _set_meta(copy_root, **{column: 0.7})
    with pytest.raises(DataError) as info:
        read_recording_meta(path, ROUND)
    assert info.value.path == str(path)
    assert info.value.problem == f"row 1 (line 2): {column} must be a whole number, got 0.7"


@pytest.mark.parametrize("value", [0.0, -25.0, 0.5, 241.0, 1e9, float("inf"), float("nan")])
def test_frame_rate_out_of_range_names_the_field(copy_root, value):
    """frameRate 1e9 was read: every recording became a few grid steps long and yielded no scene, without a word;
    0.5 fps stretched 2 s between frames into interpolated states; 0 and below were refused in other words."""
    path = _set_meta(copy_root, frameRate=value)
    with pytest.raises(DataError) as info:
        read_recording_meta(path, ROUND)
    assert info.value.path == str(path)
    if np.isnan(value):  # pandas writes NaN as an empty field
        assert info.value.problem == "row 1 (line 2): missing or NaN value in column 'frameRate'"
    elif np.isinf(value):
        assert info.value.problem == "row 1 (line 2): non-finite value in column 'frameRate'"
    else:
        assert info.value.problem == (
            f"row 1 (line 2): frameRate {value} is not a camera's frame rate in [1, 240] Hz (levelX records at 25 Hz)"
        )


@pytest.mark.parametrize("value", [1.0, 25.0, 29.97, 240.0])
def test_frame_rate_in_range_is_read(copy_root, value):
    assert read_recording_meta(_set_meta(copy_root, frameRate=value), ROUND).frame_rate == value


# --- a recording's files labelled with another recording's id -------------------------------------------------------


def _relabel(root: Path, prefix: str) -> dict[str, Path]:
    """Recording 00's files renamed to ``prefix`` (their recordingId columns still say 0), by name."""
    renamed = {}
    for name in ("tracks", "tracksMeta", "recordingMeta"):
        renamed[name] = _data(root, f"00_{name}.csv").rename(_data(root, f"{prefix}_{name}.csv"))
    return renamed


def _set_column(path: Path, column: str, value, rows=slice(None)) -> None:
    import pandas as pd

    table = pd.read_csv(path)
    table.loc[table.index[rows], column] = value
    table.to_csv(path, index=False)


@pytest.mark.parametrize("mislabelled", ["tracks", "tracksMeta", "recordingMeta"])
def test_recording_id_other_than_the_file_name_is_refused(copy_root, mislabelled):
    """07_*.csv holding recordingId 0 (a renamed download, or another recording's file) was read as recording 7:
    its scenes were named 07 and cut into recording 0's time blocks, without a word."""
    from datamodules.ind_extractor import IndSettings, load_recording

    renamed = _relabel(copy_root, "07")
    for name, path in renamed.items():
        if name != mislabelled:
            _set_column(path, "recordingId", 7)
    settings = IndSettings(maps_dir=str(copy_root / "maps" / "lanelets"), dataset="round")
    with pytest.raises(DataError) as info:
        load_recording(renamed["tracks"], settings)
    path = renamed[mislabelled]
    assert info.value.path == str(path)
    assert info.value.problem == (
        f"row 1 (line 2): recordingId 0, but the file name {path.name} says recording 7: the file belongs to another "
        f"recording (renamed, or mixed up with another download); rename it, or download the recording again"
    )


def test_tracks_mixing_two_recordings_name_the_first_foreign_row(copy_root):
    path = _data(copy_root, "00_tracks.csv")
    row = _num_data_rows(path) // 2
    _set_column(path, "recordingId", 8, slice(row, None))
    with pytest.raises(DataError) as info:
        read_tracks(path, ROUND)
    assert info.value.path == str(path)
    assert info.value.problem.startswith(f"row {row + 1} (line {row + 2}): recordingId 8, but the file name "
                                         f"00_tracks.csv says recording 0: ")  # fmt: skip


def test_recording_id_is_checked_only_where_the_file_has_one(copy_root, tmp_path):
    """A file without the column (uniD's columns are unverified) or under another name is read as before."""
    import pandas as pd

    path = _data(copy_root, "00_tracksMeta.csv")
    clean = read_tracks_meta(path, ROUND)
    pd.read_csv(path).drop(columns="recordingId").to_csv(path, index=False)
    np.testing.assert_array_equal(read_tracks_meta(path, ROUND).track_id, clean.track_id)
    other = shutil.copy(_data(copy_root, "00_tracks.csv"), tmp_path / "tracks_export.csv")
    _set_column(other, "recordingId", 3)
    assert read_tracks(other, ROUND).num_rows == _num_data_rows(other)


def test_two_file_names_for_one_recording_are_refused(copy_root):
    """``7_tracks.csv`` next to ``07_tracks.csv`` (a re-export beside the download) listed recording 7 twice: its
    scenes were extracted twice, into two sources (and could land in two splits), without a word."""
    from datamodules.levelx_datamodule import RounDDataModule

    renamed = _relabel(copy_root, "07")
    for path in renamed.values():
        _set_column(path, "recordingId", 7)
    shutil.copy(renamed["tracks"], _data(copy_root, "7_tracks.csv"))
    shutil.copy(renamed["tracksMeta"], _data(copy_root, "7_tracksMeta.csv"))
    dm = RounDDataModule(str(copy_root))
    with pytest.raises(DataError) as info:
        dm.list_sources("train")
    assert info.value.path == str(copy_root / "data")
    assert info.value.problem == (
        "recording 7 is named by 2 prefixes ('07', '7'): 07_recordingMeta.csv, 07_tracks.csv, 07_tracksMeta.csv, "
        "7_tracks.csv, 7_tracksMeta.csv; keep one set of files per recording (remove or rename the others)"
    )


def _num_data_rows(path: Path) -> int:
    return sum(1 for _ in Path(path).open()) - 1


def test_highd_recording_id_is_its_recording_meta_id(tmp_path):
    """highD's tracks have no recording id (their ``id`` is the track's); its recordingMeta's ``id`` is checked."""
    from datamodules.ind_reader import read_recording_meta as read_meta
    from datamodules.levelx_formats import HIGHD

    root = files.write_highd(tmp_path / "highd", duration_s=20.0)
    for name in ("tracks", "tracksMeta", "recordingMeta"):
        _data(root, f"01_{name}.csv").rename(_data(root, f"02_{name}.csv"))
    tracks = _data(root, "02_tracks.csv")
    assert read_tracks(tracks, HIGHD).num_rows == _num_data_rows(tracks)
    read_tracks_meta(_data(root, "02_tracksMeta.csv"), HIGHD)
    with pytest.raises(DataError) as info:
        read_meta(_data(root, "02_recordingMeta.csv"), HIGHD)
    assert info.value.path == str(_data(root, "02_recordingMeta.csv"))
    assert info.value.problem.startswith("row 1 (line 2): id 1, but the file name 02_recordingMeta.csv says recording 2")


# --- a frameRate that the tracks contradict -------------------------------------------------------------------------

#: The project's generators write every levelX format at 25 Hz (their FRAME_RATE, as the real data).
GENERATED_HZ = 25.0
#: (recording prefix, position columns) of each generated format.
GENERATED = {"ind": ("00", "xCenter", "yCenter"), "round": ("00", "xCenter", "yCenter"),
             "exid": ("00", "xCenter", "yCenter"), "highd": ("01", "x", "y")}  # fmt: skip


@pytest.fixture(scope="module")
def generated_drone(tmp_path_factory):
    """``vrd generate <name>`` (one 10 s recording, seed 0) once per name, on first use; tests copy it."""
    from vrd_lightning.cli import recording_generator

    roots: dict[str, Path] = {}

    def get(name: str) -> Path:
        if name not in roots:
            roots[name] = tmp_path_factory.mktemp(f"generated_{name}") / name
            recording_generator(name)(roots[name], 1, 0, duration_s=10.0, num_workers=1, progress=False)
        return roots[name]

    return get


def _copy_generated(generated_drone, tmp_path: Path, name: str) -> Path:
    root = tmp_path / name
    shutil.copytree(generated_drone(name), root)
    return root


def _load_generated(root: Path, name: str):
    from datamodules.ind_extractor import IndSettings, load_recording
    from datamodules.levelx_formats import levelx_format

    maps = tuple(str(root / d) for d in levelx_format(name).maps_dirs)
    settings = IndSettings(maps_dir=maps or str(root), dataset=name)
    return load_recording(_data(root, f"{GENERATED[name][0]}_tracks.csv"), settings)


def _edit_csv(path: Path, edit) -> None:
    import pandas as pd

    table = pd.read_csv(path, keep_default_na=False)
    edit(table)
    table.to_csv(path, index=False)


def _set_frame_rate(root: Path, name: str, rate: float) -> Path:
    path = _data(root, f"{GENERATED[name][0]}_recordingMeta.csv")
    _edit_csv(path, lambda table: table.__setitem__("frameRate", rate))
    return path


def _add_position_noise(root: Path, name: str, sigma_m: float) -> None:
    """White noise on every position: harsher than a drone tracker's sub-centimetre noise, which is smoothed."""
    prefix, x, y = GENERATED[name]
    rng = np.random.default_rng(0)

    def noisy(table):
        for column in (x, y):
            table[column] = table[column] + rng.normal(0.0, sigma_m, len(table))

    _edit_csv(_data(root, f"{prefix}_tracks.csv"), noisy)


def _assert_motion_problem(error: DataError, path: Path, stated: float, true_hz: float, max_tracks: int) -> None:
    """``error`` names ``path``, the stated rate, the rate the tracks imply (``true_hz`` to 1 %), and the tolerance
    that the number of moving tracks it names allows (1.05 + 0.2 / sqrt(tracks), at most all of the file's)."""
    from datamodules.ind_reader import FRAME_RATE_MARGIN, TRACK_RATE_SPREAD

    assert error.path == str(path)
    match = re.fullmatch(
        rf"row 1 \(line 2\): frameRate {stated:g} Hz disagrees with {re.escape(Path(path).name[:2])}_tracks\.csv, "
        r"whose positions move between frames as far as its xVelocity, yVelocity say at (\S+) Hz \(measured on "
        r"(\d+) moving tracks, which allow a factor (\S+)\); set frameRate to the rate the recording was filmed at "
        r"\(levelX records at 25 Hz\) \(or, if it is right, the velocity columns are not the positions' speed in "
        r"m/s\)",
        error.problem,
    )
    assert match, error.problem
    implied, tracks, tolerance = float(match[1]), int(match[2]), float(match[3])
    assert implied == pytest.approx(true_hz, rel=0.01)
    assert 1 <= tracks <= max_tracks
    assert match[3] == f"{1.0 + FRAME_RATE_MARGIN + TRACK_RATE_SPREAD / np.sqrt(tracks):.3g}"
    assert not 1.0 / tolerance <= stated / implied <= tolerance


def _num_tracks(root: Path, name: str) -> int:
    import pandas as pd

    return len(pd.read_csv(_data(root, f"{GENERATED[name][0]}_tracksMeta.csv")))


@pytest.mark.parametrize("stated", [2.5, 12.5, 20.0, 30.0, 50.0])
def test_wrong_frame_rate_is_refused(generated_drone, tmp_path, stated):
    """A frameRate in [1, 240] Hz but not the recording's (50 where it was filmed at 25) was read silently: every
    speed, time and horizon came out wrong by its factor. 30 (or 20) for 25, 20 % off, passed the factor 1.25 that
    the check allowed however many tracks agreed."""
    root = _copy_generated(generated_drone, tmp_path, "round")
    path = _set_frame_rate(root, "round", stated)
    with pytest.raises(DataError) as info:
        _load_generated(root, "round")
    _assert_motion_problem(info.value, path, stated, GENERATED_HZ, _num_tracks(root, "round"))


def test_recording_filmed_at_30_hz_stated_25_is_refused(tmp_path):
    """Tracks sampled at 30 Hz (positions and velocities consistent at 30) whose recordingMeta says 25: the motion
    implies 30 Hz, a factor 1.2 that used to pass."""
    root = files.write_levelx(tmp_path / "round", "round", duration_s=20.0, frame_rate=30.0)
    assert _load(root).frame_rate == 30.0
    path = _set_meta(root, frameRate=25.0)
    with pytest.raises(DataError) as info:
        _load(root)
    _assert_motion_problem(info.value, path, 25.0, 30.0, 4)


def test_recording_filmed_at_30_hz_stated_25_without_velocities_is_refused(tmp_path):
    """Velocity columns all zero, so only ``duration`` tells: 20 s at 30 Hz is 600 frames, 24 s at a stated 25 Hz,
    which the factor 1.25 allowed the tracks to outlast the recording by."""
    root = files.write_levelx(tmp_path / "round", "round", duration_s=20.0, frame_rate=30.0)
    _edit_csv(_data(root, "00_tracks.csv"), lambda table: table.update(table[["xVelocity", "yVelocity"]] * 0.0))
    assert _load(root).frame_rate == 30.0
    path = _set_meta(root, frameRate=25.0)
    with pytest.raises(DataError) as info:
        _load(root)
    assert info.value.path == str(path)
    assert info.value.problem == (
        "row 1 (line 2): frameRate 25 Hz disagrees with duration 20 s: 00_tracks.csv spans 600 frames, 24 s at 25 Hz, "
        "so the rate is at least 30 Hz; set frameRate to the rate the recording was filmed at (levelX records at 25 Hz)"
    )


@pytest.mark.parametrize("name", sorted(GENERATED))
def test_generated_recording_at_its_frame_rate_is_read(generated_drone, tmp_path, name):
    """Every generated levelX format (highD's corners and downward y included) passes, its rate rewritten as is."""
    root = _copy_generated(generated_drone, tmp_path, name)
    _set_frame_rate(root, name, GENERATED_HZ)
    recording = _load_generated(root, name)
    assert recording.frame_rate == GENERATED_HZ and recording.tracks.num_rows > 0


@pytest.mark.parametrize("name", ["ind", "highd"])
def test_position_noise_does_not_trip_the_frame_rate_check(generated_drone, tmp_path, name):
    """1 cm of white noise on every position (inD's pedestrians and standing vehicles included): the right rate is
    read, a wrong one still refused."""
    root = _copy_generated(generated_drone, tmp_path, name)
    _add_position_noise(root, name, 0.01)
    assert _load_generated(root, name).frame_rate == GENERATED_HZ
    for stated in (30.0, 50.0):
        path = _set_frame_rate(root, name, stated)
        with pytest.raises(DataError) as info:
            _load_generated(root, name)
        _assert_motion_problem(info.value, path, stated, GENERATED_HZ, _num_tracks(root, name))


def test_track_ends_off_their_positions_do_not_trip_the_frame_rate_check(generated_drone, tmp_path):
    """A tracker's velocities at a track's first and last frames are extrapolated: here the first and last second of
    every track say half the speed its positions move at. The recording is still read at its rate."""
    root = _copy_generated(generated_drone, tmp_path, "round")

    def slow_ends(table):
        lifetime = table.groupby("trackId").frame.transform(lambda f: np.minimum(f - f.min(), f.max() - f))
        ends = lifetime < GENERATED_HZ
        table.loc[ends, ["xVelocity", "yVelocity"]] *= 0.5

    _edit_csv(_data(root, "00_tracks.csv"), slow_ends)
    assert _load_generated(root, "round").frame_rate == GENERATED_HZ


def test_frame_rate_without_velocities_falls_back_to_duration(generated_drone, tmp_path):
    """Velocity columns all zero: no rate from the motion. A rate too high cannot be told from empty last seconds
    and is read; one too low makes the tracks outlast the recording's duration and is refused."""
    import pandas as pd

    root = _copy_generated(generated_drone, tmp_path, "round")
    tracks = _data(root, "00_tracks.csv")
    _edit_csv(tracks, lambda table: table.update(table[["xVelocity", "yVelocity"]] * 0.0))
    assert _load_generated(root, "round").frame_rate == GENERATED_HZ
    _set_frame_rate(root, "round", 50.0)
    assert _load_generated(root, "round").frame_rate == 50.0
    path = _set_frame_rate(root, "round", 2.5)
    with pytest.raises(DataError) as info:
        _load_generated(root, "round")
    frame = pd.read_csv(tracks).frame
    frames = int(frame.max() - frame.min()) + 1
    duration = float(pd.read_csv(path).duration[0])
    assert info.value.path == str(path)
    assert info.value.problem == (
        f"row 1 (line 2): frameRate 2.5 Hz disagrees with duration {duration:g} s: 00_tracks.csv spans {frames} "
        f"frames, {frames / 2.5:.4g} s at 2.5 Hz, so the rate is at least {frames / duration:.3g} Hz; set frameRate to "
        f"the rate the recording was filmed at (levelX records at 25 Hz)"
    )


# --- Lanelet2 maps -------------------------------------------------------------------------------------------------

MAP_DAMAGE = {
    # name: (old text, new text, the problem for the XML back end, for lanelet2)
    "a lanelet without its left way": (
        '<member type="way" ref="1001" role="left"/>', "",
        "lanelet relation 2001 lacks a left or right way member", "lanelet relation 2001 lacks a left or right way member",
    ),
    "a way member that is not a number": (
        'ref="1002" role="right"', 'ref="x" role="right"',
        "lanelet relation 2001 has a way member without a numeric ref",
        "lanelet relation 2001 has a way member without a numeric ref",
    ),
    "a node ref without its attribute": (
        '<nd ref="3"/>', "<nd/>", "way '1001' lacks a numeric id or a node ref", "lanelet 2001: its left bound has no points",
    ),
    "a lanelet with two left ways": (
        '<member type="way" ref="1001" role="left"/>',
        '<member type="way" ref="1001" role="left"/><member type="way" ref="1002" role="left"/>',
        "lanelet relation 2001 has 2 left way members (1001, 1002); a lanelet has one left and one right bound",
        "lanelet relation 2001 has 2 left way members (1001, 1002); a lanelet has one left and one right bound",
    ),
    "no lanelet relation": (
        '<tag k="type" v="lanelet"/>', "",
        "holds no lanelet (no relation tagged type=lanelet with a left and a right way)",
        "holds no lanelet (no relation tagged type=lanelet with a left and a right way)",
    ),
}  # fmt: skip


@pytest.mark.parametrize("backend", ["xml", "lanelet2"])
def test_lanelet_bound_of_one_node_is_refused(copy_root, backend):
    """A left way cut to its first node was read by both back ends as a lanelet fanning out from that point."""
    from datamodules.ind_map import lanelet2_available, load_lanelet_map

    if backend == "lanelet2" and not lanelet2_available():
        skip_or_fail_in_ci("lanelet2 is not installed (or its binary wheel does not load)")
    path = copy_root / files.LEVELX_SITES["round"][2]
    # Way 1001 (the left bound) refers to nodes 1..11: keep node 1 alone.
    lines = [line for line in path.read_text().splitlines() if line.strip() not in {f'<nd ref="{i}"/>' for i in range(2, 12)}]
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError) as info:
        load_lanelet_map(path, files.X_UTM_ORIGIN, files.Y_UTM_ORIGIN, backend)
    assert info.value.path == str(path)
    assert info.value.problem == (
        "lanelet relation 2001: its left way 1001 has 1 node; a lanelet's bound is a line of at least 2 nodes"
    )


#: Ways that no lanelet uses (a traffic sign's), damaged: their node refs.
STRAY_WAYS = {
    "a node that is missing": '<nd ref="1"/><nd ref="9999"/>',
    "a node ref that is not a number": '<nd ref="1"/><nd ref="x"/>',
}


@pytest.mark.parametrize("backend", ["xml", "lanelet2"])
@pytest.mark.parametrize("damage", sorted(STRAY_WAYS))
def test_damaged_way_no_lanelet_uses_is_left_out_by_either_back_end(copy_root, damage, backend, caplog):
    """lanelet2 reads a map whose traffic-sign way refers to a missing node (it warns, as the way is no lanelet's),
    but the XML back end (``auto`` without lanelet2) refused the whole map for it: the same download read on one
    machine and not on another. Both now read the lanelets as from the clean map and warn naming the way."""
    import logging

    from datamodules.ind_map import lanelet2_available, load_lanelet_map

    if backend == "lanelet2" and not lanelet2_available():
        skip_or_fail_in_ci("lanelet2 is not installed (or its binary wheel does not load)")
    path = copy_root / files.LEVELX_SITES["round"][2]
    clean = load_lanelet_map(path, files.X_UTM_ORIGIN, files.Y_UTM_ORIGIN, backend)
    stray = f'<way id="3001" visible="true" version="1">{STRAY_WAYS[damage]}<tag k="type" v="traffic_sign"/></way>'
    path.write_text(path.read_text().replace('  <relation id="2001"', stray + '\n  <relation id="2001"', 1))
    with caplog.at_level(logging.WARNING, logger="datamodules.ind_map"):
        damaged = load_lanelet_map(path, files.X_UTM_ORIGIN, files.Y_UTM_ORIGIN, backend)
    assert damaged.types == clean.types
    for line, clean_line in zip(damaged.polylines, clean.polylines, strict=True):
        np.testing.assert_array_equal(line, clean_line)
    assert str(path) in caplog.text and "3001" in caplog.text


@pytest.mark.parametrize("backend", ["xml", "lanelet2"])
@pytest.mark.parametrize("damage", sorted(MAP_DAMAGE))
def test_damaged_map_names_the_map_and_the_element(copy_root, damage, backend):
    """These used to crash: KeyError/ValueError in the XML parser, a numpy broadcast error on lanelet2's empty
    bounds; a map without lanelets gave scenes without a map. A lanelet with two left ways was read with the last of
    them by the XML back end, without a word; both back ends now hold a lanelet's members to one rule."""
    from datamodules.ind_map import lanelet2_available, load_lanelet_map

    if backend == "lanelet2" and not lanelet2_available():
        skip_or_fail_in_ci("lanelet2 is not installed (or its binary wheel does not load)")
    old, new, xml_problem, lanelet2_problem = MAP_DAMAGE[damage]
    path = copy_root / files.LEVELX_SITES["round"][2]
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(DataError) as info:
        load_lanelet_map(path, files.X_UTM_ORIGIN, files.Y_UTM_ORIGIN, backend)
    assert info.value.path == str(path)
    assert info.value.problem.startswith(xml_problem if backend == "xml" else lanelet2_problem)


def _duplicate_node(text: str) -> str:
    node = re.search(r'  <node id="5" [^\n]*\n', text)[0]
    lat = re.search(r'lat="([^"]*)"', node)[1]
    return text.replace("  <way", node.replace(f'lat="{lat}"', f'lat="{float(lat) + 0.001:.12f}"') + "  <way", 1)


def _duplicate_relation(text: str) -> str:
    return text.replace("</osm>", re.search(r'  <relation id="2001".*?</relation>\n', text, re.S)[0] + "</osm>")


def _duplicate_way(text: str) -> str:
    way = re.search(r'  <way id="1001".*?</way>\n', text, re.S)[0]
    return text.replace("  <relation", way.replace('<nd ref="3"/>', '<nd ref="15"/>') + "  <relation", 1)


#: name: (edit, kind, id): a second element of a kind with an id the map already has, elsewhere.
DUPLICATES = {"node": (_duplicate_node, "node", 5), "way": (_duplicate_way, "way", 1001),
              "relation": (_duplicate_relation, "relation", 2001)}  # fmt: skip


@pytest.mark.parametrize("backend", ["xml", "lanelet2"])
@pytest.mark.parametrize("duplicate", sorted(DUPLICATES))
def test_map_element_defined_twice_names_the_id(copy_root, backend, duplicate):
    """Two nodes with id 5, 111 m apart (a hand-merged map): each back end took one of them, and they built two
    different centerlines without a word; a lanelet relation given twice was two lanelets (XML) or "its left bound
    has no points" (lanelet2)."""
    from datamodules.ind_map import lanelet2_available, load_lanelet_map

    if backend == "lanelet2" and not lanelet2_available():
        skip_or_fail_in_ci("lanelet2 is not installed (or its binary wheel does not load)")
    edit, kind, element_id = DUPLICATES[duplicate]
    path = copy_root / files.LEVELX_SITES["round"][2]
    text = path.read_text()
    lines = [number for number, line in enumerate(edit(text).splitlines(), start=1)
             if line.strip().startswith(f'<{kind} id="{element_id}"')]  # fmt: skip
    path.write_text(edit(text))
    assert len(lines) == 2
    with pytest.raises(DataError) as info:
        load_lanelet_map(path, files.X_UTM_ORIGIN, files.Y_UTM_ORIGIN, backend)
    assert info.value.path == str(path)
    assert info.value.problem == (
        f"{kind} {element_id} is defined 2 times (lines {lines}): OSM ids are unique per kind, so which one the map "
        f"means is ambiguous (a merged map?); give the others new ids"
    )


@pytest.mark.parametrize("backend", ["xml", "lanelet2"])
@pytest.mark.parametrize("lat", ["95.0", "nan"])
def test_node_off_the_utm_zone_names_the_node(copy_root, backend, lat):
    """lanelet2 took a node at lat="nan" for a warning in the log and kept its lanelet with that bound point 77 m
    elsewhere (the XML back end refused the file); both back ends now refuse it, naming the node."""
    from datamodules.ind_map import lanelet2_available, load_lanelet_map

    if backend == "lanelet2" and not lanelet2_available():
        skip_or_fail_in_ci("lanelet2 is not installed (or its binary wheel does not load)")
    path = copy_root / files.LEVELX_SITES["round"][2]
    text, count = re.subn(r'(<node id="5" [^>]*lat=")[^"]*"', rf'\g<1>{lat}"', path.read_text())
    assert count == 1
    path.write_text(text)
    with pytest.raises(DataError) as info:
        load_lanelet_map(path, files.X_UTM_ORIGIN, files.Y_UTM_ORIGIN, backend)
    assert info.value.path == str(path) and info.value.problem.startswith("node 5: latitude out of range")


def _move_node(path: Path, node: int, lat_lon) -> tuple[float, float]:
    """Node ``node`` of the map at ``lat_lon(lat, lon)`` of its position; returns the new (lat, lon)."""
    text = path.read_text()
    match = re.search(rf'<node id="{node}" [^>]*lat="([^"]*)" lon="([^"]*)"', text)
    lat, lon = lat_lon(float(match[1]), float(match[2]))
    edited = text[: match.start(1)] + f'{lat}" lon="{lon}' + text[match.end(2) :]
    path.write_text(edited)
    return lat, lon


def _utm32(lat: float, lon: float) -> tuple[float, float]:
    from pyproj import Transformer

    return Transformer.from_crs("EPSG:4326", "EPSG:32632", always_xy=True).transform(lon, lat)


#: Node edits that put it off zone 32N: a typo (lon 16.2 for 6.2), and lon 1.5 (west of the zone).
OFF_THE_ZONE = {"lon + 10": lambda lat, lon: (lat, lon + 10.0), "lon 1.5": lambda lat, lon: (lat, 1.5)}


@pytest.mark.parametrize("backend", ["xml", "lanelet2"])
@pytest.mark.parametrize("edit", sorted(OFF_THE_ZONE))
def test_node_outside_the_maps_utm_zone_names_the_node(copy_root, backend, edit):
    """utm projects any longitude into zone 32: lon 16.2 lands 700 km east of the site, and the XML back end kept it
    as a bound point of its lanelet (the centerline bent halfway there). lanelet2 cannot project either: it logged
    a warning and kept the lanelet with that point elsewhere (then refused it in its own words, as a primitive it
    could not read). Both back ends now refuse such a node, in one message."""
    from datamodules.ind_map import lanelet2_available, load_lanelet_map

    if backend == "lanelet2" and not lanelet2_available():
        skip_or_fail_in_ci("lanelet2 is not installed (or its binary wheel does not load)")
    path = copy_root / files.LEVELX_SITES["round"][2]
    lat, lon = _move_node(path, 5, OFF_THE_ZONE[edit])
    with pytest.raises(DataError) as info:
        load_lanelet_map(path, files.X_UTM_ORIGIN, files.Y_UTM_ORIGIN, backend)
    easting = _utm32(lat, lon)[0]
    match = re.fullmatch(
        rf"node 5 \(lat {lat}, lon {lon}\) lies outside UTM zone 32N, the map's projection: its easting (-?\d+) m is "
        r"outside \[0, 1000000\] m \(the zone's range, as lanelet2 projects\)",
        info.value.problem,
    )
    assert info.value.path == str(path) and match, info.value.problem
    assert abs(int(match[1]) - easting) <= 1


@pytest.mark.parametrize("backend", ["xml", "lanelet2"])
@pytest.mark.parametrize("edit", ["lon + 1", "lat and lon swapped"])
def test_node_far_from_the_projection_origin_names_the_node(copy_root, backend, edit):
    """A node 1 degree off (70 km, inside the zone) was read by both back ends, its lanelet bent out of the site."""
    from datamodules.ind_map import MAX_NODE_DISTANCE_M, lanelet2_available, load_lanelet_map

    if backend == "lanelet2" and not lanelet2_available():
        skip_or_fail_in_ci("lanelet2 is not installed (or its binary wheel does not load)")
    path = copy_root / files.LEVELX_SITES["round"][2]
    move = (lambda lat, lon: (lat, lon + 1.0)) if edit == "lon + 1" else (lambda lat, lon: (lon, lat))
    lat, lon = _move_node(path, 5, move)
    with pytest.raises(DataError) as info:
        load_lanelet_map(path, files.X_UTM_ORIGIN, files.Y_UTM_ORIGIN, backend)
    assert info.value.path == str(path)
    problem = info.value.problem
    assert problem.startswith(f"node 5 (lat {lat}, lon {lon}) lies ")
    if edit == "lon + 1":
        east, north = _utm32(lat, lon)
        km = np.hypot(east - files.X_UTM_ORIGIN, north - files.Y_UTM_ORIGIN) / 1000.0
        assert problem == (
            f"node 5 (lat {lat}, lon {lon}) lies {km:.0f} km from the map's projection origin ({files.X_UTM_ORIGIN:.0f}, "
            f"{files.Y_UTM_ORIGIN:.0f}) in UTM zone 32N, farther than the {MAX_NODE_DISTANCE_M / 1000:g} km any node "
            f"of a site's map lies from it: a typo in its lat/lon?"
        )


# --- INTERACTION ---------------------------------------------------------------------------------------------------


def _interaction_scenes(root: Path, cache: Path, split: str = "train", **kwargs):
    from datamodules.interaction_datamodule import InteractionDataModule
    from datamodules.scene import SceneArrays

    dm = InteractionDataModule(str(root), cache_dir=str(cache), preprocess_workers=1, **kwargs)
    return [SceneArrays.load(f) for f in dm.scene_files(split)]


def test_interaction_pedestrians_without_their_vehicle_file_are_not_left_out_silently(tmp_path):
    """Recordings were listed by their vehicle files: one whose vehicle file was lost in the download (its
    pedestrian file there) was left out without a word."""
    root = files.write_interaction_recording(tmp_path / "i", duration_s=60.0)
    folder = root / "recorded_trackfiles" / files.SCENARIO
    shutil.copy(folder / "pedestrian_tracks_000.csv", folder / "pedestrian_tracks_001.csv")
    with pytest.raises(DataError) as info:
        _interaction_scenes(root, tmp_path / "cache")
    assert info.value.path == str(folder / "vehicle_tracks_001.csv")
    assert info.value.problem == "missing (recording 001 has pedestrian_tracks_001.csv but not this file)"
    scenes = _interaction_scenes(root, tmp_path / "cache", skip_bad=True)
    assert scenes and all(f"{files.SCENARIO}_000" in s.scenario_id for s in scenes)


def test_interaction_pedestrian_file_of_its_header_alone_is_a_recording_without_pedestrians(tmp_path):
    """A pedestrian file that holds only its header (a recording in which nobody walked) was refused as "no data
    rows": the recording is read as the same recording without a pedestrian file."""
    without = files.write_interaction_recording(tmp_path / "without", duration_s=60.0)
    (without / "recorded_trackfiles" / files.SCENARIO / "pedestrian_tracks_000.csv").unlink()
    header_only = files.write_interaction_recording(tmp_path / "header_only", duration_s=60.0)
    pedestrian = header_only / "recorded_trackfiles" / files.SCENARIO / "pedestrian_tracks_000.csv"
    pedestrian.write_text(pedestrian.read_text().splitlines()[0] + "\n")
    from datamodules.cache import Source
    from datamodules.ind_extractor import IndSettings
    from datamodules.interaction_extractor import InteractionSettings, extract_recording

    def scenes(root: Path) -> list:
        segmenter = IndSettings(maps_dir="", dataset="interaction")
        settings = InteractionSettings(layout="recordings", maps_dir=str(root / "maps"), segmenter=segmenter)
        vehicle = root / "recorded_trackfiles" / files.SCENARIO / "vehicle_tracks_000.csv"
        return extract_recording(Source("000-train", str(vehicle), "train"), settings)

    expected, got = scenes(without), scenes(header_only)
    assert expected and [s.scenario_id for s in got] == [s.scenario_id for s in expected]
    for a, b in zip(got, expected):
        assert list(a.track_ids) == list(b.track_ids) and not any(str(t).startswith("P") for t in a.track_ids)
        np.testing.assert_array_equal(a.agent_history, b.agent_history)


def test_interaction_psi_in_degrees_is_refused(tmp_path):
    """A re-export with psi_rad in degrees was read as radians: a car heading 90 deg pointed to 90 rad (116.6 deg),
    without a word. The hand-made file's yaw is counted on past 2 pi (unwrapped, up to 48 rad): radians beyond
    +-2 pi are read as they are."""
    import pandas as pd

    from datamodules.interaction_reader import read_interaction_csv

    root = files.write_interaction_recording(tmp_path / "i", duration_s=60.0)
    path = root / "recorded_trackfiles" / files.SCENARIO / "vehicle_tracks_000.csv"
    table = pd.read_csv(path)
    assert table.psi_rad.abs().max() > 2.0 * np.pi
    np.testing.assert_array_equal(read_interaction_csv(path).heading, table.psi_rad)
    value = np.rad2deg(table.psi_rad.to_numpy())
    table.assign(psi_rad=value).to_csv(path, index=False)
    vx, vy = table.vx.to_numpy(), table.vy.to_numpy()
    differ = _angle_deg(value, np.rad2deg(value)) >= 2.0
    telling = differ & (np.hypot(vx, vy) >= 2.0)  # every moving row's psi is its direction of travel here
    first = int(np.argmax(telling))
    with pytest.raises(DataError) as info:
        read_interaction_csv(path)
    assert info.value.path == str(path)
    assert info.value.problem == (
        f"column 'psi_rad' holds degrees, not radians: on {int(differ.sum())} rows the values read as degrees and as "
        f"radians point 2 deg or more apart, and of the {int(telling.sum())} of them faster than 2 m/s, "
        f"{int(telling.sum())} point nearer their velocity's direction read as degrees (row {first + 1} (line "
        f"{first + 2}): psi_rad {value[first]:g} is {value[first]:g} deg read as degrees, "
        f"{np.rad2deg(value[first]):.1f} deg read as radians, and its velocity points to "
        f"{np.rad2deg(np.arctan2(vy[first], vx[first])):.1f} deg at {np.hypot(vx[first], vy[first]):.3g} m/s); "
        f"convert the column to radians (counter-clockwise from +x), INTERACTION's unit of psi_rad"
    )


def test_interaction_psi_of_mixed_units_beyond_2pi_is_refused(tmp_path):
    """One car's psi_rad in radians and another's in degrees (two exports joined): values beyond +-2 pi that the
    tracks cannot tell as radians; the example is the first row that points along its velocity read as degrees."""
    import pandas as pd

    from datamodules.interaction_reader import read_interaction_csv

    root = files.write_interaction_recording(tmp_path / "i", duration_s=60.0)
    path = root / "recorded_trackfiles" / files.SCENARIO / "vehicle_tracks_000.csv"
    table = pd.read_csv(path)
    in_degrees = (table.track_id == 2).to_numpy()
    table.loc[in_degrees, "psi_rad"] = np.rad2deg(table.psi_rad[in_degrees])
    table.to_csv(path, index=False)
    psi, vx, vy = table.psi_rad.to_numpy(), table.vx.to_numpy(), table.vy.to_numpy()
    direction = np.rad2deg(np.arctan2(vy, vx))
    # The truth: car 2's values are degrees, the others' radians; each points exactly along its velocity.
    assert _angle_deg(np.where(in_degrees, psi, np.rad2deg(psi)), direction).max() < 1e-6
    telling = (_angle_deg(psi, np.rad2deg(psi)) >= 2.0) & (np.hypot(vx, vy) >= 2.0)
    differing = int((_angle_deg(psi, np.rad2deg(psi)) >= 2.0).sum())
    radians, degrees = int((telling & ~in_degrees).sum()), int((telling & in_degrees).sum())
    assert 0.2 < radians / (radians + degrees) < 0.8
    r = int(np.argmax(telling & in_degrees))
    with pytest.raises(DataError) as info:
        read_interaction_csv(path)
    assert info.value.path == str(path)
    assert info.value.problem == (
        f"column 'psi_rad' may hold degrees: {int((np.abs(psi) > 2.0 * np.pi).sum())} values lie beyond +-2 pi "
        f"(row {r + 1} (line {r + 2}): psi_rad {psi[r]:g} is {psi[r]:g} deg read as degrees, "
        f"{np.rad2deg(psi[r]):.1f} deg read as radians, and its velocity points to {direction[r]:.1f} deg at 8 m/s), "
        f"and the tracks do not tell the unit: on {differing} rows the values read as degrees and as radians point "
        f"2 deg or more apart, but of the {radians + degrees} of them faster than 2 m/s, {radians} point nearer their "
        f"velocity's direction read as radians and {degrees} read as degrees; convert the column to radians "
        f"(counter-clockwise from +x), INTERACTION's unit of psi_rad"
    )


def test_interaction_psi_of_non_cars_does_not_tell_the_unit(tmp_path):
    """Whether a non-car's psi_rad is filled, and with what, is unverified (trajdata replaces it): a cyclist whose
    psi_rad is its heading in degrees outvoted the cars' radians to a tie, and the file was refused."""
    import pandas as pd

    from datamodules.interaction_reader import read_interaction_csv

    root = files.write_interaction_recording(tmp_path / "i", duration_s=60.0)
    path = root / "recorded_trackfiles" / files.SCENARIO / "vehicle_tracks_000.csv"
    table = pd.read_csv(path)
    cyclist = table.track_id == 2
    table.loc[cyclist, "agent_type"] = "pedestrian/bicycle"
    table.loc[cyclist, "psi_rad"] = np.rad2deg(table.psi_rad[cyclist])
    table.to_csv(path, index=False)
    tracks = read_interaction_csv(path)
    np.testing.assert_array_equal(tracks.heading, table.psi_rad)  # read as the file has it


def test_interaction_step_that_the_motion_contradicts_is_refused(tmp_path):
    """The step is read from the timestamps: rows at 10 Hz stamped every 40 ms were read as 25 Hz, every speed and
    horizon 2.5 times off, without a word. The tracks' own rate (closed form): over 5 steps of 0.1 s a car on a
    circle covers the chord 2 R sin(w 0.25 s) while its speeds sum to 5 v, i.e. sin(0.1) s a step; the straight
    car is exact, and the median is the circles' (two tracks of three)."""
    import pandas as pd

    from datamodules.interaction_reader import read_interaction_csv

    root = files.write_interaction_recording(tmp_path / "i", duration_s=60.0)
    path = root / "recorded_trackfiles" / files.SCENARIO / "vehicle_tracks_000.csv"
    assert read_interaction_csv(path).step_ms == 100
    table = pd.read_csv(path)
    table.assign(timestamp_ms=table.frame_id * 40).to_csv(path, index=False)
    w = files.SPEED_MPS / files.RADIUS_M
    rate = 5 * files.SPEED_MPS / (2.0 * files.RADIUS_M * np.sin(w * 0.25))  # 1 / sin(0.1)
    with pytest.raises(DataError) as info:
        read_interaction_csv(path)
    assert info.value.path == str(path)
    assert info.value.problem == (
        f"column 'timestamp_ms': its step of 40 ms (25 Hz) disagrees with the positions, which move between rows as "
        f"far as vx, vy say at {rate:.3g} Hz (measured on 3 moving tracks, which allow a factor "
        f"{1.05 + 0.2 / np.sqrt(3):.3g}); INTERACTION records at 10 Hz (100 ms): correct timestamp_ms, or, if it is "
        f"right, vx and vy are not the positions' speed in m/s"
    )


def test_interaction_velocity_of_the_wrong_sign_is_refused(tmp_path):
    """vx of the wrong sign passed every check (speeds agree), and every non-car's heading, which is the velocity's
    direction, pointed backwards along x. Car 1 (phase 0) starts at the circle's +x point: over 5 steps (0.5 s) it
    moves R (cos 5w/10 - 1) along x, and the flipped vx integrates (trapezoids) to minus that, nearly."""
    import pandas as pd

    from datamodules.interaction_reader import read_interaction_csv

    root = files.write_interaction_recording(tmp_path / "i", duration_s=60.0)
    path = root / "recorded_trackfiles" / files.SCENARIO / "vehicle_tracks_000.csv"
    table = pd.read_csv(path)
    table = table.assign(vx=-table.vx)
    table.to_csv(path, index=False)
    telling, opposite = _telling_baselines(table, "track_id", "x", "vx", 10.0)
    assert opposite == telling > 50
    w = files.SPEED_MPS / files.RADIUS_M
    t = np.arange(6) / 10.0
    moved = files.RADIUS_M * (np.cos(w * 0.5) - 1.0)
    integrated = np.sum(0.5 * (np.sin(w * t[1:]) + np.sin(w * t[:-1]))) * files.SPEED_MPS / 10.0
    with pytest.raises(DataError) as info:
        read_interaction_csv(path)
    assert info.value.path == str(path)
    assert info.value.problem == (
        f"column 'vx' points against the positions' motion: on {opposite} of the {telling} stretches of 5 frames "
        f"over which both move 0.1 m or more along x, they move in opposite directions (row 1 (line 2): track '1' "
        f"moves {moved:+.3g} m along x over 5 frames, and vx integrates to {integrated:+.3g} m); correct the sign "
        f"of vx"
    )


def test_interaction_timestamps_need_not_start_at_zero(tmp_path):
    """The notes leave timestamp_ms = 100 x frame_id unverified for real files. A recording whose clock starts
    50 s before zero lost every row before zero (and the time blocks were cut from the wrong span)."""
    import pandas as pd

    clean = files.write_interaction_recording(tmp_path / "clean", duration_s=60.0)
    shifted = tmp_path / "shifted"
    shutil.copytree(clean, shifted)
    for path in (shifted / "recorded_trackfiles" / files.SCENARIO).glob("*_tracks_000.csv"):
        table = pd.read_csv(path)
        table.assign(timestamp_ms=table.timestamp_ms - 50_000).to_csv(path, index=False)
    expected = _interaction_scenes(clean, tmp_path / "c1")
    got = _interaction_scenes(shifted, tmp_path / "c2")
    assert expected and [s.scenario_id for s in got] == [s.scenario_id for s in expected]
    for a, b in zip(got, expected):
        np.testing.assert_array_equal(a.agent_history, b.agent_history)
        np.testing.assert_array_equal(a.agent_future_mask, b.agent_future_mask)


def test_interaction_absurd_timestamp_is_refused_not_allocated(tmp_path):
    """One row at timestamp 1e12 ms (a track of its own, so no gap inside a track) made the segmenter's time blocks
    a billion steps long: arrays of gigabytes for the window starts. A recording spans at most a day."""
    import pandas as pd

    from datamodules.ind_extractor import MAX_RECORDING_S

    root = files.write_interaction_recording(tmp_path / "absurd", duration_s=60.0)
    folder = root / "recorded_trackfiles" / files.SCENARIO
    vehicle, pedestrian = folder / "vehicle_tracks_000.csv", folder / "pedestrian_tracks_000.csv"
    clean = {path: path.read_bytes() for path in (vehicle, pedestrian)}
    table = pd.read_csv(vehicle)
    stray = table.iloc[[0]].assign(track_id=99, frame_id=10**10, timestamp_ms=10**12)
    pd.concat([table, stray]).to_csv(vehicle, index=False)
    with pytest.raises(DataError) as info:
        _interaction_scenes(root, tmp_path / "c1")
    rows = len(table)  # the stray row is data row rows + 1
    span_h = (10**12 - 100) / 3.6e6
    assert info.value.path == str(vehicle)
    assert info.value.problem == (
        f"row {rows + 1} (line {rows + 2}): track '99' at timestamp_ms 1000000000000: the recording would span "
        f"{span_h:.4g} h, more than the {MAX_RECORDING_S / 3600:g} h a recording can last; the value is corrupt "
        f"(correct or delete the row)"
    )
    # Each file alone within a day, but the pedestrian file 30 days after the vehicles: its last row is named.
    vehicle.write_bytes(clean[vehicle])
    table = pd.read_csv(pedestrian)
    late = 30 * 24 * 3_600_000
    table.assign(timestamp_ms=table.timestamp_ms + late).to_csv(pedestrian, index=False)
    with pytest.raises(DataError) as info:
        _interaction_scenes(root, tmp_path / "c2")
    last = int(table.timestamp_ms.max()) + late
    assert info.value.path == str(pedestrian)
    assert info.value.problem.startswith(
        f"row {len(table)} (line {len(table) + 1}): track 'P1' at timestamp_ms {last}: the recording would span "
        f"{(last - 100) / 3.6e6:.4g} h"
    )


def test_interaction_cases_shorter_than_the_horizon(tmp_path, caplog):
    """With the default 6 s horizon every 40-frame case was dropped without a word, and fit only said the split
    yields no scenes; a single short case was dropped silently too."""
    import logging

    import pandas as pd

    root = files.write_interaction_cases(tmp_path / "cases")
    path = root / "train" / f"{files.SCENARIO}_train.csv"
    with pytest.raises(DataError) as info:
        _interaction_scenes(root, tmp_path / "c1", horizon_s=6.0)
    assert info.value.path == str(path)
    assert info.value.problem.startswith("6 of 6 cases span fewer than num_observed_frames + the horizon (10 + 60 "
                                         "frames), so none of their agents can be scored")  # fmt: skip
    table = pd.read_csv(path)
    table[(table.case_id != 2.0) | (table.frame_id <= 5)].to_csv(path, index=False)
    with caplog.at_level(logging.WARNING, logger="datamodules.interaction_extractor"):
        scenes = _interaction_scenes(root, tmp_path / "c2", horizon_s=3.0)
    assert sorted(s.scenario_id[-2:] for s in scenes) == ["01", "03", "04", "05", "06"]
    assert f"{path}: 1 of 6 cases span fewer than num_observed_frames + the horizon (10 + 30 frames)" in caplog.text


@pytest.mark.parametrize("dropped", [["interesting_agent"], ["track_to_predict", "interesting_agent"]])
def test_interaction_test_file_without_its_test_columns_names_them(tmp_path, dropped):
    """A test file (10 observed frames) without track_to_predict or interesting_agent was read as a train file: its
    cases were refused as "shorter than the horizon", which named neither the file's missing column nor the fix."""
    import pandas as pd

    root = files.write_interaction_cases(tmp_path / "cases", num_cases=2)
    path = root / "test_multi-agent" / f"{files.SCENARIO}_obs.csv"
    table = pd.read_csv(path).drop(columns=dropped)
    table.to_csv(path, index=False)
    with pytest.raises(DataError) as info:
        _interaction_scenes(root, tmp_path / "c", split="test")
    assert info.value.path == str(path)
    assert info.value.problem == f"header (line 1) is missing column(s) {dropped}; found {list(table.columns)}"


def test_recordings_setting_naming_a_recording_that_is_absent_is_refused(copy_root, tmp_path):
    """``recordings: [0, 5]`` on a download without recording 05 trained on recording 00 alone, without a word; and
    ``[5]`` alone said that no scenarios were found, as if the folder held another dataset."""
    from datamodules.errors import SettingsError
    from datamodules.levelx_datamodule import RounDDataModule

    for wanted in ([0, 5], [5]):
        dm = RounDDataModule(str(copy_root), cache_dir=str(tmp_path / "cache"), preprocess_workers=1, recordings=wanted)
        with pytest.raises(SettingsError) as info:
            dm.list_sources("train")
        assert str(info.value) == (
            f"--data.recordings is {wanted}, but {copy_root / 'data'} holds no recording 5 (it holds recordings [0])"
        )


def test_scenarios_setting_naming_a_scenario_that_is_absent_is_refused(tmp_path):
    from datamodules.errors import SettingsError
    from datamodules.interaction_datamodule import InteractionDataModule

    root = files.write_interaction_recording(tmp_path / "i", duration_s=30.0)
    wanted = [files.SCENARIO, "DR_USA_Roundabout_XX"]
    dm = InteractionDataModule(str(root), cache_dir=str(tmp_path / "cache"), preprocess_workers=1, scenarios=wanted)
    with pytest.raises(SettingsError) as info:
        dm.list_sources("train")
    assert str(info.value) == (
        f"--data.scenarios is {sorted(wanted)}, but {root} holds no scenario 'DR_USA_Roundabout_XX' (it holds "
        f"scenarios ['{files.SCENARIO}'])"
    )
    cases = files.write_interaction_cases(tmp_path / "c", num_cases=2)
    dm = InteractionDataModule(str(cases), cache_dir=str(tmp_path / "cache"), preprocess_workers=1, scenarios=wanted,
                               horizon_s=3.0)  # fmt: skip
    with pytest.raises(SettingsError) as info:
        dm.list_sources("train")
    assert str(info.value) == (
        f"--data.scenarios is {sorted(wanted)}, but {cases} holds no scenario 'DR_USA_Roundabout_XX' (it holds "
        f"scenarios ['{files.SCENARIO}'])"
    )


# --- the preprocessing cache ---------------------------------------------------------------------------------------

def _marker(split_dir: Path) -> Path:
    return next((split_dir / "_done").glob("*.json"))


def _edit_marker(split_dir: Path, **fields) -> None:
    import json

    marker = _marker(split_dir)
    marker.write_text(json.dumps({**json.loads(marker.read_text()), **fields}))


CACHE_DAMAGE = {
    # damage: (what it does to the split's folder and first scene, the warning the next run logs)
    # A crash after the rename reached the disk but before the data did leaves an empty file.
    "empty marker": (lambda split_dir, scene: _marker(split_dir).write_bytes(b""), "ignoring the unreadable cache marker"),
    "garbled marker": (lambda split_dir, scene: _marker(split_dir).write_text('{"scenes": ['),
                       "ignoring the unreadable cache marker"),
    # JSON, but not a marker's fields: a TypeError (a path joined with an int) stopped the next run.
    "marker of other values": (lambda split_dir, scene: _edit_marker(split_dir, scenes=[7]),
                               "ignoring the unreadable cache marker"),
    "scene deleted": (lambda split_dir, scene: scene.unlink(), "lists 1 scene file(s) that are missing, empty or"),
    "empty scene": (lambda split_dir, scene: scene.write_bytes(b""), "lists 1 scene file(s) that are missing, empty or"),
    # Half of a scene file (a power loss mid-write: scene files are not fsynced) was trusted, as it was not empty,
    # and the first epoch failed on it ("unreadable scene file (BadZipFile ...)").
    "scene cut short": (lambda split_dir, scene: scene.write_bytes(scene.read_bytes()[: scene.stat().st_size // 2]),
                        "lists 1 scene file(s) that are missing, empty or not of the size written"),
}  # fmt: skip


@pytest.mark.parametrize("damage", sorted(CACHE_DAMAGE))
def test_damaged_cache_is_rebuilt_not_trusted(copy_root, tmp_path, damage, caplog):
    """Each of these used to crash the next run (JSONDecodeError) or the first epoch (FileNotFoundError, EOFError)."""
    import logging

    from datamodules.levelx_datamodule import RounDDataModule
    from datamodules.scene import SceneArrays

    def build():
        dm = RounDDataModule(str(copy_root), cache_dir=str(tmp_path / "cache"), preprocess_workers=1)
        return dm.cache.split_dir("train"), dm.scene_files("train")

    split_dir, first = build()
    expected = [SceneArrays.load(f).agent_history for f in first]
    edit, warning = CACHE_DAMAGE[damage]
    edit(split_dir, first[0])
    with caplog.at_level(logging.WARNING, logger="datamodules.cache"):
        _, again = build()
    assert again == first and warning in caplog.text
    for path, history in zip(again, expected):
        np.testing.assert_array_equal(SceneArrays.load(path).agent_history, history)


def _map_points(root: Path, cache: Path, **settings) -> list[np.ndarray]:
    from datamodules.levelx_datamodule import RounDDataModule
    from datamodules.scene import SceneArrays

    dm = RounDDataModule(str(root), cache_dir=str(cache), preprocess_workers=1, **settings)
    return [SceneArrays.load(f).map_points for f in dm.scene_files("train")]


#: Another lanelet over the same tracks: its left bound 10 m nearer.
EDITED_ROAD = {**files.ROAD, "y_left": 40.0}


def _assert_same_scenes(cached: list[np.ndarray], fresh: list[np.ndarray]) -> None:
    assert len(cached) == len(fresh)
    for a, b in zip(cached, fresh):
        np.testing.assert_array_equal(a, b)


def test_edited_map_is_extracted_again(copy_root, tmp_path):
    """The cache's fingerprint covered a recording's three CSV files but not its map: a map edited after a first run
    (a fixed lanelet) left the scenes of the old map in the cache, reused without a word."""
    before = _map_points(copy_root, tmp_path / "cache")
    files.write_osm(copy_root / files.LEVELX_SITES["round"][2], 32, files.X_UTM_ORIGIN, files.Y_UTM_ORIGIN, EDITED_ROAD)
    again = _map_points(copy_root, tmp_path / "cache")
    fresh = _map_points(copy_root, tmp_path / "fresh")
    assert any(not np.array_equal(a, b) for a, b in zip(before, fresh))  # the edit shows in the scenes
    _assert_same_scenes(again, fresh)


def test_edited_map_in_a_subfolder_is_extracted_again(copy_root, tmp_path):
    """A ``map_file_pattern`` of ``**/*.osm`` finds a map below its location folder, whose own files the
    fingerprint lists: the map itself is in it too."""
    map_path = copy_root / files.LEVELX_SITES["round"][2]
    nested = map_path.parent / "v2" / map_path.name
    nested.parent.mkdir()
    map_path.rename(nested)
    settings = {"map_file_pattern": "**/*.osm"}
    _map_points(copy_root, tmp_path / "cache", **settings)
    files.write_osm(nested, 32, files.X_UTM_ORIGIN, files.Y_UTM_ORIGIN, EDITED_ROAD)
    again = _map_points(copy_root, tmp_path / "cache", **settings)
    _assert_same_scenes(again, _map_points(copy_root, tmp_path / "fresh", **settings))


def test_map_replaced_with_its_old_mtime_is_read_again(copy_root):
    """The in-process map memo was keyed on the file's mtime alone: a map replaced by another version that kept the
    old modification time (``cp -p``, ``rsync -a``, a release unpacked over it) was the old map to that process."""
    import os

    from datamodules.ind_map import load_lanelet_map

    path = copy_root / files.LEVELX_SITES["round"][2]
    before = load_lanelet_map(path, files.X_UTM_ORIGIN, files.Y_UTM_ORIGIN, "xml")
    stat = path.stat()
    files.write_osm(path, 32, files.X_UTM_ORIGIN, files.Y_UTM_ORIGIN, EDITED_ROAD)
    path.write_text(path.read_text() + "<!-- version 2 -->\n")
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    after = load_lanelet_map(path, files.X_UTM_ORIGIN, files.Y_UTM_ORIGIN, "xml")
    left_bound = after.polylines[1]  # the centerline, then the left bound (way 1001), then the right
    np.testing.assert_allclose(left_bound[:, 1], EDITED_ROAD["y_left"], atol=0.01)
    assert not np.allclose(before.polylines[1][:, 1], EDITED_ROAD["y_left"], atol=0.01)


#: The start of an AppleDouble file (macOS writes ``._<name>`` beside each file it copies to a FAT/exFAT drive).
APPLE_DOUBLE = b"\x00\x05\x16\x07\x00\x02\x00\x00Mac OS X        \x00\x02"


def test_hidden_files_beside_the_map_are_not_maps(copy_root, tmp_path):
    """A download copied through a macOS exFAT drive has ``._location0.osm`` beside ``location0.osm``: it sorted
    first and was taken for the map ("not a readable OSM XML file"), so every recording of the site was refused."""
    map_path = copy_root / files.LEVELX_SITES["round"][2]
    clean = _map_points(copy_root, tmp_path / "clean")
    (map_path.parent / f"._{map_path.name}").write_bytes(APPLE_DOUBLE)
    _assert_same_scenes(_map_points(copy_root, tmp_path / "cache"), clean)


def test_interaction_hidden_case_file_is_no_scenario(tmp_path):
    """``._<SCENARIO>_train.csv`` (macOS's AppleDouble) matched ``*_train.csv``: it was a scenario ``._<SCENARIO>``
    whose file was "not UTF-8 text", and the run stopped."""
    root = files.write_interaction_cases(tmp_path / "i")
    clean = [s.scenario_id for s in _interaction_scenes(root, tmp_path / "clean", horizon_s=3.0)]
    (root / "train" / f"._{files.SCENARIO}_train.csv").write_bytes(APPLE_DOUBLE)
    assert [s.scenario_id for s in _interaction_scenes(root, tmp_path / "cache", horizon_s=3.0)] == clean


def test_second_map_in_a_location_folder_is_said(copy_root, caplog):
    """A browser that saved a second download as ``location0 (1).osm`` put it first in the folder's order, and it
    was read instead of ``location0.osm`` without a word."""
    import logging

    from datamodules.ind_map import find_map_file

    map_path = copy_root / files.LEVELX_SITES["round"][2]
    second = map_path.with_name(f"{map_path.stem} (1).osm")
    shutil.copy(map_path, second)
    with caplog.at_level(logging.WARNING, logger="datamodules.ind_map"):
        found = find_map_file(copy_root / "maps" / "lanelets", 0, {0: ("0_neuweiler",)})
    assert found == second  # the first in sorted order, as before
    assert caplog.messages == [
        f"{map_path.parent}: 2 files match '*.osm' ({second.name!r}, {map_path.name!r}); reading the first, "
        f"{second.name!r} (move the others out, or set map_file_pattern)"
    ]
    caplog.clear()  # exiD v2.0 keeps every location's map in one folder: no warning there
    flat = copy_root / "maps" / "lanelet2"
    flat.mkdir()
    for name in ("0_cologne_butzweiler.osm", "1_cologne_fortiib.osm"):
        shutil.copy(map_path, flat / name)
    with caplog.at_level(logging.WARNING, logger="datamodules.ind_map"):
        assert find_map_file(flat, 1, {}) == flat / "1_cologne_fortiib.osm"
    assert caplog.messages == []


def test_map_added_where_the_search_looks_first_is_read(copy_root, tmp_path):
    """rounD v1.0 keeps its map at ``lanelets/location0.osm``; v1.1's ``maps/lanelets/0_neuweiler/`` wins where
    both are. A v1.1 map added to a v1.0 download after a first run was not read: the cache kept the old scenes."""
    v11 = copy_root / files.LEVELX_SITES["round"][2]
    (copy_root / "lanelets").mkdir()
    v11.rename(copy_root / "lanelets" / "location0.osm")
    shutil.rmtree(copy_root / "maps")
    _map_points(copy_root, tmp_path / "cache")
    files.write_osm(v11, 32, files.X_UTM_ORIGIN, files.Y_UTM_ORIGIN, EDITED_ROAD)
    _assert_same_scenes(_map_points(copy_root, tmp_path / "cache"), _map_points(copy_root, tmp_path / "fresh"))


def test_ind_v1_0_map_at_the_root_is_found(tmp_path):
    """inD v1.0 keeps its maps in ``lanelets/`` at the root, as rounD v1.0 does (LEVELX_FORMAT.md), but inD looked
    in ``maps/lanelets`` alone: a v1.0 download was refused with "no maps folder"."""
    from datamodules.ind_datamodule import InDDataModule
    from datamodules.ind_extractor import load_recording

    def polylines(root: Path) -> list[np.ndarray]:
        settings = InDDataModule(str(root), cache_dir=str(tmp_path / "cache")).settings  # the default maps_dir
        return load_recording(_data(root, "00_tracks.csv"), settings).lanelet_map.polylines

    v11 = files.write_levelx(tmp_path / "v1.1", "ind", duration_s=10.0)
    v10 = tmp_path / "v1.0"
    shutil.copytree(v11, v10)
    (v10 / "maps" / "lanelets").rename(v10 / "lanelets")
    (v10 / "maps").rmdir()
    expected = polylines(v11)
    assert expected
    _assert_same_scenes(polylines(v10), expected)


def test_exid_download_of_opendrive_maps_alone_says_so(tmp_path):
    """exiD v1.0-1.2 have OpenDRIVE maps alone (``maps/opendrive``, LEVELX_FORMAT.md): the error said "no maps
    folder", as if the download had lost its maps, and named neither the cause nor how to read it without them."""
    from datamodules.ind_extractor import IndSettings, load_recording
    from datamodules.levelx_formats import EXID

    root = files.write_levelx(tmp_path / "exid", "exid", duration_s=10.0)
    shutil.rmtree(root / "maps" / "lanelet2")
    (root / "maps" / "opendrive" / "0_cologne_butzweiler").mkdir(parents=True)
    (root / "maps" / "opendrive" / "0_cologne_butzweiler" / "cologne_butzweiler.xodr").write_text("<OpenDRIVE/>\n")
    dirs = [root / d for d in EXID.maps_dirs]
    settings = IndSettings(maps_dir=tuple(str(d) for d in dirs), dataset="exid")
    with pytest.raises(DataError) as info:
        load_recording(_data(root, "00_tracks.csv"), settings)
    assert info.value.path == str(dirs[0])
    assert info.value.problem == (
        f"no maps folder (looked for {[str(d) for d in dirs]}); {root / 'maps' / 'opendrive'} holds OpenDRIVE maps, "
        f"which are not read (exiD v1.x has no Lanelet2 map: a v2.x download has them); or set use_map to false to "
        f"read the recordings without a map"
    )
    settings = IndSettings(maps_dir=tuple(str(d) for d in dirs), dataset="exid", use_map=False)
    assert load_recording(_data(root, "00_tracks.csv"), settings).lanelet_map is None


def test_truncated_scene_file_names_itself(tmp_path):
    from datamodules.scene import SceneArrays

    path = tmp_path / "scene.npz"
    path.write_bytes(b"PK\x03\x04 half of a zip")
    with pytest.raises(DataError) as info:
        SceneArrays.load(path)
    assert info.value.path == str(path) and info.value.problem.startswith("unreadable scene file (BadZipFile")


def test_scene_file_of_other_fields_names_itself(tmp_path):
    """An .npz with a scenario_id but not the scene's fields (another tool's, an older cache's) crashed with a
    KeyError, or a TypeError from the constructor; one whose ego_index is an array, with a TypeError."""
    import dataclasses

    from datamodules.scene import SceneArrays

    fields = [f.name for f in dataclasses.fields(SceneArrays) if f.default is dataclasses.MISSING]
    path = tmp_path / "scene.npz"
    np.savez(path, scenario_id="x", ego_index=0)
    with pytest.raises(DataError) as info:
        SceneArrays.load(path)
    missing = [name for name in fields if name not in ("scenario_id", "ego_index")]
    assert info.value.path == str(path)
    assert info.value.problem == (
        f"not a scene file of this version: it lacks {missing}; delete it and its cache marker under _done/ to "
        f"extract it again"
    )
    np.savez(path, **{name: np.zeros(2) for name in fields})
    with pytest.raises(DataError) as info:
        SceneArrays.load(path)
    assert info.value.path == str(path) and info.value.problem.startswith("not a scene file: a scalar field holds")


def test_recording_without_its_tracks_file_is_not_left_out_silently(copy_root, tmp_path):
    """A download that lost a recording's biggest file, ``XX_tracks.csv``, left the recording out of every split
    without a word: recordings were listed by their tracks files alone."""
    import json

    from datamodules.levelx_datamodule import RounDDataModule

    for name in ("tracks", "tracksMeta", "recordingMeta"):
        shutil.copy(_data(copy_root, f"00_{name}.csv"), _data(copy_root, f"01_{name}.csv"))
        _set_column(_data(copy_root, f"01_{name}.csv"), "recordingId", 1)
    missing = _data(copy_root, "01_tracks.csv")
    missing.unlink()
    settings = dict(cache_dir=str(tmp_path / "cache"), preprocess_workers=1)
    with pytest.raises(DataError) as info:
        RounDDataModule(str(copy_root), **settings).scene_files("train")
    assert info.value.path == str(missing)
    assert info.value.problem == "missing (recording 01 has 01_tracksMeta.csv, 01_recordingMeta.csv but not this file)"
    lenient = RounDDataModule(str(copy_root), skip_bad=True, **settings)
    assert lenient.scene_files("train") and lenient.num_skipped == {"train": 1}
    report = json.loads(lenient.cache.skipped_report("train").read_text())
    assert report["skipped"] == [{"source_id": "01-train", "path": str(missing), "problem": info.value.problem}]


def test_recording_without_its_tracks_meta_is_skipped_alone(copy_root, tmp_path):
    """The listing used to raise for it, before skip_bad could apply: one recording's missing file stopped them all."""
    import json

    from datamodules.levelx_datamodule import RounDDataModule

    for name in ("tracks", "tracksMeta", "recordingMeta"):
        shutil.copy(_data(copy_root, f"00_{name}.csv"), _data(copy_root, f"01_{name}.csv"))
    missing = _data(copy_root, "01_tracksMeta.csv")
    missing.unlink()
    settings = dict(cache_dir=str(tmp_path / "cache"), preprocess_workers=1)
    with pytest.raises(DataError) as info:
        RounDDataModule(str(copy_root), **settings).scene_files("train")
    assert info.value.path == str(missing) and info.value.problem == (
        "missing (recording 01 has 01_tracks.csv, 01_recordingMeta.csv but not this file)"
    )
    lenient = RounDDataModule(str(copy_root), skip_bad=True, **settings)
    files_ = lenient.scene_files("train")
    assert files_ and all(f.name.startswith("round-00-") for f in files_) and lenient.num_skipped == {"train": 1}
    report = json.loads(lenient.cache.skipped_report("train").read_text())
    assert report["skipped"] == [{"source_id": "01-train", "path": str(missing), "problem": info.value.problem}]


def _shift_tracks(csv: Path, dx: float, dy: float) -> tuple[float, float, float, float]:
    """Move a track file's positions by (dx, dy), as real INTERACTION files lie about (1000, 1000); its new box."""
    import pandas as pd

    table = pd.read_csv(csv)
    table["x"] += dx
    table["y"] += dy
    table.to_csv(csv, index=False)
    return table.x.min(), table.x.max(), table.y.min(), table.y.max()


@pytest.mark.parametrize("layout", ["recordings", "cases"])
def test_interaction_map_far_from_every_track_names_the_map_and_the_gap(tmp_path, layout):
    """A map a kilometre from every track (another scenario's, or nodes not WGS84 about (0, 0)) was read without a
    word, and every scene had no map line. levelX refused this already."""
    from datamodules.cache import Source
    from datamodules.ind_extractor import IndSettings
    from datamodules.interaction_extractor import InteractionSettings, extract

    if layout == "recordings":
        root = files.write_interaction_recording(tmp_path / "i", duration_s=20.0)
        folder = root / "recorded_trackfiles" / files.SCENARIO
        csvs = [folder / "vehicle_tracks_000.csv", folder / "pedestrian_tracks_000.csv"]
        named = "vehicle_tracks_000.csv and pedestrian_tracks_000.csv"
    else:
        root = files.write_interaction_cases(tmp_path / "i", num_cases=2)
        csvs = [root / "train" / f"{files.SCENARIO}_train.csv"]
        named = csvs[0].name
    boxes = np.array([_shift_tracks(csv, 1000.0, 1000.0) for csv in csvs])
    osm = root / "maps" / f"{files.SCENARIO}.osm"
    settings = InteractionSettings(layout=layout, maps_dir=str(root / "maps"), map_backend="xml",
                                   segmenter=IndSettings(maps_dir="", dataset="interaction"))  # fmt: skip
    with pytest.raises(DataError) as info:
        extract(Source("s-train", str(csvs[0]), "train"), settings)
    # The map stays where it was drawn (files.ROAD: its top right corner at (450, 50)); the tracks moved up and right.
    gap = np.hypot(boxes[:, 0].min() - files.ROAD["x1"], boxes[:, 2].min() - files.ROAD["y_left"])
    assert info.value.path == str(osm)
    assert info.value.problem == (
        f"lies {gap:.0f} m from every position in {named}: it is not the map of scenario "
        f"{files.SCENARIO}, or its nodes' lat/lon are not UTM zone 31N positions about (lat 0, lon 0) as "
        f"INTERACTION's are"
    )


@pytest.mark.parametrize("name", ["00_tracks.csv", "00_tracksMeta.csv"])
def test_whole_number_float_ids_read_as_their_integers(copy_root, name):
    """``trackId`` and frames written as ``0.0`` (pandas writes an integer column that held a NaN so) were refused
    as "unreadable value '0.0' in column 'trackId' (expected int64)"; they are the same integers."""
    import pandas as pd

    path = _data(copy_root, name)
    reader = read_tracks if name == "00_tracks.csv" else read_tracks_meta
    expected = reader(path, ROUND)
    table = pd.read_csv(path)
    integer_columns = [c for c in table.columns if table[c].dtype.kind == "i" and c != "recordingId"]
    assert "trackId" in integer_columns
    table[integer_columns] = table[integer_columns].astype(float)
    table.to_csv(path, index=False)
    assert "0.0," in path.read_text().splitlines()[1]
    got = reader(path, ROUND)
    for field in ("track_id", "frame", "initial_frame", "final_frame"):
        if hasattr(expected, field):
            assert getattr(got, field).dtype == np.int64
            np.testing.assert_array_equal(getattr(got, field), getattr(expected, field))


@pytest.mark.parametrize("name", ["00_tracks.csv", "00_tracksMeta.csv"])
def test_fractional_track_id_names_the_row_and_column(copy_root, name):
    import pandas as pd

    path = _data(copy_root, name)
    reader = read_tracks if name == "00_tracks.csv" else read_tracks_meta
    table = pd.read_csv(path)
    table["trackId"] = table["trackId"].astype(float)
    table.loc[3, "trackId"] = 0.5
    table.to_csv(path, index=False)
    with pytest.raises(DataError) as info:
        reader(path, ROUND)
    assert info.value.path == str(path)
    assert info.value.problem == "row 4 (line 5): trackId must be a whole number, got 0.5"


def test_interaction_whole_number_float_timestamps_read_as_their_integers(tmp_path):
    """timestamp_ms and frame_id written as ``100.0`` were refused as "(expected int64)"."""
    import pandas as pd

    from datamodules.interaction_reader import read_interaction_csv

    root = files.write_interaction_recording(tmp_path / "i", duration_s=10.0)
    path = root / "recorded_trackfiles" / files.SCENARIO / "vehicle_tracks_000.csv"
    expected = read_interaction_csv(path)
    table = pd.read_csv(path)
    table[["frame_id", "timestamp_ms"]] = table[["frame_id", "timestamp_ms"]].astype(float)
    table.to_csv(path, index=False)
    got = read_interaction_csv(path)
    np.testing.assert_array_equal(got.step, expected.step)
    assert got.step_ms == expected.step_ms == 100
    table.loc[5, "timestamp_ms"] = 600.5
    table.to_csv(path, index=False)
    with pytest.raises(DataError) as info:
        read_interaction_csv(path)
    assert info.value.problem == "row 6 (line 7): timestamp_ms must be a whole number, got 600.5"


_NESTED_LAYOUTS = {
    # DataModule, the folder a download unzips to, the layout's folder in it, what is called with the root
    "ind": ("datamodules.ind_datamodule.InDDataModule", "inD-dataset-v1.0", "data", {}),
    "interaction_auto": ("datamodules.interaction_datamodule.InteractionDataModule", "INTERACTION-Dataset-DR-v1_1",
                         "recorded_trackfiles", {}),
    "interaction_cases": ("datamodules.interaction_datamodule.InteractionDataModule", "INTERACTION-Dataset-DR-v1_1",
                          "train", {"layout": "cases"}),
}  # fmt: skip (AV2's: test_av2_datamodule, which imports av2 at collection)


def _no_sources_message(tmp_path: Path, case: str, root: Path) -> str:
    import importlib

    class_path, _, _, kwargs = _NESTED_LAYOUTS[case]
    module, name = class_path.rsplit(".", 1)
    with pytest.raises(DataError) as info:
        dm = getattr(importlib.import_module(module), name)(str(root), cache_dir=str(tmp_path / "cache"), **kwargs)
        dm.check_split_exists("train")
    return info.value.problem


@pytest.mark.parametrize("case", sorted(_NESTED_LAYOUTS))
def test_a_data_root_one_folder_above_the_dataset_names_the_nested_root(tmp_path, case):
    """data_root DIR for DIR/inD-dataset-v1.0/data/... (a common unzip shape): the error was right, but did not say
    where the dataset was."""
    _, unzipped, layout_folder, _ = _NESTED_LAYOUTS[case]
    root = tmp_path / "DIR"
    (root / unzipped / layout_folder).mkdir(parents=True)
    (root / "notes").mkdir()  # a folder of something else is no candidate
    problem = _no_sources_message(tmp_path, case, root)
    assert problem.endswith(f"; did you mean data_root {root / unzipped} (it holds {layout_folder}/)?")
    # Two candidates: which is meant is not known, so the error says nothing more than before.
    (root / "copy" / layout_folder).mkdir(parents=True)
    assert "did you mean" not in _no_sources_message(tmp_path, case, root)
    # One folder too deep: data_root is the layout's folder itself.
    inside = root / unzipped / layout_folder
    assert _no_sources_message(tmp_path, case, inside).endswith(
        f"; did you mean data_root {root / unzipped} (data_root is its {layout_folder}/ folder)?"
    )


def test_interaction_hidden_scenario_folder_is_no_recording(tmp_path):
    """The official scripts' repository, whose folders the data is copied into, holds
    ``recorded_trackfiles/.TestScenarioForScripts/vehicle_tracks_000.csv`` (a toy road, with its map
    ``maps/.TestScenarioForScripts.osm``): pathlib's glob matched it, so it was read as a recording and trained on."""
    from datamodules.interaction_reader import recording_files

    root = files.write_interaction_recording(tmp_path / "i", duration_s=5.0)
    real = root / "recorded_trackfiles" / files.SCENARIO
    toy = root / "recorded_trackfiles" / ".TestScenarioForScripts"
    shutil.copytree(real, toy)
    shutil.copy(root / "maps" / f"{files.SCENARIO}.osm", root / "maps" / ".TestScenarioForScripts.osm")
    assert recording_files(root) == [
        (f"{files.SCENARIO}_000", real / "vehicle_tracks_000.csv", real / "pedestrian_tracks_000.csv")
    ]
    (toy / "vehicle_tracks_000.csv").unlink()  # a pedestrian file alone in it is no recording either
    assert [name for name, _, _ in recording_files(root)] == [f"{files.SCENARIO}_000"]


@pytest.mark.parametrize(("separator", "name"), [(";", "';'"), ("\t", "tab")])
def test_a_file_of_another_separator_says_so(copy_root, separator, name):
    """A tracks file saved by a spreadsheet in German locale (';'-separated) was "missing column(s)" listing every
    column, with the whole header as one found name, and no word of why."""
    path = _data(copy_root, "00_tracks.csv")
    path.write_text(path.read_text().replace(",", separator))
    with pytest.raises(DataError) as info:
        read_tracks(path, ROUND)
    assert info.value.problem.startswith("header (line 1) is missing column(s) ['trackId', ")
    assert info.value.problem.endswith(
        f" (one field: the file is {name}-separated, as a spreadsheet may save it; the readers need ',')"
    )


@pytest.mark.parametrize("backend", ["xml", "lanelet2"])
def test_lanelet_bound_of_nodes_at_one_point_is_refused(copy_root, backend):
    """A left way whose 11 nodes share one lat/lon (rounded to few decimals, or all 0 beside local_x/local_y tags)
    was read as a lanelet fanning out from that point, as a bound of one node was."""
    import re as regex

    from pyproj import Transformer

    from datamodules.ind_map import lanelet2_available, load_lanelet_map

    if backend == "lanelet2" and not lanelet2_available():
        skip_or_fail_in_ci("lanelet2 is not installed (or its binary wheel does not load)")
    path = copy_root / files.LEVELX_SITES["round"][2]
    text = path.read_text()
    first = regex.search(r'<node id="1" [^>]*lat="([^"]+)" lon="([^"]+)"', text)
    lat, lon = first.group(1), first.group(2)
    for node in range(2, 12):  # way 1001, the left bound, is nodes 1..11
        text = regex.sub(rf'(<node id="{node}" [^>]*)lat="[^"]+" lon="[^"]+"', rf'\1lat="{lat}" lon="{lon}"', text)
    path.write_text(text)
    with pytest.raises(DataError) as info:
        load_lanelet_map(path, files.X_UTM_ORIGIN, files.Y_UTM_ORIGIN, backend)
    # The point, in the recording's frame, computed with pyproj (the map was written at x0 = -50, y_left = 50).
    e, n = Transformer.from_crs("EPSG:4326", "EPSG:32632", always_xy=True).transform(float(lon), float(lat))
    assert info.value.path == str(path)
    assert info.value.problem == (
        f"lanelet relation 2001: its left way 1001's 11 nodes all lie at one point ({e - files.X_UTM_ORIGIN:.2f}, "
        f"{n - files.Y_UTM_ORIGIN:.2f}) m; a lanelet's bound is a line"
    )


@pytest.mark.parametrize("backend", ["xml", "lanelet2"])
def test_map_elements_deleted_in_josm_are_not_read(copy_root, backend):
    """A map edited in JOSM keeps what was deleted, marked action="delete", as lanelet2's parser skips: the XML back
    end read a deleted lanelet as a road of the map, and both back ends refused the map for a deleted node without a
    numeric lat (lanelet2 itself reads it)."""
    from datamodules.ind_map import lanelet2_available, load_lanelet_map

    if backend == "lanelet2" and not lanelet2_available():
        skip_or_fail_in_ci("lanelet2 is not installed (or its binary wheel does not load)")
    path = copy_root / files.LEVELX_SITES["round"][2]
    expected = load_lanelet_map(path, files.X_UTM_ORIGIN, files.Y_UTM_ORIGIN, backend)
    deleted_node = '  <node id="5001" action="delete" visible="true" version="1" lat="nan" lon="0.0"/>\n'
    deleted_lanelet = (
        '  <relation id="2002" action="delete" visible="true" version="1">\n'
        '    <member type="way" ref="1002" role="left"/>\n    <member type="way" ref="1001" role="right"/>\n'
        '    <tag k="type" v="lanelet"/>\n    <tag k="subtype" v="road"/>\n  </relation>\n'
    )
    for name, deleted in (("lanelet", deleted_lanelet), ("both", deleted_node + deleted_lanelet)):
        edited = copy_root / f"edited_{name}.osm"
        edited.write_text(path.read_text().replace("</osm>", deleted + "</osm>"))
        got = load_lanelet_map(edited, files.X_UTM_ORIGIN, files.Y_UTM_ORIGIN, backend)
        assert got.types == expected.types and len(got.centerlines) == len(expected.centerlines) == 1
        for a, b in zip(got.polylines, expected.polylines):
            np.testing.assert_array_equal(a, b)


def test_a_data_root_of_a_tilde_is_the_home_folder(tmp_path, monkeypatch):
    """``data_root: ~/datasets/ind`` in a config file (no shell expands it) was "not found" with no word of why; it
    is the home folder's, as in a shell (the hint that said so is gone with the cause)."""
    from datamodules.ind_datamodule import InDDataModule

    monkeypatch.setenv("HOME", str(tmp_path))
    (tmp_path / "datasets" / "ind" / "data").mkdir(parents=True)
    monkeypatch.chdir(tmp_path)  # where no folder named "~" is
    with pytest.raises(DataError) as info:
        InDDataModule("~/datasets/ind", cache_dir=str(tmp_path / "cache")).check_split_exists("train")
    assert info.value.path == str(tmp_path / "datasets" / "ind")
    assert info.value.problem.startswith("no scenarios found for split 'train'")
