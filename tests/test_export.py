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
from vrd_lightning.export import DREAM_INPUTS, DREAM_NO_PLAN_INPUTS, ENCODER_INPUTS, STEP_INPUTS, sha256_file

TOLERANCE_M = 1e-3


@pytest.fixture(scope="module", params=["fused", "step loop"])
def runtime(export_artifacts, request):
    """The served runtime both ways: one call of the fused dream graph, and the step graph in a Python loop."""
    return Runtime(export_artifacts, fused=request.param == "fused")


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
    # no external data files
    assert files == ["dream.onnx", "dream_no_plan.onnx", "encoder.onnx", "manifest.json", "rssm_step.onnx"]
    manifest = json.loads((export_artifacts / "manifest.json").read_text())
    config = torch_model.config
    assert manifest["dt_s"] == config.model_dt_s and manifest["substeps"] == config.substeps
    assert manifest["observation_steps"] == 40 and manifest["horizon_s"] == config.horizon_s
    assert manifest["num_targets"] == config.num_targets and manifest["config"] == config.to_dict()
    assert manifest["agent_types"][0] == "vehicle" and "crosswalk" in manifest["polyline_types"]
    assert {"torch", "onnx", "vrd_lightning"} <= set(manifest["versions"])
    assert manifest["precision"] == {"name": "fp32"}
    # README: the input contract from the checkpoint's DataModule settings (an AV2 checkpoint: av2's L-infinity rule)
    inputs = manifest["inputs"]
    assert {"num_history_steps", "observed_history_steps", "history_stride", "map_radius_m", "map_rule",
            "include_lane_boundaries", "use_map", "max_polyline_points", "agent_types", "polyline_types",
            "frame"} <= set(inputs)
    assert inputs["datamodule"] == "datamodules.av2_datamodule.Av2DataModule" and inputs["map_rule"] == "av2_nearby_linf"
    assert (inputs["num_history_steps"], inputs["observed_history_steps"], inputs["use_map"]) == (40, 40, True)
    assert inputs["agent_types"] == ["vehicle", "pedestrian", "motorcyclist", "cyclist", "bus", "static", "background",
                                     "construction", "riderless_bicycle", "unknown"]  # AV2's ObjectType values
    assert inputs["frame"]["scene_origin"] == "the ego's position at the present step"
    graphs = (("encoder", ENCODER_INPUTS), ("rssm_step", STEP_INPUTS), ("dream", DREAM_INPUTS),
              ("dream_no_plan", DREAM_NO_PLAN_INPUTS))
    for graph, names in graphs:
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
    # every masked max-pool of both polyline subgraphs is a product (vrd_lightning.onnx_rewrites): one per layer,
    # the final pool being the last layer's own (PolylineSubgraph._forward_split)
    pools = 2 * config.subgraph_layers
    assert sum(n.name.endswith("/as_product") for n in encoder.graph.node) == pools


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


def test_shorter_horizons_are_prefixes_of_the_full_dream(export_artifacts):
    # The fused graph always dreams the whole horizon and is cut; the step loop stops early. Both must give the
    # first steps of the full dream, with and without a given ego plan.
    fused, loop = Runtime(export_artifacts, fused=True), Runtime(export_artifacts, fused=False)
    assert fused.fused and not loop.fused
    feeds = encoder_inputs(pad_scenes([straight_road_scene(num_agents=5, seed=1)]))
    plan = np.stack([np.arange(1, 21) * 0.8, np.zeros(20)], axis=-1)[None].astype(np.float32)
    for ego_plan in (None, plan):
        full = loop.forecast(feeds, 2, ego_plan).trajectories
        for steps in (1, 23, 30):
            for runtime in (fused, loop):
                part = runtime.forecast(feeds, 2, ego_plan, horizon_steps=steps).trajectories
                assert part.shape[3] == steps
                np.testing.assert_allclose(part, full[:, :, :, :steps], atol=1e-5)


