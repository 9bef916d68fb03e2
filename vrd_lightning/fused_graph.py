"""The fused dream graph: the exported step graph, unrolled over the horizon by :func:`run_dream` itself.

:func:`vrd_lightning.model.dream_loop.run_dream` is array-library free: it calls a ``step`` function and a few
:class:`~vrd_lightning.model.dream_loop.ArrayOps`. Here the "arrays" are names in an ONNX graph under construction
and ``step`` appends a copy of the step graph's nodes, so the loop that builds the fused graph is the very loop
torch and the served step loop run (no second copy of what is dreamed). Building takes a second, where tracing
:meth:`VRDModel.dream_from` unrolled through ``torch.onnx.export`` took minutes at dt 0.1 and made a graph that
onnxruntime needed tens of seconds to load.

Work that cannot change from one step to the next is done once (``hoist=True``): every node of the step graph whose
inputs are all loop-invariant -- weights, constants, the inputs fixed over the dream (``target``, ``active``,
``ego_mask``, ``use_ego_plan``) and the *shapes* of the carried inputs (their shapes never change) -- is emitted once
and shared by all steps. So is every ``Shape`` (``hoist_shapes=True``): a step's inputs have the same shapes in
every step, so each of its tensors does too, and the shape arithmetic that torch's tracer emits around every
reshape (``Shape``, ``Gather``, ``Unsqueeze``, ``Concat``: a third of the step graph's nodes) is computed once, from
the first step's tensors. (A step graph with an op whose output shape depends on values is refused that.)

Between steps, a step reads what the previous one carried in the form it was computed in: the ``h`` and ``z`` rows
without their reshape to (B, A, D) and back, the ``state`` from the parts it was concatenated from (so its yaw's
cos and sin are the previous step's integrator's); and at one substep per step the positions are the steps' states
concatenated once. Each is exact (the same values), and onnxruntime runs about five nodes fewer per step.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from vrd_lightning.model.dream_loop import CARRIED, FIXED, DreamSchedule, run_dream
from vrd_lightning.onnx_rewrites import live_nodes

#: Ops whose output shape depends on input *values*: with one in the step graph, shapes may differ between steps.
VALUE_DEPENDENT_SHAPES = frozenset({"NonZero", "Unique", "TopK", "Compress", "Loop", "If", "Scan", "Range", "Tile"})


class _Builder:
    """Nodes of the fused graph, with unique names."""

    def __init__(self) -> None:
        self.nodes: list[onnx.NodeProto] = []
        self.initializers: list[onnx.TensorProto] = []
        self._count = 0

    def fresh(self, hint: str) -> str:
        self._count += 1
        return f"fused/{hint}_{self._count}"

    def node(self, op: str, inputs: list[str], hint: str, **attrs) -> str:
        out = self.fresh(hint)
        self.nodes.append(helper.make_node(op, inputs, [out], name=out, **attrs))
        return out

    def constant(self, value, hint: str) -> str:
        name = self.fresh(hint)
        self.initializers.append(numpy_helper.from_array(np.asarray(value), name))
        return name


class _Value:
    """A tensor of the fused graph, as :func:`run_dream` sees one: indexable, with a name."""

    def __init__(self, builder: _Builder, name: str):
        self.builder = builder
        self.name = name

    def __getitem__(self, index) -> "_Value":
        index = index if isinstance(index, tuple) else (index,)
        starts, ends, axes = [], [], []
        for axis, part in enumerate(index):
            if not isinstance(part, slice) or part.step not in (None, 1):
                raise TypeError(f"the fused graph supports plain slices only, got {part!r}")
            if part.start is None and part.stop is None:
                continue
            starts.append(part.start or 0)
            ends.append(part.stop if part.stop is not None else 2**62)
            axes.append(axis)
        b = self.builder
        args = [self.name, b.constant(starts, "starts"), b.constant(ends, "ends"), b.constant(axes, "axes")]
        return _Value(b, b.node("Slice", args, "slice"))


class _OnnxOps:
    """:class:`~vrd_lightning.model.dream_loop.ArrayOps` that append nodes (``full`` is all :func:`run_dream` uses)."""

    def __init__(self, builder: _Builder, batch_shape: str):
        self.builder = builder
        self.batch_shape = batch_shape

    def cat(self, arrays, axis):
        return _Value(self.builder, self.builder.node("Concat", [a.name for a in arrays], "cat", axis=axis))

    def repeat_last(self, plan, count):
        raise NotImplementedError("the fused graph takes the ego plan already padded")

    def full(self, batch_like, value):
        # The batch size is the same for every step: one Shape node, made once, serves all of them.
        tensor = helper.make_tensor("value", TensorProto.FLOAT, [1], [float(value)])
        return _Value(self.builder, self.builder.node("ConstantOfShape", [self.batch_shape], "full", value=tensor))


class _StepInliner:
    """``step(**inputs)`` for :func:`run_dream`: appends one renamed copy of the step graph's nodes."""

    def __init__(
        self, step: onnx.ModelProto, builder: _Builder, carried_shapes_from: dict[str, str], hoist: bool,
        hoist_shapes: bool = False,
    ):
        self.graph = step.graph
        self.builder = builder
        self.hoist = hoist
        dependent = sorted({n.op_type for n in step.graph.node} & VALUE_DEPENDENT_SHAPES)
        if hoist_shapes and dependent:
            raise ValueError(f"cannot hoist shapes: the step graph has ops with value-dependent shapes {dependent}")
        self.hoist_shapes = hoist and hoist_shapes
        self.carried_shapes_from = carried_shapes_from
        self.invariant: dict[str, str] = {init.name: init.name for init in self.graph.initializer}
        self.calls = 0
        self.outputs: list[dict[str, _Value]] = []  # each step's, in step order

    def __call__(self, **inputs: _Value) -> dict[str, _Value]:
        k, self.calls = self.calls, self.calls + 1
        names: dict[str, str] = {name: value.name for name, value in inputs.items()}
        names.update(self.invariant)
        fixed = {inp for inp in FIXED}
        invariant_here = set(self.invariant) | fixed if self.hoist else set(self.invariant)
        for node in self.graph.node:
            is_shape_of_carried = node.op_type == "Shape" and node.input[0] in CARRIED
            # Any tensor's shape is the same in every step: the first step's Shape serves them all.
            is_shape = self.hoist_shapes and node.op_type == "Shape"
            hoistable = self.hoist and (
                all(i in invariant_here or i == "" for i in node.input) or is_shape_of_carried or is_shape
            )
            if hoistable and all(o in self.invariant for o in node.output):
                continue  # emitted by an earlier step
            prefix = "fused/inv/" if hoistable else f"fused/s{k}/"
            new_inputs = []
            for i in node.input:
                if is_shape_of_carried and hoistable:
                    new_inputs.append(self.carried_shapes_from[i])
                else:
                    new_inputs.append(names[i] if i else "")
            new_outputs = [prefix + o for o in node.output]
            copy = onnx.NodeProto()
            copy.CopyFrom(node)
            copy.name = prefix + (node.name or node.output[0])
            del copy.input[:]
            copy.input.extend(new_inputs)
            del copy.output[:]
            copy.output.extend(new_outputs)
            self.builder.nodes.append(copy)
            for old, new in zip(node.output, new_outputs):
                names[old] = new
                if hoistable:
                    self.invariant[old] = new
                    invariant_here.add(old)
        outputs = {out.name.removesuffix("_next"): _Value(self.builder, names[out.name]) for out in self.graph.output}
        self.outputs.append(outputs)
        return outputs


