"""``vrd export``: a checkpoint's encoder, RSSM step and fused dream as self-contained ONNX graphs plus a manifest.

The serving process (:mod:`serve`) runs these graphs with onnxruntime: the fused dream, or the step graph in the
loop :meth:`VRDModel.dream` runs (:mod:`vrd_lightning.model.dream_loop`), which also built the fused graph; it never
imports torch.

Outputs in ``--out_dir``:

* ``encoder.onnx`` -- :meth:`VRDModel.encode_scene`; batch, agents, polylines and points are dynamic.
* ``rssm_step.onnx`` -- :meth:`VRDModel.dream_step`, traced from its export form
  (:class:`~vrd_lightning.model.inference_step.InferenceStep`: the same function in fewer graph nodes) and checked
  against ``dream_step`` itself; batch and agents are dynamic (for streaming and custom loops).
* ``dream.onnx`` -- :meth:`VRDModel.dream_from` over the model's whole horizon: the step graph unrolled by the
  same :func:`~vrd_lightning.model.dream_loop.run_dream` loop (:mod:`vrd_lightning.fused_graph`), so one onnxruntime
  call dreams the whole horizon for every row of the batch (the server batches the requested worlds as rows).
* ``dream_no_plan.onnx`` -- the same without a given ego plan (``use_ego_plan`` all False, so every ``Where`` on it
  takes the dreamed side and the plan's arithmetic is dropped: about a sixth fewer nodes per step); the runtime dreams
  with it whenever a request has no plan.
* ``manifest.json`` -- input/output names and shapes (dynamic axes by name), the model's time step, substeps,
  horizon, number of targets, ``config.to_dict()``, versions and the sha256 of each graph, and ``inputs``: the input
  contract (:func:`input_contract`: history steps and stride, map radius and rule, lane boundaries, polyline points,
  vocabularies, frame conventions), taken from the checkpoint's DataModule settings; and ``precision``: the
  graphs' arithmetic (``--precision fp32|int8|bf16``, :mod:`vrd_lightning.precision`) with, for a reduced
  precision, its metrics against fp32 on a generated validation split.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from datamodules.scene import ENCODER_INPUTS, write_atomic
# The format the runtime reads, defined there (the serving side imports no torch, so not the other way).
from serve.runtime import MANIFEST_FORMAT
from vrd_lightning.fused_graph import build_fused_dream

MANIFEST_NAME = "manifest.json"
ENCODER_NAME = "encoder.onnx"
STEP_NAME = "rssm_step.onnx"
DREAM_NAME = "dream.onnx"
DREAM_NO_PLAN_NAME = "dream_no_plan.onnx"
GRAPH_FILES = {"encoder": ENCODER_NAME, "rssm_step": STEP_NAME, "dream": DREAM_NAME, "dream_no_plan": DREAM_NO_PLAN_NAME}
#: The temporary folders an export builds its artifacts in, inside ``--out_dir``.
EXPORT_TMP_PREFIX = ".export."
STATE_WIDTH = 5
OPSET = 17

ENCODER_OUTPUTS = ("z", "h", "state", "active", "targets", "world_log_prob", "actions")
STEP_INPUTS = ("h", "z", "state", "action", "target", "active", "ego_mask", "remaining", "ego_plan", "use_ego_plan")
STEP_OUTPUTS = ("h", "z", "controls", "state", "substates", "action")
#: ONNX value names must be unique within a graph, so the step graph's outputs get a ``_next`` suffix.
STEP_OUTPUT_NAMES = tuple(f"{name}_next" for name in STEP_OUTPUTS)
#: The fused dream: :meth:`VRDModel.dream_from`'s inputs (``ego_plan`` padded to the plan length) and positions.
DREAM_INPUTS = ("h", "z", "state", "action", "target", "active", "ego_mask", "ego_plan", "use_ego_plan")
DREAM_OUTPUTS = ("positions",)
#: The fused dream without a given ego plan (``use_ego_plan`` all False): the plan's inputs and arithmetic dropped.
DREAM_NO_PLAN_INPUTS = tuple(name for name in DREAM_INPUTS if name not in ("ego_plan", "use_ego_plan"))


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


def step_graph(model, **options) -> _Graph:
    """The step as exported: :class:`~vrd_lightning.model.inference_step.InferenceStep` (``dream_step`` in fewer ops;
    ``options`` turn its levers off, for ``benchmarks/bench_inference.py``)."""
    from vrd_lightning.model.inference_step import InferenceStep

    return _Graph(InferenceStep(model, **options), "forward", STEP_OUTPUTS)


def reference_step_graph(model) -> _Graph:
    """:meth:`VRDModel.dream_step` itself (the training path): what the exported step graph is checked against."""
    return _Graph(model, "dream_step", STEP_OUTPUTS)


def dream_graph(model) -> _Graph:
    return _Graph(model, "dream_from", DREAM_OUTPUTS)


class _NoPlanDream(nn.Module):
    """:meth:`VRDModel.dream_from` without a given plan: the reference of ``dream_no_plan.onnx``."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, h, z, state, action, target, active, ego_mask):
        batch = h.shape[0]
        plan = h.new_zeros(batch, self.model.schedule.plan_length, 2)
        no_plan = torch.zeros(batch, dtype=torch.bool)
        return (self.model.dream_from(h, z, state, action, target, active, ego_mask, plan, no_plan)["positions"],)


