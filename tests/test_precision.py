"""Reduced-precision exports: int8 graphs, their validation against fp32, the 1 % gate, and bf16's refusal."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch

from vrd_lightning import precision as precision_module
from vrd_lightning.export import checkpoint_input_contract, export_model
from vrd_lightning.precision import PrecisionRejected, compare

VALIDATION = 3  # generated scenarios: enough to have scored agents at 3 s and 6 s, small enough for the suite


@pytest.fixture(scope="module")
def int8_artifacts(export_checkpoint, torch_model, tmp_path_factory):
    out = tmp_path_factory.mktemp("int8")
    inputs = checkpoint_input_contract(export_checkpoint, torch_model.config)
    # enforce=False: a random model's int8 graphs may miss the 1 % bar; this fixture is about what gets written.
    manifest = export_model(
        torch_model, out, inputs, check=False, precision="int8", validation_scenarios=VALIDATION, enforce=False
    )
    return out, manifest, inputs


def test_compare_is_relative_to_fp32_and_gates_at_one_percent():
    fp32 = {"minADE1_3s": 2.0, "actorMR1_3s": 0.5, "actorMR1_6s": 0.0, "num_scored_agents_3s": 10}
    report = compare(fp32, {"minADE1_3s": 2.01, "actorMR1_3s": 0.5, "actorMR1_6s": 0.0, "num_scored_agents_3s": 10})
    assert report["relative_delta"] == pytest.approx({"minADE1_3s": 0.005, "actorMR1_3s": 0.0, "actorMR1_6s": 0.0})
    assert report["offered"] and report["max_abs_relative_delta"] == pytest.approx(0.005)
    assert not compare(fp32, {**fp32, "minADE1_3s": 1.97})["offered"]  # -1.5 %
    assert compare(fp32, {**fp32, "actorMR1_6s": 0.01})["relative_delta"]["actorMR1_6s"] == float("inf")


def test_int8_export_is_quantized_and_reports_its_validation(int8_artifacts, torch_model):
    out, manifest, inputs = int8_artifacts
    on_disk = json.loads((out / "manifest.json").read_text())
    assert on_disk["precision"] == manifest["precision"]
    report = manifest["precision"]
    assert report["name"] == "int8" and report["num_scenarios"] == VALIDATION and report["tolerance"] == 0.01
    for graph in ("encoder", "rssm_step", "dream"):
        ops = {n.op_type for n in onnx.load(str(out / manifest["graphs"][graph]["file"])).graph.node}
        assert "DynamicQuantizeLinear" in ops or "DynamicQuantizeMatMul" in ops or "MatMulInteger" in ops, graph
    # one weight scale per tensor first; per output channel only if that missed the gate
    tried = report["tried"]
    assert tried[0]["weights"] == "per_tensor" and report["weights"] in ("per_tensor", "per_channel")
    assert len(tried) == (1 if tried[0]["offered"] else 2)
    step = onnx.load(str(out / manifest["graphs"]["rssm_step"]["file"])).graph
    scales = [onnx.numpy_helper.to_array(t) for t in step.initializer if t.name.endswith("_scale")]
    assert scales and all((s.size > 1) == (report["weights"] == "per_channel") for s in scales)
    names = {f"{m}1_{h}" for m in ("minADE", "minFDE", "actorMR") for h in ("3s", "6s")}
    assert set(report["relative_delta"]) == names
    assert report["offered"] == (report["max_abs_relative_delta"] <= 0.01)

    # The fp32 side of the report, recomputed in torch on the same generated scenes.
    from datamodules.scene import pad_scenes
    from vrd_lightning.metrics import MultiWorldMetrics

    scenes = precision_module.validation_scenes(inputs, 60, VALIDATION, report["validation_seed"])
    batch = pad_scenes(scenes)
    feeds = {k: torch.from_numpy(np.asarray(batch[k])) for k in ("agent_history", "agent_history_mask", "agent_type",
                                                                  "agent_mask", "map_points", "map_point_mask",
                                                                  "map_type", "map_mask")}
    feeds["agent_history"], feeds["map_points"] = feeds["agent_history"].float(), feeds["map_points"].float()
    feeds["ego_mask"] = torch.nn.functional.one_hot(torch.as_tensor(batch["ego_index"]), feeds["agent_mask"].shape[1]).bool()
    with torch.no_grad():
        forecasts = torch_model.forecast(feeds, 1)[0].double()
    scored = torch.from_numpy(np.asarray(batch["scored_mask"]) & np.asarray(batch["agent_mask"]))
    truth = torch.from_numpy(np.asarray(batch["agent_future"][..., :2], np.float64))
    for steps, label in ((30, "3s"), (60, "6s")):
        metric = MultiWorldMetrics(steps)
        metric.update(forecasts, truth, scored)
        expected = metric.compute()
        assert report["fp32"][f"minFDE1_{label}"] == pytest.approx(float(expected["minFDE"]), abs=2e-3)
        assert report["fp32"][f"minADE1_{label}"] == pytest.approx(float(expected["minADE"]), abs=2e-3)


def test_int8_runtime_serves_and_stays_near_fp32(int8_artifacts, export_artifacts):
    from datamodules.scene import pad_scenes
    from model_fixtures import straight_road_scene
    from serve.runtime import Runtime, encoder_inputs

    out, _, _ = int8_artifacts
    feeds = encoder_inputs(pad_scenes([straight_road_scene(num_agents=7, seed=2)]))
    fp32 = Runtime(export_artifacts).forecast(feeds, 2).trajectories
    int8 = Runtime(out)
    assert int8.precision == "int8" and int8.fused
    got = int8.forecast(feeds, 2).trajectories
    step_loop = Runtime(out, fused=False).forecast(feeds, 2).trajectories
    np.testing.assert_allclose(got, step_loop, atol=1e-4)  # the same int8 arithmetic either way
    assert 0 < np.abs(got - fp32).max() < 5.0  # quantized (not identical), yet the same forecast roughly


def test_a_precision_over_the_gate_is_refused_and_writes_nothing(export_checkpoint, torch_model, tmp_path, monkeypatch):
    monkeypatch.setattr(precision_module, "MAX_RELATIVE_DELTA", 0.0)  # any change at all is too much
    inputs = checkpoint_input_contract(export_checkpoint, torch_model.config)
    out = tmp_path / "refused"
    with pytest.raises(PrecisionRejected, match="moves a validation metric") as error:
        export_model(torch_model, out, inputs, check=False, precision="int8", validation_scenarios=2)
    assert not error.value.report["offered"]
    assert "weights tried: per_tensor, per_channel" in str(error.value)  # both granularities, neither offered
    assert list(out.iterdir()) == []


def test_bf16_is_refused_with_what_onnxruntime_said(export_checkpoint, tmp_path, capsys):
    from vrd_lightning.export import main

    supported, answer = precision_module.bf16_support()
    assert not supported and "onnxruntime" in answer
    with pytest.raises(SystemExit) as exit_info:
        main(["--ckpt_path", str(export_checkpoint), "--out_dir", str(tmp_path / "bf16"), "--precision", "bf16"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "bf16 is not offered" in err and "MatMul" in err
    assert not (tmp_path / "bf16" / "manifest.json").exists()


def test_the_server_reports_the_precision_and_its_validation(int8_artifacts):
    from fastapi.testclient import TestClient

    from serve.app import create_app

    out, manifest, _ = int8_artifacts
    with TestClient(create_app(out)) as client:
        info = client.get("/v1/model").json()
    assert info["precision"] == manifest["precision"] and info["precision"]["name"] == "int8"
    assert set(info["precision"]["relative_delta"]) >= {"minADE1_3s", "actorMR1_6s"}


def test_a_model_trained_without_maps_is_validated_on_scenes_without_them(export_checkpoint, torch_model):
    """A reduced precision of a model trained without map polylines (inputs.use_map false) is measured on generated
    scenes without them, as it was trained and is served: they were featurized with the generated map."""
    inputs = checkpoint_input_contract(export_checkpoint, torch_model.config)
    with_map = precision_module.validation_scenes(inputs, 60, 1, seed=5)
    without = precision_module.validation_scenes({**inputs, "use_map": False}, 60, 1, seed=5)
    assert [s.num_polylines > 0 for s in with_map] == [True]
    assert [s.num_polylines for s in without] == [0]
    for a, b in zip(with_map, without):  # the same scenarios, only the map left out
        np.testing.assert_array_equal(a.agent_history, b.agent_history)