#: Ops that only move or reshape values: all-False in, all-False out (for :func:`_without_ego_plan`).
_VALUE_PRESERVING = frozenset({"Identity", "Unsqueeze", "Squeeze", "Reshape", "Expand", "Flatten"})


def _without_ego_plan(nodes: list[onnx.NodeProto], use_ego_plan: str) -> list[onnx.NodeProto]:
    """``nodes`` with ``use_ego_plan`` known to be all False: every ``Where`` it selects with (directly, reshaped,
    or through an ``And``) takes its "else" input, so the given-plan arithmetic is left unread (and dropped by
    :func:`live_nodes`).

    Raises ``ValueError`` if any other node reads the flag: the graph would still need it.
    """
    false, alias, kept = {use_ego_plan}, {}, []
    for node in nodes:
        inputs = [alias.get(i, i) for i in node.input]
        if inputs and inputs[0] in false and node.op_type in _VALUE_PRESERVING:
            false.add(node.output[0])
            continue
        if node.op_type == "Where" and inputs[0] in false:
            alias[node.output[0]] = inputs[2]
            continue
        if node.op_type == "And" and any(i in false for i in inputs):
            false.add(node.output[0])  # False and anything is False
            continue
        if any(i in false for i in inputs):
            raise ValueError(f"cannot dream without an ego plan: {node.op_type} node {node.name!r} reads use_ego_plan")
        del node.input[:]
        node.input.extend(inputs)
        kept.append(node)
    return kept


