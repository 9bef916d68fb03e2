"""Argoverse 2 multi-world metrics (avgMinADE, avgMinFDE, actorMR) as torchmetrics, so DDP reduces them."""

from __future__ import annotations

import torch
from torchmetrics import Metric


class MultiWorldMetrics(Metric):
    """Scene-level forecasting metrics over ``K`` joint worlds, as Argoverse 2 defines them.

    For each scene, each world's mean FDE over the scored agents is computed, and the world with the lowest one is
    the scene's best world. ``minADE`` and ``minFDE`` are that world's mean ADE and FDE over the scored agents,
    averaged over scenes; ``actorMR`` pools the scored agents of all scenes and counts those whose final error in
    the best world exceeds ``miss_threshold_m``. With ``K = 1`` these are the paper's minADE1, minFDE1, actorMR1.

    Scenes without a scored agent are left out of every average.

    Parameters
    ----------
    num_steps : horizon prefix to score, in 10 Hz steps (30 for 3 s, 60 for 6 s).
    miss_threshold_m : a miss is a final error above this, in metres (2 m in Argoverse 2).
    """

    full_state_update = False

    def __init__(self, num_steps: int, miss_threshold_m: float = 2.0):
        super().__init__()
        self.num_steps = num_steps
        self.miss_threshold_m = miss_threshold_m
        for name in ("sum_ade", "sum_fde", "num_scenes", "num_misses", "num_agents"):
            self.add_state(name, default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, forecasts: torch.Tensor, ground_truth: torch.Tensor, scored_mask: torch.Tensor) -> None:
        """Add a batch.

        Parameters
        ----------
        forecasts : (B, K, A, H, 2) joint worlds, in any frame shared with the ground truth.
        ground_truth : (B, A, H, 2)
        scored_mask : (B, A) bool; scored agents must have ground truth at every scored step.
        """
        if forecasts.dim() != 5 or forecasts.shape[-1] != 2:
            raise ValueError(f"forecasts must be (B, K, A, H, 2), got {tuple(forecasts.shape)}")
        steps = self.num_steps
        if forecasts.shape[3] < steps or ground_truth.shape[2] < steps:
            raise ValueError(f"need {steps} steps, got forecasts {forecasts.shape[3]}, truth {ground_truth.shape[2]}")
        errors = torch.linalg.norm(
            forecasts[:, :, :, :steps].double() - ground_truth[:, None, :, :steps].double(), dim=-1
        )  # (B, K, A, steps)
        scored = scored_mask[:, None, :].to(errors.dtype)
        num_scored = scored_mask.sum(-1).to(errors.dtype)  # (B,)
        has_scored = num_scored > 0
        denominator = num_scored.clamp(min=1)[:, None]
        world_ade = (errors.mean(-1) * scored).sum(-1) / denominator  # (B, K)
        final = errors[..., -1]  # (B, K, A)
        world_fde = (final * scored).sum(-1) / denominator
        best = world_fde.argmin(dim=1)  # (B,)
        rows = torch.arange(best.shape[0], device=best.device)
        self.sum_ade += world_ade[rows, best][has_scored].sum()
        self.sum_fde += world_fde[rows, best][has_scored].sum()
        self.num_scenes += has_scored.sum()
        best_final = final[rows, best]  # (B, A)
        self.num_misses += ((best_final > self.miss_threshold_m) & scored_mask).sum()
        self.num_agents += scored_mask.sum()

    def compute(self) -> dict[str, torch.Tensor]:
        scenes = self.num_scenes.clamp(min=1)
        return {
            "minADE": self.sum_ade / scenes,
            "minFDE": self.sum_fde / scenes,
            "actorMR": self.num_misses / self.num_agents.clamp(min=1),
            "num_scenarios": self.num_scenes,
            "num_scored_agents": self.num_agents,
        }


def horizon_label(num_steps: int) -> str:
    """``30`` -> ``"3s"``; ``25`` -> ``"2.5s"``."""
    seconds = num_steps / 10
    return f"{seconds:g}s"


def scored_horizons(num_future_steps: int) -> list[int]:
    """The horizons reported for a dataset horizon: 3 s always (when it fits), and the full horizon."""
    steps = [s for s in (30,) if s < num_future_steps]
    return steps + [num_future_steps]
