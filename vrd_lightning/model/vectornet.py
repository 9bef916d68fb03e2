"""The representation model g: VectorNet over agent histories and map polylines, giving the latent world z_t."""

from __future__ import annotations

import torch
from torch import nn

from datamodules.vocabulary import NUM_AGENT_TYPES, NUM_POLYLINE_TYPES
from vrd_lightning.model.layers import MLP, AttentionBlock, PolylineSubgraph

#: Metres per unit of the position features: keeps inputs near [-1, 1] over the 150 m map radius.
POSITION_SCALE = 50.0
SPEED_SCALE = 10.0
AGENT_VECTOR_FEATURES = 10
MAP_VECTOR_FEATURES = 5


def rotate(xy: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate (..., 2) by the angle whose cosine and sine broadcast against ``xy[..., 0]``."""
    x, y = xy[..., 0], xy[..., 1]
    return torch.stack([cos * x - sin * y, sin * x + cos * y], dim=-1)


def reference_pose(history: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Each agent's last observed row of ``history`` (B, A, T, 5) -> (B, A, 5), and whether it has one."""
    steps = torch.arange(1, history.shape[2] + 1, device=history.device)
    last = (mask.to(steps.dtype) * steps).argmax(dim=-1)  # (B, A)
    index = last[..., None, None].expand(-1, -1, 1, history.shape[-1])
    observed = mask.any(dim=-1)
    pose = torch.gather(history, 2, index).squeeze(2)
    # An agent never observed (padding) gets the zero pose, not whatever its first slot holds.
    return torch.where(observed[..., None], pose, torch.zeros_like(pose)), observed


def agent_vectors(history: torch.Tensor, mask: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """History features in each agent's own frame (its last observed pose): what the subgraph sees.

    Every feature of a step depends on observed steps only: ``step`` (the displacement from the previous slot) is
    zero where that slot is unobserved (an agent's first observed step, or the first after a gap), rather than
    taken against whatever the padding holds.
    """
    cos, sin = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    rel = rotate(history[..., :2] - pose[..., None, :2], cos[..., None], -sin[..., None])
    step = rel[..., 1:, :] - rel[..., :-1, :]
    step = torch.where(mask[..., :-1, None], step, torch.zeros_like(step))
    step = torch.cat([torch.zeros_like(rel[..., :1, :]), step], dim=-2)
    dheading = history[..., 2] - pose[..., None, 2]
    vel = rotate(history[..., 3:5], cos[..., None], -sin[..., None])
    num_steps = history.shape[2]
    time = torch.linspace(-1.0, 0.0, num_steps, device=history.device).expand_as(dheading)
    features = torch.cat(
        [
            rel / POSITION_SCALE,
            step,
            torch.cos(dheading)[..., None],
            torch.sin(dheading)[..., None],
            vel / SPEED_SCALE,
            mask[..., None].to(history.dtype),
            time[..., None],
        ],
        dim=-1,
    )
    return torch.where(mask[..., None], features, torch.zeros_like(features))


def map_vectors(points: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, P, L, 2) polyline points -> (B, P, L, 5) position, direction to the next point, validity."""
    direction = torch.cat([points[..., 1:, :] - points[..., :-1, :], torch.zeros_like(points[..., :1, :])], dim=-2)
    next_valid = torch.cat([mask[..., 1:], torch.zeros_like(mask[..., :1])], dim=-1)
    direction = torch.where((mask & next_valid)[..., None], direction, torch.zeros_like(direction))
    features = torch.cat([points / POSITION_SCALE, direction, mask[..., None].to(points.dtype)], dim=-1)
    return torch.where(mask[..., None], features, torch.zeros_like(features))


def pose_features(pose: torch.Tensor) -> torch.Tensor:
    """(…, 5) x, y, heading, vx, vy -> (…, 5) scaled position, heading on the circle, speed."""
    speed = torch.sqrt(pose[..., 3] ** 2 + pose[..., 4] ** 2 + 1e-12)
    return torch.stack(
        [
            pose[..., 0] / POSITION_SCALE,
            pose[..., 1] / POSITION_SCALE,
            torch.cos(pose[..., 2]),
            torch.sin(pose[..., 2]),
            speed / SPEED_SCALE,
        ],
        dim=-1,
    )


class VectorNetEncoder(nn.Module):
    """Polyline subgraphs for agents and map, then a global self-attention graph over all polylines.

    Agents' histories are encoded in each agent's own frame, and their pose in the scene frame is added back as an
    embedding: the same manoeuvre anywhere in the scene gives the same shape feature.
    """

    #: The ONNX export traces the global graph with fused attention nodes (False: the blocks' own ops, for
    #: ``bench_inference.py``'s lever).
    export_fused_attention = True

    def __init__(self, hidden_dim: int, subgraph_layers: int, global_layers: int, num_heads: int, history_stride: int):
        super().__init__()
        if history_stride < 1:
            raise ValueError(f"history_stride must be at least 1, got {history_stride}")
        self.hidden_dim = hidden_dim
        self.history_stride = history_stride
        self.agent_subgraph = PolylineSubgraph(AGENT_VECTOR_FEATURES, hidden_dim, subgraph_layers)
        self.map_subgraph = PolylineSubgraph(MAP_VECTOR_FEATURES, hidden_dim, subgraph_layers)
        self.agent_type_embedding = nn.Embedding(NUM_AGENT_TYPES, hidden_dim)
        self.map_type_embedding = nn.Embedding(NUM_POLYLINE_TYPES, hidden_dim)
        self.pose_embedding = MLP(5, hidden_dim, hidden_dim, num_layers=2)
        self.global_graph = nn.ModuleList(AttentionBlock(hidden_dim, num_heads) for _ in range(global_layers))
        self.out_norm = nn.LayerNorm(hidden_dim)

    def encode_map(self, map_points: torch.Tensor, map_point_mask: torch.Tensor, map_type: torch.Tensor) -> torch.Tensor:
        """(B, P, D) map polyline tokens; static, so sliding windows of one scene share them."""
        tokens = self.map_subgraph(map_vectors(map_points, map_point_mask), map_point_mask)
        return tokens + self.map_type_embedding(map_type)

    def forward(
        self,
        agent_history: torch.Tensor,
        agent_history_mask: torch.Tensor,
        agent_type: torch.Tensor,
        map_tokens: torch.Tensor,
        map_mask: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Latent world ``z`` for agents (B, A, D) and map polylines (B, P, D)."""
        pose, observed = reference_pose(agent_history, agent_history_mask)
        if self.history_stride > 1:
            # Every stride-th step, ending at the present: a coarser history costs a fraction to encode.
            offset = (agent_history.shape[2] - 1) % self.history_stride
            agent_history = agent_history[:, :, offset :: self.history_stride]
            agent_history_mask = agent_history_mask[:, :, offset :: self.history_stride]
        vectors = agent_vectors(agent_history, agent_history_mask, pose)
        agent_tokens = self.agent_subgraph(vectors, agent_history_mask)
        agent_tokens = agent_tokens + self.agent_type_embedding(agent_type) + self.pose_embedding(pose_features(pose))
        tokens = torch.cat([agent_tokens, map_tokens], dim=1)
        key_mask = torch.cat([observed, map_mask], dim=1)
        if torch.onnx.is_in_onnx_export() and self.export_fused_attention:
            # The exported graph: each block's attention as one fused node, its linear layers on (B N, D) rows.
            from vrd_lightning.model.inference_step import attention_block_rows

            b, n, d = tokens.shape
            rows = tokens.reshape(b * n, d)
            for block in self.global_graph:
                rows = attention_block_rows(block, rows, key_mask)
            tokens = rows.reshape(b, n, d)
        else:
            for block in self.global_graph:
                tokens = block(tokens, key_mask)
        tokens = self.out_norm(tokens)
        num_agents = agent_history.shape[1]
        return tokens[:, :num_agents], tokens[:, num_agents:]