def _step_tensor(name: str) -> str:
    """The step graph's name of a fused graph tensor (``fused/s3//Add_output_0`` -> ``/Add_output_0``)."""
    return re.sub(r"^fused/(s\d+|inv)/", "", name)


def _read_through(node: onnx.NodeProto, alias: dict[str, str]) -> None:
    """Make ``node`` read, for each of its inputs that ``alias`` maps, the value that input stands for."""
    if any(i in alias for i in node.input):
        inputs = [alias.get(i, i) for i in node.input]
        del node.input[:]
        node.input.extend(inputs)

def _skip_reshape_round_trips(
    nodes: list[onnx.NodeProto], constants: dict, static_shapes: dict, outputs: set[str]
) -> list[onnx.NodeProto]:
    """``nodes`` with every ``Reshape(Reshape(x, any), [-1, D])`` read as ``x`` itself where ``x`` is (N, D).

    Exact: both reshapes keep the elements' order, and the first one holds N D elements, so the second makes
    (N, D) of the same values. Between unrolled steps this is the carried ``h`` and ``z``: a step writes its
    (B A, D) rows as (B, A, D), and the next step reads them back as rows. ``static_shapes`` are the step graph's
    inferred shapes (a dimension an int where it is static), ``constants`` its initializers' values.
    """
    producer: dict[str, onnx.NodeProto] = {}
    alias: dict[str, str] = {}
    kept = []
    for node in nodes:
        _read_through(node, alias)
        if node.op_type == "Reshape" and node.output[0] not in outputs:
            target = constants.get(node.input[1])
            source = producer.get(node.input[0])
            if (target is not None and target.tolist()[:1] == [-1] and len(target) == 2 and target[1] > 0
                    and source is not None and source.op_type == "Reshape"):
                shape = static_shapes.get(_step_tensor(source.input[0]))
                if shape is not None and len(shape) == 2 and shape[1] == int(target[1]):
                    alias[node.output[0]] = source.input[0]
                    continue
        for out in node.output:
            producer[out] = node
        kept.append(node)
    return kept


def _constant_ints(constants: dict, name: str) -> list[int] | None:
    value = constants.get(name)
    return None if value is None or value.dtype.kind not in "iu" else [int(v) for v in value.ravel()]


def _concat_part(node: onnx.NodeProto, producer: dict, constants: dict, static_shapes: dict):
    """For a ``Slice`` of one axis of a ``Concat`` along that axis, inside one of its inputs: that input's name and
    the slice's start, end and the input's width along the axis; else None."""
    source = producer.get(node.input[0])
    if source is None or source.op_type != "Concat" or len(node.input) not in (4, 5):
        return None
    starts, ends, axes = (_constant_ints(constants, node.input[i]) for i in (1, 2, 3))
    steps = _constant_ints(constants, node.input[4]) if len(node.input) == 5 else [1]
    rank = len(static_shapes.get(_step_tensor(source.output[0])) or [])
    if not (rank and starts and ends and axes and steps == [1] and len(starts) == len(ends) == len(axes) == 1):
        return None
    axis = next(a.i for a in source.attribute if a.name == "axis") % rank
    widths = [(static_shapes.get(_step_tensor(i)) or [None] * rank)[axis] for i in source.input]
    if axes[0] % rank != axis or starts[0] < 0 or ends[0] < 0 or None in widths:
        return None
    offset = 0
    for name, width in zip(source.input, widths):
        start, end = starts[0] - offset, min(ends[0], sum(widths)) - offset
        if 0 <= start < end <= width:
            return name, start, end, width
        offset += width
    return None


