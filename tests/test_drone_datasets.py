"""rounD, exiD, highD and INTERACTION (both layouts) on hand-made recordings written by the tests.

The files come from :mod:`drone_files` (pandas + pyproj, from the format notes), never from the project's
generators. Every vehicle drives a known circle or straight line, so ``vrd test --model=ConstantVelocity`` has
closed-form errors; the readers are also checked against the raw rows (highD's corners and downward y, the map
projection of each dataset) and on bad input.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import drone_files as files
from datamodules.errors import DataError
from datamodules.scene import SceneArrays, to_dataset_frame
from datamodules.vocabulary import AgentType, PolylineType

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"

CIRCLE = files.circle_cv_error
#: Per dataset: writer, config, the CV error curve of each scored agent (None: exact), and the horizons in steps.
CASES = {
    "round": (lambda root: files.write_levelx(root, "round"), "round.yaml", [CIRCLE, CIRCLE, None, None], (30, 60)),
    "exid": (lambda root: files.write_levelx(root, "exid"), "exid.yaml", [CIRCLE, CIRCLE, None, None], (30, 60)),
    "highd": (
        files.write_highd,
        "highd.yaml",
        [lambda t: files.acceleration_cv_error(t, files.HIGHD_ACCELERATION)],
        (30, 60),
    ),
    "interaction": (files.write_interaction_recording, "interaction.yaml", [CIRCLE, CIRCLE, None, None], (30, 60)),
    "interaction_cases": (files.write_interaction_cases, "interaction_cases.yaml", [CIRCLE, CIRCLE, None], (30,)),
}


def vrd_test(config: str, root: Path, tmp_path: Path, *extra: str) -> dict:
    """``vrd test --config configs/<config> --model=ConstantVelocity --metrics_out m.json [extra]`` (in this
    process)."""
    from vrd_lightning.cli import main

    out = tmp_path / "m.json"
    main([
        "test", "--config", str(CONFIGS / config), "--model=ConstantVelocity", "--data.data_root", str(root),
        "--data.cache_dir", str(tmp_path / "cache"), "--data.num_workers", "0", "--data.preprocess_workers", "1",
        "--trainer.default_root_dir", str(tmp_path / "runs"), "--trainer.logger", "false",
        "--trainer.enable_progress_bar", "false", "--metrics_out", str(out), *extra,
    ])  # fmt: skip
    return json.loads(out.read_text())


@pytest.mark.parametrize("name", sorted(CASES))
def test_constant_velocity_errors_are_the_closed_form(name, tmp_path):
    write, config, curves, horizons = CASES[name]
    root = write(tmp_path / name)
    metrics = vrd_test(config, root, tmp_path)
    keys = set()
    for steps in horizons:
        label = f"{steps // 10}s"
        keys |= {f"{m}1_{label}" for m in ("minADE", "minFDE", "actorMR", "overlapRate", "offRoadRate")}
    assert set(metrics) == keys | {"num_scenarios", "num_scored_agents"}
    assert metrics["num_scenarios"] >= 2
    for steps in horizons:
        label = f"{steps // 10}s"
        expected = files.expected_cv_metrics(curves, steps)
        # 25 Hz -> 10 Hz interpolation of a circle leaves < 2 mm (the chord of 1/25 s of arc), float32 storage less.
        for metric in ("minADE", "minFDE"):
            assert metrics[f"{metric}1_{label}"] == pytest.approx(expected[metric], rel=1e-3, abs=3e-3), metric
        assert metrics[f"actorMR1_{label}"] == pytest.approx(expected["actorMR"])
        # Far-apart agents inside one wide lanelet (or highD's carriageways): nothing overlaps or leaves the road.
        assert metrics[f"overlapRate1_{label}"] == 0.0 and metrics[f"offRoadRate1_{label}"] == 0.0
    if name == "interaction_cases":
        assert metrics["num_scored_agents"] == 3 * metrics["num_scenarios"] == 18  # the 6 val cases


# --- what the readers make of the raw rows ----------------------------------------------------------------------------


def _scenes(dm, split="train"):
    return [SceneArrays.load(f) for f in dm.scene_files(split)]


def test_highd_corners_downward_y_and_lane_markings(tmp_path):
    from datamodules.levelx_datamodule import HighDDataModule

    root = files.write_highd(tmp_path / "highd")
    raw = pd.read_csv(root / "data" / "01_tracks.csv")
    meta = pd.read_csv(root / "data" / "01_tracksMeta.csv").set_index("id")
    dm = HighDDataModule(str(root), cache_dir=str(tmp_path / "cache"), preprocess_workers=1)
    scene = _scenes(dm)[0]
    _, _, step = scene.scenario_id.split("-")
    frame = int(step) * 2.5  # grid step k is at frame k * 25 / 10 (highD's frames count from 1, the grid from 0)
    ego = int(scene.track_ids[scene.ego_index])
    rows = raw[(raw.id == ego) & (raw.frame.between(math.floor(frame), math.ceil(frame)))]
    # The present lies on a frame or halfway between two: the mean of the two is the linear interpolation.
    assert len(rows) == (1 if frame == int(frame) else 2)
    centre = np.array([(rows.x + rows.width / 2).mean(), -(rows.y + rows.height / 2).mean()])
    np.testing.assert_allclose(scene.origin, centre, atol=1e-6)
    # No heading column: the velocity's direction, +x on the lower carriageway (2), -x on the upper one (1).
    expected = 0.0 if meta.loc[ego, "drivingDirection"] == 2 else math.pi
    assert abs(math.remainder(scene.rotation - expected, 2 * math.pi)) < 1e-9
    # Sizes: tracksMeta's width is the length along x, its height the width.
    np.testing.assert_allclose(scene.agent_size[scene.ego_index], [meta.loc[ego, "width"], meta.loc[ego, "height"]])
    expected_type = AgentType.BUS if meta.loc[ego, "class"] == "Truck" else AgentType.VEHICLE
    assert scene.agent_type[scene.ego_index] == expected_type
    # Lanes: the markings as boundaries at y = -marking, centrelines halfway between neighbouring markings.
    points = to_dataset_frame(scene.map_points[scene.map_point_mask], scene.origin, scene.rotation)
    boundary_y = to_dataset_frame(scene.map_points, scene.origin, scene.rotation)[..., 1][
        (scene.map_type == PolylineType.LANE_BOUNDARY)[:, None] & scene.map_point_mask
    ]
    assert np.allclose(np.unique(np.round(boundary_y, 3)), -np.array(sorted(files.HIGHD_UPPER + files.HIGHD_LOWER))[::-1])
    assert points[:, 0].min() >= raw.x.min() - 1 and points[:, 0].max() <= (raw.x + raw.width).max() + 1


@pytest.mark.parametrize("dataset", ["round", "exid", "interaction"])
def test_map_projection_puts_the_lanelet_where_it_was_drawn(dataset, tmp_path):
    """The OSM nodes were projected with pyproj (UTM 32 minus the recording's origin for levelX, UTM 31 minus
    UTM31(0, 0) for INTERACTION); the reader's drivable polygon must come back at the drawn corners."""
    from datamodules.interaction_datamodule import InteractionDataModule
    from datamodules.levelx_datamodule import ExiDDataModule, RounDDataModule

    if dataset == "interaction":
        root = files.write_interaction_recording(tmp_path / dataset)
        dm = InteractionDataModule(str(root), cache_dir=str(tmp_path / "cache"), preprocess_workers=1)
    else:
        root = files.write_levelx(tmp_path / dataset, dataset)
        cls = RounDDataModule if dataset == "round" else ExiDDataModule
        dm = cls(str(root), cache_dir=str(tmp_path / "cache"), preprocess_workers=1)
    scene = _scenes(dm, "val")[0]
    ring = to_dataset_frame(scene.drivable_points[0][scene.drivable_point_mask[0]], scene.origin, scene.rotation)
    road = files.ROAD
    for corner in ((road["x0"], road["y_left"]), (road["x1"], road["y_left"]), (road["x1"], road["y_right"])):
        assert np.linalg.norm(ring - np.array(corner), axis=1).min() < 1e-3, corner
    if dataset == "interaction":
        assert "P1" in scene.track_ids  # the pedestrian file's string id
        assert scene.agent_type[list(scene.track_ids).index("P1")] == AgentType.PEDESTRIAN
    if dataset == "exid":  # the second class is a motorcycle with a recorded size
        row = list(scene.track_ids).index("3")
        assert scene.agent_type[row] == AgentType.MOTORCYCLIST
        np.testing.assert_allclose(scene.agent_size[row], [2.1, 0.9])


