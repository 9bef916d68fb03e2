"""TNT, the ego's open-loop planner: target candidates on lanes, target scores and offsets, trajectories, scorer."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from datamodules.vocabulary import PolylineType
from vrd_lightning.model.layers import MLP, NEG_LARGE
from vrd_lightning.model.vectornet import POSITION_SCALE, rotate

#: Cost given to points that cannot be candidates; anything above half of it is masked out.
FAR = 1e6


def sample_target_candidates(
    map_points: torch.Tensor,
    map_point_mask: torch.Tensor,
    map_type: torch.Tensor,
    map_mask: torch.Tensor,
    origin: torch.Tensor,
    num_candidates: int,
    stride: int,
    max_distance: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``num_candidates`` lane-centerline points nearest to ``origin``, taking every ``stride``-th point.

    Parameters
    ----------
    map_points : (B, P, L, 2); map_point_mask (B, P, L); map_type, map_mask (B, P).
    origin : (B, 2) where the ego stands.

    Returns
    -------
    candidates : (B, N, 2) points in the scene frame, nearest first.
    mask : (B, N) bool, False for padding (fewer centerline points than N within ``max_distance``).
    """
    points = map_points[:, :, ::stride]
    valid = map_point_mask[:, :, ::stride] & (map_mask & (map_type == int(PolylineType.LANE_CENTERLINE)))[..., None]
    points = points.reshape(points.shape[0], -1, 2)
    valid = valid.reshape(valid.shape[0], -1)
    distance = torch.linalg.norm(points - origin[:, None, :], dim=-1)
    cost = torch.where(valid & (distance <= max_distance), distance, torch.full_like(distance, FAR))
    # Padding guarantees at least N entries, so top-k has a constant k whatever the map size.
    pad_points = origin[:, None, :].expand(-1, num_candidates, -1)
    cost = torch.cat([cost, torch.full_like(cost[:, :1], FAR).expand(-1, num_candidates)], dim=1)
    points = torch.cat([points, pad_points], dim=1)
    index = smallest_first(cost, num_candidates)
    candidates = torch.gather(points, 1, index[..., None].expand(-1, -1, 2))
    return candidates, torch.gather(cost, 1, index) < FAR / 2


def smallest_first(cost: torch.Tensor, k: int) -> torch.Tensor:
    """(B, k) indices of each row's ``k`` smallest costs, smallest first, equal costs by their index.

    ``torch.topk`` leaves the order of equal values unspecified (on a CPU it is not by index), while ONNX's TopK
    puts the lower index first. On straight lanes of one width (highD) the lanes either side of the ego give
    centerline points at equal distances, and which of a tied pair became the last candidate differed between `vrd
    predict` and the export by 0.2 m in the forecast (``tests/test_parity_datasets.py``). Here no op is left to
    order ties: the k-th cost (a value, whatever the order of ties), the costs below it and the first of those equal
    to it by index, ordered by (cost, index) by counting; torch and onnxruntime give the same indices.
    """
    kth = torch.topk(cost, k, dim=1, largest=False).values[:, -1:]
    tied = cost == kth
    room = k - (cost < kth).sum(dim=1, keepdim=True)
    chosen = (cost < kth) | (tied & (torch.cumsum(tied.to(torch.int64), dim=1) <= room))
    # Exactly k chosen per row; in index order (distinct keys, so no ties for topk to order; float32 whatever the
    # cost's dtype, which holds every index of a row below 2^24 exactly).
    position = torch.arange(cost.shape[1], 0, -1, device=cost.device, dtype=torch.float32)
    by_index = torch.topk(torch.where(chosen, position, torch.zeros_like(position)), k, dim=1).indices
    chosen_cost = torch.gather(cost, 1, by_index)
    # Each one's rank in (cost, index) order: the chosen before it in that order (distinct ranks).
    earlier = torch.arange(k, device=cost.device)
    before = (chosen_cost[:, None, :] < chosen_cost[:, :, None]) | (
        (chosen_cost[:, None, :] == chosen_cost[:, :, None]) & (earlier[None, None, :] < earlier[None, :, None])
    )
    rank = before.sum(dim=-1).to(torch.float32)
    return torch.gather(by_index, 1, torch.topk(-rank, k, dim=1).indices)


