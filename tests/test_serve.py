"""The forecast service: routes, validation, limits, parity with torch, the AV2 upload, and a real uvicorn process."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from serve.app import Settings, create_app
from serve.runtime import ArtifactError

REPO = Path(__file__).resolve().parents[1]
#: An arbitrary fixed metric frame (city-like coordinates, rotated): the service must hand back the same frame.
ORIGIN = np.array([2500.0, -1200.0])
ANGLE = 0.7


def to_world(xy) -> np.ndarray:
    xy = np.asarray(xy, dtype=np.float64)
    c, s = math.cos(ANGLE), math.sin(ANGLE)
    return xy @ np.array([[c, s], [-s, c]]) + ORIGIN


def agent(agent_id, x0, y0, speed, steps=40, is_ego=False, kind="vehicle"):
    t = (np.arange(steps) - (steps - 1)) * 0.1
    local = np.stack([x0 + speed * t, np.full(steps, y0)], axis=-1)
    xy = to_world(local)
    velocity = to_world([[speed, 0.0]])[0] - ORIGIN
    rows = [[*p, ANGLE, *velocity] for p in xy.tolist()]
    return {"id": agent_id, "type": kind, "is_ego": is_ego, "history": rows}


def make_request(num_agents=6, horizon_s=6.0, num_worlds=1, **extra):
    agents = [agent("AV", 0.0, 0.0, 8.0, is_ego=True), agent("follower", -8.0, 0.0, 8.0, steps=25)]
    for i in range(2, num_agents):
        agents.append(agent(f"car{i}", -40.0 + 13.0 * i, 3.5 * (i % 3), 4.0 + i, steps=10 + 3 * i))
    lanes = [{"id": f"lane{k}", "centerline": to_world([[x, 3.5 * k] for x in range(-120, 121, 4)]).tolist()} for k in range(3)]
    body = {"scenario_id": "test-scene", "agents": agents, "lanes": lanes, "horizon_s": horizon_s, "num_worlds": num_worlds}
    body["crosswalks"] = [{"polygon": to_world([[30, -2], [34, -2], [34, 10], [30, 10]]).tolist()}]
    body.update(extra)
    return body


@pytest.fixture(scope="module")
def client(export_artifacts):
    with TestClient(create_app(export_artifacts)) as c:
        yield c



def test_health_and_model_summary(client, export_artifacts):
    assert client.get("/healthz").json() == {"status": "ok"}
    info = client.get("/v1/model").json()
    manifest = json.loads((export_artifacts / "manifest.json").read_text())
    assert info["encoder_sha256"] == manifest["graphs"]["encoder"]["sha256"]
    assert info["dt_s"] == 0.5 and info["horizon_s"] == 6.0 and info["limits"]["max_agents"] == 256
    assert "vehicle" in info["agent_types"]
    assert info["precision"] == {"name": "fp32"} and info["fused_dream"] is True


@pytest.mark.parametrize("horizon_s, num_worlds", [(6.0, 1), (2.3, 3), (0.1, 6)])
def test_forecast_shapes(client, horizon_s, num_worlds):
    body = make_request(num_agents=7, horizon_s=horizon_s, num_worlds=num_worlds)
    response = client.post("/v1/forecast", json=body)
    assert response.status_code == 200, response.text
    out = response.json()
    steps = round(horizon_s * 10)
    assert out["scenario_id"] == "test-scene" and out["timestep_s"] == 0.1 and out["horizon_s"] == horizon_s
    assert len(out["worlds"]) == num_worlds
    assert abs(sum(w["probability"] for w in out["worlds"]) - 1) < 1e-5
    for world in out["worlds"]:
        assert [a["id"] for a in world["agents"]] == [a["id"] for a in body["agents"]]
        for a in world["agents"]:
            assert np.asarray(a["trajectory"]).shape == (steps, 2)
    assert {"encode", "dream", "total"} <= set(out["timing_ms"])
    assert response.headers["x-request-id"]
    # Output in the input frame: the ego's first point is near its present position there (8 m/s for 0.1 s).
    ego_now = np.asarray(body["agents"][0]["history"][-1][:2])
    assert np.linalg.norm(np.asarray(out["worlds"][0]["agents"][0]["trajectory"][0]) - ego_now) < 3.0


def test_shorter_horizon_is_a_prefix_of_the_full_one(client):
    full = client.post("/v1/forecast", json=make_request(horizon_s=6.0, num_worlds=2)).json()
    part = client.post("/v1/forecast", json=make_request(horizon_s=2.3, num_worlds=2)).json()
    for wf, wp in zip(full["worlds"], part["worlds"]):
        for af, ap in zip(wf["agents"], wp["agents"]):
            np.testing.assert_allclose(ap["trajectory"], af["trajectory"][:23], atol=1e-6)


@pytest.fixture(scope="module")
def av2_scenes(generated_av2_root, real_av2_dir, tmp_path_factory) -> Path:
    """A val split of the shared real scene and one generated scene."""
    root = tmp_path_factory.mktemp("serve_av2")
    (root / "val").mkdir()
    folders = [p for p in sorted(real_av2_dir.iterdir()) if p.is_dir()]
    folders.append(next(p for p in sorted((generated_av2_root / "val").iterdir()) if p.is_dir()))
    for folder in folders:
        (root / "val" / folder.name).symlink_to(folder)
    return root


def test_http_answer_matches_the_torch_model(client, torch_model, export_checkpoint, av2_scenes, tmp_path):
    """Both routes against the reference built the training way: the checkpoint's DataModule, then the model."""
    import torch

    from datamodules.batch import SceneBatch
    from serve.client import av2_request
    from vrd_lightning.checkpoint_config import load_datamodule
    from vrd_lightning.model.world_model import scene_inputs

    datamodule = load_datamodule(
        export_checkpoint, data_root=str(av2_scenes), cache_dir=str(tmp_path / "cache"), preprocess_workers=1
    )
    dataset = datamodule.dataset("val")
    assert len(dataset) == 2
    for index in range(len(dataset)):
        batch = SceneBatch.collate([dataset[index]])
        folder = av2_scenes / "val" / batch.scenario_id[0]
        present = batch.agent_history_mask[0, :, -1].numpy()
        ids = np.asarray(batch.track_ids[0])[present]
        ego_now = batch.agent_history[0, batch.ego_index[0], -1, :2]
        # A given ego future in the city frame: straight ahead at 6 m/s for 3 s.
        plan_scene = torch.stack([ego_now[0] + 0.6 * torch.arange(1, 31), torch.full((30,), float(ego_now[1]))], -1)
        plan_city = batch.to_dataset_frame(plan_scene[None, None])[0, 0].numpy()
        for num_worlds, plan in ((6, None), (2, plan_scene[None])):
            with torch.no_grad():
                trajectories, probabilities = torch_model.forecast(scene_inputs(batch), num_worlds, plan)
            expected = batch.to_dataset_frame(trajectories).numpy()[0][:, present]  # (K, A_present, H, 2)
            body = av2_request(folder, num_worlds=num_worlds)
            answers = {"json": client.post("/v1/forecast", json={**body, "ego_plan": None if plan is None else plan_city.tolist()})}
            if plan is None:
                files = {
                    "scenario": (folder / f"scenario_{folder.name}.parquet").read_bytes(),
                    "map": (folder / f"log_map_archive_{folder.name}.json").read_bytes(),
                }
                answers["av2"] = client.post("/v1/forecast/av2", files=files, data={"num_worlds": str(num_worlds)})
            for route, response in answers.items():
                assert response.status_code == 200, response.text[:1000]
                worlds = response.json()["worlds"]
                assert [a["id"] for a in worlds[0]["agents"]] == ids.tolist(), route
                got = np.array([[a["trajectory"] for a in w["agents"]] for w in worlds])
                assert got.shape == expected.shape
                error = np.abs(got - expected).max()
                assert error <= 1e-3, f"{folder.name} {route} K={num_worlds}: {error:.2e} m from torch"
                np.testing.assert_allclose([w["probability"] for w in worlds], probabilities[0].numpy(), atol=1e-5)


def test_json_history_may_have_gaps(client):
    """A null row is an unobserved step: the same answer as the agent's row left out of the DataModule's mask."""
    from serve.featurize import request_to_scene
    from serve.schemas import ForecastRequest

    runtime = client.app.state.runtime
    body = make_request(num_agents=4)
    gappy = json.loads(json.dumps(body))
    gappy["agents"][1]["history"][3:9] = [None] * 6  # the follower: 25 rows, six of them unobserved
    gappy["agents"][2]["history"][-1] = None  # car2 is not observed at the present
    scene = request_to_scene(ForecastRequest.model_validate(gappy), runtime.inputs)
    follower_mask = scene.agent_history_mask[list(scene.track_ids).index("follower")]
    steps = runtime.inputs.num_history_steps
    expected = np.zeros(steps, bool)
    expected[steps - 25 :] = True
    expected[steps - 25 + 3 : steps - 25 + 9] = False
    np.testing.assert_array_equal(follower_mask, expected)
    out = client.post("/v1/forecast", json=gappy)
    assert out.status_code == 200, out.text
    # Agents not observed at the present have no forecast; the others do.
    assert [a["id"] for a in out.json()["worlds"][0]["agents"]] == ["AV", "follower", "car3"]
    assert client.post("/v1/forecast", json=body).json()["worlds"][0]["agents"][1]["trajectory"] != (
        out.json()["worlds"][0]["agents"][1]["trajectory"]
    )
    no_ego = json.loads(json.dumps(body))
    no_ego["agents"][0]["history"][-1] = None
    response = client.post("/v1/forecast", json=no_ego)
    assert response.status_code == 422 and "observed at the present" in response.text


def test_every_av2_object_type_is_accepted(client):
    from av2.datasets.motion_forecasting.data_schema import ObjectType

    body = make_request(num_agents=2 + len(ObjectType))
    for agent, kind in zip(body["agents"][2:], ObjectType):
        agent["type"] = kind.value
    assert client.post("/v1/forecast", json=body).status_code == 200


AGENT_TYPE_NAMES = ["vehicle", "pedestrian", "motorcyclist", "cyclist", "bus", "static", "background",
                    "construction", "riderless_bicycle", "unknown"]

def post_av2_with_column(client, table, column: str, values: list, vector_map: dict):
    """``POST /v1/forecast/av2`` of ``table`` with ``column`` replaced by ``values``, and the scene's map."""
    import io

    import pyarrow as pa
    import pyarrow.parquet as pq

    edited = table.set_column(table.column_names.index(column), column, pa.array(values))
    buffer = io.BytesIO()
    pq.write_table(edited, buffer)
    return client.post("/v1/forecast/av2", files={"scenario": buffer.getvalue(), "map": json.dumps(vector_map).encode()})



@pytest.mark.parametrize("name", [" BUS\n", "Vehicle", "PEDESTRIAN", "bus "])
def test_an_agent_type_is_avs_exact_name_on_every_route(av2_upload, name):
    """One rule for an agent's type: AV2's lower-case name, exactly. A JSON request's " BUS\n" was read as a bus
    (case and spaces ignored) while the AV2 parquet reader refused any name but AV2's; now each route gives a 422
    naming the field and the valid names."""
    import io

    import pyarrow.parquet as pq

    client, parquet_bytes, vector_map = av2_upload
    said = f"unknown agent type {name!r}; expected one of {AGENT_TYPE_NAMES}"
    body = make_request(num_agents=3)
    body["agents"][1]["type"] = name
    forecast = client.post("/v1/forecast", json=body)
    assert forecast.status_code == 422 and forecast.json()["detail"] == [
        {"loc": ["body", "agents", 1, "type"], "msg": f"Value error, {said}", "type": "value_error"}], forecast.text
    session_id = client.post("/v1/sessions", json={"lanes": [{"centerline": [[-50, 0], [50, 0]]}]}).json()["session_id"]
    frame = {"agents": [{"id": "AV", "is_ego": True, "state": [0, 0, 0, 8, 0]},
                        {"id": "other", "type": name, "state": [5, 0, 0, 8, 0]}]}
    observed = client.post(f"/v1/sessions/{session_id}/observe", json=frame)
    assert observed.status_code == 422 and observed.json()["detail"] == [
        {"loc": ["body", "agents", 1, "type"], "msg": f"Value error, {said}", "type": "value_error"}], observed.text
    # In a parquet: at a track's first row (its type's) and at a later one (which was never looked at).
    table = pq.read_table(io.BytesIO(parquet_bytes))
    track_ids = np.array(table["track_id"].to_pylist())
    rows = np.flatnonzero(track_ids == track_ids[track_ids != "AV"][0])
    for row in (int(rows[0]), int(rows[-1])):
        types = table["object_type"].to_pylist()
        types[row] = name
        uploaded = post_av2_with_column(client, table, "object_type", types, vector_map)
        assert uploaded.status_code == 422 and uploaded.json()["detail"] == [{
            "loc": ["body", "scenario"], "type": "value_error",
            "msg": f"row {row} (track {str(track_ids[row])!r}): object_type: {said}"}], uploaded.text
    # The names themselves, on each route, are what they were.
    body["agents"][1]["type"] = name.strip().lower()
    assert client.post("/v1/forecast", json=body).status_code == 200


