"""``vrd demo``: generate data, train VRD and its open-loop-only control, and compare with constant velocity.

Training and testing go through the Lightning CLI (``vrd fit --config configs/demo_fit.yaml``, ``vrd test
--ckpt_path``), so the demo's checkpoints are the CLI's: self-describing, and resumable from ``last.ckpt``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import yaml

TABLE_COLUMNS = (
    "minADE1_3s", "minFDE1_3s", "actorMR1_3s", "minADE1_6s", "minFDE1_6s", "actorMR1_6s", "overlapRate1_6s",
    "offRoadRate1_6s",
)  # fmt: skip


def lightning_duration(minutes: float) -> str:
    """``minutes`` as Lightning's ``max_time`` string, DD:HH:MM:SS."""
    total = round(minutes * 60)
    return f"{total // 86400:02d}:{total // 3600 % 24:02d}:{total // 60 % 60:02d}:{total % 60:02d}"


def duration_seconds(duration: str) -> float:
    """Lightning's ``max_time`` string DD:HH:MM:SS (the inverse of :func:`lightning_duration`) in seconds."""
    days, hours, minutes, seconds = (float(part) for part in duration.split(":"))
    return ((days * 24 + hours) * 60 + minutes) * 60 + seconds


def time_limit_note(name: str, checkpoint: dict, max_time: str | None) -> str | None:
    """What to say when the run behind ``checkpoint`` was stopped by its ``max_time`` (Lightning's ``Timer`` state,
    its training seconds over all resumed runs, reached the limit), else None.

    The demo's budgets are epochs; the time limit is a safety net that an idle 2-core machine does not reach. A run
    it stops has trained fewer steps, so its metrics are not README's.
    """
    elapsed = checkpoint.get("callbacks", {}).get("Timer", {}).get("time_elapsed", {}).get("train")
    if max_time is None or elapsed is None or elapsed < duration_seconds(max_time) - 1.0:
        return None
    return (f"[demo] {name} stopped at its time limit (max_time {max_time}) before its last epoch: this machine ran "
            f"slower than the idle 2 cores README's table comes from (other jobs beside it, or slower cores), so "
            f"its metrics above are not README's; run the demo on an idle machine, or raise max_time in its config")


def comparison(value: float, reference: float) -> str:
    """``value`` against ``reference`` as a relative change: "30% below", "36% above"."""
    change = value / reference - 1
    return f"{abs(change):.0%} {'below' if change < 0 else 'above'}"


def format_table(results: dict[str, dict[str, float]]) -> str:
    """A fixed-width table: one row per model, the paper's K=1 metrics at 3 s and 6 s, and the overlap and off-road
    rates at 6 s."""
    columns = [c for c in TABLE_COLUMNS if any(c in r for r in results.values())]
    width = max(len(name) for name in results) + 2
    sizes = [max(13, len(c) + 2) for c in columns]
    lines = ["model".ljust(width) + "".join(c.rjust(n) for c, n in zip(columns, sizes))]
    for name, metrics in results.items():
        lines.append(name.ljust(width) + "".join(_cell(metrics.get(c, float("nan")), n) for c, n in zip(columns, sizes)))
    return "\n".join(lines)


def _cell(value: float | None, size: int) -> str:
    """A table cell; ``null`` in a metrics file (a NaN or infinite metric, see ``vrd test --metrics_out``) is n/a."""
    return "n/a".rjust(size) if value is None else f"{value:{size}.3f}"


#: The settings a demo config (``configs/demo.yaml``) must have; ``torch_threads`` is optional.
DEMO_CONFIG_KEYS = ("fit_config", "num_scenarios", "seed", "output_dir", "num_plots", "control_max_epochs",
                    "control_max_minutes")  # fmt: skip


