"""Reduced-precision exports (``vrd export --precision``): make the graphs, and measure what they cost in accuracy.

* ``fp32`` -- the graphs as traced; the default, and the one with 1e-3 m parity to torch.
* ``int8`` -- onnxruntime's dynamic quantization (``quantize_dynamic``: int8 weights, activations quantized per
  call), on every graph. Weights get one scale per tensor, which onnxruntime runs about a tenth faster
  (``benchmarks/bench_inference.py``'s int8 lever); the export falls back to one scale per output channel
  (:data:`INT8_WEIGHTS`) only if that misses the accuracy gate, and records which in the manifest.
* ``bf16`` -- refused: onnxruntime's CPU execution provider has no bfloat16 kernels for MatMul, Gemm or Add
  (:func:`bf16_support` asks the installed onnxruntime, so the refusal names what it answered).

A reduced precision is offered only if every metric (minADE1, minFDE1, actorMR1 at 3 s and at the horizon) on a
generated validation split of the checkpoint's own dataset (:func:`validation_data`; each dataset of a mixture on
its own) is within
:data:`MAX_RELATIVE_DELTA` of the fp32 graphs' (:func:`validate`): the export refuses otherwise, and where that
dataset cannot be generated (see :func:`vrd_lightning.export.export_model`).
"""

from __future__ import annotations

import tempfile
from enum import Enum
from pathlib import Path

import numpy as np

#: The largest relative change of any validation metric that a reduced precision may bring (1 %).
MAX_RELATIVE_DELTA = 0.01
#: Generated validation scenes a reduced-precision export is measured on, and their seed.
VALIDATION_SCENARIOS = 48
VALIDATION_SEED = 20_261_214
#: The most generated recordings a recording format's validation scenes are drawn from (:func:`generate_for`).
VALIDATION_RECORDINGS = 4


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


def batch_row_products(model) -> list[str]:
    """The ``Gemm`` and ``MatMul`` nodes of ``model`` (an ONNX graph) with a weight whose input has one row per
    batch row (the ego's planner, in the step graph): onnx's shape inference gives that (B, F) input's first axis
    the graph inputs' batch axis.

    Dynamic quantization of such a product quantizes one row per call, which costs as much as the product: in fp32
    the forecast is as fast (docs/benchmarks.md), and those products were where int8 moved it most."""
    import onnx

    batch = {i.type.tensor_type.shape.dim[0].dim_param for i in model.graph.input if i.type.tensor_type.shape.dim}
    batch.discard("")
    inferred = onnx.shape_inference.infer_shapes(model, data_prop=True)
    # (B, F) inputs only: a (B, N, F) one has N rows per batch row
    first_axis = {v.name: v.type.tensor_type.shape.dim[0].dim_param for v in inferred.graph.value_info
                  if v.type.tensor_type.HasField("shape") and len(v.type.tensor_type.shape.dim) == 2}  # fmt: skip
    weights = {init.name for init in model.graph.initializer}
    return [n.name for n in model.graph.node
            if n.op_type in ("Gemm", "MatMul") and n.input[1] in weights and first_axis.get(n.input[0]) in batch]


def convert_graph(
    source: Path, dest: Path, precision: Precision, per_channel: bool = False, batch_rows_fp32: bool = True
) -> None:
    """Write ``source`` (an fp32 graph) at ``precision`` to ``dest`` (int8: one scale per weight tensor, or per
    output channel with ``per_channel=True``; with ``batch_rows_fp32`` the products of one row per batch row
    stay fp32, :func:`batch_row_products`)."""
    check_supported(precision)
    if precision is not Precision.INT8:
        raise ValueError(f"nothing to convert for {precision.value}")
    import logging

    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    exclude = []
    if batch_rows_fp32:
        # the quantizer first rewrites each Gemm as a MatMul named NAME_MatMul (and an Add), then picks nodes by name
        one_row = batch_row_products(onnx.load(str(source)))
        exclude = [f"{name}{suffix}" for name in one_row for suffix in ("", "_MatMul")]
    # quantize_dynamic logs a pre-processing hint on the root logger for every graph; it does not apply here.
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        quantize_dynamic(str(source), str(dest), per_channel=per_channel, weight_type=QuantType.QInt8,
                         nodes_to_exclude=exclude)
    finally:
        root.setLevel(level)


class ValidationDataUnavailable(PrecisionRejected):
    """No validation split of the checkpoint's own data can be generated (a DataModule no generator writes for, or
    settings the generated data cannot meet): the reduced precision cannot be measured, so it is not offered."""


