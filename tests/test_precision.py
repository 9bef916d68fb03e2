"""Reduced-precision exports: int8 graphs, their validation against fp32, the 1 % gate, and bf16's refusal."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch

from vrd_lightning import precision as precision_module
from vrd_lightning.checkpoint_config import load_datamodule
from vrd_lightning.export import checkpoint_input_contract, export_model
from vrd_lightning.precision import PrecisionRejected, ValidationDataUnavailable, compare, validation_data

VALIDATION = 3  # generated scenarios: enough to have scored agents at 3 s and 6 s, small enough for the suite


@pytest.fixture(scope="module")
def int8_artifacts(export_checkpoint, torch_model, tmp_path_factory):
    out = tmp_path_factory.mktemp("int8")
    inputs = checkpoint_input_contract(export_checkpoint, torch_model.config)
    # enforce=False: a random model's int8 graphs may miss the 1 % bar; this fixture is about what gets written.
    manifest = export_model(
        torch_model, out, inputs, check=False, precision="int8", validation_scenarios=VALIDATION, enforce=False,
        datamodule=load_datamodule(export_checkpoint),
    )
    return out, manifest, inputs


def test_compare_is_relative_to_fp32_and_gates_at_one_percent():
    fp32 = {"minADE1_3s": 2.0, "actorMR1_3s": 0.5, "actorMR1_6s": 0.0, "num_scored_agents_3s": 10}
    report = compare(fp32, {"minADE1_3s": 2.01, "actorMR1_3s": 0.5, "actorMR1_6s": 0.0, "num_scored_agents_3s": 10})
    assert report["relative_delta"] == pytest.approx({"minADE1_3s": 0.005, "actorMR1_3s": 0.0, "actorMR1_6s": 0.0})
    assert report["offered"] and report["max_abs_relative_delta"] == pytest.approx(0.005)
    assert not compare(fp32, {**fp32, "minADE1_3s": 1.97})["offered"]  # -1.5 %
    assert compare(fp32, {**fp32, "actorMR1_6s": 0.01})["relative_delta"]["actorMR1_6s"] == float("inf")


def test_a_non_finite_metric_is_an_infinite_change_not_a_pass():
    """A metric NaN on one side gave a NaN change, which max() skipped when it did not come first: int8 was offered
    with a metric it had lost. Any non-finite value that is not the same on both sides is an infinite change."""
    nan, inf = float("nan"), float("inf")
    fp32 = {"minADE1_3s": 1.0, "minFDE1_3s": 2.0}
    for broken in (nan, inf):
        report = compare(fp32, {"minADE1_3s": 1.0, "minFDE1_3s": broken})
        assert report["relative_delta"] == {"minADE1_3s": 0.0, "minFDE1_3s": inf} and not report["offered"]
    assert compare({"minFDE1_3s": inf}, {"minFDE1_3s": inf})["offered"]  # the same diverged scene on both sides
    assert compare({"minFDE1_3s": inf, "minADE1_3s": 1.0}, {"minFDE1_3s": 3.0, "minADE1_3s": 1.0})["relative_delta"][
        "minFDE1_3s"] == inf


def test_validation_scenes_without_a_scored_agent_are_refused_not_gated_on_nan(monkeypatch):
    """No scored agent at a horizon made its metrics NaN on both sides, and the gate's verdict on them arbitrary; the
    export is refused naming the dataset and the horizon."""
    from types import SimpleNamespace

    import serve.runtime

    monkeypatch.setattr(serve.runtime, "Runtime", lambda folder, intra_op_threads: SimpleNamespace(folder=folder))
    monkeypatch.setattr(precision_module, "validation_metrics", lambda runtime, scenes: {
        "minADE1_3s": 1.0, "num_scored_agents_3s": 4, "minADE1_6s": float("nan"), "num_scored_agents_6s": 0})
    scenes = [SimpleNamespace(scenario_id=f"{name}-0") for name in ("ind", "round")]
    data = {"datasets": {"ind": {"num_scenes": 1}, "round": {"num_scenes": 1}}}
    with pytest.raises(ValidationDataUnavailable, match=r"^the 1 validation scene\(s\) of 'ind' have no scored agent "
                                                        r"at 6s, so a reduced precision cannot be validated there: "
                                                        r"give more --validation_scenarios$"):
        precision_module.validate("fp32", "int8", scenes, data)


def test_int8_export_is_quantized_and_reports_its_validation(int8_artifacts, torch_model, export_checkpoint):
    out, manifest, inputs = int8_artifacts
    on_disk = json.loads((out / "manifest.json").read_text())
    assert on_disk["precision"] == manifest["precision"]
    report = manifest["precision"]
    assert report["name"] == "int8" and report["num_scenarios"] == VALIDATION and report["tolerance"] == 0.01
    assert report["validation_data"] == {"datamodule": "datamodules.av2_datamodule.Av2DataModule",
                                         "generated_format": "av2", "num_scenes": VALIDATION,
                                         "num_scenes_requested": VALIDATION, "seed": report["validation_seed"]}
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

    scenes, _ = validation_data(load_datamodule(export_checkpoint), 6.0, VALIDATION, report["validation_seed"])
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


def test_int8_keeps_the_planners_one_row_products_in_fp32(int8_artifacts, export_artifacts, torch_model):
    """The replan's planner runs on one row per scene (the ego's): dynamic quantization of a 1-row input costs as
    much as the product and moved the int8 forecast most, so those products stay fp32 and every other weight
    product is int8. ``batch_row_products`` finds, in the fp32 step graph, as many products as the planner's
    trajectory MLP has linear layers (counted in torch), and in the int8 step graph they are the only float
    products of a weight."""
    from vrd_lightning.precision import batch_row_products

    out, manifest, _ = int8_artifacts
    fp32_manifest = json.loads((export_artifacts / "manifest.json").read_text())
    fp32_step = onnx.load(str(export_artifacts / fp32_manifest["graphs"]["rssm_step"]["file"]))
    one_row = batch_row_products(fp32_step)
    planner_layers = sum(isinstance(m, torch.nn.Linear) for m in torch_model.planner.trajectory.net)
    assert len(one_row) == planner_layers >= 2
    int8_step = onnx.load(str(out / manifest["graphs"]["rssm_step"]["file"])).graph
    weights = {t.name for t in int8_step.initializer}
    # the quantizer writes each Gemm as a MatMul named NAME_MatMul and its bias's Add, quantized or not
    float_products = {n.name.removesuffix("_MatMul") for n in int8_step.node
                      if n.op_type in ("Gemm", "MatMul") and n.input[1] in weights}
    assert float_products == set(one_row)  # those stayed fp32, and every other weight product was quantized
    assert sum(n.op_type in ("DynamicQuantizeMatMul", "MatMulInteger") for n in int8_step.node) > planner_layers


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


def test_a_precision_over_the_gate_is_refused_on_the_checkpoints_own_data(datamodule_checkpoint, tmp_path,
                                                                          monkeypatch, capsys):
    """`vrd export --precision int8` of an inD checkpoint is measured on generated inD scenes (it was on generated
    AV2 scenes whatever the checkpoint was trained on); over the gate it is refused, naming them, and writes nothing."""
    from datamodules.ind_datamodule import InDDataModule
    from vrd_lightning.export import main

    monkeypatch.setattr(precision_module, "MAX_RELATIVE_DELTA", 0.0)  # any change at all is too much
    checkpoint = datamodule_checkpoint(InDDataModule(str(tmp_path / "unused"), num_history_steps=20))
    out = tmp_path / "refused"
    with pytest.raises(SystemExit) as exit_info:
        main(["--ckpt_path", str(checkpoint), "--out_dir", str(out), "--no-check", "--precision", "int8",
              "--validation_scenarios", "2"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "int8 moves a validation metric on 2 generated ind scenes (InDDataModule) by" in err
    assert "weights tried: per_tensor, per_channel" in err  # both granularities, neither offered
    assert list(out.iterdir()) == []


def test_validation_scenes_come_from_the_checkpoints_dataset_and_input_settings():
    """An inD checkpoint is validated on generated inD recordings, featurized by inD's own extractor with its input
    settings (history, polyline points, use_map), not on AV2 scenes."""
    from datamodules.ind_datamodule import InDDataModule

    ind = InDDataModule("unused", num_history_steps=20, max_polyline_points=7)
    scenes, report = validation_data(ind, 6.0, 2, seed=5)
    assert report == {"datamodule": "datamodules.ind_datamodule.InDDataModule", "generated_format": "ind",
                      "num_scenes": 2, "num_scenes_requested": 2, "seed": 5, "sources": {"00-val": 1, "01-val": 1}}
    assert [s.scenario_id.split("-")[0] for s in scenes] == ["ind", "ind"]
    # Drawn across recordings (ind-RR-FFFFFF), not one recording's overlapping windows; the report says which.
    assert sorted(s.scenario_id.split("-")[1] for s in scenes) == ["00", "01"]
    assert {s.agent_history.shape[1] for s in scenes} == {20} and {s.agent_future.shape[1] for s in scenes} == {60}
    assert all(0 < s.num_polylines and s.map_points.shape[1] == 7 for s in scenes)
    without_map, _ = validation_data(InDDataModule("unused", num_history_steps=20, use_map=False), 6.0, 2, seed=5)
    assert [s.num_polylines for s in without_map] == [0, 0]
    for a, b in zip(scenes, without_map):  # the same recording and windows, only the map left out
        assert a.scenario_id == b.scenario_id
        np.testing.assert_array_equal(a.agent_history, b.agent_history)


def test_interaction_cases_and_mixtures_are_validated_on_their_own_data():
    """INTERACTION's cases layout on generated cases (3 s horizon); a mixture on each of its datasets, named."""
    from datamodules.ind_datamodule import InDDataModule
    from datamodules.interaction_datamodule import InteractionDataModule
    from datamodules.levelx_datamodule import RounDDataModule
    from datamodules.mixed import MixedDataModule

    cases = InteractionDataModule("unused", layout="cases", num_history_steps=10, horizon_s=3.0)
    scenes, report = validation_data(cases, 3.0, 1, seed=5)
    assert report["generated_format"] == "interaction" and "-case" in scenes[0].scenario_id
    assert scenes[0].agent_future.shape[1] == 30

    mixed = MixedDataModule({"ind": InDDataModule("unused"), "round": RounDDataModule("unused")})
    scenes, report = validation_data(mixed, 6.0, 3, seed=5)
    assert {name: part["num_scenes"] for name, part in report["datasets"].items()} == {"ind": 2, "round": 1}
    assert [s.scenario_id.split("-")[0] for s in scenes] == ["ind", "ind", "round"]
    parts = precision_module.scenes_by_dataset(scenes, report)
    assert {name: [s.scenario_id.split("-")[0] for s in part] for name, part in parts.items()} == {
        "ind": ["ind", "ind"], "round": ["round"]}
    assert report["num_scenes"] == 3 and report["datamodule"] == "datamodules.mixed.MixedDataModule"
    _, report = validation_data(mixed, 6.0, 1, seed=5)  # fewer scenes than datasets: still one of each
    assert {name: part["num_scenes"] for name, part in report["datasets"].items()} == {"ind": 1, "round": 1}
    assert (report["num_scenes"], report["num_scenes_requested"]) == (2, 1)


