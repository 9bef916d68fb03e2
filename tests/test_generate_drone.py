"""The rounD, exiD, highD and INTERACTION generators: ``vrd generate <name>`` then ``vrd test`` on what they wrote.

Besides the end-to-end run, the generated files are checked against what they must be on their own terms, read
with pandas, ``xml.etree`` and pyproj rather than the project's readers: velocities are the derivative of the
positions, headings point where the vehicles go, highD's boxes sit on its lane markings with consistent neighbours,
exiD's lane columns name the lanelet under the vehicle, INTERACTION's maps are in its tracks' frame. The same seed
writes the same bytes, and a failing SUMO run leaves no recording behind.
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from matplotlib.path import Path as PolygonPath
from pyproj import Transformer

from conftest import GENERATED_DRONE_DURATION_S
from datamodules.generate import highd_format, ind_format, interaction_format, sumo_engine
from test_drone_datasets import vrd_test
from vrd_lightning.cli import main as vrd_main
from vrd_lightning.cli import recording_generator

#: Short recordings (conftest's generated_drone_root) cut into 3 time blocks, so that each split has an 11 s window.
DURATION_S = GENERATED_DRONE_DURATION_S
TEST_ARGS = ("--data.num_time_blocks", "3")
#: The keys of ``vrd test --metrics_out`` on AV2 (tests/test_cli.py), with the overlap and off-road rates.
AV2_KEYS = {
    f"{metric}1_{horizon}"
    for metric in ("minADE", "minFDE", "actorMR", "overlapRate", "offRoadRate")
    for horizon in ("3s", "6s")
} | {"num_scenarios", "num_scored_agents"}
CASE_KEYS = {f"{m}1_3s" for m in ("minADE", "minFDE", "actorMR", "overlapRate", "offRoadRate")} | {
    "num_scenarios",
    "num_scored_agents",
}
FRAME_S = {"round": 0.04, "exid": 0.04, "highd": 0.04, "interaction": 0.1}


@pytest.fixture(scope="module")
def generated(generated_drone_root):
    """conftest's recordings (shared with ``tests/test_parity_datasets.py``): ``vrd generate`` once per name."""
    return generated_drone_root


# --- the acceptance run ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name, config, keys",
    [
        ("round", "round.yaml", AV2_KEYS),
        ("exid", "exid.yaml", AV2_KEYS),
        ("highd", "highd.yaml", AV2_KEYS),
        ("interaction", "interaction.yaml", AV2_KEYS),
        ("interaction", "interaction_cases.yaml", CASE_KEYS),
    ],
)
def test_generate_then_constant_velocity_metrics(generated, name, config, keys, tmp_path):
    extra = TEST_ARGS if config != "interaction_cases.yaml" else ()
    metrics = vrd_test(config, generated(name), tmp_path, *extra)
    assert set(metrics) == keys
    assert all(math.isfinite(v) for v in metrics.values())
    assert metrics["num_scenarios"] > 0 and metrics["num_scored_agents"] >= metrics["num_scenarios"]
    for key, value in metrics.items():
        if "Rate" in key or "MR" in key:
            assert 0.0 <= value <= 1.0, key
    assert 0 < metrics["minADE1_3s"] <= metrics["minFDE1_3s"]


# --- the files on their own terms ----------------------------------------------------------------------------------


def _tracks(name: str, root: Path) -> tuple[pd.DataFrame, str, tuple[str, str], tuple[str, str], str | None]:
    """(rows sorted by track and time, track column, position columns, velocity columns, heading column in deg)."""
    if name == "highd":
        t = pd.read_csv(root / "data" / "01_tracks.csv").sort_values(["id", "frame"])
        return t, "id", ("x", "y"), ("xVelocity", "yVelocity"), None
    if name == "interaction":
        files = sorted((root / "recorded_trackfiles").glob("*/vehicle_tracks_000.csv"))
        t = pd.read_csv(files[0])
        t["heading_deg"] = np.rad2deg(t.psi_rad)
        return t, "track_id", ("x", "y"), ("vx", "vy"), "heading_deg"
    t = pd.read_csv(root / "data" / "00_tracks.csv")
    return t, "trackId", ("xCenter", "yCenter"), ("xVelocity", "yVelocity"), "heading"


