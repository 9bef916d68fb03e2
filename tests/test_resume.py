"""Kill a `vrd fit` (SIGKILL) after its first checkpoints and resume it with `--ckpt_path last`: the step count,
the optimizer and LR-scheduler state and the dream/open-loop phase carry on from the checkpoint."""

from __future__ import annotations

import contextlib
import csv
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import lightning as L
from lightning.pytorch.callbacks import Callback, ModelCheckpoint
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
MAX_STEPS = 6

SLOW_CALLBACK = '''
import os, time
from lightning.pytorch.callbacks import Callback

class SlowSteps(Callback):
    """Sleeps before each step when VRD_TEST_SLOW_S is set, so that the test can kill the run mid-training."""

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        time.sleep(float(os.environ.get("VRD_TEST_SLOW_S", "0")))
'''

CONFIG = """
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  max_steps: {max_steps}
  max_epochs: -1
  num_sanity_val_steps: 0
  limit_val_batches: 0
  log_every_n_steps: 1
  enable_progress_bar: false
  default_root_dir: {root}/runs
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: {root}/logs
      name: resume
  callbacks:
    - class_path: slowcb.SlowSteps
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: {root}/ckpts
        filename: "{{step}}"
        save_top_k: -1
        save_last: true
        every_n_train_steps: 1
model:
  class_path: vrd_lightning.module.VRD
  init_args:
    hidden_dim: 32
    global_layers: 1
    model_dt_s: 0.5
    schedule: alternate
    alternate_every_n_steps: 1
    learning_rate: 0.002
data:
  class_path: datamodules.av2_datamodule.Av2DataModule
  init_args:
    data_root: {data_root}
    cache_dir: {root}/cache
    batch_size: 2
    num_workers: 0
    preprocess_workers: 1
"""


def vrd_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "vrd_lightning.cli", *args]