class TNTPlanner(nn.Module):
    """Target prediction (softmax score u, offsets v), a trajectory MLP per target, and a max-entropy scorer φ.

    Every position the planner sees or emits is in the ego's current frame: the same net replans from any step.
    """

    def __init__(self, latent_dim: int, hidden_dim: int, num_plan_steps: int):
        super().__init__()
        self.num_plan_steps = num_plan_steps
        self.target_score = MLP(latent_dim + 2, hidden_dim, 1, num_layers=3)
        self.target_offset = MLP(latent_dim + 2, hidden_dim, 2, num_layers=3)
        self.trajectory = MLP(latent_dim + 3, hidden_dim * 2, num_plan_steps * 2, num_layers=3)
        self.scorer = MLP(latent_dim + num_plan_steps * 2, hidden_dim, 1, num_layers=3)

    def score_targets(
        self, z_ego: torch.Tensor, candidates_local: torch.Tensor, candidate_mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Log-softmax scores (B, N) and offsets (B, N, 2) in metres, of candidates in the ego frame."""
        inputs = torch.cat([z_ego[:, None].expand(-1, candidates_local.shape[1], -1), candidates_local / POSITION_SCALE], -1)
        logits = self.target_score(inputs).squeeze(-1).float()  # the softmax in fp32 under mixed precision
        logits = torch.where(candidate_mask, logits, torch.full_like(logits, NEG_LARGE))
        return torch.log_softmax(logits, dim=-1), self.target_offset(inputs)

    def plan(self, z_ego: torch.Tensor, targets_local: torch.Tensor, remaining: torch.Tensor) -> torch.Tensor:
        """Trajectories (B, M, S, 2) in the ego frame, one per target (B, M, 2); ``remaining`` (B,) in [0, 1].

        ``remaining`` is the share of the horizon still to go: a replan from step k of the dream asks for the
        target to be reached in fewer steps. Point ``i`` is the position ``i + 1`` model steps ahead.
        """
        out = self.trajectory(self._trajectory_inputs(z_ego, targets_local, remaining))
        return out.reshape(z_ego.shape[0], targets_local.shape[1], self.num_plan_steps, 2) * POSITION_SCALE

    def plan_first_point(
        self, z_ego: torch.Tensor, targets_local: torch.Tensor, remaining: torch.Tensor
    ) -> torch.Tensor:
        """``plan(...)[:, :, 0]`` (B, M, 2), the first point only: what a replan in the dream uses.

        The trajectory MLP's last layer is evaluated for the first point's two outputs alone, instead of all S.
        """
        *hidden_layers, last = self.trajectory.net
        hidden = self._trajectory_inputs(z_ego, targets_local, remaining)
        for layer in hidden_layers:
            hidden = layer(hidden)
        return F.linear(hidden, last.weight[:2], last.bias[:2]) * POSITION_SCALE

    @staticmethod
    def _trajectory_inputs(z_ego: torch.Tensor, targets_local: torch.Tensor, remaining: torch.Tensor) -> torch.Tensor:
        m = targets_local.shape[1]
        return torch.cat(
            [
                z_ego[:, None].expand(-1, m, -1),
                targets_local / POSITION_SCALE,
                remaining[:, None, None].expand(-1, m, 1),
            ],
            dim=-1,
        )

    def score_trajectories(self, z_ego: torch.Tensor, trajectories: torch.Tensor) -> torch.Tensor:
        """φ: log-softmax (B, M) over the trajectories."""
        m = trajectories.shape[1]
        inputs = torch.cat([z_ego[:, None].expand(-1, m, -1), trajectories.flatten(2) / POSITION_SCALE], dim=-1)
        return torch.log_softmax(self.scorer(inputs).squeeze(-1).float(), dim=-1)  # fp32 under mixed precision


def to_local(points: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """Scene-frame points (B, ..., 2) into the frame of ``pose`` (B, 4: x, y, yaw, v)."""
    shape = [pose.shape[0]] + [1] * (points.dim() - 2)
    cos, sin = torch.cos(pose[:, 2]).reshape(shape), torch.sin(pose[:, 2]).reshape(shape)
    return rotate(points - pose[:, :2].reshape(shape + [2]), cos, -sin)


def to_scene(points: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`to_local`."""
    shape = [pose.shape[0]] + [1] * (points.dim() - 2)
    cos, sin = torch.cos(pose[:, 2]).reshape(shape), torch.sin(pose[:, 2]).reshape(shape)
    return rotate(points, cos, sin) + pose[:, :2].reshape(shape + [2])


def max_displacement_target(trajectories: torch.Tensor, truth: torch.Tensor, mask: torch.Tensor, temperature: float):
    """TNT's scorer target: softmax of minus each trajectory's largest pointwise distance to the truth.

    trajectories (B, M, S, 2), truth (B, S, 2), mask (B, S) -> (B, M) probabilities.
    """
    distance = torch.linalg.norm(trajectories - truth[:, None], dim=-1)
    distance = torch.where(mask[:, None], distance, torch.zeros_like(distance))
    return torch.softmax(-distance.amax(dim=-1) / temperature, dim=-1)