def test_interaction_test_cases_take_the_files_ego_and_targets(tmp_path):
    from datamodules.interaction_datamodule import InteractionDataModule

    root = files.write_interaction_cases(tmp_path / "cases")
    dm = InteractionDataModule(str(root), cache_dir=str(tmp_path / "cache"), preprocess_workers=1, horizon_s=3.0)
    assert dm.layout == "cases" and dm.splits["test"] == "val"
    test = _scenes(dm, "test")
    assert len(test) == 6 and not any(s.has_future for s in test)
    for scene in test:
        assert scene.track_ids[scene.ego_index] == "1"  # interesting_agent
        assert dict(zip(scene.track_ids, scene.scored_mask)) == {"1": True, "2": True, "3": False}
        # 10 observed frames: the 40-step history is masked before them.
        assert scene.agent_history_mask.sum(axis=1).tolist() == [10, 10, 10]
    train = _scenes(dm, "train")
    assert all(s.agent_future_mask.all() and s.agent_history_mask[:, :30].sum() == 0 for s in train)


# --- bad input -----------------------------------------------------------------------------------------------------


def _rewrite(path: Path, edit) -> Path:
    lines = path.read_text().splitlines()
    edit(lines)
    path.write_text("\n".join(lines) + "\n")
    return path


def test_interaction_bad_rows_name_the_file_and_row(tmp_path):
    from datamodules.interaction_reader import read_interaction_csv

    root = files.write_interaction_recording(tmp_path / "i")
    path = root / "recorded_trackfiles" / files.SCENARIO / "vehicle_tracks_000.csv"
    good = path.read_text()

    def field(lines, row, column, value):
        header = lines[0].split(",")
        cells = lines[row].split(",")
        cells[header.index(column)] = value
        lines[row] = ",".join(cells)

    _rewrite(path, lambda lines: field(lines, 50, "timestamp_ms", "4950"))
    with pytest.raises(DataError, match=r"row 50 \(line 51\): timestamp_ms 4950 is not a multiple") as info:
        read_interaction_csv(path)
    assert str(path) in str(info.value)
    path.write_text(good)
    _rewrite(path, lambda lines: field(lines, 7, "agent_type", "tram"))
    with pytest.raises(DataError, match=r"row 7 \(line 8\): unknown agent_type 'tram'.*unverified"):
        read_interaction_csv(path)
    path.write_text(good)
    _rewrite(path, lambda lines: field(lines, 9, "x", "nan"))
    with pytest.raises(DataError, match=r"row 9 \(line 10\).*'x'"):
        read_interaction_csv(path)
    path.write_text(good)
    _rewrite(path, lambda lines: lines.append(lines[3]))  # track 1 comes back after tracks 2 and 3
    with pytest.raises(DataError, match=r"comes back after another track"):
        read_interaction_csv(path)


