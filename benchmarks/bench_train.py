"""Training throughput (scenes per second) and peak RSS of VRD on the CPU, per phase, at demo and paper sizes.

    python benchmarks/bench_train.py                          # generates 64 AV2-format scenarios in a temp dir
    python benchmarks/bench_train.py --data_root DIR --steps 8 --threads 2

Settings: ``demo`` is ``configs/demo.yaml``'s model and data sizes when that file exists (else hidden_dim 64,
global_layers 1, batch 16, no lane boundaries, 80 m map radius); ``paper`` is hidden_dim 128, global_layers 3,
batch 32, lane boundaries, 150 m. Each (setting, phase) runs in its own subprocess (so ``ru_maxrss`` is that run's
peak alone) with ``torch.set_num_threads(threads)``: ``warmup`` steps, then ``steps`` timed optimizer steps of
the open-loop or the dream phase (AdamW, gradient clipping at 5 as in ``configs/av2.yaml``), batches read from
the preprocessed cache inside the timed loop (num_workers 0, as the demo trains). The cache is built beforehand by
this parent process, so preprocessing counts in neither time nor memory. ``alternate`` is the throughput of the
default schedule (one open-loop step, one dream step): the harmonic mean of the two phases.

Prints a table and writes ``benchmarks/results/bench_train.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

DEMO_FALLBACK = {"hidden_dim": 64, "global_layers": 1, "batch_size": 16, "include_lane_boundaries": False,
                 "map_radius_m": 80.0}
PAPER = {"hidden_dim": 128, "global_layers": 3, "batch_size": 32, "include_lane_boundaries": True,
         "map_radius_m": 150.0}
MODEL_KEYS = ("hidden_dim", "subgraph_layers", "global_layers", "num_heads", "model_dt_s", "horizon_s",
              "sequence_length", "num_candidates", "num_targets", "interaction", "history_stride")
DATA_KEYS = ("batch_size", "include_lane_boundaries", "map_radius_m", "horizon_s", "num_history_steps",
             "max_polyline_points", "max_train_agents")


def demo_setting() -> tuple[dict, str]:
    """The demo's sizes from ``configs/demo.yaml`` (model and data init_args), or the fallback."""
    path = REPO / "configs" / "demo.yaml"
    if not path.exists():
        return dict(DEMO_FALLBACK), "fallback (configs/demo.yaml absent)"
    import yaml

    config = yaml.safe_load(path.read_text()) or {}
    # Either the LightningCLI layout (model: {class_path, init_args}) or the demo's flat one (model: {...}).
    model, data = (config.get(key) or {} for key in ("model", "data"))
    model, data = model.get("init_args", model), data.get("init_args", data)
    setting = dict(DEMO_FALLBACK)
    setting.update({k: v for k, v in model.items() if k in MODEL_KEYS})
    setting.update({f"data_{k}" if k == "horizon_s" else k: v for k, v in data.items() if k in DATA_KEYS})
    return setting, str(path.relative_to(REPO))


def split_setting(setting: dict) -> tuple[dict, dict]:
    model = {k: v for k, v in setting.items() if k in MODEL_KEYS}
    data = {k: v for k, v in setting.items() if k in DATA_KEYS}
    if "data_horizon_s" in setting:
        data["horizon_s"] = setting["data_horizon_s"]
    data.setdefault("horizon_s", model.get("horizon_s", 6.0))
    return model, data


def datamodule(data_root: str, cache_dir: str, data: dict, preprocess_workers: int):
    from datamodules.av2_datamodule import Av2DataModule

    return Av2DataModule(data_root, cache_dir=cache_dir, num_workers=0, preprocess_workers=preprocess_workers,
                         **data)


# --- the worker: one (setting, phase) ------------------------------------------------------------------------------
def worker(opts) -> None:
    import resource

    import torch
    from torch.utils.data import DataLoader

    from datamodules.base import CachedSceneDataset
    from datamodules.batch import SceneBatch
    from vrd_lightning.module import VRD

    torch.set_num_threads(opts.threads)
    torch.manual_seed(0)
    setting = json.loads(opts.setting)
    model_args, data_args = split_setting(setting)
    dm = datamodule(opts.data_root, opts.cache_dir, data_args, preprocess_workers=1)
    # What training sees: the demo caps the agents of a training scene (evaluation sees them all).
    dataset = CachedSceneDataset(dm.dataset("train").files, data_args.get("max_train_agents"))
    batch_size = data_args["batch_size"]
    if len(dataset) < batch_size:
        raise SystemExit(f"{len(dataset)} train scenes < batch {batch_size}: generate more (--num_scenarios)")
    generator = torch.Generator().manual_seed(0)
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=True, drop_last=True, collate_fn=SceneBatch.collate,
                        generator=generator)
    module = VRD(**model_args)
    module.train()
    optimizer = torch.optim.AdamW(module.parameters(), lr=1e-3, weight_decay=1e-4)
    losses_fn = module.model.open_loop_losses if opts.phase == "open_loop" else module.model.dream_losses

    def batches():
        while True:
            yield from loader

    stream = batches()
    step_s = []
    for i in range(opts.warmup + opts.steps):
        t0 = time.perf_counter()
        batch = next(stream)
        losses = losses_fn(batch)
        total = sum(module.loss_weights[name] * value for name, value in losses.items())
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(module.parameters(), 5.0)
        optimizer.step()
        if i >= opts.warmup:
            step_s.append(time.perf_counter() - t0)
        if not torch.isfinite(total):
            raise SystemExit(f"non-finite loss at step {i}")
    elapsed = sum(step_s)
    print(json.dumps({
        "samples_per_s": batch_size * len(step_s) / elapsed,
        "step_s_mean": elapsed / len(step_s),
        "step_s_min": min(step_s),
        "step_s_max": max(step_s),
        "timed_steps": len(step_s),
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,  # KiB on Linux
        "parameters": sum(p.numel() for p in module.parameters()),
        "train_scenes": len(dataset),
    }))


