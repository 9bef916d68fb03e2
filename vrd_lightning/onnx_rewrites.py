"""Exact rewrites of exported ONNX graphs that onnxruntime runs faster than what the tracer emits.

:func:`masked_max_as_product`: :func:`vrd_lightning.model.layers.masked_max` fills the masked entries with
``NEG_LARGE`` (``Where(mask, x, ConstantOfShape)``) before its max-pool and then writes 0 where every entry was
masked. Where ``x`` is provably non-negative (the polyline subgraphs pool ReLU outputs), ``x * mask`` gives the same
max: a row with a valid entry has a maximum >= 0, which the masked zeros cannot exceed, and an all-masked row becomes
0 either way. onnxruntime's broadcasting ``Mul`` is about twice as fast as its ``Where``, and no filled tensor is
allocated.
"""

from __future__ import annotations

import onnx
from onnx import TensorProto, helper, numpy_helper

#: Ops whose output is non-negative when every data input is (data inputs: the first, or all for Concat).
_KEEPS_SIGN = frozenset({"Identity", "Unsqueeze", "Squeeze", "Reshape", "Expand", "Flatten", "Slice", "Gather",
                         "Transpose", "ReduceMax", "MaxPool"})


def _constant_fill(node: onnx.NodeProto | None) -> float | None:
    """The fill value of a one-value ``ConstantOfShape`` node, else None."""
    if node is None or node.op_type != "ConstantOfShape":
        return None
    for attr in node.attribute:
        if attr.name == "value":
            values = numpy_helper.to_array(attr.t).ravel()
            return float(values[0]) if values.size == 1 else None
    return 0.0  # the operator's default fill


def masked_max_as_product(model: onnx.ModelProto, neg_large: float) -> int:
    """Rewrite every ``Where(mask, x, fill NEG_LARGE) -> ReduceMax -> Where(·, pooled, fill 0)`` with ``x >= 0``
    (provably: a ReLU, or sign-keeping ops and concatenations of ReLUs) into ``Mul(x, Cast(mask)) -> ReduceMax``;
    returns how many it rewrote. The trailing ``Where`` stays (it is then a no-op)."""
    graph = model.graph
    producer = {o: n for n in graph.node for o in n.output}
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for node in graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    known: dict[str, bool] = {}

    def non_negative(name: str, depth: int = 0) -> bool:
        if name in known:
            return known[name]
        node = producer.get(name)
        result = False
        if node is not None and depth < 64:
            if node.op_type == "Relu":
                result = True
            elif node.op_type == "Concat":
                result = all(non_negative(i, depth + 1) for i in node.input)
            elif node.op_type == "Where":
                result = non_negative(node.input[1], depth + 1) and non_negative(node.input[2], depth + 1)
            elif node.op_type == "Mul" and node.name.endswith("/as_product"):
                result = True  # a rewritten pool's x >= 0 times a 0/1 mask
            elif node.op_type in _KEEPS_SIGN:
                result = non_negative(node.input[0], depth + 1)
            elif node.op_type == "ConstantOfShape":
                fill = _constant_fill(node)
                result = fill is not None and fill >= 0
        known[name] = result
        return result

    rewrites = 0
    for node in list(graph.node):
        fill = producer.get(node.input[2]) if node.op_type == "Where" else None
        if _constant_fill(fill) != neg_large:
            continue
        shape = producer.get(fill.input[0])
        if shape is None or shape.op_type != "Shape" or shape.input[0] != node.input[1]:
            continue  # the fill must be shaped like x (full_like), so the product has the Where's shape
        pools = consumers.get(node.output[0], [])
        if not pools or any(p.op_type != "ReduceMax" for p in pools):
            continue
        # every reader of the pooled max (but its Shape, for zeros_like) is the Where that writes 0 on empty rows
        readers = [c for p in pools for c in consumers.get(p.output[0], []) if c.op_type != "Shape"]
        guarded = bool(readers) and all(
            c.op_type == "Where" and c.input[1] in {p.output[0] for p in pools} and c.input[2] != c.input[1]
            and _constant_fill(producer.get(c.input[2])) == 0.0
            for c in readers
        )
        if not guarded or not non_negative(node.input[1]):
            continue
        mask = node.output[0] + "/mask_as_float"
        position = list(graph.node).index(node)
        cast = helper.make_node("Cast", [node.input[0]], [mask], name=mask, to=TensorProto.FLOAT)
        product = helper.make_node("Mul", [node.input[1], mask], [node.output[0]], name=node.name + "/as_product")
        graph.node.remove(node)
        graph.node.insert(position, product)
        graph.node.insert(position, cast)
        producer[node.output[0]], producer[mask] = product, cast
        known.clear()
        rewrites += 1
    kept = live_nodes(list(graph.node), [o.name for o in graph.output])
    del graph.node[:]
    graph.node.extend(kept)
    return rewrites


def live_nodes(nodes: list[onnx.NodeProto], outputs: list[str]) -> list[onnx.NodeProto]:
    """``nodes`` (in topological order) less those no graph output depends on: onnxruntime would still run them."""
    needed = set(outputs)
    live = []
    for node in reversed(nodes):
        if any(o in needed for o in node.output):
            live.append(node)
            needed.update(i for i in node.input if i)
    return live[::-1]


def fold_constants(model: onnx.ModelProto) -> int:
    """Evaluate, once, every standard-domain node whose inputs are all initializers (or ``Constant`` nodes), and
    make its outputs initializers; returns how many nodes it folded.

    torch's exporter folds slices and transposes of parameters but not products of them (the step's merged GRU
    weight, :func:`vrd_lightning.model.inference_step.merged_gru_weights`). onnxruntime would fold those at session
    load, but its int8 quantizer only quantizes a ``MatMul`` or ``Gemm`` whose weight is an initializer.
    The values are onnx's reference evaluation (numpy) of the same ops.
    """
    from onnx.reference import ReferenceEvaluator

    graph = model.graph
    constants = {init.name: numpy_helper.to_array(init) for init in graph.initializer}
    kept, folded = [], 0
    for node in graph.node:
        inputs = [i for i in node.input if i]
        foldable = node.domain in ("", "ai.onnx") and (inputs or node.op_type == "Constant") and all(
            i in constants for i in inputs
        )
        if not foldable:
            kept.append(node)
            continue
        single = helper.make_graph(
            [node], "fold", [helper.make_tensor_value_info(i, TensorProto.UNDEFINED, None) for i in inputs],
            [helper.make_tensor_value_info(o, TensorProto.UNDEFINED, None) for o in node.output],
        )
        single_model = helper.make_model(single, opset_imports=model.opset_import)
        values = ReferenceEvaluator(single_model).run(None, {i: constants[i] for i in inputs})
        for name, value in zip(node.output, values):
            constants[name] = value
            graph.initializer.append(numpy_helper.from_array(value, name))
        folded += 1
    del graph.node[:]
    graph.node.extend(kept)
    read = {i for n in graph.node for i in n.input} | {o.name for o in graph.output}
    unread = [init for init in graph.initializer if init.name not in read]
    for init in unread:
        graph.initializer.remove(init)
    return folded