def test_levelx_bad_files_name_the_file_and_row(tmp_path):
    from datamodules.ind_reader import read_recording_meta, read_tracks_meta
    from datamodules.levelx_datamodule import HighDDataModule, RounDDataModule
    from datamodules.levelx_formats import EXID, HIGHD

    root = files.write_levelx(tmp_path / "exid", "exid")
    meta = _rewrite(root / "data" / "00_tracksMeta.csv", lambda lines: lines.__setitem__(2, lines[2].rsplit(",", 1)[0] + ",tram"))
    with pytest.raises(DataError, match=r"row 2 \(line 3\): unknown class 'tram'.*unverified for exiD") as info:
        read_tracks_meta(meta, EXID)
    assert str(meta) in str(info.value)
    # exiD's empty speedLimit (its "no limit" encoding is unverified) reads as NaN, not as an error.
    assert math.isnan(read_recording_meta(root / "data" / "00_recordingMeta.csv", EXID).speed_limit)

    high = files.write_highd(tmp_path / "highd")
    rec = high / "data" / "01_recordingMeta.csv"
    _rewrite(rec, lambda lines: lines.__setitem__(1, lines[1].replace("21.00;24.96;28.80", "21.00;x;28.80")))
    with pytest.raises(DataError, match=r"row 1 \(line 2\): lowerLaneMarkings must be ';'-separated numbers"):
        read_recording_meta(rec, HIGHD)
    # Through the DataModule: the bad recording stops the build, and its cache keeps none of its scenes.
    dm = HighDDataModule(str(high), cache_dir=str(tmp_path / "cache"), preprocess_workers=1)
    with pytest.raises(DataError, match="01_recordingMeta.csv"):
        dm.setup("fit")
    assert not list((tmp_path / "cache").rglob("*.npz")) and not list((tmp_path / "cache").rglob("_done/*.json"))
    # A rounD root without any map folder: the error says where it looked.
    bare = files.write_levelx(tmp_path / "round", "round")
    import shutil

    shutil.rmtree(bare / "maps")
    with pytest.raises(DataError, match="no maps folder"):
        RounDDataModule(str(bare), cache_dir=str(tmp_path / "cache2"), preprocess_workers=1).setup("fit")