def dream_example(config, step_inputs: tuple, seed: int = 0) -> tuple:
    """The fused dream's inputs: the step's, less ``remaining``, with a whole padded plan for ``ego_plan``."""
    g = torch.Generator().manual_seed(seed)
    named = dict(zip(STEP_INPUTS, step_inputs))
    batch = named["h"].shape[0]
    plan_length = (config.num_model_steps + 1) * config.substeps
    named["ego_plan"] = torch.cumsum(torch.rand(batch, plan_length, 2, generator=g), dim=1)
    return tuple(named[name] for name in DREAM_INPUTS)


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
    dream_inputs = {name: step_inputs[name] for name in DREAM_INPUTS if name != "ego_plan"}
    dream_inputs["ego_plan"] = ("float32", ["batch", (config.num_model_steps + 1) * s, 2])
    dream_inputs = {name: dream_inputs[name] for name in DREAM_INPUTS}
    dream_outputs = {"positions": ("float32", ["batch", "agents", config.horizon_steps, 2])}

    def table(spec):
        return [{"name": k, "dtype": v[0], "shape": v[1]} for k, v in spec.items()]

    return {
        "encoder": {"inputs": table(encoder_inputs), "outputs": table(encoder_outputs)},
        "rssm_step": {"inputs": table(step_inputs), "outputs": table(step_outputs)},
        "dream": {"inputs": table(dream_inputs), "outputs": table(dream_outputs)},
        "dream_no_plan": {
            "inputs": table({name: dream_inputs[name] for name in DREAM_NO_PLAN_INPUTS}),
            "outputs": table(dream_outputs),
        },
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


#: onnxruntime's contrib ops, which the encoder and the step use (their fused attention nodes,
#: :func:`vrd_lightning.model.inference_step.attention_block_rows`).
CONTRIB_OPSETS = {"com.microsoft": 1}


def _export_one(module: nn.Module, inputs: tuple, spec: dict, path: Path, custom_opsets: dict | None = None) -> None:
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
                custom_opsets=CONTRIB_OPSETS if custom_opsets is None else custom_opsets,
                do_constant_folding=True,
                dynamo=False,
            )
        finally:
            torch.onnx.unregister_custom_op_symbolic("aten::atan2", OPSET)
    import onnx

    from vrd_lightning.onnx_rewrites import fold_constants

    graph = onnx.load(str(path))
    if fold_constants(graph):
        onnx.save(graph, str(path))
    onnx.checker.check_model(graph)


def load_model(ckpt_path: str | Path):
    """The :class:`VRDModel` of a Lightning checkpoint, read with ``weights_only=True`` (no pickled code runs)."""
    from vrd_lightning.checkpoint_config import load_vrd_module

    return load_vrd_module(ckpt_path).model.eval()


