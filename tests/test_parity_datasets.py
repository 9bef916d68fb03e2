"""One checkpoint of each dataset the framework reads, one forecast: the model's forecast of a scene of its own
DataModule (what `vrd predict` runs), ``POST /v1/forecast`` of that scene as JSON and a streaming session replaying
its frames, both served from `vrd export`'s artifacts, agree to 1e-3 m.

The request is what a client builds from the dataset's files: the tracks at 10 Hz in the dataset's frame (highD's:
the box centres with y up, as the reader gives them), the map as its reader builds it (each Lanelet2 lanelet by its
bounds and centerline, each crosswalk by its edges; highD's straight lanes from ``recordingMeta``'s lane markings).
The AV2 routes are checked in ``tests/test_parity_settings.py``.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient

from test_parity_settings import assert_same_forecast, served

NUM_WORLDS = 3
#: Three time blocks: the short generated recordings (conftest's generated_drone_root) have a window in each split.
SEGMENTED = {"num_time_blocks": 3}
#: Each case: (its generated data: a generator's name, or a fixture; the DataModule class; its settings beyond
#: data_root; the model's horizon in s).
CASES = {
    "ind": ("generated_ind_root", "datamodules.ind_datamodule.InDDataModule", {}, 6.0),
    "round": ("round", "datamodules.levelx_datamodule.RounDDataModule", SEGMENTED, 6.0),
    "exid": ("exid", "datamodules.levelx_datamodule.ExiDDataModule", SEGMENTED, 6.0),
    "highd": ("highd", "datamodules.levelx_datamodule.HighDDataModule", SEGMENTED, 6.0),
    "interaction": ("interaction", "datamodules.interaction_datamodule.InteractionDataModule",
                    {"layout": "recordings", **SEGMENTED}, 6.0),
    # The challenge's cases: 1 s observed of the 4 s window, a 3 s horizon (configs/interaction_cases.yaml).
    "interaction_cases": ("interaction", "datamodules.interaction_datamodule.InteractionDataModule",
                          {"layout": "cases", "horizon_s": 3.0, "num_observed_frames": 10}, 3.0),
}


class MapRecorder:
    """The map a DataModule's reader builds, as a client of the map sends it: every Lanelet2 lanelet the map
    builder adds (``datamodules.ind_map._Builder.add``) and highD's lane-marking lanes
    (``datamodules.ind_map.lane_marking_map``), as ``lanes`` and ``crosswalks`` of a request."""

    def __init__(self, monkeypatch):
        import datamodules.ind_extractor as ind_extractor
        import datamodules.ind_map as ind_map

        self.lanelets, self.crosswalks, self.marking_maps = [], [], {}
        add, markings = ind_map._Builder.add, ind_map.lane_marking_map

        def recording_add(builder, subtype, left_id, left, right_id, right, center=None):
            if subtype in ind_map.CROSSWALK_SUBTYPES:
                self.crosswalks.append({"edges": [left.tolist(), right.tolist()]})
            else:
                self.lanelets.append({"left_boundary": left.tolist(), "right_boundary": right.tolist(),
                                   **({} if center is None else {"centerline": center.tolist()})})
            return add(builder, subtype, left_id, left, right_id, right, center)

        def recording_markings(*args):
            lmap = markings(*args)
            self.marking_maps[args] = marking_lanes(lmap)  # once per recording, however often it is read
            return lmap

        monkeypatch.setattr(ind_map._Builder, "add", recording_add)
        monkeypatch.setattr(ind_extractor, "lane_marking_map", recording_markings)
        ind_map._load_cached.cache_clear()  # read the maps again, through the recorder

    @property
    def lanes(self) -> list[dict]:
        return self.lanelets + [lane for lanes in self.marking_maps.values() for lane in lanes]

    @property
    def body(self) -> dict:
        return {"lanes": self.lanes, "crosswalks": self.crosswalks}


def marking_lanes(lmap) -> list[dict]:
    """highD's lanes of a lane-marking map: each centerline with the two markings either side of it (of its
    carriageway: the map lists a carriageway's markings, then the centerlines between consecutive ones)."""
    from datamodules.vocabulary import PolylineType

    lanes, markings, centre = [], [], 0
    for line, kind in zip(lmap.polylines, lmap.types):
        if kind == int(PolylineType.LANE_BOUNDARY):
            if centre:  # a new carriageway
                markings, centre = [], 0
            markings.append(line)
            continue
        lanes.append({"centerline": line.tolist(), "left_boundary": markings[centre].tolist(),
                      "right_boundary": markings[centre + 1].tolist()})
        centre += 1
    return lanes


