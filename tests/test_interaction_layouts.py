"""INTERACTION's folder layouts and file forms as users' downloads hold them (``shared/data/INTERACTION_FORMAT.md``):
the test set alone, the conditional test set, both layouts in one root (as ``vrd generate interaction`` writes them),
copies and misnamed files, the ``.osm_xy`` maps, track ids written as floats. Each is read, or refused naming the
folder or file and what was expected.

The fixtures are :mod:`tests.drone_files`' hand-made files and the project's generator.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import polars as pl
import pytest

import drone_files as files
from datamodules.errors import DataError, NoSourcesError

TEST_FOLDER, CONDITIONAL = "test_multi-agent", "test_conditional-multi-agent"
CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _datamodule(root: Path, tmp_path: Path, **kwargs):
    from datamodules.interaction_datamodule import InteractionDataModule

    return InteractionDataModule(str(root), cache_dir=str(tmp_path / "cache"), preprocess_workers=1, horizon_s=3.0,
                                 **kwargs)  # fmt: skip


def _test_set_alone(root: Path, num_cases: int = 2) -> Path:
    """``test_multi-agent/`` and ``maps/`` alone: a download of the test set."""
    files.write_interaction_cases(root, num_cases=num_cases)
    for folder in ("train", "val"):
        shutil.rmtree(root / folder)
    return root


def test_a_download_of_the_test_set_alone_is_read_as_cases(tmp_path):
    """``test_multi-agent/`` without ``train/`` or ``val/`` (what `vrd predict` reads) was refused by the layout
    detection: "neither recorded_trackfiles/ (full recordings) nor train/ or val/ (cases) is here"."""
    from datamodules.scene import SceneArrays

    root = _test_set_alone(tmp_path / "test_only", num_cases=3)
    dm = _datamodule(root, tmp_path)
    assert dm.layout == "cases"
    scenes = [SceneArrays.load(f) for f in dm.scene_files("test")]
    # One scene per case of the file, ego its interesting_agent (track 1), scored its track_to_predict (1 and 2).
    assert [s.scenario_id for s in scenes] == [f"interaction-{files.SCENARIO}-case{c:06d}" for c in (1, 2, 3)]
    for scene in scenes:
        assert not scene.has_future
        assert list(scene.track_ids[scene.scored_mask]) == ["1", "2"]
        assert scene.track_ids[scene.ego_index] == "1"


def _recording_rows(folder: Path) -> pl.DataFrame:
    """A generated recording's vehicle and pedestrian rows (layout A, the simulation's states as the generator
    writes them), read with polars; ``recording_track`` is the file's id (``P1`` for a pedestrian)."""
    parts = [pl.read_csv(folder / "vehicle_tracks_000.csv", infer_schema=False)]
    if (folder / "pedestrian_tracks_000.csv").exists():
        parts.append(pl.read_csv(folder / "pedestrian_tracks_000.csv", infer_schema=False))
    columns = ["track_id", "frame_id", "agent_type", "x", "y", "vx", "vy"]
    return pl.concat([p.select(columns) for p in parts]).rename({"track_id": "recording_track"}).with_columns(
        pl.col("frame_id").cast(pl.Int64))


def _case_window(case: pl.DataFrame, recording: pl.DataFrame) -> pl.DataFrame:
    """``case``'s rows joined to the recording's rows they were cut from: the recording frame is the case's frame
    plus the case's start, found from its first row's position and velocity (unique in the recording)."""
    first = case.row(0, named=True)
    keys = ["x", "y", "vx", "vy"]
    start = recording.filter(*[pl.col(k) == first[k] for k in keys])["frame_id"] - int(first["frame_id"])
    assert start.len() == 1, start
    return case.with_columns(frame_id=pl.col("frame_id").cast(pl.Int64) + start[0]).join(
        recording, on=["frame_id", *keys], how="left").with_columns(start=pl.lit(start[0]))


