"""One checkpoint of non-default settings, one forecast: `vrd predict`'s path (the checkpoint's own DataModule and
model), the ONNX export in onnxruntime, ``POST /v1/forecast``, ``POST /v1/forecast/av2`` and a streaming session
replayed frame by frame all agree to 1e-3 m.

The checkpoint differs from every default the input pipeline has: a 2 s history read every 3rd step, a 40 m map
radius, 7-point polylines, no lane boundaries, dt 0.1 s, a 3 s horizon and 4 worlds. A consumer that took any of
those from a default instead of the checkpoint or its manifest would featurize other inputs, and miss by metres.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient

TOLERANCE_M = 1e-3
#: The checkpoint's settings, each unlike its default.
MODEL_SETTINGS = {"hidden_dim": 16, "model_dt_s": 0.1, "horizon_s": 3.0, "history_stride": 3, "num_targets": 4,
                  "num_candidates": 32}
DATA_SETTINGS = {"num_history_steps": 20, "map_radius_m": 40.0, "max_polyline_points": 7,
                 "include_lane_boundaries": False, "horizon_s": 3.0}
NUM_WORLDS = 4
HORIZON_STEPS = 30


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A random-init VRD of :data:`MODEL_SETTINGS`, saved as `vrd fit` saves it with an AV2 DataModule of
    :data:`DATA_SETTINGS`."""
    import lightning

    from vrd_lightning.module import VRD

    torch.manual_seed(0)
    module = VRD(**MODEL_SETTINGS)
    path = tmp_path_factory.mktemp("parity_ckpt") / "vrd.ckpt"
    torch.save({
        "state_dict": module.state_dict(),
        "hyper_parameters": {"_class_path": "vrd_lightning.module.VRD", **dict(module.hparams)},
        "datamodule_hyper_parameters": {"_class_path": "datamodules.av2_datamodule.Av2DataModule",
                                        "data_root": "unused", **DATA_SETTINGS},
        "pytorch-lightning_version": lightning.__version__,
    }, path)
    return path


@pytest.fixture(scope="module")
def artifacts(checkpoint, tmp_path_factory):
    """`vrd export` of :func:`checkpoint`."""
    from vrd_lightning.export import main as export_main

    out = tmp_path_factory.mktemp("parity_artifacts")
    export_main(["--ckpt_path", str(checkpoint), "--out_dir", str(out), "--no-check"])
    return out


@pytest.fixture(scope="module")
def client(artifacts):
    from serve.app import Settings, create_app

    with TestClient(create_app(artifacts, Settings(warmup=False, featurize_processes=0), api_key="")) as c:
        yield c


@pytest.fixture(scope="module")
def scenario(checkpoint, generated_av2_root, tmp_path_factory):
    """A generated AV2 scenario whose window has an agent absent at the present (tracks with gaps, agents that come
    and go), and `vrd predict`'s reference for it: the checkpoint's DataModule with its stored settings, one batch,
    ``VRD.predict_step``."""
    from datamodules.batch import SceneBatch
    from vrd_lightning.checkpoint_config import load_datamodule, load_vrd_module

    root = tmp_path_factory.mktemp("parity_data")
    (root / "val").symlink_to(generated_av2_root / "val")
    datamodule = load_datamodule(checkpoint, data_root=str(root), cache_dir=str(root / "cache"), preprocess_workers=1)
    dataset = datamodule.dataset("val")
    # The case the sessions missed: an agent in the window the model reads but not at its present.
    scene = next(s for s in (dataset[i] for i in range(len(dataset))) if not s.agent_history_mask[:, -1].all())
    batch = SceneBatch.collate([scene])
    module = load_vrd_module(checkpoint)
    module.predict_num_worlds = NUM_WORLDS
    with torch.no_grad():
        predicted = module.predict_step(batch, 0)
    present = batch.agent_history_mask[0, :, -1].numpy()
    tracks = {track: predicted["trajectories"][0, :, i].numpy()
              for i, track in enumerate(batch.track_ids[0]) if present[i]}  # fmt: skip
    return generated_av2_root / "val" / scene.scenario_id, batch, module.model, (tracks, predicted["probabilities"][0].numpy())


def served(response) -> tuple[dict, np.ndarray]:
    """An answer's trajectories by track id ({id: (K, H, 2)}) and world probabilities."""
    assert response.status_code == 200, response.text[:1000]
    worlds = response.json()["worlds"]
    ids = [a["id"] for a in worlds[0]["agents"]]
    tracks = {i: np.array([w["agents"][j]["trajectory"] for w in worlds]) for j, i in enumerate(ids)}
    return tracks, np.array([w["probability"] for w in worlds])