def test_crosswalk_polygon_is_its_av2_edges():
    """The documented conversion inverts av2's own PedestrianCrossing.polygon."""
    from av2.map.map_primitives import Polyline
    from av2.map.pedestrian_crossing import PedestrianCrossing

    from serve.featurize import crosswalk_edges
    from serve.schemas import CrosswalkIn

    edge1 = np.array([[0.0, 0.0, 1.0], [4.0, 0.5, 1.0]])
    edge2 = np.array([[0.2, 6.0, 1.0], [4.1, 6.2, 1.0]])
    crossing = PedestrianCrossing(7, Polyline.from_array(edge1), Polyline.from_array(edge2))
    from_polygon = crosswalk_edges(CrosswalkIn(polygon=crossing.polygon.tolist()))
    from_edges = crosswalk_edges(CrosswalkIn(edges=(edge1.tolist(), edge2.tolist())))
    for got in (from_polygon, from_edges):
        np.testing.assert_allclose(got[0], edge1)
        np.testing.assert_allclose(got[1], edge2)
    with pytest.raises(ValueError, match="either as polygon or as edges"):
        CrosswalkIn(polygon=crossing.polygon.tolist(), edges=(edge1.tolist(), edge2.tolist()))


@pytest.mark.parametrize("rule", ["av2_nearby_linf", "euclidean_any_point"])
def test_a_line_of_coinciding_points_is_featurized_as_the_datamodules_do(rule):
    """A lane or crosswalk whose points all coincide is accepted, as the DataModules accept it (the AV2 extractor's
    resampling maps a zero-length line to its one point where av2's own ``interp_arc`` gives NaN; ``ind_map``
    repeats the point): every map point is finite, at the line's point, or for a lane of two such boundaries at
    their midpoint, and none is dropped."""
    from serve.featurize import request_to_scene
    from serve.runtime import InputSettings
    from serve.schemas import ForecastRequest

    ego = {"id": "AV", "is_ego": True, "history": [[0.0, 0.0, 0.0, 1.0, 0.0]]}
    point, left, right = [3.0, 4.0], [1.0, 1.0, 0.5], [2.0, 3.0, 0.5]
    request = ForecastRequest(agents=[ego], lanes=[{"centerline": [point, point]},
                                                   {"left_boundary": [left] * 3, "right_boundary": [right] * 2}],
                              crosswalks=[{"polygon": [point] * 4}])
    scene = request_to_scene(request, InputSettings(10, 50.0, rule, True, 20))
    # Each line's one point (the scene's frame is the ego's, at the origin facing +x: the request's frame).
    got = [np.unique(scene.map_points[i][scene.map_point_mask[i]], axis=0).tolist() for i in range(scene.num_polylines)]
    middle = [(a + b) / 2 for a, b in zip(left[:2], right[:2])]
    if rule == "av2_nearby_linf":  # a crosswalk's two edges (AV2's), each a line
        want, kinds = [[point], [middle], [left[:2]], [right[:2]], [point], [point]], [0, 0, 1, 1, 2, 2]
    else:  # a crosswalk's one closed outline (Lanelet2's)
        want, kinds = [[point], [middle], [left[:2]], [right[:2]], [point]], [0, 0, 1, 1, 2]
    assert np.isfinite(scene.map_points).all()
    assert got == want and scene.map_type.tolist() == kinds


def _resampled_by_arc_length(points: np.ndarray, count: int) -> np.ndarray:
    """``count`` points of the polyline ``points`` at equal steps of its 3D arc length: the test's own closed form
    (linear interpolation along each segment), independent of av2's ``interp_arc``."""
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    at = np.concatenate([[0.0], np.cumsum(steps)])
    wanted = np.linspace(0.0, at[-1], count)
    return np.stack([np.interp(wanted, at, points[:, k]) for k in range(points.shape[1])], axis=1)


@pytest.mark.parametrize("with_a_centerline_lane", [False, True], ids=["boundaries only", "mixed with a centerline"])
def test_a_lane_without_a_centerline_gets_the_mean_of_its_boundaries_resampled_at_10_points(with_a_centerline_lane):
    """docs/serving.md: a lane given by its boundaries alone gets av2's centerline, both boundaries resampled at 10
    points by 3D arc length and averaged. Here the left boundary climbs 50 m over its first half (so its 3D arc
    length, 70.7 m then 50 m, is not its 2D one), and the right one is flat and sampled unevenly; the mean line is
    computed here segment by segment."""
    from serve.featurize import map_lines
    from serve.runtime import InputSettings
    from serve.schemas import ForecastRequest

    left = np.array([[-50.0, 2.0, 0.0], [0.0, 2.0, 50.0], [50.0, 2.0, 50.0]])
    right = np.array([[-50.0, -2.0, 0.0], [-45.0, -2.0, 0.0], [20.0, -2.0, 0.0], [50.0, -2.0, 0.0]])
    lanes = [{"left_boundary": left.tolist(), "right_boundary": right.tolist()}]
    if with_a_centerline_lane:
        lanes.insert(0, {"centerline": [[-50.0, 6.0], [50.0, 6.0]]})
    ego = {"id": "AV", "is_ego": True, "history": [[0.0, 0.0, 0.0, 1.0, 0.0]]}
    request = ForecastRequest(agents=[ego], lanes=lanes, crosswalks=[])
    polylines, types = map_lines(request, np.zeros(2), InputSettings(10, 100.0, "av2_nearby_linf", False, 20))
    want = (_resampled_by_arc_length(left, 10) + _resampled_by_arc_length(right, 10))[:, :2] / 2
    by_2d_length = (_resampled_by_arc_length(left[:, :2], 10) + _resampled_by_arc_length(right[:, :2], 10)) / 2
    assert np.abs(want - by_2d_length).max() > 3.0  # the test tells the 3D arc length from the 2D one
    assert types == [0] * len(lanes)  # lane centerlines only (boundaries off)
    np.testing.assert_allclose(polylines[-1], want, atol=1e-9)


@pytest.mark.parametrize("route", ["featurize_forecast", "request_to_scene alone"])
def test_a_request_is_featurized_as_make_scene_featurizes_the_arrays_it_was_built_from(route):
    """The histories and lanes of a JSON body (null rows, short and long histories, 2D and 3D points) reach the scene
    exactly as the numpy arrays the body was written from reach :func:`datamodules.scene.make_scene`, the datasets'
    one scene builder: each history right-aligned on the present, cut to the window, null rows masked (and zero).
    Both ways: with the arrays the validator converted handed on (the route's), and converted by request_to_scene."""
    from datamodules.scene import MAP_RULE_EUCLIDEAN, make_scene
    from datamodules.vocabulary import AgentType, PolylineType
    from serve.featurize import request_to_scene
    from serve.featurize_pool import Featurized, RequestLimits, featurize_forecast
    from serve.runtime import InputSettings
    from serve.schemas import ForecastRequest

    rng = np.random.default_rng(7)
    steps, lengths = 10, [10, 10, 4, 13, 10]  # a short history and one longer than the window
    histories = [np.column_stack([rng.uniform(-60, 60, (n, 2)), rng.uniform(-3, 3, n), rng.uniform(-20, 20, (n, 2))])
                 for n in lengths]
    observed = [np.ones(n, bool) for n in lengths]
    observed[1][[0, 3, 4]] = False
    observed[3][[1, 2, 8]] = False  # row 1 and 2 are older than the window
    observed[4][-1] = False  # not observed at the present
    lanes = [rng.uniform(-70, 70, (n, width)) for n, width in ((7, 2), (5, 3), (2, 2))]
    body = {"agents": [{"id": f"a{i}", "is_ego": i == 0,
                        "history": [row.tolist() if seen else None for row, seen in zip(rows, observed[i])]}
                       for i, rows in enumerate(histories)],
            "lanes": [{"centerline": lane.tolist()} for lane in lanes]}
    raw = json.dumps(body).encode()  # floats round-trip through JSON exactly
    settings = InputSettings(steps, 80.0, MAP_RULE_EUCLIDEAN, False, 20)
    if route == "featurize_forecast":
        featurized = featurize_forecast(raw, time.monotonic(), RequestLimits(settings, 6.0, 60, 6, 64, 64, 1e9))
        assert isinstance(featurized, Featurized), featurized
        scene = featurized.scene
    else:
        scene = request_to_scene(ForecastRequest.model_validate_json(raw), settings)

    states, valid = np.zeros((len(lengths), steps, 5)), np.zeros((len(lengths), steps), bool)
    for i, (rows, seen) in enumerate(zip(histories, observed)):
        window = slice(max(0, len(rows) - steps), None)
        states[i, steps - len(rows[window]):] = np.where(seen[window, None], rows[window], 0.0)
        valid[i, steps - len(rows[window]):] = seen[window]
    expected = make_scene(
        scenario_id="request", track_ids=[f"a{i}" for i in range(len(lengths))], states=states, valid=valid,
        agent_type=np.full(len(lengths), int(AgentType.VEHICLE)), scored_mask=np.ones(len(lengths), bool), ego_index=0,
        present_index=steps - 1, num_history_steps=steps, num_future_steps=0,
        polylines=[lane[:, :2] for lane in lanes], polyline_types=[int(PolylineType.LANE_CENTERLINE)] * len(lanes),
        map_radius_m=80.0, max_polyline_points=20, has_future=False,
    )
    for field in ("agent_history", "agent_history_mask", "agent_type", "map_points", "map_point_mask", "map_type",
                  "origin", "track_ids"):
        got, want = getattr(scene, field), getattr(expected, field)
        assert got.dtype == want.dtype and got.shape == want.shape and got.tobytes() == want.tobytes(), field
    assert scene.rotation == expected.rotation and scene.ego_index == expected.ego_index


def test_lanes_by_centerline_and_by_boundaries_mix(client):
    """One request may give some lanes by centerline and others by boundaries ([x, y] or [x, y, z] points): its map is
    the centerline lanes' followed by the boundary lanes' as the extractor's own function gives them."""
    from serve.featurize import request_to_scene
    from serve.schemas import ForecastRequest

    inputs = client.app.state.runtime.inputs
    body = make_request(num_agents=3)
    by_centerline = {**body, "crosswalks": []}
    edges = [to_world([[x, y] for x in range(-50, 51, 10)]).tolist() for y in (5.25, 8.75)]
    by_boundaries = {**body, "lanes": [{"left_boundary": [[*p, 1.0] for p in edges[0]], "right_boundary": edges[1]}]}
    mixed = {**body, "lanes": body["lanes"] + by_boundaries["lanes"]}
    response = client.post("/v1/forecast", json=mixed)
    assert response.status_code == 200, response.text
    scenes = [request_to_scene(ForecastRequest.model_validate(b), inputs) for b in (mixed, by_centerline, by_boundaries)]
    for name in ("map_points", "map_point_mask", "map_type"):
        np.testing.assert_array_equal(getattr(scenes[0], name),
                                      np.concatenate([getattr(scenes[1], name), getattr(scenes[2], name)]), err_msg=name)


def test_resampling_a_map_costs_its_points_not_lines_times_the_longest(monkeypatch):
    """One line of 10,000 points among 300 short ones: av2's rule and centerlines (by av2's interp_arc) on each, with
    padded arrays of at most twice the points given. Padded all to the longest, a 274 KB request of 2,048
    boundaries once took 40 s and 2 GB to featurize."""
    from av2.geometry.interpolate import interp_arc

    from datamodules import av2_extractor

    rng = np.random.default_rng(0)
    lines = [np.cumsum(rng.normal(size=(n, 3)), axis=0) for n in [10_000] + [2, 3, 5, 17, 64, 65] * 50]
    padded_cells = []
    padded = av2_extractor._interp_arc_padded

    def recording(points, lengths, num):
        padded_cells.append(points.shape[0] * points.shape[1])
        return padded(points, lengths, num)

    monkeypatch.setattr(av2_extractor, "_interp_arc_padded", recording)
    center, radius = np.array([1.0, -2.0]), 4.0
    near = av2_extractor.nearby_lines(lines, center, radius)
    expected = [np.abs(interp_arc(50, line[:, :2]) - center).max(axis=1).min() < radius for line in lines]
    np.testing.assert_array_equal(near, expected)
    assert 0 < near.sum() < len(lines)
    pairs = list(zip(lines[::2], lines[1::2]))
    for (left, right), got in zip(pairs, av2_extractor.lane_centerlines(pairs)):
        np.testing.assert_allclose(got, ((interp_arc(10, left) + interp_arc(10, right)) / 2)[:, :2], atol=1e-9)
    assert sum(padded_cells) <= 2 * 2 * sum(len(line) for line in lines)  # two calls, each within 2x