@pytest.mark.parametrize("name", ["round", "exid", "highd", "interaction"])
def test_velocities_and_headings_are_the_positions_derivatives(generated, name):
    t, track, (xc, yc), (vxc, vyc), heading = _tracks(name, generated(name))
    dt = FRAME_S[name]
    ids, x, y = t[track].to_numpy(), t[xc].to_numpy(), t[yc].to_numpy()
    inner = ids[2:] == ids[:-2]  # rows with a neighbour on both sides in the same track
    fd = np.stack([x[2:] - x[:-2], y[2:] - y[:-2]], axis=1)[inner] / (2 * dt)
    v = t[[vxc, vyc]].to_numpy()[1:-1][inner]
    error = np.linalg.norm(fd - v, axis=1)
    # The bulk of the rows agree to centimetres per second; about 1 % do not, where a vehicle's front turns a sharp
    # corner of SUMO's lane geometry (its box swings round faster than its centre moves sideways).
    assert np.median(error) < 0.05 and np.mean(error < 1.0) > 0.98, np.percentile(error, [50, 90, 99])
    speed_error = np.abs(np.linalg.norm(fd, axis=1) - np.linalg.norm(v, axis=1))
    assert np.mean(speed_error < 0.3) > 0.95, np.percentile(speed_error, [50, 90, 99])
    if heading is not None:
        moving = np.linalg.norm(fd, axis=1) > 2.0
        h = np.deg2rad(t[heading].to_numpy()[1:-1][inner][moving])
        off = np.abs(np.angle(np.exp(1j * (np.arctan2(fd[moving, 1], fd[moving, 0]) - h))))
        assert np.median(np.rad2deg(off)) < 1.0 and np.mean(np.rad2deg(off) < 10.0) > 0.95, np.percentile(off, [50, 99])


def test_levelx_metadata_agrees_with_the_tracks(generated):
    for name, prefix in (("round", "00"), ("exid", "00"), ("highd", "01")):
        data = generated(name) / "data"
        t = pd.read_csv(data / f"{prefix}_tracks.csv")
        meta = pd.read_csv(data / f"{prefix}_tracksMeta.csv")
        rec = pd.read_csv(data / f"{prefix}_recordingMeta.csv").iloc[0]
        tid = "id" if name == "highd" else "trackId"
        spans = t.groupby(tid).frame.agg(["min", "max", "count"])
        meta = meta.set_index("id" if name == "highd" else "trackId").loc[spans.index]
        assert (meta.initialFrame == spans["min"]).all() and (meta.finalFrame == spans["max"]).all()
        assert (meta.numFrames == spans["count"]).all() and (spans["count"] == spans["max"] - spans["min"] + 1).all()
        assert rec.frameRate == 25 and rec.duration == DURATION_S
        assert t.frame.min() == (1 if name == "highd" else 0) and t.frame.max() <= DURATION_S * 25
        if name == "highd":
            assert set(meta["class"]) <= {"Car", "Truck"} and rec.numVehicles == len(meta)
            assert rec.numCars + rec.numTrucks == len(meta) and rec.numTrucks == (meta["class"] == "Truck").sum()
        else:
            assert rec.numTracks == len(meta) == rec.numVehicles + rec.numVRUs
    exid = pd.read_csv(generated("exid") / "data" / "00_tracks.csv", nrows=1)
    assert list(exid.columns[17:]) == [
        "traveledDistance", "latLaneCenterOffset", "laneWidth", "laneletId", "laneChange", "lonLaneletPos",
        "laneletLength", "leadDHW", "leadDV", "leadTHW", "leadTTC", "leadId", "rearId", "leftLeadId", "leftRearId",
        "leftAlongsideId", "rightLeadId", "rightRearId", "rightAlongsideId",
    ]  # fmt: skip
    assert (generated("round") / "maps" / "lanelets" / "0_neuweiler" / "location0.osm").is_file()
    assert (generated("exid") / "maps" / "lanelet2" / "0_cologne_butzweiler" / "location0.osm").is_file()
    assert not (generated("highd") / "maps").exists()