def assert_same_forecast(route: str, got, want, horizon_steps: int = HORIZON_STEPS) -> None:
    """Two answers ({track: (K, H, 2)}, (K,)) of the same tracks, H = ``horizon_steps``, within 1e-3 m."""
    (got_tracks, got_p), (want_tracks, want_p) = got, want
    assert sorted(got_tracks) == sorted(want_tracks), route
    for track, expected in want_tracks.items():
        assert got_tracks[track].shape == expected.shape == (len(want_p), horizon_steps, 2), (route, track)
        error = np.abs(got_tracks[track] - expected).max()
        assert error <= TOLERANCE_M, f"{route} {track}: {error:.2e} m from the reference"
    np.testing.assert_allclose(got_p, want_p, atol=1e-4, err_msg=route)


def av2_files(folder) -> dict:
    return {"scenario": (folder / f"scenario_{folder.name}.parquet").read_bytes(),
            "map": (folder / f"log_map_archive_{folder.name}.json").read_bytes()}


def replay_session(client, folder, body: dict, **last_frame) -> object:
    """A session on the scenario's AV2 map fed its 50 observed frames (an agent without a row at a step is left out
    of that frame), each asking for ``body``'s worlds; the answer to the last one, which carries ``last_frame``'s
    options."""
    created = client.post("/v1/sessions", json={"av2_map": json.loads((folder / f"log_map_archive_{folder.name}.json").read_text())})
    assert created.status_code == 201, created.text
    session = created.json()["session_id"]
    steps = len(body["agents"][0]["history"])
    for k in range(steps):
        agents = [{"id": a["id"], "type": a["type"], "is_ego": a["is_ego"], "state": a["history"][k]}
                  for a in body["agents"] if a["history"][k] is not None]
        options = last_frame if k == steps - 1 else {}
        answer = client.post(f"/v1/sessions/{session}/observe", json={"agents": agents, "num_worlds": body["num_worlds"],
                                                                      "horizon_s": 3.0, **options})
        assert answer.status_code == 200, answer.text[:1000]
    client.delete(f"/v1/sessions/{session}")
    return answer


def test_every_route_gives_vrd_predicts_forecast(client, checkpoint, scenario):
    """`vrd predict`'s forecast of the scenario = the JSON route, the AV2 upload and a session replayed to its
    present. The session once forecast without the agents seen in its window but absent from the newest frame
    (context in every other path): 1e-2 to 1e-1 m off `vrd predict` wherever a track had left or had a gap."""
    from serve.client import av2_request

    folder, batch, _, want = scenario
    manifest = client.get("/v1/model").json()
    assert manifest["horizon_s"] == 3.0 and manifest["dt_s"] == 0.1
    body = av2_request(folder, horizon_s=3.0, num_worlds=NUM_WORLDS)
    assert_same_forecast("json", served(client.post("/v1/forecast", json=body)), want)
    upload = client.post("/v1/forecast/av2", files=av2_files(folder), data={"num_worlds": str(NUM_WORLDS), "horizon_s": "3"})
    assert_same_forecast("av2", served(upload), want)
    assert_same_forecast("session", served(replay_session(client, folder, body)), want)


def test_every_route_follows_an_ego_plan_as_the_model_does(client, scenario):
    """A given ego plan, through each route, against ``VRDModel.forecast`` with that plan on the DataModule's scene."""
    from serve.client import av2_request
    from vrd_lightning.model.world_model import scene_inputs

    folder, batch, model, _ = scenario
    PLAN_WORLDS = 2  # noqa: N806  (fewer than the other tests: the torch reference dreams each world in turn)
    ego_now = batch.agent_history[0, batch.ego_index[0], -1, :2]
    plan_scene = torch.stack([ego_now[0] + 0.5 * torch.arange(1, 21), ego_now[1] + 0.02 * torch.arange(1, 21)], -1)
    plan_city = batch.to_dataset_frame(plan_scene[None, None])[0, 0].numpy()
    with torch.no_grad():
        trajectories, probabilities = model.forecast(scene_inputs(batch), PLAN_WORLDS, plan_scene[None])
    expected = batch.to_dataset_frame(trajectories)[0].numpy()
    present = batch.agent_history_mask[0, :, -1].numpy()
    want = ({t: expected[:, i] for i, t in enumerate(batch.track_ids[0]) if present[i]}, probabilities[0].numpy())
    body = {**av2_request(folder, horizon_s=3.0, num_worlds=PLAN_WORLDS), "ego_plan": plan_city.tolist()}
    assert_same_forecast("json", served(client.post("/v1/forecast", json=body)), want)
    upload = client.post("/v1/forecast/av2", files=av2_files(folder),
                         data={"num_worlds": str(PLAN_WORLDS), "horizon_s": "3", "ego_plan": json.dumps(plan_city.tolist())})
    assert_same_forecast("av2", served(upload), want)
    session = replay_session(client, folder, body, ego_plan=plan_city.tolist())
    assert_same_forecast("session", served(session), want)


