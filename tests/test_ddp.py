"""Two-process DDP on the CPU (gloo): training runs, and the test metrics reduce across ranks to the
single-process numbers, every scene counted exactly once (no DistributedSampler padding)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"


def vrd(*args: str, env: dict | None = None, timeout: int = 300) -> subprocess.CompletedProcess:
    """``vrd`` in a fresh interpreter. ``-m``, not ``-c``: Lightning starts the other rank by rerunning the command
    line, which ``python -c`` does not leave in ``sys.argv``."""
    return subprocess.run(
        [sys.executable, "-m", "vrd_lightning.cli", *args],
        cwd=REPO, capture_output=True, text=True, timeout=timeout, env={**os.environ, **(env or {})},
    )


def test_ddp_fit_then_test_reduces_metrics_like_one_process(generated_av2_root, tmp_path):
    val_scenes = [p for p in (generated_av2_root / "val").iterdir() if p.is_dir()]
    # An odd number of scenes for two ranks: a padding sampler would score one of them twice.
    assert len(val_scenes) % 2 == 1, len(val_scenes)
    common = [
        "--config", str(CONFIGS / "av2.yaml"), "--data.data_root", str(generated_av2_root),
        "--data.cache_dir", str(tmp_path / "cache"), "--data.num_workers", "0", "--data.preprocess_workers", "1",
        "--data.batch_size", "4", "--data.eval_batch_size", "1", "--data.test_split", "val",
        "--model.hidden_dim", "32", "--model.model_dt_s", "0.5", "--trainer.accelerator", "cpu",
        "--trainer.enable_progress_bar", "false",
        "--trainer.default_root_dir", str(tmp_path / "runs"),
    ]
    # One thread per process everywhere (Lightning gives each of the two DDP ranks cores // 2 = 1 thread on this
    # machine): then the forecasts are bitwise the same, and only the float64 sums' order differs.
    one_thread = {"OMP_NUM_THREADS": "1"}
    # Plain "ddp" (no search for unused parameters): every parameter takes part in both phases' losses, so the
    # step after a dream step (the third) finds every gradient reduced.
    ddp = ["--trainer.strategy", "ddp", "--trainer.devices", "2"]
    # 18 train scenes, batch 4 per rank: one epoch is 3 steps (open loop, dream, open loop), then validation runs
    # under DDP on uneven shards (2 + 1 scenes) and the checkpoint is written.
    fit = vrd("fit", *common, *ddp, "--trainer.max_epochs", "1", env=one_thread)
    assert fit.returncode == 0, fit.stderr[-4000:]
    assert "All distributed processes registered. Starting with 2 processes" in fit.stderr + fit.stdout
    (last,) = (tmp_path / "runs").rglob("last.ckpt")
    checkpoint = torch.load(last, weights_only=True)
    assert checkpoint["global_step"] == 3
    assert checkpoint["vrd_phase"] == {"phase": "dream", "global_step": 3}
    assert "val/minFDE1_6s" in str(checkpoint["callbacks"])  # validation ran and was monitored

    test_args = ["--ckpt_path", str(last), "--trainer.logger", "false"]
    ddp_out, single_out = tmp_path / "ddp.json", tmp_path / "single.json"
    test = vrd("test", *common, *ddp, *test_args, "--metrics_out", str(ddp_out), env=one_thread)
    assert test.returncode == 0, test.stderr[-4000:]
    single = vrd("test", *common, "--trainer.devices", "1", *test_args, "--metrics_out", str(single_out),
                 env=one_thread)
    assert single.returncode == 0, single.stderr[-4000:]

    reduced, reference = json.loads(ddp_out.read_text()), json.loads(single_out.read_text())
    assert reference["num_scenarios"] == len(val_scenes)
    assert reduced["num_scenarios"] == len(val_scenes), "a scene was scored on both ranks (sampler padding)"
    assert reduced["num_scored_agents"] == reference["num_scored_agents"] > 0
    assert set(reduced) == set(reference) and {"minFDE1_6s", "avgMinFDE6_6s", "actorMR1_3s"} <= set(reduced)
    for name, value in reference.items():
        assert abs(reduced[name] - value) <= 1e-6, (name, reduced[name], value)
    assert reference["minFDE1_6s"] > 0