def kill_once_saved(process: subprocess.Popen, path: Path, ready, timeout_s: float) -> dict | None:
    """SIGKILL ``process`` as soon as the checkpoint at ``path`` loads and satisfies ``ready``; returns that
    checkpoint (None if it never did within ``timeout_s`` or the process ended first)."""
    saved = None
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline and process.poll() is None:
            try:
                checkpoint = torch.load(path, weights_only=True) if path.exists() else None
            except Exception:  # noqa: BLE001 (being written right now)
                checkpoint = None
            if checkpoint is not None and ready(checkpoint):
                process.send_signal(signal.SIGKILL)
                saved = checkpoint
                break
            time.sleep(0.05)
        process.wait(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
    return saved


def logged_phases(metrics_csv: Path) -> dict[int, float]:
    """step -> train/phase_is_dream, as the CSV logger wrote it."""
    with metrics_csv.open() as handle:
        rows = [r for r in csv.DictReader(handle) if r.get("train/phase_is_dream")]
    return {int(r["step"]): float(r["train/phase_is_dream"]) for r in rows}


def test_sigkill_then_resume_from_last(generated_av2_root, tmp_path):
    from vrd_lightning.module import VRD

    (tmp_path / "slowcb.py").write_text(SLOW_CALLBACK)
    config = tmp_path / "resume.yaml"
    config.write_text(CONFIG.format(max_steps=MAX_STEPS, root=tmp_path, data_root=generated_av2_root))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}
    ckpts, last = tmp_path / "ckpts", tmp_path / "ckpts" / "last.ckpt"

    # --- run 1: killed with SIGKILL once last.ckpt holds at least two steps ----------------------------------
    log_file = tmp_path / "run1.log"  # a file, not a pipe: a full pipe would stall the run
    with log_file.open("wb") as log:
        first = subprocess.Popen(
            vrd_command("fit", "--config", str(config), "--trainer.logger.init_args.version", "run1"),
            cwd=REPO, env={**env, "VRD_TEST_SLOW_S": "1.5"}, stdout=log, stderr=subprocess.STDOUT,
        )
    # The kill lands in the 1.5 s sleep before the next step.
    saved_then = kill_once_saved(first, last, lambda ckpt: ckpt["global_step"] >= 2, timeout_s=60)
    killed_at = None if saved_then is None else saved_then["global_step"]
    stderr = log_file.read_text(errors="replace")
    assert killed_at is not None, f"no checkpoint at step 2 within 60 s (rc {first.returncode}): {stderr[-3000:]}"
    assert first.returncode == -signal.SIGKILL
    saved = tmp_path / "killed_last.ckpt"
    shutil.copy(last, saved)

    # --- the checkpoint left behind ----------------------------------------------------------------------
    before = torch.load(saved, weights_only=True)  # plain tensors and containers only, no arbitrary pickles
    step = before["global_step"]
    assert 2 <= step < MAX_STEPS
    for path in ckpts.glob("*.ckpt"):
        torch.load(path, weights_only=True)
    hparams = {k: v for k, v in before["hyper_parameters"].items() if not k.startswith("_")}
    module = VRD(**hparams)
    assert before["vrd_phase"] == {"phase": module.phase(step=step, epoch=before["epoch"]), "global_step": step}
    assert before["vrd_phase"]["phase"] == ("dream" if step % 2 else "open_loop")
    (optimizer,) = before["optimizer_states"]
    (scheduler,) = before["lr_schedulers"]
    # AdamW counts steps per parameter: every parameter takes part in both phases, so each took every step.
    assert {int(s["step"]) for s in optimizer["state"].values()} == {step}
    assert scheduler["last_epoch"] == step and scheduler["total_steps"] == MAX_STEPS
    phases_run1 = logged_phases(tmp_path / "logs" / "resume" / "run1" / "metrics.csv")
    assert phases_run1 == {s: float(s % 2) for s in range(step)}

    # --- run 2: resume -----------------------------------------------------------------------------------
    second = subprocess.run(
        vrd_command(
            "fit", "--config", str(config), "--trainer.logger.init_args.version", "run2", "--ckpt_path", "last"
        ),
        cwd=REPO, env=env, capture_output=True, text=True, timeout=120,
    )
    assert second.returncode == 0, second.stderr[-4000:]
    assert "Restoring states from the checkpoint path" in second.stderr + second.stdout

    phases_run2 = logged_phases(tmp_path / "logs" / "resume" / "run2" / "metrics.csv")
    assert sorted(phases_run2) == list(range(step, MAX_STEPS)), "the resumed run did not continue at the saved step"
    assert phases_run2[step] == float(before["vrd_phase"]["phase"] == "dream")
    assert phases_run2 == {s: float(s % 2) for s in range(step, MAX_STEPS)}

    after = torch.load(ckpts / f"step={step + 1}.ckpt", weights_only=True)
    final = torch.load(last, weights_only=True)
    assert after["global_step"] == step + 1 and final["global_step"] == MAX_STEPS
    (optimizer_after,) = after["optimizer_states"]
    (scheduler_after,) = after["lr_schedulers"]
    # The optimizer went on from the saved state: each parameter took one more step, where a fresh optimizer
    # would count 1...
    assert {int(s["step"]) for s in optimizer_after["state"].values()} == {step + 1}
    assert set(optimizer_after["state"]) == set(optimizer["state"])
    for index, state in optimizer["state"].items():
        moment, moment_after = state["exp_avg_sq"], optimizer_after["state"][index]["exp_avg_sq"]
        # ...so exp_avg_sq = beta2 * saved + (1 - beta2) * g^2 >= beta2 * saved (a fresh one would be 0.001 g^2).
        assert torch.all(moment_after >= 0.999 * moment * (1 - 1e-5)), index
    # ...and the one-cycle schedule went on too: its LR at step + 1 is the uninterrupted schedule's.
    assert scheduler_after["last_epoch"] == step + 1 and scheduler_after["total_steps"] == MAX_STEPS
    reference = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=hparams["learning_rate"])
    schedule = torch.optim.lr_scheduler.OneCycleLR(
        reference, max_lr=hparams["learning_rate"], total_steps=MAX_STEPS, pct_start=0.1
    )
    for _ in range(step + 1):
        reference.step()
        schedule.step()
    assert abs(optimizer_after["param_groups"][0]["lr"] - reference.param_groups[0]["lr"]) < 1e-12
    assert after["vrd_phase"] == {"phase": module.phase(step=step + 1, epoch=after["epoch"]), "global_step": step + 1}


