"""The served runtime's full joint forecast (encode + dream to the horizon), as a matrix, in one run.

    python benchmarks/bench_inference.py                     # random-init paper-size models (hidden 128), ~5 min idle
    python benchmarks/bench_inference.py --ckpt 0.1=runs/x/last.ckpt --ckpt 0.5=runs/y/last.ckpt
    python benchmarks/bench_inference.py --core 1            # pin to one core (after onnxruntime loads)
    python benchmarks/bench_inference.py --baseline_ref main # also the graphs main exports, at dt 0.1 (before/after)

The matrix: model step dt {0.1, 0.5} x dream {step loop, fused} x precision {fp32, int8, bf16}, p50 and p99 at
16, 64 and 128 agents, one thread, one world, 128 map polylines; plus torch eager (fp32) as the baseline, the
accuracy deltas of each reduced-precision export against fp32 on its generated validation split (the export's
own report, :mod:`vrd_lightning.precision`), and the session-option levers (graph optimization level, memory arena,
spinning) and the export levers (:data:`DESIGN`: the re-expressed step graph, the fused attention node, hoisting
in the fused graph), each alone against the default, at 64 agents and dt 0.1. Every row also splits its p50 into
encode and dream.
bf16 rows say why they are empty (onnxruntime's CPU provider has no bf16 kernels).

Prints a table and writes ``benchmarks/results/bench_inference.json``.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from pinning import add_core_option, apply_core_option
from results_file import cpu_description, save_results

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

DTS = (0.1, 0.5)
PRECISIONS = ("fp32", "int8", "bf16")
MODES = ("step loop", "fused")
#: The issue's target: 64 agents, 6 s at dt 0.1, paper size, one thread, through the served runtime.
TARGET = {"dt_s": 0.1, "agents": 64, "p50_ms": 25.0}
#: What the matrix's exports and runtimes have on (each is a lever of :func:`measure_levers`, measured alone).
DESIGN = {
    "step_graph": "vrd_lightning.model.inference_step.InferenceStep (dream_step re-expressed in fewer nodes)",
    "fused_attention_node": True,
    "step_merged_gru": True,
    "step_folded_scales": True,
    "replan_first_point_only": True,
    "constants_folded_at_export": True,
    "fused_graph_hoists_loop_invariants": True,
    "fused_graph_hoists_shapes": True,
    "fused_graph_drops_dead_nodes": True,
    "step_lean_context": True,
    "step_lean_replan": True,
    "fused_graph_reads_carried_values_as_made": True,
    "plan_free_dream_graph": True,
    "encoder_masked_max_as_product": True,
    "encoder_split_subgraph_layers": True,
    "encoder_fused_attention": True,
    "int8_one_row_products_fp32": True,
    "session": {"graph_optimization": "all", "memory_arena": True, "allow_spinning": False, "intra_op_threads": 1},
}


def synthetic_scene(num_agents: int, num_polylines: int = 128, seed: int = 0):
    """A straight multi-lane road with ``num_agents`` cars and ``num_polylines`` lane pieces of 20 points."""
    from datamodules.scene import make_scene

    rng = np.random.default_rng(seed)
    steps = 40
    t = (np.arange(steps) - 39) * 0.1
    states = np.zeros((num_agents, steps, 5))
    for a in range(num_agents):
        speed = 8.0 if a == 0 else rng.uniform(2, 14)
        x0 = 0.0 if a == 0 else rng.uniform(-80, 80)
        y0 = 0.0 if a == 0 else 3.5 * rng.integers(-3, 4)
        states[a, :, 0], states[a, :, 1], states[a, :, 3] = x0 + speed * t, y0, speed
    lanes = max(1, num_polylines // 8)
    lines = [np.stack([np.linspace(-140, 140, 8 * 19 + 1), np.full(8 * 19 + 1, 3.5 * (k - lanes // 2))], -1) for k in range(lanes)]
    return make_scene(
        scenario_id=f"bench-{num_agents}", track_ids=[str(i) for i in range(num_agents)], states=states,
        valid=np.ones((num_agents, steps), bool), agent_type=np.zeros(num_agents, np.int64),
        scored_mask=np.ones(num_agents, bool), ego_index=0, present_index=39, num_history_steps=40,
        num_future_steps=0, polylines=lines, polyline_types=[0] * len(lines), has_future=False,
    )


def percentiles(samples_ms: list[float]) -> dict:
    a = np.asarray(samples_ms)
    return {"p50_ms": round(float(np.percentile(a, 50)), 2), "p99_ms": round(float(np.percentile(a, 99)), 2), "n": len(a)}


def interleaved(fns: dict, repeats: int, warmup: int) -> dict:
    """Time every function ``repeats`` times, round-robin, so that drifts in machine load hit all alike.

    A function that returns a :class:`serve.runtime.Forecast` also gets the p50 of its encode and dream parts.
    """
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    samples = {name: [] for name in fns}
    parts = {name: {} for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            out = fn()
            samples[name].append((time.perf_counter() - t0) * 1e3)
            for part, ms in getattr(out, "timing_ms", {}).items():
                parts[name].setdefault(part, []).append(ms)
    return {
        name: {**percentiles(s), **{f"{part}_p50_ms": round(float(np.median(v)), 2) for part, v in parts[name].items()}}
        for name, s in samples.items()
    }


def export_at_ref(ref: str, out: Path, dt: float, precision: str) -> Path:
    """``paper_model(dt)`` exported at ``precision`` by the code at git ref ``ref`` (its own ``paper_model`` and
    ``export_model``, in a subprocess), into ``out``; the accuracy gate is not enforced (a before/after timing)."""
    import subprocess

    from bench_train import export_ref

    code = out.parent / f"code-{out.name}"
    export_ref(ref, code)
    script = (
        "import sys; sys.path.insert(0, 'benchmarks');"
        "from bench_inference import paper_model;"
        "from datamodules.av2_datamodule import Av2DataModule;"
        "import inspect;"
        "from vrd_lightning.export import export_model, input_contract;"
        f"m = paper_model({dt!r}); dm = Av2DataModule('unused');"
        # Refs before the gate validated on the checkpoint's own data take no datamodule.
        "kw = {'datamodule': dm} if 'datamodule' in inspect.signature(export_model).parameters else {};"
        f"export_model(m, {str(out)!r}, input_contract(dm, m.config), precision={precision!r},"
        " validation_scenarios=2, enforce=False, **kw)"
    )
    env = {**os.environ, "PYTHONPATH": str(code)}
    done = subprocess.run([sys.executable, "-c", script], cwd=code, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"export at {ref} failed:\n{done.stderr[-4000:]}")
    return out


def paper_model(dt: float):
    """Random-init VRD at the paper's size (the defaults: hidden 128 is configs/av2.yaml's) with model step ``dt``."""
    import torch

    from vrd_lightning.model.world_model import VRDConfig, VRDModel

    torch.manual_seed(0)
    return VRDModel(VRDConfig(hidden_dim=128, model_dt_s=dt)).eval()


def random_model_artifacts(prefix: str) -> str:
    """A new temporary folder (its name starting ``prefix``) of `vrd export` artifacts of a random-init VRD of the
    default size (seed 0), for a benchmark given no ``--artifacts``."""
    import torch

    from datamodules.av2_datamodule import Av2DataModule
    from vrd_lightning.export import export_model, input_contract
    from vrd_lightning.model.world_model import VRDModel

    torch.manual_seed(0)
    artifacts = tempfile.mkdtemp(prefix=prefix)
    model = VRDModel().eval()
    # A random model has no training data: the AV2 DataModule's default settings stand in for them.
    export_model(model, artifacts, input_contract(Av2DataModule("unused"), model.config))
    return artifacts


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", action="append", default=[], metavar="DT=PATH",
                        help="a checkpoint for model step DT (default: random-init paper-size VRD)")
    parser.add_argument("--dts", type=float, nargs="+", default=list(DTS))
    parser.add_argument("--agents", type=int, nargs="+", default=[16, 64, 128])
    parser.add_argument("--precisions", nargs="+", default=list(PRECISIONS), choices=PRECISIONS)
    parser.add_argument("--polylines", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--validation_scenarios", type=int, default=24, help="generated scenarios for accuracy deltas")
    parser.add_argument("--no_torch", action="store_true", help="skip the torch eager baseline")
    parser.add_argument("--no_levers", action="store_true", help="skip the session-option levers")
    parser.add_argument("--baseline_ref", default=None,
                        help="also export the models with the code at this git ref and time its graphs at the "
                             "target's dt in the same run, interleaved (before/after)")
    add_core_option(parser)
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "bench_inference.json"))
    opts = parser.parse_args(argv)
    apply_core_option(opts)

    import onnxruntime as ort
    import torch

    from datamodules.av2_datamodule import Av2DataModule
    from datamodules.scene import pad_scenes
    from serve.runtime import Runtime, encoder_inputs
    from vrd_lightning.checkpoint_config import load_datamodule
    from vrd_lightning.export import export_model, input_contract, load_model
    from vrd_lightning.precision import Precision, PrecisionRejected, check_supported

    torch.set_num_threads(1)
    checkpoints = dict(item.split("=", 1) for item in opts.ckpt)
    started = time.perf_counter()
    work = Path(tempfile.mkdtemp(prefix="vrd-bench-"))
    scenes = {a: encoder_inputs(pad_scenes([synthetic_scene(a, opts.polylines)])) for a in opts.agents}
    matrix, accuracy, models, levers = [], {}, {}, []
    for dt in opts.dts:
        ckpt = checkpoints.get(f"{dt:g}") or checkpoints.get(str(dt))
        model = load_model(ckpt) if ckpt else paper_model(dt)
        # A random model has no training data: the AV2 DataModule's default settings stand in for them.
        datamodule = load_datamodule(ckpt) if ckpt else Av2DataModule("unused")
        contract = input_contract(datamodule, model.config)
        models[f"{dt:g}"] = {"checkpoint": ckpt or "random init", "config": model.config.to_dict(),
                             "parameters": sum(p.numel() for p in model.parameters())}
        runtimes = {}
        for precision in opts.precisions:
            try:
                check_supported(Precision(precision))
            except PrecisionRejected as error:
                accuracy[f"{dt:g}/{precision}"] = {"offered": False, "unsupported": str(error)}
                print(f"dt={dt:g} {precision}: {error}", flush=True)
                continue
            folder = work / f"dt{dt:g}-{precision}"
            t0 = time.perf_counter()
            manifest = export_model(model, folder, contract, precision=precision,
                                    validation_scenarios=opts.validation_scenarios, enforce=False,
                                    datamodule=datamodule)
            export_s = time.perf_counter() - t0
            if precision != "fp32":
                report = manifest["precision"]
                accuracy[f"{dt:g}/{precision}"] = {k: report[k] for k in ("num_scenarios", "fp32", "reduced",
                                                                            "relative_delta", "offered")}
                print(f"dt={dt:g} {precision}: offered={report['offered']} relative deltas "
                      + " ".join(f"{k} {100 * v:+.2f}%" for k, v in report["relative_delta"].items()), flush=True)
            for mode in MODES:
                t0 = time.perf_counter()
                runtimes[(precision, mode)] = Runtime(folder, intra_op_threads=1, fused=mode == "fused")
                print(f"dt={dt:g} {precision} {mode}: export {export_s:.1f} s, session load "
                      f"{time.perf_counter() - t0:.1f} s", flush=True)
            if opts.baseline_ref and dt == TARGET["dt_s"] and not ckpt:
                before = export_at_ref(opts.baseline_ref, work / f"ref-dt{dt:g}-{precision}", dt, precision)
                runtimes[(f"{precision} at {opts.baseline_ref}", "fused")] = Runtime(before, intra_op_threads=1,
                                                                                     fused=True)
        for agents, feeds in scenes.items():
            fns = {key: (lambda r=r, f=feeds: r.forecast(f, 1)) for key, r in runtimes.items()}
            if not opts.no_torch:
                tfeeds = {k: torch.from_numpy(v) for k, v in feeds.items()}

                def run_torch(tfeeds=tfeeds):
                    with torch.inference_mode():
                        model.forecast(tfeeds, 1)

                fns[("torch eager fp32", "step loop")] = run_torch
            timed = interleaved(fns, opts.repeats, opts.warmup)
            for (precision, mode), stats in timed.items():
                row = {"dt_s": dt, "agents": agents, "mode": mode, "precision": precision, **stats}
                matrix.append(row)
                split = f" (encode {stats['encode_p50_ms']:.1f}, dream {stats['dream_p50_ms']:.1f})" if "encode_p50_ms" in stats else ""
                print(f"dt={dt:g} agents={agents:4d} {mode:9s} {precision:16s} p50 {stats['p50_ms']:8.2f} "
                      f"p99 {stats['p99_ms']:8.2f} ms{split}", flush=True)
        if dt == TARGET["dt_s"] and not opts.no_levers and ("fp32", "fused") in runtimes:
            lever_feeds = scenes.get(TARGET["agents"]) or scenes[max(scenes)]
            levers = measure_levers(work / "dt0.1-fp32", model, lever_feeds, opts, Runtime)
            if ("int8", "fused") in runtimes:
                levers += measure_int8_levers(work / "dt0.1-int8", model, lever_feeds, opts, Runtime)
        runtimes.clear()

    target_rows = [r for r in matrix if r["dt_s"] == TARGET["dt_s"] and r["agents"] == TARGET["agents"]
                   and r["precision"] in PRECISIONS]
    best = min(target_rows, key=lambda r: r["p50_ms"]) if target_rows else None
    summary = {
        "benchmark": "one full joint forecast through serve.runtime.Runtime (encode + dream to the 6 s horizon), "
                     "one scene, one world, one thread",
        "models": models,
        "polylines": opts.polylines,
        "repeats": opts.repeats,
        "matrix": matrix,
        "accuracy": accuracy,
        "design": DESIGN,
        "levers": levers,
        "target": {**TARGET, "best": best, "met": bool(best and best["p50_ms"] <= TARGET["p50_ms"])},
        "versions": {"torch": torch.__version__, "onnxruntime": ort.__version__, "python": platform.python_version()},
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "affinity": sorted(os.sched_getaffinity(0)),
                    "load_avg_1min_at_end": os.getloadavg()[0]},
        "seconds": round(time.perf_counter() - started, 1),
    }
    out = save_results(summary, opts.out)
    print(markdown(summary))
    print(f"best at the target ({TARGET}): {best}; CPU {cpu_description()}; load average {os.getloadavg()[0]:.1f}; "
          f"{summary['seconds']} s; written to {out}")
    return summary


def markdown(summary: dict) -> str:
    """The matrix, the accuracy deltas and the levers as README tables (``python -c`` can render a saved JSON)."""
    agents = sorted({r["agents"] for r in summary["matrix"]})
    lines = ["| dt | dream | precision | " + " | ".join(f"{a} agents p50 / p99 ms" for a in agents) + " |",
             "|---|---|---|" + "---|" * len(agents)]
    keys = sorted({(r["dt_s"], r["mode"], r["precision"]) for r in summary["matrix"]},
                  key=lambda k: (k[0], k[2].startswith("torch"), k[2], k[1] != "step loop"))
    for dt, mode, precision in keys:
        cells = []
        for a in agents:
            row = next((r for r in summary["matrix"] if (r["dt_s"], r["mode"], r["precision"], r["agents"]) == (dt, mode, precision, a)), None)
            cells.append(f"{row['p50_ms']:.1f} / {row['p99_ms']:.1f}" if row else "")
        lines.append(f"| {dt:g} | {mode} | {precision} | " + " | ".join(cells) + " |")
    for key, report in summary["accuracy"].items():
        dt, precision = key.split("/")
        if "unsupported" in report:
            lines.append(f"| {dt} | both | {precision} | " + " | ".join(["not offered: no CPU kernels"] * len(agents)) + " |")
    lines += ["", "| dt / precision | offered | " + " | ".join(
        next((list(r["relative_delta"]) for r in summary["accuracy"].values() if "relative_delta" in r), [])) + " |"]
    width = len(lines[-1].split("|")) - 4
    lines.append("|---|---|" + "---|" * width)
    for key, report in summary["accuracy"].items():
        if "relative_delta" in report:
            lines.append(f"| {key} | {'yes' if report['offered'] else 'no'} | "
                         + " | ".join(f"{100 * v:+.2f} %" for v in report["relative_delta"].values()) + " |")
    if summary["levers"]:
        lines += ["", "| lever (64 agents, dt 0.1, fused, fp32 unless it says int8) | p50 ms | p99 ms | encode / dream p50 ms | dream nodes "
                  "| session load s |", "|---|---|---|---|---|---|"]
        lines += [f"| {r['lever']} | {r['p50_ms']:.1f} | {r['p99_ms']:.1f} | {r['encode_p50_ms']:.1f} / "
                  f"{r['dream_p50_ms']:.1f} | {r['dream_graph_nodes']} | {r['session_load_s']:.1f} |"
                  for r in summary["levers"]]
    return "\n".join(lines)


def _variant(fp32_dir: Path, name: str, model, step=None, **fused_options) -> Path:
    """A copy of the fp32 export whose fused dream is rebuilt from the step graph ``step`` traces (default: the
    export's own) with :func:`build_fused_dream`'s ``fused_options``."""
    import json
    import shutil

    import torch

    from vrd_lightning.export import _export_one, example_inputs, io_spec
    from vrd_lightning.fused_graph import build_fused_dream

    folder = fp32_dir.parent / f"lever-{name}"
    shutil.copytree(fp32_dir, folder)
    num_history_steps = json.loads((fp32_dir / "manifest.json").read_text())["observation_steps"]
    spec = io_spec(model.config, num_history_steps)
    if step is not None:
        _, step_inputs = example_inputs(model.config, num_history_steps)
        with torch.no_grad():
            _export_one(step, step_inputs, spec["rssm_step"], folder / "rssm_step.onnx")
    for graph, ego_plan in (("dream", True), ("dream_no_plan", False)):
        build_fused_dream(folder / "rssm_step.onnx", folder / f"{graph}.onnx", model.schedule, spec[graph],
                          ego_plan=ego_plan, **fused_options)
    return folder


def _encoder_variant(fp32_dir: Path, model, name: str, rewrite: bool = True, split: bool = True,
                     fused_attention: bool = True) -> Path:
    """A copy of the fp32 export with the encoder traced with one lever off: without
    :func:`vrd_lightning.export.rewrite_encoder` (``rewrite``), with the polyline subgraphs' padded form instead of
    the split one (``split``), or the global graph's attention as the blocks' own ops (``fused_attention``)."""
    import json
    import shutil

    import torch

    from vrd_lightning.export import _export_one, encoder_graph, example_inputs, io_spec, rewrite_encoder
    from vrd_lightning.model.layers import PolylineSubgraph
    from vrd_lightning.model.vectornet import VectorNetEncoder

    folder = fp32_dir.parent / f"lever-encoder-{name}"
    shutil.copytree(fp32_dir, folder)
    num_history_steps = json.loads((fp32_dir / "manifest.json").read_text())["observation_steps"]
    encoder_inputs, _ = example_inputs(model.config, num_history_steps)
    PolylineSubgraph.export_split, VectorNetEncoder.export_fused_attention = split, fused_attention
    try:
        with torch.no_grad():
            _export_one(encoder_graph(model), encoder_inputs, io_spec(model.config, num_history_steps)["encoder"],
                        folder / "encoder.onnx")
    finally:
        PolylineSubgraph.export_split, VectorNetEncoder.export_fused_attention = True, True
    if rewrite:
        rewrite_encoder(folder / "encoder.onnx")
    return folder


def runtime_graph(runtime) -> str:
    """The fused graph ``runtime`` dreams a plan-free request with."""
    return "dream_no_plan" if "dream_no_plan" in runtime.sessions else "dream"


def measure_levers(fp32_dir: Path, model, feeds: dict, opts, Runtime) -> list[dict]:
    """Each lever alone: the default runtime (fused, fp32, :data:`DESIGN`) and, per lever, the same with that one
    lever off (an export lever: the fused graph rebuilt without it) or a session option changed.

    The levers off: the step graph traced from ``dream_step`` itself (no :class:`InferenceStep`), the attention as
    plain ops (no fused ``Attention`` node), the GRU cell as torch exports it (no merged Gemm), the feature scales
    as divisions (no folding), the context's and the replan's rotations as ops (no lean context, no lean replan),
    the fused graph reshaping and slicing the carried values back each step, no shape hoisting, no hoisting at
    all, the dream with the plan's arithmetic (``dream.onnx``) for a request without a plan, the encoder without
    its max-pool rewrite, without its split subgraph layers, or without its fused attention nodes; session options.
    """
    from vrd_lightning.export import reference_step_graph, step_graph

    variants = {
        "default (all levers on: see design)": (fp32_dir, {}),
        "step traced from dream_step (no InferenceStep)":
            (_variant(fp32_dir, "dream-step", model, reference_step_graph(model)), {}),
        "InferenceStep without the fused Attention node":
            (_variant(fp32_dir, "no-attention-node", model, step_graph(model, fused_attention=False)), {}),
        "InferenceStep without the merged GRU Gemm":
            (_variant(fp32_dir, "no-merged-gru", model, step_graph(model, merge_gru=False)), {}),
        "InferenceStep without folded scales":
            (_variant(fp32_dir, "no-fold", model, step_graph(model, fold=False)), {}),
        "InferenceStep without the lean context (rotated features)":
            (_variant(fp32_dir, "no-lean-context", model, step_graph(model, lean_context=False)), {}),
        "InferenceStep without the lean replan (rotations as ops)":
            (_variant(fp32_dir, "no-lean-replan", model, step_graph(model, lean_replan=False)), {}),
        "fused graph reshaping and slicing carried values back (no carried-form reads)":
            (_variant(fp32_dir, "no-carried-form", model, skip_reshapes=False, slice_concats=False,
                      positions_from_states=False), {}),
        "fused graph without shape hoisting": (_variant(fp32_dir, "no-shape-hoist", model, hoist_shapes=False), {}),
        "fused graph without any hoisting": (_variant(fp32_dir, "no-hoist", model, hoist=False), {}),
        "no plan-free dream (dream.onnx, plan off)": (fp32_dir, {"plan_free": False}),
        "encoder without the max-pool rewrite (masked max-pools as Where)":
            (_encoder_variant(fp32_dir, model, "no-rewrite", rewrite=False), {}),
        "encoder without split subgraph layers (concatenate and repeat)":
            (_encoder_variant(fp32_dir, model, "no-split", split=False), {}),
        "encoder without fused attention nodes": (_encoder_variant(fp32_dir, model, "no-attention-node",
                                                                  fused_attention=False), {}),
        "graph_optimization=basic": (fp32_dir, {"graph_optimization": "basic"}),
        "graph_optimization=disable": (fp32_dir, {"graph_optimization": "disable"}),
        "memory_arena=off": (fp32_dir, {"memory_arena": False}),
        "allow_spinning=on": (fp32_dir, {"allow_spinning": True}),
        # Meaningless when pinned to one core (two threads on it); unpinned on an idle machine it shows the second core.
        "intra_op_threads=2": (fp32_dir, {"intra_op_threads": 2}),
    }
    return time_variants(variants, feeds, opts, Runtime)


def time_variants(variants: dict, feeds: dict, opts, Runtime) -> list[dict]:
    """``{name: (artifacts folder, Runtime options)}``: session load time, nodes of the fused graph a plan-free
    forecast runs, and interleaved p50/p99 (with encode and dream) of one forecast, per variant."""
    import onnx

    fns, loads, nodes = {}, {}, {}
    for name, (folder, kwargs) in variants.items():
        t0 = time.perf_counter()
        runtime = Runtime(folder, **{"intra_op_threads": 1, "fused": True, "verify": False, **kwargs})
        loads[name] = round(time.perf_counter() - t0, 2)
        nodes[name] = len(onnx.load(str(folder / f"{runtime_graph(runtime)}.onnx")).graph.node)
        fns[name] = lambda r=runtime: r.forecast(feeds, 1)
    timed = interleaved(fns, opts.repeats, opts.warmup)
    rows = []
    for name, stats in timed.items():
        rows.append({"lever": name, "session_load_s": loads[name], "dream_graph_nodes": nodes[name], **stats})
        print(f"lever {name:50s} p50 {stats['p50_ms']:7.2f} p99 {stats['p99_ms']:7.2f} ms (encode "
              f"{stats['encode_p50_ms']:.1f}, dream {stats['dream_p50_ms']:.1f})  load {loads[name]:.1f} s  "
              f"{nodes[name]} nodes", flush=True)
    return rows


def _static_int8_variant(int8_dir: Path, fp32_dir: Path, model, feeds: dict, Runtime) -> Path:
    """A copy of the int8 export whose step graph (and so its fused dreams) is statically quantized instead:
    onnxruntime's ``quantize_static`` in QDQ form, every MatMul and Gemm with int8 weights and uint8 activations
    whose ranges are calibrated (min-max) on the fp32 step graph's inputs over a whole dream of ``feeds`` and of
    two more synthetic scenes. The encoder stays the dynamic int8 one, so that only the dream's arithmetic changes.

    Not offered by ``vrd export``: it is a lever measured here (QOperator form, which would fuse each product with its
    quantization, fails in onnxruntime 1.32's quantizer on Gemm nodes).
    """
    import logging
    import shutil

    from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static

    from datamodules.scene import pad_scenes
    from serve.runtime import encoder_inputs
    from vrd_lightning.export import build_fused_dreams, io_spec

    folder = int8_dir.parent / "lever-int8-static"
    shutil.copytree(int8_dir, folder)
    step_feeds = []
    runtime = Runtime(fp32_dir, intra_op_threads=1, fused=False, verify=False)
    step_session = runtime.sessions["rssm_step"]

    class Recorder:  # the fp32 step session, keeping each step's inputs for calibration
        def run(self, names, step_inputs):
            step_feeds.append({name: value.copy() for name, value in step_inputs.items()})
            return step_session.run(names, step_inputs)

    runtime.sessions["rssm_step"] = Recorder()
    for scene in (feeds, *(encoder_inputs(pad_scenes([synthetic_scene(agents, 128, seed)]))
                           for agents, seed in ((16, 1), (128, 2)))):
        runtime.forecast(scene, 1)

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.remaining = iter(step_feeds)

        def get_next(self):
            return next(self.remaining, None)

    root = logging.getLogger()  # quantize_static logs a pre-processing hint on the root logger
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        quantize_static(str(fp32_dir / "rssm_step.onnx"), str(folder / "rssm_step.onnx"), Reader(),
                        quant_format=QuantFormat.QDQ, op_types_to_quantize=["MatMul", "Gemm"],
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        calibrate_method=CalibrationMethod.MinMax,
                        # int32 biases need a valid input scale, which the attention's projection input lacks
                        extra_options={"QuantizeBias": False})
    finally:
        root.setLevel(level)
    build_fused_dreams(folder, model.schedule, io_spec(model.config, 40))
    return folder


def measure_int8_levers(int8_dir: Path, model, feeds: dict, opts, Runtime) -> list[dict]:
    """The int8 export against the same with the other weight granularity (per tensor against per channel), with
    statically quantized activations in the step (:func:`_static_int8_variant`), and with the merged GRU or the
    split encoder layers off."""
    import json
    import shutil

    from vrd_lightning.export import build_fused_dreams, io_spec
    from vrd_lightning.precision import Precision, convert_graph

    weights = json.loads((int8_dir / "manifest.json").read_text())["precision"].get("weights", "per_tensor")
    other = "per_channel" if weights == "per_tensor" else "per_tensor"
    variant = int8_dir.parent / f"lever-int8-{other}"
    variant.mkdir()
    fp32_dir = int8_dir.parent / "dt0.1-fp32"
    shutil.copy(int8_dir / "manifest.json", variant / "manifest.json")
    for graph in ("encoder", "rssm_step"):
        convert_graph(fp32_dir / f"{graph}.onnx", variant / f"{graph}.onnx", Precision.INT8,
                      per_channel=other == "per_channel")
    build_fused_dreams(variant, model.schedule, io_spec(model.config, 40))
    variants = {f"int8 default (dynamic, {weights} weights)": (int8_dir, {}),
                f"int8 {other} weights (accuracy not measured here)": (variant, {}),
                "int8 static (QDQ step graph, calibrated activations; accuracy not measured here)":
                    (_static_int8_variant(int8_dir, fp32_dir, model, feeds, Runtime), {})}
    # the export levers that target int8 most, each off, converted like the default (measure_levers made the fp32)
    for name, lever in (("without the merged GRU Gemm", "lever-no-merged-gru"),
                        ("encoder without split subgraph layers", "lever-encoder-no-split")):
        source = int8_dir.parent / lever
        if not source.is_dir():
            continue
        folder = int8_dir.parent / f"{lever}-int8"
        folder.mkdir()
        shutil.copy(int8_dir / "manifest.json", folder / "manifest.json")
        for graph in ("encoder", "rssm_step"):
            convert_graph(source / f"{graph}.onnx", folder / f"{graph}.onnx", Precision.INT8,
                          per_channel=weights == "per_channel")
        build_fused_dreams(folder, model.schedule, io_spec(model.config, 40))
        variants[f"int8 {name} (accuracy not measured here)"] = (folder, {})
    return time_variants(variants, feeds, opts, Runtime)


if __name__ == "__main__":
    main()
