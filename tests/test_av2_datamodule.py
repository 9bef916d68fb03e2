"""The Argoverse 2 DataModule on the real scenario in ``../shared/data/av2`` (copied to tmp_path where a layout is needed)."""

from __future__ import annotations

import json
import math
import pickle
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pytest
from epoch_draws import batches_of, epoch_draws, resumed_batches
import torch

from datamodules import av2_extractor
from datamodules.av2_datamodule import Av2DataModule
from datamodules.av2_extractor import (
    Av2Extractor,
    extract_scenario,
    load_static_map,
    map_polylines,
    scenario_files,
    write_scenario_copy,
)
from datamodules.batch import SceneBatch
from datamodules.cache import Source
from datamodules.errors import DataError, SettingsError
from datamodules.json_text import UTF8_BOM, without_bom
from datamodules.scene import SceneArrays, states_to_dataset_frame, to_dataset_frame
from datamodules.vocabulary import AgentType, PolylineType

SCENARIO_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
PRESENT = 49


@pytest.fixture(scope="module")
def scenario_dir(real_av2_dir: Path) -> Path:
    path = real_av2_dir / SCENARIO_ID
    if not path.is_dir():
        pytest.skip(f"the real AV2 scenario {SCENARIO_ID} is absent from {real_av2_dir}")
    return path


@pytest.fixture(scope="module")
def raw(scenario_dir: Path) -> pd.DataFrame:
    """The parquet, read independently of the extractor."""
    return pd.read_parquet(scenario_files(scenario_dir)[0])


@pytest.fixture(scope="module")
def scene(scenario_dir: Path) -> SceneArrays:
    return extract_scenario(scenario_dir)


def expected_scored(raw: pd.DataFrame, num_future: int) -> set[str]:
    out = set()
    for track_id, rows in raw.groupby("track_id"):
        steps = set(rows.timestep)
        if rows.object_category.iloc[0] in (2, 3) and PRESENT in steps:
            if all(t in steps for t in range(PRESENT + 1, PRESENT + 1 + num_future)):
                out.add(str(track_id))
    return out


def assert_same_point_sets(got: np.ndarray, ref: np.ndarray, tol: float = 1e-3) -> None:
    """Same number of points, and each point of either set within ``tol`` metres of one of the other."""
    assert got.shape == ref.shape
    dist = np.linalg.norm(got[:, None, :] - ref[None, :, :], axis=-1)
    assert dist.min(axis=0).max() < tol and dist.min(axis=1).max() < tol


def make_root(tmp_path: Path, scenario_dir: Path, split: str = "val", ids=(SCENARIO_ID,), edit=None) -> Path:
    root = tmp_path / "av2"
    for scenario_id in ids:
        write_scenario_copy(scenario_dir, root / split, scenario_id, edit=edit)
    return root


# --- tracks ------------------------------------------------------------------------------------------------------
def test_tracks_match_raw_parquet(scene: SceneArrays, raw: pd.DataFrame):
    window = set(range(PRESENT - 40 + 1, PRESENT + 1))
    expected_kept = {str(t) for t, rows in raw.groupby("track_id") if window & set(rows.timestep)}
    assert set(scene.track_ids) == expected_kept
    assert len(expected_kept) < raw.track_id.nunique()  # some tracks only exist before the window or after 49
    assert scene.track_ids[scene.ego_index] == "AV"
    assert scene.agent_history.shape == (len(expected_kept), 40, 5)
    assert scene.agent_future.shape == (len(expected_kept), 60, 5)
    assert scene.has_future

    # The ego at the present is the origin, heading along +x.
    np.testing.assert_allclose(scene.agent_history[scene.ego_index, -1, :3], 0.0, atol=1e-6)
    av_present = raw[(raw.track_id == "AV") & (raw.timestep == PRESENT)].iloc[0]
    np.testing.assert_allclose(scene.origin, [av_present.position_x, av_present.position_y])
    assert scene.rotation == pytest.approx(av_present.heading)

    states = np.concatenate([scene.agent_history, scene.agent_future], axis=1)
    mask = np.concatenate([scene.agent_history_mask, scene.agent_future_mask], axis=1)
    back = states_to_dataset_frame(states.astype(np.float64), scene.origin, scene.rotation)
    by_track = {t: rows.set_index("timestep") for t, rows in raw.groupby("track_id")}
    checked = 0
    for row, track_id in enumerate(scene.track_ids):
        rows = by_track[track_id]
        steps = np.arange(PRESENT - 39, PRESENT + 61)
        present = np.isin(steps, rows.index)
        np.testing.assert_array_equal(mask[row], present)
        ref = rows.loc[steps[present], ["position_x", "position_y", "heading", "velocity_x", "velocity_y"]].to_numpy()
        got = back[row, present]
        np.testing.assert_allclose(got[:, :2], ref[:, :2], atol=1e-4, rtol=0)
        np.testing.assert_allclose(got[:, 3:], ref[:, 3:], atol=1e-4, rtol=0)
        heading_error = (got[:, 2] - ref[:, 2] + np.pi) % (2 * np.pi) - np.pi
        np.testing.assert_allclose(heading_error, 0.0, atol=1e-5)
        assert (states[row, ~present] == 0).all()
        assert scene.agent_type[row] == AgentType.from_name(rows.object_type.iloc[0])
        checked += int(present.sum())
    assert checked == raw[raw.track_id.isin(expected_kept) & raw.timestep.between(10, 109)].shape[0]

    # The same through the batch contract's own inverse transform.
    batch = SceneBatch.collate([scene])
    xy = batch.to_dataset_frame(batch.agent_history[..., :2])[0].numpy()
    av = raw[raw.track_id == "AV"].set_index("timestep").loc[range(10, 50), ["position_x", "position_y"]].to_numpy()
    np.testing.assert_allclose(xy[scene.ego_index], av, atol=1e-4, rtol=0)


def test_static_and_unknown_types_are_kept(scene: SceneArrays):
    types = set(scene.agent_type.tolist())
    assert {AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.STATIC, AgentType.RIDERLESS_BICYCLE} <= types


@pytest.mark.parametrize("horizon_steps", [30, 60])
def test_scored_agents_match_categories(scenario_dir: Path, raw: pd.DataFrame, horizon_steps: int):
    scene = extract_scenario(scenario_dir, num_future_steps=horizon_steps)
    got = set(scene.track_ids[scene.scored_mask])
    assert got == expected_scored(raw, horizon_steps)
    focal = str(raw.focal_track_id.iloc[0])
    assert focal in got
    assert "AV" not in got  # the AV is UNSCORED_TRACK in AV2
    categories = raw.groupby("track_id").object_category.first()
    assert all(categories[t] in (2, 3) for t in got)
    rows = scene.scored_mask
    assert scene.agent_history_mask[rows, -1].all() and scene.agent_future_mask[rows].all()