def input_contract(datamodule, config) -> dict:
    """Everything that turns raw tracks and maps into the encoder's inputs, from the DataModule the model was
    trained with (its settings) and the model's config: the manifest's ``inputs``, which the server applies."""
    from datamodules.base import INPUT_SETTINGS as switch
    from datamodules.scene import FRAME_CONVENTIONS, MAP_RULES
    from datamodules.vocabulary import agent_type_names, polyline_type_names

    return {
        "datamodule": f"{type(datamodule).__module__}.{type(datamodule).__qualname__}",
        "num_history_steps": int(datamodule.num_history_steps),
        # The last steps of that window a training scene could observe (INTERACTION's cases: 1 s); the runtime
        # masks older steps, so that a longer history sent to the service is read as in training.
        "observed_history_steps": int(datamodule.observed_history_steps),
        "history_stride": int(config.history_stride),
        "map_radius_m": float(datamodule.map_radius_m),
        "map_rule": datamodule.map_rule,
        "map_rule_text": MAP_RULES[datamodule.map_rule],
        # Datasets without the switch (inD) always keep their lane boundaries.
        "include_lane_boundaries": bool(getattr(datamodule, "include_lane_boundaries", switch["include_lane_boundaries"])),
        # levelX and INTERACTION can train on scenes without polylines (use_map false); AV2 always has its map.
        "use_map": bool(getattr(datamodule, "use_map", switch["use_map"])),
        "max_polyline_points": int(datamodule.max_polyline_points),
        "agent_types": agent_type_names(),
        "polyline_types": polyline_type_names(),
        "frame": FRAME_CONVENTIONS,
    }


def checkpoint_input_contract(ckpt_path: str | Path, config) -> dict:
    """:func:`input_contract` of a checkpoint's own DataModule settings (``datamodule_hyper_parameters``)."""
    from vrd_lightning.checkpoint_config import load_datamodule

    return input_contract(load_datamodule(ckpt_path), config)


