"""The LightningModule of VRD: alternates the open-loop and dream phases; the model itself is a plain module."""

from __future__ import annotations

import torch

from datamodules.batch import SceneBatch
from vrd_lightning.forecasting import Forecast, ForecastModule
from vrd_lightning.model.world_model import LOSS_AGENTS, VRDConfig, VRDModel, scene_inputs

SCHEDULES = ("alternate", "open_loop_only")
OPEN_LOOP, DREAM = "open_loop", "dream"


def check_step_budget(model, trainer) -> None:
    """Refuse, before any data is read, a ``fit`` of VRD without a step budget (``--trainer.max_epochs -1`` and no
    ``--trainer.max_steps``, Lightning's endless training): its one-cycle LR schedule is built over the fit's total
    steps, and an endless fit has none (``int(inf)`` raised an OverflowError once the data was preprocessed).

    Raises
    ------
    SettingsError
        Naming both settings.
    """
    from datamodules.errors import SettingsError

    if isinstance(model, VRD) and trainer.max_epochs == -1 and trainer.max_steps == -1:
        raise SettingsError(
            "--trainer.max_epochs is -1 (endless) and --trainer.max_steps is not set: VRD's one-cycle learning-rate "
            "schedule needs a number of steps; give one of them (--trainer.max_time can still end the fit earlier)"
        )


