"""The deterministic RSSM: recurrent model f (a GRU cell) and transition predictor p, with the world-model loss."""

from __future__ import annotations

import torch
from torch import nn

from vrd_lightning.model.layers import MLP, AttentionBlock
from vrd_lightning.model.vectornet import POSITION_SCALE, SPEED_SCALE, rotate

#: Per-agent inputs besides z: its state, and the ego's action and position seen from the agent.
CONTEXT_FEATURES = 9
INTERACTIONS = ("attention", "none")


def transition_context(state: torch.Tensor, ego_state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """What each agent's transition sees besides its latent, in that agent's own frame.

    Parameters
    ----------
    state : (B, A, 4) x, y, yaw, v of every agent.
    ego_state : (B, 4) the ego's.
    action : (B, 2) the ego's planned displacement over the next model step, scene frame.
    """
    cos, sin = torch.cos(state[..., 2]), torch.sin(state[..., 2])
    ego_rel = rotate(ego_state[:, None, :2] - state[..., :2], cos, -sin)
    action_rel = rotate(action[:, None, :].expand_as(state[..., :2]), cos, -sin)
    return torch.cat(
        [
            state[..., :2] / POSITION_SCALE,
            cos[..., None],
            sin[..., None],
            state[..., 3:4] / SPEED_SCALE,
            ego_rel / POSITION_SCALE,
            action_rel,
        ],
        dim=-1,
    )


class RecurrentModel(nn.Module):
    """f: ``h_t = GRU(h_{t-1}, [z_{t-1}, a_{t-1}])`` per agent, the ego's action broadcast to every agent.

    With ``interaction="attention"`` one self-attention layer across the agents follows the GRU, so agents react to
    each other during the dream; ``"none"`` is the per-agent ablation.
    """

    def __init__(self, latent_dim: int, hidden_dim: int, interaction: str = "attention", num_heads: int = 4):
        super().__init__()
        if interaction not in INTERACTIONS:
            raise ValueError(f"interaction must be one of {INTERACTIONS}, got {interaction!r}")
        self.context = MLP(CONTEXT_FEATURES, hidden_dim, hidden_dim, num_layers=2)
        self.cell = nn.GRUCell(latent_dim + hidden_dim, hidden_dim)
        self.initial = nn.Linear(latent_dim, hidden_dim)
        self.interaction = AttentionBlock(hidden_dim, num_heads) if interaction == "attention" else None

    def initial_state(self, z: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.initial(z))

    def forward(
        self, h: torch.Tensor, z: torch.Tensor, context: torch.Tensor, agent_mask: torch.Tensor
    ) -> torch.Tensor:
        """h, z: (B, A, ·); context from :func:`transition_context`; agent_mask (B, A)."""
        b, a, _ = h.shape
        inputs = torch.cat([z, self.context(context)], dim=-1)
        h_next = self.cell(inputs.reshape(b * a, -1), h.reshape(b * a, -1)).reshape(b, a, -1)
        if self.interaction is not None:
            h_next = self.interaction(h_next, agent_mask)
        return h_next


class TransitionPredictor(nn.Module):
    """p: ``ẑ_t = p(h_t)``, a feed-forward net with a skip connection from its first layer to its last."""

    def __init__(self, hidden_dim: int, latent_dim: int):
        super().__init__()
        self.first = nn.Sequential(nn.Linear(hidden_dim, latent_dim), nn.ReLU())
        self.middle = nn.Sequential(nn.Linear(latent_dim, latent_dim), nn.LayerNorm(latent_dim), nn.ReLU())
        self.last = nn.Linear(latent_dim, latent_dim)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        first = self.first(h)
        return self.last(self.middle(first)) + first


def modified_cosine_loss(z_pred: torch.Tensor, z_target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``1 - z·ẑ / max(|z|², |ẑ|²)``, averaged over ``mask``; the target is detached (stop-gradient into g).

    The denominator ``max(|z|², |ẑ|²)`` (the paper writes ``max(|z|, |ẑ|)``, which is not scale-free) makes the
    loss 0 exactly when ``ẑ = z``: it penalises both direction and length.
    """
    # fp32 under mixed precision: 1 - dot / |z|² cancels to small values that bf16's 8 bits would round away.
    z_pred, target = z_pred.float(), z_target.detach().float()
    dot = (z_pred * target).sum(-1)
    denominator = torch.maximum((target * target).sum(-1), (z_pred * z_pred).sum(-1)).clamp(min=1e-8)
    loss = 1.0 - dot / denominator
    weights = mask.to(loss.dtype)
    return (loss * weights).sum() / weights.sum().clamp(min=1.0)