def test_the_runtime_dreams_with_the_fused_graph_by_default_and_steps_without_one(export_artifacts, tmp_path):
    """README: by default the service runs the dream as the fused graph; an export without ``dream.onnx`` (one made
    before it existed: its manifest lists no fused graph) runs the loop over the step graph, with the same answer."""
    import shutil

    default = Runtime(export_artifacts)
    assert default.fused and set(default.sessions) == {"encoder", "rssm_step", "dream", "dream_no_plan"}
    older = tmp_path / "older"
    shutil.copytree(export_artifacts, older)
    manifest = json.loads((older / "manifest.json").read_text())
    for graph in ("dream", "dream_no_plan"):
        (older / manifest["graphs"].pop(graph)["file"]).unlink()
    (older / "manifest.json").write_text(json.dumps(manifest))
    stepped = Runtime(older)
    assert not stepped.fused and set(stepped.sessions) == {"encoder", "rssm_step"}
    feeds = encoder_inputs(pad_scenes([straight_road_scene(num_agents=4, seed=2)]))
    np.testing.assert_allclose(stepped.forecast(feeds, 2).trajectories, default.forecast(feeds, 2).trajectories,
                               atol=1e-5)


def test_fused_graph_hoists_loop_invariant_work(export_artifacts, torch_model, tmp_path):
    from vrd_lightning.export import io_spec
    from vrd_lightning.fused_graph import build_fused_dream

    spec = io_spec(torch_model.config, 40)["dream"]
    plain, no_shapes = tmp_path / "plain.onnx", tmp_path / "no_shapes.onnx"
    # without the rewrites between steps too (their common subexpressions would hoist the invariant work again)
    build_fused_dream(export_artifacts / "rssm_step.onnx", plain, torch_model.schedule, spec, hoist=False,
                      skip_reshapes=False, slice_concats=False)
    build_fused_dream(export_artifacts / "rssm_step.onnx", no_shapes, torch_model.schedule, spec, hoist_shapes=False)
    steps = torch_model.config.num_model_steps
    step = onnx.load(str(export_artifacts / "rssm_step.onnx")).graph
    step_nodes = len(step.node)
    assert [n.domain for n in step.node if n.op_type == "Attention"] == ["com.microsoft"]  # the fused attention
    plain_nodes = len(onnx.load(str(plain)).graph.node)
    no_shape_nodes = len(onnx.load(str(no_shapes)).graph.node)
    hoisted = onnx.load(str(export_artifacts / "dream.onnx")).graph
    # every step's copy (the last step's replan is dead: nothing reads its action), the plan slices, the output
    assert plain_nodes >= (steps - 1) * step_nodes
    # the fixed inputs' work (masks, the target) done once, not per step (the weights' own work is folded into
    # constants at export already: vrd_lightning.onnx_rewrites.fold_constants)
    assert no_shape_nodes < 0.9 * plain_nodes
    assert not any(n.op_type == "MatMul" and n.input[0] in {i.name for i in step.initializer} for n in step.node)
    step_shapes = sum(n.op_type == "Shape" for n in step.node)
    assert step_shapes > 0 and sum(n.op_type == "Shape" for n in hoisted.node) <= step_shapes + 1  # one set, not one per step
    assert len(hoisted.node) < no_shape_nodes
    # no dead nodes: every node's output is read by another node or is the graph's output
    read = {i for n in hoisted.node for i in n.input} | {o.name for o in hoisted.output}
    assert all(any(o in read for o in n.output) for n in hoisted.node)


def test_the_plan_free_dream_is_the_dream_without_a_plan(export_artifacts):
    plan_free, with_plan = Runtime(export_artifacts), Runtime(export_artifacts, plan_free=False)
    assert set(plan_free.sessions) >= {"dream", "dream_no_plan"} and "dream_no_plan" not in with_plan.sessions
    feeds = encoder_inputs(pad_scenes([straight_road_scene(num_agents=6, seed=9), straight_road_scene(num_agents=3, seed=4)]))
    np.testing.assert_allclose(plan_free.forecast(feeds, 3).trajectories, with_plan.forecast(feeds, 3).trajectories,
                               atol=1e-5)
    nodes = {g: len(onnx.load(str(export_artifacts / f"{g}.onnx")).graph.node) for g in ("dream", "dream_no_plan")}
    assert nodes["dream_no_plan"] < 0.9 * nodes["dream"]  # the plan's arithmetic is gone
    inputs = [i.name for i in onnx.load(str(export_artifacts / "dream_no_plan.onnx")).graph.input]
    assert inputs == list(DREAM_NO_PLAN_INPUTS) and "ego_plan" not in inputs
    # README: the runtime uses it for every request without ego_plan (and dream.onnx for one with a plan)
    ran = []
    for graph in ("dream", "dream_no_plan"):
        session = plan_free.sessions[graph]
        plan_free.sessions[graph] = type("Recorded", (), {
            "run": lambda self, *args, graph=graph, session=session: ran.append(graph) or session.run(*args)})()
    plan = np.stack([np.arange(1, 61) * 0.5, np.zeros(60)], axis=-1)[None].repeat(2, axis=0).astype(np.float32)
    plan_free.forecast(feeds, 2)
    plan_free.forecast(feeds, 2, plan)
    assert ran == ["dream_no_plan", "dream"]


