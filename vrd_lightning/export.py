"""``vrd export``: a checkpoint's encoder and RSSM step as two self-contained ONNX graphs plus a manifest.

The serving process (:mod:`serve`) runs these graphs with onnxruntime and loops over the step graph with the loop
:meth:`VRDModel.dream` runs (:mod:`vrd_lightning.model.dream_loop`); it never imports torch.

Outputs in ``--out_dir``:

* ``encoder.onnx`` -- :meth:`VRDModel.encode_scene`; batch, agents, polylines and points are dynamic.
* ``rssm_step.onnx`` -- :meth:`VRDModel.dream_step`; batch and agents are dynamic.
* ``manifest.json`` -- input/output names and shapes (dynamic axes by name), the model's time step, substeps,
  horizon, number of targets, ``config.to_dict()``, versions and the sha256 of each graph, and ``inputs``: the input
  contract (:func:`input_contract`: history steps and stride, map radius and rule, lane boundaries, polyline points,
  vocabularies, frame conventions), taken from the checkpoint's DataModule settings.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from datamodules.scene import ENCODER_INPUTS

MANIFEST_NAME = "manifest.json"
ENCODER_NAME = "encoder.onnx"
STEP_NAME = "rssm_step.onnx"
MANIFEST_FORMAT = 2
STATE_WIDTH = 5
OPSET = 17

ENCODER_OUTPUTS = ("z", "h", "state", "active", "targets", "world_log_prob", "actions")
STEP_INPUTS = ("h", "z", "state", "action", "target", "active", "ego_mask", "remaining", "ego_plan", "use_ego_plan")
STEP_OUTPUTS = ("h", "z", "controls", "state", "substates", "action")
#: ONNX value names must be unique within a graph, so the step graph's outputs get a ``_next`` suffix.
STEP_OUTPUT_NAMES = tuple(f"{name}_next" for name in STEP_OUTPUTS)


class _Graph(nn.Module):
    """One of the model's methods as a module whose outputs are a tuple in a fixed order, as ONNX wants them."""

    def __init__(self, model, method: str, outputs: tuple[str, ...]):
        super().__init__()
        self.model = model
        self.method = method
        self.outputs = outputs

    def forward(self, *inputs):
        out = getattr(self.model, self.method)(*inputs)
        return tuple(out[name] for name in self.outputs)


def encoder_graph(model) -> _Graph:
    return _Graph(model, "encode_scene", ENCODER_OUTPUTS)


def step_graph(model) -> _Graph:
    return _Graph(model, "dream_step", STEP_OUTPUTS)