def save_checkpoint(path, datamodule_hparams: dict, horizon_s: float):
    """A tiny random-init VRD saved as `vrd fit` saves it, with these DataModule settings."""
    import lightning

    from vrd_lightning.module import VRD

    torch.manual_seed(0)
    module = VRD(hidden_dim=16, model_dt_s=0.5, num_candidates=32, horizon_s=horizon_s)
    torch.save({"state_dict": module.state_dict(),
                "hyper_parameters": {"_class_path": "vrd_lightning.module.VRD", **dict(module.hparams)},
                "datamodule_hyper_parameters": datamodule_hparams,
                "pytorch-lightning_version": lightning.__version__}, path)  # fmt: skip
    return path


def first_scene(datamodule):
    """The first validation scene."""
    dataset = datamodule.dataset("val")
    assert len(dataset), "the generated data has no validation scene"
    return dataset[0]


def reference(checkpoint, scene, num_worlds: int) -> tuple[dict, np.ndarray]:
    """`vrd predict`'s forecast of the scene (``VRD.predict_step`` on its batch): {track: (K, H, 2)}, (K,)."""
    from datamodules.batch import SceneBatch
    from vrd_lightning.checkpoint_config import load_vrd_module

    module = load_vrd_module(checkpoint)
    module.predict_num_worlds = num_worlds
    with torch.no_grad():
        predicted = module.predict_step(SceneBatch.collate([scene]), 0)
    present = scene.agent_history_mask[:, -1]
    return ({t: predicted["trajectories"][0, :, j].numpy() for j, t in enumerate(scene.track_ids) if present[j]},
            predicted["probabilities"][0].numpy())


def scene_agents(scene) -> list[dict]:
    """The scene's tracks back in the dataset's frame (positions, headings and velocities) as a request's
    ``agents``, a ``null`` row where a track was not observed."""
    from datamodules.scene import to_dataset_frame
    from datamodules.vocabulary import AgentType

    history = scene.agent_history.astype(np.float64)
    positions = to_dataset_frame(history[..., :2], scene.origin, scene.rotation)
    cos, sin = np.cos(scene.rotation), np.sin(scene.rotation)
    velocity = np.stack([cos * history[..., 3] - sin * history[..., 4], sin * history[..., 3] + cos * history[..., 4]], -1)
    return [{"id": str(track), "type": AgentType(int(scene.agent_type[j])).name.lower(), "is_ego": j == scene.ego_index,
             "history": [[*positions[j, k], history[j, k, 2] + scene.rotation, *velocity[j, k]]
                         if scene.agent_history_mask[j, k] else None for k in range(history.shape[1])]}
            for j, track in enumerate(scene.track_ids)]  # fmt: skip


def replay_session(client, map_body: dict, agents: list[dict], num_worlds: int):
    """A session on the request's map fed the request's frames (an agent without a row at a step is left out of
    that frame; a frame before any agent was seen is not sent); the answer to the last one."""
    created = client.post("/v1/sessions", json=map_body)
    assert created.status_code == 201, created.text[:1000]
    session = created.json()["session_id"]
    answer = None
    for k in range(len(agents[0]["history"])):
        frame = [{"id": a["id"], "type": a["type"], "is_ego": a["is_ego"], "state": a["history"][k]}
                 for a in agents if a["history"][k] is not None]
        if frame:
            answer = client.post(f"/v1/sessions/{session}/observe", json={"agents": frame, "num_worlds": num_worlds})
            assert answer.status_code == 200, answer.text[:1000]
    client.delete(f"/v1/sessions/{session}")
    return answer