# --- map ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("radius", [15.0, 40.0, 150.0])
def test_lanes_match_av2_nearby_query(scenario_dir: Path, radius: float):
    static_map = load_static_map(scenario_files(scenario_dir)[1])
    scene = extract_scenario(scenario_dir, map_radius_m=radius)
    center = scene.origin
    reference = static_map.get_nearby_lane_segments(center, radius)
    lines = map_polylines(static_map, center, radius)
    assert set(lines.lane_ids) == {ls.id for ls in reference}
    if radius < 100:
        assert 0 < len(reference) < len(static_map.vector_lane_segments)

    # The scene's centerline points are av2's own centerlines of exactly those lanes.
    centerline = scene.map_type == PolylineType.LANE_CENTERLINE
    assert centerline.sum() == len(reference)
    got = to_dataset_frame(scene.map_points[centerline][scene.map_point_mask[centerline]], center, scene.rotation)
    ref = np.concatenate([static_map.get_lane_segment_centerline(ls.id)[:, :2] for ls in reference])
    assert got.shape == ref.shape
    assert_same_point_sets(got, ref)

    # Boundaries: the left and right boundary of each nearby lane, points equal av2's.
    boundary = scene.map_type == PolylineType.LANE_BOUNDARY
    sides = [side.xyz[:, :2] for ls in reference for side in (ls.left_lane_boundary, ls.right_lane_boundary)]
    # Pieces of <= 20 points that share their end points: a side of n points is ceil((n - 1) / 19) pieces (one if
    # n <= 20), each shared end point held twice.
    pieces = [max(1, math.ceil((len(side) - 1) / 19)) for side in sides]
    assert boundary.sum() == sum(pieces)
    assert scene.map_point_mask[boundary].sum() == sum(len(side) + p - 1 for side, p in zip(sides, pieces))
    got = to_dataset_frame(scene.map_points[boundary][scene.map_point_mask[boundary]], center, scene.rotation)
    dist = np.linalg.norm(got[:, None, :] - np.concatenate(sides)[None, :, :], axis=-1)
    assert dist.min(axis=0).max() < 1e-3 and dist.min(axis=1).max() < 1e-3  # every point of either is one of the other


def test_fast_map_load_equals_av2_from_json(scenario_dir: Path):
    """The fast path follows av2: a new av2 that builds its maps otherwise breaks this test, not the data."""
    from av2.map.map_api import ArgoverseStaticMap

    map_path = scenario_files(scenario_dir)[1]
    reference = ArgoverseStaticMap.from_json(map_path)
    fast = load_static_map(map_path)
    assert type(fast) is type(reference) and fast.log_id == reference.log_id
    # av2's map primitives are dataclasses of plain values: == compares every field (ids, types, neighbours,
    # every waypoint's x, y, z), in dict order too.
    for field in ("vector_lane_segments", "vector_pedestrian_crossings", "vector_drivable_areas"):
        got, expected = getattr(fast, field), getattr(reference, field)
        assert list(got) == list(expected) and len(expected) > 0, field
        for key, value in expected.items():
            assert type(got[key]) is type(value) and got[key] == value, (field, key)
    for raster in ("raster_drivable_area_layer", "raster_roi_layer", "raster_ground_height_layer"):
        assert getattr(fast, raster) is None and getattr(reference, raster) is None
    slow = load_static_map(map_path, fast=False)
    assert slow.vector_lane_segments == reference.vector_lane_segments


def test_crosswalks_boundaries_and_splitting(scenario_dir: Path):
    static_map = load_static_map(scenario_files(scenario_dir)[1])
    scene = extract_scenario(scenario_dir, max_polyline_points=4)
    crossings = static_map.vector_pedestrian_crossings
    assert (scene.map_type == PolylineType.CROSSWALK).sum() == 2 * len(crossings) > 0
    assert scene.map_points.shape[1] == 4 and scene.map_point_mask.sum(axis=1).max() <= 4
    assert scene.map_point_mask[:, :2].all()  # every piece has at least two points
    edges = np.concatenate([np.concatenate(c.get_edges_2d()) for c in crossings.values()])
    got = to_dataset_frame(scene.map_points[scene.map_type == PolylineType.CROSSWALK][:, :2].reshape(-1, 2), scene.origin, scene.rotation)
    assert_same_point_sets(got, edges)

    no_boundaries = extract_scenario(scenario_dir, include_lane_boundaries=False)
    assert (no_boundaries.map_type != PolylineType.LANE_BOUNDARY).all()
    assert (no_boundaries.map_type == PolylineType.LANE_CENTERLINE).sum() == len(static_map.vector_lane_segments)


# --- bad input ---------------------------------------------------------------------------------------------------
def _set_column(table: pa.Table, name: str, values) -> pa.Table:
    return table.set_column(table.column_names.index(name), name, pa.array(values, table.schema.field(name).type))


def _nan_position(table: pa.Table) -> pa.Table:
    x = table.column("position_x").to_numpy().copy()
    x[5] = np.nan
    return _set_column(table, "position_x", x)


def _no_av(table: pa.Table) -> pa.Table:
    return table.filter(pc.not_equal(table.column("track_id"), "AV"))


def _null_category(table: pa.Table) -> pa.Table:
    values = table.column("object_category").to_pylist()
    values[7] = None
    return _set_column(table, "object_category", values)


def _fractional_timestep(table: pa.Table) -> pa.Table:
    values = table.column("timestep").to_numpy().astype(np.float64)
    values[3] += 0.5
    return table.set_column(table.column_names.index("timestep"), "timestep", pa.array(values))


BAD_CASES = {
    "truncated": (None, "cannot read the parquet"),
    "missing_map": (None, "map JSON"),
    "corrupt_map": (None, "cannot read the map JSON"),
    "missing_columns": (lambda t: t.drop_columns(["heading"]), "missing column"),
    "nan_positions": (_nan_position, "non-finite ['position_x']"),
    "empty": (lambda t: t.slice(0, 0), "empty scene"),
    "no_av": (_no_av, "no ego track"),
    # A null category read as a garbage integer (no agent scored); a timestep of 3.5 was truncated to 3.
    "null_category": (_null_category, "row 7: null object_category (1 null value(s) in that column)"),
    "fractional_timestep": (_fractional_timestep, "row 3: timestep 3.5 is not a whole number"),
    # A parquet copied into another scenario's folder (the check had no test).
    "scenario_id_of_another_folder": (lambda t: _set_column(t, "scenario_id", [SCENARIO_ID] * t.num_rows),
                                      f"scenario_id {SCENARIO_ID!r} does not match its folder "
                                      f"'bad-scenario_id_of_another_folder'"),
    "string_timestep": (lambda t: t.set_column(t.column_names.index("timestep"), "timestep",
                                               pc.cast(t.column("timestep"), pa.string())),
                        "column 'timestep' holds string, not integers"),
}