class VRD(ForecastModule):
    """Vectorized Representation Dreamer.

    Parameters
    ----------
    hidden_dim, subgraph_layers, global_layers, num_heads : VectorNet and RSSM sizes.
    history_stride : VectorNet reads every n-th observed step (1 = all 40 at 10 Hz).
    model_dt_s : RSSM step (0.1, 0.2 or 0.5 s; 0.1 is the paper's best, Table I); sequence_length : T teacher
        steps (2 or 4).
    horizon_s : dream horizon (3 or 6 s); ``fit`` needs the data's ``horizon_s`` equal, evaluation at most this
        (:func:`vrd_lightning.forecasting.check_model_fits_data`, which the CLI runs before reading data).
    num_candidates, num_targets : TNT's N and M.
    interaction : ``"attention"`` (agents attend to each other in the transition) or ``"none"``.
    schedule : ``"alternate"`` open-loop and dream phases, or ``"open_loop_only"`` (the paper's control).
    alternate_every_n_steps : phase length in optimizer steps; open_loop_warmup_epochs : open loop only before.
    loss_agents : ``"dynamic"`` (the paper's "all dynamic objects") or ``"all"`` kept tracks, STATIC and
        BACKGROUND included: the agents the kinematic reconstruction and the dream losses cover.
    weight_* : loss weights.
    eval_num_worlds : K values scored in validation/test, e.g. ``[1, 6]``; each in 1..``num_targets``.
    compile : wrap the world model's training objectives in ``torch.compile`` (CUDA runs; off in CPU tests).
    """

    def __init__(
        self,
        # The model's settings default to VRDConfig's, their one definition.
        hidden_dim: int = VRDConfig.hidden_dim,
        subgraph_layers: int = VRDConfig.subgraph_layers,
        global_layers: int = VRDConfig.global_layers,
        num_heads: int = VRDConfig.num_heads,
        history_stride: int = VRDConfig.history_stride,
        model_dt_s: float = VRDConfig.model_dt_s,
        horizon_s: float = VRDConfig.horizon_s,
        sequence_length: int = VRDConfig.sequence_length,
        num_candidates: int = VRDConfig.num_candidates,
        candidate_stride: int = VRDConfig.candidate_stride,
        max_target_distance_m: float = VRDConfig.max_target_distance_m,
        num_targets: int = VRDConfig.num_targets,
        interaction: str = VRDConfig.interaction,
        score_temperature_m: float = VRDConfig.score_temperature_m,
        schedule: str = "alternate",
        alternate_every_n_steps: int = 1,
        open_loop_warmup_epochs: int = 0,
        loss_agents: str = "dynamic",
        learning_rate: float = 1e-3,
        weight_decay: float = 1e-4,
        weight_target: float = 1.0,
        weight_offset: float = 1.0,
        weight_trajectory: float = 1.0,
        weight_score: float = 1.0,
        weight_kinematic: float = 1.0,
        weight_world_model: float = 1.0,
        weight_dream_position: float = 1.0,
        weight_dream_kinematic: float = 1.0,
        eval_num_worlds: list[int] = [1],  # noqa: B006 (jsonargparse shows the default)
        compile: bool = False,
    ):
        super().__init__(eval_num_worlds=tuple(eval_num_worlds))
        if schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
        if alternate_every_n_steps < 1:
            raise ValueError("alternate_every_n_steps must be at least 1")
        if not eval_num_worlds or not all(1 <= k <= num_targets for k in eval_num_worlds):
            raise ValueError(f"eval_num_worlds must be in 1..num_targets ({num_targets}), got {list(eval_num_worlds)}")
        if loss_agents not in LOSS_AGENTS:
            raise ValueError(f"loss_agents must be one of {LOSS_AGENTS}, got {loss_agents!r}")
        self.save_hyperparameters()
        self.config = VRDConfig(
            hidden_dim=hidden_dim,
            subgraph_layers=subgraph_layers,
            global_layers=global_layers,
            num_heads=num_heads,
            history_stride=history_stride,
            model_dt_s=model_dt_s,
            horizon_s=horizon_s,
            sequence_length=sequence_length,
            num_candidates=num_candidates,
            candidate_stride=candidate_stride,
            max_target_distance_m=max_target_distance_m,
            num_targets=num_targets,
            interaction=interaction,
            score_temperature_m=score_temperature_m,
        )
        self.model = VRDModel(self.config)
        # The objectives, compiled or not; the module's parameters (and checkpoint keys) are the model's either way.
        self._objectives = {OPEN_LOOP: self.model.open_loop_losses, DREAM: self.model.dream_losses}
        if compile:
            self._objectives = {name: torch.compile(fn, dynamic=True) for name, fn in self._objectives.items()}
        self.loss_weights = {
            "target": weight_target,
            "offset": weight_offset,
            "trajectory": weight_trajectory,
            "score": weight_score,
            "kinematic": weight_kinematic,
            "world_model": weight_world_model,
            "dream_position": weight_dream_position,
            "dream_kinematic": weight_dream_kinematic,
        }

    @property
    def horizon_s(self) -> float:
        return self.config.horizon_s

    @property
    def max_num_worlds(self) -> int:
        return self.config.num_targets

    def phase(self, step: int | None = None, epoch: int | None = None) -> str:
        """Which phase an optimizer step belongs to; a function of the step and epoch, so resuming restores it."""
        step = self.global_step if step is None else step
        epoch = self.current_epoch if epoch is None else epoch
        hp = self.hparams
        if hp.schedule == "open_loop_only" or epoch < hp.open_loop_warmup_epochs:
            return OPEN_LOOP
        return OPEN_LOOP if (step // hp.alternate_every_n_steps) % 2 == 0 else DREAM

    def training_step(self, batch: SceneBatch, batch_idx: int) -> torch.Tensor:
        phase = self.phase()
        if batch.num_future_steps < self.config.horizon_steps:
            raise ValueError(
                f"the data's horizon ({batch.num_future_steps / 10:g} s) is shorter than the model's "
                f"({self.config.horizon_s:g} s); set --model.init_args.horizon_s to match --data.init_args.horizon_s"
            )
        # No host sync in this step: no .item(), no branch on a tensor's value (the phase is the step count's).
        losses = self._objectives[phase](batch, self.hparams.loss_agents)
        total = sum(self.loss_weights[name] * value for name, value in losses.items())
        size = batch.batch_size
        for name, value in losses.items():
            self.log(f"train/{name}", value, batch_size=size)
        self.log(f"train/loss_{phase}", total, batch_size=size, prog_bar=True)
        # A device-side constant (a fill, not a host-to-device copy, which would wait for the queued kernels).
        flag = torch.ones_like(total) if phase == DREAM else torch.zeros_like(total)
        self.log("train/phase_is_dream", flag.detach(), batch_size=size)
        return total

    def forecast(self, batch: SceneBatch, num_worlds: int = 1) -> Forecast:
        horizon = min(batch.num_future_steps, self.config.horizon_steps)
        if batch.num_future_steps > self.config.horizon_steps:
            raise ValueError(
                f"the model dreams {self.config.horizon_s:g} s but the data asks for {batch.num_future_steps / 10:g} s"
            )
        trajectories, probabilities = self.model.forecast(scene_inputs(batch), num_worlds)
        return Forecast(trajectories[:, :, :, :horizon], probabilities)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["vrd_phase"] = {"phase": self.phase(), "global_step": self.global_step}

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        """Stretch the checkpoint's one-cycle LR schedule to this fit's budget where that is longer (``--ckpt_path
        last`` with a raised ``--trainer.max_epochs`` or ``max_steps``): OneCycleLR refuses to step past the total it
        was built with, so the resumed run died there. The step reached and the learning rates are the checkpoint's;
        the schedule's length and phases are this budget's (what a fresh run of it would follow)."""
        from lightning.pytorch.trainer.states import TrainerFn

        states = checkpoint.get("lr_schedulers") or []
        if not states or self._trainer is None or self.trainer.state.fn != TrainerFn.FITTING:
            return
        fresh = self.configure_optimizers()["lr_scheduler"]["scheduler"].state_dict()
        for state in states:
            if "_schedule_phases" in state and state.get("total_steps", 0) < fresh["total_steps"]:
                state.update(total_steps=fresh["total_steps"], _schedule_phases=fresh["_schedule_phases"])

    def configure_optimizers(self):
        optimizer = torch.optim.AdamW(
            self.parameters(), lr=self.hparams.learning_rate, weight_decay=self.hparams.weight_decay
        )
        total = max(int(self.trainer.estimated_stepping_batches if self.trainer is not None else 1000), 1)
        # OneCycleLR divides by its warm-up's end step, pct_start * total - 1: zero at 10 steps, a ZeroDivisionError
        # (`vrd fit --trainer.max_steps 10`); there the warm-up is two steps.
        pct_start = 0.1 if 0.1 * total != 1 else 2 / total
        scheduler = torch.optim.lr_scheduler.OneCycleLR(
            optimizer, max_lr=self.hparams.learning_rate, total_steps=total, pct_start=pct_start
        )
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}