def read_settings_file(path: str | Path, name: str) -> dict:
    """The YAML mapping in ``path``, which the messages call ``name`` (``--config configs/demo.yaml``).

    Raises
    ------
    SettingsError
        If the file does not exist, is not YAML, or holds no mapping of settings.
    """
    from datamodules.errors import SettingsError

    path = Path(path)
    if not path.is_file():
        raise SettingsError(f"{name} does not exist" if not path.exists() else f"{name} is not a file")
    try:
        settings = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as error:
        mark = getattr(error, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        reason = getattr(error, "problem", None) or " ".join(str(error).split())
        raise SettingsError(f"{name} is not valid YAML: {reason}{where}") from None
    if not isinstance(settings, dict):
        raise SettingsError(f"{name} holds no settings (a YAML mapping of names to values)")
    return settings


def load_demo_config(path: str | Path) -> tuple[dict, dict]:
    """The demo config at ``path`` and the ``vrd fit`` config it names (``fit_config``).

    Raises
    ------
    SettingsError
        Naming the file and the problem: missing, not YAML, lacking a setting of :data:`DEMO_CONFIG_KEYS`, or a
        ``fit_config`` without ``data.init_args.data_root`` (where the demo generates its data).
    """
    from datamodules.errors import SettingsError

    config = read_settings_file(path, f"--config {path}")
    missing = [key for key in DEMO_CONFIG_KEYS if key not in config]
    if missing:
        raise SettingsError(f"--config {path} lacks {', '.join(missing)} (configs/demo.yaml has every setting)")
    fit_config = read_settings_file(config["fit_config"], f"fit_config {config['fit_config']} (of {path})")
    data = fit_config.get("data")
    if not isinstance(data, dict) or not isinstance(data.get("init_args"), dict) or "data_root" not in data["init_args"]:
        raise SettingsError(
            f"fit_config {config['fit_config']} (of {path}) sets no data.init_args.data_root: the demo generates its "
            f"data there"
        )
    return config, fit_config


def fit_arguments(fit_config: str, root_dir: Path, overrides: list[str]) -> list[str]:
    """The ``vrd`` arguments of :func:`fit` (``tests/test_resume.py`` kills and resumes that very command)."""
    return ["fit", "--config", fit_config, "--trainer.default_root_dir", str(root_dir), *overrides,
            "--ckpt_path", "last"]  # fmt: skip


def fit(fit_config: str, root_dir: Path, overrides: list[str]) -> Path:
    """``vrd fit --config fit_config`` into ``root_dir``, resuming from its last checkpoint (a killed demo goes on
    from its last epoch: ``--ckpt_path last`` of a folder without one starts afresh); returns last.ckpt."""
    from vrd_lightning.cli import run_lightning_cli

    run_lightning_cli(fit_arguments(fit_config, root_dir, overrides))
    return root_dir / "checkpoints" / "last.ckpt"


def test(out: Path, root_dir: Path, *source: str) -> dict:
    """``vrd test`` (a checkpoint, or a config and a model) writing its metrics to ``out``; returns them."""
    from vrd_lightning.cli import run_lightning_cli

    run_lightning_cli(
        [
            "test", *source, "--metrics_out", str(out), "--trainer.logger", "false",
            "--trainer.enable_progress_bar", "false", "--trainer.default_root_dir", str(root_dir),
        ]
    )
    return json.loads(out.read_text())


def ensure_data(data_root: Path, num_scenarios: int, seed: int) -> None:
    """Generate the demo's scenarios into ``data_root``, or finish what a killed demo left there.

    The generator skips the scenarios already complete and refuses a folder generated with other settings
    (``generator.json``), so a rerun after a kill during generation trains on the whole split, not on the part
    written before the kill. A folder holding a ``train`` split but no ``generator.json`` (not written by ``vrd
    generate``, such as a real download) is used as it is.

    Raises
    ------
    DataError
        If ``data_root`` was generated with other settings.
    """
    from datamodules.generate.av2_format import generate_av2_dataset
    from datamodules.generate.provenance import GENERATOR_FILE

    if (data_root / "train").is_dir() and not (data_root / GENERATOR_FILE).is_file():
        return
    print(f"[demo] data: {num_scenarios} scenarios in {data_root} (generating those not complete)")
    generate_av2_dataset(data_root, num_scenarios, seed)


def main(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(prog="vrd demo", description="the VRD demo on generated Argoverse 2 data")
    parser.add_argument("--config", default="configs/demo.yaml")
    opts = parser.parse_args(argv)
    config, fit_settings = load_demo_config(opts.config)
    fit_config = config["fit_config"]
    data_root = Path(fit_settings["data"]["init_args"]["data_root"])

    import torch

    from datamodules.cache import write_json_atomic
    from vrd_lightning.checkpoint_config import load_datamodule, load_model_module, read_checkpoint
    from vrd_lightning.plotting import plot_rollouts

    torch.set_num_threads(config.get("torch_threads", 2))
    out_dir = Path(config["output_dir"])
    ensure_data(data_root, config["num_scenarios"], config["seed"])

    variants = {
        "VRD": (out_dir / "vrd", []),
        "VRD open-loop only": (
            out_dir / "vrd_open_loop_only",
            [
                "--model.init_args.schedule", "open_loop_only",
                "--trainer.max_epochs", str(config["control_max_epochs"]),
                "--trainer.max_time", lightning_duration(config["control_max_minutes"]),
            ],
        ),
    }
    max_times = {"VRD": (fit_settings.get("trainer") or {}).get("max_time"),
                 "VRD open-loop only": lightning_duration(config["control_max_minutes"])}
    results, checkpoints, notes = {}, {}, []
    for name, (folder, overrides) in variants.items():
        started = time.monotonic()
        checkpoints[name] = fit(fit_config, folder, overrides)
        checkpoint = read_checkpoint(checkpoints[name])
        print(f"[demo] {name}: {checkpoint['global_step']} steps trained; this run took "
              f"{time.monotonic() - started:.0f} s")
        notes.append(time_limit_note(name, checkpoint, max_times[name]))
        results[name] = test(folder / "metrics.json", folder, "--ckpt_path", str(checkpoints[name]))
    cv_dir = out_dir / "constant_velocity"
    results["constant velocity"] = test(
        cv_dir / "metrics.json", cv_dir, "--config", fit_config, "--model=ConstantVelocity"
    )

    # The results first: a plot that fails, or a kill while drawing, keeps every run's metrics.
    write_json_atomic(out_dir / "results.json", results, indent=2)  # a kill mid-write leaves the old file
    model = load_model_module(checkpoints["VRD"])
    datamodule = load_datamodule(checkpoints["VRD"])
    split = datamodule.splits["test"]
    plots = plot_rollouts(model, datamodule, split, config["num_plots"], out_dir / "plots")
    print(f"\n[demo] test split '{split}' ({results['VRD'].get('num_scenarios', 0)} scenarios)")
    print(format_table(results))
    print(f"[demo] VRD here steps its dream by dt = {model.config.model_dt_s:g} s, for speed on a CPU; "
          f"the paper's setup (configs/av2.yaml) uses T = 2, dt = 0.1 s")
    vrd_fde, cv_fde = results["VRD"]["minFDE1_6s"], results["constant velocity"]["minFDE1_6s"]
    if None not in (vrd_fde, cv_fde):  # null: NaN or infinite (vrd test's line above says which)
        print(f"\n[demo] VRD's minFDE1 at 6 s is {comparison(vrd_fde, cv_fde)} constant velocity's")
    for note in filter(None, notes):
        print(note)
    for name, path in checkpoints.items():
        print(f"[demo] {name} checkpoint: {path}")
    print(f"[demo] plots: {out_dir / 'plots'} ({len(plots)} PNGs); results: {out_dir / 'results.json'}")