def test_a_fixed_metadata_file_or_an_added_pedestrian_file_re_extracts_its_recording(tmp_path):
    """The cache fingerprints every file a recording's extraction reads, not only its tracks file: a recordingMeta
    fixed after a ``skip_bad`` run skipped the recording, or a pedestrian file added beside a vehicle file, must be
    read on the next run (they were served the cached skip and the vehicles-only scenes)."""
    from datamodules.interaction_datamodule import InteractionDataModule
    from datamodules.levelx_datamodule import RounDDataModule

    root = files.write_levelx(tmp_path / "round", "round")
    rec = root / "data" / "00_recordingMeta.csv"
    good = rec.read_text()
    _rewrite(rec, lambda lines: lines.__setitem__(1, lines[1].replace(",25.0,", ",10.0,", 1)))
    dm = RounDDataModule(str(root), cache_dir=str(tmp_path / "cache"), preprocess_workers=1, skip_bad=True,
                        use_map=False)
    assert dm.scene_files("val") == [] and dm.num_skipped["val"] == 1
    rec.write_text(good)
    assert len(dm.scene_files("val")) > 0 and dm.num_skipped["val"] == 0

    inter = files.write_interaction_recording(tmp_path / "interaction")
    pedestrian = next((inter / "recorded_trackfiles").rglob("pedestrian_tracks_000.csv"))
    kept = pedestrian.read_bytes()
    pedestrian.unlink()
    dm = InteractionDataModule(str(inter), cache_dir=str(tmp_path / "cache"), preprocess_workers=1, use_map=False)
    types = {int(t) for s in _scenes(dm, "val") for t in s.agent_type}
    assert int(AgentType.PEDESTRIAN) not in types
    pedestrian.write_bytes(kept)
    types = {int(t) for s in _scenes(dm, "val") for t in s.agent_type}
    assert int(AgentType.PEDESTRIAN) in types


def test_an_interaction_map_added_later_re_extracts_its_recording(tmp_path):
    """docs/data.md: an INTERACTION file is cached with its map, and one added later counts as a change: a recording
    skipped for want of its map is read once the map is there, not served the cached skip."""
    from datamodules.interaction_datamodule import InteractionDataModule

    inter = files.write_interaction_recording(tmp_path / "interaction")
    osm = inter / "maps" / f"{files.SCENARIO}.osm"
    kept = osm.read_bytes()
    osm.unlink()
    dm = InteractionDataModule(str(inter), cache_dir=str(tmp_path / "cache"), preprocess_workers=1, skip_bad=True)
    assert dm.scene_files("val") == [] and dm.num_skipped["val"] == 1
    osm.write_bytes(kept)
    scenes = _scenes(dm, "val")
    assert dm.num_skipped["val"] == 0 and scenes and all(s.num_polylines > 0 for s in scenes)


def test_an_interaction_checkpoint_of_layout_auto_exports_without_its_data(datamodule_checkpoint, tmp_path):
    import shutil

    from datamodules.interaction_datamodule import InteractionDataModule
    from vrd_lightning.checkpoint_config import load_datamodule
    from vrd_lightning.export import main as export_main

    root = files.write_interaction_cases(tmp_path / "cases")
    checkpoint = datamodule_checkpoint(InteractionDataModule(str(root), use_map=False))  # layout "auto": cases
    shutil.rmtree(root)  # exported elsewhere: the data folder is not there
    rebuilt = load_datamodule(checkpoint)
    assert rebuilt.layout == "cases" and rebuilt.splits["test"] == "val"  # the cases' default test split
    export_main(["--ckpt_path", str(checkpoint), "--out_dir", str(tmp_path / "out"), "--no-check"])
    inputs = json.loads((tmp_path / "out" / "manifest.json").read_text())["inputs"]
    assert inputs["datamodule"] == "datamodules.interaction_datamodule.InteractionDataModule"
    assert inputs["use_map"] is False
