"""``vrd export``: the ONNX graphs, the manifest, and a full rollout through onnxruntime against the torch model."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch

from datamodules.scene import pad_scenes
from model_fixtures import straight_road_scene
from serve.runtime import ArtifactError, Runtime, encoder_inputs
from vrd_lightning.export import ENCODER_INPUTS, STEP_INPUTS, sha256_file

TOLERANCE_M = 1e-3


@pytest.fixture(scope="module")
def runtime(export_artifacts):
    return Runtime(export_artifacts)


def torch_forecast(model, feeds, num_worlds, ego_plan=None, horizon_steps=None):
    with torch.no_grad():
        scene = {k: torch.from_numpy(v) for k, v in feeds.items()}
        plan = None if ego_plan is None else torch.from_numpy(ego_plan)
        trajectories, probabilities = model.forecast(scene, num_worlds, plan, horizon_steps)
    return trajectories.numpy(), probabilities.numpy()


def assert_parity(model, runtime, feeds, num_worlds=6, ego_plan=None):
    expected, expected_p = torch_forecast(model, feeds, num_worlds, ego_plan)
    got = runtime.forecast(feeds, num_worlds, ego_plan)
    assert got.trajectories.shape == expected.shape
    assert expected.shape[3] == 60  # a full 6 s at 10 Hz
    valid = feeds["agent_mask"][:, None, :, None, None]
    error = np.abs(np.where(valid, got.trajectories - expected, 0.0)).max()
    assert error <= TOLERANCE_M, f"onnxruntime rollout differs from torch by {error:.2e} m"
    np.testing.assert_allclose(got.probabilities, expected_p, atol=1e-5)
    return error


def test_checkpoint_loads_with_weights_only(export_checkpoint):
    from vrd_lightning.module import VRD

    module = VRD.load_from_checkpoint(str(export_checkpoint), weights_only=True)
    assert module.config.hidden_dim == 32


def test_manifest_describes_the_graphs(export_artifacts, torch_model):
    files = sorted(p.name for p in export_artifacts.iterdir())
    assert files == ["encoder.onnx", "manifest.json", "rssm_step.onnx"]  # no external data files
    manifest = json.loads((export_artifacts / "manifest.json").read_text())
    config = torch_model.config
    assert manifest["dt_s"] == config.model_dt_s and manifest["substeps"] == config.substeps
    assert manifest["observation_steps"] == 40 and manifest["horizon_s"] == config.horizon_s
    assert manifest["num_targets"] == config.num_targets and manifest["config"] == config.to_dict()
    assert manifest["agent_types"][0] == "vehicle" and "crosswalk" in manifest["polyline_types"]
    assert {"torch", "onnx", "vrd_lightning"} <= set(manifest["versions"])
    for graph, names in (("encoder", ENCODER_INPUTS), ("rssm_step", STEP_INPUTS)):
        entry = manifest["graphs"][graph]
        assert entry["sha256"] == sha256_file(export_artifacts / entry["file"])
        assert [e["name"] for e in entry["inputs"]] == list(names)
        proto = onnx.load(str(export_artifacts / entry["file"]))
        assert [i.name for i in proto.graph.input] == list(names)
        assert all(t.data_location == onnx.TensorProto.DEFAULT for t in proto.graph.initializer)
        # batch and agents are dynamic on every graph input that has them
        for value in proto.graph.input:
            dims = value.type.tensor_type.shape.dim
            assert dims[0].dim_param, f"{graph}.{value.name}: batch is not dynamic"
    encoder = onnx.load(str(export_artifacts / "encoder.onnx"))
    dims = {v.name: [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim] for v in encoder.graph.input}
    assert dims["map_points"][:3] == ["batch", "polylines", "points"]
    assert dims["agent_history"] == ["batch", "agents", 40, 5]


def test_rollout_parity_on_generated_scenes_of_other_sizes(torch_model, runtime):
    # The export traced 2 scenes x 5 agents x 7 polylines x 20 points; these differ in every one of them.
    scenes = [straight_road_scene(num_agents=11, num_lanes=4, seed=3), straight_road_scene(num_agents=4, num_lanes=1, seed=4)]
    feeds = encoder_inputs(pad_scenes(scenes))
    assert_parity(torch_model, runtime, feeds, num_worlds=6)
    single = encoder_inputs(pad_scenes([straight_road_scene(num_agents=23, num_lanes=2, seed=5)]))
    single["map_points"], single["map_point_mask"] = single["map_points"][:, :, :9], single["map_point_mask"][:, :, :9]
    assert_parity(torch_model, runtime, single, num_worlds=1)


def test_rollout_parity_with_an_ego_plan(torch_model, runtime):
    feeds = encoder_inputs(pad_scenes([straight_road_scene(num_agents=6, seed=7)]))
    plan = np.stack([np.arange(1, 41) * 0.5, np.linspace(0, 2, 40)], axis=-1)[None].astype(np.float32)  # 4 s given
    assert_parity(torch_model, runtime, feeds, num_worlds=2, ego_plan=plan)


def test_rollout_parity_on_generated_av2_scenarios(torch_model, runtime, tmp_path_factory):
    from datamodules.av2_extractor import extract_scenario
    from datamodules.generate.av2_format import generate_av2_dataset

    out = tmp_path_factory.mktemp("generated_av2")
    generate_av2_dataset(out, 2, seed=11, num_workers=1, progress=False)
    folders = sorted(p for p in out.glob("*/*") if p.is_dir())
    assert folders
    scenes = [extract_scenario(f) for f in folders]
    assert_parity(torch_model, runtime, encoder_inputs(pad_scenes(scenes)), num_worlds=3)


def test_rollout_parity_on_the_real_av2_scenario(torch_model, runtime, real_av2_dir):
    from datamodules.av2_extractor import extract_scenario

    folder = next(p for p in sorted(real_av2_dir.iterdir()) if p.is_dir())
    scene = extract_scenario(folder)
    feeds = encoder_inputs(pad_scenes([scene]))
    assert_parity(torch_model, runtime, feeds, num_worlds=6)


@pytest.mark.parametrize("horizon_steps", [1, 5, 23, 30])
@pytest.mark.parametrize("with_plan", [False, True])
def test_partial_horizons_agree_between_torch_and_onnx(torch_model, runtime, horizon_steps, with_plan):
    """Fewer steps than the full horizon in both backends: the same dream to 1e-4 m, and the full dream's start."""
    feeds = encoder_inputs(pad_scenes([straight_road_scene(num_agents=7, seed=2), straight_road_scene(num_agents=4, seed=8)]))
    plan = None
    if with_plan:  # 2.5 s of given future, shorter than some horizons here and longer than others
        plan = np.repeat(np.stack([np.arange(1, 26) * 0.7, np.linspace(0, 1, 25)], -1)[None], 2, 0).astype(np.float32)
    expected, expected_p = torch_forecast(torch_model, feeds, 3, plan, horizon_steps=horizon_steps)
    got = runtime.forecast(feeds, 3, plan, horizon_steps=horizon_steps)
    assert got.trajectories.shape == expected.shape and expected.shape[3] == horizon_steps
    valid = feeds["agent_mask"][:, None, :, None, None]
    assert np.abs(np.where(valid, got.trajectories - expected, 0.0)).max() <= 1e-4
    np.testing.assert_allclose(got.probabilities, expected_p, atol=1e-5)
    full, _ = torch_forecast(torch_model, feeds, 3, plan)
    np.testing.assert_allclose(expected, full[:, :, :, :horizon_steps], atol=1e-5)


