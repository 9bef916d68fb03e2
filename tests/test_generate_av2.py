"""The AV2 generator on SUMO traffic: files load with av2's own readers, and the traffic has something to learn."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from av2.datasets.motion_forecasting import scenario_serialization as av2_serialization
from av2.datasets.motion_forecasting.data_schema import TrackCategory
from av2.map.map_api import ArgoverseStaticMap

from datamodules.generate.av2_format import (
    NUM_STEPS,
    PRESENT_INDEX,
    build_scenario,
    generate_av2_dataset,
    serialize_scenario_parquet,
)

NUM_SCENARIOS = 6
SEED = 7


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("av2_synthetic")
    summary = generate_av2_dataset(out, NUM_SCENARIOS, SEED, num_workers=1, progress=False)
    assert summary["written"] == NUM_SCENARIOS and summary["skipped"] == 0
    return out


def _scenario_dirs(root: Path) -> list[Path]:
    return sorted(p for p in root.glob("*/*") if p.is_dir())


def _load(folder: Path):
    scenario = av2_serialization.load_argoverse_scenario_parquet(next(folder.glob("scenario_*.parquet")))
    static_map = ArgoverseStaticMap.from_json(next(folder.glob("log_map_archive_*.json")))
    return scenario, static_map


def test_layout_and_splits(dataset: Path):
    dirs = _scenario_dirs(dataset)
    assert len(dirs) == NUM_SCENARIOS
    assert {d.parent.name for d in dirs} <= {"train", "val", "test"}
    for d in dirs:
        assert (d / f"scenario_{d.name}.parquet").is_file()
        assert (d / f"log_map_archive_{d.name}.json").is_file()
        assert not list(d.glob("*.tmp*"))


def test_scenarios_load_with_av2_and_follow_its_conventions(dataset: Path):
    for folder in _scenario_dirs(dataset):
        scenario, _ = _load(folder)
        assert scenario.scenario_id == folder.name
        assert len(scenario.timestamps_ns) == NUM_STEPS
        assert np.allclose(np.diff(scenario.timestamps_ns), 1e8)
        # As in the official release, the test split stops at the present.
        last_step = PRESENT_INDEX if folder.parent.name == "test" else NUM_STEPS - 1
        assert max(s.timestep for t in scenario.tracks for s in t.object_states) == last_step
        focal = [t for t in scenario.tracks if t.category == TrackCategory.FOCAL_TRACK]
        assert len(focal) == 1 and focal[0].track_id == scenario.focal_track_id != "AV"
        assert [s.timestep for s in focal[0].object_states] == list(range(last_step + 1))
        av = [t for t in scenario.tracks if t.track_id == "AV"]
        assert len(av) == 1 and [s.timestep for s in av[0].object_states] == list(range(last_step + 1))
        for track in scenario.tracks:
            for state in track.object_states:
                assert state.observed == (state.timestep <= PRESENT_INDEX)
        # Agents appear and leave: some tracks are not observed over all steps.
        assert any(len(t.object_states) < NUM_STEPS for t in scenario.tracks)
        assert all(t.track_id == "AV" or t.track_id.isdigit() for t in scenario.tracks)
        # City-like coordinates: far from the origin.
        assert np.linalg.norm(np.array(av[0].object_states[0].position)) > 100.0


def test_maps_load_and_lane_graph_is_consistent(dataset: Path):
    for folder in _scenario_dirs(dataset):
        scenario, static_map = _load(folder)
        lane_ids = set(static_map.vector_lane_segments)
        assert len(lane_ids) > 5 and static_map.vector_pedestrian_crossings
        for lane in static_map.vector_lane_segments.values():
            assert set(lane.successors) <= lane_ids and set(lane.predecessors) <= lane_ids
            for neighbor in (lane.left_neighbor_id, lane.right_neighbor_id):
                assert neighbor is None or neighbor in lane_ids
            assert static_map.get_lane_segment_centerline(lane.id).shape[1] == 3
        av = next(t for t in scenario.tracks if t.track_id == "AV")
        nearby = static_map.get_nearby_lane_segments(np.array(av.object_states[PRESENT_INDEX].position), 10.0)
        assert nearby
        # A successor starts where its lane ends (within SUMO's junction shapes, 0.76 m at most on these maps): the
        # graph joins lanes that meet, not lanes by id alone.
        joins = [(lane, static_map.vector_lane_segments[s]) for lane in static_map.vector_lane_segments.values()
                 for s in lane.successors]  # fmt: skip
        assert joins
        for lane, successor in joins:
            for side in ("left_lane_boundary", "right_lane_boundary"):
                gap = np.linalg.norm(getattr(lane, side).xyz[-1, :2] - getattr(successor, side).xyz[0, :2])
                assert gap < 1.0, (folder.name, lane.id, successor.id, side, gap)
        assert any(lane.is_intersection for lane in static_map.vector_lane_segments.values())


def test_lanes_are_cut_into_av2_sized_segments(dataset: Path):
    """README: the writer cuts SUMO's lanes (whole edges, hundreds of metres on the highway networks) into
    AV2-sized segments, at most ``LANE_SEGMENT_M`` (25 m) of centerline each, about as long as one another."""
    from datamodules.generate.av2_format import LANE_SEGMENT_M

    lengths = []
    for folder in _scenario_dirs(dataset):
        _, static_map = _load(folder)
        for lane in static_map.vector_lane_segments.values():
            centerline = static_map.get_lane_segment_centerline(lane.id)[:, :2]
            lengths.append(np.linalg.norm(np.diff(centerline, axis=0), axis=1).sum())
    assert LANE_SEGMENT_M == 25.0 and max(lengths) <= LANE_SEGMENT_M + 1.0  # av2's resampled centerline: a bit off
    assert np.median(lengths) > 0.5 * LANE_SEGMENT_M


def test_several_object_types(dataset: Path):
    types = set()
    for folder in _scenario_dirs(dataset):
        scenario, _ = _load(folder)
        types |= {track.object_type.value for track in scenario.tracks}
    assert {"vehicle", "pedestrian", "cyclist"} <= types


def test_every_track_is_within_the_sensor_range_of_its_own_av(dataset: Path):
    """README: each scene has its own AV, and the writer keeps what a 100 m sensor range sees (tracker noise, a
    0.05 m standard deviation, may carry a point a few centimetres past it), with track dropouts."""
    import pandas as pd

    av_paths, dropouts = [], 0
    for folder in _scenario_dirs(dataset):
        frame = pd.read_parquet(next(folder.glob("scenario_*.parquet")))
        av = frame[frame.track_id == "AV"].set_index("timestep")[["position_x", "position_y"]]
        assert len(av) == NUM_STEPS  # the AV is seen at every step
        others = frame[frame.track_id != "AV"].merge(av, left_on="timestep", right_index=True, suffixes=("", "_av"))
        distance = np.hypot(others.position_x - others.position_x_av, others.position_y - others.position_y_av)
        assert len(others) and distance.max() <= 100.0 + 0.5, folder.name
        av_paths.append(av.to_numpy())
        # track dropouts: a track unseen for some steps while well inside the range on both sides of its gap
        others = others.assign(distance=distance).sort_values(["track_id", "timestep"])
        for _, track in others.groupby("track_id"):
            gap = np.flatnonzero(np.diff(track.timestep.to_numpy()) > 1)
            dropouts += int(any(track.distance.iloc[i] < 90.0 and track.distance.iloc[i + 1] < 90.0 for i in gap))
    assert dropouts > 0
    # no two scenes share an AV over the same steps (the scenes of one window each take another vehicle)
    for i in range(len(av_paths)):
        for j in range(i):
            assert not np.allclose(av_paths[i] - av_paths[i][0], av_paths[j] - av_paths[j][0], atol=0.01), (i, j)


def test_vehicles_drive_on_lanes(dataset: Path):
    distances = []
    for folder in _scenario_dirs(dataset)[:3]:
        scenario, static_map = _load(folder)
        centerlines = np.concatenate(
            [static_map.get_lane_segment_centerline(i)[:, :2] for i in static_map.vector_lane_segments]
        )
        for track in scenario.tracks:
            if track.object_type.value == "vehicle":
                xy = np.array([s.position for s in track.object_states[::10]])
                d = np.linalg.norm(xy[:, None, :] - centerlines[None, :, :], axis=2).min(axis=1)
                distances.extend(d.tolist())
    assert np.median(distances) < 1.0


def test_motion_is_not_constant_velocity(dataset: Path):
    yaw_rates, speed_ranges = [], []
    for folder in _scenario_dirs(dataset):
        scenario, _ = _load(folder)
        for track in scenario.tracks:
            if track.object_type.value != "vehicle" or len(track.object_states) < 50:
                continue
            heading = np.unwrap([s.heading for s in track.object_states])
            speed = np.linalg.norm([s.velocity for s in track.object_states], axis=1)
            yaw_rates.append(np.abs(np.diff(heading)).max() * 10.0)
            speed_ranges.append(speed.max() - speed.min())
    assert max(yaw_rates) > 0.3  # rad/s: somebody turns
    assert sum(r > 4.0 for r in speed_ranges) >= 3  # m/s: several brake or accelerate


def test_determinism_and_resume(dataset: Path, tmp_path: Path):
    again = tmp_path / "again"
    generate_av2_dataset(again, 2, SEED, num_workers=1, progress=False)
    first = {d.name: d for d in _scenario_dirs(dataset)}
    for d in _scenario_dirs(again):
        # Scenario i depends only on (seed, i), not on how many are generated: the files are byte-identical.
        assert d.name in first
        for name in (f"scenario_{d.name}.parquet", f"log_map_archive_{d.name}.json"):
            assert (d / name).read_bytes() == (first[d.name] / name).read_bytes()
    other = build_scenario(SEED + 1, 0)[0]
    assert other.scenario_id not in first
    summary = generate_av2_dataset(again, 2, SEED, num_workers=1, progress=False)
    assert summary["written"] == 0 and summary["skipped"] == 2


def test_a_resumed_generation_removes_only_the_temp_files_of_dead_writers(tmp_path: Path):
    """Writing a scenario first removed every ``*.tmp*`` file of its folder: the temp file of a live writer (a second
    `vrd generate` into the same folder, whose rename then failed) and a file of the user's of such a name went too.
    Now only the temp files of dead writers go (:func:`datamodules.scene.remove_stale_temp_files`, the rule of every
    atomic writer of the project)."""
    import subprocess
    import sys

    from datamodules.scene import _writer_tag

    generate_av2_dataset(tmp_path, 1, SEED, num_workers=1, progress=False)
    (folder,) = _scenario_dirs(tmp_path)
    parquet = next(folder.glob("scenario_*.parquet"))
    complete = parquet.read_bytes()
    parquet.unlink()  # what a kill before the scenario's parquet left
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    killed = folder / f".{parquet.name}.{_writer_tag().rsplit('-', 1)[0]}-{int(dead.stdout)}.abc123.tmp"
    live = folder / f".{parquet.name}.{_writer_tag()}.def456.tmp"  # this process: a live writer
    mine = folder / "notes.tmp.txt"
    for path in (killed, live, mine):
        path.write_bytes(b"kept?")
    summary = generate_av2_dataset(tmp_path, 1, SEED, num_workers=1, progress=False)
    assert summary["written"] == 1 and parquet.read_bytes() == complete
    assert not killed.exists() and live.read_bytes() == b"kept?" and mine.read_bytes() == b"kept?"


def test_reading_a_generation_that_did_not_finish_warns_until_it_is_finished(tmp_path: Path, monkeypatch, caplog):
    """A `vrd generate` killed mid-way leaves whole scenarios, but fewer than its settings ask for, and a DataModule
    read them as if they were the dataset. Now the generator writes generation.json last, and a DataModule on a
    generated folder without one warns, naming the folder and what to run; once a rerun finishes it, no warning."""
    from datamodules import av2_datamodule
    from datamodules.generate import av2_format

    real_write_run = av2_format._write_run

    def killed_after_the_first_run(task):
        real_write_run(task)
        raise KeyboardInterrupt

    monkeypatch.setattr(av2_format, "_write_run", killed_after_the_first_run)
    with pytest.raises(KeyboardInterrupt):
        generate_av2_dataset(tmp_path / "data", 1, SEED, num_workers=1, progress=False)
    monkeypatch.undo()
    ((split, _),) = [(d.parent.name, d) for d in _scenario_dirs(tmp_path / "data")]

    def warnings_of_a_read() -> list[str]:
        caplog.clear()
        datamodule = av2_datamodule.Av2DataModule(str(tmp_path / "data"), cache_dir=str(tmp_path / "cache"),
                                                  preprocess_workers=1)  # fmt: skip
        assert len(datamodule.scene_files(split)) == 1
        return [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]

    assert warnings_of_a_read() == [
        f"{tmp_path / 'data'} was generated by a `vrd generate av2` that did not finish (killed?): it holds part of "
        f'the data of its generator.json ({{"generator": "av2", "num_scenarios": 1, "seed": {SEED}, '
        f'"split_fractions": [0.7, 0.15, 0.15]}}), and no generation.json; run that `vrd generate` into it again to '
        f"finish it (what is complete is kept; an AV2 folder generated before generators wrote generation.json gets "
        f"it so, in seconds)"
    ]
    assert generate_av2_dataset(tmp_path / "data", 1, SEED, num_workers=1, progress=False)["skipped"] == 1
    assert warnings_of_a_read() == []


def test_fast_serializer_writes_what_av2_writes(tmp_path: Path):
    scenario, _ = build_scenario(SEED, 3)
    av2_serialization.serialize_argoverse_scenario_parquet(tmp_path / "a.parquet", scenario)
    serialize_scenario_parquet(tmp_path / "b.parquet", scenario)
    assert (tmp_path / "a.parquet").read_bytes() == (tmp_path / "b.parquet").read_bytes()


def test_parallel_workers_match_serial(dataset: Path, tmp_path: Path):
    generate_av2_dataset(tmp_path, 2, SEED, num_workers=2, progress=False)
    first = {d.name: d for d in _scenario_dirs(dataset)}
    for d in _scenario_dirs(tmp_path):
        a = (d / f"scenario_{d.name}.parquet").read_bytes()
        assert a == (first[d.name] / f"scenario_{d.name}.parquet").read_bytes()




def test_the_folder_records_what_generated_it(dataset: Path):
    import json

    marker = json.loads((dataset / "generator.json").read_text())
    assert marker == {"generator": "av2", "num_scenarios": NUM_SCENARIOS, "seed": SEED,
                      "split_fractions": [0.7, 0.15, 0.15]}  # fmt: skip


@pytest.mark.parametrize("num_scenarios, seed, difference", [
    (NUM_SCENARIOS, SEED + 1, f"seed {SEED} there, {SEED + 1} now"),
    # Same seed, more scenarios: the split of a scenario depends on the count, so some would land in two splits.
    (2 * NUM_SCENARIOS, SEED, f"num_scenarios {NUM_SCENARIOS} there, {2 * NUM_SCENARIOS} now"),
])  # fmt: skip
def test_generating_into_a_folder_of_other_settings_is_refused(dataset: Path, num_scenarios, seed, difference, capsys):
    from vrd_lightning.cli import main as vrd_main

    before = sorted(p.relative_to(dataset) for p in dataset.rglob("*"))
    with pytest.raises(SystemExit) as caught:
        vrd_main(["generate", "av2", "--out", str(dataset), "--num-scenarios", str(num_scenarios), "--seed", str(seed),
                  "--workers", "1"])  # fmt: skip
    assert caught.value.code == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith(f"vrd generate: error: {dataset}: holds data generated with other settings ({difference}; ")
    assert (f'there {{"generator": "av2", "num_scenarios": {NUM_SCENARIOS}, "seed": {SEED}, "split_fractions": '
            f'[0.7, 0.15, 0.15]}}, now {{"generator": "av2", "num_scenarios": {num_scenarios}, "seed": {seed}, ') in line
    assert line.endswith(f"generate into another folder (--out), or delete {dataset} to generate it anew")
    assert sorted(p.relative_to(dataset) for p in dataset.rglob("*")) == before  # nothing written


def test_an_unreadable_generator_marker_is_a_clear_error(tmp_path: Path, capsys):
    from vrd_lightning.cli import main as vrd_main

    (tmp_path / "generator.json").write_text("{not json")
    with pytest.raises(SystemExit) as caught:
        vrd_main(["generate", "av2", "--out", str(tmp_path), "--num-scenarios", "2", "--workers", "1"])
    assert caught.value.code == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith(f"vrd generate: error: {tmp_path / 'generator.json'}: unreadable generator settings (")
    assert line.endswith(f"generate into another folder, or delete {tmp_path} to generate it anew")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["generator.json"]


def test_a_generator_marker_after_a_byte_order_mark_is_read(tmp_path: Path):
    """A generator.json saved again by an editor that writes a UTF-8 byte-order mark (Notepad) was "unreadable
    generator settings (Unexpected UTF-8 BOM ...)"; it is read as without the mark (RFC 8259 8.1), as a map is."""
    from datamodules.generate.provenance import GENERATOR_FILE, claim_folder
    from datamodules.json_text import UTF8_BOM

    settings = {"generator": "av2", "num_scenarios": 2, "seed": 0}
    assert claim_folder(tmp_path, settings)
    marker = tmp_path / GENERATOR_FILE
    marker.write_bytes(UTF8_BOM + marker.read_bytes())
    assert claim_folder(tmp_path, settings) is False  # the same settings: the folder is this dataset's


