"""The LightningModule side every forecaster shares: evaluation with the multi-world metrics, and prediction."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import lightning.pytorch as pl
import torch
from torch import nn

from datamodules.batch import SceneBatch
from datamodules.vocabulary import ROAD_VEHICLE_TYPES
from vrd_lightning.metrics import MultiWorldMetrics, OffRoadRate, OverlapRate, horizon_label, scored_horizons

#: The consistency rates, scored on the most probable world (K = 1) at each reported horizon.
RATE_METRICS = {"overlapRate": OverlapRate, "offRoadRate": OffRoadRate}


@dataclass
class Forecast:
    """Joint forecasts of every agent of a batch, in the scene frame.

    Attributes
    ----------
    trajectories : (B, K, A, H, 2) x, y at 10 Hz after the present, for ``K`` joint worlds.
    probabilities : (B, K) world probabilities, summing to 1 per scene, best first.
    """

    trajectories: torch.Tensor
    probabilities: torch.Tensor


def metric_key(name: str, num_worlds: int, num_steps: int) -> str:
    """``("minFDE", 1, 60)`` -> ``"minFDE1_6s"``; with six worlds, Argoverse 2's ``avgMinFDE6_6s``."""
    if num_worlds > 1 and name in ("minADE", "minFDE"):
        name = "avg" + name[0].upper() + name[1:]
    return f"{name}{num_worlds}_{horizon_label(num_steps)}"


def check_model_fits_data(model, datamodule, subcommand: str) -> None:
    """Refuse a model whose horizon the data contradicts, before any data is read.

    ``fit`` needs the two horizons equal (the training losses cover the model's horizon, and validation forecasts
    the data's); ``validate``, ``test`` and ``predict`` need the data's horizon at most the model's (a 6 s model is
    scored on its first 3 s).

    Raises
    ------
    SettingsError
        Naming both settings and their values.
    """
    from datamodules.errors import SettingsError

    model_s, data_s = model.horizon_s, getattr(datamodule, "horizon_s", None)
    if model_s is None or data_s is None:
        return  # a model that forecasts any horizon (constant velocity), or a DataModule of its own kind
    model_steps, data_steps = round(model_s * 10), round(data_s * 10)
    data_flag = horizon_flag(datamodule)
    if subcommand == "fit" and model_steps != data_steps:
        raise SettingsError(
            f"--model.horizon_s is {model_s:g} but {data_flag} is {data_s:g}: `vrd fit` needs them equal"
        )
    if data_steps > model_steps:
        raise SettingsError(
            f"{data_flag} is {data_s:g} but the model (--model.horizon_s) forecasts {model_s:g} s: the data's "
            f"horizon must be at most the model's"
        )


def horizon_flag(datamodule) -> str:
    """The flag(s) that set ``datamodule``'s horizon, for messages: ``--data.horizon_s``, or a mixture's datasets'
    (:meth:`~datamodules.base.SceneDataModule.setting_flag`)."""
    setting_flag = getattr(datamodule, "setting_flag", None)
    return setting_flag("horizon_s") if setting_flag is not None else "--data.horizon_s"


def check_predict_num_worlds(model, num_worlds: int) -> None:
    """Refuse ``--predict_num_worlds`` outside 1 to the model's :attr:`ForecastModule.max_num_worlds`.

    Raises
    ------
    SettingsError
        Naming the setting, its value and the range.
    """
    from datamodules.errors import SettingsError

    most = model.max_num_worlds
    if num_worlds < 1 or (most is not None and num_worlds > most):
        bound = f"1 to {most} (the model's --model.num_targets)" if most is not None else "at least 1"
        raise SettingsError(f"--predict_num_worlds is {num_worlds}, but must be {bound}")