def test_both_onnx_rollouts_follow_torch_at_one_substep(artifacts, scenario):
    """dt 0.1 s (one substep, 30 model steps): the fused dream and the step graph in the numpy loop, with and without
    a plan, against ``VRDModel.forecast`` on the DataModule's scene (the export's own check is of a dt 0.5 s model)."""
    from serve.runtime import Runtime
    from vrd_lightning.model.world_model import scene_inputs

    _, batch, model, _ = scenario
    inputs = scene_inputs(batch)
    feeds = {name: value.numpy() for name, value in inputs.items()}
    ego_now = batch.agent_history[0, batch.ego_index[0], -1, :2]
    plan = torch.stack([ego_now[0] + 0.4 * torch.arange(1, 16), torch.full((15,), float(ego_now[1]))], -1)[None]
    present = feeds["agent_mask"][:, None, :, None, None]
    runtimes = {fused: Runtime(artifacts, fused=fused) for fused in (True, False)}
    for ego_plan in (None, plan):
        with torch.no_grad():
            expected, _ = model.forecast(inputs, 2, ego_plan)
        for fused, runtime in runtimes.items():
            got = runtime.forecast(feeds, 2, None if ego_plan is None else ego_plan.numpy())
            error = np.abs(np.where(present, got.trajectories - expected.numpy(), 0.0)).max()
            assert got.trajectories.shape[3] == HORIZON_STEPS and error <= TOLERANCE_M, (fused, ego_plan is None, error)


def test_a_request_without_horizon_gets_the_models_horizon(client, scenario):
    """No ``horizon_s``: the served model's horizon (3 s here) on every route. The default was a fixed 6 s, which a
    3 s model refused with a 422 on every request that left it out."""
    from serve.client import av2_request

    folder, _, _, want = scenario
    body = av2_request(folder, num_worlds=NUM_WORLDS)
    assert "horizon_s" not in body  # the client's default too: it had a fixed 6 s
    answer = client.post("/v1/forecast", json=body)
    assert answer.status_code == 200 and answer.json()["horizon_s"] == 3.0, answer.text[:500]
    assert_same_forecast("json", served(answer), want)
    upload = client.post("/v1/forecast/av2", files=av2_files(folder), data={"num_worlds": str(NUM_WORLDS)})
    assert upload.status_code == 200 and upload.json()["horizon_s"] == 3.0, upload.text[:500]
    assert_same_forecast("av2", served(upload), want)
    created = client.post("/v1/sessions", json={}).json()["session_id"]
    frame = [{"id": a["id"], "type": a["type"], "is_ego": a["is_ego"], "state": a["history"][-1]}
             for a in body["agents"] if a["history"][-1] is not None]
    observed = client.post(f"/v1/sessions/{created}/observe", json={"agents": frame})
    assert observed.status_code == 200 and observed.json()["horizon_s"] == 3.0, observed.text[:500]
    assert len(observed.json()["worlds"][0]["agents"][0]["trajectory"]) == HORIZON_STEPS
    # Beyond the model's horizon is still refused, naming the model's bound (not a fixed 6 s).
    refused = client.post("/v1/forecast", json={**body, "horizon_s": 3.1})
    assert refused.status_code == 422
    assert refused.json()["detail"][0]["loc"] == ["body", "horizon_s"]
    assert "[0.1, 3]" in refused.json()["detail"][0]["msg"]


def test_the_viewers_examples_are_served_by_a_model_of_another_horizon(client):
    """The viewer's shipped example bodies leave ``horizon_s`` to the served model: each had a fixed 6 s, which a
    3 s model answered with a 422, so its viewer could show none."""
    from pathlib import Path

    examples = Path(__file__).resolve().parents[1] / "serve" / "static" / "examples"
    entries = json.loads((examples / "index.json").read_text())
    assert entries
    for entry in entries:
        body = json.loads((examples / entry["file"]).read_text())
        assert "horizon_s" not in body, entry["file"]
        answer = client.post("/v1/forecast", json=body)
        assert answer.status_code == 200 and answer.json()["horizon_s"] == 3.0, answer.text[:500]