def export_model(
    model,
    out_dir: str | Path,
    inputs: dict,
    check: bool = True,
    precision: str = "fp32",
    validation_scenarios: int | None = None,
    enforce: bool = True,
    datamodule=None,
) -> dict:
    """Export ``model`` (a :class:`VRDModel`) into ``out_dir`` with its :func:`input_contract` ``inputs``; returns
    the manifest (also written there).

    ``precision`` other than fp32 converts the fp32 graphs (:mod:`vrd_lightning.precision`) and measures them
    against fp32 on ``validation_scenarios`` scenes generated for ``datamodule`` (the DataModule the model was trained
    with, whose settings gave ``inputs``: :func:`~vrd_lightning.precision.validation_data`; required for a reduced
    precision, and named in the manifest's ``precision.validation_data``), int8 with one weight scale per tensor first and
    per output channel only if that misses the gate; if a metric moves by more than 1 % with both, the export
    raises :class:`~vrd_lightning.precision.PrecisionRejected` and writes nothing (``enforce=False``, for
    benchmarks, writes the closer one anyway with ``precision.offered`` false in the manifest). Where that dataset
    cannot be generated the export raises :class:`~vrd_lightning.precision.ValidationDataUnavailable` (a
    ``PrecisionRejected``) before writing anything, with ``enforce`` or not: there is nothing to measure against.
    """
    from vrd_lightning.precision import VALIDATION_SCENARIOS, VALIDATION_SEED, Precision, PrecisionRejected
    from vrd_lightning.precision import INT8_WEIGHTS, check_supported, convert_graph, describe_validation_data
    from vrd_lightning.precision import validate, validation_data

    precision = Precision(precision)
    check_supported(precision)
    model = model.eval()
    config = model.config
    if precision is not Precision.FP32:
        if datamodule is None:
            raise ValueError(f"a {precision.value} export needs the training DataModule (datamodule=) to validate on")
        # Before any graph is written: data that cannot be generated refuses the precision at once.
        scenes, data_report = validation_data(
            datamodule, config.horizon_s, validation_scenarios or VALIDATION_SCENARIOS, VALIDATION_SEED
        )
    num_history_steps = inputs["num_history_steps"]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    spec = io_spec(config, num_history_steps)
    encoder_inputs, step_inputs = example_inputs(config, num_history_steps)
    traced = {"encoder": (encoder_graph(model), encoder_inputs), "rssm_step": (step_graph(model), step_inputs)}
    # Build the whole set (graphs and manifest) in a temporary folder first, then install it (_install_artifacts):
    # a failed or killed export never leaves a half-written set that looks complete.
    with export_workspace(out) as tmp:
        fp32_dir = tmp / "fp32"
        fp32_dir.mkdir()
        with torch.no_grad():
            for name, (module, example) in traced.items():
                _export_one(module, example, spec[name], fp32_dir / GRAPH_FILES[name])
            rewrite_encoder(fp32_dir / ENCODER_NAME)
        build_fused_dreams(fp32_dir, model.schedule, spec)
        if check:
            with torch.no_grad():
                check_parity(model, fp32_dir, num_history_steps)
        precision_entry = {"name": Precision.FP32.value}
        _write_manifest(fp32_dir, config, inputs, spec, precision_entry)
        final_dir = fp32_dir
        if precision is not Precision.FP32:
            # The faster weight granularity first (one scale per weight); per channel only if that misses the gate.
            tried = []
            for weights in INT8_WEIGHTS:
                candidate = tmp / f"{precision.value}-{weights}"
                candidate.mkdir()
                for name in traced:
                    convert_graph(fp32_dir / GRAPH_FILES[name], candidate / GRAPH_FILES[name], precision,
                                  per_channel=weights == "per_channel")
                build_fused_dreams(candidate, model.schedule, spec)
                _write_manifest(candidate, config, inputs, spec, {"name": precision.value, "weights": weights})
                report = {**validate(fp32_dir, candidate, scenes, data_report), "validation_data": data_report}
                tried.append((weights, candidate, report))
                if report["offered"]:
                    break
            weights, final_dir, report = min(tried, key=lambda t: (not t[2]["offered"], t[2]["max_abs_relative_delta"]))
            precision_entry = {
                "name": precision.value, "weights": weights, "validation_seed": VALIDATION_SEED, **report,
                "tried": [{"weights": w, "max_abs_relative_delta": r["max_abs_relative_delta"], "offered": r["offered"]}
                          for w, _, r in tried],
            }
            if enforce and not report["offered"]:
                raise PrecisionRejected(
                    f"{precision.value} moves a validation metric on {describe_validation_data(data_report)} by "
                    f"{100 * report['max_abs_relative_delta']:.2f} % "
                    f"(at most {100 * report['tolerance']:g} % is offered; weights tried: "
                    f"{', '.join(w for w, _, _ in tried)}): {report['relative_delta']}",
                    report,
                )
        manifest = _write_manifest(final_dir, config, inputs, spec, precision_entry)
        _install_artifacts(final_dir, out)
    return manifest


class ExportBusy(RuntimeError):
    """Another ``vrd export`` is writing into the same folder."""