def test_demo_config_resumes_from_its_first_epoch_checkpoint(generated_av2_root, tmp_path):
    """The shipped demo config, run as `vrd demo` runs it (its `vrd fit` arguments, ``demo.fit_arguments``), writes
    last.ckpt every epoch: killed right after its first checkpoint, the same command carries on from the next epoch
    instead of starting over."""
    from vrd_lightning.demo import fit_arguments

    (tmp_path / "slowcb.py").write_text(SLOW_CALLBACK)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}
    run, epochs, steps_per_epoch = tmp_path / "run", 3, 2
    command = vrd_command(*fit_arguments(str(REPO / "configs" / "demo_fit.yaml"), run, [
        "--data.init_args.data_root", str(generated_av2_root), "--data.init_args.cache_dir", str(tmp_path / "cache"),
        "--data.init_args.preprocess_workers", "1", "--data.init_args.batch_size", "2",
        "--model.init_args.hidden_dim", "16", "--trainer.max_epochs", str(epochs), "--trainer.max_time", "null",
        "--trainer.limit_train_batches", str(steps_per_epoch), "--trainer.enable_progress_bar", "false",
        "--trainer.callbacks+=slowcb.SlowSteps",
    ]))  # fmt: skip
    last = run / "checkpoints" / "last.ckpt"
    log_file = tmp_path / "run1.log"
    with log_file.open("wb") as log:
        first = subprocess.Popen(command, cwd=REPO, env={**env, "VRD_TEST_SLOW_S": "2.0"}, stdout=log,
                                 stderr=subprocess.STDOUT)
    saved = kill_once_saved(first, last, lambda ckpt: True, timeout_s=180)
    assert saved is not None, f"no last.ckpt within 180 s: {log_file.read_text(errors='replace')[-3000:]}"
    assert first.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    assert saved["epoch"] == 0 and saved["global_step"] == steps_per_epoch
    # Self-describing: both classes and their settings are in it.
    assert saved["hyper_parameters"]["_class_path"] == "vrd_lightning.module.VRD"
    assert saved["datamodule_hyper_parameters"]["_class_path"] == "datamodules.av2_datamodule.Av2DataModule"

    second = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stderr[-4000:]
    assert "Restoring states from the checkpoint path" in second.stderr + second.stdout
    final = torch.load(last, weights_only=True)
    assert final["epoch"] == epochs - 1 and final["global_step"] == epochs * steps_per_epoch
    (optimizer,) = final["optimizer_states"]
    # One optimizer over the whole run: its step count is the run's, not the second half's.
    assert max(int(s["step"]) for s in optimizer["state"].values()) == epochs * steps_per_epoch


#: Every shipped training config, and the overlays as README uses them (on configs/av2.yaml).
SHIPPED_CONFIGS = [
    *(str(path.relative_to(REPO)) for path in sorted((REPO / "configs").glob("*.yaml")) if path.name != "demo.yaml"),
    *(str(path.relative_to(REPO)) for path in sorted((REPO / "configs" / "ablation").glob("*.yaml"))),
]