def test_vrd_predict_forecasts_the_generated_test_cases(tmp_path):
    """`vrd generate interaction` wrote train/ and val/ cases but no test_multi-agent/, so `vrd predict` had no
    INTERACTION test case to read. Now each test case is its 10 observed frames of the simulated traffic, as the
    recording (layout A) holds them, with track_to_predict the agents observed at the present and over the 3 s
    future, and one interesting_agent (a car observed over all 40 frames); `vrd predict` forecasts each case, its
    scored agents those marked, ConstantVelocity's forecasts the file's present rows carried on."""
    from vrd_lightning.cli import main as vrd_main

    root = tmp_path / "generated"
    # 60 s: 15 cases, the last 2 of them test cases.
    vrd_main(["generate", "interaction", "--out", str(root), "--num-recordings", "1", "--seed", "0",
              "--duration-s", "60", "--workers", "1"])  # fmt: skip
    [path] = sorted((root / TEST_FOLDER).glob("*_obs.csv"))
    scenario = path.name[: -len("_obs.csv")]
    cases = pl.read_csv(path, infer_schema=False)
    assert cases.columns == ["case_id", "track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", "vx", "vy",
                             "psi_rad", "length", "width", "track_to_predict", "interesting_agent"]  # fmt: skip
    assert cases["case_id"].unique(maintain_order=True).to_list() == ["1.000", "2.000"]
    assert set(cases["frame_id"].cast(pl.Int64)) == set(range(1, 11))  # the observed frames alone
    recording = _recording_rows(root / "recorded_trackfiles" / scenario)
    frames = recording.group_by("recording_track").agg(pl.col("frame_id"))
    frames = dict(zip(frames["recording_track"], (set(f) for f in frames["frame_id"])))
    for (case_id,), case in cases.group_by("case_id", maintain_order=True):
        joined = _case_window(case, recording)
        start = joined["start"][0]
        # Every row is the recording's, and each case track one recording track (a pedestrian's P<n> is one).
        assert joined["recording_track"].null_count() == 0
        pairs = joined.select("track_id", "recording_track").unique()
        assert pairs["track_id"].is_unique().all() and pairs["recording_track"].is_unique().all()
        assert (joined["agent_type"] == joined["agent_type_right"]).all()
        # ... and every agent the recording has in the observed frames is in the case.
        observed = recording.filter(pl.col("frame_id").is_between(start + 1, start + 10))
        assert joined.height == observed.height
        for (track,), rows in joined.group_by("recording_track"):
            marks = rows.select(pl.col("track_to_predict", "interesting_agent").unique().cast(pl.Float64))
            assert marks.height == 1, marks
            to_predict, interesting = marks.row(0)
            assert to_predict == float(set(range(start + 10, start + 41)) <= frames[track])
            if interesting:
                assert not track.startswith("P") and set(range(start + 1, start + 41)) <= frames[track]
        assert case.filter(pl.col("interesting_agent") == "1.000")["track_id"].n_unique() == 1, case_id

    out = tmp_path / "forecasts.jsonl"
    vrd_main(["predict", "--config", str(CONFIGS / "interaction_cases.yaml"), "--model=ConstantVelocity",
              "--data.data_root", str(root), "--data.cache_dir", str(tmp_path / "cache"), "--data.num_workers", "0",
              "--data.preprocess_workers", "1", "--trainer.logger", "false", "--trainer.enable_progress_bar", "false",
              "--trainer.default_root_dir", str(tmp_path / "run"), "--predictions_out", str(out)])  # fmt: skip
    forecasts = pl.DataFrame([json.loads(line) for line in out.read_text().splitlines()[1:]])
    marked = cases.filter(pl.col("track_to_predict") == "1.000").with_columns(
        scenario_id=pl.format(f"interaction-{scenario}-case{{}}", pl.col("case_id").cast(pl.Float64).cast(pl.Int64)
                              .cast(pl.Utf8).str.zfill(6)))  # fmt: skip
    scored = forecasts.filter(pl.col("scored"))
    # One group per case, its scored tracks its track_to_predict ones.
    assert sorted(forecasts["scenario_id"].unique()) == sorted(marked["scenario_id"].unique())
    by_case = lambda table: {k: set(v) for k, v in table.group_by("scenario_id").agg("track_id").iter_rows()}  # noqa: E731
    assert by_case(scored) == by_case(marked)
    # Constant velocity from the file's present (frame 10) row.
    present = marked.filter(pl.col("frame_id") == "10").select(
        "scenario_id", "track_id", *[pl.col(c).cast(pl.Float64).alias(f"{c}0") for c in ("x", "y", "vx", "vy")])
    joined = scored.join(present, on=["scenario_id", "track_id"])
    assert joined.height == scored.height == present.height * 30
    np.testing.assert_allclose(joined["x"], joined["x0"] + joined["vx0"] * joined["time_s"], atol=1e-4)
    np.testing.assert_allclose(joined["y"], joined["y0"] + joined["vy0"] * joined["time_s"], atol=1e-4)