def example_inputs(
    config, num_history_steps: int, batch: int = 2, agents: int = 5, polylines: int = 7, points: int = 20, seed: int = 0
):
    """Random but valid inputs of both graphs (the export traces these sizes; all but the history's are dynamic)."""
    g = torch.Generator().manual_seed(seed)
    t = num_history_steps
    history = torch.randn(batch, agents, t, STATE_WIDTH, generator=g) * 5
    ego_mask = torch.zeros(batch, agents, dtype=torch.bool)
    ego_mask[:, 0] = True
    history_mask = torch.ones(batch, agents, t, dtype=torch.bool)
    history_mask[:, -1, :5] = False
    encoder = (
        history,
        history_mask,
        torch.zeros(batch, agents, dtype=torch.int64),
        torch.ones(batch, agents, dtype=torch.bool),
        torch.randn(batch, polylines, points, 2, generator=g) * 20,
        torch.ones(batch, polylines, points, dtype=torch.bool),
        torch.zeros(batch, polylines, dtype=torch.int64),
        torch.ones(batch, polylines, dtype=torch.bool),
        ego_mask,
    )
    d, s = config.hidden_dim, config.substeps
    step = (
        torch.randn(batch, agents, d, generator=g),
        torch.randn(batch, agents, d, generator=g),
        torch.randn(batch, agents, 4, generator=g),
        torch.randn(batch, 2, generator=g),
        torch.randn(batch, 2, generator=g),
        torch.ones(batch, agents, dtype=torch.bool),
        ego_mask,
        torch.rand(batch, generator=g),
        torch.randn(batch, 2 * s, 2, generator=g),
        torch.tensor([True, False] * (batch // 2) + [True] * (batch % 2)),
    )
    return encoder, step


def io_spec(config, num_history_steps: int) -> dict:
    """Names, dtypes and shapes of both graphs; strings in a shape are dynamic axes."""
    d, s, m = config.hidden_dim, config.substeps, config.num_targets
    t = num_history_steps
    encoder_inputs = {
        "agent_history": ("float32", ["batch", "agents", t, STATE_WIDTH]),
        "agent_history_mask": ("bool", ["batch", "agents", t]),
        "agent_type": ("int64", ["batch", "agents"]),
        "agent_mask": ("bool", ["batch", "agents"]),
        "map_points": ("float32", ["batch", "polylines", "points", 2]),
        "map_point_mask": ("bool", ["batch", "polylines", "points"]),
        "map_type": ("int64", ["batch", "polylines"]),
        "map_mask": ("bool", ["batch", "polylines"]),
        "ego_mask": ("bool", ["batch", "agents"]),
    }
    encoder_outputs = {
        "z": ("float32", ["batch", "agents", d]),
        "h": ("float32", ["batch", "agents", d]),
        "state": ("float32", ["batch", "agents", 4]),
        "active": ("bool", ["batch", "agents"]),
        "targets": ("float32", ["batch", m, 2]),
        "world_log_prob": ("float32", ["batch", m]),
        "actions": ("float32", ["batch", m, 2]),
    }
    step_inputs = {
        "h": ("float32", ["batch", "agents", d]),
        "z": ("float32", ["batch", "agents", d]),
        "state": ("float32", ["batch", "agents", 4]),
        "action": ("float32", ["batch", 2]),
        "target": ("float32", ["batch", 2]),
        "active": ("bool", ["batch", "agents"]),
        "ego_mask": ("bool", ["batch", "agents"]),
        "remaining": ("float32", ["batch"]),
        "ego_plan": ("float32", ["batch", 2 * s, 2]),
        "use_ego_plan": ("bool", ["batch"]),
    }
    step_outputs = {
        "h_next": ("float32", ["batch", "agents", d]),
        "z_next": ("float32", ["batch", "agents", d]),
        "controls_next": ("float32", ["batch", "agents", 2]),
        "state_next": ("float32", ["batch", "agents", 4]),
        "substates_next": ("float32", ["batch", "agents", s, 4]),
        "action_next": ("float32", ["batch", 2]),
    }

    def table(spec):
        return [{"name": k, "dtype": v[0], "shape": v[1]} for k, v in spec.items()]

    return {
        "encoder": {"inputs": table(encoder_inputs), "outputs": table(encoder_outputs)},
        "rssm_step": {"inputs": table(step_inputs), "outputs": table(step_outputs)},
    }


def _dynamic_axes(entries: list[dict]) -> dict:
    return {e["name"]: {i: a for i, a in enumerate(e["shape"]) if isinstance(a, str)} for e in entries}


def sha256_file(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _atan2_symbolic(g, y, x):
    """``aten::atan2`` for the TorchScript exporter, exact at the origin.

    The stock symbolic computes ``atan(y / x)`` with quadrant fixes, which is NaN at ``x = y = 0`` where torch gives
    0 -- and :meth:`VRDModel.dream_step` takes the atan2 of a zero step whenever a given ego plan stands still (its
    padding with the last point does exactly that). Here ``x`` is replaced by 1 where both are 0, so the result is 0.
    """
    zero = g.op("Constant", value_t=torch.tensor(0.0, dtype=torch.float32))
    one = g.op("Constant", value_t=torch.tensor(1.0, dtype=torch.float32))
    pi = g.op("Constant", value_t=torch.tensor(np.pi, dtype=torch.float32))
    at_origin = g.op("And", g.op("Equal", x, zero), g.op("Equal", y, zero))
    x = g.op("Where", at_origin, one, x)
    atan = g.op("Atan", g.op("Div", y, x))
    left_half = g.op("Where", g.op("Less", y, zero), g.op("Sub", atan, pi), g.op("Add", atan, pi))
    return g.op("Where", g.op("Less", x, zero), left_half, atan)


def _export_one(module: nn.Module, inputs: tuple, spec: dict, path: Path) -> None:
    input_names = [e["name"] for e in spec["inputs"]]
    output_names = [e["name"] for e in spec["outputs"]]
    dynamic = {**_dynamic_axes(spec["inputs"]), **_dynamic_axes(spec["outputs"])}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.register_custom_op_symbolic("aten::atan2", _atan2_symbolic, OPSET)
        try:
            torch.onnx.export(
                module,
                inputs,
                str(path),
                input_names=input_names,
                output_names=output_names,
                dynamic_axes=dynamic,
                opset_version=OPSET,
                do_constant_folding=True,
                dynamo=False,
            )
        finally:
            torch.onnx.unregister_custom_op_symbolic("aten::atan2", OPSET)
    import onnx

    graph = onnx.load(str(path))
    onnx.checker.check_model(graph)


def load_model(ckpt_path: str | Path):
    """The :class:`VRDModel` of a Lightning checkpoint, read with ``weights_only=True`` (no pickled code runs)."""
    from vrd_lightning.module import VRD

    module = VRD.load_from_checkpoint(str(ckpt_path), map_location="cpu", weights_only=True)
    return module.model.eval()


def input_contract(datamodule, config) -> dict:
    """Everything that turns raw tracks and maps into the encoder's inputs, from the DataModule the model was
    trained with (its settings) and the model's config: the manifest's ``inputs``, which the server applies."""
    from datamodules.scene import FRAME_CONVENTIONS, MAP_RULES
    from datamodules.vocabulary import agent_type_names, polyline_type_names

    return {
        "datamodule": f"{type(datamodule).__module__}.{type(datamodule).__qualname__}",
        "num_history_steps": int(datamodule.num_history_steps),
        "history_stride": int(config.history_stride),
        "map_radius_m": float(datamodule.map_radius_m),
        "map_rule": datamodule.map_rule,
        "map_rule_text": MAP_RULES[datamodule.map_rule],
        # Datasets without the switch (inD) always keep their lane boundaries.
        "include_lane_boundaries": bool(getattr(datamodule, "include_lane_boundaries", True)),
        "max_polyline_points": int(datamodule.max_polyline_points),
        "agent_types": agent_type_names(),
        "polyline_types": polyline_type_names(),
        "frame": FRAME_CONVENTIONS,
    }


def checkpoint_input_contract(ckpt_path: str | Path, config) -> dict:
    """:func:`input_contract` of a checkpoint's own DataModule settings (``datamodule_hyper_parameters``)."""
    from vrd_lightning.checkpoint_config import load_datamodule

    return input_contract(load_datamodule(ckpt_path), config)


def export_model(model, out_dir: str | Path, inputs: dict, check: bool = True) -> dict:
    """Export ``model`` (a :class:`VRDModel`) into ``out_dir`` with its :func:`input_contract` ``inputs``; returns
    the manifest (also written there)."""
    import onnx

    import vrd_lightning

    model = model.eval()
    config = model.config
    num_history_steps = inputs["num_history_steps"]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    spec = io_spec(config, num_history_steps)
    encoder_inputs, step_inputs = example_inputs(config, num_history_steps)
    with torch.no_grad():
        # Write to temporary names first: a failed export never leaves a half-written artifact set behind.
        tmp = Path(tempfile.mkdtemp(dir=out, prefix=".export."))
        try:
            _export_one(encoder_graph(model), encoder_inputs, spec["encoder"], tmp / ENCODER_NAME)
            _export_one(step_graph(model), step_inputs, spec["rssm_step"], tmp / STEP_NAME)
            if check:
                check_parity(model, tmp, num_history_steps)
            for name in (ENCODER_NAME, STEP_NAME):
                os.replace(tmp / name, out / name)
        finally:
            for leftover in tmp.iterdir():
                leftover.unlink()
            tmp.rmdir()

    manifest = {
        "format": MANIFEST_FORMAT,
        "model": "VRD",
        "dt_s": config.model_dt_s,
        "timestep_s": 0.1,
        "substeps": config.substeps,
        "num_model_steps": config.num_model_steps,
        "observation_steps": num_history_steps,
        "horizon_s": config.horizon_s,
        "horizon_steps": config.horizon_steps,
        "num_targets": config.num_targets,
        "hidden_dim": config.hidden_dim,
        "inputs": inputs,
        "agent_types": inputs["agent_types"],
        "polyline_types": inputs["polyline_types"],
        "config": config.to_dict(),
        "versions": {
            "torch": torch.__version__,
            "onnx": onnx.__version__,
            "vrd_lightning": vrd_lightning.__version__,
            "opset": OPSET,
        },
        "graphs": {
            "encoder": {"file": ENCODER_NAME, "sha256": sha256_file(out / ENCODER_NAME), **spec["encoder"]},
            "rssm_step": {"file": STEP_NAME, "sha256": sha256_file(out / STEP_NAME), **spec["rssm_step"]},
        },
    }
    tmp_manifest = out / (MANIFEST_NAME + ".tmp")
    tmp_manifest.write_text(json.dumps(manifest, indent=2))
    os.replace(tmp_manifest, out / MANIFEST_NAME)
    return manifest


def check_parity(model, artifacts: Path, num_history_steps: int, atol: float = 1e-4) -> None:
    """Run both graphs with onnxruntime on inputs of other sizes than the export's; raise if they disagree."""
    import onnxruntime as ort

    enc_in, step_in = example_inputs(model.config, num_history_steps, batch=3, agents=9, polylines=4, points=12, seed=1)
    checks = [
        (ENCODER_NAME, encoder_graph(model), enc_in, ENCODER_INPUTS, ENCODER_OUTPUTS),
        (STEP_NAME, step_graph(model), step_in, STEP_INPUTS, STEP_OUTPUTS),
    ]
    for name, module, inputs, in_names, out_names in checks:
        session = ort.InferenceSession(str(artifacts / name), providers=["CPUExecutionProvider"])
        expected = module(*inputs)
        got = session.run(None, {n: x.numpy() for n, x in zip(in_names, inputs)})
        for out_name, e, g in zip(out_names, expected, got):
            e = e.numpy()
            if e.shape != g.shape or not np.allclose(e, g, atol=atol, rtol=1e-4):
                diff = np.abs(e.astype(np.float64) - g).max() if e.shape == g.shape else f"shape {g.shape} != {e.shape}"
                raise RuntimeError(f"{name}: output {out_name!r} differs from torch ({diff})")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="vrd export", description="export a VRD checkpoint to ONNX for `vrd serve`")
    parser.add_argument("--ckpt_path", "--ckpt-path", required=True, help="Lightning checkpoint of a VRD model")
    parser.add_argument("--out_dir", "--out-dir", required=True, help="folder for encoder.onnx, rssm_step.onnx, manifest.json")
    parser.add_argument("--no-check", action="store_true", help="skip the onnxruntime-vs-torch check after export")
    opts = parser.parse_args(argv)
    if not Path(opts.ckpt_path).is_file():
        parser.error(f"checkpoint not found: {opts.ckpt_path}")
    model = load_model(opts.ckpt_path)
    try:
        inputs = checkpoint_input_contract(opts.ckpt_path, model.config)
    except ValueError as error:
        parser.error(f"{error}: the export needs the data settings the model was trained with")
    manifest = export_model(model, opts.out_dir, inputs, check=not opts.no_check)
    summary = {
        "out_dir": str(Path(opts.out_dir)),
        "files": {k: {"file": v["file"], "sha256": v["sha256"]} for k, v in manifest["graphs"].items()},
        "dt_s": manifest["dt_s"],
        "horizon_s": manifest["horizon_s"],
        "num_targets": manifest["num_targets"],
    }
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