def resolved_callbacks(config: str) -> list[dict]:
    """The trainer callbacks ``vrd fit --config <config>`` runs; an overlay (a config without a model class) is read
    on ``configs/av2.yaml``, as README uses it. jsonargparse replaces a list given again, so an overlay's callbacks
    replace the base's (``vrd fit --config configs/av2.yaml --config configs/horizon_3s.yaml --print_config``)."""
    import yaml

    loaded = yaml.safe_load((REPO / config).read_text())
    if "class_path" in loaded.get("model", {}):
        return loaded["trainer"]["callbacks"]
    base = yaml.safe_load((REPO / "configs" / "av2.yaml").read_text())["trainer"]["callbacks"]
    return loaded.get("trainer", {}).get("callbacks", base)


@pytest.mark.parametrize("config", SHIPPED_CONFIGS)
def test_every_shipped_config_writes_last_ckpt_every_epoch(config, tmp_path):
    """README: every shipped config writes last.ckpt at least once per epoch, so --ckpt_path last after a kill loses
    at most an epoch. Lightning writes last.ckpt only after a top-k save: rounD's, exiD's, highD's, INTERACTION's, the
    mixed config's and the 3 s overlay's one monitored checkpoint wrote it only when validation improved. Here the
    config's checkpoints run on a model whose monitored metrics get worse every epoch."""
    import lightning
    from lightning.pytorch.demos.boring_classes import BoringModel

    specs = [c for c in resolved_callbacks(config) if c["class_path"].endswith("ModelCheckpoint")]
    monitors = {c["init_args"]["monitor"] for c in specs if c["init_args"].get("monitor")}

    class Worsening(BoringModel):
        def validation_step(self, batch, batch_idx):
            for name in monitors:  # mode min: each epoch is worse than the last
                self.log(name, float(self.current_epoch))
            return super().validation_step(batch, batch_idx)

    checkpoints = tmp_path / "checkpoints"
    trainer = lightning.Trainer(
        max_epochs=3, limit_train_batches=1, limit_val_batches=1, num_sanity_val_steps=0, logger=False,
        enable_progress_bar=False, enable_model_summary=False, default_root_dir=tmp_path,
        callbacks=[lightning.pytorch.callbacks.ModelCheckpoint(**{**c["init_args"], "dirpath": checkpoints})
                   for c in specs],
    )  # fmt: skip
    trainer.fit(Worsening())
    assert torch.load(checkpoints / "last.ckpt", weights_only=True)["epoch"] == 2, config


@pytest.mark.parametrize("total_steps", [9, 10, 11])
def test_a_fit_of_ten_steps_builds_its_lr_schedule(total_steps):
    """A fit of exactly 10 steps (`--trainer.max_steps 10`) died with a ZeroDivisionError traceback inside
    OneCycleLR, whose warm-up (10 % of the steps) then ends at step 0. Now its warm-up is two steps, from max_lr / 25
    to max_lr (torch's defaults), and its last step is at max_lr / 25e4, as the budgets around it."""
    from types import SimpleNamespace

    from lightning.pytorch.trainer.states import TrainerFn

    from vrd_lightning.module import VRD

    module = VRD(hidden_dim=16, model_dt_s=0.5)
    fitting = SimpleNamespace(fn=TrainerFn.FITTING)
    module._trainer = SimpleNamespace(estimated_stepping_batches=total_steps, state=fitting)
    optimizers = module.configure_optimizers()
    optimizer, scheduler = optimizers["optimizer"], optimizers["lr_scheduler"]["scheduler"]
    lrs = []
    for _ in range(total_steps):
        lrs.append(scheduler.get_last_lr()[0])
        optimizer.step()
        scheduler.step()
    peak = module.hparams.learning_rate
    assert all(0 < lr <= peak * (1 + 1e-12) for lr in lrs) and lrs[-1] == pytest.approx(peak / 25e4)
    if total_steps == 10:
        assert lrs[:2] == pytest.approx([peak / 25, peak])