def test_highd_lane_changes_take_3_s(generated):
    """README: on the drone formats a lane change takes 3 s instead of one step (SUMO's ``--lanechange.duration``,
    :data:`sumo_engine.SMOOTH_LANE_CHANGE_S`). On highD's straight carriageways a change is the run of frames in
    which the box's y moves, around the frame its ``laneId`` changes: a whole lane's width in 3 s (3.2 s of
    frames here, with the finite difference's spread), where a one-step change would move it within a few frames."""
    t = pd.read_csv(generated("highd") / "data" / "01_tracks.csv")
    frame_s = FRAME_S["highd"]
    durations = []
    for _, track in t.groupby("id"):
        y = track.y.to_numpy()
        moving = np.abs(np.gradient(y, frame_s)) > 0.05
        for change in np.flatnonzero(np.diff(track.laneId.to_numpy()) != 0):
            first, last = change, change
            while first > 0 and moving[first - 1]:
                first -= 1
            while last < len(y) - 1 and moving[last + 1]:
                last += 1
            if 0 < first and last < len(y) - 1 and abs(y[last] - y[first]) > 3.0:  # whole, within the recording
                durations.append((last - first + 1) * frame_s)
    assert durations, "no whole lane change in the generated recording"
    assert all(sumo_engine.SMOOTH_LANE_CHANGE_S - 0.1 <= d <= sumo_engine.SMOOTH_LANE_CHANGE_S + 0.3
               for d in durations), durations
    assert sumo_engine.SMOOTH_LANE_CHANGE_S == 3.0


def test_highd_boxes_sit_on_the_lane_markings_and_neighbours_agree(generated):
    data = generated("highd") / "data"
    t = pd.read_csv(data / "01_tracks.csv")
    meta = pd.read_csv(data / "01_tracksMeta.csv").set_index("id")
    rec = pd.read_csv(data / "01_recordingMeta.csv").iloc[0]
    upper = np.array([float(v) for v in rec.upperLaneMarkings.split(";")])
    lower = np.array([float(v) for v in rec.lowerLaneMarkings.split(";")])
    assert (np.diff(upper) > 0).all() and (np.diff(lower) > 0).all() and upper[-1] < lower[0]
    assert (t.frame.diff().fillna(0) >= 0).all()  # sorted by frame, as highD's files
    # The box centre (corner + half the extent, y down) of a vehicle that is not changing lanes is on a lane centre.
    cy = t.y + t.height / 2
    centres = np.r_[(upper[:-1] + upper[1:]) / 2, (lower[:-1] + lower[1:]) / 2]
    ids = np.r_[2 + np.arange(len(upper) - 1), 2 + len(upper) + np.arange(len(lower) - 1)]
    steady = t.yVelocity.abs() < 1e-3
    nearest = np.abs(cy.to_numpy()[:, None] - centres[None]).argmin(axis=1)
    assert steady.mean() > 0.5
    assert np.abs(cy[steady] - centres[nearest[steady]]).max() < 0.02
    assert (t.laneId[steady] == ids[nearest[steady]]).all()
    # drivingDirection 1: upper lanes, towards -x; 2: lower lanes, towards +x.
    direction = meta.drivingDirection.loc[t.id].to_numpy()
    assert ((direction == 1) == (cy < upper[-1] + 1.0).to_numpy()).all()
    assert ((direction == 1) == (t.xVelocity < 0).to_numpy()).all()
    # The preceding vehicle: same frame and lane, ahead; dhw is the gap between the facing bumpers.
    rows = t.set_index(["frame", "id"])
    led = t[t.precedingId > 0]
    lead = rows.loc[list(zip(led.frame, led.precedingId))]
    assert (lead.laneId.to_numpy() == led.laneId.to_numpy()).all()
    forward = direction[t.precedingId > 0] == 2
    gap = np.where(forward, lead.x.to_numpy() - (led.x + led.width).to_numpy(),
                   led.x.to_numpy() - (lead.x + lead.width).to_numpy())  # fmt: skip
    assert (gap > 0).all() and np.abs(gap - led.dhw.to_numpy()).max() < 1e-3
    assert np.allclose(led.thw, led.dhw / led.xVelocity.abs(), atol=1e-3)
    assert (t.dhw[t.precedingId == 0] == 0).all()