def test_client_request_featurizes_like_the_extractor(export_artifacts, av2_scenes):
    """serve.client.av2_request through the JSON featurizer gives the AV2 extractor's scene, array for array."""
    from datamodules.av2_extractor import extract_scenario
    from serve.client import av2_request
    from serve.featurize import request_to_scene
    from serve.runtime import InputSettings
    from serve.schemas import ForecastRequest

    for folder in sorted((av2_scenes / "val").iterdir()):
        for radius, boundaries in ((150.0, True), (40.0, False)):
            settings = InputSettings(30, radius, "av2_nearby_linf", boundaries, 12)
            got = request_to_scene(ForecastRequest.model_validate(av2_request(folder)), settings)
            want = extract_scenario(folder, num_history_steps=30, map_radius_m=radius,
                                    include_lane_boundaries=boundaries, max_polyline_points=12)
            assert_same_scene_but_the_future(got, want)


#: The SceneArrays fields a request cannot carry, and what the featurizer legitimately puts there instead.
REQUEST_LACKS = ("agent_future", "agent_future_mask", "has_future", "scored_mask", "drivable_points",
                 "drivable_point_mask")


def assert_same_scene_but_the_future(got, want) -> None:
    """Every field of :class:`datamodules.scene.SceneArrays` equal (floats to 1e-4), except what a request has no
    word for: its future (none: ``has_future`` False, zero steps), which agents the challenge scores (a service
    forecasts every agent, so all of them are "scored"; the extractor marks AV2's scored and focal tracks) and the
    drivable area (read only by the off-road metric, never a model input: a request has none)."""
    import dataclasses

    for field in dataclasses.fields(want):
        if field.name in REQUEST_LACKS:
            continue
        a, b = getattr(got, field.name), getattr(want, field.name)
        if isinstance(b, np.ndarray) and b.dtype.kind == "f":
            assert a.shape == b.shape, f"{field.name}: {a.shape} != {b.shape}"
            np.testing.assert_allclose(a, b, atol=1e-4, err_msg=field.name)
        elif isinstance(b, float):
            assert a == pytest.approx(b, abs=1e-6), field.name
        else:
            np.testing.assert_array_equal(a, b, err_msg=field.name)
            assert np.asarray(a).dtype == np.asarray(b).dtype, field.name
    assert got.has_future is False and got.agent_future.shape[1] == 0 and not got.agent_future_mask.any()
    assert got.scored_mask.dtype == bool and got.scored_mask.shape == want.scored_mask.shape and got.scored_mask.all()
    assert got.drivable_points.shape == (0, 1, 2) and got.drivable_point_mask.shape == (0, 1)


def test_a_model_trained_without_maps_gets_no_map(real_av2_dir):
    """A manifest's inputs.use_map false (a levelX or INTERACTION model trained on scenes without polylines): the
    request's lanes and crosswalks, and an AV2 upload's map, are not featurized into its input, as its DataModule's
    scenes had none (the map was featurized whatever the model was trained on)."""
    from datamodules.av2_extractor import scenario_files
    from serve.app import _scene_from_av2_upload
    from serve.featurize import request_to_scene
    from serve.runtime import InputSettings
    from serve.schemas import ForecastRequest

    request = ForecastRequest.model_validate(make_request())
    parquet, map_json = scenario_files(next(p for p in sorted(real_av2_dir.iterdir()) if p.is_dir()))
    for use_map in (True, False):
        settings = InputSettings(40, 150.0, "av2_nearby_linf", True, 20, use_map=use_map)
        scene = request_to_scene(request, settings)
        upload, _ = _scene_from_av2_upload(parquet.read_bytes(), map_json.read_bytes(), settings)
        assert (scene.num_polylines > 0, upload.num_polylines > 0) == (use_map, use_map)
        assert scene.num_agents == len(request.agents) and upload.num_agents > 0


def test_ego_plan_conditions_the_follower(client):
    """Brake vs go: the ego's given future changes the forecast of the car right behind it.

    With the random-init test model this shows the plan reaches the other agents through the step graph's
    ``ego_plan``/``use_ego_plan`` inputs (transition context and attention), not that the model has learnt to brake.
    """
    go = to_world([[8.0 * 0.1 * (i + 1), 0.0] for i in range(60)]).tolist()
    stop_x = np.cumsum(np.maximum(8.0 - 4.0 * 0.1 * np.arange(1, 61), 0.0) * 0.1)
    brake = to_world(np.stack([stop_x, np.zeros(60)], axis=-1)).tolist()
    answers = {}
    for name, plan in (("go", go), ("brake", brake)):
        out = client.post("/v1/forecast", json=make_request(ego_plan=plan)).json()
        answers[name] = {a["id"]: np.asarray(a["trajectory"]) for a in out["worlds"][0]["agents"]}
    # The ego follows each plan exactly.
    np.testing.assert_allclose(answers["go"]["AV"], go, atol=1e-3)
    np.testing.assert_allclose(answers["brake"]["AV"], brake, atol=1e-3)
    follower_gap = np.abs(answers["go"]["follower"] - answers["brake"]["follower"]).max()
    assert follower_gap > 0.05, f"the follower's forecast moved only {follower_gap:.3g} m between the plans"


def bad_requests():
    def edit(fn):
        body = make_request(num_agents=3)
        fn(body)
        return body

    def row(body, value):
        body["agents"][1]["history"][-1] = value

    yield "nan", edit(lambda b: row(b, [float("nan"), 0, 0, 0, 0])), "history"
    yield "inf", edit(lambda b: row(b, [0, float("inf"), 0, 0, 0])), "history"
    yield "row width", edit(lambda b: row(b, [0, 0, 0, 0])), "history"
    yield "no ego", edit(lambda b: b["agents"][0].update(is_ego=False)), "agents"
    yield "two egos", edit(lambda b: b["agents"][1].update(is_ego=True)), "agents"
    yield "unknown type", edit(lambda b: b["agents"][1].update(type="spaceship")), "type"
    yield "empty history", edit(lambda b: b["agents"][1].update(history=[])), "history"
    yield "duplicate id", edit(lambda b: b["agents"][1].update(id="AV")), "agents"
    yield "horizon 0", edit(lambda b: b.update(horizon_s=0.0)), "horizon_s"
    yield "horizon 7", edit(lambda b: b.update(horizon_s=7.0)), "horizon_s"
    yield "horizon off grid", edit(lambda b: b.update(horizon_s=1.25)), "horizon_s"
    yield "worlds 0", edit(lambda b: b.update(num_worlds=0)), "num_worlds"
    yield "worlds 7", edit(lambda b: b.update(num_worlds=7)), "num_worlds"
    yield "plan too long", edit(lambda b: b.update(ego_plan=[[0, 0]] * 61)), "ego_plan"
    yield "plan nan", edit(lambda b: b.update(ego_plan=[[0, float("nan")]])), "ego_plan"
    yield "lane point width", edit(lambda b: b["lanes"][0]["centerline"].__setitem__(0, [1, 2, 3, 4])), "centerline"
    yield "one boundary", edit(lambda b: b["lanes"][0].update(left_boundary=[[0, 1], [5, 1]])), "lanes"
    yield "crosswalk two forms", edit(lambda b: b["crosswalks"][0].update(edges=[[[0, 0]], [[1, 1]]])), "crosswalks"
    yield "unknown field", edit(lambda b: b.update(extra=1)), "extra"
    # Physical bounds (a fuzzer once overflowed the forecast with finite but huge numbers).
    yield "huge x", edit(lambda b: row(b, [1.8e308, 0, 0, 0, 0])), "history"
    yield "huge vx", edit(lambda b: row(b, [0, 0, 0, 1e239, 0])), "history"
    yield "speed", edit(lambda b: row(b, [0, 0, 0, 150.0, 0])), "history"
    yield "heading", edit(lambda b: row(b, [0, 0, 40.0, 0, 0])), "history"
    far = lambda b: row(b, [*np.add(b["agents"][0]["history"][-1][:2], 5000).tolist(), 0, 0, 0])  # noqa: E731
    yield "far from ego", edit(far), "agents"
    yield "lane point", edit(lambda b: b["lanes"][0]["centerline"].__setitem__(0, [-1e300, 0])), "centerline"
    yield "plan far", edit(lambda b: b.update(ego_plan=[[9e6, 9e6]])), "ego_plan"
    # Numbers are JSON numbers: pydantic's lax mode once took true for 1.0 and "3" for 3.0.
    yield "bool coordinate", edit(lambda b: row(b, [True, False, 0, 0, 0])), "history"
    yield "string number", edit(lambda b: row(b, ["3", 0, 0, 0, 0])), "history"
    yield "bool lane point", edit(lambda b: b["lanes"][0]["centerline"].__setitem__(0, [False, False])), "centerline"
    yield "string horizon", edit(lambda b: b.update(horizon_s="3")), "horizon_s"
    yield "bool worlds", edit(lambda b: b.update(num_worlds=True)), "num_worlds"
    yield "numeric is_ego", edit(lambda b: b["agents"][1].update(is_ego=1)), "is_ego"
    yield "string is_ego", edit(lambda b: b["agents"][1].update(is_ego="true")), "is_ego"
    yield "string is_ego", edit(lambda b: b["agents"][0].update(is_ego="yes")), "is_ego"
    yield "number is_ego", edit(lambda b: b["agents"][0].update(is_ego=1)), "is_ego"


def test_two_egos_or_a_repeated_id_is_named_by_the_agents_indices(client):
    """Two egos or two agents of one id in a list of hundreds: the 422 says which (it said "found 2" or the id alone),
    on a forecast and on a session's frame alike."""
    body = make_request(num_agents=4)
    body["agents"][2]["is_ego"] = True
    two_egos = client.post("/v1/forecast", json=body)
    body = make_request(num_agents=4)
    body["agents"][3]["id"] = body["agents"][1]["id"]
    same_id = client.post("/v1/forecast", json=body)
    for response, said in ((two_egos, "exactly one agent must have is_ego=true, found 2 (agents[0], agents[2])"),
                           (same_id, "duplicate agent id 'follower': agents[3] and agents[1]")):
        assert response.status_code == 422 and response.json()["detail"] == [
            {"loc": ["body", "agents"], "msg": f"Value error, {said}", "type": "value_error"}], response.text
    session_id = client.post("/v1/sessions", json={"lanes": [{"centerline": [[-50, 0], [50, 0]]}]}).json()["session_id"]
    frame = {"agents": [{"id": "AV", "is_ego": True, "state": [0, 0, 0, 8, 0]},
                        {"id": "AV", "state": [5, 0, 0, 8, 0]}]}
    observed = client.post(f"/v1/sessions/{session_id}/observe", json=frame)
    assert observed.status_code == 422 and observed.json()["detail"][0]["msg"] == \
        "Value error, duplicate agent id 'AV': agents[1] and agents[0]", observed.text


def test_an_agent_id_holding_a_nul_is_a_422_naming_it(client):
    """The scene keeps ids in a numpy string array, which drops trailing NULs: an agent "car\\x00" was answered as
    "car", and "car" and "car\\x00" (two agents to the request) as two answers of one id, on a forecast and a
    session's frame alike."""
    said = "Value error, 'car\\x00' holds a NUL character (\\u0000), which an agent id cannot hold"
    body = make_request(num_agents=3)
    body["agents"][2]["id"] = "car\x00"
    forecast = client.post("/v1/forecast", json=body)
    assert forecast.status_code == 422 and forecast.json()["detail"] == [
        {"loc": ["body", "agents", 2, "id"], "msg": said, "type": "value_error"}], forecast.text
    session_id = client.post("/v1/sessions", json={"lanes": [{"centerline": [[-50, 0], [50, 0]]}]}).json()["session_id"]
    frame = {"agents": [{"id": "car", "is_ego": True, "state": [0, 0, 0, 8, 0]},
                        {"id": "car\x00", "state": [5, 0, 0, 8, 0]}]}
    observed = client.post(f"/v1/sessions/{session_id}/observe", json=frame)
    assert observed.status_code == 422 and observed.json()["detail"] == [
        {"loc": ["body", "agents", 1, "id"], "msg": said, "type": "value_error"}], observed.text