def test_resuming_with_a_longer_budget_stretches_the_lr_schedule(tmp_path):
    """`vrd fit --ckpt_path last` with a raised --trainer.max_steps (or max_epochs) died at the old total with
    OneCycleLR's "Tried to step N times. The specified number of total steps is M": the checkpoint's scheduler
    kept the old run's total. Resumed, it carries on from the step reached on the new budget's schedule, the LR
    equal to a fresh run of that budget at the same step."""
    from types import SimpleNamespace

    from lightning.pytorch.trainer.states import TrainerFn

    from vrd_lightning.module import VRD

    module = VRD(hidden_dim=16, model_dt_s=0.5)

    def budget(total_steps: int) -> None:  # the two Trainer attributes read (a real fit costs seconds)
        module._trainer = SimpleNamespace(estimated_stepping_batches=total_steps, state=SimpleNamespace(fn=TrainerFn.FITTING))

    def run(total_steps: int, steps: int, state: dict | None = None):
        budget(total_steps)
        optimizers = module.configure_optimizers()
        optimizer, scheduler = optimizers["optimizer"], optimizers["lr_scheduler"]["scheduler"]
        if state is not None:
            scheduler.load_state_dict(state)
        for _ in range(steps):
            optimizer.step()
            scheduler.step()
        return scheduler

    first = run(total_steps=40, steps=30)  # the killed run's schedule, 30 of its 40 steps done
    checkpoint = {"lr_schedulers": [first.state_dict()]}
    budget(100)
    module.on_load_checkpoint(checkpoint)
    resumed = run(total_steps=100, steps=60, state=checkpoint["lr_schedulers"][0])  # 90 in all: past the old 40
    fresh = run(total_steps=100, steps=90)
    assert resumed.last_epoch == fresh.last_epoch == 90
    assert resumed.get_last_lr() == pytest.approx(fresh.get_last_lr(), rel=1e-12)
    with pytest.raises(ValueError, match="Tried to step 41 times. The specified number of total steps is 40"):
        run(total_steps=40, steps=11, state=first.state_dict())  # the checkpoint as it was: what the resume hit


def test_a_validation_without_scored_agents_warns_and_still_checkpoints(generated_av2_root, tmp_path):
    """A validation split with no scored agent (every scored track unscored, say) has NaN metrics: nothing was
    measured. Left unlogged, the shipped configs' ModelCheckpoint(monitor=val/minFDE1_6s) stopped the fit with
    Lightning's MisconfigurationException ("could not find the monitored key") after the first validation. Logged
    as NaN with a warning, the fit goes on; the epoch ranks as infinitely bad, and both checkpoints are written."""
    import dataclasses

    import lightning
    import numpy as np
    from torch.utils.data import DataLoader

    from datamodules.av2_datamodule import Av2DataModule
    from datamodules.batch import SceneBatch
    from vrd_lightning.forecasting import ConstantVelocity

    class TrainedConstantVelocity(ConstantVelocity):
        """A forecaster that trains in milliseconds (VRD's steps take seconds on CPU); the metrics are the base's."""

        def __init__(self):
            super().__init__()
            self.offset = torch.nn.Parameter(torch.zeros(()))

        def training_step(self, batch, batch_idx):
            return (self.offset - 1.0) ** 2

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.1)

    datamodule = Av2DataModule(str(generated_av2_root), cache_dir=str(tmp_path / "cache"), preprocess_workers=1,
                               include_lane_boundaries=False, map_radius_m=30.0)  # fmt: skip
    train = [datamodule.dataset("val")[i] for i in range(2)]  # the smallest split: the fastest to preprocess
    unscored = [dataclasses.replace(scene, scored_mask=np.zeros_like(scene.scored_mask)) for scene in train]

    class NoScoredValidation(lightning.LightningDataModule):
        def train_dataloader(self):
            return DataLoader(train, batch_size=2, collate_fn=SceneBatch.collate)

        def val_dataloader(self):
            return DataLoader(unscored, batch_size=2, collate_fn=SceneBatch.collate)

    specs = [c for c in resolved_callbacks("configs/av2.yaml") if c["class_path"].endswith("ModelCheckpoint")]
    assert {c["init_args"].get("monitor") for c in specs} == {"val/minFDE1_6s", None}
    checkpoints = tmp_path / "checkpoints"
    trainer = lightning.Trainer(
        max_epochs=2, limit_train_batches=1, num_sanity_val_steps=0, logger=False, enable_progress_bar=False,
        enable_model_summary=False, default_root_dir=tmp_path, accelerator="cpu",
        callbacks=[lightning.pytorch.callbacks.ModelCheckpoint(**{**c["init_args"], "dirpath": checkpoints})
                   for c in specs],
    )  # fmt: skip
    model = TrainedConstantVelocity()
    with pytest.warns(UserWarning, match=r"val: no scored agent.*minFDE1_6s.*NaN"):
        trainer.fit(model, NoScoredValidation())
    assert trainer.current_epoch == 2  # both epochs ran
    assert math.isnan(model.validation_results["minFDE1_6s"]) and model.validation_results["num_scored_agents"] == 0
    assert torch.load(checkpoints / "last.ckpt", weights_only=True)["epoch"] == 1
    assert sorted(p.stem.split("-")[0] for p in checkpoints.glob("*.ckpt")) == ["best", "last", "latest"]


