"""The LightningModule side every forecaster shares: evaluation with the multi-world metrics, and prediction."""

from __future__ import annotations

from dataclasses import dataclass

import lightning.pytorch as pl
import torch
from torch import nn

from datamodules.batch import SceneBatch
from vrd_lightning.metrics import MultiWorldMetrics, horizon_label, scored_horizons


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
        #: Worlds per scene that ``predict`` writes (``vrd predict --predict_num_worlds``).
        self.predict_num_worlds = 1

    def forecast(self, batch: SceneBatch, num_worlds: int = 1) -> Forecast:
        raise NotImplementedError

    # --- evaluation --------------------------------------------------------------------------------------------
    def _stage_metrics(self, stage: str, num_future_steps: int) -> dict[str, MultiWorldMetrics]:
        out = {}
        for k in self.eval_num_worlds:
            for steps in scored_horizons(num_future_steps):
                key = f"{stage}_{k}_{steps}"
                if key not in self.metrics:
                    self.metrics[key] = MultiWorldMetrics(steps).to(self.device)
                out[key] = self.metrics[key]
        return out

    def _evaluate(self, batch: SceneBatch, stage: str) -> None:
        if not bool(batch.has_future.all()):
            raise ValueError(
                f"scenes {[s for s, f in zip(batch.scenario_id, batch.has_future.tolist()) if not f][:3]} have no "
                f"ground truth and cannot be scored; use `vrd predict` for them"
            )
        forecasts = {k: self.forecast(batch, num_worlds=k) for k in self.eval_num_worlds}
        truth = batch.agent_future[..., :2]
        for key, metric in self._stage_metrics(stage, batch.num_future_steps).items():
            k = int(key.split("_")[1])
            metric.update(forecasts[k].trajectories, truth, batch.scored_mask)

    def _log_metrics(self, stage: str) -> dict[str, float]:
        results: dict[str, float] = {}
        for key, metric in self.metrics.items():
            if not key.startswith(f"{stage}_") or not metric.update_called:
                continue
            _, k, steps = key.split("_")
            values = metric.compute()
            for name in ("minADE", "minFDE", "actorMR"):
                results[metric_key(name, int(k), int(steps))] = float(values[name])
            results["num_scenarios"] = int(values["num_scenarios"])
            results["num_scored_agents"] = int(values["num_scored_agents"])
            metric.reset()
        for name, value in results.items():
            if not name.startswith("num_"):
                self.log(f"{stage}/{name}", value, prog_bar=name.startswith("minFDE1"), sync_dist=False)
        return results

    def validation_step(self, batch: SceneBatch, batch_idx: int) -> None:
        self._evaluate(batch, "val")

    def on_validation_epoch_end(self) -> None:
        self._log_metrics("val")

    def test_step(self, batch: SceneBatch, batch_idx: int) -> None:
        self._evaluate(batch, "test")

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