def assert_served_as_predicted(checkpoint, scene, map_body: dict, tmp_path, horizon_s: float) -> dict:
    """`vrd export` of the checkpoint, served: ``POST /v1/forecast`` and a session give the model's forecast of
    ``scene``; the manifest's inputs."""
    from serve.app import Settings, create_app
    from vrd_lightning.export import main as export_main

    want = reference(checkpoint, scene, NUM_WORLDS)
    artifacts = tmp_path / "artifacts"
    export_main(["--ckpt_path", str(checkpoint), "--out_dir", str(artifacts), "--no-check"])
    agents = scene_agents(scene)
    with TestClient(create_app(artifacts, Settings(warmup=False, featurize_processes=0), api_key="")) as client:
        manifest = client.get("/v1/model").json()
        assert manifest["horizon_s"] == horizon_s
        answer = client.post("/v1/forecast", json={"agents": agents, **map_body, "num_worlds": NUM_WORLDS})
        steps = round(horizon_s * 10)
        assert_same_forecast("json", served(answer), want, steps)
        assert_same_forecast("session", served(replay_session(client, map_body, agents, NUM_WORLDS)), want, steps)
    return json.loads((artifacts / "manifest.json").read_text())["inputs"]


@pytest.mark.parametrize("case", sorted(CASES))
def test_each_datasets_checkpoint_is_served_as_its_model_forecasts(case, generated_drone_root, request, tmp_path,
                                                                   monkeypatch):
    """inD, rounD, exiD, highD (lanes from its lane markings, the y-down image frame read y up), INTERACTION's
    recordings and its challenge cases (1 s observed: the served model reads a window's last 10 steps only).
    Before the map was featurized as the lanelet datasets build it, inD's were 1e-2 to 3e-1 m apart. highD's were
    0.2 m apart before the target candidates broke ties by index (``tnt.smallest_first``): its straight lanes of one
    width put centerline points of the lanes either side of the ego at equal distances, and torch.topk (`vrd
    predict`) and ONNX's TopK (the export) took other ones of a tied pair as the last candidate."""
    from vrd_lightning.checkpoint_config import load_datamodule

    data, class_path, settings, horizon_s = CASES[case]
    root = request.getfixturevalue(data) if data.startswith("generated_") else generated_drone_root(data)
    recorder = MapRecorder(monkeypatch)
    checkpoint = save_checkpoint(tmp_path / f"{case}.ckpt", {"_class_path": class_path, "data_root": str(root), **settings},
                                 horizon_s)
    datamodule = load_datamodule(checkpoint, cache_dir=str(tmp_path / "cache"), preprocess_workers=0)
    scene = first_scene(datamodule)
    assert recorder.lanes, "the reader built no lanes"
    assert recorder.crosswalks or case != "ind", "the generated inD map should have a crosswalk"
    inputs = assert_served_as_predicted(checkpoint, scene, recorder.body, tmp_path, horizon_s)
    assert inputs["observed_history_steps"] == (10 if case == "interaction_cases" else inputs["num_history_steps"])


def test_a_mixtures_checkpoint_is_served_by_its_largest_weights_map_rule(generated_drone_root, generated_av2_root,
                                                                       datamodule_checkpoint, tmp_path, monkeypatch):
    """A mixture of AV2 (weight 0.3) and rounD (0.7) is exported with rounD's map rule (the Euclidean one), and a
    rounD scene is served as the mixture's model forecasts it."""
    from datamodules.av2_datamodule import Av2DataModule
    from datamodules.levelx_datamodule import RounDDataModule
    from datamodules.mixed import MixedDataModule
    from datamodules.scene import MAP_RULE_EUCLIDEAN

    recorder = MapRecorder(monkeypatch)
    cache = dict(cache_dir=str(tmp_path / "cache"), preprocess_workers=0)
    mixed = MixedDataModule({"av2": Av2DataModule(str(generated_av2_root), **cache),
                             "round": RounDDataModule(str(generated_drone_root("round")), **SEGMENTED, **cache)},
                            weights={"av2": 0.3, "round": 0.7})  # fmt: skip
    checkpoint = datamodule_checkpoint(mixed)
    saved = torch.load(checkpoint, weights_only=True)["datamodule_hyper_parameters"]
    checkpoint = save_checkpoint(tmp_path / "mixed.ckpt", saved, 6.0)
    scene = first_scene(mixed.children["round"])
    assert recorder.lanes, "the reader built no lanes"
    inputs = assert_served_as_predicted(checkpoint, scene, recorder.body, tmp_path, 6.0)
    assert inputs["map_rule"] == MAP_RULE_EUCLIDEAN and inputs["datamodule"] == "datamodules.mixed.MixedDataModule"