class Record(Callback):
    """Each step's loss and scenes; stops after epoch ``stop_epoch`` or after step ``stop_step`` (0-based)."""

    def __init__(self, stop_epoch=None, stop_step=None):
        self.losses, self.stop_epoch, self.stop_step = {}, stop_epoch, stop_step

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.losses[trainer.global_step - 1] = (float(outputs["loss"]), tuple(batch.scenario_id))
        trainer.should_stop = trainer.global_step - 1 == self.stop_step

    def on_train_epoch_end(self, trainer, pl_module):
        trainer.should_stop = trainer.should_stop or trainer.current_epoch == self.stop_epoch


def tiny_scenes(count: int) -> list:
    from model_fixtures import straight_road_scene

    return [straight_road_scene(3, 2, seed=seed, horizon=30) for seed in range(count)]


def tiny_scenes_datamodule(count: int, num_workers: int = 0):
    """A :class:`~datamodules.base.SceneDataModule` of ``count`` tiny scenes in memory (no files, no cache): its
    training loader and checkpoint state are every DataModule's."""
    from datamodules.base import SceneDataModule

    class TinyScenes(SceneDataModule):
        def list_sources(self, split):
            raise NotImplementedError("in memory")

        def extractor(self):
            raise NotImplementedError("in memory")

        def setup(self, stage):
            pass

        def dataset(self, split, evaluation=False):
            return self.scenes

    datamodule = TinyScenes("unused", batch_size=2, num_workers=num_workers)
    datamodule.scenes = tiny_scenes(count)
    return datamodule


@contextlib.contextmanager
def one_thread():
    """One thread: the models are tiny, and on a busy 2-core machine more threads only contend (10x slower steps)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def fit_tiny_vrd(root: Path, tag: str, ckpt_path=None, checkpoint: dict | None = None, **stop) -> dict:
    """A tiny VRD fit of two epochs on 4 scenes, 2 steps each (an open-loop and a dream step), with last.ckpt in
    ``root / tag`` (``checkpoint``: when, default every epoch); ``stop`` as :class:`Record`'s. Returns step ->
    (loss, scenario ids)."""
    from vrd_lightning.module import VRD

    L.seed_everything(0)
    record = Record(**stop)
    checkpoints = ModelCheckpoint(dirpath=root / tag, save_last=True, **(checkpoint or {"every_n_epochs": 1}))
    trainer = L.Trainer(
        accelerator="cpu", devices=1, max_epochs=2, logger=False, enable_progress_bar=False,
        enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=0, callbacks=[record, checkpoints],
        default_root_dir=root,
    )  # fmt: skip
    model = VRD(hidden_dim=16, global_layers=1, num_heads=2, history_stride=4, model_dt_s=1.0, horizon_s=3.0,
                num_candidates=16, num_targets=2)  # fmt: skip
    with one_thread():
        trainer.fit(model, tiny_scenes_datamodule(4), ckpt_path=ckpt_path)
    return record.losses


@pytest.fixture(scope="module")
def uninterrupted_tiny_fit(tmp_path_factory) -> dict:
    """:func:`fit_tiny_vrd`'s first three steps, uninterrupted."""
    whole = fit_tiny_vrd(tmp_path_factory.mktemp("uninterrupted"), "whole", stop_step=2)
    assert sorted(whole) == [0, 1, 2]
    assert len({whole[step][1] for step in whole}) == 3  # each step its own scenes: a replayed batch would show
    return whole