def _osm_lanelets(path: Path, epsg: int, x0: float, y0: float) -> dict[int, np.ndarray]:
    """Each lanelet relation's outline (left bound, then the right reversed), projected with pyproj."""
    root = ET.parse(path).getroot()
    to_utm = Transformer.from_crs("EPSG:4326", f"EPSG:{epsg}", always_xy=True)
    nodes = {}
    for node in root.iter("node"):
        e, n = to_utm.transform(float(node.get("lon")), float(node.get("lat")))
        nodes[node.get("id")] = (e - x0, n - y0)
    ways = {w.get("id"): np.array([nodes[nd.get("ref")] for nd in w.iter("nd")]) for w in root.iter("way")}
    out = {}
    for rel in root.iter("relation"):
        tags = {tag.get("k"): tag.get("v") for tag in rel.iter("tag")}
        if tags.get("type") != "lanelet" or tags.get("subtype") == "crosswalk":
            continue
        bounds = {m.get("role"): ways[m.get("ref")] for m in rel.iter("member")}
        out[int(rel.get("id"))] = np.concatenate([bounds["left"], bounds["right"][::-1]])
    return out


def test_exid_lane_columns_name_the_lanelet_under_the_vehicle(generated):
    root = generated("exid")
    t = pd.read_csv(root / "data" / "00_tracks.csv")
    rec = pd.read_csv(root / "data" / "00_recordingMeta.csv").iloc[0]
    lanelets = _osm_lanelets(root / "maps" / "lanelet2" / "0_cologne_butzweiler" / "location0.osm", 32632,
                             rec.xUtmOrigin, rec.yUtmOrigin)  # fmt: skip
    h = np.deg2rad(t.heading.to_numpy())
    front = np.stack([t.xCenter + t.length / 2 * np.cos(h), t.yCenter + t.length / 2 * np.sin(h)], axis=1)
    inside = np.zeros(len(t), bool)
    for lanelet_id, rows in t.groupby("laneletId").indices.items():
        # 0.3 m of slack: the bounds are the lane's centerline offset by half its width at polyline corners.
        inside[rows] = PolygonPath(lanelets[int(lanelet_id)]).contains_points(front[rows], radius=0.3) | \
            PolygonPath(lanelets[int(lanelet_id)][::-1]).contains_points(front[rows], radius=0.3)  # fmt: skip
    assert inside.mean() > 0.99
    # Positions along and across the lanelet stay on it (SUMO's nominal lane lengths are rescaled to the drawn ones).
    assert (t.lonLaneletPos >= 0).all() and (t.lonLaneletPos <= t.laneletLength + 1e-3).all()
    assert (t.latLaneCenterOffset.abs() <= t.laneWidth / 2 + 0.05).all()
    # The same-lane leader is on the same lanelet, further along it, and leadDHW is the gap to its rear bumper.
    rows = t.set_index(["frame", "trackId"])
    led = t[t.leadId >= 0]
    lead = rows.loc[list(zip(led.frame, led.leadId))]
    assert (lead.laneletId.to_numpy() == led.laneletId.to_numpy()).all()
    gap = lead.lonLaneletPos.to_numpy() - lead.length.to_numpy() - led.lonLaneletPos.to_numpy()
    assert np.abs(gap - led.leadDHW.to_numpy()).max() < 1e-3 and (gap > -1e-3).all()
    # traveledDistance is the path length so far.
    first = t.groupby("trackId").traveledDistance.transform("first")
    assert (first == 0).all() and (t.groupby("trackId").traveledDistance.diff().fillna(0) >= -1e-6).all()