def test_an_av2_track_id_holding_a_nul_is_a_422_naming_its_row(av2_upload):
    """The AV2 reader keeps track ids in a numpy string array, which drops trailing NULs: a track "AV\\x00" was read
    as a second ego "AV" (answered, and scored, as "AV")."""
    import io

    import pyarrow.parquet as pq

    client, parquet_bytes, vector_map = av2_upload
    table = pq.read_table(io.BytesIO(parquet_bytes))
    ids = table["track_id"].to_pylist()
    other = next(i for i in ids if i != "AV")
    response = post_av2_with_column(client, table, "track_id", ["AV\x00" if i == other else i for i in ids],
                                    vector_map)
    assert response.status_code == 422 and response.json()["detail"] == [{
        "loc": ["body", "scenario"], "type": "value_error",
        "msg": f"row {ids.index(other)}: track_id 'AV\\x00' holds a NUL character (\\u0000), which a track id "
               f"cannot hold"}], response.text



@pytest.mark.parametrize("column, label", [("object_type", "an object type"), ("scenario_id", "a scenario id")])
def test_an_av2_object_type_or_scenario_id_holding_a_nul_is_a_422_naming_its_row(av2_upload, column, label):
    """docs/serving.md: an AV2 parquet's ``object_type`` or ``scenario_id`` holding a NUL is a 422 naming its row,
    as its ``track_id`` is (above): the reader's one check, shown on the route too."""
    import io

    import pyarrow.parquet as pq

    client, parquet_bytes, vector_map = av2_upload
    table = pq.read_table(io.BytesIO(parquet_bytes))
    values = table[column].to_pylist()
    row = 3
    held = values[row] + "\x00"
    response = post_av2_with_column(client, table, column, [held if i == row else v for i, v in enumerate(values)],
                                    vector_map)
    assert response.status_code == 422 and response.json()["detail"] == [{
        "loc": ["body", "scenario"], "type": "value_error",
        "msg": f"row {row}: {column} {held!r} holds a NUL character (\\u0000), which {label} cannot hold"}], response.text

PLAUSIBILITY_CASES = {
    # name: (row, what check_near_ego says of it as agents[1].history[2], and first_unphysical_row's problem)
    "near": ([100.0, -50.0, 3.0, 20.0, -20.0], None),
    "far": ([5100.0, -50.0, 0.0, 0.0, 0.0], " is 5000 m from the ego's present position; at most 1000 m"),
    "nan x": ([float("nan"), -50.0, 0.0, 0.0, 0.0], ": x is nan; the bound is +-1e+07"),
    "heading": ([100.0, -50.0, 40.0, 0.0, 0.0], ": heading is 40; the bound is +-7"),
    "speed": ([100.0, -50.0, 0.0, 150.0, 0.0], ": vx is 150; the bound is +-100"),
}


@pytest.mark.parametrize("name", sorted(PLAUSIBILITY_CASES))
def test_one_plausibility_rule_for_json_rows_and_arrays(name):
    """Two definitions of a plausible row: check_near_ego (the JSON routes' validators, the AV2 route's plan) tested
    the distance alone, so a NaN row or a 40 rad heading near the ego passed it, while first_unphysical_row (the AV2
    parquet and the sessions' windows) refused them."""
    from serve.schemas import check_near_ego, first_unphysical_row

    ego = (100.0, -50.0)
    row, says = PLAUSIBILITY_CASES[name]
    lists = [[[100.0, -50.0, 0.0, 1.0, 0.0]], [None, [101.0, -50.0, 0.0, 1.0, 0.0], row]]
    names = ["agents[0].history", "agents[1].history"]
    found = first_unphysical_row(np.array([r for rows in lists for r in rows if r is not None]), ego)
    if says is None:
        check_near_ego(lists, ego, names)
        assert found is None
        return
    with pytest.raises(ValueError) as info:
        check_near_ego(lists, ego, names)
    assert str(info.value) == f"agents[1].history[2]{says}"
    assert found.row == 2 and found.problem == says.lstrip(" :").removeprefix("is ")
    # A plan's points are x, y: the same rule on the first two columns.
    with pytest.raises(ValueError) as info:
        check_near_ego([[[100.0, -50.0], [5100.0, -50.0]]], ego, ["ego_plan"])
    assert str(info.value) == "ego_plan[1] is 5000 m from the ego's present position; at most 1000 m"
    with pytest.raises(ValueError) as info:
        check_near_ego([[[100.0, float("nan")]]], ego, ["ego_plan"])
    assert str(info.value) == "ego_plan[0]: y is nan; the bound is +-1e+07"


@pytest.mark.parametrize("name, body, field", list(bad_requests()), ids=[b[0] for b in bad_requests()])
def test_bad_input_is_a_422_naming_the_field(client, name, body, field):
    # json.dumps writes NaN / Infinity tokens, which Python's JSON parser (and so FastAPI) accepts.
    response = client.post("/v1/forecast", content=json.dumps(body), headers={"content-type": "application/json"})
    assert response.status_code == 422, response.text
    locations = [".".join(map(str, e["loc"])) for e in response.json()["detail"]]
    assert any(field in loc for loc in locations), locations


def test_num_worlds_is_bounded_by_the_served_models_worlds(eight_world_artifacts):
    """``num_worlds``' bound is the served model's ``num_targets``, as ``horizon_s``'s is its horizon: the schema's
    bound of 6 refused a model of 8 targets its 7th and 8th worlds on every route, and /v1/model said 6."""
    most = json.loads((eight_world_artifacts / "manifest.json").read_text())["num_targets"]
    assert most == 8
    said = f"is {most + 1}; it must be 1 to {most} (the worlds the served model dreams: its num_targets)"
    refused = [{"loc": ["body", "num_worlds"], "msg": said, "type": "value_error"}]
    with TestClient(create_app(eight_world_artifacts, Settings(warmup=False, featurize_processes=0), api_key="")) as local:
        assert local.get("/v1/model").json()["limits"]["max_num_worlds"] == most
        out = local.post("/v1/forecast", json=make_request(num_agents=3, num_worlds=most))
        assert out.status_code == 200, out.text
        assert len(out.json()["worlds"]) == most
        assert abs(sum(w["probability"] for w in out.json()["worlds"]) - 1) < 1e-5
        over = local.post("/v1/forecast", json=make_request(num_agents=3, num_worlds=most + 1))
        assert over.status_code == 422 and over.json()["detail"] == refused, over.text
        session_id = local.post("/v1/sessions", json={"lanes": [{"centerline": [[-50, 0], [50, 0]]}]}).json()["session_id"]
        frame = {"agents": [{"id": "AV", "is_ego": True, "state": [0.0, 0.0, 0.0, 8.0, 0.0]}], "horizon_s": 1.0}
        observed = local.post(f"/v1/sessions/{session_id}/observe", json={**frame, "num_worlds": most})
        assert observed.status_code == 200 and len(observed.json()["worlds"]) == most, observed.text
        observed = local.post(f"/v1/sessions/{session_id}/observe", json={**frame, "num_worlds": most + 1})
        assert observed.status_code == 422 and observed.json()["detail"] == refused, observed.text
        # The AV2 route's form field is checked before its files are read: these need not be a scenario.
        upload = local.post("/v1/forecast/av2", files={"scenario": b"x", "map": b"{}"}, data={"num_worlds": str(most + 1)})
        assert upload.status_code == 422 and upload.json()["detail"] == refused, upload.text


def test_malformed_json_is_a_422(client):
    response = client.post("/v1/forecast", content=b"{not json", headers={"content-type": "application/json"})
    assert response.status_code == 422


@pytest.mark.parametrize("featurize_processes", [0, 1], ids=["thread", "process"])
def test_a_json_body_after_a_utf8_bom_is_read_on_every_json_route(export_artifacts, featurize_processes):
    """RFC 8259 (8.1) lets a parser ignore a UTF-8 byte-order mark, which Windows tools write: every JSON route reads
    the body after one as without it (it was a 422 "Invalid JSON" naming no cause); anything else stays a 422."""
    bom, json_type = b"\xef\xbb\xbf", {"content-type": "application/json"}
    settings = Settings(warmup=False, featurize_processes=featurize_processes)
    with TestClient(create_app(export_artifacts, settings, api_key="")) as local:
        forecast = local.post("/v1/forecast", content=bom + json.dumps(make_request(num_agents=3)).encode(),
                              headers=json_type)
        assert forecast.status_code == 200, forecast.text
        assert forecast.json()["worlds"] == local.post("/v1/forecast", json=make_request(num_agents=3)).json()["worlds"]
        session = local.post("/v1/sessions", content=bom + b'{"lanes": [{"centerline": [[-50, 0], [50, 0]]}]}',
                             headers=json_type)
        assert session.status_code == 201, session.text
        frame = {"agents": [{"id": "AV", "is_ego": True, "state": [0.0, 0.0, 0.0, 8.0, 0.0]}], "horizon_s": 1.0}
        observed = local.post(f"/v1/sessions/{session.json()['session_id']}/observe",
                              content=bom + json.dumps(frame).encode(), headers=json_type)
        assert observed.status_code == 200, observed.text
        twice = local.post("/v1/forecast", content=bom + bom + b"{}", headers=json_type)  # one mark, not any number
        assert twice.status_code == 422 and twice.json()["detail"][0]["type"] == "json_invalid"


def test_the_av2_routes_json_text_after_a_utf8_bom_is_read_as_without_it(export_artifacts, tmp_path):
    """The AV2 route's map file and its ``ego_plan`` field are JSON text, read as a JSON body is: after one UTF-8
    byte-order mark, as without it (both were a 422 "Invalid JSON" while the JSON route accepted the mark); two marks
    stay a 422 naming the part. ``serve.client.av2_request`` reads such a map file too."""
    from datamodules import av2_extractor
    from datamodules.generate.av2_format import generate_av2_dataset

    generate_av2_dataset(tmp_path, 1, seed=7, num_workers=1, progress=False)
    parquet, map_json = av2_extractor.scenario_files(next(p.parent for p in tmp_path.rglob("scenario_*.parquet")))
    tracks = av2_extractor.read_tracks(parquet)
    ego = tracks.states[list(tracks.track_ids).index(av2_extractor.EGO_TRACK_ID), av2_extractor.PRESENT_INDEX, :2]
    plan = json.dumps([[float(ego[0]) + i, float(ego[1])] for i in range(1, 11)])
    bom, parquet_bytes, map_bytes = b"\xef\xbb\xbf", parquet.read_bytes(), map_json.read_bytes()
    with TestClient(create_app(export_artifacts, Settings(warmup=False, featurize_processes=0), api_key="")) as local:
        def post(map_body: bytes, ego_plan: str):
            return local.post("/v1/forecast/av2", files={"scenario": parquet_bytes, "map": map_body},
                              data={"horizon_s": "1.0", "ego_plan": ego_plan})

        plain = post(map_bytes, plan)
        marked = post(bom + map_bytes, "\ufeff" + plan)
        assert plain.status_code == 200 and marked.status_code == 200, marked.text
        assert marked.json()["worlds"] == plain.json()["worlds"]
        twice_map = post(bom + bom + map_bytes, plan)
        twice_plan = post(map_bytes, "\ufeff\ufeff" + plan)
    assert twice_map.status_code == 422 and twice_map.json()["detail"][0]["loc"] == ["body", "map"], twice_map.text
    assert twice_plan.status_code == 422 and twice_plan.json()["detail"][0]["loc"] == ["body", "ego_plan"]
    # The client's body of the folder reads the map as the server does (it was json's "Unexpected UTF-8 BOM").
    from serve.client import av2_request

    plain_body = av2_request(parquet.parent)
    map_json.write_bytes(bom + map_bytes)
    assert av2_request(parquet.parent) == plain_body


def test_a_map_that_cannot_be_featurized_blames_the_map_not_the_agents(export_artifacts, monkeypatch):
    """A ValueError while featurizing the map (here a crosswalk's edges, as a map the schema let through might give)
    is a 422 saying the map's lanes and crosswalks could not be featurized, located at the map's source: the body of
    POST /v1/forecast, the session of a frame. It was once a 422 at body.agents (the agents were fine), and on the
    observe route a 500."""
    import serve.featurize

    def degenerate(crosswalk):
        raise ValueError("edge1 has no length")

    settings = Settings(warmup=False, featurize_processes=0)
    with TestClient(create_app(export_artifacts, settings, api_key="")) as local:
        session_id = local.post("/v1/sessions", json={"crosswalks": make_request()["crosswalks"]}).json()["session_id"]
        monkeypatch.setattr(serve.featurize, "crosswalk_edges", degenerate)
        forecast = local.post("/v1/forecast", json=make_request(num_agents=3))
        frame = {"agents": [{"id": "AV", "is_ego": True, "state": [0, 0, 0, 8, 0]}]}
        observed = local.post(f"/v1/sessions/{session_id}/observe", json=frame)
    said = "the map's lanes and crosswalks cannot be featurized: edge1 has no length"
    assert forecast.status_code == 422 and forecast.json()["detail"] == [
        {"loc": ["body"], "type": "value_error", "msg": said}], forecast.text
    assert observed.status_code == 422 and observed.json()["detail"] == [
        {"loc": ["path", "session_id"], "type": "value_error", "msg": said}], observed.text


