"""``vrd demo``: generate data, train VRD and its open-loop-only control, and compare with constant velocity."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import yaml

TABLE_COLUMNS = ("minADE1_3s", "minFDE1_3s", "actorMR1_3s", "minADE1_6s", "minFDE1_6s", "actorMR1_6s")


def format_table(results: dict[str, dict[str, float]]) -> str:
    """A fixed-width table: one row per model, the paper's K=1 metrics at 3 s and 6 s."""
    columns = [c for c in TABLE_COLUMNS if any(c in r for r in results.values())]
    width = max(len(name) for name in results) + 2
    lines = ["model".ljust(width) + "".join(c.rjust(13) for c in columns)]
    for name, metrics in results.items():
        lines.append(name.ljust(width) + "".join(f"{metrics.get(c, float('nan')):13.3f}" for c in columns))
    return "\n".join(lines)


def train_and_test(name: str, model, datamodule, minutes: float, out_dir: Path, trainer_kwargs: dict):
    import lightning.pytorch as pl
    from lightning.pytorch.callbacks import ModelCheckpoint

    checkpoint = ModelCheckpoint(dirpath=out_dir / "checkpoints", save_last=True, save_top_k=0)
    trainer = pl.Trainer(
        max_time={"minutes": minutes},
        default_root_dir=str(out_dir),
        callbacks=[checkpoint],
        **trainer_kwargs,
    )
    started = time.monotonic()
    # A previous demo run is resumed, not redone: a killed demo picks up from its last checkpoint.
    last = out_dir / "checkpoints" / "last.ckpt"
    trainer.fit(model, datamodule, ckpt_path=str(last) if last.exists() else None, weights_only=True)
    print(f"[demo] {name}: trained {trainer.global_step} steps in {time.monotonic() - started:.0f} s")
    pl.Trainer(logger=False, enable_progress_bar=False).test(model, datamodule)
    return model.test_results, checkpoint.last_model_path


def main(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(prog="vrd demo", description="the VRD demo on generated Argoverse 2 data")
    parser.add_argument("--config", default="configs/demo.yaml")
    opts = parser.parse_args(argv)
    config = yaml.safe_load(Path(opts.config).read_text())

    import lightning.pytorch as pl
    import torch

    from datamodules.av2_datamodule import Av2DataModule
    from datamodules.generate.av2_format import generate_av2_dataset
    from vrd_lightning.forecasting import ConstantVelocity
    from vrd_lightning.module import VRD
    from vrd_lightning.plotting import plot_rollouts

    torch.set_num_threads(config.get("torch_threads", 2))
    data_root = Path(config["data_root"])
    out_dir = Path(config["output_dir"])
    if not (data_root / "train").is_dir():
        print(f"[demo] generating {config['num_scenarios']} scenarios into {data_root}")
        generate_av2_dataset(data_root, config["num_scenarios"], config["seed"])
    datamodule = Av2DataModule(data_root=str(data_root), **config.get("data", {}))
    trainer_kwargs = dict(config.get("trainer", {}))

    results, checkpoints = {}, {}
    variants = [
        ("VRD", config["model"], config["train_minutes"]),
        ("VRD open-loop only", {**config["model"], "schedule": "open_loop_only"}, config["open_loop_train_minutes"]),
    ]
    models = {}
    for name, model_kwargs, minutes in variants:
        pl.seed_everything(config["seed"])
        model = VRD(**model_kwargs)
        folder = out_dir / name.lower().replace(" ", "_").replace("-", "_")
        results[name], checkpoints[name] = train_and_test(name, model, datamodule, minutes, folder, trainer_kwargs)
        models[name] = model
    pl.Trainer(logger=False, enable_progress_bar=False).test(baseline := ConstantVelocity(), datamodule)
    results["constant velocity"] = baseline.test_results

    plots = plot_rollouts(models["VRD"], datamodule, datamodule.splits["test"], config["num_plots"], out_dir / "plots")
    (out_dir / "results.json").write_text(json.dumps(results, indent=2))
    print(f"\n[demo] test split '{datamodule.splits['test']}' ({results['VRD'].get('num_scenarios', 0)} scenarios)")
    print(format_table(results))
    print(f"[demo] VRD here steps its dream by dt = {models['VRD'].config.model_dt_s:g} s, for speed on a CPU; "
          f"the paper's setup (configs/av2.yaml) uses T = 2, dt = 0.1 s")
    gain = 1 - results["VRD"]["minFDE1_6s"] / results["constant velocity"]["minFDE1_6s"]
    print(f"\n[demo] VRD's minFDE1 at 6 s is {gain:.0%} below constant velocity's")
    for name, path in checkpoints.items():
        print(f"[demo] {name} checkpoint: {path}")
    print(f"[demo] plots: {out_dir / 'plots'} ({len(plots)} PNGs); results: {out_dir / 'results.json'}")