# --- the parent ----------------------------------------------------------------------------------------------------
def generate(out: Path, num_scenarios: int, seed: int) -> None:
    from datamodules.generate.av2_format import generate_av2_dataset

    generate_av2_dataset(out, num_scenarios, seed, num_workers=2, progress=False)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data_root", default=None, help="AV2-format data (default: generate into a temp dir)")
    parser.add_argument("--num_scenarios", type=int, default=64, help="scenarios to generate without --data_root")
    parser.add_argument("--cache_dir", default=None, help="default: a temp dir")
    parser.add_argument("--settings", default="demo,paper")
    parser.add_argument("--phases", default="open_loop,dream")
    parser.add_argument("--steps", type=int, default=6, help="timed optimizer steps per (setting, phase)")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "bench_train.json"))
    # internal: one measurement
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--setting", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--phase", default=None, help=argparse.SUPPRESS)
    opts = parser.parse_args(argv)
    if opts.worker:
        worker(opts)
        return

    with tempfile.TemporaryDirectory(prefix="bench_train_") as tmp:
        data_root = opts.data_root
        generated = None
        if data_root is None:
            data_root = str(Path(tmp) / "av2")
            t0 = time.perf_counter()
            generate(Path(data_root), opts.num_scenarios, seed=0)
            generated = {"num_scenarios": opts.num_scenarios, "seconds": round(time.perf_counter() - t0, 1)}
        cache_dir = opts.cache_dir or str(Path(tmp) / "cache")
        demo, demo_source = demo_setting()
        all_settings = {"demo": demo, "paper": dict(PAPER)}
        results = {}
        for name in opts.settings.split(","):
            setting = all_settings[name]
            _, data_args = split_setting(setting)
            t0 = time.perf_counter()
            dm = datamodule(data_root, cache_dir, data_args, preprocess_workers=opts.threads)
            dm.dataset("train")
            entry = {"setting": setting, "preprocess_s": round(time.perf_counter() - t0, 1), "phases": {}}
            for phase in opts.phases.split(","):
                command = [sys.executable, str(Path(__file__).resolve()), "--worker", "--data_root", data_root,
                           "--cache_dir", cache_dir, "--setting", json.dumps(setting), "--phase", phase,
                           "--steps", str(opts.steps), "--warmup", str(opts.warmup), "--threads", str(opts.threads)]
                load_before = os.getloadavg()[0]
                done = subprocess.run(command, capture_output=True, text=True, cwd=REPO)
                if done.returncode != 0:
                    raise SystemExit(f"{name}/{phase} failed:\n{done.stderr[-4000:]}")
                measured = json.loads(done.stdout.strip().splitlines()[-1])
                measured["loadavg_1min_before"] = round(load_before, 2)
                entry["phases"][phase] = measured
                print(f"{name:>6} {phase:>9}: {measured['samples_per_s']:7.2f} scenes/s "
                      f"({measured['step_s_mean']:.3f} s/step of {setting['batch_size']}), "
                      f"peak RSS {measured['peak_rss_mib']:.0f} MiB", flush=True)
            phases = entry["phases"]
            if {"open_loop", "dream"} <= set(phases):
                rates = [phases[p]["samples_per_s"] for p in ("open_loop", "dream")]
                entry["alternate_samples_per_s"] = 2 / sum(1 / r for r in rates)
                entry["peak_rss_mib_max"] = max(phases[p]["peak_rss_mib"] for p in ("open_loop", "dream"))
                print(f"{name:>6} alternate: {entry['alternate_samples_per_s']:7.2f} scenes/s "
                      f"(harmonic mean of the phases)", flush=True)
            results[name] = entry

    import torch

    report = {
        "benchmark": "bench_train",
        "demo_setting_source": demo_source,
        "threads": opts.threads,
        "steps": opts.steps,
        "warmup": opts.warmup,
        "data_root": opts.data_root or "generated",
        "generated": generated,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "note": "2 cores shared with other jobs: loadavg_1min_before is the 1-min load average when each run began",
        "results": results,
    }
    out = Path(opts.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    print(f"written to {out}")


if __name__ == "__main__":
    main()