def test_draw_across_sources_takes_each_source_in_turn_in_a_seeded_order():
    draw = precision_module.draw_across_sources
    sources = {"a": ["a0", "a1", "a2"], "b": ["b0"], "c": ["c0", "c1"]}
    drawn = draw(sources, 5, seed=1)
    assert [x[0] for x in drawn] == ["a", "b", "c", "a", "c"]  # one from each before a second from any
    assert {"b0", "c0", "c1"} <= set(drawn) and len(set(drawn)) == 5 and draw(sources, 5, seed=1) == drawn
    assert draw(sources, 10, seed=1) == drawn + [x for x in sources["a"] if x not in drawn]
    orders = {tuple(draw({"a": [f"a{i}" for i in range(6)]}, 6, seed)) for seed in range(5)}
    assert len(orders) > 1  # the order within a recording depends on the seed


def test_a_mixture_is_gated_on_each_dataset_not_on_pooled_metrics(monkeypatch):
    """int8 making inD 3 % worse and rounD 3 % better pooled to 0 % and was offered; each dataset is gated (and
    reported, ``ind/minADE1_3s``), so it is refused."""
    from types import SimpleNamespace

    import serve.runtime

    monkeypatch.setattr(serve.runtime, "Runtime", lambda folder, intra_op_threads: SimpleNamespace(folder=folder))
    error = {("fp32", "ind"): 1.0, ("fp32", "round"): 1.0, ("int8", "ind"): 1.03, ("int8", "round"): 0.97}

    def metrics(runtime, scenes):  # the mean of per-scene errors, as the real metrics are
        values = [error[runtime.folder, s.scenario_id.split("-")[0]] for s in scenes]
        return {"minADE1_3s": sum(values) / len(values), "num_scored_agents_3s": len(values)}

    monkeypatch.setattr(precision_module, "validation_metrics", metrics)
    scenes = [SimpleNamespace(scenario_id=f"{name}-{i}") for name in ("ind", "round") for i in range(2)]
    data = {"datasets": {"ind": {"num_scenes": 2}, "round": {"num_scenes": 2}}}
    report = precision_module.validate("fp32", "int8", scenes, data)
    assert not report["offered"] and report["max_abs_relative_delta"] == pytest.approx(0.03)
    assert report["relative_delta"] == pytest.approx({"ind/minADE1_3s": 0.03, "round/minADE1_3s": -0.03})
    assert report["fp32"] == {"ind/minADE1_3s": 1.0, "ind/num_scored_agents_3s": 2, "round/minADE1_3s": 1.0,
                              "round/num_scored_agents_3s": 2}
    assert report["datasets"] == {name: {"num_scenarios": 2, "max_abs_relative_delta": pytest.approx(0.03),
                                         "offered": False} for name in ("ind", "round")}
    assert report["num_scenarios"] == 4
    error["int8", "round"] = 1.005  # within the gate on both
    report = precision_module.validate("fp32", "int8", scenes, data)
    assert not report["offered"] and report["datasets"]["round"]["offered"]
    assert not report["datasets"]["ind"]["offered"]
    error["int8", "ind"] = 0.995
    assert precision_module.validate("fp32", "int8", scenes, data)["offered"]
    # one dataset: its metrics under their own names, as before
    single = precision_module.validate("fp32", "int8", scenes[:2])
    assert single["relative_delta"] == pytest.approx({"minADE1_3s": -0.005}) and "datasets" not in single