def test_the_plan_free_dream_refuses_a_step_that_reads_the_flag_otherwise(export_artifacts, torch_model, tmp_path):
    from onnx import helper

    from vrd_lightning.export import io_spec
    from vrd_lightning.fused_graph import build_fused_dream

    step = onnx.load(str(export_artifacts / "rssm_step.onnx"))
    step.graph.node.append(helper.make_node("Not", ["use_ego_plan"], ["not_use_ego_plan"]))
    step.graph.output.append(helper.make_tensor_value_info("not_use_ego_plan", onnx.TensorProto.BOOL, ["batch"]))
    path = tmp_path / "step_reading_the_flag.onnx"
    onnx.save(step, str(path))
    spec = io_spec(torch_model.config, 40)["dream_no_plan"]
    with pytest.raises(ValueError, match="Not node .* reads use_ego_plan"):
        build_fused_dream(path, tmp_path / "dream.onnx", torch_model.schedule, spec, ego_plan=False)


def test_fused_graph_refuses_to_hoist_shapes_that_depend_on_values(export_artifacts, torch_model, tmp_path):
    from onnx import helper

    from vrd_lightning.export import io_spec
    from vrd_lightning.fused_graph import build_fused_dream

    step = onnx.load(str(export_artifacts / "rssm_step.onnx"))
    step.graph.node.append(helper.make_node("NonZero", ["active"], ["nonzero_of_active"]))
    path = tmp_path / "step_with_nonzero.onnx"
    onnx.save(step, str(path))
    spec = io_spec(torch_model.config, 40)["dream"]
    with pytest.raises(ValueError, match="value-dependent shapes.*NonZero"):
        build_fused_dream(path, tmp_path / "dream.onnx", torch_model.schedule, spec)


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


def _edit(**fields):
    """A manifest edit: ``key=value`` at the top level, ``inputs__key`` in the input contract."""
    def edit(manifest):
        for key, value in fields.items():
            section, _, name = key.rpartition("__")
            (manifest[section] if section else manifest)[name] = value
    return edit


@pytest.mark.parametrize("edit, message", [
    (_edit(num_model_steps=1e9), "num_model_steps must be a whole number of at least 1, got 1000000000.0"),
    (_edit(num_model_steps="12"), "num_model_steps must be a whole number of at least 1, got '12'"),
    (_edit(substeps=0), "substeps must be a whole number of at least 1, got 0"),
    (_edit(dt_s=-0.5), "dt_s must be a finite number above 0, got -0.5"),
    (_edit(dt_s=0.3), "dt_s 0.3 does not match substeps 5 and num_model_steps 12 on the 0.1 s grid (expected 0.5)"),
    (_edit(num_model_steps=7), "horizon_s 6.0 does not match substeps 5 and num_model_steps 7 on the 0.1 s grid "
                               "(expected 3.5)"),
    (_edit(num_targets=99), "num_targets 99 does not match the encoder's targets output ['batch', 6, 2]"),
    (_edit(inputs__map_radius_m="far"), "inputs.map_radius_m must be a finite number above 0, got 'far'"),
    (_edit(inputs__include_lane_boundaries="false"), "inputs.include_lane_boundaries must be true or false, got 'false'"),
    (_edit(inputs__map_rule=["x"]), "unknown inputs.map_rule ['x']"),
    (_edit(precision="int8"), "precision must be an object, got 'int8'"),
    (_edit(format=4), "format 4 is not one this runtime reads (at most 3; a newer `vrd export` wrote it"),
    (_edit(format="3"), "format '3' is not one this runtime reads"),
], ids=["steps 1e9", "steps a string", "substeps 0", "dt negative", "dt off the grid", "steps without horizon",
        "targets", "radius a string", "lane boundaries a string", "map rule a list", "precision a string",
        "format newer", "format a string"])
