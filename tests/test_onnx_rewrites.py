"""Exact ONNX rewrites (:mod:`vrd_lightning.onnx_rewrites`): the masked max-pool as a product, only where exact."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from onnx import TensorProto, helper

from vrd_lightning.model.layers import NEG_LARGE, masked_max
from vrd_lightning.onnx_rewrites import fold_constants, masked_max_as_product


class _Pool(torch.nn.Module):
    """masked_max of ``relu(x)`` (provably >= 0), or of ``x`` itself (any sign) with ``relu=False``."""

    def __init__(self, relu: bool):
        super().__init__()
        self.relu = relu

    def forward(self, x, mask):
        return masked_max(torch.relu(x) if self.relu else x, mask, dim=-2)


def _export(module, path):
    x, mask = torch.randn(2, 3, 5, 4), torch.ones(2, 3, 5, dtype=torch.bool)
    torch.onnx.export(module, (x, mask), str(path), input_names=["x", "mask"], output_names=["pooled"],
                      dynamic_axes={"x": {0: "b", 1: "p", 2: "n"}, "mask": {0: "b", 1: "p", 2: "n"}}, opset_version=17,
                      dynamo=False)
    return onnx.load(str(path))


def _run(model, feeds):
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return session.run(None, feeds)[0]


def test_masked_max_of_relu_becomes_a_product_with_the_same_values(tmp_path):
    model = _export(_Pool(relu=True), tmp_path / "pool.onnx")
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3, 4, 6, 4)).astype(np.float32)
    mask = rng.random((3, 4, 6)) > 0.4
    mask[0, 1] = False  # a polyline with no valid point pools to 0
    mask[2, :, 0] = True
    before = _run(model, {"x": x, "mask": mask})
    assert masked_max_as_product(model, NEG_LARGE) == 1
    onnx.checker.check_model(model)
    ops = [n.op_type for n in model.graph.node]
    assert "Mul" in ops and "ConstantOfShape" not in ops[: ops.index("ReduceMax")]  # no filled tensor any more
    after = _run(model, {"x": x, "mask": mask})
    np.testing.assert_array_equal(after, before)
    expected = masked_max(torch.relu(torch.from_numpy(x)), torch.from_numpy(mask), dim=-2).numpy()
    np.testing.assert_array_equal(after, expected)
    assert (after[0, 1] == 0).all()


def test_masked_max_of_a_signed_tensor_is_left_alone(tmp_path):
    # With negative entries, masked zeros could exceed the true maximum: the rewrite would not be exact.
    model = _export(_Pool(relu=False), tmp_path / "pool.onnx")
    assert masked_max_as_product(model, NEG_LARGE) == 0
    assert "Where" in [n.op_type for n in model.graph.node]


@pytest.mark.parametrize("fill", [NEG_LARGE / 2, 0.0])
def test_other_fills_are_left_alone(fill):
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["n", 4])
    mask = helper.make_tensor_value_info("mask", TensorProto.BOOL, ["n", 1])
    out = helper.make_tensor_value_info("out", TensorProto.FLOAT, None)
    nodes = [
        helper.make_node("Relu", ["x"], ["r"]),
        helper.make_node("Shape", ["r"], ["s"]),
        helper.make_node("ConstantOfShape", ["s"], ["f"], value=helper.make_tensor("v", TensorProto.FLOAT, [1], [fill])),
        helper.make_node("Where", ["mask", "r", "f"], ["w"]),
        helper.make_node("ReduceMax", ["w"], ["out"], axes=[0], keepdims=0),
    ]
    model = helper.make_model(helper.make_graph(nodes, "g", [x, mask], [out]), opset_imports=[helper.make_opsetid("", 17)])
    assert masked_max_as_product(model, NEG_LARGE) == 0


def test_constant_folding_evaluates_products_of_weights_once_with_the_same_values():
    """A product of two initializers feeding a Gemm (what the merged GRU weight is) becomes one initializer; the
    graph's values stay those of the unfolded graph, run by onnxruntime."""
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(6, 5)).astype(np.float32), rng.normal(size=(5, 4)).astype(np.float32)
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["n", 4])
    out = helper.make_tensor_value_info("out", TensorProto.FLOAT, ["n", 6])
    nodes = [
        helper.make_node("MatMul", ["a", "b"], ["ab"]),
        helper.make_node("Transpose", ["ab"], ["ab_t"], perm=[1, 0]),
        helper.make_node("Relu", ["x"], ["r"]),
        helper.make_node("Gemm", ["r", "ab_t"], ["out"]),
    ]
    inits = [onnx.numpy_helper.from_array(a, "a"), onnx.numpy_helper.from_array(b, "b")]
    model = helper.make_model(helper.make_graph(nodes, "g", [x], [out], inits), opset_imports=[helper.make_opsetid("", 17)])
    feeds = {"x": rng.normal(size=(3, 4)).astype(np.float32)}
    before = _run(model, feeds)
    assert fold_constants(model) == 2
    onnx.checker.check_model(model)
    assert [n.op_type for n in model.graph.node] == ["Relu", "Gemm"]
    assert [i.name for i in model.graph.initializer] == ["ab_t"]  # a and b are read by nothing any more
    np.testing.assert_allclose(_run(model, feeds), before, rtol=1e-6)
    np.testing.assert_allclose(_run(model, feeds), np.maximum(feeds["x"], 0) @ (a @ b).T, rtol=1e-5)
    assert fold_constants(model) == 0  # nothing left that reads only constants