def _slice_through_concat(
    nodes: list[onnx.NodeProto], constants: dict, static_shapes: dict, builder: "_Builder", outputs: set[str]
) -> list[onnx.NodeProto]:
    """``nodes`` with every ``Slice`` of one axis of a ``Concat`` along that axis that stays inside one of its
    inputs read from that input: the input itself if the slice is all of it, else a ``Slice`` of it.

    Between unrolled steps this is the carried ``state``: a step writes it as ``Concat(position, yaw_speed)``, and
    the next one slices it back apart (so its cos and sin of the yaw become the previous step's own:
    :func:`_common_subexpressions`). Exact: the same elements. Input widths come from ``static_shapes``
    (:func:`_static_shapes`); a slice with steps, or of an input of unknown width, is left as it is.
    """
    producer: dict[str, onnx.NodeProto] = {}
    alias: dict[str, str] = {}
    kept = []
    for node in nodes:
        _read_through(node, alias)
        part = None
        if node.op_type == "Slice" and node.output[0] not in outputs:
            part = _concat_part(node, producer, constants, static_shapes)
        if part is not None:
            name, start, end, width = part
            if (start, end) == (0, width):
                alias[node.output[0]] = name
                continue
            bounds = [builder.constant([start], "starts"), builder.constant([end], "ends")]
            for bound, value in zip(bounds, (start, end)):
                constants[bound] = np.asarray([value], np.int64)
            inputs = [name, *bounds, *node.input[3:]]  # the same axes (and steps of 1)
            node = helper.make_node("Slice", inputs, list(node.output), name=node.name)
        for out in node.output:
            producer[out] = node
        kept.append(node)
    return kept


#: Ops whose outputs differ between two calls with the same inputs: never merged.
_RANDOM = frozenset({"RandomNormal", "RandomNormalLike", "RandomUniform", "RandomUniformLike", "Multinomial",
                     "Bernoulli", "Dropout"})


def _common_subexpressions(nodes: list[onnx.NodeProto], constants: dict, outputs: set[str]) -> list[onnx.NodeProto]:
    """``nodes`` with each node that repeats an earlier one (same op, attributes and inputs, constant inputs
    compared by value) read from the earlier one. onnxruntime's own pass compares constants by name, so it misses
    a ``Slice`` made by :func:`_slice_through_concat` that repeats one of the step graph's. Random ops are kept."""
    seen: dict[tuple, onnx.NodeProto] = {}
    alias: dict[str, str] = {}
    kept = []
    for node in nodes:
        _read_through(node, alias)

        def canonical(name):
            value = constants.get(name)
            return ("const", value.dtype.str, value.shape, value.tobytes()) if value is not None else name

        key = (node.op_type, node.domain, tuple(canonical(i) for i in node.input),
               tuple(a.SerializeToString() for a in node.attribute))  # fmt: skip
        earlier = None if node.op_type in _RANDOM else seen.get(key)
        if earlier is not None and not set(node.output) & outputs and len(earlier.output) == len(node.output):
            alias.update(zip(node.output, earlier.output))
            continue
        seen[key] = node
        kept.append(node)
    return kept


def _static_shapes(step: onnx.ModelProto) -> dict[str, list]:
    """Each tensor of the step graph that onnx's shape inference gives a shape: its dimensions (ints where static)."""
    inferred = onnx.shape_inference.infer_shapes(step, data_prop=True)
    shapes = {}
    for value in list(inferred.graph.value_info) + list(inferred.graph.output):
        if value.type.tensor_type.HasField("shape"):
            dims = value.type.tensor_type.shape.dim
            shapes[value.name] = [d.dim_value if d.HasField("dim_value") else None for d in dims]
    return shapes