#: Settings that say where a DataModule finds its files (the generated data is in its format's own layout, so
#: they go back to their defaults): they choose files, not how a scene is featurized.
LOCATION_SETTINGS = ("maps_dir", "location_folders", "map_file_pattern", "recordings", "scenarios")
#: How long a generated recording is per validation scene wanted, over the seconds between its scenes (a window's
#: stride, or a 4 s INTERACTION case): room for windows without an ego.
RECORDING_MARGIN = 2.0


def validation_data(datamodule, horizon_s: float, num_scenes: int, seed: int) -> tuple[list, dict]:
    """A generated validation split of the checkpoint's own dataset: ``num_scenes`` scenes written by the generator
    of ``datamodule``'s format (:attr:`~datamodules.base.SceneDataModule.generated_format`) and featurized by that
    DataModule's own extractor with the checkpoint's input settings (history, map radius and rule, lane boundaries,
    polyline points, ``use_map``), over ``horizon_s``; a mixture's are shared equally among its datasets (at
    least one each). A recording format's scenes are drawn across :func:`validation_recordings` recordings
    (:func:`draw_across_sources`, seeded by ``seed``), not taken from one recording's overlapping windows.

    Returns
    -------
    scenes : list of :class:`~datamodules.scene.SceneArrays`
        A mixture's dataset after dataset, in its order (:func:`scenes_by_dataset` splits them).
    report : dict
        ``datamodule`` (class path), ``generated_format``, ``num_scenes`` (and ``num_scenes_requested``), ``seed``,
        for a recording format ``sources`` (the scenes drawn from each recording, or INTERACTION case file, by
        source id), and for a mixture ``datasets``: the same per dataset.

    Raises
    ------
    ValidationDataUnavailable
        Naming the DataModule and why its data cannot be generated (no generator writes it, or its settings refuse
        the generated data); nothing else is validated on instead.
    """
    from datamodules.mixed import MixedDataModule

    if not isinstance(datamodule, MixedDataModule):
        return _generated_scenes(datamodule, horizon_s, num_scenes, seed)
    names = list(datamodule.children)
    scenes, reports = [], {}
    for i, name in enumerate(names):
        # An equal share each (the first get one more), at least one: a mixture is validated on every dataset it
        # was trained on, even with fewer scenes asked for than it has datasets.
        share = max(1, num_scenes // len(names) + (i < num_scenes % len(names)))
        part, reports[name] = _generated_scenes(datamodule.children[name], horizon_s, share, seed + i)
        scenes += part
    return scenes, {"datamodule": _class_path(datamodule), "num_scenes": len(scenes),
                    "num_scenes_requested": num_scenes, "datasets": reports}


def describe_validation_data(report: dict) -> str:
    """``"3 generated ind scenes (InDDataModule)"``, or per dataset for a mixture: what :func:`validation_data` used."""
    if "datasets" in report:
        return " + ".join(f"{describe_validation_data(part)} as {name!r}" for name, part in report["datasets"].items())
    return f"{report['num_scenes']} generated {report['generated_format']} scenes ({report['datamodule'].rsplit('.', 1)[-1]})"


def _class_path(obj) -> str:
    return f"{type(obj).__module__}.{type(obj).__qualname__}"


def _generated_scenes(datamodule, horizon_s: float, num_scenes: int, seed: int) -> tuple[list, dict]:
    """:func:`validation_data` of one dataset (not a mixture)."""
    fmt = getattr(datamodule, "generated_format", None)
    what = _class_path(datamodule)
    if fmt is None:
        raise ValidationDataUnavailable(
            f"no generator writes {what} data (`vrd generate` writes {', '.join(generated_formats())}), so a reduced "
            f"precision cannot be validated on the data the model was trained on, and is not offered",
            {"offered": False, "validation_data": {"datamodule": what, "generated_format": None}},
        )
    with tempfile.TemporaryDirectory(prefix="vrd-precision-") as root:
        generated = validation_datamodule(datamodule, root, horizon_s)
        generate_for(generated, Path(root), num_scenes, seed)
        try:
            scenes, sources = _extract(generated, num_scenes, seed)
        except ValueError as error:  # a DataError: the settings ask for more than the generated files hold
            raise ValidationDataUnavailable(
                f"{what} cannot featurize generated {fmt} validation data over the model's {horizon_s:g} s horizon: "
                f"{error}", {"offered": False, "validation_data": {"datamodule": what, "generated_format": fmt}},
            ) from None
    if not scenes:
        raise ValidationDataUnavailable(
            f"the generated {fmt} data yields no scene with {what}'s settings, so a reduced precision cannot be "
            f"validated", {"offered": False, "validation_data": {"datamodule": what, "generated_format": fmt}},
        )
    report = {"datamodule": what, "generated_format": fmt, "num_scenes": len(scenes),
              "num_scenes_requested": num_scenes, "seed": seed}  # fmt: skip
    if fmt != "av2":  # an AV2 scenario is its own source; a recording's windows are not independent
        report["sources"] = sources
    return scenes, report


def _extract(generated, num_scenes: int, seed: int) -> tuple[list, dict[str, int]]:
    """``num_scenes`` scenes with ground truth that ``generated``'s own extractor makes of its sources, drawn across
    them (:func:`draw_across_sources`), and how many each source gave (by source id)."""
    by_source = {}
    # Every generated scene is unseen in training; the validation split first (AV2 and levelX put all there, the
    # generated INTERACTION cases a fifth).
    for split in ("val", "train"):
        for source in generated.list_sources(split):
            by_source[source.source_id] = [scene for scene in generated.extractor()(source) if scene.has_future]
        if sum(len(scenes) for scenes in by_source.values()) >= num_scenes:
            break
    scenes = draw_across_sources(by_source, num_scenes, seed)
    drawn = {id(scene) for scene in scenes}
    counts = {source: sum(id(scene) in drawn for scene in part) for source, part in by_source.items()}
    return scenes, {source: count for source, count in counts.items() if count}


def generated_formats() -> list[str]:
    """The formats ``vrd generate`` writes."""
    from vrd_lightning.cli import RECORDING_GENERATORS

    return ["av2", *RECORDING_GENERATORS]


def validation_datamodule(datamodule, data_root: str | Path, horizon_s: float):
    """``datamodule`` (a checkpoint's) with the same featurizing settings, reading generated data in ``data_root``
    over ``horizon_s``: the :data:`LOCATION_SETTINGS` at their defaults, every recording in the validation split.

    Raises
    ------
    ValidationDataUnavailable
        If the DataModule refuses those settings (a horizon longer than its format allows, say), with its reason.
    """
    import inspect

    cls = type(datamodule)
    parameters = inspect.signature(cls.__init__).parameters
    overrides = {name: parameters[name].default for name in LOCATION_SETTINGS if name in parameters}
    if "split_mode" in parameters:  # recordings cut into windows: all of the one generated recording is validation
        overrides.update(split_mode="recordings", split_fractions=(0.0, 1.0, 0.0))
    overrides.update(data_root=str(data_root), cache_dir=None, horizon_s=horizon_s, val_split="val",
                     max_scenes_per_split=None, limit_eval_scenarios=None, skip_bad=False)  # fmt: skip
    try:
        return cls(**{**dict(datamodule.hparams), **overrides})
    except ValueError as error:  # SettingsError and the DataModules' own checks
        raise ValidationDataUnavailable(
            f"{_class_path(datamodule)} cannot read generated validation data over the model's {horizon_s:g} s "
            f"horizon: {error}", {"offered": False, "validation_data": {"datamodule": _class_path(datamodule)}},
        ) from None


def generate_for(datamodule, root: Path, num_scenes: int, seed: int) -> None:
    """Write data of ``datamodule``'s :attr:`generated_format` into ``root``: ``num_scenes`` AV2 scenarios, all in
    ``val``, or :func:`validation_recordings` recordings, each long enough for its share of about ``num_scenes``
    scenes with the DataModule's windows or cases."""
    fmt = datamodule.generated_format
    if fmt == "av2":
        from datamodules.generate.av2_format import generate_av2_dataset

        generate_av2_dataset(root, num_scenes, seed, split_fractions=(0, 1, 0), num_workers=1, progress=False)
        return
    from vrd_lightning.cli import recording_generator

    if getattr(datamodule, "layout", None) == "cases":
        from datamodules.generate.interaction_format import CASE_FRAMES

        window_s, between_s = CASE_FRAMES / 10, CASE_FRAMES / 10
    else:
        window_s, between_s = datamodule.window_s, datamodule.window_stride_s
    num_recordings = validation_recordings(num_scenes)
    per_recording = -(-num_scenes // num_recordings)
    duration_s = window_s + RECORDING_MARGIN * per_recording * between_s
    recording_generator(fmt)(root, num_recordings, seed, duration_s=duration_s, num_workers=1, progress=False)


def validation_recordings(num_scenes: int) -> int:
    """How many recordings the validation scenes of a recording format are drawn from: up to
    :data:`VALIDATION_RECORDINGS`, and no more than scenes (one recording's overlapping windows are correlated, so
    they are spread over several)."""
    return max(1, min(num_scenes, VALIDATION_RECORDINGS))


def draw_across_sources(scenes_by_source: dict[str, list], num_scenes: int, seed: int) -> list:
    """``num_scenes`` scenes taken in turn from each source (in ``scenes_by_source``'s order), each source's in a
    seeded random order: deterministic, and spread over every source rather than the first one's consecutive
    (overlapping) windows."""
    rng = np.random.default_rng([int(seed), 2])
    queues = [[scenes[i] for i in rng.permutation(len(scenes))] for scenes in scenes_by_source.values()]
    drawn = []
    for turn in range(max((len(q) for q in queues), default=0)):
        drawn += [queue[turn] for queue in queues if turn < len(queue)]
    return drawn[:num_scenes]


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

    A metric that is 0 in fp32 must stay exactly 0 (any change is an unbounded relative change), and one that is
    not finite on either side (a diverged forecast's infinite error, NaN) must be the same on both: otherwise the
    change is infinite (as NaN it would compare as neither larger nor smaller than the tolerance, and slip through).
    """
    deltas = {}
    for name, base in fp32.items():
        if name.rsplit("/", 1)[-1].startswith("num_"):  # a count (``ind/num_scored_agents_3s`` of a mixture)
            continue
        value = reduced[name]
        if value == base:
            deltas[name] = 0.0
        elif base == 0 or not (np.isfinite(base) and np.isfinite(value)):
            deltas[name] = float("inf")
        else:
            deltas[name] = (value - base) / abs(base)
    worst = max(abs(d) for d in deltas.values())
    return {
        "fp32": fp32,
        "reduced": reduced,
        "relative_delta": deltas,
        "max_abs_relative_delta": worst,
        "tolerance": MAX_RELATIVE_DELTA,
        "offered": bool(worst <= MAX_RELATIVE_DELTA),
    }


def scenes_by_dataset(scenes: list, report: dict) -> dict[str, list]:
    """:func:`validation_data`'s ``scenes`` per dataset of a mixture (its ``report["datasets"]``, in the order they
    were drawn), or ``{"": scenes}`` for one dataset."""
    if "datasets" not in report:
        return {"": scenes}
    parts, start = {}, 0
    for name, part in report["datasets"].items():
        parts[name] = scenes[start : start + part["num_scenes"]]
        start += part["num_scenes"]
    return parts


def validate(fp32_dir: Path, reduced_dir: Path, scenes: list, data_report: dict | None = None, threads: int = 1) -> dict:
    """:func:`compare` of the fp32 export in ``fp32_dir`` and the reduced one in ``reduced_dir`` on ``scenes``.

    With a mixture's ``data_report`` (:func:`validation_data`'s), every dataset is measured on its own scenes and
    each of its metrics gated: pooled, a dataset made worse could hide behind one made better. The metrics are
    then named ``dataset/metric`` (as in ``--metrics_out``), and ``datasets`` gives each dataset's
    ``num_scenarios``, ``max_abs_relative_delta`` and ``offered``.
    """
    from serve.runtime import Runtime

    runtimes = [Runtime(folder, intra_op_threads=threads) for folder in (fp32_dir, reduced_dir)]
    parts = scenes_by_dataset(scenes, data_report or {})
    measured = {name: [validation_metrics(runtime, part) for runtime in runtimes] for name, part in parts.items()}
    for name, (base, _) in measured.items():
        unscored = [key.removeprefix("num_scored_agents_") for key, count in base.items()
                    if key.startswith("num_scored_agents_") and count == 0]  # fmt: skip
        if unscored:  # its metrics are NaN there on both sides: nothing would be measured
            what = f"the {len(parts[name])} validation scene(s)" + (f" of {name!r}" if name else "")
            raise ValidationDataUnavailable(
                f"{what} have no scored agent at {' and '.join(unscored)}, so a reduced precision cannot be validated "
                f"there: give more --validation_scenarios", {"offered": False, "unscored_horizons": unscored},
            )
    if "" in measured:
        return {"num_scenarios": len(scenes), **compare(*measured[""])}
    fp32, reduced = ({f"{name}/{metric}": value for name, pair in measured.items() for metric, value in pair[i].items()}
                     for i in (0, 1))  # fmt: skip
    report = {"num_scenarios": len(scenes), **compare(fp32, reduced)}
    report["datasets"] = {}
    for name, (base, low) in measured.items():
        part = compare(base, low)
        report["datasets"][name] = {"num_scenarios": len(parts[name]),
                                    **{key: part[key] for key in ("max_abs_relative_delta", "offered")}}
    return report