def test_a_lanelet_models_map_is_featurized_as_its_dataset_builds_it(torch_model):
    """A model of the Euclidean map rule (levelX, INTERACTION) gets its map from a request as its DataModule built it
    from the Lanelet2 map (``datamodules.ind_map``): a lane's centerline from its two boundaries where not given, a
    boundary two lanes share once, a crosswalk as one closed outline. Before, a lane given by its boundaries had no
    centerline, a shared boundary came twice, and a crosswalk came as two open edges (AV2's form), so the same
    scene got another map than in training and another forecast."""
    from datamodules.ind_map import _Builder
    from datamodules.scene import make_scene, pad_scenes
    from serve.featurize import request_to_scene
    from serve.runtime import InputSettings, encoder_inputs
    from serve.schemas import ForecastRequest

    x = np.linspace(-60.0, 60.0, 13)
    lines = [np.stack([x, np.full_like(x, y)], -1) for y in (-1.75, 1.75, 5.25)]
    crossing = (np.array([[20.0, -2.0], [20.0, 7.0]]), np.array([[24.0, -2.0], [24.0, 7.0]]))
    builder = _Builder("hand-made.osm")  # what the lanelet datasets run on each lanelet of the map
    builder.add("road", 1, lines[1], 2, lines[0])
    builder.add("road", 3, lines[2], 1, lines[1])  # shares way 1 with the first lane
    builder.add("crosswalk", 4, crossing[0], 5, crossing[1])
    t = (np.arange(40) - 39) * 0.1
    states = np.zeros((2, 40, 5))
    states[0, :, 0], states[0, :, 3] = 8.0 * t, 8.0
    states[1, :, 0], states[1, :, 1], states[1, :, 3] = 6.0 * t - 12.0, 3.5, 6.0
    settings = InputSettings(40, 150.0, "euclidean_any_point", True, 20)
    trained = make_scene(  # as datamodules.ind_extractor.window_scenes builds a scene
        scenario_id="lanelets", track_ids=["ego", "car"], states=states, valid=np.ones((2, 40), bool),
        agent_type=np.zeros(2, np.int64), scored_mask=np.ones(2, bool), ego_index=0, present_index=39,
        num_history_steps=40, num_future_steps=0, polylines=builder.map.polylines, polyline_types=builder.map.types,
        map_radius_m=settings.map_radius_m, max_polyline_points=settings.max_polyline_points, has_future=False,
    )
    request = ForecastRequest.model_validate({
        "agents": [{"id": "ego", "is_ego": True, "history": states[0].tolist()}, {"id": "car", "history": states[1].tolist()}],
        "lanes": [{"left_boundary": lines[1].tolist(), "right_boundary": lines[0].tolist()},
                  {"left_boundary": lines[2].tolist(), "right_boundary": lines[1].tolist()}],
        "crosswalks": [{"edges": [crossing[0].tolist(), crossing[1].tolist()]}],
    })
    served = request_to_scene(request, settings)

    def lines_of(scene):  # the map's polylines with their types, in a fixed order
        return sorted((int(kind), points[mask].round(9).tobytes())
                      for points, mask, kind in zip(scene.map_points, scene.map_point_mask, scene.map_type))

    assert served.num_polylines == trained.num_polylines == 2 + 3 + 1
    assert lines_of(served) == lines_of(trained)
    forecasts = []
    for scene in (trained, served):
        with torch.no_grad():
            feeds = {k: torch.from_numpy(v) for k, v in encoder_inputs(pad_scenes([scene])).items()}
            forecasts.append(torch_model.forecast(feeds, 2)[0].numpy())
    assert np.abs(forecasts[0] - forecasts[1]).max() <= TOLERANCE_M