def test_interaction_layout_and_map_frame(generated):
    root = generated("interaction")
    x0 = Transformer.from_crs("EPSG:4326", "EPSG:32631", always_xy=True).transform(0.0, 0.0)[0]
    for folder in sorted((root / "recorded_trackfiles").iterdir()):
        vehicles = pd.read_csv(folder / "vehicle_tracks_000.csv")
        assert list(vehicles.columns) == ["track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", "vx", "vy",
                                          "psi_rad", "length", "width"]  # fmt: skip
        assert (vehicles.timestamp_ms == 100 * vehicles.frame_id).all() and vehicles.frame_id.min() == 1
        assert vehicles.track_id.min() == 1 and set(vehicles.agent_type) == {"car"}
        # Rows of a track are contiguous: each id starts once.
        assert (vehicles.track_id != vehicles.track_id.shift()).sum() == vehicles.track_id.nunique()
        pedestrians = folder / "pedestrian_tracks_000.csv"
        if pedestrians.exists():
            p = pd.read_csv(pedestrians)
            assert list(p.columns) == list(vehicles.columns[:8]) and p.track_id.str.match(r"^P\d+$").all()
            assert set(p.agent_type) == {"pedestrian/bicycle"}
        # The map (UTM 31 about lat/lon 0) lies under the vehicles, in their own frame.
        lanelets = _osm_lanelets(root / "maps" / f"{folder.name}.osm", 32631, x0, 0.0)
        points = vehicles[["x", "y"]].to_numpy()
        on_map = np.zeros(len(points), bool)
        for outline in lanelets.values():
            on_map |= PolygonPath(outline).contains_points(points, radius=0.5)
            on_map |= PolygonPath(outline[::-1]).contains_points(points, radius=0.5)
        assert on_map.mean() > 0.97, folder.name
    for split in ("train", "val"):
        for path in (root / split).glob(f"*_{split}.csv"):
            cases = pd.read_csv(path)
            assert list(cases.columns[:2]) == ["case_id", "track_id"] and cases.frame_id.between(1, 40).all()
            assert (cases.case_id == cases.case_id.round()).all()
            assert "1.000" in path.read_text().splitlines()[1].split(",")[0]  # written as a float


# --- determinism and failure ---------------------------------------------------------------------------------------


def _files(root: Path) -> dict[str, bytes]:
    # generation.json is the run's summary (its output folder and wall time), not data.
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != "generation.json"}  # fmt: skip


@pytest.mark.parametrize("name", ["round", "exid", "highd", "interaction"])
def test_same_seed_same_bytes(name, tmp_path):
    generate = recording_generator(name)
    options = dict(duration_s=8.0, num_workers=1, progress=False)
    for folder, seed in (("a", 3), ("b", 3), ("c", 4)):
        generate(tmp_path / folder, 1, seed, **options)
    a, b, c = (_files(tmp_path / f) for f in "abc")
    assert a == b and len(a) >= 2
    assert a.keys() == c.keys() and any(a[k] != c[k] for k in a)


@pytest.mark.parametrize("name", ["round", "exid", "highd", "interaction"])
def test_a_failing_sumo_run_raises_and_leaves_no_recording(name, tmp_path, failing_sumo):
    out = tmp_path / "out"
    with pytest.raises(sumo_engine.SumoError, match="SUMO said:"):
        recording_generator(name)(out, 1, 0, duration_s=8.0, num_workers=1, progress=False)
    written = [p.name for p in out.rglob("*.csv")]
    assert written == [], written


@pytest.mark.parametrize("flag, value", [("--num-recordings", "0"), ("--duration-s", "-5"), ("--num-recordings", "x")])
def test_bad_generate_arguments_are_usage_errors_and_write_nothing(flag, value, tmp_path, capsys):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as caught:
        vrd_main(["generate", "highd", "--out", str(out), flag, value])
    assert caught.value.code == 2 and flag in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("name", ["round", "exid", "highd", "interaction"])
def test_generating_into_a_folder_of_another_seed_is_refused(generated, name, capsys):
    root = generated(name)
    before = _files(root)
    with pytest.raises(SystemExit) as caught:
        vrd_main(["generate", name, "--out", str(root), "--num-recordings", "1", "--seed", "1",
                  "--duration-s", str(DURATION_S), "--workers", "1"])  # fmt: skip
    assert caught.value.code == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith(f"vrd generate: error: {root}: holds data generated with other settings (seed 0 there, "
                           f"1 now; there ")  # fmt: skip
    assert f'"generator": "{name}", "num_recordings": 1, "seed": 0, "duration_s": {DURATION_S}' in line
    assert line.endswith(f"generate into another folder (--out), or delete {root} to generate it anew")
    assert _files(root) == before