@pytest.fixture(scope="module")
def av2_upload(export_artifacts, tmp_path_factory):
    """A server on the featurizing thread, and a generated AV2 scenario's parquet bytes and map JSON (parsed)."""
    from datamodules import av2_extractor
    from datamodules.generate.av2_format import generate_av2_dataset

    root = tmp_path_factory.mktemp("av2_upload")
    generate_av2_dataset(root, 1, seed=7, num_workers=1, progress=False)
    parquet, map_json = av2_extractor.scenario_files(next(p.parent for p in root.rglob("scenario_*.parquet")))
    with TestClient(create_app(export_artifacts, Settings(warmup=False, featurize_processes=0), api_key="")) as local:
        yield local, parquet.read_bytes(), json.loads(map_json.read_text())


def _first(section: dict) -> str:
    return next(iter(section))


def _set_point(vector_map, section, field, value, axis="x"):
    vector_map[section][_first(vector_map[section])][field][0][axis] = value


def _set_field(vector_map, section, field, value, entry=0):
    vector_map[section][list(vector_map[section])[entry]][field] = value


def _second_lane_takes_the_first_lanes_id(vector_map):
    first, second = list(vector_map["lane_segments"].values())[:2]
    second["id"] = first["id"]


#: (edit of the map, its place in the map, the message); the place names the first entry's key or the second's.
BAD_AV2_MAPS = {
    # Once "cannot read the upload: ValueError: could not convert string to float: 'a'" at body.
    "string_x": (lambda m: _set_point(m, "lane_segments", "left_lane_boundary", "a"),
                 ("lane_segments", 0, "left_lane_boundary", 0, "x"), "is 'a', not a number"),
    # Once located only at body.map (the point named in words).
    "far_y": (lambda m: _set_point(m, "lane_segments", "right_lane_boundary", 1e300, "y"),
              ("lane_segments", 0, "right_lane_boundary", 0, "y"), "y is 1e+300; the bound is +-1e+07"),
    "boolean_z": (lambda m: _set_point(m, "pedestrian_crossings", "edge2", True, "z"),
                  ("pedestrian_crossings", 0, "edge2", 0, "z"), "is True, not a number"),
    "no_z": (lambda m: m["lane_segments"][_first(m["lane_segments"])]["right_lane_boundary"][0].pop("z"),
             ("lane_segments", 0, "right_lane_boundary", 0), "has no 'z'"),
    # Once "malformed map content: IndexError: index 0 is out of bounds for axis 0 with size 0".
    "empty_boundary": (lambda m: _set_field(m, "lane_segments", "left_lane_boundary", []),
                       ("lane_segments", 0, "left_lane_boundary"), "has no points"),
    "empty_edge": (lambda m: _set_field(m, "pedestrian_crossings", "edge1", []),
                   ("pedestrian_crossings", 0, "edge1"), "has no points"),
    "null_boundary": (lambda m: _set_field(m, "lane_segments", "right_lane_boundary", None),
                      ("lane_segments", 0, "right_lane_boundary"), "is null, not a list of points"),
    "two_point_area": (lambda m: _set_field(m, "drivable_areas", "area_boundary",
                                            m["drivable_areas"][_first(m["drivable_areas"])]["area_boundary"][:2]),
                       ("drivable_areas", 0, "area_boundary"), "has 2 point(s); at least 3 are needed"),
    "no_lane_type": (lambda m: m["lane_segments"][_first(m["lane_segments"])].pop("lane_type"),
                     ("lane_segments", 0), "has no 'lane_type'"),
    "unknown_lane_type": (lambda m: _set_field(m, "lane_segments", "lane_type", "HOVERCRAFT"),
                          ("lane_segments", 0), "'HOVERCRAFT' is not a valid LaneType"),
    "string_id": (lambda m: _set_field(m, "lane_segments", "id", "abc"),
                  ("lane_segments", 0, "id"), "is 'abc', not an integer"),
    # av2 keys the lanes by id: one of the two was silently dropped.
    "duplicate_id": (_second_lane_takes_the_first_lanes_id, ("lane_segments", 1, "id"), None),
    "lanes_as_a_list": (lambda m: m.__setitem__("lane_segments", list(m["lane_segments"].values())),
                        ("lane_segments",), "is a list, not an object of entries by id"),
    "null_crossings": (lambda m: m.__setitem__("pedestrian_crossings", None),
                       ("pedestrian_crossings",), "is null, not an object of entries by id"),
    "no_drivable_areas": (lambda m: m.pop("drivable_areas"), ("drivable_areas",), "is missing"),
}


@pytest.mark.parametrize("case", sorted(BAD_AV2_MAPS))
def test_a_bad_av2_map_upload_is_a_422_located_in_the_map(av2_upload, case):
    """Each malformed map entry of ``POST /v1/forecast/av2`` is a 422 at ``body.map`` and its place in the map JSON
    (section, entry key, field, point, coordinate), said without a Python exception's name."""
    import copy

    client, parquet_bytes, vector_map = av2_upload
    edit, place, msg = BAD_AV2_MAPS[case]
    bad = copy.deepcopy(vector_map)
    edit(bad)
    section, *rest = place
    keys = list(vector_map[section])
    loc = ["body", "map", section, *([keys[rest[0]], *rest[1:]] if rest else [])]
    if msg is None:  # the duplicate: the second lane repeats the first's id
        msg = f"{vector_map[section][keys[0]]['id']!r} is also the id of entry {keys[0]!r}"
    response = client.post("/v1/forecast/av2", files={"scenario": parquet_bytes, "map": json.dumps(bad).encode()})
    assert response.status_code == 422, response.text
    assert response.json()["detail"] == [{"loc": loc, "msg": msg, "type": "value_error"}]


def _repeat_message(key: str, count: int = 2) -> str:
    return f"the key {key!r} is given {count} times in one object; give each key once (a JSON parser keeps only the " \
           "last, dropping the others)"


def test_a_repeated_json_key_is_a_422_naming_it_and_where(av2_upload):
    """An object that gives a key twice (two AV2 lane segments under one key, a point's ``x`` twice, ``agents``
    twice) is a 422 naming the key and where it is: every JSON parser of the server kept the last value and dropped
    the others silently (a whole lane, or every agent of the first list), and answered 200."""
    client, parquet_bytes, vector_map = av2_upload
    first, second = list(vector_map["lane_segments"])[:2]
    text = json.dumps(vector_map)
    assert text.count(f'"{second}": {{') == 1
    same_lane_key = text.replace(f'"{second}": {{', f'"{first}": {{')
    point = vector_map["lane_segments"][first]["left_lane_boundary"][0]
    x_twice = text.replace(json.dumps(point)[:-1], json.dumps(point)[:-1] + f', "x": {point["x"] + 1}', 1)
    assert x_twice != text
    for map_text, place in ((same_lane_key, ["lane_segments", first]),
                            (x_twice, ["lane_segments", first, "left_lane_boundary", 0, "x"])):
        response = client.post("/v1/forecast/av2", files={"scenario": parquet_bytes, "map": map_text.encode()})
        assert response.status_code == 422 and response.json()["detail"] == [{
            "loc": ["body", "map", *place], "msg": _repeat_message(place[-1]), "type": "value_error"}], response.text
        session = client.post("/v1/sessions", content=b'{"av2_map": ' + map_text.encode() + b"}",
                              headers={"content-type": "application/json"})
        assert session.status_code == 422 and session.json()["detail"] == [{
            "loc": ["body", "av2_map", *place], "msg": _repeat_message(place[-1]), "type": "value_error"}], session.text

    body = json.dumps(make_request(num_agents=3))
    agents_twice = body.replace('{"scenario_id"', '{"agents": [], "scenario_id"', 1)
    type_thrice = body.replace('"type": "vehicle"', '"type": "bus", "type": "cyclist", "type": "vehicle"', 1)
    escaped = body.replace('"lanes"', '"lanes": [], "\\u006canes"', 1)  # one key, spelt two ways
    for text, loc, count in ((agents_twice, ["body", "agents"], 2), (type_thrice, ["body", "agents", 0, "type"], 3),
                             (escaped, ["body", "lanes"], 2)):
        response = client.post("/v1/forecast", content=text, headers={"content-type": "application/json"})
        assert response.status_code == 422 and response.json()["detail"] == [{
            "loc": loc, "msg": _repeat_message(loc[-1], count), "type": "value_error"}], response.text
    session_id = client.post("/v1/sessions", json={"lanes": [{"centerline": [[-50, 0], [50, 0]]}]}).json()["session_id"]
    frame = '{"agents": [{"id": "AV", "is_ego": true, "state": [0, 0, 0, 1, 0], "state": [0, 0, 0, 8, 0]}]}'
    response = client.post(f"/v1/sessions/{session_id}/observe", content=frame, headers={"content-type": "application/json"})
    assert response.status_code == 422 and response.json()["detail"] == [{
        "loc": ["body", "agents", 0, "state"], "msg": _repeat_message("state"), "type": "value_error"}], response.text
    # Strings that hold quotes and colons are not keys: no repeat is seen where there is none.
    tricky = client.post("/v1/forecast", json=make_request(num_agents=3, scenario_id='a": "b\\": {"c'))
    assert tricky.status_code == 200, tricky.text


def test_first_repeated_key_locates_the_first_repeat_and_never_raises():
    """Its path is keys and list indices in document order, an object's own keys first; text that is not JSON, or
    nested too deep for json, has no repeat it could name (its parser says why), and a repeat nested too deep to
    walk is named without a place rather than raising RecursionError (a 500)."""
    from serve.featurize_pool import first_repeated_key

    assert first_repeated_key(b'{"a": {"b": 1, "b": 2}, "c": [{}, {"d": 1, "d": 2, "d": 3}]}') == (("a",), "b", 2)
    assert first_repeated_key(b'[1, {"x": [{"y": 1, "y": 1}]}]') == ((1, "x", 0), "y", 2)
    assert first_repeated_key('{"k": 1, "\\u006b": 2}') == ((), "k", 2)  # one key, spelt two ways
    assert first_repeated_key(b'{"a": "\\"a\\": 1", "b": {"a": 1}}') is None
    for not_json in (b"{bad", b'{"a": 1, "a": ', b"\xff", b"[" * 100_000 + b"]" * 100_000):
        assert first_repeated_key(not_json) is None
    deep = b"[" * 950 + b'{"a": 1, "a": 2}' + b"]" * 950
    found = first_repeated_key(deep)
    assert found[1:] == ("a", 2) and found[0] in (None, (0,) * 950)


def test_an_av2_map_json_syntax_error_states_its_position_once(av2_upload):
    """orjson's error already is a json.JSONDecodeError: wrapped in another, its text said ``(char 48803): line 1
    column 1 (char 0)``, a second, wrong position. A NaN (which Python's json writes) is said to be no JSON."""
    client, parquet_bytes, vector_map = av2_upload
    text = json.dumps(vector_map)
    cut = len(text) // 2
    nan_text = text.replace('"x": ', '"x": NaN, "_": ', 1)
    nan_at = nan_text.index("NaN")
    expected = {
        text[:cut]: f"unexpected end of data: line 1 column {cut + 1} (char {cut})",
        nan_text: f"unexpected character, expected a JSON value: line 1 column {nan_at + 1} (char {nan_at}) "
                  f"(NaN and Infinity are not JSON numbers)",
    }
    for body, said in expected.items():
        response = client.post("/v1/forecast/av2", files={"scenario": parquet_bytes, "map": body.encode()})
        assert response.status_code == 422 and response.json()["detail"] == [{
            "loc": ["body", "map"], "type": "value_error",
            "msg": f"cannot read the map JSON (truncated or corrupt?): {said}"}], response.text


def test_an_av2_upload_is_observed_once_in_every_stage(av2_upload):
    """docs/serving.md: ``vrd_stage_seconds`` holds one observation per stage for each forecast answered, on every
    forecast route (``tests/test_serve_load.py`` counts ``/v1/forecast`` and session frames): the AV2 upload once
    counted no ``read``. Counted by what this test adds, since the fixture's server is shared."""
    from prometheus_client.parser import text_string_to_metric_families

    client, parquet_bytes, vector_map = av2_upload
    stages = ("read", "featurize_wait", "featurize", "queue", "encode", "dream", "total")

    def counts() -> dict:
        scrape = client.get("/metrics").text
        found = {s.labels["stage"]: s.value for family in text_string_to_metric_families(scrape)
                 for s in family.samples if s.name == "vrd_stage_seconds_count"}
        return {stage: found.get(stage, 0.0) for stage in stages}

    before = counts()
    files = {"scenario": parquet_bytes, "map": json.dumps(vector_map).encode()}
    answered = [client.post("/v1/forecast/av2", files=files, data={"horizon_s": "0.5"}) for _ in range(2)]
    refused = client.post("/v1/forecast/av2", files=files, data={"num_worlds": "0"})  # no forecast: in no stage
    assert [r.status_code for r in answered] == [200, 200] and refused.status_code == 422, refused.text
    after = counts()
    assert {stage: after[stage] - before[stage] for stage in stages} == dict.fromkeys(stages, 2.0)