@pytest.mark.parametrize("case", ["no scenarios", "negative scenarios", "out is a file", "out under a file"])
def test_bad_generate_av2_arguments_are_usage_errors_naming_the_argument(case, tmp_path: Path, capsys):
    """`--num-scenarios -3` was a numpy ValueError traceback and `--num-scenarios 0` wrote an empty dataset
    (exit 0); an `--out` that is a file (or under one) was a FileExistsError traceback."""
    from vrd_lightning.cli import main as vrd_main

    a_file = tmp_path / "notes.txt"
    a_file.write_text("mine")
    flags, message = {
        "no scenarios": (["--out", str(tmp_path / "d"), "--num-scenarios", "0"],
                         "argument --num-scenarios: must be positive, got '0'"),
        "negative scenarios": (["--out", str(tmp_path / "d"), "--num-scenarios", "-3"],
                               "argument --num-scenarios: must be positive, got '-3'"),
        "out is a file": (["--out", str(a_file)], f"argument --out: {a_file} is a file, not a folder"),
        "out under a file": (["--out", str(a_file / "d")], f"argument --out: {a_file / 'd'} is under {a_file}, which "
                                                           f"is a file"),
    }[case]  # fmt: skip
    with pytest.raises(SystemExit) as caught:
        vrd_main(["generate", "av2", *flags, "--workers", "1"])
    assert caught.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == f"vrd generate av2: error: {message}"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"] and a_file.read_text() == "mine"