def test_data_no_generator_writes_is_refused_not_replaced_by_av2(torch_model, tmp_path):
    """A DataModule of a format no generator writes, or settings the generated data cannot meet, refuse the
    reduced precision with the reason, before any graph is written."""
    from datamodules.base import SceneDataModule
    from datamodules.interaction_datamodule import InteractionDataModule
    from vrd_lightning.export import input_contract

    class OwnDataModule(SceneDataModule):
        def list_sources(self, split):
            return []

        def extractor(self):
            return None

    own = OwnDataModule(str(tmp_path))
    out = tmp_path / "out"
    with pytest.raises(ValidationDataUnavailable) as refused:
        export_model(torch_model, out, input_contract(own, torch_model.config), precision="int8", datamodule=own)
    assert isinstance(refused.value, PrecisionRejected)  # `vrd export` exits with status 2 and this line
    assert str(refused.value).startswith(f"no generator writes {__name__}.{OwnDataModule.__qualname__} data "
                                         f"(`vrd generate` writes av2, ind, round, exid, highd, interaction)")
    assert refused.value.report == {"offered": False, "validation_data": {
        "datamodule": f"{__name__}.{OwnDataModule.__qualname__}", "generated_format": None}}
    assert not out.exists() or list(out.iterdir()) == []
    from datamodules import registry

    kinds = {cls.__name__: cls("unused", layout="cases") if cls is InteractionDataModule else cls("unused")
             for cls in (registry.Av2DataModule, registry.InDDataModule, registry.RounDDataModule,
                         registry.ExiDDataModule, registry.HighDDataModule, InteractionDataModule)}
    assert {name: dm.generated_format for name, dm in kinds.items()} == {
        "Av2DataModule": "av2", "InDDataModule": "ind", "RounDDataModule": "round", "ExiDDataModule": "exid",
        "HighDDataModule": "highd", "InteractionDataModule": "interaction"}
    assert set(precision_module.generated_formats()) == {dm.generated_format for dm in kinds.values()}
    cases = InteractionDataModule("unused", layout="cases", num_history_steps=10, horizon_s=3.0)
    with pytest.raises(ValidationDataUnavailable, match="over the model's 6 s horizon: .*40 frames"):
        validation_data(cases, 6.0, 1, seed=5)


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