def build_fused_dream(
    step_path: str | Path,
    out_path: str | Path,
    schedule: DreamSchedule,
    spec: dict,
    hoist: bool = True,
    hoist_shapes: bool = True,
    ego_plan: bool = True,
    skip_reshapes: bool = True,
    positions_from_states: bool = True,
    slice_concats: bool = True,
) -> None:
    """Write the fused dream graph for ``schedule``'s whole horizon from the step graph at ``step_path``.

    ``spec`` is :func:`vrd_lightning.export.io_spec`'s ``"dream"`` entry (input and output names, dtypes, shapes).
    ``ego_plan=False`` writes the dream without a given ego plan (``spec`` is then ``"dream_no_plan"``'s, without the
    ``ego_plan`` and ``use_ego_plan`` inputs): the same function with ``use_ego_plan`` all False, less the nodes that
    only the plan needs. ``skip_reshapes``: a step reads the previous step's ``h`` and ``z`` rows without reshaping
    them back and forth (:func:`_skip_reshape_round_trips`). ``positions_from_states``: with one substep per model
    step, the positions are the steps' ``state`` outputs (a step's last substate, so its only one) concatenated
    once, not each step's ``substates`` (its ``state`` with an axis added). ``slice_concats`` (with ``hoist``): a
    step reads the previous step's ``state`` from the parts it was concatenated from
    (:func:`_slice_through_concat`), and work that repeats the previous step's is done once
    (:func:`_common_subexpressions`).
    """
    step = onnx.load(str(step_path))
    builder = _Builder()
    inputs = {name: _Value(builder, name) for name in CARRIED + FIXED + ("ego_plan",)}
    batch_shape = builder.node("Shape", ["state"], "batch_shape", end=1)
    carried_shapes = {name: name for name in CARRIED}  # Shape(initial carried input) == Shape(any step's)
    inliner = _StepInliner(step, builder, carried_shapes, hoist, hoist_shapes)
    initial = {name: inputs[name] for name in CARRIED + FIXED}
    substates, _ = run_dream(
        inliner, initial, inputs["ego_plan"], schedule.num_model_steps, schedule, _OnnxOps(builder, batch_shape)
    )
    if positions_from_states and schedule.substeps == 1:
        states = builder.node("Concat", [out["state"].name for out in inliner.outputs], "states", axis=2)  # (B, A, 4 T)
        all_substates = builder.node("Reshape", [states, builder.constant([0, 0, -1, 4], "shape")], "substates")
    else:
        all_substates = builder.node("Concat", [s.name for s in substates], "substates", axis=2)
    positions = _Value(builder, all_substates)[:, :, :, 0:2]
    builder.nodes.append(helper.make_node("Identity", [positions.name], ["positions"], name="positions"))

    if not ego_plan:
        builder.nodes = _without_ego_plan(builder.nodes, "use_ego_plan")
    if skip_reshapes:
        constants = {init.name: numpy_helper.to_array(init) for init in step.graph.initializer}
        outputs = {e["name"] for e in spec["outputs"]}
        builder.nodes = _skip_reshape_round_trips(builder.nodes, constants, _static_shapes(step), outputs)
    if slice_concats and hoist:  # its common subexpressions would hoist what hoist=False leaves in each step
        constants = {t.name: numpy_helper.to_array(t) for t in list(step.graph.initializer) + builder.initializers}
        outputs = {e["name"] for e in spec["outputs"]}
        builder.nodes = _slice_through_concat(builder.nodes, constants, _static_shapes(step), builder, outputs)
        builder.nodes = _common_subexpressions(builder.nodes, constants, outputs)
    # with shapes hoisted, a step's copy of a tensor that only fed a Shape is dead (so is the last replan)
    builder.nodes = live_nodes(builder.nodes, [e["name"] for e in spec["outputs"]])
    read = {i for node in builder.nodes for i in node.input}
    missing = [e["name"] for e in spec["inputs"] if e["name"] not in read]
    unexpected = sorted(read & set(inputs) - {e["name"] for e in spec["inputs"]})
    if missing or unexpected:
        raise ValueError(f"the fused graph's inputs do not match its spec: unread {missing}, undeclared {unexpected}")

    def value_info(entry):
        dtype = {"float32": TensorProto.FLOAT, "bool": TensorProto.BOOL, "int64": TensorProto.INT64}[entry["dtype"]]
        return helper.make_tensor_value_info(entry["name"], dtype, entry["shape"])

    graph = helper.make_graph(
        builder.nodes,
        "vrd_fused_dream",
        [value_info(e) for e in spec["inputs"]],
        [value_info(e) for e in spec["outputs"]],
        # only what the remaining nodes read (the plan's slices go with the plan in ``ego_plan=False``)
        initializer=[t for t in list(step.graph.initializer) + builder.initializers if t.name in read],
    )
    model = helper.make_model(graph, opset_imports=step.opset_import, producer_name="vrd_lightning.fused_graph")
    model.ir_version = step.ir_version
    onnx.checker.check_model(model)
    onnx.save(model, str(out_path))