def test_resuming_from_the_epoch_end_checkpoint_reproduces_the_next_step_loss(uninterrupted_tiny_fit, tmp_path):
    """What the shipped configs do (a ``max_epochs`` budget, last.ckpt every epoch): a fit stopped after epoch 0 and
    resumed from its last.ckpt takes the next step on the batch, and with the weights, of the uninterrupted fit: the
    same loss."""
    whole = uninterrupted_tiny_fit
    first = fit_tiny_vrd(tmp_path, "first", stop_epoch=0)
    resumed = fit_tiny_vrd(tmp_path, "resumed", ckpt_path=str(tmp_path / "first" / "last.ckpt"), stop_step=2)
    assert sorted(first) == [0, 1] and sorted(resumed) == [2]
    assert resumed[2][1] == whole[2][1]  # the batch the uninterrupted fit took next (epoch 1's first)
    assert resumed[2][0] == pytest.approx(whole[2][0], rel=1e-6, abs=1e-6)


def test_resuming_from_a_step_checkpoint_mid_epoch_reproduces_the_next_step_loss(uninterrupted_tiny_fit, tmp_path):
    """README: a killed fit resumes with the order of the training scenes. A fit that writes last.ckpt every step
    (``ModelCheckpoint(every_n_train_steps=1)``), stopped after step 0 (half-way through epoch 0) and resumed, takes
    step 1 on the uninterrupted fit's batch with its weights: the same loss. Before, Lightning restarted the epoch's
    data from its first batch (the loader was not resumable): step 1 trained on step 0's scenes again."""
    whole = uninterrupted_tiny_fit
    every_step = {"every_n_train_steps": 1}
    first = fit_tiny_vrd(tmp_path, "first", checkpoint=every_step, stop_step=0)
    saved = torch.load(tmp_path / "first" / "last.ckpt", weights_only=True)
    assert (saved["epoch"], saved["global_step"]) == (0, 1)  # mid-epoch: epoch 0 has 2 steps
    resumed = fit_tiny_vrd(tmp_path, "resumed", ckpt_path=str(tmp_path / "first" / "last.ckpt"), checkpoint=every_step,
                           stop_step=1)  # fmt: skip
    assert sorted(first) == [0] and sorted(resumed) == [1]
    assert resumed[1][1] == whole[1][1]  # the batch the uninterrupted fit took next (epoch 0's second)
    assert resumed[1][0] == pytest.approx(whole[1][0], rel=1e-6, abs=1e-6)


class SceneOrder(L.LightningModule):
    """Records each batch's epoch, index and scenes; its loss is a parameter's square (a step takes microseconds)."""

    def __init__(self):
        super().__init__()
        self.weight = torch.nn.Parameter(torch.ones(()))
        self.batches = []

    def training_step(self, batch, batch_idx):
        self.batches.append((self.current_epoch, batch_idx, tuple(batch.scenario_id)))
        return self.weight**2

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


class StopAtStep(Callback):
    def __init__(self, step):
        self.step = step

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        trainer.should_stop = trainer.global_step == self.step