def _write_bad(scenario_dir: Path, split_dir: Path, case: str) -> tuple[Path, Path]:
    """A broken copy under id ``bad-<case>``; returns (folder, the file the error must name)."""
    edit, _ = BAD_CASES[case]
    folder = write_scenario_copy(scenario_dir, split_dir, f"bad-{case}", edit=edit)
    parquet_path, map_path = scenario_files(folder)
    if case == "truncated":
        data = parquet_path.read_bytes()
        parquet_path.write_bytes(data[: len(data) // 2])
    elif case == "missing_map":
        map_path.unlink()
        return folder, map_path
    elif case == "corrupt_map":
        map_path.write_text(map_path.read_text()[:1000])
        return folder, map_path
    return folder, parquet_path


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_input_raises_data_error(tmp_path: Path, scenario_dir: Path, case: str):
    folder, named = _write_bad(scenario_dir, tmp_path / "val", case)
    with pytest.raises(DataError) as info:
        extract_scenario(folder)
    assert str(named) in str(info.value) and info.value.path == str(named)
    assert BAD_CASES[case][1] in str(info.value)


def _assert_same_scene(got: SceneArrays, want: SceneArrays) -> None:
    """Every field of two scenes equal, exactly."""
    import dataclasses

    for scene_field in dataclasses.fields(want):
        a, b = getattr(got, scene_field.name), getattr(want, scene_field.name)
        if isinstance(b, np.ndarray):
            np.testing.assert_array_equal(a, b, err_msg=scene_field.name)
        elif isinstance(b, list):
            assert len(a) == len(b), scene_field.name
            for x, y in zip(a, b):
                np.testing.assert_array_equal(x, y, err_msg=scene_field.name)
        else:
            assert a == b, scene_field.name


def test_a_map_json_after_a_byte_order_mark_reads_as_without(tmp_path: Path, scenario_dir: Path, scene: SceneArrays):
    """A map saved by a Windows tool that writes a UTF-8 byte-order mark was refused ("cannot read the map JSON
    ...: unexpected character"), though av2's own from_json and the server's upload ignore the mark (RFC 8259
    8.1): the folder is now read to the scene of the map without it."""
    folder = write_scenario_copy(scenario_dir, tmp_path / "val")
    _, map_path = scenario_files(folder)
    map_path.write_bytes(UTF8_BOM + map_path.read_bytes())
    _assert_same_scene(extract_scenario(folder), scene)


@pytest.mark.parametrize("fast", [True, False])
def test_a_byte_order_mark_is_ignored_by_both_map_parsers(tmp_path: Path, fast: bool):
    """Either parser (orjson, or av2's from_json after json's checks) reads a map after a mark as without it; a
    second mark is no JSON, as the server has it (serve's without_bom is this one)."""
    import serve.featurize_pool

    assert serve.featurize_pool.without_bom is without_bom
    path = _map_json(tmp_path / "log_map_archive_s.json")
    want = load_static_map(path, fast=fast)
    path.write_bytes(UTF8_BOM + path.read_bytes())
    got = load_static_map(path, fast=fast)
    assert got.vector_lane_segments.keys() == want.vector_lane_segments.keys() == {7}
    np.testing.assert_array_equal(got.vector_lane_segments[7].left_lane_boundary.xyz,
                                  want.vector_lane_segments[7].left_lane_boundary.xyz)
    path.write_bytes(UTF8_BOM + path.read_bytes())
    with pytest.raises(DataError, match="cannot read the map JSON"):
        load_static_map(path, fast=fast)


@pytest.mark.parametrize("kind", ["map", "parquet"])
def test_a_file_named_by_another_id_than_its_folder_is_named(tmp_path: Path, scenario_dir: Path, kind: str):
    """A folder renamed, or files copied from another scenario: the file AV2's naming asks for was "not found",
    without a word of the file of another id beside it."""
    folder = write_scenario_copy(scenario_dir, tmp_path / "val", "renamed")
    parquet_path, map_path = scenario_files(folder)
    wanted = map_path if kind == "map" else parquet_path
    other = wanted.with_name(wanted.name.replace("renamed", SCENARIO_ID))
    wanted.rename(other)
    with pytest.raises(DataError) as info:
        extract_scenario(folder)
    said = "map JSON (log_map_archive_<id>.json) not found" if kind == "map" else "scenario parquet not found"
    assert info.value.path == str(wanted)
    assert info.value.problem == f"{said}; the folder holds {other.name}: AV2 names a scenario's files by its folder's id, 'renamed'"


def _synthetic_tracks(tmp_path: Path, edit) -> Path:
    """:func:`_scenario_parquet` of 3 tracks ("AV", "1", "2", 110 rows each, in step order), ``edit`` applied."""
    import pyarrow.parquet as pq

    path = _scenario_parquet(tmp_path / "scenario_s.parquet", 3)
    pq.write_table(edit(pq.read_table(path)), path)
    return path


@pytest.mark.parametrize("step", [110, -1, 1000])
def test_a_timestep_outside_the_scenario_names_its_row_and_track(tmp_path: Path, step: int):
    """A step past AV2's 110 was "timesteps span [0, 110], outside [0, 110)", naming no row or track."""
    def edit(table):
        steps = table["timestep"].to_numpy().copy()
        steps[110 + 7] = step
        return _set_column(table, "timestep", steps)

    path = _synthetic_tracks(tmp_path, edit)
    with pytest.raises(DataError) as info:
        av2_extractor.read_tracks(path)
    assert (info.value.path, info.value.problem) == (
        str(path), f"row 117 (track '1'): timestep {step} is outside [0, 110) (AV2's 11 s at 10 Hz)")


def test_duplicate_rows_name_both_rows(tmp_path: Path):
    """Two rows of one track and step: av2's loader keeps both states; the reader refuses them, naming both rows."""
    path = _synthetic_tracks(tmp_path, lambda table: pa.concat_tables([table, table.slice(110 + 7, 1)]))
    with pytest.raises(DataError) as info:
        av2_extractor.read_tracks(path)
    assert info.value.problem == "duplicate rows for track '1' at timestep 7 (rows 117 and 330)"


def _dangling_lane_ids(folder: Path) -> None:
    """Every lane segment's successors, predecessors and neighbours made ids that no lane of the map has."""
    _, map_path = scenario_files(folder)
    vector_map = json.loads(map_path.read_text())
    for lane in vector_map["lane_segments"].values():
        lane.update(successors=[10**12], predecessors=[10**12 + 1], left_neighbor_id=10**12 + 2,
                    right_neighbor_id=10**12 + 3)
    map_path.write_text(json.dumps(vector_map))


READ_AS_WITHOUT = {
    # AV2 writes a track's rows in step order; the steps, not the order, place them (av2 keeps them as listed).
    "rows in reverse order": lambda table: table.take(np.arange(table.num_rows)[::-1].copy()),
    # ``observed`` says whether a step is in the first 5 s: a row is the step's validity, whatever that column says.
    "observed all False": lambda table: _set_column(table, "observed", [False] * table.num_rows),
}


@pytest.mark.parametrize("case", [*sorted(READ_AS_WITHOUT), "dangling lane ids"])
def test_what_av2_reads_as_given_is_read_as_without(tmp_path: Path, scenario_dir: Path, scene: SceneArrays, case):
    """What AV2's format allows is read to the scene of the clean folder (tracks compared by id): rows out of step
    order, an ``observed`` column that contradicts the steps, and lane successors, predecessors and neighbours that
    name no lane of the map (av2's ArgoverseStaticMap keeps such ids as given; the scene reads no lane graph)."""
    folder = write_scenario_copy(scenario_dir, tmp_path / "val", edit=READ_AS_WITHOUT.get(case))
    if case == "dangling lane ids":
        _dangling_lane_ids(folder)
    got = extract_scenario(folder)
    order, want_order = np.argsort(got.track_ids), np.argsort(scene.track_ids)
    assert got.track_ids[got.ego_index] == scene.track_ids[scene.ego_index] == "AV"
    for name in ("track_ids", "agent_history", "agent_history_mask", "agent_future", "agent_future_mask",
                 "agent_type", "scored_mask"):
        np.testing.assert_array_equal(getattr(got, name)[order], getattr(scene, name)[want_order], err_msg=name)
    for name in ("map_points", "map_point_mask", "map_type", "drivable_points", "origin"):
        np.testing.assert_array_equal(getattr(got, name), getattr(scene, name), err_msg=name)


@pytest.mark.parametrize("fast", [True, False])
@pytest.mark.parametrize("encoding", ["utf-16", "utf-16-le", "utf-32"])
def test_a_map_json_in_utf16_or_utf32_says_so(tmp_path: Path, encoding: str, fast: bool):
    """Windows PowerShell 5's Out-File writes UTF-16: the map was "truncated or corrupt?" with one parser and "not
    UTF-8 text at byte 0" with the other. av2's json.load would read it, but JSON is UTF-8 (RFC 8259 8.1), as the
    server's JSON text is: one message names the encoding."""
    path = _map_json(tmp_path / "log_map_archive_s.json")
    path.write_bytes(path.read_text().encode(encoding))
    with pytest.raises(DataError) as info:
        load_static_map(path, fast=fast)
    assert info.value.problem == (f"cannot read the map JSON: it is {encoding.upper()} text, and JSON is UTF-8 "
                                  f"(RFC 8259 8.1): save it as UTF-8")


@pytest.mark.parametrize("fast", [True, False])
def test_a_map_byte_that_is_not_utf8_is_named_by_either_parser(tmp_path: Path, fast: bool):
    """orjson said "str is not valid UTF-8: surrogates not allowed: line 1 column 1 (char 0)" wherever the byte was
    (after "truncated or corrupt?"); json named it."""
    path = _map_json(tmp_path / "log_map_archive_s.json")
    data = path.read_bytes()
    at = data.index(b'"VEHICLE"') + 4
    path.write_bytes(data[:at] + b"\xe4" + data[at + 1 :])  # 'VEH\xe4CLE': Latin-1, not UTF-8
    with pytest.raises(DataError) as info:
        load_static_map(path, fast=fast)
    assert info.value.problem == f"cannot read the map JSON: not UTF-8 text at byte {at}"
    path.write_bytes(bytes(1000))  # zero-filled (a preallocated download) is no UTF-32 text
    with pytest.raises(DataError, match=r"cannot read the map JSON \(truncated or corrupt\?\): "):
        load_static_map(path, fast=fast)


def test_parquet_whose_footer_is_zeroed_is_one_line(tmp_path: Path, scenario_dir: Path):
    """pyarrow's "Couldn't deserialize thrift: TProtocolException: Invalid data\\n" ended the error with a line
    break (a blank line after ``vrd fit: error: ...``)."""
    import struct

    folder = write_scenario_copy(scenario_dir, tmp_path / "val", "zeroed-footer")
    parquet_path, _ = scenario_files(folder)
    data = bytearray(parquet_path.read_bytes())
    footer = len(data) - 8 - struct.unpack("<I", data[-8:-4])[0]  # the footer's length precedes the closing PAR1
    data[footer : footer + 16] = bytes(16)
    parquet_path.write_bytes(bytes(data))
    with pytest.raises(DataError) as info:
        extract_scenario(folder)
    assert info.value.path == str(parquet_path)
    assert info.value.problem == (
        "cannot read the parquet (truncated or corrupt?): Couldn't deserialize thrift: TProtocolException: Invalid data"
    )


# --- parquet footers that declare more than the file holds ------------------------------------------------------
def _scenario_parquet(path: Path, num_tracks: int, id_chars: int = 0, steps: int = 110, **options) -> Path:
    """A parquet of the columns read_tracks needs: the ego ``AV`` and ``num_tracks - 1`` others over the first
    ``steps`` steps (ids padded to ``id_chars`` characters)."""
    import pyarrow.parquet as pq

    ids = ["AV"] + [f"{t:0{id_chars}d}" for t in range(1, num_tracks)]
    rows = num_tracks * steps
    t = np.tile(np.arange(steps), num_tracks)
    table = pa.table({
        "track_id": np.repeat(ids, steps), "object_type": ["vehicle"] * rows, "object_category": np.full(rows, 2),
        "timestep": t, "position_x": t * 1.0, "position_y": np.zeros(rows), "heading": np.zeros(rows),
        "velocity_x": np.full(rows, 10.0), "velocity_y": np.zeros(rows), "scenario_id": ["s"] * rows,
    })  # fmt: skip
    pq.write_table(table, path, **options)
    return path


def _column_paths(path: Path, field: int) -> list[tuple]:
    """The footer paths of ``field`` (a ColumnMetaData field id) of every column chunk of row group 0."""
    import pyarrow.parquet as pq

    return [(4, 0, 1, c, 3, field) for c in range(pq.ParquetFile(path).metadata.num_columns)]


@pytest.mark.parametrize("max_rows", [None, 7040])
def test_row_group_declaring_huge_rows_is_refused_unread(tmp_path: Path, max_rows):
    """A 0.02 MB parquet whose footer says its row group holds 1e8 rows (the file's own num_rows left alone) was
    read: pyarrow allocated 0.8 GB a column for them (4e9 rows asked for 8.6 GB) before finding 2,200 values; the
    server's row bound read only the file's num_rows. It is now refused before the read, naming the declared rows."""
    from parquet_footer import set_footer_int

    path = _scenario_parquet(tmp_path / "scenario_s.parquet", 20)
    path.write_bytes(set_footer_int(path.read_bytes(), (4, 0, 3), 10**8))
    with pytest.raises(DataError) as info:
        av2_extractor.read_tracks(path, max_rows=max_rows)
    limit = av2_extractor.MAX_SCENARIO_ROWS if max_rows is None else max_rows
    assert info.value.path == str(path)
    assert info.value.problem == f"row group 0 declares 100000000 rows; at most {limit} are read"


def test_row_groups_that_do_not_add_up_to_the_file_are_refused(tmp_path: Path):
    from parquet_footer import set_footer_int

    path = _scenario_parquet(tmp_path / "scenario_s.parquet", 20)
    path.write_bytes(set_footer_int(path.read_bytes(), (4, 0, 3), 20 * 110 + 1))
    with pytest.raises(DataError) as info:
        av2_extractor.read_tracks(path)
    assert info.value.path == str(path)
    assert info.value.problem == (
        "the row groups declare 2201 rows but the footer's num_rows is 2200 (truncated or corrupt?)"
    )


def test_footer_understating_the_uncompressed_size_is_refused_by_the_page_headers(tmp_path: Path):
    """The row bound's byte limit read the footer's total_uncompressed_size, which pyarrow never checks: a footer
    that says 1 byte a column let 600-character ids (zstd: a few kB) be decompressed in full before anything refused
    them. The limit now reads the page headers, the sizes pyarrow decompresses to, so the lie changes nothing."""
    import pyarrow.parquet as pq
    from parquet_footer import set_footer_int

    rows = 220
    path = _scenario_parquet(tmp_path / "scenario_s.parquet", rows, id_chars=600, steps=1, compression="zstd")
    limit = rows * av2_extractor.MAX_BYTES_PER_ROW
    group = pq.ParquetFile(path).metadata.row_group(0)
    honest = sum(group.column(c).total_uncompressed_size for c in range(group.num_columns))  # headers included
    data = path.read_bytes()
    for field in _column_paths(path, 6):
        data = set_footer_int(data, field, 1)
    path.write_bytes(data)
    with pytest.raises(DataError) as info:
        av2_extractor.read_tracks(path, max_rows=rows)
    assert info.value.path == str(path)
    match = re.fullmatch(
        rf"the columns read take (\d+) bytes uncompressed; at most {limit} \({av2_extractor.MAX_BYTES_PER_ROW} a row\)",
        info.value.problem,
    )
    assert match, info.value.problem
    assert (rows - 1) * 600 < int(match[1]) < honest


@pytest.mark.parametrize("shift", [1, 2, 3, 5, 8])
def test_page_offsets_into_the_middle_of_a_page_are_a_data_error(tmp_path: Path, shift: int):
    """Every column chunk's first page offset moved into its page: what is read there as page headers is garbage,
    refused as corrupt or too large, never another exception."""
    import pyarrow.parquet as pq
    from parquet_footer import set_footer_int

    path = _scenario_parquet(tmp_path / "scenario_s.parquet", 3)
    metadata = pq.ParquetFile(path).metadata.row_group(0)
    data = path.read_bytes()
    for c, (data_page, dictionary_page) in enumerate(zip(_column_paths(path, 9), _column_paths(path, 11))):
        data = set_footer_int(data, data_page, metadata.column(c).data_page_offset + shift)
        data = set_footer_int(data, dictionary_page, metadata.column(c).dictionary_page_offset + shift)
    path.write_bytes(data)
    with pytest.raises(DataError) as info:
        av2_extractor.read_tracks(path)
    assert info.value.path == str(path)


@pytest.mark.parametrize(("column", "value", "bound"), [("position_y", 1e308, 1e7), ("velocity_x", -1e4, 100.0)])
def test_av2_value_past_the_physical_bounds_names_track_and_timestep(tmp_path: Path, column, value, bound):
    """A finite but corrupt state (1e308 m) was read and became inf in the scene's float32 arrays."""
    import pyarrow.parquet as pq

    path = _scenario_parquet(tmp_path / "scenario_s.parquet", 3)
    table = pq.read_table(path)
    values = table[column].to_numpy().copy()
    row = 110 + 7  # track "1", timestep 7
    values[row] = value
    pq.write_table(_set_column(table, column, values), path)
    with pytest.raises(DataError) as info:
        av2_extractor.read_tracks(path)
    assert info.value.path == str(path)
    assert info.value.problem == f"track '1' at timestep 7: {column} is {value:.6g}; the bound is +-{bound:g}"


def _map_json(path: Path, edit=None) -> Path:
    """A one-lane AV2 map JSON (with a drivable area and a crossing), ``edit`` applied to its dict."""
    def points(xs, y):
        return [{"x": float(x), "y": float(y), "z": 0.0} for x in xs]

    lane = {"id": 7, "is_intersection": False, "lane_type": "VEHICLE", "left_lane_boundary": points(range(5), 2.0),
            "right_lane_boundary": points(range(5), -2.0), "left_lane_mark_type": "NONE",
            "right_lane_mark_type": "NONE", "successors": [], "predecessors": [], "right_neighbor_id": None,
            "left_neighbor_id": None}  # fmt: skip
    vector_map = {
        "lane_segments": {"7": lane},
        "drivable_areas": {"3": {"id": 3, "area_boundary": points([-1, 5, 5, -1], 3.0)}},
        "pedestrian_crossings": {"9": {"id": 9, "edge1": points([1, 2], 4.0), "edge2": points([1, 2], 6.0)}},
    }
    if edit is not None:
        edit(vector_map)
    path.write_text(json.dumps(vector_map))
    return path


MAP_DAMAGE = {
    "lane y 1e308": (lambda m: m["lane_segments"]["7"]["left_lane_boundary"][3].update(y=1e308),
                     "lane_segments.7.left_lane_boundary.3.y: y is 1e+308; the bound is +-1e+07"),
    "crossing x -1e30": (lambda m: m["pedestrian_crossings"]["9"]["edge2"][1].update(x=-1e30),
                         "pedestrian_crossings.9.edge2.1.x: x is -1e+30; the bound is +-1e+07"),
    "drivable area z 1e20": (lambda m: m["drivable_areas"]["3"]["area_boundary"][2].update(z=1e20),
                             "drivable_areas.3.area_boundary.2.z: z is 1e+20; the bound is +-1e+07"),
}


@pytest.mark.parametrize("fast", [True, False])
@pytest.mark.parametrize("case", sorted(MAP_DAMAGE))
def test_map_point_past_the_bounds_names_the_element(tmp_path: Path, case: str, fast: bool):
    """A lane point at y = 1e308 (finite JSON) was read: the lane became inf in the scene's float32 map points (a
    drivable-area point, in its drivable points). The map is now refused, naming the element and the point."""
    edit, problem = MAP_DAMAGE[case]
    assert load_static_map(_map_json(tmp_path / "log_map_archive_s.json"), fast=fast).vector_lane_segments
    path = _map_json(tmp_path / "log_map_archive_s.json", edit)
    with pytest.raises(DataError) as info:
        load_static_map(path, fast=fast)
    assert info.value.path == str(path)
    assert info.value.problem == problem


@pytest.mark.parametrize(("column", "value", "label"), [
    ("track_id", "AV\x00", "a track id"),  # trailing: dropped by numpy, a second ego "AV"
    ("track_id", "1\x002", "a track id"),  # embedded
    ("object_type", "vehicle\x00", "an object type"),
    ("scenario_id", "s\x00", "a scenario id"),  # the scene's id, and its cache file's name
])  # fmt: skip
def test_a_nul_in_a_string_column_names_the_column_and_row(tmp_path: Path, column, value, label):
    """The reader keeps track_id, object_type and scenario_id in numpy string arrays, which drop trailing NULs: a
    scenario_id "s\\x00" was read as "s" into the scene, and only "AV\\x00" among the track ids was refused. Every
    string column is held to one check, naming the column, the first row holding the NUL and its value."""
    import pyarrow.parquet as pq

    path = _scenario_parquet(tmp_path / "scenario_s.parquet", 3)
    table = pq.read_table(path)
    values = table[column].to_pylist()
    row = 0 if column == "scenario_id" else 110 + 7
    # A track's id from row 117 on, the scenario's id on every row (a second id was refused as such).
    rows = {"track_id": range(row, 2 * 110), "object_type": [row], "scenario_id": range(len(values))}[column]
    for r in rows:
        values[r] = value
    pq.write_table(_set_column(table, column, values), path)
    with pytest.raises(DataError) as info:
        av2_extractor.read_tracks(path)
    assert info.value.path == str(path)
    assert info.value.problem == f"row {row}: {column} {value!r} holds a NUL character (\\u0000), which {label} cannot hold"


@pytest.mark.parametrize("value", [7, 2.5, -1, "SCORED"])
def test_object_category_outside_track_category_names_the_row(tmp_path: Path, value):
    """object_category 7 was read as an unscored track and 2.5 as a scored one, without a word; text crashed with
    a ValueError from numpy."""
    import pyarrow.parquet as pq

    path = _scenario_parquet(tmp_path / "scenario_s.parquet", 3)
    table = pq.read_table(path)
    values = table["object_category"].to_pylist()
    row = 110 + 7
    values = [str(v) for v in values] if isinstance(value, str) else [float(v) for v in values]
    values[row] = value
    pq.write_table(table.set_column(table.column_names.index("object_category"), "object_category", pa.array(values)),
                   path)
    with pytest.raises(DataError) as info:
        av2_extractor.read_tracks(path)
    assert info.value.path == str(path)
    if isinstance(value, str):
        expected = "column 'object_category' holds object values, not AV2's TrackCategory integers (0, 1, 2, 3)"
    else:
        expected = f"row {row}: object_category {float(value)} is not a TrackCategory value (0, 1, 2, 3)"
    assert info.value.problem == expected


def test_data_error_pickles_with_its_fields():
    error = DataError("some/scenario.parquet", "cannot read the parquet")
    copy = pickle.loads(pickle.dumps(error))
    assert type(copy) is DataError and (copy.path, copy.problem, str(copy)) == (error.path, error.problem, str(error))


def test_one_rule_for_bad_sources_through_the_process_pool(tmp_path: Path, scenario_dir: Path):
    """A truncated parquet and a folder without its map among good scenarios, preprocessed by 2 spawned workers."""
    good = [f"good-{i}" for i in range(5)]
    root = make_root(tmp_path, scenario_dir, ids=good)
    _, truncated = _write_bad(scenario_dir, root / "val", "truncated")
    _, no_map = _write_bad(scenario_dir, root / "val", "missing_map")
    settings = dict(preprocess_workers=2, test_split="val", cache_dir=str(tmp_path / "cache"))

    # Without skip_bad: the run stops with the DataError of the first bad source in order (the folders sort as
    # bad-missing_map, bad-truncated, good-*), raised in a worker and carried to the parent intact.
    strict = Av2DataModule(str(root), **settings)
    with pytest.raises(DataError) as info:
        strict.setup("test")
    assert info.value.path == str(no_map) and "map JSON" in info.value.problem

    lenient = Av2DataModule(str(root), skip_bad=True, **settings)
    lenient.setup("test")
    assert lenient.num_skipped == {"val": 2}
    assert sorted(SceneArrays.load(f).scenario_id for f in lenient.dataset("val").files) == good
    report = json.loads(lenient.cache.skipped_report("val").read_text())
    assert report["num_skipped"] == 2 and report["num_sources"] == 7
    reasons = {entry["source_id"]: (entry["path"], entry["problem"]) for entry in report["skipped"]}
    assert reasons["bad-truncated"][0] == str(truncated) and "cannot read the parquet" in reasons["bad-truncated"][1]
    assert reasons["bad-missing_map"][0] == str(no_map)

    # The skipped sources stay bad for a later run without skip_bad: it extracts them again, and stops.
    with pytest.raises(DataError) as again:
        Av2DataModule(str(root), **settings).setup("test")
    assert again.value.path == str(no_map)


# --- cache -------------------------------------------------------------------------------------------------------
def _count_extractions(monkeypatch) -> list[str]:
    calls: list[str] = []
    original = av2_extractor.extract_scenario

    def counting(path, **kwargs):
        calls.append(Path(path).name)
        return original(path, **kwargs)

    monkeypatch.setattr(av2_extractor, "extract_scenario", counting)
    return calls


def test_cache_reuse_and_invalidation(tmp_path: Path, scenario_dir: Path, monkeypatch):
    root = make_root(tmp_path, scenario_dir)
    calls = _count_extractions(monkeypatch)
    dm = Av2DataModule(str(root), preprocess_workers=1)
    files = dm.scene_files("val")
    assert calls == [SCENARIO_ID] and len(files) == 1
    mtime = files[0].stat().st_mtime_ns

    again = Av2DataModule(str(root), preprocess_workers=1).scene_files("val")
    assert calls == [SCENARIO_ID] and again == files and files[0].stat().st_mtime_ns == mtime

    changed = Av2DataModule(str(root), preprocess_workers=1, include_lane_boundaries=False)
    assert changed.cache.directory != dm.cache.directory
    assert "include_lane_boundaries" in changed.extractor_settings()
    other = changed.scene_files("val")
    assert calls == [SCENARIO_ID, SCENARIO_ID] and other[0].parent.parent != files[0].parent.parent
    assert (SceneArrays.load(other[0]).map_type != PolylineType.LANE_BOUNDARY).all()
    assert (SceneArrays.load(files[0]).map_type == PolylineType.LANE_BOUNDARY).any()
    assert json.loads((changed.cache.directory / "settings.json").read_text())["include_lane_boundaries"] is False

    horizon = Av2DataModule(str(root), preprocess_workers=1, horizon_s=3.0)
    assert horizon.cache.directory not in (dm.cache.directory, changed.cache.directory)


def test_cache_atomic_writes(tmp_path: Path, scenario_dir: Path, monkeypatch):
    root = make_root(tmp_path, scenario_dir)
    dm = Av2DataModule(str(root), preprocess_workers=1)
    split_dir = dm.cache.split_dir("val")

    # A failure while writing the scene leaves neither a temp file nor a marker.
    def failing_savez(handle, **fields):
        handle.write(b"partial")
        raise OSError("disk full")

    with monkeypatch.context() as patch:
        patch.setattr(np, "savez", failing_savez)
        with pytest.raises(OSError, match="disk full"):
            dm.scene_files("val")
    assert not list(split_dir.rglob("*.tmp")) and not list(split_dir.glob("*.npz"))
    assert not (split_dir / "_done" / f"{SCENARIO_ID}.json").exists()

    # A temp file left by a killed writer is never read as a scene; the marker is written after the scene.
    stray = split_dir / f".{SCENARIO_ID}.npz.killed.tmp"
    stray.write_bytes(b"half a file")
    import datamodules.cache as cache_module

    order: list[str] = []
    original_save, original_marker = SceneArrays.save, cache_module.write_json_atomic
    monkeypatch.setattr(SceneArrays, "save", lambda self, path: (order.append("scene"), original_save(self, path))[1])
    monkeypatch.setattr(
        cache_module, "write_json_atomic", lambda path, payload: (order.append("marker"), original_marker(path, payload))[1]
    )
    files = dm.scene_files("val")
    assert order == ["scene", "marker"]
    assert files == [split_dir / f"{SCENARIO_ID}.npz"]
    assert SceneArrays.load(files[0]).scenario_id == SCENARIO_ID


def test_a_build_removes_the_temp_files_its_killed_writers_left(tmp_path: Path, scenario_dir: Path):
    """A preprocessing run killed mid-write left its scene's (or marker's) temporary file in the cache for ever, one
    more each kill, as large as a scene. The next build of the split removes those of dead writers, and keeps a live
    writer's (another process building the same cache) and every other file."""
    import subprocess
    import sys

    from datamodules.scene import _writer_tag

    root = make_root(tmp_path, scenario_dir)
    dm = Av2DataModule(str(root), preprocess_workers=1)
    split_dir = dm.cache.split_dir("val")
    (split_dir / "_done").mkdir(parents=True)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_tag = f"{_writer_tag().rsplit('-', 1)[0]}-{int(dead.stdout)}"
    killed = [split_dir / f".{SCENARIO_ID}.npz.{dead_tag}.a1.tmp",
              split_dir / "_done" / f".{SCENARIO_ID}.json.{dead_tag}.b2.tmp"]  # fmt: skip
    live = split_dir / f".other.npz.{_writer_tag()}.c3.tmp"  # this process: a writer still at work
    for path in (*killed, live):
        path.write_bytes(b"half a file")
    files = dm.scene_files("val")
    assert [path.exists() for path in killed] == [False, False] and live.read_bytes() == b"half a file"
    assert SceneArrays.load(files[0]).scenario_id == SCENARIO_ID


def test_parallel_build(tmp_path: Path, scenario_dir: Path):
    ids = [f"{SCENARIO_ID[:-1]}{i}" for i in range(3)]
    root = make_root(tmp_path, scenario_dir, split="train", ids=ids)
    dm = Av2DataModule(str(root), preprocess_workers=2)
    files = dm.scene_files("train")
    assert sorted(f.stem for f in files) == ids
    assert dm.num_skipped == {"train": 0}


def test_preprocessing_uses_all_cores_by_default(tmp_path: Path, scenario_dir: Path, monkeypatch):
    """README: preprocessing runs on all cores. With no ``preprocess_workers``, the cache is built by a pool of one
    process per core (here a machine of 3 cores, and 4 scenarios), run in this process to observe it."""
    import os
    from concurrent.futures import Executor, Future

    import datamodules.parallel

    sizes = []

    class InProcessPool(Executor):
        def __init__(self, max_workers, **kwargs):
            sizes.append(max_workers)

        def submit(self, fn, /, *args, **kwargs):
            future = Future()
            future.set_result(fn(*args, **kwargs))
            return future

    monkeypatch.setattr(os, "cpu_count", lambda: 3)
    monkeypatch.setattr(datamodules.parallel, "ProcessPoolExecutor", InProcessPool)
    ids = [f"{SCENARIO_ID[:-1]}{i}" for i in range(4)]
    files = Av2DataModule(str(make_root(tmp_path, scenario_dir, split="train", ids=ids))).scene_files("train")
    assert sorted(f.stem for f in files) == ids
    assert sizes == [3]


SLOW_TASK = """
import os, time
from pathlib import Path

def slow_task(folder):
    (Path(folder) / f"{os.getpid()}.pid").write_text("")
    time.sleep(60)
"""


def _running(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie, ended but not yet reaped by whoever adopted it, does not)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def test_the_workers_of_a_killed_run_end_with_it(tmp_path: Path):
    """A preprocessing run (or `vrd generate`) killed with SIGKILL left its pool's workers behind: busy ones went on
    with their sources, idle ones waited on their task queue for ever, orphans holding their memory, one more set
    each kill. Now each worker ends within a second of its parent."""
    import os
    import signal
    import subprocess
    import sys
    import time

    (tmp_path / "slowtask.py").write_text(SLOW_TASK)
    run = ("import sys; from datamodules.parallel import parallel_map; from slowtask import slow_task; "
           "list(parallel_map(slow_task, [sys.argv[1]] * 2, num_workers=2, progress=False, chunksize=1))")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}
    parent = subprocess.Popen([sys.executable, "-c", run, str(tmp_path)], env=env, cwd=Path(__file__).parent.parent)
    try:
        deadline = time.monotonic() + 60
        while len(list(tmp_path.glob("*.pid"))) < 2 and time.monotonic() < deadline and parent.poll() is None:
            time.sleep(0.05)
        workers = [int(path.stem) for path in tmp_path.glob("*.pid")]
        assert len(workers) == 2, "the workers did not start"
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait()
    started = time.monotonic()
    while any(_running(pid) for pid in workers) and time.monotonic() < started + 10:
        time.sleep(0.05)
    print(f"the workers ended {time.monotonic() - started:.2f} s after their parent")
    alive = [pid for pid in workers if _running(pid)]
    for pid in alive:  # the old behaviour: end them, so that the failed test leaves none behind either
        os.kill(pid, signal.SIGKILL)
    assert alive == [], f"workers {alive} outlived their killed parent"


# --- the DataModule end to end -----------------------------------------------------------------------------------
def _truncate_at_present(table: pa.Table) -> pa.Table:
    return table.filter(pc.less_equal(table.column("timestep"), PRESENT))


def test_datamodule_end_to_end(tmp_path: Path, scenario_dir: Path, raw: pd.DataFrame):
    ids = [SCENARIO_ID, SCENARIO_ID[:-1] + "0"]
    root = make_root(tmp_path, scenario_dir, split="train", ids=ids)
    make_root(tmp_path, scenario_dir, split="val", ids=ids[:1])
    make_root(tmp_path, scenario_dir, split="test", ids=ids[:1], edit=_truncate_at_present)
    dm = Av2DataModule(str(root), batch_size=2, preprocess_workers=1, horizon_s=3.0)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert isinstance(batch, SceneBatch) and batch.batch_size == 2
    b, a = batch.agent_mask.shape
    p, points = batch.map_mask.shape[1], batch.map_points.shape[2]
    assert batch.agent_history.shape == (b, a, 40, 5) and batch.agent_future.shape == (b, a, 30, 5)
    assert batch.agent_history_mask.shape == (b, a, 40) and batch.agent_future_mask.shape == (b, a, 30)
    assert batch.map_points.shape == (b, p, points, 2) and points == 20 and batch.map_type.shape == (b, p)
    assert batch.agent_type.dtype == torch.long and batch.scored_mask.dtype == torch.bool
    assert batch.has_future.all() and len(batch.track_ids[0]) == int(batch.agent_mask[0].sum())
    assert batch.ego_mask().sum() == b
    assert int(batch.scored_mask.sum()) == 2 * len(expected_scored(raw, 30))

    dm.setup("test")  # val has ground truth
    assert next(iter(dm.test_dataloader())).has_future.all()

    no_future = Av2DataModule(str(root), preprocess_workers=1, test_split="test")
    with pytest.raises(SettingsError, match=r"^--data\.test_split and --data\.predict_split are 'test', a split "
                                            r"without ground-truth futures, so `vrd test` cannot score it"):
        no_future.setup("test")
    no_future.setup("predict")
    batch = next(iter(no_future.predict_dataloader()))
    assert not batch.has_future.any() and not batch.agent_future_mask.any()
    assert batch.agent_history_mask.any()
    # Without a future, the scored agents are the scored/focal tracks observed at the present.
    scored = set(np.asarray(batch.track_ids[0])[batch.scored_mask[0, : len(batch.track_ids[0])].numpy()])
    present = raw[raw.timestep == PRESENT]
    assert scored == set(present[present.object_category.isin([2, 3])].track_id)


def test_listing_and_settings(tmp_path: Path, scenario_dir: Path):
    root = make_root(tmp_path, scenario_dir)
    (root / "val" / ".hidden").mkdir()
    (root / "val" / "notes.txt").write_text("x")
    dm = Av2DataModule(str(root))
    assert dm.list_sources("val") == [Source(SCENARIO_ID, str(root / "val" / SCENARIO_ID), "val")]
    assert dm.list_sources("train") == []
    with pytest.raises(FileNotFoundError, match="train"):
        dm.scene_files("train")
    with pytest.raises(ValueError, match="at most 6"):
        Av2DataModule(str(root), horizon_s=8.0)
    extractor = dm.extractor()
    assert isinstance(extractor, Av2Extractor) and extractor.num_future_steps == 60
    import pickle

    assert pickle.loads(pickle.dumps(extractor)) == extractor


def test_limit_eval_scenarios_is_a_fixed_subset(generated_av2_root: Path, tmp_path: Path):
    import hashlib

    val_ids = sorted(p.name for p in (generated_av2_root / "val").iterdir() if p.is_dir())
    assert len(val_ids) > 2
    expected = sorted(sorted(val_ids, key=lambda i: hashlib.sha256(i.encode()).hexdigest())[:2])
    dm = Av2DataModule(str(generated_av2_root), cache_dir=str(tmp_path / "cache"), preprocess_workers=1,
                       limit_eval_scenarios=2, test_split="val")
    dm.setup("validate")
    chosen = [f.stem for f in dm.dataset("val", evaluation=True).files]
    assert chosen == expected
    assert [f.stem for f in dm.val_dataloader().dataset.files] == expected
    # Only evaluation is limited: the same split read for training (or predict) keeps every scene.
    assert len(dm.dataset("val").files) == len(val_ids)
    with pytest.raises(ValueError, match="limit_eval_scenarios"):
        Av2DataModule(str(generated_av2_root), limit_eval_scenarios=0)


def test_training_agent_cap_cuts_every_per_agent_field(scene: SceneArrays, raw: pd.DataFrame):
    """``max_train_agents``: the ego, then the scored agents, then the nearest; every per-agent array is cut alike."""
    from datamodules.scene import limit_agents, pad_scenes

    cap = 6
    limited = limit_agents(scene, cap)
    assert limited.num_agents == cap
    for name in ("track_ids", "agent_history", "agent_history_mask", "agent_future", "agent_future_mask",
                 "agent_type", "scored_mask", "agent_size"):
        assert len(getattr(limited, name)) == cap, name
    kept = set(limited.track_ids.tolist())
    assert str(scene.track_ids[scene.ego_index]) == str(limited.track_ids[limited.ego_index]) == "AV"
    assert set(scene.track_ids[scene.scored_mask].tolist()) <= kept
    # The rest are the nearest to the ego at the present, computed here from the raw parquet.
    present = raw[raw["timestep"] == PRESENT].set_index("track_id")
    ego_xy = present.loc["AV", ["position_x", "position_y"]].to_numpy(float)
    others = [t for t in scene.track_ids.tolist() if t in present.index and t != "AV" and t not in
              set(scene.track_ids[scene.scored_mask].tolist())]
    nearest = sorted(others, key=lambda t: np.linalg.norm(present.loc[t, ["position_x", "position_y"]].to_numpy(float)
                                                          - ego_xy))
    need = cap - 1 - int(scene.scored_mask.sum())
    assert set(nearest[:need]) <= kept
    # A capped scene pads beside a full one (as a training batch does).
    batch = pad_scenes([limited, scene])
    assert batch["agent_size"].shape[:2] == (2, scene.num_agents)
    np.testing.assert_array_equal(batch["agent_size"][0, :cap], limited.agent_size)


def test_a_resumed_fit_shuffles_the_epoch_it_resumes_at(generated_av2_root: Path, tmp_path: Path, monkeypatch):
    """Each process of a run starts with ``seed_everything(seed)``; the fit loop calls the sampler's ``set_epoch``
    before each epoch. A run resumed at epoch 1 (a new process and loader) must shuffle as the uninterrupted run's
    epoch 1, not replay epoch 0's order (the shuffle drew from the global RNG, which only the seed sets), as
    Lightning's own DDP sampler does: the permutation of epoch e is drawn with ``seed + e``."""
    from lightning.pytorch import seed_everything

    monkeypatch.setenv("PL_GLOBAL_SEED", "3")  # seed_everything sets it; restored for the tests after this one

    def loader():
        seed_everything(3, verbose=False)  # what `vrd fit` does first (seed_everything: 3 in its config)
        dm = Av2DataModule(str(generated_av2_root), cache_dir=str(tmp_path / "cache"), preprocess_workers=1,
                           num_workers=0)
        dm.setup("fit")
        return dm.train_dataloader()

    run = loader()
    epoch0, epoch1 = epoch_draws(run, 0), epoch_draws(run, 1)
    assert epoch0 != epoch1
    assert epoch_draws(loader(), 1) == epoch1  # resumed at epoch 1
    assert epoch_draws(run, 0) == epoch0  # a function of the seed and the epoch only
    num_scenes = len(run.dataset)
    assert epoch1 == torch.randperm(num_scenes, generator=torch.Generator().manual_seed(3 + 1)).tolist()



def test_a_resumed_training_loader_goes_on_with_the_next_batch_of_its_epoch(generated_av2_root, tmp_path, monkeypatch):
    """`vrd fit --ckpt_path last` from a checkpoint saved mid-epoch (``ModelCheckpoint(every_n_train_steps=N)``):
    Lightning loads the training loader's saved state, makes the epoch's iterator, then sets the sampler's epoch. The
    loader goes on with the batch the uninterrupted fit took next, where a plain DataLoader started the epoch over;
    a checkpoint of an epoch's end resumes at the next epoch's first batch. With a worker process too, which draws
    its indices as soon as its iterator is made: before, a resumed fit with workers drew epoch 0's order."""
    from lightning.fabric.utilities.data import _set_sampler_epoch

    monkeypatch.setenv("PL_GLOBAL_SEED", "3")  # what seed_everything(3) sets

    def loader(workers: int):
        dm = Av2DataModule(str(generated_av2_root), cache_dir=str(tmp_path / "cache"), preprocess_workers=1,
                           num_workers=workers, batch_size=4)  # fmt: skip
        dm.setup("fit")
        return dm.train_dataloader()

    reference = loader(0)
    order = torch.randperm(len(reference.dataset), generator=torch.Generator().manual_seed(3 + 1)).tolist()
    epoch1 = batches_of([reference.dataset[i].scenario_id for i in order], 4)
    assert len(epoch1) > 3
    assert resumed_batches(loader(1), None, 1) == epoch1  # no saved state: the whole epoch, epoch 1's
    assert resumed_batches(loader(1), {"epoch": 1, "batches": 2}, 1) == epoch1[2:]
    assert resumed_batches(loader(0), {"epoch": 1, "batches": 2}, 1) == epoch1[2:]
    assert resumed_batches(loader(0), {"epoch": 0, "batches": len(epoch1)}, 1) == epoch1  # at epoch 0's end
    # The state saved counts the batches given in the epoch, those skipped on a resume included.
    _set_sampler_epoch(reference, 1)
    batches = iter(reference)
    next(batches), next(batches)
    assert reference.state_dict() == {"epoch": 1, "batches": 2}
    assert resumed_batches(reference, reference.state_dict(), 1) == epoch1[2:]
    assert reference.state_dict() == {"epoch": 1, "batches": len(epoch1)}

MAP_CONTENT = {
    # Once "malformed map content: IndexError: index 0 is out of bounds for axis 0 with size 0" (in the extractor).
    "empty boundary": (lambda m: m["lane_segments"]["7"].update(right_lane_boundary=[]),
                       ("lane_segments", "7", "right_lane_boundary"), "has no points"),
    "string x": (lambda m: m["lane_segments"]["7"]["left_lane_boundary"][2].update(x="a"),
                 ("lane_segments", "7", "left_lane_boundary", 2, "x"), "is 'a', not a number"),
    # Python's json reads NaN (orjson refuses it as no JSON).
    "nan y": (lambda m: m["pedestrian_crossings"]["9"]["edge1"][1].update(y=float("nan")),
              ("pedestrian_crossings", "9", "edge1", 1, "y"), "is nan, not a finite number"),
    "no lane_type": (lambda m: m["lane_segments"]["7"].pop("lane_type"), ("lane_segments", "7"), "has no 'lane_type'"),
    "unknown mark type": (lambda m: m["lane_segments"]["7"].update(left_lane_mark_type="GLITTER"),
                          ("lane_segments", "7"), "'GLITTER' is not a valid LaneMarkType"),
    "two-point area": (lambda m: m["drivable_areas"]["3"].update(area_boundary=m["drivable_areas"]["3"]["area_boundary"][:2]),
                       ("drivable_areas", "3", "area_boundary"), "has 2 point(s); at least 3 are needed"),
    "duplicate id": (lambda m: m["pedestrian_crossings"].update({"10": {**m["pedestrian_crossings"]["9"]}}),
                     ("pedestrian_crossings", "10", "id"), "9 is also the id of entry '9'"),
}


@pytest.mark.parametrize("fast", [True, False])
@pytest.mark.parametrize("case", sorted(MAP_CONTENT))
def test_malformed_map_content_names_the_entry_field_and_point(tmp_path: Path, case: str, fast: bool):
    """Map content that is not as AV2 writes it is a MapContentError located in the JSON (section, entry key,
    field, point, coordinate), with either parser, said without a Python exception's name."""
    edit, loc, detail = MAP_CONTENT[case]
    path = _map_json(tmp_path / "log_map_archive_s.json", edit)
    if fast and case == "nan y" and av2_extractor.HAVE_ORJSON:  # orjson refuses it as text, at its position
        with pytest.raises(DataError) as info:
            load_static_map(path, fast=fast)
        at = path.read_text().index("NaN")
        assert info.value.problem == (f"cannot read the map JSON (truncated or corrupt?): unexpected character, "
                                      f"expected a JSON value: line 1 column {at + 1} (char {at}) "
                                      f"(NaN and Infinity are not JSON numbers)")
        return
    with pytest.raises(av2_extractor.MapContentError) as info:
        load_static_map(path, fast=fast)
    assert (info.value.path, info.value.loc, info.value.detail) == (str(path), loc, detail)
    assert info.value.problem == f"{'.'.join(map(str, loc))}: {detail}"
    copy = pickle.loads(pickle.dumps(info.value))  # it crosses the preprocessing pool's processes
    assert (type(copy), copy.loc, copy.detail, str(copy)) == (type(info.value), loc, detail, str(info.value))


def test_a_data_root_one_folder_above_the_dataset_names_the_nested_root(tmp_path):
    """data_root DIR for DIR/av2/train/<id>/ (an unzip's folder): "no scenarios found" did not say where they were."""
    root = tmp_path / "DIR"
    (root / "av2" / "train" / "0000").mkdir(parents=True)
    (root / "maps_only").mkdir()

    def problem() -> str:
        with pytest.raises(DataError) as info:
            Av2DataModule(str(root), cache_dir=str(tmp_path / "cache")).check_split_exists("train")
        return info.value.problem

    assert problem() == (
        "no scenarios found for split 'train' (--data.train_split is 'train'; is --data.data_root an Av2DataModule "
        f"dataset?); did you mean data_root {root / 'av2'} (it holds train/)?"
    )
    (root / "av2_copy" / "train").mkdir(parents=True)  # two candidates: which is meant is unknown
    assert "did you mean" not in problem()
    root = root / "av2" / "train"  # one folder too deep
    assert problem().endswith(f"; did you mean data_root {root.parent} (data_root is its train/ folder)?")