@contextlib.contextmanager
def export_workspace(out: Path):
    """A temporary folder inside ``out`` to build an export in (removed at the end), while holding an exclusive lock
    on ``out``; what a killed export left there (its temporary folders) is removed first.

    The lock (``flock`` on the folder itself, POSIX) is released by the system when its process ends, even by
    SIGKILL, so a temporary folder found while holding it belongs to no running export and is removed safely.

    Raises
    ------
    ExportBusy
        If another export holds the lock.
    """
    import fcntl

    fd = os.open(out, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ExportBusy(f"another vrd export is writing into {out}: wait for it, or export elsewhere") from None
        for stale in out.glob(EXPORT_TMP_PREFIX + "*"):
            shutil.rmtree(stale, ignore_errors=True)
        tmp = Path(tempfile.mkdtemp(dir=out, prefix=EXPORT_TMP_PREFIX))
        try:
            yield tmp
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    finally:
        os.close(fd)  # releases the lock


def _install_artifacts(source: Path, out: Path) -> None:
    """Move a complete artifact set (graphs and manifest) from ``source`` into ``out``, the manifest last.

    The old manifest goes first, so from then until the new one lands ``out`` holds no manifest (which every reader
    refuses: :class:`serve.runtime.Runtime`) rather than a mix of old and new graphs under an old manifest. Each step
    is flushed to disk, so a power loss leaves one of those states too.
    """
    from datamodules.scene import fsync_directory, fsync_file

    (out / MANIFEST_NAME).unlink(missing_ok=True)
    fsync_directory(out)
    for file in GRAPH_FILES.values():
        fsync_file(source / file)
        os.replace(source / file, out / file)
    fsync_directory(out)  # every graph is in place before the manifest that names them
    os.replace(source / MANIFEST_NAME, out / MANIFEST_NAME)
    fsync_directory(out)


def rewrite_encoder(path: Path) -> int:
    """The encoder's masked max-pools as products (:func:`vrd_lightning.onnx_rewrites.masked_max_as_product`)."""
    import onnx

    from vrd_lightning.model.layers import NEG_LARGE
    from vrd_lightning.onnx_rewrites import masked_max_as_product

    graph = onnx.load(str(path))
    count = masked_max_as_product(graph, NEG_LARGE)
    onnx.checker.check_model(graph)
    onnx.save(graph, str(path))
    return count


def build_fused_dreams(folder: Path, schedule, spec: dict) -> None:
    """Both fused dreams from the step graph in ``folder``: with a given ego plan, and without one."""
    build_fused_dream(folder / STEP_NAME, folder / DREAM_NAME, schedule, spec["dream"])
    build_fused_dream(folder / STEP_NAME, folder / DREAM_NO_PLAN_NAME, schedule, spec["dream_no_plan"], ego_plan=False)


def _write_manifest(folder: Path, config, inputs: dict, spec: dict, precision: dict) -> dict:
    """The manifest of the graphs in ``folder`` (their sha256 as they are there), written atomically."""
    import onnx

    import vrd_lightning

    manifest = {
        "format": MANIFEST_FORMAT,
        "model": "VRD",
        "dt_s": config.model_dt_s,
        "timestep_s": 0.1,
        "substeps": config.substeps,
        "num_model_steps": config.num_model_steps,
        "observation_steps": inputs["num_history_steps"],
        "horizon_s": config.horizon_s,
        "horizon_steps": config.horizon_steps,
        "num_targets": config.num_targets,
        "hidden_dim": config.hidden_dim,
        "precision": precision,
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
            name: {"file": file, "sha256": sha256_file(folder / file), **spec[name]} for name, file in GRAPH_FILES.items()
        },
    }
    write_atomic(folder / MANIFEST_NAME, lambda handle: handle.write(json.dumps(manifest, indent=2).encode()))
    return manifest


class ParityError(RuntimeError):
    """An exported graph's onnxruntime answer differs from torch's: the export is not written."""


def check_parity(model, artifacts: Path, num_history_steps: int, atol: float = 1e-4) -> None:
    """Run every graph with onnxruntime on inputs of other sizes than the export's; raise :class:`ParityError`
    naming the graph and the output if they disagree."""
    import onnxruntime as ort

    enc_in, step_in = example_inputs(model.config, num_history_steps, batch=3, agents=9, polylines=4, points=12, seed=1)
    checks = [
        (ENCODER_NAME, encoder_graph(model), enc_in, ENCODER_INPUTS, ENCODER_OUTPUTS),
        (STEP_NAME, reference_step_graph(model), step_in, STEP_INPUTS, STEP_OUTPUTS),
        (DREAM_NAME, dream_graph(model), dream_example(model.config, step_in, seed=1), DREAM_INPUTS, DREAM_OUTPUTS),
    ]
    # Without a plan: dream_from with use_ego_plan all False (its plan input is then never read).
    no_plan = dict(zip(DREAM_INPUTS, dream_example(model.config, step_in, seed=1)))
    no_plan["use_ego_plan"] = torch.zeros_like(no_plan["use_ego_plan"])
    checks.append((DREAM_NO_PLAN_NAME, _NoPlanDream(model), tuple(no_plan[n] for n in DREAM_NO_PLAN_INPUTS),
                   DREAM_NO_PLAN_INPUTS, DREAM_OUTPUTS))
    for name, module, inputs, in_names, out_names in checks:
        session = ort.InferenceSession(str(artifacts / name), providers=["CPUExecutionProvider"])
        expected = module(*inputs)
        got = session.run(None, {n: x.numpy() for n, x in zip(in_names, inputs)})
        for out_name, e, g in zip(out_names, expected, got):
            e = e.numpy()
            if e.shape != g.shape or not np.allclose(e, g, atol=atol, rtol=1e-4):
                diff = np.abs(e.astype(np.float64) - g).max() if e.shape == g.shape else f"shape {g.shape} != {e.shape}"
                raise ParityError(f"{name}: output {out_name!r} differs from torch ({diff})")