def test_runtime_refuses_a_hand_edited_manifest_naming_the_field(export_artifacts, tmp_path, edit, message):
    """A hand-edited manifest is an ArtifactError naming the field: absurd settings were served (num_model_steps
    1e9, a negative dt_s, a horizon the graphs were not built for) and wrong types were tracebacks."""
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(export_artifacts, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    edit(manifest)
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ArtifactError) as refused:
        Runtime(copy)
    assert str(refused.value).startswith(f"{copy / 'manifest.json'}: {message}"), refused.value


@pytest.mark.parametrize("key, edit", [
    ("agent_types", lambda names: names[::-1]),
    ("polyline_types", lambda names: names[:-1]),
], ids=["agent types reordered", "a polyline type fewer"])
def test_runtime_refuses_an_export_of_other_type_vocabularies(export_artifacts, tmp_path, key, edit):
    """The graphs read agent and polyline types by index, and the service featurizes with this version's
    vocabularies: a manifest of other vocabularies (another version's export) is refused, naming both, where its
    types were served under this version's indices without a word."""
    import shutil

    from datamodules.vocabulary import agent_type_names, polyline_type_names

    ours = {"agent_types": agent_type_names(), "polyline_types": polyline_type_names()}[key]
    copy = tmp_path / "copy"
    shutil.copytree(export_artifacts, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    assert manifest["inputs"][key] == ours
    manifest["inputs"][key] = edit(ours)
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ArtifactError) as refused:
        Runtime(copy)
    assert str(refused.value).startswith(
        f"{copy / 'manifest.json'}: inputs.{key} {edit(ours)!r} is not this version's vocabulary {ours!r}")


def test_runtime_refuses_settings_edited_apart_from_the_graphs(export_artifacts, tmp_path):
    """Settings that agree with each other but not with the graphs they describe (a 3.5 s horizon of 7 steps, an
    encoder that reads 10 history rows) are refused against the graphs' own input shapes, naming the graph file; so
    is a graph entry whose file, sha256 or inputs are not what `vrd export` writes (each was a traceback)."""
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(export_artifacts, copy)
    original = json.loads((copy / "manifest.json").read_text())
    cases = [
        (_edit(num_model_steps=7, horizon_s=3.5), f"{copy / 'dream.onnx'}: graph input ego_plan has 65 on axis 1, "
                                                  f"where the manifest's settings"),
        (_edit(observation_steps=10, inputs__num_history_steps=10, inputs__observed_history_steps=10),
         f"{copy / 'encoder.onnx'}: graph input agent_history has 40 on axis 2"),
        (lambda m: m["graphs"]["encoder"].update(file=None),
         f"{copy / 'manifest.json'}: graphs.encoder.file must be a file name in the artifacts folder, got None"),
        (lambda m: m["graphs"]["encoder"].update(file="../copy/encoder.onnx"), "graphs.encoder.file must be a file name"),
        (lambda m: m["graphs"]["rssm_step"].update(inputs="h"), "graphs.rssm_step.inputs[0] must give name, dtype"),
        (lambda m: m["graphs"]["encoder"]["inputs"][0].update(shape=["batch", "agents", 40, 7]),
         f"{copy / 'encoder.onnx'}: graph input agent_history has shape ['batch', 'agents', 40, 5], the manifest's "
         f"graphs.encoder says ['batch', 'agents', 40, 7]"),
    ]
    for edit, message in cases:
        manifest = json.loads(json.dumps(original))
        edit(manifest)
        (copy / "manifest.json").write_text(json.dumps(manifest))
        with pytest.raises(ArtifactError) as refused:
            Runtime(copy)
        assert message in str(refused.value), refused.value


