"""Reduced-precision exports (``vrd export --precision``): make the graphs, and measure what they cost in accuracy.

* ``fp32`` -- the graphs as traced; the default, and the one with 1e-3 m parity to torch.
* ``int8`` -- onnxruntime's dynamic quantization (``quantize_dynamic``: int8 weights, activations quantized per
  call), on every graph. Weights get one scale per tensor, which onnxruntime runs about a tenth faster
  (``benchmarks/bench_inference.py``'s int8 lever); the export falls back to one scale per output channel
  (:data:`INT8_WEIGHTS`) only if that misses the accuracy gate, and records which in the manifest.
* ``bf16`` -- refused: onnxruntime's CPU execution provider has no bfloat16 kernels for MatMul, Gemm or Add
  (:func:`bf16_support` asks the installed onnxruntime, so the refusal names what it answered).

A reduced precision is offered only if every metric (minADE1, minFDE1, actorMR1 at 3 s and at the horizon) on a
generated validation split is within :data:`MAX_RELATIVE_DELTA` of the fp32 graphs' (:func:`validate`): the export
refuses otherwise (see :func:`vrd_lightning.export.export_model`).
"""

from __future__ import annotations

import tempfile
from enum import Enum
from pathlib import Path

import numpy as np

#: The largest relative change of any validation metric that a reduced precision may bring (1 %).
MAX_RELATIVE_DELTA = 0.01
#: Generated validation scenarios a reduced-precision export is measured on, and their seed.
VALIDATION_SCENARIOS = 48
VALIDATION_SEED = 20_261_214


#: int8 weight granularities in the order the export tries them: the faster first.
INT8_WEIGHTS = ("per_tensor", "per_channel")


class Precision(str, Enum):
    FP32 = "fp32"
    INT8 = "int8"
    BF16 = "bf16"


class PrecisionRejected(RuntimeError):
    """A reduced precision moved a validation metric by more than :data:`MAX_RELATIVE_DELTA`, or cannot run."""

    def __init__(self, message: str, report: dict | None = None):
        super().__init__(message)
        self.report = report