def test_a_root_of_both_layouts_is_refused_naming_both(generated_drone_root, tmp_path):
    """The generator writes both layouts into one folder (as a user who unzips both downloads into one root gets):
    ``layout: auto`` read the recordings without a word, though the user may have meant the cases."""
    root = generated_drone_root("interaction")
    with pytest.raises(DataError) as info:
        _datamodule(root, tmp_path)
    assert info.value.path == str(root)
    assert info.value.problem == (
        "holds both INTERACTION layouts: recorded_trackfiles/ (full recordings, layout 'recordings') and train/ and "
        "val/ and test_multi-agent/ (the challenge's cases, layout 'cases'); set --data.layout to 'recordings' or 'cases' "
        "(configs/interaction.yaml and configs/interaction_cases.yaml set it), or point --data.data_root at a folder "
        "that holds one of them"
    )
    # The setting reads what it names.
    recordings = _datamodule(root, tmp_path, layout="recordings").list_sources("train")
    assert [Path(s.path).relative_to(root).parts[0] for s in recordings] == ["recorded_trackfiles"]
    cases = _datamodule(root, tmp_path, layout="cases").list_sources("train")
    assert [Path(s.path).relative_to(root).as_posix() for s in cases] == ["train/DR_USA_Roundabout_FT_train.csv"]


def test_two_downloads_side_by_side_name_both_roots(tmp_path):
    """``DIR/INTERACTION-Dataset-DR-v1_1/recorded_trackfiles`` beside ``DIR/INTERACTION-Dataset-DR-multi-v1_2/train``
    given as ``DIR``: two folders held "the layout", so the error gave no hint at all."""
    root = tmp_path / "DIR"
    (root / "INTERACTION-Dataset-DR-v1_1" / "recorded_trackfiles").mkdir(parents=True)
    (root / "INTERACTION-Dataset-DR-multi-v1_2" / "train").mkdir(parents=True)
    with pytest.raises(DataError) as info:
        _datamodule(root, tmp_path)
    assert info.value.problem == (
        "neither recorded_trackfiles/ (full recordings) nor train/, val/ or test_multi-agent/ (cases) is here; did you "
        f"mean data_root {root / 'INTERACTION-Dataset-DR-v1_1'} (full recordings) or "
        f"{root / 'INTERACTION-Dataset-DR-multi-v1_2'} (the challenge's cases)?"
    )


def test_the_conditional_test_set_alone_says_it_is_not_read(tmp_path):
    """``test_conditional-multi-agent/`` alone: its condition is unverified, so its cases are not read; the error
    said "neither ... is here", naming neither the folder nor why."""
    root = _test_set_alone(tmp_path / "conditional")
    (root / TEST_FOLDER).rename(root / CONDITIONAL)
    dm = _datamodule(root, tmp_path)
    assert dm.layout == "cases"
    with pytest.raises(NoSourcesError) as info:
        dm.check_split_exists("test")
    assert info.value.problem == (
        "no scenarios found for split 'test' (--data.predict_split is 'test'; is --data.data_root an "
        "InteractionDataModule dataset?); the test cases are read from test_multi-agent/<SCENARIO>_obs.csv; "
        "test_conditional-multi-agent/ is here, but its cases are not read: what they give as the condition is "
        "unverified (INTERACTION_FORMAT.md), and read as test_multi-agent/'s cases its rows would become observed or "
        "future frames without a word"
    )


@pytest.mark.parametrize("layout", ["recordings", "cases"])
def test_a_layout_set_to_the_other_one_names_what_the_root_holds(tmp_path, layout):
    """``layout: cases`` on a root of recordings (or the reverse) said "no scenarios found" alone."""
    if layout == "cases":
        root = files.write_interaction_recording(tmp_path / "r", 5.0)
        expected = "the train cases are read from train/<SCENARIO>_train.csv"
        held = "recorded_trackfiles/ (full recordings): set --data.layout 'recordings'"
    else:
        root = files.write_interaction_cases(tmp_path / "c", 1)
        expected = "the recordings are read from recorded_trackfiles/<SCENARIO>/vehicle_tracks_NNN.csv"
        held = "train/ and val/ and test_multi-agent/ (the challenge's cases): set --data.layout 'cases'"
    with pytest.raises(NoSourcesError) as info:
        _datamodule(root, tmp_path, layout=layout).check_split_exists("train")
    assert info.value.problem == (
        "no scenarios found for split 'train' (--data.train_split is 'train'; is --data.data_root an "
        f"InteractionDataModule dataset?); {expected}; it holds {held} to read them"
    )