@pytest.mark.parametrize("column, values, arrow_type", [
    ("position_x", lambda x: [f"{v}" for v in x], "string"),  # "3.5" was read as 3.5, silently
    ("heading", lambda x: [v > 0 for v in x], "bool"),  # True was read as 1.0
    ("velocity_y", lambda x: [[v] for v in x], "list<element: double>"),  # once "unexpected column types: setting ..."
])
def test_an_av2_parquet_state_column_of_no_numbers_is_a_422_naming_it(av2_upload, column, values, arrow_type):
    import io

    import pyarrow.parquet as pq

    client, parquet_bytes, vector_map = av2_upload
    table = pq.read_table(io.BytesIO(parquet_bytes))
    response = post_av2_with_column(client, table, column, values(table[column].to_pylist()), vector_map)
    assert response.status_code == 422 and response.json()["detail"] == [{
        "loc": ["body", "scenario"], "type": "value_error",
        "msg": f"column {column!r} holds {arrow_type}, not numbers"}], response.text


def test_an_unlocated_failure_of_an_av2_upload_blames_neither_file(export_artifacts, tmp_path, monkeypatch):
    """An error that the extractor does not wrap as a DataError (which names the parquet or the map) is a 422 at the
    upload as a whole, saying what failed; it was once located at body.scenario, whichever file caused it."""
    from datamodules import av2_extractor
    from datamodules.generate.av2_format import generate_av2_dataset

    generate_av2_dataset(tmp_path, 1, seed=7, num_workers=1, progress=False)
    parquet, map_json = av2_extractor.scenario_files(next(p.parent for p in tmp_path.rglob("scenario_*.parquet")))

    def failing(*args, **kwargs):
        raise IndexError("index 3 is out of bounds for axis 0 with size 3")

    monkeypatch.setattr(av2_extractor, "extract_scenario", failing)
    with TestClient(create_app(export_artifacts, Settings(warmup=False, featurize_processes=0), api_key="")) as local:
        response = local.post("/v1/forecast/av2", files={"scenario": parquet.read_bytes(), "map": map_json.read_bytes()})
    assert response.status_code == 422 and response.json()["detail"] == [{
        "loc": ["body"], "type": "value_error",
        "msg": "cannot read the upload: IndexError: index 3 is out of bounds for axis 0 with size 3"}], response.text


def test_limits(export_artifacts):
    settings = Settings(max_agents=4, max_polylines=8, max_body_bytes=200_000, warmup=False)
    with TestClient(create_app(export_artifacts, settings)) as small:
        response = small.post("/v1/forecast", json=make_request(num_agents=5))
        assert response.status_code == 422 and "agents" in response.text
        many_lanes = make_request(num_agents=3)
        many_lanes["lanes"] = many_lanes["lanes"] * 3  # 9 lanes
        response = small.post("/v1/forecast", json=many_lanes)
        assert response.status_code == 422 and "lanes" in response.text
        split = make_request(num_agents=3)  # 3 lanes of 61 points: 12 pieces of <= 20 points
        response = small.post("/v1/forecast", json=split)
        assert response.status_code == 422 and "polylines" in response.text

        big = make_request(num_agents=3)
        big["lanes"][0]["centerline"] = big["lanes"][0]["centerline"] * 200
        payload = json.dumps(big).encode()
        assert len(payload) > 200_000
        response = small.post("/v1/forecast", content=payload, headers={"content-type": "application/json"})
        assert response.status_code == 413

        def chunks():  # no Content-Length: the streamed size is counted
            for i in range(0, len(payload), 16384):
                yield payload[i : i + 16384]

        response = small.post("/v1/forecast", content=chunks(), headers={"content-type": "application/json"})
        assert response.status_code == 413
        assert small.get("/healthz").status_code == 200


def test_av2_upload_on_the_real_scenario(client, real_av2_dir):
    from datamodules.av2_extractor import PRESENT_INDEX, read_tracks, scenario_files

    folder = next(p for p in sorted(real_av2_dir.iterdir()) if p.is_dir())
    parquet, map_json = scenario_files(folder)
    files = {"scenario": parquet.read_bytes(), "map": map_json.read_bytes()}
    response = client.post("/v1/forecast/av2", files=files, data={"num_worlds": "2", "horizon_s": "6.0"})
    assert response.status_code == 200, response.text
    out = response.json()
    with_scene = client.post("/v1/forecast/av2", files=files, data={"horizon_s": "0.5", "include_scene": "true"}).json()
    # Every field the answer holds is in the schema the OpenAPI document gives (once scored_track_ids and scene were not).
    schema = client.get("/openapi.json").json()
    answer = schema["paths"]["/v1/forecast/av2"]["post"]["responses"]["200"]["content"]["application/json"]["schema"]
    documented = schema["components"]["schemas"][answer["$ref"].rsplit("/", 1)[1]]["properties"]
    assert set(out) | set(with_scene) <= set(documented) and {"scored_track_ids", "scene"} <= set(with_scene)
    scene = schema["components"]["schemas"]["SceneView"]["properties"]
    assert set(with_scene["scene"]) <= set(scene)
    assert set(with_scene["scene"]["agents"][0]) <= set(schema["components"]["schemas"]["SceneAgent"]["properties"])
    tracks = read_tracks(parquet)
    present = set(tracks.track_ids[tracks.valid[:, PRESENT_INDEX]].tolist())
    scored = set(tracks.track_ids[np.isin(tracks.category, (2, 3)) & tracks.valid[:, PRESENT_INDEX]].tolist())
    assert out["scenario_id"] == folder.name and len(out["worlds"]) == 2
    for world in out["worlds"]:
        ids = {a["id"] for a in world["agents"]}
        assert ids == present
        assert {a["id"] for a in world["agents"] if a["scored"]} == scored  # the AV, say, is never scored
        assert all(len(a["trajectory"]) == 60 for a in world["agents"])
    # City frame out: the AV's first forecast point is near its position at the present.
    av = next(a for a in out["worlds"][0]["agents"] if a["id"] == "AV")
    row = list(tracks.track_ids).index("AV")
    assert np.linalg.norm(np.asarray(av["trajectory"][0]) - tracks.states[row, PRESENT_INDEX, :2]) < 5.0

    for bad, field in (({"scenario": b"not a parquet", "map": files["map"]}, "scenario"),
                       ({"scenario": files["scenario"], "map": b"{not json"}, "map"),
                       ({"scenario": files["scenario"], "map": b'{"lane_segments": 3}'}, "map")):
        response = client.post("/v1/forecast/av2", files=bad)
        assert response.status_code == 422, response.text
        assert field in json.dumps(response.json()["detail"])
    assert client.post("/v1/forecast/av2", files={"map": files["map"]}).status_code == 422


def test_an_av2_form_field_over_its_limit_is_a_422_naming_it(client):
    """A form field that is not a file, over 1 MiB (Starlette's part limit), is a 422 naming the field and the limit,
    as documented on the route; it was Starlette's bare 400 "Part exceeded maximum size of 1024KB.". A file part is
    not held to it (a map of 1.5 MB is the map's own 422), and a field of exactly the limit passes the bound."""
    from serve.app import MAX_FORM_FIELD_BYTES

    files = {"scenario": b"not a parquet", "map": b"{}"}
    for field in ("horizon_s", "ego_plan", "include_scene"):
        response = client.post("/v1/forecast/av2", files=files, data={field: "1" * (MAX_FORM_FIELD_BYTES + 1)})
        assert response.status_code == 422, response.text
        assert response.json()["detail"] == [{
            "loc": ["body", field], "type": "value_error",
            "msg": f"{MAX_FORM_FIELD_BYTES + 1} bytes; a form field that is not a file is at most "
                   f"{MAX_FORM_FIELD_BYTES} bytes"}]
    within = client.post("/v1/forecast/av2", files=files, data={"horizon_s": "1" * MAX_FORM_FIELD_BYTES})
    assert within.status_code == 422 and within.json()["detail"][0]["loc"] == ["body", "horizon_s"]
    assert "form field" not in within.text  # the number's own error, past the bound
    big_map = client.post("/v1/forecast/av2", files={**files, "map": b" " * 1_500_000 + b"{not json"})
    assert big_map.status_code == 422 and "form field" not in big_map.text
    route = client.get("/openapi.json").json()["paths"]["/v1/forecast/av2"]["post"]
    assert f"at most {MAX_FORM_FIELD_BYTES} bytes (a 422 naming the field)" in " ".join(route["description"].split())
    assert "422" in route["responses"]


def test_an_av2_form_field_given_twice_is_a_422_naming_it(client):
    """Two ``map`` files (or two ``horizon_s`` fields) in one upload: FastAPI took the last and dropped the other
    without a word; it is a 422 naming the field."""
    twice_map = client.post("/v1/forecast/av2", files=[("scenario", b"x"), ("map", b"{}"), ("map", b"[]")])
    twice_field = client.post("/v1/forecast/av2", files={"scenario": b"x", "map": b"{}"},
                              data={"horizon_s": ["1.0", "2.0"]})
    assert twice_map.status_code == 422 and twice_map.json()["detail"] == [
        {"loc": ["body", "map"], "msg": "given 2 times; give each field once", "type": "value_error"}], twice_map.text
    assert twice_field.status_code == 422 and twice_field.json()["detail"][0]["loc"] == ["body", "horizon_s"]
    assert twice_field.json()["detail"][0]["msg"] == "given 2 times; give each field once"


def test_an_av2_form_field_the_route_does_not_take_is_a_422_naming_it(client):
    """A misspelt form field (``num_world``, ``ego-plan``) or an extra file was ignored, so the client got one world
    or the planner's own answer without a word; as an unknown field of a JSON body, it is a 422 naming it and the
    route's fields."""
    fields = "scenario, map, horizon_s, num_worlds, ego_plan, include_scene"
    files = {"scenario": b"x", "map": b"{}"}
    for data, extra_files, name in (({"num_world": "6"}, {}, "num_world"), ({"ego-plan": "[[0, 0]]"}, {}, "ego-plan"),
                                    ({}, {"maps": b"{}"}, "maps")):
        response = client.post("/v1/forecast/av2", files={**files, **extra_files}, data=data)
        assert response.status_code == 422 and response.json()["detail"] == [{
            "loc": ["body", name], "msg": f"not a field of this route; its fields are {fields}",
            "type": "value_error"}], response.text


def test_av2_ego_plan_is_parsed_only_within_its_bound(client, real_av2_dir, monkeypatch):
    """The AV2 route's ``ego_plan`` form field is parsed on the event loop before the request is queued (so that a
    bad plan is a 422 however full the queue is), and only within its bound of 64 KiB: an 8 MB plan parsed there once
    held every other request and probe for about half a second. A plan on the real scene is served."""
    import serve.app
    from datamodules.av2_extractor import PRESENT_INDEX, read_tracks, scenario_files

    parse, parsed = serve.app._EGO_PLAN.validate_json, []

    class Recording:
        def validate_json(self, raw):
            parsed.append(len(raw))
            return parse(raw)

    monkeypatch.setattr(serve.app, "_EGO_PLAN", Recording())
    folder = next(p for p in sorted(real_av2_dir.iterdir()) if p.is_dir())
    parquet, map_json = scenario_files(folder)
    tracks = read_tracks(parquet)
    ego = tracks.states[list(tracks.track_ids).index("AV"), PRESENT_INDEX, :2]
    files = {"scenario": parquet.read_bytes(), "map": map_json.read_bytes()}
    plan = json.dumps([[float(ego[0]) + i, float(ego[1])] for i in range(1, 6)])
    response = client.post("/v1/forecast/av2", files=files, data={"horizon_s": "0.5", "ego_plan": plan})
    assert response.status_code == 200, response.text
    response = client.post("/v1/forecast/av2", files=files, data={"ego_plan": "[[0, 0], [1]"})
    assert response.status_code == 422 and response.json()["detail"][0]["loc"] == ["body", "ego_plan"], response.text
    huge = json.dumps([[float(ego[0]), float(ego[1])]] * 20_000)  # 0.7 MB (Starlette refuses a field over 1 MB: 400)
    response = client.post("/v1/forecast/av2", files=files, data={"ego_plan": huge})
    assert response.status_code == 422 and response.json()["detail"][0]["loc"] == ["body", "ego_plan"], response.text
    assert f"{len(huge)} characters; at most {serve.app.MAX_EGO_PLAN_CHARS}" in response.json()["detail"][0]["msg"]
    assert parsed == [len(plan), len("[[0, 0], [1]")]  # the huge one was never parsed