@pytest.mark.parametrize("name", ["round", "highd", "interaction"])
def test_a_generation_killed_after_its_first_recording_simulates_only_the_rest(name, tmp_path, monkeypatch):
    """A recording generator killed mid-way (a KeyboardInterrupt in the second recording's SUMO run: the point a
    kill lands in) simulated every recording again on the next run, the finished ones too. Now the rerun simulates
    only the recordings not finished, and the folder ends byte for byte as an uninterrupted run's (INTERACTION's
    case files too, cut from every recording of a scenario)."""
    generate = recording_generator(name)
    module = {"highd": highd_format, "interaction": interaction_format}.get(name, ind_format)
    options = dict(duration_s=8.0, num_workers=1, progress=False)
    generate(tmp_path / "whole", 2, 3, **options)
    real_run_sumo, calls = module.run_sumo, []

    def killed_in_the_second_run(*args, **kwargs):
        calls.append(args[1])
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_run_sumo(*args, **kwargs)

    monkeypatch.setattr(module, "run_sumo", killed_in_the_second_run)
    with pytest.raises(KeyboardInterrupt):
        generate(tmp_path / "resumed", 2, 3, **options)
    first_seed = calls[0]
    calls.clear()
    counted = lambda *args, **kwargs: (calls.append(args[1]), real_run_sumo(*args, **kwargs))[1]  # noqa: E731
    monkeypatch.setattr(module, "run_sumo", counted)
    generate(tmp_path / "resumed", 2, 3, **options)
    assert len(calls) == 1 and calls[0] != first_seed, calls  # the second recording only
    assert _files(tmp_path / "resumed") == _files(tmp_path / "whole")
    summary = lambda folder: json.loads((tmp_path / folder / "generation.json").read_text())["recordings"]  # noqa: E731
    assert summary("resumed") == summary("whole")


def test_interaction_test_cases_are_resumed_from_their_finished_recordings(tmp_path, monkeypatch):
    """INTERACTION's test cases (test_multi-agent/) resume as its train and val cases do: a rerun whose recording is
    finished writes them from what .finished/ recorded, byte for byte, without simulating it again; a recording whose
    recorded cases are an older generator's (no test cases, no marks) is simulated again, so they are not lost."""
    import polars as pl

    from datamodules.interaction_reader import TEST_COLUMNS

    options = dict(duration_s=GENERATED_DRONE_DURATION_S, num_workers=1, progress=False)
    interaction_format.generate_interaction_dataset(tmp_path, 1, 3, **options)
    [test_file] = (tmp_path / "test_multi-agent").glob("*_obs.csv")
    written = test_file.read_bytes()
    real_run_sumo, calls = interaction_format.run_sumo, []
    counted = lambda *args, **kwargs: (calls.append(args[1]), real_run_sumo(*args, **kwargs))[1]  # noqa: E731
    monkeypatch.setattr(interaction_format, "run_sumo", counted)
    test_file.unlink()
    interaction_format.generate_interaction_dataset(tmp_path, 1, 3, **options)
    assert calls == [] and test_file.read_bytes() == written
    cases_file = tmp_path / ".finished" / "recording_000.cases.parquet"
    pl.read_parquet(cases_file).filter(pl.col("_split") != "test").drop(TEST_COLUMNS).write_parquet(cases_file)
    test_file.unlink()
    interaction_format.generate_interaction_dataset(tmp_path, 1, 3, **options)
    assert len(calls) == 1 and test_file.read_bytes() == written


@pytest.mark.parametrize("name", ["round", "interaction"])
def test_a_rerun_of_a_finished_generation_leaves_every_data_file_untouched(name, tmp_path):
    """A rerun (one finishing a killed generation) rewrote the maps (and INTERACTION's case files) with the same bytes
    and a new modification time, so the DataModule's preprocessing cache, keyed on its sources' sizes and times,
    extracted every recording again. Now a file the rerun would write again is left as it is."""
    generate = recording_generator(name)
    options = dict(duration_s=8.0, num_workers=1, progress=False)
    generate(tmp_path, 1, 3, **options)
    times = lambda: {path: path.stat().st_mtime_ns for path in _files_by_path(tmp_path)}  # noqa: E731
    before = times()
    generate(tmp_path, 1, 3, **options)
    assert times() == before and any(p.suffix == ".osm" for p in before)


def _files_by_path(root: Path) -> list[Path]:
    return [p for p in sorted(root.rglob("*")) if p.is_file() and p.name != "generation.json"]


def test_generating_again_with_the_same_settings_leaves_the_same_files(tmp_path):
    generate = recording_generator("highd")
    options = dict(duration_s=8.0, num_workers=1, progress=False)
    generate(tmp_path, 1, 3, **options)
    first = _files(tmp_path)
    generate(tmp_path, 1, 3, **options)
    assert _files(tmp_path) == first and "generator.json" in first