def _test_file(root: Path) -> Path:
    return root / TEST_FOLDER / f"{files.SCENARIO}_obs.csv"


def test_a_test_case_with_frames_past_the_observed_ones_is_refused(tmp_path):
    """A test file whose cases hold more than their observed frames (a conditional test file's given future, copied
    into test_multi-agent/): the frames past them went into the scene's future, which a test scene masks, so they
    were thrown away without a word."""
    root = _test_set_alone(tmp_path / "t")
    path = _test_file(root)
    table = pd.read_csv(path)
    first_case = table[table.case_id == 1]
    # Case 1's ego (track 1) with one more frame, frame 11: inserted after its last row.
    ego_last = first_case[first_case.track_id == 1].index[-1]
    extra = table.loc[[ego_last]].assign(frame_id=11, timestamp_ms=1100)
    table = pd.concat([table.loc[:ego_last], extra, table.loc[ego_last + 1 :]], ignore_index=True)
    table.to_csv(path, index=False)
    row = ego_last + 1  # its data row index (0-based) in the edited file
    with pytest.raises(DataError) as info:
        _datamodule(root, tmp_path).scene_files("test")
    assert info.value.path == str(path)
    assert info.value.problem == (
        f"row {row + 1} (line {row + 2}): case 1 has a frame 10 frames after its first, past num_observed_frames (10); "
        "INTERACTION's test cases hold their 10 observed frames alone: set num_observed_frames to the file's "
        "(conditional test cases, of test_conditional-multi-agent/, are not read)"
    )


def test_num_observed_frames_beyond_the_test_cases_names_the_setting(tmp_path):
    """num_observed_frames 20 on the challenge's 10-frame test cases said that case 1's interesting_agent is not
    observed at its last observed frame, which named neither the setting nor the file's 10 frames."""
    root = _test_set_alone(tmp_path / "t")
    with pytest.raises(DataError) as info:
        _datamodule(root, tmp_path, num_observed_frames=20).scene_files("test")
    assert info.value.problem == (
        "row 1 (line 2): case 1 spans 10 frames, fewer than num_observed_frames (20), so it has no frame at the "
        "present; INTERACTION's test cases hold their 10 observed frames alone: set num_observed_frames to the file's "
        "(conditional test cases, of test_conditional-multi-agent/, are not read)"
    )


@pytest.mark.parametrize("copy", ["vehicle_tracks_000 (1).csv", "vehicle_tracks_0.csv", "pedestrian_tracks_00.csv"])
def test_a_copy_of_a_recordings_file_is_refused(tmp_path, copy):
    """A copy beside the file (``vehicle_tracks_000 (1).csv``) or the number written another way
    (``vehicle_tracks_0.csv``) was read as a recording of its own: the same frames twice, in two splits."""
    from datamodules.interaction_reader import recording_files

    root = files.write_interaction_recording(tmp_path / "i", duration_s=5.0)
    folder = root / "recorded_trackfiles" / files.SCENARIO
    kind = copy.split("_")[0]
    shutil.copy(folder / f"{kind}_tracks_000.csv", folder / copy)
    with pytest.raises(DataError) as info:
        recording_files(root)
    if "(" in copy:
        assert info.value.path == str(folder / copy)
        assert info.value.problem == (
            "its name is not vehicle_tracks_NNN.csv (NNN the recording's number, 000, 001, ...: "
            f"INTERACTION_FORMAT.md); rename it, or move it out of {files.SCENARIO}/ if it is a copy"
        )
    else:
        assert info.value.path == str(folder)
        assert info.value.problem == (
            f"recording 0 has 2 {kind} files ({', '.join(sorted([f'{kind}_tracks_000.csv', copy]))}); keep one "
            "(INTERACTION numbers its files 000, 001, ...)"
        )


