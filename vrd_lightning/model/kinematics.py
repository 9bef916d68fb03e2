"""The kinematic head and the differentiable kinematic (unicycle/bicycle-rate) model it drives.

An agent's state is ``(x, y, yaw, v)`` in the scene frame; its controls are acceleration ``a`` and yaw rate ``w``.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from vrd_lightning.model.layers import MLP

BASE_STEP_S = 0.1
#: Physical bounds of the controls: they keep a dream finite and targets free of tracker spikes.
MAX_ACCELERATION = 8.0
MAX_YAW_RATE = 1.5
#: Below this speed the heading of the velocity is noise, so the recorded heading is used instead.
MIN_SPEED_FOR_MOTION_YAW = 1.0


class KinematicHead(nn.Module):
    """A 2-layer MLP from an agent latent to its controls ``(a, w)``, bounded by a scaled tanh."""

    def __init__(self, latent_dim: int, hidden_dim: int):
        super().__init__()
        self.mlp = MLP(latent_dim, hidden_dim, 2, num_layers=2)
        self.register_buffer("scale", torch.tensor([MAX_ACCELERATION, MAX_YAW_RATE]), persistent=False)

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        """(..., D) -> (..., 2) acceleration (m/s^2) and yaw rate (rad/s)."""
        # fp32 (also under mixed precision): the controls feed the integrator, whose errors add up over the dream.
        return torch.tanh(self.mlp(latent).float() / self.scale) * self.scale


def integrate(state: torch.Tensor, controls: torch.Tensor, num_substeps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Hold ``controls`` over ``num_substeps`` steps of 0.1 s: v += a dt, yaw += w dt, x += v cos(yaw) dt, ...

    The 10 Hz states in between are what fills a model step ``dt > 0.1 s``.

    Parameters
    ----------
    state : (..., 4) x, y, yaw, v.
    controls : (..., 2) a, w.

    Returns
    -------
    substates : (..., num_substeps, 4), the state after each 0.1 s.
    final : (..., 4), the last of them.
    """
    # fp32 at least: positions of tens of metres moved by centimetres per step need more than bf16's 8 bits.
    dtype = torch.promote_types(torch.promote_types(state.dtype, controls.dtype), torch.float32)
    x, y, yaw, v = state.to(dtype).unbind(-1)
    a, w = controls.to(dtype).unbind(-1)
    # All substeps at once (a few ops, not a Python loop of them): with the controls held, v and yaw grow linearly,
    # and x, y are running sums of v cos(yaw) dt, v sin(yaw) dt over the substeps.
    elapsed = torch.arange(1, num_substeps + 1, dtype=dtype, device=state.device) * BASE_STEP_S
    speeds = v[..., None] + a[..., None] * elapsed
    yaws = yaw[..., None] + w[..., None] * elapsed
    xs = x[..., None] + torch.cumsum(speeds * torch.cos(yaws), dim=-1) * BASE_STEP_S
    ys = y[..., None] + torch.cumsum(speeds * torch.sin(yaws), dim=-1) * BASE_STEP_S
    substates = torch.stack([xs, ys, yaws, speeds], dim=-1)
    return substates, substates[..., -1, :]


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    return torch.atan2(torch.sin(angle), torch.cos(angle))


def states_from_features(features: torch.Tensor) -> torch.Tensor:
    """(..., 5) x, y, heading, vx, vy -> (..., 4) x, y, yaw, v.

    ``yaw`` is the direction of motion when moving (it is what the kinematic model integrates), the recorded
    heading otherwise.
    """
    x, y, heading, vx, vy = features.unbind(-1)
    speed = torch.sqrt(vx * vx + vy * vy + 1e-12)
    motion_yaw = torch.atan2(vy, vx)
    yaw = torch.where(speed > MIN_SPEED_FOR_MOTION_YAW, motion_yaw, heading)
    return torch.stack([x, y, yaw, speed], dim=-1)


def controls_from_states(states: torch.Tensor, mask: torch.Tensor, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground-truth controls from a state sequence sampled every ``dt``: the control over the step *into* t.

    Parameters
    ----------
    states : (..., S, 4) x, y, yaw, v.
    mask : (..., S) bool.

    Returns
    -------
    controls : (..., S - 1, 2), clipped to the head's bounds; ``controls[..., i]`` moves step i to step i + 1.
    mask : (..., S - 1) bool, both ends valid.
    """
    accel = (states[..., 1:, 3] - states[..., :-1, 3]) / dt
    yaw_rate = wrap_angle(states[..., 1:, 2] - states[..., :-1, 2]) / dt
    controls = torch.stack(
        [accel.clamp(-MAX_ACCELERATION, MAX_ACCELERATION), yaw_rate.clamp(-MAX_YAW_RATE, MAX_YAW_RATE)], dim=-1
    )
    return controls, mask[..., 1:] & mask[..., :-1]


def circle_radius(speed: float, yaw_rate: float, dt: float = BASE_STEP_S) -> float:
    """Radius of the circle on which :func:`integrate`'s discrete points lie at constant speed and yaw rate."""
    return speed * dt / (2 * math.sin(abs(yaw_rate) * dt / 2))