def test_the_manifest_says_whether_the_model_was_trained_with_maps(export_checkpoint, export_artifacts, tmp_path):
    """The input contract carries the DataModule's use_map (levelX and INTERACTION can train without maps; AV2 always
    has them), and the runtime needs it: without it a server could only guess that a model reads a map."""
    import shutil

    from vrd_lightning.export import checkpoint_input_contract, load_model

    checkpoint = torch.load(export_checkpoint, weights_only=True)
    checkpoint["datamodule_hyper_parameters"] = {"_class_path": "datamodules.ind_datamodule.InDDataModule",
                                                 "data_root": str(tmp_path), "use_map": False}
    no_maps = tmp_path / "ind-no-maps.ckpt"
    torch.save(checkpoint, no_maps)
    config = load_model(export_checkpoint).config
    assert checkpoint_input_contract(no_maps, config)["use_map"] is False
    assert json.loads((export_artifacts / "manifest.json").read_text())["inputs"]["use_map"] is True
    assert Runtime(export_artifacts).inputs.use_map is True
    copy = tmp_path / "copy"
    shutil.copytree(export_artifacts, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    del manifest["inputs"]["use_map"]
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ArtifactError, match=r"inputs lacks \['use_map'\] \(re-export"):
        Runtime(copy)


def test_export_help_names_every_file_the_export_writes(export_artifacts, capsys):
    """``vrd export --help`` named encoder.onnx, rssm_step.onnx and manifest.json, not the fused dreams it writes."""
    import re

    from vrd_lightning.export import main

    with pytest.raises(SystemExit):
        main(["--help"])
    named = set(re.findall(r"[\w]+\.(?:onnx|json)", " ".join(capsys.readouterr().out.split())))
    assert named == {path.name for path in export_artifacts.iterdir()}


def test_export_cli_rejects_a_missing_checkpoint(tmp_path, capsys):
    from vrd_lightning.export import main

    with pytest.raises(SystemExit) as exit_info:
        main(["--ckpt_path", str(tmp_path / "none.ckpt"), "--out_dir", str(tmp_path / "out")])
    assert exit_info.value.code == 2
    assert "checkpoint not found" in capsys.readouterr().err