def test_a_case_file_named_for_another_split_is_refused(tmp_path):
    """``X_val.csv`` in ``train/`` (or ``X_train (1).csv``) was left out without a word."""
    from datamodules.interaction_reader import case_files

    root = files.write_interaction_cases(tmp_path / "c", num_cases=1)
    misplaced = root / "train" / f"{files.SCENARIO}_val.csv"
    shutil.copy(root / "val" / f"{files.SCENARIO}_val.csv", misplaced)
    with pytest.raises(DataError) as info:
        case_files(root, "train")
    assert info.value.path == str(misplaced)
    assert info.value.problem == (
        "its name is not <SCENARIO>_train.csv, as the train files of train/ are named (INTERACTION_FORMAT.md); rename "
        "it, or move it out of train/"
    )
    assert [name for name, _ in case_files(root, "val")] == [files.SCENARIO]


def test_a_map_as_osm_xy_alone_is_named(tmp_path):
    """v1.2's ``maps/<SCENARIO>.osm_xy`` (local x/y, unverified) without the ``.osm``: the error listed the names
    looked for, not the file that is there."""
    from datamodules.interaction_reader import find_interaction_map

    root = files.write_interaction_cases(tmp_path / "c", num_cases=1)
    scenario = files.SCENARIO
    (root / "maps" / f"{scenario}.osm").rename(root / "maps" / f"{scenario}.osm_xy")
    with pytest.raises(DataError) as info:
        find_interaction_map(root / "maps", scenario)
    assert info.value.problem == (
        f"no map for scenario {scenario!r}: looked for ['{scenario}.osm']; {scenario}.osm_xy is here, but this reader "
        "reads the Lanelet2 .osm (lat/lon) alone: the .osm_xy's local x/y attributes are unverified "
        "(INTERACTION_FORMAT.md)"
    )


def test_a_train_file_with_the_test_columns_keeps_its_future(tmp_path):
    """A train file that also has track_to_predict and interesting_agent was read as a test file: its scenes had no
    future (has_future false, every future step masked), so training on them learnt nothing, without a word. Its
    marks are still the ego and the targets (those with their whole future)."""
    from datamodules.scene import SceneArrays

    root = files.write_interaction_cases(tmp_path / "c", num_cases=2)
    path = root / "train" / f"{files.SCENARIO}_train.csv"
    table = pd.read_csv(path)
    table["track_to_predict"] = (table.track_id == 2).astype(float)
    table["interesting_agent"] = (table.track_id == 3).astype(float)
    table.to_csv(path, index=False)
    scenes = [SceneArrays.load(f) for f in _datamodule(root, tmp_path).scene_files("train")]
    assert len(scenes) == 2
    for scene in scenes:
        assert scene.has_future
        assert scene.track_ids[scene.ego_index] == "3" and list(scene.track_ids[scene.scored_mask]) == ["2"]
        # Every agent is in all 40 frames of the case: its 30 future steps are the file's frames 11-40.
        np.testing.assert_array_equal(scene.agent_future_mask.sum(axis=1), [30, 30, 30])


@pytest.mark.parametrize("folder", ["train", TEST_FOLDER])
def test_a_folder_of_cases_given_to_another_datamodule_names_interaction(tmp_path, folder):
    """A root of the challenge's cases (its train/ and val/, or test_multi-agent/ alone) given to inD's DataModule
    said that data/ was not found, and no more: only recorded_trackfiles/ told an INTERACTION root."""
    from datamodules.ind_datamodule import InDDataModule

    root = files.write_interaction_cases(tmp_path / "c", num_cases=1)
    for other in {"train", "val", TEST_FOLDER} - {folder}:
        shutil.rmtree(root / other)
    with pytest.raises(DataError) as info:
        InDDataModule(str(root), cache_dir=str(tmp_path / "cache")).check_split_exists("train")
    assert info.value.problem == (
        "not found (expected data_root/data/XX_tracks.csv, ...); it looks like an INTERACTION dataset, but --data is "
        "InDDataModule"
    )


