"""Training throughput (scenes/s), peak memory and the step-time breakdown of VRD, fp32 and bf16, demo and paper sizes.

    python benchmarks/bench_train.py                                  # CPU; generates 64 AV2-format scenarios
    python benchmarks/bench_train.py --device cuda --steps 20         # one GPU; adds peak GPU memory
    python benchmarks/bench_train.py --baseline_ref main              # also runs the code at REF, interleaved
    python benchmarks/bench_train.py --data_root /path/to/av2 --settings paper --precisions bf16

Settings: ``demo`` is the demo's model and data sizes (``configs/demo_fit.yaml``, which ``configs/demo.yaml`` trains
with: dt 0.5 s, 32 agents a training scene);
``paper`` is what ``vrd fit --config configs/av2.yaml`` resolves to (hidden_dim 128, global_layers 2, dt 0.1 s,
T = 2, every agent, lane boundaries, 150 m, batch 32). Each (code, setting, precision, phase) runs in its own subprocess, so the peak
memory is that run's alone: ``warmup`` steps, then ``steps`` timed optimizer steps of one phase (AdamW, gradient
clipping at 5), batches from a DataLoader over the preprocessed cache with ``loader_workers`` workers (default:
:func:`datamodules.base.default_loader_workers`, as training uses) and pinned memory on CUDA. The parent builds the
cache first, so preprocessing counts in neither time nor memory. ``bf16`` runs the step under
``torch.autocast(dtype=bfloat16)``, which is what Lightning's ``--trainer.precision bf16-mixed`` does.

Each step is split into ``data`` (waiting for the loader's next batch and the copy to the device), ``forward``
(the phase's losses) and ``backward`` (backward, clipping and the optimizer step); on CUDA the device is synchronised
between them. ``compute_cpu_s`` is the process's CPU time of forward and backward (all its threads): on a shared
machine it moves less with other jobs' load than the wall times do. ``alternate`` is the default schedule's rate (one open-loop step, one dream step): the harmonic mean
of the two phases. From it the script prints the time of one Argoverse 2 epoch (199,908 training scenarios) and of
the paper's 70 epochs on one device. ``--baseline_ref REF`` runs each measurement a second time with the code at
the git ref ``REF`` (``git archive``), right after the current code's, for a before/after on the same machine.

Prints tables and writes ``benchmarks/results/bench_train.json``.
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
from results_file import save_results

REPO = Path(__file__).resolve().parents[1]

#: Argoverse 2 Motion Forecasting's training split, and the paper's epochs.
AV2_TRAIN_SCENARIOS = 199_908
PAPER_EPOCHS = 70
DEMO_FALLBACK = {"hidden_dim": 64, "global_layers": 1, "batch_size": 16, "include_lane_boundaries": False,
                 "map_radius_m": 80.0, "model_dt_s": 0.5}
PAPER = {"hidden_dim": 128, "global_layers": 2, "batch_size": 32, "include_lane_boundaries": True,
         "map_radius_m": 150.0, "model_dt_s": 0.1, "sequence_length": 2, "horizon_s": 6.0}
MODEL_KEYS = ("hidden_dim", "subgraph_layers", "global_layers", "num_heads", "model_dt_s", "horizon_s",
              "sequence_length", "num_candidates", "num_targets", "interaction", "history_stride")
DATA_KEYS = ("batch_size", "include_lane_boundaries", "map_radius_m", "horizon_s", "num_history_steps",
             "max_polyline_points", "max_train_agents")
PHASES = ("open_loop", "dream")


def demo_setting() -> tuple[dict, str]:
    """The demo's sizes from ``configs/demo.yaml`` (model and data init_args), or the fallback."""
    path = REPO / "configs" / "demo.yaml"
    if not path.exists():
        return dict(DEMO_FALLBACK), "fallback (configs/demo.yaml absent)"
    import yaml

    config = yaml.safe_load(path.read_text()) or {}
    if config.get("fit_config"):  # configs/demo.yaml names the CLI config it trains with
        path = REPO / config["fit_config"]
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


def default_workers() -> int:
    from datamodules.base import default_loader_workers

    return default_loader_workers()