def test_interaction_cases_record_and_serve_the_one_second_they_observe(export_artifacts, tmp_path):
    """INTERACTION's cases observe 1 s (num_observed_frames 10) of the 4 s history window: the rest is always masked
    in training. The manifest records it (inputs.observed_history_steps: it did not, so a service read all 40 steps
    the model never saw), and the runtime masks the older steps, leaving out agents seen only before them."""
    import shutil

    from datamodules.interaction_datamodule import InteractionDataModule
    from datamodules.scene import pad_scenes
    from model_fixtures import straight_road_scene
    from serve.runtime import encoder_inputs
    from vrd_lightning.export import input_contract
    from vrd_lightning.model.world_model import VRDConfig

    cases = input_contract(InteractionDataModule(str(tmp_path), layout="cases"), VRDConfig())
    assert (cases["num_history_steps"], cases["observed_history_steps"]) == (40, 10)
    assert input_contract(InteractionDataModule(str(tmp_path), layout="recordings"), VRDConfig())[
        "observed_history_steps"] == 40
    assert json.loads((export_artifacts / "manifest.json").read_text())["inputs"]["observed_history_steps"] == 40

    copy = tmp_path / "cases"
    shutil.copytree(export_artifacts, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["inputs"]["observed_history_steps"] = 10
    (copy / "manifest.json").write_text(json.dumps(manifest))
    feeds = encoder_inputs(pad_scenes([straight_road_scene(num_agents=6, seed=3)]))
    feeds["agent_history_mask"][0, 5, 30:] = False  # agent 5 seen only before the last second
    # What a case's scene holds: the 30 older steps masked and zeroed, agent 5 left out.
    expected = {**feeds, "agent_history_mask": feeds["agent_history_mask"].copy(),
                "agent_history": feeds["agent_history"].copy(), "agent_mask": feeds["agent_mask"].copy()}
    expected["agent_history_mask"][:, :, :30] = False
    expected["agent_history"][:, :, :30] = 0.0
    expected["agent_mask"][0, 5] = False
    served = Runtime(copy).forecast(feeds, 2).trajectories
    np.testing.assert_array_equal(served, Runtime(export_artifacts).forecast(expected, 2).trajectories)
    assert not np.allclose(served, Runtime(export_artifacts).forecast(feeds, 2).trajectories, atol=1e-3)

    for value, message in ((None, r"inputs lacks \['observed_history_steps'\] \(re-export"),
                           (41, "inputs.observed_history_steps 41 is more than inputs.num_history_steps 40"),
                           (0, "inputs.observed_history_steps must be a whole number of at least 1, got 0")):
        edited = json.loads(json.dumps(manifest))
        if value is None:
            del edited["inputs"]["observed_history_steps"]
        else:
            edited["inputs"]["observed_history_steps"] = value
        (copy / "manifest.json").write_text(json.dumps(edited))
        with pytest.raises(ArtifactError, match=message):
            Runtime(copy)


def test_the_exports_parity_check_refuses_a_graph_that_differs_from_torch(torch_model, export_artifacts, tmp_path):
    """docs/serving.md: after writing, the export checks onnxruntime against torch on inputs of other sizes, 1e-4 per
    graph. An encoder one of whose weights moved by 1e-2 (as a wrong rewrite would move it) is refused, naming the
    graph and the output that differs. Nothing checked that the check ever refuses."""
    import shutil

    from vrd_lightning.export import ENCODER_NAME, check_parity

    steps = json.loads((export_artifacts / "manifest.json").read_text())["inputs"]["num_history_steps"]
    moved = tmp_path / "moved"  # the shipped graphs passed the check already: export_artifacts ran it
    shutil.copytree(export_artifacts, moved)
    graph = onnx.load(str(moved / ENCODER_NAME))
    # Noise, not a constant shift, which a LayerNorm after the layer would take out.
    weight = next(w for w in graph.graph.initializer if w.name.endswith("global_graph.0.ff.0.weight"))
    values = onnx.numpy_helper.to_array(weight)
    values = values + np.random.default_rng(0).normal(0, 1e-2, values.shape).astype(np.float32)
    weight.CopyFrom(onnx.numpy_helper.from_array(values, weight.name))
    onnx.save(graph, str(moved / ENCODER_NAME))
    with torch.no_grad(), pytest.raises(RuntimeError, match=rf"^{ENCODER_NAME}: output '\w+' differs from torch \(\d"):
        check_parity(torch_model, moved, steps)


def test_a_fused_dream_at_one_substep_reads_rows_and_states_without_reshaping(tmp_path):
    """At dt 0.1 (one substep a step): each step reads the previous step's h and z rows as they are (no
    Reshape(Reshape(rows)) round trip) and its state's parts as the previous step wrote them (no Slice of a Concat),
    and the positions are the steps' states concatenated once (no per-step substates); the dream matches torch's,
    and equals the graph built without these levers exactly."""
    import onnxruntime as ort

    from vrd_lightning.export import _export_one, _NoPlanDream, dream_example, dream_graph, example_inputs, io_spec
    from vrd_lightning.export import step_graph
    from vrd_lightning.fused_graph import build_fused_dream
    from vrd_lightning.model.world_model import VRDConfig, VRDModel

    torch.manual_seed(0)
    model = VRDModel(VRDConfig(hidden_dim=16, model_dt_s=0.1, horizon_s=1.0)).eval()
    steps = model.config.num_model_steps
    assert model.config.substeps == 1 and steps == 10
    spec = io_spec(model.config, 40)
    _, step_inputs = example_inputs(model.config, 40)
    with torch.no_grad():
        _export_one(step_graph(model), step_inputs, spec["rssm_step"], tmp_path / "step.onnx")
    paths = {"lean": tmp_path / "lean.onnx", "plain": tmp_path / "plain.onnx"}
    build_fused_dream(tmp_path / "step.onnx", paths["lean"], model.schedule, spec["dream_no_plan"], ego_plan=False)
    build_fused_dream(tmp_path / "step.onnx", paths["plain"], model.schedule, spec["dream_no_plan"], ego_plan=False,
                      skip_reshapes=False, positions_from_states=False, slice_concats=False)
    graphs = {name: onnx.load(str(path)).graph for name, path in paths.items()}

    def round_trips(graph):
        producer = {o: n.op_type for n in graph.node for o in n.output}
        return sum(n.op_type == "Reshape" and producer.get(n.input[0]) == "Reshape" for n in graph.node)

    # every step but the first reads h and z back from (B, A, D) as rows
    assert round_trips(graphs["plain"]) == 2 * (steps - 1) and round_trips(graphs["lean"]) == 0
    unsqueezes = {name: sum(n.op_type == "Unsqueeze" for n in g.node) for name, g in graphs.items()}
    assert unsqueezes["plain"] - unsqueezes["lean"] >= steps  # each step's substates = its state[:, :, None]
    producer = {o: n.op_type for n in graphs["lean"].node for o in n.output}
    final = [n for n in graphs["lean"].node if n.op_type == "Concat" and len(n.input) == steps]
    assert len(final) == 1 and "Unsqueeze" not in {producer[name] for name in final[0].input}
    # the carried state is read from its parts, not sliced back out of Concat(position, yaw_speed): each step's
    # context takes the cos and sin of the yaw that the previous step's integrator computed
    trig = {name: sum(n.op_type in ("Sin", "Cos") for n in g.node) for name, g in graphs.items()}
    assert trig["plain"] - trig["lean"] == 2 * (steps - 1)
    _, step_inputs = example_inputs(model.config, 40, batch=2, agents=5, seed=2)
    named = dict(zip(DREAM_INPUTS, dream_example(model.config, step_inputs, seed=2)))
    inputs = [named[name] for name in DREAM_NO_PLAN_INPUTS]
    feeds = {name: x.numpy() for name, x in zip(DREAM_NO_PLAN_INPUTS, inputs)}
    lean, plain = (ort.InferenceSession(str(paths[name]), providers=["CPUExecutionProvider"]).run(None, feeds)[0]
                   for name in ("lean", "plain"))
    with torch.no_grad():
        expected = _NoPlanDream(model)(*inputs)[0].numpy()
    assert lean.shape == expected.shape == (2, 5, steps, 2)
    np.testing.assert_allclose(lean, expected, atol=1e-4, rtol=1e-4)  # the export's parity check
    np.testing.assert_array_equal(lean, plain)
    # with a given plan (rows with and without one): the dream graph against torch's
    build_fused_dream(tmp_path / "step.onnx", tmp_path / "dream.onnx", model.schedule, spec["dream"])
    named["use_ego_plan"] = torch.tensor([True, False])
    inputs = [named[name] for name in DREAM_INPUTS]
    got = ort.InferenceSession(str(tmp_path / "dream.onnx"), providers=["CPUExecutionProvider"]).run(
        None, {name: x.numpy() for name, x in zip(DREAM_INPUTS, inputs)})[0]
    with torch.no_grad():
        np.testing.assert_allclose(got, dream_graph(model)(*inputs)[0].numpy(), atol=1e-4, rtol=1e-4)


def test_common_subexpressions_compare_constants_by_value_and_keep_random_ops():
    from onnx import helper

    from vrd_lightning.fused_graph import _common_subexpressions

    constants = {name: np.asarray(value, np.int64) for name, value in
                 {"s0": [0], "e0": [1], "a0": [2], "s1": [0], "e1": [1], "a1": [2], "e2": [2]}.items()}
    nodes = [helper.make_node("Slice", ["x", "s0", "e0", "a0"], ["y0"]),
             helper.make_node("Slice", ["x", "s1", "e1", "a1"], ["y1"]),  # the same slice, other constants' names
             helper.make_node("Slice", ["x", "s1", "e2", "a1"], ["y2"]),  # another slice
             helper.make_node("Sin", ["y1"], ["z1"]), helper.make_node("Sin", ["y0"], ["z0"]),
             helper.make_node("RandomUniformLike", ["x"], ["r0"]), helper.make_node("RandomUniformLike", ["x"], ["r1"]),
             helper.make_node("Concat", ["z0", "z1", "y2", "r0", "r1"], ["out"], axis=2)]
    kept = _common_subexpressions(nodes, constants, {"out"})
    assert [n.op_type for n in kept] == ["Slice", "Slice", "Sin", "RandomUniformLike", "RandomUniformLike", "Concat"]
    assert list(kept[-1].input) == ["z1", "z1", "y2", "r0", "r1"]