def test_a_mid_epoch_resume_with_gradient_accumulation_and_a_worker_goes_on_with_the_next_batch(tmp_path):
    """Two epochs of 4 batches, accumulated by 2 (2 optimizer steps an epoch), loaded by a worker process: stopped
    after step 3 (epoch 1's first 2 batches) and resumed from its step checkpoint, the fit trains on epoch 1's last 2
    batches, those of the uninterrupted fit. Before, it replayed epoch 0's first 2 batches: the loader restarted the
    epoch, and its worker drew its indices before Lightning set the resumed epoch."""

    def fit(tag, ckpt_path=None, stop_step=None) -> SceneOrder:
        L.seed_everything(0)
        trainer = L.Trainer(
            accelerator="cpu", devices=1, max_epochs=2, accumulate_grad_batches=2, logger=False,
            enable_progress_bar=False, enable_model_summary=False, default_root_dir=tmp_path,
            callbacks=[StopAtStep(stop_step), ModelCheckpoint(dirpath=tmp_path / tag, save_last=True,
                                                              every_n_train_steps=1)],
        )  # fmt: skip
        model = SceneOrder()
        with one_thread():
            trainer.fit(model, tiny_scenes_datamodule(8, num_workers=1), ckpt_path=ckpt_path)
        return model

    whole = fit("whole")
    assert [(epoch, index) for epoch, index, _ in whole.batches] == [(e, i) for e in range(2) for i in range(4)]
    first = fit("first", stop_step=3)
    resumed = fit("resumed", ckpt_path=str(tmp_path / "first" / "last.ckpt"))
    assert first.batches == whole.batches[:6]
    assert resumed.batches == whole.batches[6:]
    assert float(resumed.weight) == pytest.approx(float(whole.weight), rel=1e-6)  # 4 steps in all, as uninterrupted


def test_a_max_steps_resume_from_an_epoch_end_checkpoint_is_lightnings_known_limitation(tmp_path):
    """docs/cli.md's known limitation (Lightning issue #19403), as it stands: under a ``--trainer.max_steps`` budget,
    a fit resumed from a checkpoint written at an epoch's end first takes one more step counted in that epoch, on the
    next epoch's first batch, then goes on with the order of the epoch after that (the rest of the next epoch's
    scenes skipped, each later epoch numbered one less than the order it draws); the step count and the budget are
    right. Should Lightning fix it, this fails, and the page's paragraph goes."""

    class StopAfterEpoch(Callback):
        def __init__(self, epoch):
            self.epoch = epoch

        def on_train_epoch_end(self, trainer, pl_module):
            trainer.should_stop = trainer.current_epoch == self.epoch

    def fit(tag, max_steps, ckpt_path=None, stop_epoch=None):
        L.seed_everything(0)
        trainer = L.Trainer(
            accelerator="cpu", devices=1, max_steps=max_steps, max_epochs=-1, logger=False, enable_progress_bar=False,
            enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=0, default_root_dir=tmp_path,
            callbacks=[StopAfterEpoch(stop_epoch), ModelCheckpoint(dirpath=tmp_path / tag, save_last=True, every_n_epochs=1)],
        )  # fmt: skip
        model = SceneOrder()
        with one_thread():
            trainer.fit(model, tiny_scenes_datamodule(4), ckpt_path=ckpt_path)
        return model.batches, trainer.global_step

    whole, _ = fit("whole", max_steps=8)  # 4 epochs of 2 batches
    scenes = {(epoch, index): ids for epoch, index, ids in whole}
    first, first_steps = fit("first", max_steps=6, stop_epoch=0)
    resumed, steps = fit("resumed", max_steps=6, ckpt_path=str(tmp_path / "first" / "last.ckpt"))
    assert first == whole[:2] and first_steps == 2
    assert resumed == [(0, 2, scenes[1, 0]),  # one more step counted in epoch 0, on epoch 1's first batch
                       (1, 0, scenes[2, 0]), (1, 1, scenes[2, 1]),  # epoch 2's order, numbered 1
                       (2, 0, scenes[3, 0])]  # fmt: skip
    assert steps == 6  # the budget: 2 steps before, 4 after