def test_a_test_folder_the_notes_do_not_describe_is_named(tmp_path):
    """``test_single-agent/`` (another release's test folder, which the format notes do not describe) in place of
    ``test_multi-agent/``: the split had "no scenarios found", naming neither folder."""
    root = files.write_interaction_cases(tmp_path / "c", num_cases=1)
    (root / TEST_FOLDER).rename(root / "test_single-agent")
    with pytest.raises(NoSourcesError) as info:
        _datamodule(root, tmp_path).check_split_exists("test")
    assert info.value.problem.endswith(
        "; the test cases are read from test_multi-agent/<SCENARIO>_obs.csv; test_single-agent/ is here, but "
        "INTERACTION_FORMAT.md describes no such test folder, so it is not read"
    )


@pytest.mark.parametrize("kind", ["vehicle", "case"])
def test_track_ids_written_as_floats_are_their_integers(tmp_path, kind):
    """track_id written as ``1.0`` (pandas writes an integer column that held a NaN so): the agents were named
    ``1.0``, vehicles lost their ids (numbered in order instead), and ``2.5`` was read as a track of its own."""
    from datamodules.interaction_reader import read_interaction_csv

    if kind == "vehicle":
        path = files.write_interaction_recording(tmp_path / "i", 5.0) / "recorded_trackfiles" / files.SCENARIO
        path = path / "vehicle_tracks_000.csv"
    else:
        path = files.write_interaction_cases(tmp_path / "c", num_cases=2) / "train" / f"{files.SCENARIO}_train.csv"
    clean = read_interaction_csv(path, kind)
    table = pd.read_csv(path)
    table.assign(track_id=table.track_id.astype(float)).to_csv(path, index=False)
    got = read_interaction_csv(path, kind)
    assert "1.0" in path.read_text()
    np.testing.assert_array_equal(got.name, clean.name)
    np.testing.assert_array_equal(got.track, clean.track)
    table = table.astype({"track_id": object})
    row = int(np.flatnonzero(table.track_id == 2)[0])
    table.loc[table.track_id == 2, "track_id"] = 2.5
    table.to_csv(path, index=False)
    with pytest.raises(DataError) as info:
        read_interaction_csv(path, kind)
    assert info.value.problem == f"row {row + 1} (line {row + 2}): track_id must be a whole number, got '2.5'"
    table.loc[table.track_id == 2.5, "track_id"] = "1e20"  # whole, but past the floats that hold integers exactly
    table.to_csv(path, index=False)
    with pytest.raises(DataError) as info:
        read_interaction_csv(path, kind)
    assert info.value.problem == (
        f"row {row + 1} (line {row + 2}): track_id is beyond +-2**53, past which the file's number is not read "
        "exactly, got '1e20'"
    )


def test_a_vehicle_id_past_int64_is_read_not_crashed_on(tmp_path):
    """A vehicle track_id of 20 digits crashed the read with an OverflowError (not a DataError): it is a name, kept
    as written, the tracks numbered in order."""
    from datamodules.interaction_reader import read_interaction_csv

    path = files.write_interaction_recording(tmp_path / "i", 5.0) / "recorded_trackfiles" / files.SCENARIO
    path = path / "vehicle_tracks_000.csv"
    table = pd.read_csv(path).astype({"track_id": object})
    table.loc[table.track_id == 2, "track_id"] = "99999999999999999999"
    table.to_csv(path, index=False)
    tracks = read_interaction_csv(path)
    assert list(dict.fromkeys(tracks.name)) == ["1", "99999999999999999999", "3"]
    assert list(dict.fromkeys(tracks.track)) == [0, 1, 2]


def test_cases_copied_into_the_official_scripts_repository_are_read_as_cases(tmp_path):
    """The official scripts' repository, which the data is copied into, has recorded_trackfiles/ holding only its
    hidden toy scenario (.TestScenarioForScripts/): the challenge's cases copied there are one layout, not both."""
    from datamodules.interaction_reader import VEHICLE_COLUMNS

    root = files.write_interaction_cases(tmp_path / "interaction-dataset", num_cases=1)
    toy = root / "recorded_trackfiles" / ".TestScenarioForScripts"
    toy.mkdir(parents=True)
    (toy / "vehicle_tracks_000.csv").write_text(",".join(VEHICLE_COLUMNS) + "\n")
    assert _datamodule(root, tmp_path).layout == "cases"
    # A recording there too: both layouts.
    files.write_interaction_recording(root, 5.0)
    with pytest.raises(DataError, match="holds both INTERACTION layouts"):
        _datamodule(root, tmp_path)