def test_av2_upload_is_held_to_the_physical_bounds(client, real_av2_dir):
    """The JSON route's bounds hold for a parquet's observed rows, the map near the ego and the ego_plan: a 422 naming
    the track and the timestep (once served, with a car at x = 1e12 m: a forecast of garbage)."""
    import io

    import pyarrow as pa
    import pyarrow.parquet as pq

    from datamodules.av2_extractor import scenario_files

    parquet, map_json = scenario_files(next(p for p in sorted(real_av2_dir.iterdir()) if p.is_dir()))
    table = pq.read_table(parquet)
    row = next(i for i, (track, step) in enumerate(zip(table["track_id"].to_pylist(), table["timestep"].to_pylist()))
               if track != "AV" and step == 7)
    track = table["track_id"][row].as_py()
    ego = [i for i, t in enumerate(table["track_id"].to_pylist()) if t == "AV"]
    ego_x = table["position_x"][ego[49]].as_py()

    def with_value(column: str, value: float) -> bytes:
        values = table[column].to_numpy().copy()
        values[row] = value
        out = io.BytesIO()
        pq.write_table(table.set_column(table.column_names.index(column), column, pa.array(values)), out)
        return out.getvalue()

    for column, value, says in (("position_x", 1e12, "position_x is 1e+12; the bound is +-1e+07"),
                                ("velocity_y", -150.0, "velocity_y is -150; the bound is +-100"),
                                ("position_x", ego_x + 5000.0, "m from the ego's present position; at most 1000 m")):
        files = {"scenario": with_value(column, value), "map": map_json.read_bytes()}
        response = client.post("/v1/forecast/av2", files=files)
        assert response.status_code == 422, response.text[:300]
        [issue] = response.json()["detail"]
        assert issue["loc"] == ["body", "scenario"] and issue["msg"].startswith(f"track '{track}' at timestep 7: ")
        assert says in issue["msg"]
    far_plan = json.dumps([[ego_x + 5000.0, table["position_y"][ego[49]].as_py()]])
    response = client.post("/v1/forecast/av2", files={"scenario": parquet.read_bytes(), "map": map_json.read_bytes()},
                           data={"ego_plan": far_plan})
    assert response.status_code == 422, response.text[:300]
    assert response.json()["detail"] == [{"loc": ["body", "ego_plan"], "type": "value_error", "msg":
                                          "ego_plan[0] is 5000 m from the ego's present position; at most 1000 m"}]
    vector_map = json.loads(map_json.read_text())
    for lane in vector_map["lane_segments"].values():  # every lane's left boundary far out: the near ones too
        lane["left_lane_boundary"] = [{"x": 1e30, "y": 0.0, "z": 0.0}] * 3
    response = client.post("/v1/forecast/av2", files={"scenario": parquet.read_bytes(), "map": json.dumps(vector_map)})
    first = next(iter(vector_map["lane_segments"]))  # the map's first point past the bound, located in the map
    assert response.status_code == 422 and response.json()["detail"] == [{
        "loc": ["body", "map", "lane_segments", first, "left_lane_boundary", 0, "x"], "type": "value_error",
        "msg": "x is 1e+30; the bound is +-1e+07"}], response.text[:300]


def test_av2_upload_of_more_rows_than_max_agents_tracks_is_refused_unread(client, real_av2_dir):
    """The track grid takes 110 steps a track: 100,000 one-row tracks before the window (a 0.28 MB parquet) once
    took 9.9 s and 1.3 GB, and were served. A file of more rows than max_agents full tracks is refused by its footer."""
    import io

    import pyarrow as pa
    import pyarrow.parquet as pq

    from datamodules.av2_extractor import NUM_STEPS, scenario_files

    parquet, map_json = scenario_files(next(p for p in sorted(real_av2_dir.iterdir()) if p.is_dir()))
    table = pq.read_table(parquet)
    ego = table.filter(pa.compute.equal(table["track_id"], "AV"))
    limit = client.app.state.settings.max_agents * NUM_STEPS
    extra = ego.slice(0, 1).take(np.zeros(limit, dtype=np.int64))  # step 0: before the window, so never an agent
    extra = extra.set_column(extra.column_names.index("track_id"), "track_id", pa.array([f"t{i}" for i in range(limit)]))
    out = io.BytesIO()
    pq.write_table(pa.concat_tables([ego, extra]), out)
    response = client.post("/v1/forecast/av2", files={"scenario": out.getvalue(), "map": map_json.read_bytes()})
    assert response.status_code == 422, response.text[:300]
    assert response.json()["detail"] == [{"loc": ["body", "scenario"], "type": "value_error",
                                          "msg": f"{limit + ego.num_rows} rows; at most {limit} are read"}]


def _ego_and_copies(parquet, count: int, **columns):
    """The real scenario's ego track and ``count`` copies of its first row, with ``columns`` (name -> values) set."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pq.read_table(parquet)
    ego = table.filter(pa.compute.equal(table["track_id"], "AV"))
    extra = ego.slice(0, 1).take(np.zeros(count, dtype=np.int64))
    for name, values in columns.items():
        extra = extra.set_column(extra.column_names.index(name), name, pa.array(values, extra.schema.field(name).type))
    return pa.concat_tables([ego, extra])


def _parquet_bytes(table, **options) -> bytes:
    import io

    import pyarrow.parquet as pq

    out = io.BytesIO()
    pq.write_table(table, out, **options)
    return out.getvalue()


def test_av2_upload_within_the_row_bound_is_refused_before_its_cost(client, real_av2_dir):
    """A parquet under the row bound (max_agents whole tracks) could still cost GBs: 28,000 distinct ids of 20,000
    characters (a 0.18 MB zstd file) took 19 s and 7.4 GB and were served; one object_type of 20,000 characters on
    28,000 rows (0.09 MB) took 5 s and 1.5 GB; 28,000 one-row tracks before the window took 1 s and 0.3 GB, and were
    served. Each is now refused, naming the limit, from the footer or the dictionaries, before the grid is built."""
    from serve.app import MAX_TRACKS_PER_AGENT

    from datamodules.av2_extractor import MAX_BYTES_PER_ROW, MAX_STRING_CHARS, NUM_STEPS, scenario_files

    parquet, map_json = scenario_files(next(p for p in sorted(real_av2_dir.iterdir()) if p.is_dir()))
    max_agents = client.app.state.settings.max_agents
    ego_rows = _ego_and_copies(parquet, 0).num_rows
    count = max_agents * NUM_STEPS - ego_rows  # at the row bound, so the old check let it through
    many_tracks = _ego_and_copies(parquet, count, track_id=[f"t{i}" for i in range(count)])
    # A few rows suffice for the refusal (the old cost grew with the rows; the test need not hold 0.5 GB of them).
    long_type = _ego_and_copies(parquet, 100, track_id=[f"t{i}" for i in range(100)], object_type=["v" * 20000] * 100)
    long_ids = [f"{i:0600d}" for i in range(count)]  # distinct: plain-encoded, 600 bytes a row uncompressed
    cases = (
        (_parquet_bytes(many_tracks),
         f"{count + 1} distinct track_id values; at most {MAX_TRACKS_PER_AGENT * max_agents} are read"),
        (_parquet_bytes(long_type, compression="zstd"),
         f"row {ego_rows}: object_type of 20000 characters; at most {MAX_STRING_CHARS}"),
        (_parquet_bytes(_ego_and_copies(parquet, count, track_id=long_ids), compression="zstd"), None),
    )
    for body, says in cases:
        response = client.post("/v1/forecast/av2", files={"scenario": body, "map": map_json.read_bytes()})
        assert response.status_code == 422, response.text[:300]
        [issue] = response.json()["detail"]
        assert issue["loc"] == ["body", "scenario"], issue
        if says is None:  # the footer's uncompressed size: over 600 bytes a row in track_id alone
            limit = max_agents * NUM_STEPS * MAX_BYTES_PER_ROW
            assert issue["msg"].startswith("the columns read take "), issue
            assert issue["msg"].endswith(f"bytes uncompressed; at most {limit} ({MAX_BYTES_PER_ROW} a row)"), issue
            assert int(issue["msg"].split()[4]) > count * 600
        else:
            assert issue["msg"] == says, issue


def test_av2_upload_of_too_many_agents_is_refused_before_its_scene(client, real_av2_dir, monkeypatch):
    """More agents than max_agents (tracks in the observation window) was refused only after the scene was built for
    all of them (28,000 one-row tracks at the present: 3.3 s and 0.7 GB), and the parquet was read twice. Now it is
    refused after the one read of the tracks, with the same answer, and a served upload reads its parquet once."""
    from datamodules import av2_extractor

    parquet, map_json = av2_extractor.scenario_files(next(p for p in sorted(real_av2_dir.iterdir()) if p.is_dir()))
    reads, scenes = [], []
    read_tracks, make_scene = av2_extractor.read_tracks, av2_extractor.make_scene
    monkeypatch.setattr(av2_extractor, "read_tracks", lambda *a, **k: reads.append(a) or read_tracks(*a, **k))
    monkeypatch.setattr(av2_extractor, "make_scene", lambda **k: scenes.append(len(k["track_ids"])) or make_scene(**k))
    max_agents = client.app.state.settings.max_agents
    count = 4 * max_agents - 1  # under the bound on distinct tracks; one row each, at the present
    table = _ego_and_copies(parquet, count, track_id=[f"t{i}" for i in range(count)],
                            timestep=[av2_extractor.PRESENT_INDEX] * count)
    response = client.post("/v1/forecast/av2", files={"scenario": _parquet_bytes(table), "map": map_json.read_bytes()})
    assert response.status_code == 422, response.text[:300]
    assert response.json()["detail"] == [{"loc": ["body", "scenario"], "type": "value_error",
                                          "msg": f"{count + 1} tracks; at most {max_agents}"}]
    assert len(reads) == 1 and scenes == []

    reads.clear()
    response = client.post("/v1/forecast/av2", files={"scenario": parquet.read_bytes(), "map": map_json.read_bytes()})
    assert response.status_code == 200, response.text[:300]
    tracks = read_tracks(parquet)
    agents = av2_extractor.observed_in_window(tracks.valid, client.app.state.runtime.inputs.num_history_steps)
    assert len(reads) == 1 and scenes == [int(agents.sum())]


def test_av2_upload_does_not_pad_the_drivable_area(client, real_av2_dir):
    """The drivable area is the off-road metric's, which the server does not compute: an upload's scene leaves it out.
    Padded to the longest ring, 2,000 triangles and one ring of 20,000 points near the ego (a 1.6 MB map) once cost
    9 s and 0.7 GB, and an 8 MB map could take tens of GB."""
    from serve.app import _scene_from_av2_upload

    from datamodules.av2_extractor import scenario_files

    parquet, map_json = scenario_files(next(p for p in sorted(real_av2_dir.iterdir()) if p.is_dir()))
    vector_map = json.loads(map_json.read_text())
    near_ego = (-432.5, 1344.0)  # the AV at the present
    ring = [{"x": near_ego[0] + 10 * math.cos(a), "y": near_ego[1] + 10 * math.sin(a), "z": 0.0}
            for a in np.linspace(0, 6, 2000)]
    triangle = [{"x": near_ego[0] + dx, "y": near_ego[1] + dy, "z": 0.0} for dx, dy in ((0, 0), (1, 0), (0, 1))]
    vector_map["drivable_areas"] = {str(i): {"id": i, "area_boundary": ring if i == 0 else triangle} for i in range(201)}
    scene, _ = _scene_from_av2_upload(parquet.read_bytes(), json.dumps(vector_map).encode(), client.app.state.runtime.inputs)
    assert scene.drivable_points.shape[0] == 0 and scene.num_polylines > 0


def test_start_up_fails_clearly_on_bad_artifacts(export_artifacts, tmp_path):
    with pytest.raises(ArtifactError, match="does not exist"):
        create_app(tmp_path / "missing")
    copy = tmp_path / "copy"
    shutil.copytree(export_artifacts, copy)
    with open(copy / "encoder.onnx", "r+b") as handle:
        handle.seek(100)
        handle.write(b"\x00" * 64)
    with pytest.raises(ArtifactError, match="sha256"):
        create_app(copy)


def test_serving_never_imports_torch(export_artifacts):
    code = (
        "import sys, json\n"
        "from fastapi.testclient import TestClient\n"
        "from serve.app import create_app\n"
        "import serve.__main__\n"
        f"c = TestClient(create_app({str(export_artifacts)!r}))\n"
        f"r = c.post('/v1/forecast', json=json.loads({json.dumps(make_request(num_agents=3))!r}))\n"
        "assert r.status_code == 200, r.text\n"
        "bad = [m for m in sys.modules if m == 'torch' or m.startswith(('torch.', 'lightning'))]\n"
        "print(json.dumps(bad))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    assert json.loads(result.stdout.strip().splitlines()[-1]) == []


def test_real_uvicorn_process(export_artifacts, tmp_path):
    import httpx

    from server_process import running_server

    log_path = tmp_path / "server.log"
    with running_server(export_artifacts, log_path) as url:
        response = httpx.post(f"{url}/v1/forecast", json=make_request(num_agents=4, num_worlds=2), timeout=30)
        assert response.status_code == 200
        assert len(response.json()["worlds"]) == 2
        assert httpx.post(f"{url}/v1/forecast", json={"agents": []}, timeout=30).status_code == 422
    lines = [json.loads(line) for line in log_path.read_text().splitlines() if line.startswith("{")]
    requests = [r for r in lines if r.get("event") == "request" and r.get("path") == "/v1/forecast"]
    assert [r["status"] for r in requests] == [200, 422]
    assert "timing_ms" in requests[0] and requests[0]["duration_ms"] > 0


def test_serve_refuses_to_start_without_artifacts(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "serve", "--artifacts", str(tmp_path / "missing")],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 2 and "cannot start" in result.stderr


def _missing_manifest(folder: Path) -> None:
    (folder / "manifest.json").unlink()


def _corrupt_graph(folder: Path) -> None:
    """Garbage in the encoder's file, with the manifest's sha256 of the garbage: onnxruntime must refuse it."""
    import hashlib

    garbage = b"not an onnx graph" * 64
    (folder / "encoder.onnx").write_bytes(garbage)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["graphs"]["encoder"]["sha256"] = hashlib.sha256(garbage).hexdigest()
    (folder / "manifest.json").write_text(json.dumps(manifest))


def _sha_mismatch(folder: Path) -> None:
    with open(folder / "rssm_step.onnx", "r+b") as handle:
        handle.seek(100)
        handle.write(b"\x00" * 64)


@pytest.mark.parametrize("spoil", [_missing_manifest, _corrupt_graph, _sha_mismatch],
                         ids=["missing manifest", "corrupt graph", "sha256 mismatch"])
def test_serve_refuses_bad_artifacts_in_one_line(spoil, export_artifacts, tmp_path):
    """Artifacts that cannot be served stop ``vrd serve`` with one line and exit status 2, before it binds its port
    (with ``--workers 2``, since refused, each worker once printed a traceback and uvicorn started it again, for
    ever)."""
    from serve.runtime import Runtime

    folder = tmp_path / "artifacts"
    shutil.copytree(export_artifacts, folder)
    spoil(folder)
    with pytest.raises(ArtifactError) as expected:
        Runtime(folder)
    result = subprocess.run(
        [sys.executable, "-m", "serve", "--artifacts", str(folder), "--port", "1"],
        cwd=REPO, capture_output=True, text=True, timeout=30,
    )
    assert (result.returncode, result.stderr) == (2, f"vrd serve: cannot start: {expected.value}\n")


def test_a_request_is_featurized_over_the_history_the_model_observed_in_training():
    """With inputs.observed_history_steps 10 (INTERACTION's cases), a request's older rows are not read and an agent
    seen only before the last second is left out, as a case's scene has it; with the whole window observable (every
    other dataset) the request is featurized as before."""
    from serve.featurize import request_to_scene
    from serve.runtime import InputSettings
    from serve.schemas import ForecastRequest

    body = make_request(num_agents=4)
    body["agents"][3]["history"][-10:] = [None] * 10  # car3: its rows end a second before the present
    request = ForecastRequest.model_validate(body)
    whole = request_to_scene(request, InputSettings(40, 150.0, "euclidean_any_point", True, 20))
    cases = request_to_scene(request, InputSettings(40, 150.0, "euclidean_any_point", True, 20,
                                                    observed_history_steps=10))
    assert list(whole.track_ids) == ["AV", "follower", "car2", "car3"]
    assert list(cases.track_ids) == ["AV", "follower", "car2"]
    np.testing.assert_array_equal(cases.agent_history_mask[:, 30:], whole.agent_history_mask[:3, 30:])
    assert not cases.agent_history_mask[:, :30].any() and whole.agent_history_mask[0, :30].all()
    assert not cases.agent_history[:, :30].any()
    np.testing.assert_array_equal(cases.agent_history[:, 30:], whole.agent_history[:3, 30:])


def test_av2s_nearby_rule_resamples_only_the_lines_whose_box_is_near(monkeypatch):
    """A line whose points' bounding box is the radius or more from the center cannot be near (its resampled points
    lie within the box), so it is not resampled: a session's frame once resampled every line of its map, near or
    not (a million points: 0.3 s of featurizing in every frame). The answer is av2's, line by line."""
    from av2.geometry.interpolate import interp_arc

    from datamodules import av2_extractor

    rng = np.random.default_rng(1)
    center, radius = np.array([3.0, -4.0]), 150.0
    starts = rng.uniform(-600, 600, size=(400, 2))
    lines = [start + np.cumsum(rng.normal(scale=8.0, size=(int(n), 2)), axis=0)
             for start, n in zip(starts, rng.integers(2, 40, size=400))]
    # Boxes just outside and just inside the radius, and a line that crosses the radius between its two points.
    lines += [np.array([[center[0] + radius, 0.0], [center[0] + radius + 5, 1.0]]),
              np.array([[center[0] + radius - 1e-3, 0.0], [center[0] + radius + 5, 1.0]]),
              np.array([[center[0] - 400, center[1]], [center[0] + 400, center[1] + 1]])]
    resampled = []
    interp = av2_extractor._interp_arc_lines

    def recording(given, num):
        resampled.extend(given)
        return interp(given, num)

    monkeypatch.setattr(av2_extractor, "_interp_arc_lines", recording)
    near = av2_extractor.nearby_lines(lines, center, radius)
    expected = [np.abs(interp_arc(50, line) - center).max(axis=1).min() < radius for line in lines]
    np.testing.assert_array_equal(near, expected)
    assert near[-3:].tolist() == [False, True, True] and 0 < near.sum() < len(lines) / 2
    box_gap = [np.maximum(np.maximum(line.min(0) - center, center - line.max(0)), 0).max() for line in lines]
    assert len(resampled) == sum(gap < radius + av2_extractor.BOX_MARGIN_M for gap in box_gap) < len(lines) / 2