# --- the worker: one (code, setting, precision, phase) ---------------------------------------------------------------
def worker(opts) -> None:
    import resource

    import torch
    from torch.utils.data import DataLoader

    from datamodules.base import CachedSceneDataset
    from datamodules.batch import SceneBatch
    from vrd_lightning.module import VRD

    torch.set_num_threads(opts.threads)
    torch.manual_seed(0)
    device = torch.device(opts.device)
    cuda = device.type == "cuda"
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
                        generator=generator, num_workers=opts.loader_workers, pin_memory=cuda,
                        persistent_workers=opts.loader_workers > 0)
    module = VRD(**model_args).to(device)
    module.train()
    optimizer = torch.optim.AdamW(module.parameters(), lr=1e-3, weight_decay=1e-4)
    losses_fn = module.model.open_loop_losses if opts.phase == "open_loop" else module.model.dream_losses
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=opts.precision == "bf16")

    def sync() -> float:
        if cuda:
            torch.cuda.synchronize(device)
        return time.perf_counter()

    def batches():
        while True:
            yield from loader

    stream = batches()
    parts = {"data_s": [], "forward_s": [], "backward_s": []}
    cpu_s = []  # this process's CPU time of forward + backward: less sensitive than wall time to other jobs
    for i in range(opts.warmup + opts.steps):
        if i == opts.warmup and cuda:
            torch.cuda.reset_peak_memory_stats(device)
        t0 = sync()
        batch = next(stream).to(device)
        t1 = sync()
        c1 = time.process_time()
        with autocast:
            losses = losses_fn(batch)
            total = sum(module.loss_weights[name] * value for name, value in losses.items())
        t2 = sync()
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(module.parameters(), 5.0)
        optimizer.step()
        t3 = sync()
        if i >= opts.warmup:
            cpu_s.append(time.process_time() - c1)
            for key, value in zip(parts, (t1 - t0, t2 - t1, t3 - t2)):
                parts[key].append(value)
        if not torch.isfinite(total):
            raise SystemExit(f"non-finite loss at step {i}")
    step_s = [sum(values) for values in zip(*parts.values())]
    elapsed = sum(step_s)
    result = {
        "samples_per_s": batch_size * len(step_s) / elapsed,
        "step_s_mean": elapsed / len(step_s),
        "step_s_min": min(step_s),
        "step_s_max": max(step_s),
        **{key: sum(values) / len(values) for key, values in parts.items()},
        "compute_cpu_s": sum(cpu_s) / len(cpu_s),
        "timed_steps": len(step_s),
        "final_loss": float(total.detach()),
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,  # KiB on Linux
        "parameters": sum(p.numel() for p in module.parameters()),
        "train_scenes": len(dataset),
    }
    if cuda:
        result["peak_gpu_mib"] = torch.cuda.max_memory_allocated(device) / 2**20
        result["gpu"] = torch.cuda.get_device_name(device)
    print(json.dumps(result))


# --- the parent ------------------------------------------------------------------------------------------------------
def generate(out: Path, num_scenarios: int, seed: int) -> None:
    from datamodules.generate.av2_format import generate_av2_dataset

    generate_av2_dataset(out, num_scenarios, seed, num_workers=2, progress=False)


def export_ref(ref: str, out: Path) -> str:
    """The repository's files at git ref ``ref`` under ``out``; returns the commit."""
    commit = subprocess.run(["git", "rev-parse", ref], cwd=REPO, capture_output=True, text=True, check=True).stdout
    out.mkdir(parents=True)
    archive = subprocess.run(["git", "archive", ref], cwd=REPO, capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(out)], input=archive, check=True)
    return commit.strip()


def measure(code_root: Path, opts, data_root: str, cache_dir: str, setting: dict, precision: str, phase: str) -> dict:
    command = [sys.executable, str(Path(__file__).resolve()), "--worker", "--code_root", str(code_root),
               "--data_root", data_root, "--cache_dir", cache_dir, "--setting", json.dumps(setting),
               "--phase", phase, "--precision", precision, "--device", opts.device, "--steps", str(opts.steps),
               "--warmup", str(opts.warmup), "--threads", str(opts.threads),
               "--loader_workers", str(opts.loader_workers)]
    env = {**os.environ, "PYTHONPATH": str(code_root)}
    load_before = os.getloadavg()[0]
    done = subprocess.run(command, capture_output=True, text=True, cwd=code_root, env=env)
    if done.returncode != 0:
        raise SystemExit(f"{phase}/{precision} ({code_root}) failed:\n{done.stderr[-4000:]}")
    measured = json.loads(done.stdout.strip().splitlines()[-1])
    measured["loadavg_1min_before"] = round(load_before, 2)
    return measured


