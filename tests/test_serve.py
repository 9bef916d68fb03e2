"""The forecast service: routes, validation, limits, parity with torch, the AV2 upload, and a real uvicorn process."""

from __future__ import annotations

import json
import math
import os
import shutil
import socket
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


def test_http_answer_matches_the_torch_model(client, torch_model):
    import torch

    from datamodules.scene import to_dataset_frame
    from serve.featurize import plan_to_scene, request_to_scene, scene_feeds
    from serve.schemas import ForecastRequest

    plan = to_world([[8.0 * 0.1 * (i + 1), 0.0] for i in range(30)]).tolist()
    for extra in ({"num_worlds": 6}, {"num_worlds": 2, "ego_plan": plan}):
        body = make_request(num_agents=9, **extra)
        out = client.post("/v1/forecast", json=body).json()
        scene = request_to_scene(ForecastRequest.model_validate(body))
        feeds = {k: torch.from_numpy(v) for k, v in scene_feeds(scene).items()}
        ego_plan = None if "ego_plan" not in extra else torch.from_numpy(plan_to_scene(plan, scene))
        with torch.no_grad():
            trajectories, probabilities = torch_model.forecast(feeds, extra["num_worlds"], ego_plan)
        expected = to_dataset_frame(trajectories[0].double().numpy(), scene.origin, scene.rotation)
        got = np.array([[a["trajectory"] for a in w["agents"]] for w in out["worlds"]])
        assert got.shape == expected.shape
        assert np.abs(got - expected).max() <= 1e-3
        np.testing.assert_allclose([w["probability"] for w in out["worlds"]], probabilities[0].numpy(), atol=1e-5)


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
    yield "lane point width", edit(lambda b: b["lanes"][0]["centerline"].__setitem__(0, [1, 2, 3])), "centerline"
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


@pytest.mark.parametrize("name, body, field", list(bad_requests()), ids=[b[0] for b in bad_requests()])
def test_bad_input_is_a_422_naming_the_field(client, name, body, field):
    # json.dumps writes NaN / Infinity tokens, which Python's JSON parser (and so FastAPI) accepts.
    response = client.post("/v1/forecast", content=json.dumps(body), headers={"content-type": "application/json"})
    assert response.status_code == 422, response.text
    locations = [".".join(map(str, e["loc"])) for e in response.json()["detail"]]
    assert any(field in loc for loc in locations), locations


def test_malformed_json_is_a_422(client):
    response = client.post("/v1/forecast", content=b"{not json", headers={"content-type": "application/json"})
    assert response.status_code == 422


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
    tracks = read_tracks(parquet)
    present = set(tracks.track_ids[tracks.valid[:, PRESENT_INDEX]].tolist())
    scored = set(tracks.track_ids[np.isin(tracks.category, (2, 3)) & tracks.valid[:, PRESENT_INDEX]].tolist())
    assert out["scenario_id"] == folder.name and len(out["worlds"]) == 2
    for world in out["worlds"]:
        ids = {a["id"] for a in world["agents"]}
        assert ids == present
        assert scored <= {a["id"] for a in world["agents"] if a["scored"]}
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


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(export_artifacts, *flags: str, probe: str = "/healthz"):
    """``python -m serve`` on a free local port, once ``probe`` answers 200: (process, base url)."""
    import httpx

    port = free_port()
    process = subprocess.Popen(
        [sys.executable, "-m", "serve", "--artifacts", str(export_artifacts), "--port", str(port), *flags],
        cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True,
    )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while True:
        if process.poll() is not None:
            raise AssertionError(process.stderr.read()[-2000:])
        try:
            if httpx.get(f"{url}{probe}", timeout=1).status_code == 200:
                return process, url
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline:
            process.kill()
            raise AssertionError("the server did not come up within 60 s")
        time.sleep(0.2)


def test_real_uvicorn_process(export_artifacts):
    import httpx

    process, url = start_server(export_artifacts)
    try:
        response = httpx.post(f"{url}/v1/forecast", json=make_request(num_agents=4, num_worlds=2), timeout=30)
        assert response.status_code == 200
        assert len(response.json()["worlds"]) == 2
        assert httpx.post(f"{url}/v1/forecast", json={"agents": []}, timeout=30).status_code == 422
    finally:
        process.terminate()
        try:
            _, stderr = process.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            process.kill()
            _, stderr = process.communicate()
    lines = [json.loads(line) for line in stderr.splitlines() if line.startswith("{")]
    requests = [r for r in lines if r.get("event") == "request" and r.get("path") == "/v1/forecast"]
    assert [r["status"] for r in requests] == [200, 422]
    assert "timing_ms" in requests[0] and requests[0]["duration_ms"] > 0


def test_serve_refuses_to_start_without_artifacts(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "serve", "--artifacts", str(tmp_path / "missing")],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 2 and "cannot start" in result.stderr