def test_shorter_horizons_are_prefixes_of_the_full_dream(runtime):
    feeds = encoder_inputs(pad_scenes([straight_road_scene(num_agents=5, seed=1)]))
    full = runtime.forecast(feeds, 2).trajectories
    for steps in (1, 23, 30):
        part = runtime.forecast(feeds, 2, horizon_steps=steps).trajectories
        assert part.shape[3] == steps
        np.testing.assert_allclose(part, full[:, :, :, :steps], atol=1e-5)


def test_runtime_rejects_bad_artifacts(export_artifacts, tmp_path):
    import shutil

    with pytest.raises(ArtifactError, match="does not exist"):
        Runtime(tmp_path / "nowhere")
    copy = tmp_path / "copy"
    shutil.copytree(export_artifacts, copy)
    (copy / "rssm_step.onnx").write_bytes((copy / "rssm_step.onnx").read_bytes()[:1000])
    with pytest.raises(ArtifactError, match="sha256"):
        Runtime(copy)
    with pytest.raises(ArtifactError, match="cannot load"):
        Runtime(copy, verify=False)
    shutil.copy(export_artifacts / "rssm_step.onnx", copy / "rssm_step.onnx")
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["graphs"]["encoder"]["inputs"][0]["name"] = "history"
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ArtifactError, match="do not match the manifest"):
        Runtime(copy)
    (copy / "manifest.json").write_text("{not json")
    with pytest.raises(ArtifactError, match="not valid JSON"):
        Runtime(copy)
    (copy / "manifest.json").unlink()
    with pytest.raises(ArtifactError, match="manifest.json is missing"):
        Runtime(copy)


def test_export_cli_rejects_a_missing_checkpoint(tmp_path, capsys):
    from vrd_lightning.export import main

    with pytest.raises(SystemExit):
        main(["--ckpt_path", str(tmp_path / "none.ckpt"), "--out_dir", str(tmp_path / "out")])
    assert "checkpoint not found" in capsys.readouterr().err