def bf16_support() -> tuple[bool, str]:
    """Whether the installed onnxruntime's CPU provider can run a bfloat16 MatMul, and what it said."""
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper

    value = lambda name: helper.make_tensor_value_info(name, TensorProto.BFLOAT16, [4, 4])  # noqa: E731
    graph = helper.make_graph([helper.make_node("MatMul", ["a", "b"], ["c"])], "probe", [value("a"), value("b")], [value("c")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(model)
    try:
        ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    except Exception as error:  # onnxruntime raises its own exception types
        return False, f"onnxruntime {ort.__version__} CPUExecutionProvider: {str(error).strip()}"
    return True, f"onnxruntime {ort.__version__} CPUExecutionProvider runs a bfloat16 MatMul"


def check_supported(precision: Precision) -> None:
    """Raise :class:`PrecisionRejected` before any work if ``precision`` cannot be made here."""
    if precision is Precision.BF16:
        supported, answer = bf16_support()
        # Even where a later onnxruntime runs bfloat16 MatMul, this project has no bf16 graph converter yet.
        raise PrecisionRejected(
            f"--precision bf16 is not offered: {answer}" + ("; no bf16 graph converter is written" if supported else "")
        )


def convert_graph(source: Path, dest: Path, precision: Precision, per_channel: bool = False) -> None:
    """Write ``source`` (an fp32 graph) at ``precision`` to ``dest`` (int8: one scale per weight tensor, or per
    output channel with ``per_channel=True``)."""
    check_supported(precision)
    if precision is not Precision.INT8:
        raise ValueError(f"nothing to convert for {precision.value}")
    import logging

    from onnxruntime.quantization import QuantType, quantize_dynamic

    # quantize_dynamic logs a pre-processing hint on the root logger for every graph; it does not apply here.
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        quantize_dynamic(str(source), str(dest), per_channel=per_channel, weight_type=QuantType.QInt8)
    finally:
        root.setLevel(level)


def validation_scenes(contract: dict, horizon_steps: int, num_scenarios: int, seed: int) -> list:
    """A generated Argoverse 2 validation split, featurized with the export's input contract (without map polylines
    for a model trained without them, ``use_map`` false: the inputs it was trained on and will be served)."""
    from datamodules.av2_extractor import EMPTY_MAP_JSON, extract_scenario, scenario_files
    from datamodules.generate.av2_format import generate_av2_dataset

    with tempfile.TemporaryDirectory(prefix="vrd-precision-") as root:
        generate_av2_dataset(root, num_scenarios, seed, split_fractions=(0, 1, 0), num_workers=1, progress=False)
        folders = sorted(p for p in Path(root).glob("*/*") if p.is_dir())
        if not contract["use_map"]:
            for folder in folders:
                scenario_files(folder)[1].write_bytes(EMPTY_MAP_JSON)
        return [
            extract_scenario(
                folder,
                num_history_steps=contract["num_history_steps"],
                num_future_steps=horizon_steps,
                map_radius_m=contract["map_radius_m"],
                max_polyline_points=contract["max_polyline_points"],
                include_lane_boundaries=contract["include_lane_boundaries"],
            )
            for folder in folders
        ]


def validation_metrics(runtime, scenes: list, batch_size: int = 8) -> dict[str, float]:
    """minADE1, minFDE1 and actorMR1 at 3 s and at the horizon of ``runtime`` (a :class:`serve.runtime.Runtime`)."""
    import torch

    from datamodules.scene import pad_scenes
    from serve.runtime import encoder_inputs
    from vrd_lightning.metrics import MultiWorldMetrics, horizon_label, scored_horizons

    horizons = scored_horizons(runtime.horizon_steps)
    metrics = {steps: MultiWorldMetrics(steps) for steps in horizons}
    for start in range(0, len(scenes), batch_size):
        batch = pad_scenes(scenes[start : start + batch_size])
        forecast = runtime.forecast(encoder_inputs(batch), num_worlds=1).trajectories
        truth = torch.from_numpy(np.asarray(batch["agent_future"][..., :2], np.float64))
        scored = torch.from_numpy(np.asarray(batch["scored_mask"]) & np.asarray(batch["agent_mask"]))
        for metric in metrics.values():
            metric.update(torch.from_numpy(forecast.astype(np.float64)), truth, scored)
    out = {}
    for steps, metric in metrics.items():
        values = metric.compute()
        label = horizon_label(steps)
        out.update({f"{name}1_{label}": float(values[name]) for name in ("minADE", "minFDE", "actorMR")})
        out[f"num_scored_agents_{label}"] = int(values["num_scored_agents"])
    return out


def compare(fp32: dict[str, float], reduced: dict[str, float]) -> dict:
    """Relative change of every metric, and whether all stay within :data:`MAX_RELATIVE_DELTA`.

    A metric that is 0 in fp32 must stay exactly 0 (any change is an unbounded relative change).
    """
    deltas = {}
    for name, base in fp32.items():
        if name.startswith("num_"):
            continue
        change = reduced[name] - base
        deltas[name] = 0.0 if change == 0 else (float("inf") if base == 0 else change / abs(base))
    worst = max(abs(d) for d in deltas.values())
    return {
        "fp32": fp32,
        "reduced": reduced,
        "relative_delta": deltas,
        "max_abs_relative_delta": worst,
        "tolerance": MAX_RELATIVE_DELTA,
        "offered": bool(worst <= MAX_RELATIVE_DELTA),
    }


def validate(fp32_dir: Path, reduced_dir: Path, scenes: list, threads: int = 1) -> dict:
    """:func:`compare` of the fp32 export in ``fp32_dir`` and the reduced one in ``reduced_dir`` on ``scenes``."""
    from serve.runtime import Runtime

    fp32 = validation_metrics(Runtime(fp32_dir, intra_op_threads=threads), scenes)
    reduced = validation_metrics(Runtime(reduced_dir, intra_op_threads=threads), scenes)
    return {"num_scenarios": len(scenes), **compare(fp32, reduced)}