def summarise(phases: dict) -> dict:
    """The alternate schedule's rate, epoch times and breakdown from the two phases' measurements."""
    if not set(PHASES) <= set(phases):
        return {}
    rate = 2 / sum(1 / phases[p]["samples_per_s"] for p in PHASES)
    pair = {"data": sum(phases[p]["data_s"] for p in PHASES),
            "open_loop": phases["open_loop"]["forward_s"] + phases["open_loop"]["backward_s"],
            "dream": phases["dream"]["forward_s"] + phases["dream"]["backward_s"]}
    total = sum(pair.values())
    out = {
        "alternate_samples_per_s": rate,
        "av2_epoch_h": AV2_TRAIN_SCENARIOS / rate / 3600,
        "paper_70_epochs_h": PAPER_EPOCHS * AV2_TRAIN_SCENARIOS / rate / 3600,
        "breakdown_share": {k: v / total for k, v in pair.items()},
        "peak_rss_mib_max": max(phases[p]["peak_rss_mib"] for p in PHASES),
    }
    if all("peak_gpu_mib" in phases[p] for p in PHASES):
        out["peak_gpu_mib_max"] = max(phases[p]["peak_gpu_mib"] for p in PHASES)
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data_root", default=None, help="AV2-format data (default: generate into a temp dir)")
    parser.add_argument("--num_scenarios", type=int, default=64, help="scenarios to generate without --data_root")
    parser.add_argument("--cache_dir", default=None, help="default: a temp dir")
    parser.add_argument("--settings", default="demo,paper")
    parser.add_argument("--precisions", default="fp32,bf16")
    parser.add_argument("--phases", default=",".join(PHASES))
    parser.add_argument("--device", default="cpu", help="cpu or cuda (cuda:N)")
    parser.add_argument("--steps", type=int, default=4, help="timed optimizer steps per measurement")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads of a measurement")
    parser.add_argument("--loader_workers", type=int, default=None, help="default: as training (CPU count)")
    parser.add_argument("--baseline_ref", default=None, help="also measure the code at this git ref (before/after)")
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "bench_train.json"))
    # internal: one measurement
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--code_root", default=str(REPO), help=argparse.SUPPRESS)
    parser.add_argument("--setting", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--phase", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--precision", default="fp32", help=argparse.SUPPRESS)
    opts = parser.parse_args(argv)
    sys.path.insert(0, str(Path(opts.code_root).resolve()))
    if opts.worker:
        worker(opts)
        return
    if opts.loader_workers is None:
        opts.loader_workers = default_workers()

    with tempfile.TemporaryDirectory(prefix="bench_train_") as tmp:
        codes = {"current": REPO}
        baseline_commit = None
        if opts.baseline_ref:
            codes["baseline"] = Path(tmp) / "baseline"
            baseline_commit = export_ref(opts.baseline_ref, codes["baseline"])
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
        results: dict = {}
        for name in opts.settings.split(","):
            setting = all_settings[name]
            _, data_args = split_setting(setting)
            t0 = time.perf_counter()
            datamodule(data_root, cache_dir, data_args, preprocess_workers=opts.threads).dataset("train")
            results[name] = {"setting": setting, "preprocess_s": round(time.perf_counter() - t0, 1)}
            for precision in opts.precisions.split(","):
                entry = results[name][precision] = {}
                for phase in opts.phases.split(","):
                    for code, root in codes.items():  # interleaved: the two codes see the same machine load
                        measured = measure(root, opts, data_root, cache_dir, setting, precision, phase)
                        entry.setdefault(code, {"phases": {}})["phases"][phase] = measured
                        gpu = f", peak GPU {measured['peak_gpu_mib']:.0f} MiB" if "peak_gpu_mib" in measured else ""
                        print(f"{name:>6} {precision:>4} {phase:>9} {code:>8}: {measured['samples_per_s']:8.2f} "
                              f"scenes/s ({measured['step_s_mean']:.3f} s/step of {setting['batch_size']}: data "
                              f"{measured['data_s']:.3f}, forward {measured['forward_s']:.3f}, backward "
                              f"{measured['backward_s']:.3f}; CPU {measured.get('compute_cpu_s', float('nan')):.3f}), peak RSS {measured['peak_rss_mib']:.0f} MiB{gpu}, "
                              f"load {measured['loadavg_1min_before']}", flush=True)
                for code in codes:
                    summary = summarise(entry[code]["phases"])
                    entry[code].update(summary)
                    if summary:
                        share = ", ".join(f"{k} {v:.0%}" for k, v in summary["breakdown_share"].items())
                        print(f"{name:>6} {precision:>4} alternate {code:>8}: {summary['alternate_samples_per_s']:8.2f} "
                              f"scenes/s -> one AV2 epoch ({AV2_TRAIN_SCENARIOS:,} scenarios) "
                              f"{summary['av2_epoch_h']:.2f} h, {PAPER_EPOCHS} epochs {summary['paper_70_epochs_h']:.1f} h "
                              f"on one {opts.device} device; time: {share}", flush=True)

    import torch

    report = {
        "benchmark": "bench_train",
        "device": opts.device,
        "demo_setting_source": demo_source,
        "threads": opts.threads,
        "loader_workers": opts.loader_workers,
        "steps": opts.steps,
        "warmup": opts.warmup,
        "baseline_ref": opts.baseline_ref,
        "baseline_commit": baseline_commit,
        "data_root": opts.data_root or "generated",
        "generated": generated,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "note": "loadavg_1min_before is the 1-min load average when each run began (a shared machine is noisy)",
        "results": results,
    }
    print(f"written to {save_results(report, opts.out)}")


if __name__ == "__main__":
    main()
