"""Where a served forecast's time goes: encode against dream, and onnxruntime's profile of each graph by op type.

    python benchmarks/profile_inference.py --core 1                 # dt 0.1, 64 agents, fp32, ~1 min idle
    python benchmarks/profile_inference.py --core 1 --precision int8 --agents 16 64

Also the floor of the dream's arithmetic: its matrix products alone (:func:`matmul_floor`), fp32 and int8.
For each precision and agent count: the p50 of encode and of the fused dream through :class:`serve.runtime.Runtime`
(profiling off), the nodes each graph runs after onnxruntime's optimizations, and, from a second session with
``enable_profiling``, the kernel time per op type (per call, and per node of the type). The profiler adds a few
microseconds to every node, so its kernel times are larger than the unprofiled p50s; read them as shares.
With ``--dream_step`` the fused dream is also built from the step traced from ``VRDModel.dream_step`` itself (the
design before :class:`vrd_lightning.model.inference_step.InferenceStep`), profiled beside it.

Prints tables and writes ``benchmarks/results/profile_inference.json``.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from pinning import add_core_option, apply_core_option
from results_file import save_results

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def optimized_nodes(path: Path, disabled_optimizers: list[str] | None = None) -> dict[str, int]:
    """Node count per op type of the graph as onnxruntime runs it (after its graph optimizations)."""
    import onnx
    import onnxruntime as ort

    with tempfile.TemporaryDirectory() as tmp:
        options = ort.SessionOptions()
        options.optimized_model_filepath = str(Path(tmp) / "optimized.onnx")
        options.log_severity_level = 3
        ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"],
                             disabled_optimizers=disabled_optimizers or [])
        graph = onnx.load(options.optimized_model_filepath).graph
    return dict(collections.Counter(node.op_type for node in graph.node).most_common())


def products_run(path: Path, disabled_optimizers: list[str]) -> int:
    """The matrix-product nodes onnxruntime runs of the graph at ``path``."""
    ran = optimized_nodes(path, disabled_optimizers)
    return sum(ran.get(op, 0) for op in ("MatMul", "MatMulInteger", "DynamicQuantizeMatMul"))


def profile_graph(path: Path, feeds: dict, calls: int) -> dict:
    """Kernel time per op type (ms per call) from onnxruntime's profiler, over ``calls`` calls after one warm-up."""
    import onnxruntime as ort

    with tempfile.TemporaryDirectory() as tmp:
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        options.log_severity_level = 3
        options.enable_profiling = True
        options.profile_file_prefix = str(Path(tmp) / "profile")
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        session.run(None, feeds)  # warm-up: its events are dropped below
        for _ in range(calls):
            session.run(None, feeds)
        events = json.loads(Path(session.end_profiling()).read_text())
    runs = [e["dur"] for e in events if e.get("name") == "model_run"][1:]  # the first is the warm-up
    kernels = [e for e in events if e.get("cat") == "Node" and e["name"].endswith("_kernel_time")]
    kernels = kernels[len(kernels) // (calls + 1):]  # drop the warm-up call's
    time_us, count = collections.defaultdict(float), collections.Counter()
    for event in kernels:
        time_us[event["args"]["op_name"]] += event["dur"] / calls
        count[event["args"]["op_name"]] += 1
    ops = [
        {"op": op, "ms_per_call": round(us / 1e3, 3), "nodes": count[op] // calls,
         "us_per_node": round(us / (count[op] / calls), 2)}
        for op, us in sorted(time_us.items(), key=lambda item: -item[1])
    ]
    return {"profiled_run_ms": round(float(np.median(runs)) / 1e3, 2),
            "kernel_ms": round(sum(time_us.values()) / 1e3, 2), "ops": ops}


def matmul_floor(model, agents: int, repeats: int) -> dict:
    """The dream's matrix products alone: every per-agent linear layer of the step (and the ego's planner) as one
    ``MatMul`` each, times the model steps, on random activations, in fp32 and dynamically quantized int8."""
    import onnx
    import onnxruntime as ort
    import torch
    from onnx import TensorProto, helper, numpy_helper
    from onnxruntime.quantization import QuantType, quantize_dynamic

    layers = []  # (rows, in, out) of every linear layer one step runs
    for name, module in model.named_modules():
        per_agent = name.split(".")[0] in ("recurrent", "predictor", "kinematic_head") and name != "recurrent.initial"
        if isinstance(module, torch.nn.Linear) and per_agent:
            layers.append((agents, module.in_features, module.out_features))
        elif isinstance(module, torch.nn.Linear) and name.startswith("planner.trajectory"):
            layers.append((1, module.in_features, module.out_features))
    cell = model.recurrent.cell
    layers += [(agents, cell.input_size, 3 * cell.hidden_size), (agents, cell.hidden_size, 3 * cell.hidden_size)]
    rng = np.random.default_rng(0)
    nodes, inputs, weights = [], [], []
    for i, (rows, k, n) in enumerate(layers):
        inputs.append(helper.make_tensor_value_info(f"x{i}", TensorProto.FLOAT, [rows, k]))
        weights.append(numpy_helper.from_array((rng.standard_normal((k, n)) / np.sqrt(k)).astype(np.float32), f"w{i}"))
        nodes += [helper.make_node("MatMul", [f"x{i}", f"w{i}"], [f"y{i}_{s}"]) for s in range(model.config.num_model_steps)]
    outputs = [helper.make_tensor_value_info(n.output[0], TensorProto.FLOAT, None) for n in nodes]
    graph = helper.make_model(helper.make_graph(nodes, "matmuls", inputs, outputs, weights),
                              opset_imports=[helper.make_opsetid("", 17)])
    feeds = {f"x{i}": rng.standard_normal((rows, k)).astype(np.float32) for i, (rows, k, _) in enumerate(layers)}
    macs = model.config.num_model_steps * sum(rows * k * n for rows, k, n in layers)
    out = {"gmac": round(macs / 1e9, 3)}
    with tempfile.TemporaryDirectory() as tmp:
        fp32, int8 = Path(tmp) / "fp32.onnx", Path(tmp) / "int8.onnx"
        onnx.save(graph, str(fp32))
        quantize_dynamic(str(fp32), str(int8), weight_type=QuantType.QInt8)
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.log_severity_level = 3
        for name, path in (("fp32", fp32), ("int8", int8)):
            # Without common subexpression elimination: the copies of a product read the same input, and onnxruntime
            # would run them as one (the int8 floor read 60 times too low with it).
            session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"],
                                           disabled_optimizers=["CommonSubexpressionElimination"])
            # Outputs written into buffers bound once: the products are timed, not copying them out to numpy.
            binding = session.io_binding()
            for key, value in feeds.items():
                binding.bind_cpu_input(key, value)
            # One buffer per layer, which its copies all write: as the dream's arena reuses its buffers, the
            # products write to memory in the cache, not 960 distinct outputs (tens of MB) to RAM.
            layer_buffers = [np.empty((rows, n), np.float32) for rows, _, n in layers]
            buffers = [layer_buffers[i] for i in range(len(layers)) for _ in range(model.config.num_model_steps)]
            for node, buffer in zip(nodes, buffers):
                binding.bind_output(node.output[0], "cpu", 0, np.float32, list(buffer.shape), buffer.ctypes.data)
            session.run_with_iobinding(binding)
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                session.run_with_iobinding(binding)
                times.append((time.perf_counter() - t0) * 1e3)
            out[f"{name}_p50_ms"] = round(float(np.median(times)), 2)
            out[f"{name}_products_run"] = products_run(path, ["CommonSubexpressionElimination"])
    if min(out["fp32_products_run"], out["int8_products_run"]) != len(nodes):
        raise RuntimeError(f"onnxruntime merged the floor's products ({out}); the floor would be too low")
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dt", type=float, default=0.1)
    parser.add_argument("--agents", type=int, nargs="+", default=[64])
    parser.add_argument("--precision", nargs="+", default=["fp32"], choices=["fp32", "int8"])
    parser.add_argument("--polylines", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--calls", type=int, default=5, help="profiled calls per graph")
    parser.add_argument("--dream_step", action="store_true", help="also profile the dream built from dream_step")
    add_core_option(parser)
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "profile_inference.json"))
    opts = parser.parse_args(argv)
    apply_core_option(opts)

    import torch
    from bench_inference import _variant, paper_model, runtime_graph, synthetic_scene

    from datamodules.av2_datamodule import Av2DataModule
    from datamodules.scene import pad_scenes
    from serve.runtime import Runtime, encoder_inputs
    from vrd_lightning.export import export_model, input_contract, reference_step_graph

    torch.set_num_threads(1)
    started = time.perf_counter()
    work = Path(tempfile.mkdtemp(prefix="vrd-profile-"))
    model = paper_model(opts.dt)
    datamodule = Av2DataModule("unused")
    contract = input_contract(datamodule, model.config)
    folders = {}
    for precision in opts.precision:
        folders[precision] = work / precision
        export_model(model, folders[precision], contract, precision=precision, validation_scenarios=2, enforce=False,
                     datamodule=datamodule)
    if opts.dream_step:
        folders["fp32, step from dream_step"] = _variant(folders.get("fp32") or folders[opts.precision[0]],
                                                         "dream-step", model, reference_step_graph(model))
    results = []
    for name, folder in folders.items():
        runtime = Runtime(folder, intra_op_threads=1, fused=True, verify=False)
        dream = runtime_graph(runtime)  # the fused graph a plan-free forecast runs
        graph_nodes = {"encoder": optimized_nodes(folder / "encoder.onnx"), "dream": optimized_nodes(folder / f"{dream}.onnx")}
        for agents in opts.agents:
            feeds = encoder_inputs(pad_scenes([synthetic_scene(agents, opts.polylines)]))
            captured = {}
            session = runtime.sessions[dream]

            class Capture:  # the dream graph's feeds, exactly as the runtime makes them
                def run(self, names, dream_feeds):
                    captured.update(dream_feeds)
                    return session.run(names, dream_feeds)

            runtime.sessions[dream] = Capture()
            runtime.forecast(feeds, 1)
            runtime.sessions[dream] = session
            parts = {"total": [], "encode": [], "dream": []}
            for k in range(opts.repeats + 2):
                t0 = time.perf_counter()
                forecast = runtime.forecast(feeds, 1)
                if k >= 2:
                    parts["total"].append((time.perf_counter() - t0) * 1e3)
                    parts["encode"].append(forecast.timing_ms["encode"])
                    parts["dream"].append(forecast.timing_ms["dream"])
            row = {"graphs": name, "agents": agents,
                   **{f"{part}_p50_ms": round(float(np.median(v)), 2) for part, v in parts.items()},
                   "nodes": {graph: sum(c.values()) for graph, c in graph_nodes.items()},
                   "encoder": profile_graph(folder / "encoder.onnx", {n: feeds[n] for n in feeds}, opts.calls),
                   "dream_graph": dream, "dream": profile_graph(folder / f"{dream}.onnx", captured, opts.calls)}
            results.append(row)
            print(f"\n{name} ({dream}.onnx), {agents} agents: total p50 {row['total_p50_ms']:.1f} ms = encode {row['encode_p50_ms']:.1f}"
                  f" + dream {row['dream_p50_ms']:.1f}; nodes run: encoder {row['nodes']['encoder']}, dream "
                  f"{row['nodes']['dream']}", flush=True)
            for graph in ("encoder", "dream"):
                prof = row[graph]
                print(f"  {graph}: profiled run {prof['profiled_run_ms']:.1f} ms, kernels {prof['kernel_ms']:.1f} ms")
                for op in prof["ops"][:12]:
                    print(f"    {op['op']:26s} {op['ms_per_call']:7.2f} ms  {op['nodes']:6d} nodes  "
                          f"{op['us_per_node']:7.1f} us/node")
    floors = {}
    for agents in opts.agents:
        floors[agents] = matmul_floor(model, agents, opts.repeats)
        print(f"the dream's matrix products alone, {agents} agents: {floors[agents]['gmac']} GMAC, fp32 "
              f"{floors[agents]['fp32_p50_ms']} ms, int8 {floors[agents]['int8_p50_ms']} ms", flush=True)
    summary = {"dt_s": opts.dt, "polylines": opts.polylines, "repeats": opts.repeats, "results": results,
               "matmul_floor": floors,
               "seconds": round(time.perf_counter() - started, 1)}
    out = save_results(summary, opts.out)
    print(f"\n{summary['seconds']} s; written to {out}")
    return summary


if __name__ == "__main__":
    main()