def warn_on_nothing_scored(stage: str, results: dict[str, float]) -> None:
    """Warn, naming them, that the error metrics of an evaluation without a scored agent are NaN.

    A validation split whose scenes have no scored agent (none scored, or none with ground truth at every scored
    step) measures nothing: its ``minADE``, ``minFDE`` and ``actorMR`` are NaN, and a checkpoint monitoring one of
    them ranks that epoch below every measured one.
    """
    for count_key, count in results.items():
        group, _, name = count_key.rpartition("/")  # group: "" for one dataset, else the dataset's name
        if name != "num_scored_agents" or count > 0:
            continue
        nan_keys = [key for key, value in results.items() if key.rpartition("/")[0] == group and value != value]
        where = f" of {group}" if group else ""
        warnings.warn(f"{stage}: no scored agent in the scenes{where}, so {', '.join(nan_keys)} are NaN (nothing to "
                      f"score); a checkpoint monitoring one ranks this epoch last", UserWarning, stacklevel=3)


class ForecastModule(pl.LightningModule):
    """Base of every forecaster: subclasses implement :meth:`forecast`; this class scores and predicts.

    Parameters
    ----------
    eval_num_worlds : the ``K`` values scored in validation and test (``[1]`` is the paper's setting).
    """

    def __init__(self, eval_num_worlds: tuple[int, ...] | list[int] = (1,)):
        super().__init__()
        self.eval_num_worlds = tuple(int(k) for k in eval_num_worlds)
        self.metrics = nn.ModuleDict()
        self.test_results: dict[str, float] = {}
        #: The metrics of the last validation epoch (``vrd validate --metrics_out`` writes them).
        self.validation_results: dict[str, float] = {}
        #: Worlds per scene that ``predict`` writes (``vrd predict --predict_num_worlds``).
        self.predict_num_worlds = 1

    #: The horizon the model forecasts, in seconds; None for a model that forecasts any horizon the data asks for.
    horizon_s: float | None = None
    #: The most worlds a forecast can have; None for any number.
    max_num_worlds: int | None = None

    def forecast(self, batch: SceneBatch, num_worlds: int = 1) -> Forecast:
        raise NotImplementedError

    # --- evaluation --------------------------------------------------------------------------------------------
    def eval_group(self, dataloader_idx: int = 0) -> str:
        """The name of an evaluation dataloader's dataset: ``""`` for one dataset; the dataset's name under a
        :class:`datamodules.mixed.MixedDataModule` (its metrics are then prefixed with it)."""
        trainer = getattr(self, "_trainer", None)
        names = getattr(getattr(trainer, "datamodule", None), "eval_dataset_names", None)
        return names[dataloader_idx] if names else ""

    def _metric(self, key: str, factory) -> torch.nn.Module:
        if key not in self.metrics:
            self.metrics[key] = factory().to(self.device)
        return self.metrics[key]

    def _evaluate(self, batch: SceneBatch, stage: str, dataloader_idx: int = 0) -> None:
        if not bool(batch.has_future.all()):
            raise ValueError(
                f"scenes {[s for s, f in zip(batch.scenario_id, batch.has_future.tolist()) if not f][:3]} have no "
                f"ground truth and cannot be scored; use `vrd predict` for them"
            )
        group = self.eval_group(dataloader_idx)
        forecasts = {k: self.forecast(batch, num_worlds=k) for k in self.eval_num_worlds}
        truth = batch.agent_future[..., :2]
        # Metric keys: stage, dataset group, metric, worlds, steps, joined by "__" (ModuleDict keys cannot hold "/").
        for k in self.eval_num_worlds:
            for steps in scored_horizons(batch.num_future_steps):
                metric = self._metric(f"{stage}__{group}__multi__{k}__{steps}", lambda: MultiWorldMetrics(steps))
                metric.update(forecasts[k].trajectories, truth, batch.scored_mask, batch.agent_future_mask)
        world = forecasts[self.eval_num_worlds[0]].trajectories[:, 0]  # the most probable world
        present = batch.agent_history[:, :, -1]
        present_mask = batch.agent_history_mask[:, :, -1] & batch.agent_mask
        vehicles = batch.scored_mask & torch.isin(
            batch.agent_type, torch.tensor([int(t) for t in ROAD_VEHICLE_TYPES], device=batch.agent_type.device)
        )
        for steps in scored_horizons(batch.num_future_steps):
            overlap = self._metric(f"{stage}__{group}__overlapRate__1__{steps}", lambda: OverlapRate(steps))
            overlap.update(world, present, present_mask, batch.agent_size, batch.scored_mask)
            offroad = self._metric(f"{stage}__{group}__offRoadRate__1__{steps}", lambda: OffRoadRate(steps))
            offroad.update(world, vehicles, batch.drivable_points, batch.drivable_point_mask, batch.drivable_mask)

    def _log_metrics(self, stage: str) -> dict[str, float]:
        """Compute, log and reset a stage's metrics; keys as ``minFDE1_6s``, ``<dataset>/minFDE1_6s`` per group."""
        results: dict[str, float] = {}
        for key, metric in self.metrics.items():
            parts = key.split("__")
            if len(parts) != 5 or parts[0] != stage or not metric.update_called:
                continue
            _, group, kind, k, steps = parts
            prefix = f"{group}/" if group else ""
            values = metric.compute()
            if kind == "multi":
                for name in ("minADE", "minFDE", "actorMR"):
                    results[prefix + metric_key(name, int(k), int(steps))] = float(values[name])
                results[prefix + "num_scenarios"] = int(values["num_scenarios"])
                results[prefix + "num_scored_agents"] = int(values["num_scored_agents"])
                if values["num_nonfinite_agents"] > 0:  # a diverged model: say why minADE is inf
                    key = prefix + f"num_nonfinite_agents{k}_{horizon_label(int(steps))}"
                    results[key] = int(values["num_nonfinite_agents"])
                    warnings.warn(f"{stage}: {results[key]} scored agents have NaN or infinite forecasts in their "
                                  f"best of {k} world(s) at {horizon_label(int(steps))}", UserWarning, stacklevel=2)
            else:
                results[prefix + metric_key(kind, int(k), int(steps))] = float(values)
            metric.reset()
        warn_on_nothing_scored(stage, results)
        for name, value in results.items():
            # NaN too (nothing to score): a ModelCheckpoint or EarlyStopping monitoring a metric raises when it is
            # missing; a NaN ranks below every measured value in ModelCheckpoint.
            if not name.split("/")[-1].startswith("num_"):
                self.log(f"{stage}/{name}", value, prog_bar=name.startswith("minFDE1"), sync_dist=False)
        return results

    def validation_step(self, batch: SceneBatch, batch_idx: int, dataloader_idx: int = 0) -> None:
        self._evaluate(batch, "val", dataloader_idx)

    def on_validation_epoch_end(self) -> None:
        self.validation_results = self._log_metrics("val")

    def test_step(self, batch: SceneBatch, batch_idx: int, dataloader_idx: int = 0) -> None:
        self._evaluate(batch, "test", dataloader_idx)

    def on_test_epoch_end(self) -> None:
        self.test_results = self._log_metrics("test")

    # --- prediction --------------------------------------------------------------------------------------------
    def predict_step(self, batch: SceneBatch, batch_idx: int, dataloader_idx: int = 0) -> dict:
        """Forecasts in the dataset frame, with the ids that tie them to the input tracks."""
        forecast = self.forecast(batch, num_worlds=self.predict_num_worlds)
        trajectories = batch.to_dataset_frame(forecast.trajectories)
        return {
            "scenario_id": batch.scenario_id,
            "track_ids": batch.track_ids,
            "scored_mask": batch.scored_mask.cpu(),
            "trajectories": trajectories.cpu(),
            "probabilities": forecast.probabilities.double().cpu(),
        }


class ConstantVelocity(ForecastModule):
    """Every agent keeps its recorded velocity at the present step: the reference for every other model."""

    def __init__(self):
        super().__init__(eval_num_worlds=(1,))

    def forecast(self, batch: SceneBatch, num_worlds: int = 1) -> Forecast:
        present = batch.agent_history[:, :, -1]  # (B, A, 5)
        steps = torch.arange(1, batch.num_future_steps + 1, device=present.device, dtype=present.dtype) * 0.1
        trajectories = present[:, :, None, 0:2] + present[:, :, None, 3:5] * steps[None, None, :, None]
        probabilities = torch.ones(batch.batch_size, 1, device=present.device)
        return Forecast(trajectories[:, None], probabilities)

    def configure_optimizers(self):
        return None