def test_a_lanelet_checkpoint_records_the_map_back_end_it_resolved(generated_ind_root, datamodule_checkpoint, monkeypatch):
    """``map_backend: auto`` is recorded as the back end it resolved to where the model was trained: lanelet2 and
    the XML reader build other centerlines (other points, so other polyline pieces: ``tests/test_ind.py``), and a
    checkpoint that stored "auto" was scored or exported, on a machine that resolves it otherwise, on other maps."""
    import datamodules.ind_map as ind_map
    from datamodules.ind_datamodule import InDDataModule
    from datamodules.interaction_datamodule import InteractionDataModule
    from vrd_lightning.checkpoint_config import load_datamodule

    monkeypatch.setattr(ind_map, "lanelet2_available", lambda: False)  # trained where lanelet2 does not import
    trained = InDDataModule(str(generated_ind_root))
    assert trained.map_backend == trained.hparams["map_backend"] == trained.settings.map_backend == "xml"
    checkpoint = datamodule_checkpoint(trained)
    monkeypatch.setattr(ind_map, "lanelet2_available", lambda: True)  # scored, exported or served where it does
    assert InDDataModule(str(generated_ind_root)).map_backend == "lanelet2"
    rebuilt = load_datamodule(checkpoint)
    assert rebuilt.map_backend == rebuilt.settings.map_backend == "xml"
    assert InDDataModule(str(generated_ind_root), map_backend="xml").hparams["map_backend"] == "xml"  # as given
    assert "map_backend" in InteractionDataModule.resolved_settings


def euclidean_artifacts(export_artifacts, tmp_path):
    """A copy of the test export whose manifest has the Euclidean map rule (levelX's and INTERACTION's)."""
    import shutil

    artifacts = tmp_path / "euclidean"
    shutil.copytree(export_artifacts, artifacts)
    manifest = json.loads((artifacts / "manifest.json").read_text())
    manifest["inputs"]["map_rule"] = "euclidean_any_point"
    (artifacts / "manifest.json").write_text(json.dumps(manifest))
    return artifacts


def test_the_av2_upload_follows_the_manifests_map_rule(export_artifacts, generated_av2_root, tmp_path):
    """A model of the Euclidean rule (levelX, INTERACTION; here the test export with that rule in its manifest)
    gets the same answer for one AV2 scenario from the upload and from ``POST /v1/forecast`` of
    ``serve.client.av2_request``: the upload featurized every model's map by AV2's rule, the JSON route by the
    manifest's."""
    from serve.app import Settings, create_app
    from serve.client import av2_request

    artifacts = euclidean_artifacts(export_artifacts, tmp_path)
    folder = next(p for p in sorted((generated_av2_root / "val").iterdir()) if p.is_dir())
    with TestClient(create_app(artifacts, Settings(warmup=False, featurize_processes=0), api_key="")) as client:
        want = served(client.post("/v1/forecast", json=av2_request(folder, num_worlds=2)))
        upload = client.post("/v1/forecast/av2", files=av2_files(folder), data={"num_worlds": "2", "include_scene": "true"})
        got = served(upload)
        assert upload.json()["scene"]["map"], "the upload's scene should have a map"
    assert sorted(got[0]) == sorted(want[0])
    for track, expected in want[0].items():
        assert np.abs(got[0][track] - expected).max() <= TOLERANCE_M, track
    np.testing.assert_allclose(got[1], want[1], atol=1e-4)


def test_the_av2_upload_of_a_euclidean_models_map_reads_a_bom_and_locates_bad_content(export_artifacts,
                                                                                      generated_av2_root, tmp_path):
    """The upload's map for a model of another rule than AV2's is checked as the AV2 rule's path checks it: a
    coordinate that is not a number was "not an AV2 map: ..." at ``body.map``, not located in the map. A map file
    after a UTF-8 byte-order mark is read as without it, as on the AV2 rule's path."""
    from serve.app import Settings, create_app

    artifacts = euclidean_artifacts(export_artifacts, tmp_path)
    folder = next(p for p in sorted((generated_av2_root / "val").iterdir()) if p.is_dir())
    files = av2_files(folder)
    vector_data = json.loads(files["map"])
    key = next(iter(vector_data["lane_segments"]))
    vector_data["lane_segments"][key]["left_lane_boundary"][0]["x"] = "a"
    with TestClient(create_app(artifacts, Settings(warmup=False, featurize_processes=0), api_key="")) as client:
        want = served(client.post("/v1/forecast/av2", files=files))
        got = served(client.post("/v1/forecast/av2", files={**files, "map": b"\xef\xbb\xbf" + files["map"]}))
        bad = client.post("/v1/forecast/av2", files={**files, "map": json.dumps(vector_data).encode()})
    assert sorted(got[0]) == sorted(want[0])
    for track, expected in want[0].items():
        np.testing.assert_array_equal(got[0][track], expected, err_msg=track)  # the same map, so the same answer
    assert bad.status_code == 422, bad.text
    assert bad.json()["detail"][0]["loc"] == ["body", "map", "lane_segments", key, "left_lane_boundary", 0, "x"]
    assert bad.json()["detail"][0]["msg"] == "is 'a', not a number"