def main(argv: list[str] | None = None) -> None:
    from vrd_lightning.cli import OneLineErrorParser, expanded_path, positive
    from vrd_lightning.precision import VALIDATION_SCENARIOS, Precision, PrecisionRejected

    parser = OneLineErrorParser(prog="vrd export", description="export a VRD checkpoint to ONNX for `vrd serve`")
    parser.add_argument("--ckpt_path", "--ckpt-path", type=expanded_path, required=True,
                        help="Lightning checkpoint of a VRD model")
    parser.add_argument("--out_dir", "--out-dir", type=expanded_path, required=True, help="folder for encoder.onnx, rssm_step.onnx, dream.onnx, dream_no_plan.onnx and manifest.json")
    parser.add_argument("--no-check", action="store_true", help="skip the onnxruntime-vs-torch check after export")
    parser.add_argument(
        "--precision", choices=[p.value for p in Precision], default=Precision.FP32.value,
        help="the graphs' arithmetic; int8 is offered only within 1%% of fp32 on a generated validation split",
    )
    parser.add_argument(
        # At least 1: 0 was read as "not given" (the default's 48 scenarios), a negative count failed deep inside.
        "--validation_scenarios", "--validation-scenarios", type=positive(int), default=None,
        help=f"generated scenarios a reduced precision is measured on (default {VALIDATION_SCENARIOS})",
    )
    opts = parser.parse_args(argv)
    if opts.validation_scenarios is not None and opts.precision == Precision.FP32.value:
        # fp32 is not measured: the count would be ignored without a word, as if an fp32 export had been validated.
        parser.error(f"--validation_scenarios measures a reduced precision; --precision {opts.precision} is not "
                     f"measured (give --precision int8)")
    from vrd_lightning.checkpoint_config import CheckpointError, load_datamodule

    try:
        model = load_model(opts.ckpt_path)
    except CheckpointError as error:
        parser.error(str(error))
    try:
        datamodule = load_datamodule(opts.ckpt_path)
        inputs = input_contract(datamodule, model.config)
    except ValueError as error:
        parser.error(f"{error}: the export needs the data settings the model was trained with")
    try:  # here, not inside the export: a folder that cannot be made is one line, not a traceback
        Path(opts.out_dir).mkdir(parents=True, exist_ok=True)
    except OSError as error:
        reason = "a file of that name is there" if isinstance(error, FileExistsError) else error.strerror
        parser.exit(2, f"vrd export: --out_dir {opts.out_dir} cannot be made a folder: {reason}\n")
    try:
        manifest = export_model(
            model, opts.out_dir, inputs, check=not opts.no_check, precision=opts.precision,
            validation_scenarios=opts.validation_scenarios or VALIDATION_SCENARIOS, datamodule=datamodule,
        )
    except (PrecisionRejected, ExportBusy) as error:
        parser.exit(2, f"vrd export: {error}\n")
    except ParityError as error:  # the exporter's fault, not the user's: one line that says so, not a traceback
        parser.exit(2, f"vrd export: the exported graphs disagree with torch ({error}), so {opts.out_dir} is left "
                       "as it was; export again with --no-check to inspect them, and please report it with the "
                       "checkpoint\n")
    summary = {
        "out_dir": str(Path(opts.out_dir)),
        "files": {k: {"file": v["file"], "sha256": v["sha256"]} for k, v in manifest["graphs"].items()},
        "dt_s": manifest["dt_s"],
        "horizon_s": manifest["horizon_s"],
        "num_targets": manifest["num_targets"],
        "precision": manifest["precision"],
    }
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