def test_a_map_too_dense_near_the_ego_is_refused_before_its_scene_is_built(export_artifacts, monkeypatch):
    """With av2's rule the near lines are kept whole, so their pieces (as make_scene cuts them) are counted before
    the scene is built: a session frame on such a map once built the whole scene, 0.4 s of the featurizing thread,
    to be refused every time. The count and the message are those of the scene that would have been built."""
    import serve.featurize
    from serve.runtime import Runtime
    from serve.schemas import SessionCreate

    inputs = Runtime(export_artifacts).inputs
    lanes = [{"centerline": [[float(i), j * 0.5] for j in range(n)]} for i, n in enumerate([2, 3, 20, 21, 39, 200] * 4)]
    session_map = serve.featurize.MapArrays.of(SessionCreate.model_validate({"lanes": lanes}))

    class Agent:
        id, type, is_ego = "AV", "vehicle", True

    steps = inputs.num_history_steps
    states, valid = np.zeros((1, steps, 5)), np.ones((1, steps), bool)
    built = serve.featurize.tracks_to_scene("x", [Agent()], states, valid, session_map, inputs, max_polylines=10_000)
    built_scenes, make_scene = [], serve.featurize.make_scene
    monkeypatch.setattr(serve.featurize, "make_scene", lambda **kw: built_scenes.append(1) or make_scene(**kw))
    with pytest.raises(serve.featurize.RequestError) as refused:
        serve.featurize.tracks_to_scene("x", [Agent()], states, valid, session_map, inputs,
                                        max_polylines=built.num_polylines - 1)
    assert refused.value.message.startswith(f"the map gives {built.num_polylines} polylines of at most "
                                            f"{inputs.max_polyline_points} points")
    assert built_scenes == []  # refused before the scene was built
    serve.featurize.tracks_to_scene("x", [Agent()], states, valid, session_map, inputs,
                                    max_polylines=built.num_polylines)  # at the bound: served
    assert built_scenes == [1]


def test_av2_upload_reads_only_the_history_the_model_observed(export_artifacts, real_av2_dir, tmp_path):
    """A manifest observing 10 of its history steps (INTERACTION's cases): the AV2 upload's scene kept the rows
    before them and the agents seen only there (its ``scene`` listed those rows; they counted against max_agents),
    where the JSON route of the same scenario leaves them out (serve.featurize.tracks_to_scene)."""
    from datamodules.av2_extractor import PRESENT_INDEX, read_tracks, scenario_files
    from serve.client import av2_request

    observed = 10
    artifacts = tmp_path / "artifacts"
    shutil.copytree(export_artifacts, artifacts)
    manifest = json.loads((artifacts / "manifest.json").read_text())
    manifest["inputs"]["observed_history_steps"] = observed
    (artifacts / "manifest.json").write_text(json.dumps(manifest))
    folder = next(p for p in sorted(real_av2_dir.iterdir()) if p.is_dir())
    parquet, map_json = scenario_files(folder)
    tracks = read_tracks(parquet)
    window = tracks.valid[:, PRESENT_INDEX + 1 - observed : PRESENT_INDEX + 1]
    older = tracks.valid[:, PRESENT_INDEX + 1 - manifest["inputs"]["num_history_steps"] : PRESENT_INDEX + 1 - observed]
    assert (older.any(axis=1) & ~window.any(axis=1)).any()  # the scenario has agents seen only before the window
    with TestClient(create_app(artifacts)) as c:
        files = {"scenario": parquet.read_bytes(), "map": map_json.read_bytes()}
        upload = c.post("/v1/forecast/av2", files=files, data={"horizon_s": "2.0", "include_scene": "true"})
        plain = c.post("/v1/forecast", json=av2_request(folder, horizon_s=2.0))
    assert upload.status_code == 200 and plain.status_code == 200, (upload.text, plain.text)
    upload, plain = upload.json(), plain.json()
    rows = {track_id: int(window[i].sum()) for i, track_id in enumerate(tracks.track_ids.tolist())}
    assert {a["id"]: len(a["history"]) for a in upload["scene"]["agents"]} == {
        a["id"]: rows[a["id"]] for a in upload["scene"]["agents"]
    }
    for got, want in zip(upload["worlds"], plain["worlds"]):
        assert [a["id"] for a in got["agents"]] == [a["id"] for a in want["agents"]]
        np.testing.assert_allclose([a["trajectory"] for a in got["agents"]],
                                   [a["trajectory"] for a in want["agents"]], atol=1e-3)


def test_the_enforced_limits_are_readmes_numbers():
    """README's "Errors and limits" and the data readers' bounds, as numbers: the tests above and
    ``tests/test_av2_datamodule.py`` check each limit where the code draws it, by its constant; this holds the
    constants to the figures README gives."""
    import serve.app
    from datamodules import av2_extractor, bounds
    from serve.schemas import MAX_DISTANCE_FROM_EGO_M

    assert (bounds.MAX_COORDINATE_M, bounds.MAX_SPEED_MPS, bounds.MAX_HEADING_RAD, bounds.MAX_AGENT_SIZE_M) == (
        1e7, 100.0, 7.0, 100.0)  # +-1e7 m, +-100 m/s, +-7 rad, a box length or width of 100 m
    assert MAX_DISTANCE_FROM_EGO_M == 1000.0  # every history row and ego_plan point within 1,000 m of the ego
    assert Settings().max_agents * av2_extractor.NUM_STEPS == 256 * 110  # 256 whole tracks of 110 rows
    assert av2_extractor.MAX_BYTES_PER_ROW == 512 and av2_extractor.MAX_STRING_CHARS == 128
    assert Settings().max_agents * serve.app.MAX_TRACKS_PER_AGENT == 1024  # 1,024 distinct tracks, 4 per agent
    assert av2_extractor.MAX_SCENARIO_ROWS == 10_000 * 110  # dataset files: 10,000 whole tracks
    assert serve.app.MAX_FORM_FIELD_BYTES == 1_048_576 and serve.app.MAX_EGO_PLAN_CHARS == 64 * 1024
    # README's table: a body of the size limit (8 MiB) takes 6.7 s at 10 Mbit/s, within the 10 s body timeout
    seconds = Settings().max_body_bytes * 8 / 10e6
    assert Settings().max_body_bytes == 8 * 2**20 and round(seconds, 1) == 6.7 < Settings().body_timeout_s == 10
