"""One full joint forecast (encoder + the whole dream): torch eager vs onnxruntime (the serving runtime), same run.

    python benchmarks/bench_inference.py                      # random-init default VRD, 16/64/128 agents, 1 and 2 threads
    python benchmarks/bench_inference.py --ckpt_path CKPT --repeats 200

Prints a table and writes ``benchmarks/results/bench_inference.json``. The scene: a straight multi-lane road with
``agents`` cars and 128 map polylines of 20 points (a typical AV2 scene has 100-300 within 150 m).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def synthetic_scene(num_agents: int, num_polylines: int = 128, seed: int = 0):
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
    lanes = num_polylines // 8
    lines = [np.stack([np.linspace(-140, 140, 8 * 19 + 1), np.full(8 * 19 + 1, 3.5 * (k - lanes // 2))], -1) for k in range(lanes)]
    return make_scene(
        scenario_id=f"bench-{num_agents}", track_ids=[str(i) for i in range(num_agents)], states=states,
        valid=np.ones((num_agents, steps), bool), agent_type=np.zeros(num_agents, np.int64),
        scored_mask=np.ones(num_agents, bool), ego_index=0, present_index=39, num_history_steps=40,
        num_future_steps=0, polylines=lines, polyline_types=[0] * len(lines), has_future=False,
    )


def percentiles(samples_ms: list[float]) -> dict:
    a = np.asarray(samples_ms)
    return {"p50_ms": round(float(np.percentile(a, 50)), 3), "p99_ms": round(float(np.percentile(a, 99)), 3),
            "mean_ms": round(float(a.mean()), 3), "n": len(a)}


def time_it(fn, repeats: int, warmup: int) -> list[float]:
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - t0) * 1e3)
    return samples


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt_path", default=None, help="a VRD checkpoint (default: random-init VRD, default sizes)")
    parser.add_argument("--agents", type=int, nargs="+", default=[16, 64, 128])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--polylines", type=int, default=128)
    parser.add_argument("--num_worlds", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "bench_inference.json"))
    opts = parser.parse_args(argv)

    import onnxruntime as ort
    import torch

    from datamodules.scene import pad_scenes
    from serve.runtime import Runtime, encoder_inputs
    from datamodules.av2_datamodule import Av2DataModule
    from vrd_lightning.export import checkpoint_input_contract, export_model, input_contract, load_model
    from vrd_lightning.model.world_model import VRDModel

    torch.manual_seed(0)
    model = load_model(opts.ckpt_path) if opts.ckpt_path else VRDModel().eval()
    # A random model has no training data: the AV2 DataModule's default settings stand in for them.
    inputs = (
        checkpoint_input_contract(opts.ckpt_path, model.config)
        if opts.ckpt_path
        else input_contract(Av2DataModule("unused"), model.config)
    )
    tmp = tempfile.mkdtemp(prefix="vrd-bench-")
    export_model(model, tmp, inputs)

    results = []
    for threads in opts.threads:
        torch.set_num_threads(threads)
        runtime = Runtime(tmp, intra_op_threads=threads)
        for num_agents in opts.agents:
            scene = synthetic_scene(num_agents, opts.polylines)
            feeds = encoder_inputs(pad_scenes([scene]))
            tfeeds = {k: torch.from_numpy(v) for k, v in feeds.items()}

            def run_torch():
                with torch.inference_mode():
                    model.forecast(tfeeds, opts.num_worlds)

            def run_ort():
                runtime.forecast(feeds, opts.num_worlds)

            with torch.inference_mode():
                expected = model.forecast(tfeeds, opts.num_worlds)[0].numpy()
            error = float(np.abs(runtime.forecast(feeds, opts.num_worlds).trajectories - expected).max())
            # Interleave the two so that machine load drifts hit both alike.
            t_samples, o_samples = [], []
            for _ in range(opts.warmup):
                run_torch(), run_ort()
            for _ in range(opts.repeats):
                t_samples += time_it(run_torch, 1, 0)
                o_samples += time_it(run_ort, 1, 0)
            row = {
                "threads": threads,
                "agents": num_agents,
                "polylines": scene.num_polylines,
                "torch_eager": percentiles(t_samples),
                "onnxruntime": percentiles(o_samples),
                "max_abs_diff_m": error,
            }
            row["speedup_p50"] = round(row["torch_eager"]["p50_ms"] / row["onnxruntime"]["p50_ms"], 2)
            results.append(row)
            print(
                f"threads={threads} agents={num_agents:4d} polylines={scene.num_polylines}  "
                f"torch p50 {row['torch_eager']['p50_ms']:8.2f} p99 {row['torch_eager']['p99_ms']:8.2f} ms | "
                f"ort p50 {row['onnxruntime']['p50_ms']:7.2f} p99 {row['onnxruntime']['p99_ms']:7.2f} ms | "
                f"x{row['speedup_p50']:.2f}  |diff| {error:.1e} m",
                flush=True,
            )
    summary = {
        "benchmark": "one full joint forecast (encode + dream to the model horizon), batch of one scene",
        "model": {"config": model.config.to_dict(), "checkpoint": opts.ckpt_path,
                  "parameters": sum(p.numel() for p in model.parameters())},
        "num_worlds": opts.num_worlds,
        "repeats": opts.repeats,
        "versions": {"torch": torch.__version__, "onnxruntime": ort.__version__, "python": platform.python_version()},
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "load_avg_1min": os.getloadavg()[0]},
        "results": results,
    }
    out = Path(opts.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(summary, indent=2))
    print(f"written to {out}")
    return summary


if __name__ == "__main__":
    main()
