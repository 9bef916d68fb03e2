"""The dream step as it is exported: :meth:`VRDModel.dream_step`'s function, written in fewer, larger graph ops.

onnxruntime pays one to two microseconds per node on one core whatever the node does, and the unrolled dt 0.1
dream runs 60 copies of the step, so the step's glue (angle unpacking, rotations, the integrator, the ego's replan)
cost more than its matrix products. This module computes what :meth:`VRDModel.dream_step` computes, from the
same parameters (it holds the model, not a copy), with these re-expressions:

* both rotations of :func:`~vrd_lightning.model.rssm.transition_context` as one multiply-add over the pair
  ``(ego offset, action)`` (``v cos + swap(v) sin``), not two stacks of scalar products;
* the integrator on ``(yaw, v)`` and ``(x, y)`` as 2-vectors, in the same per-element order of operations;
* the ego's state after the step taken from the ego's substates (the row :func:`replace_rows` writes), not gathered
  back out of all agents;
* the replan: only the first point of the planner's trajectory is read (the next action), so its last layer is cut
  to that point's two outputs (each output is its own dot product: the same value, up to the order of the sum);
* no ``float()`` casts (the export is fp32 throughout);
* the per-agent layers on (B A, D) rows, so that each linear layer is one ``Gemm`` with its bias;
* the cross-agent attention as onnxruntime's fused ``Attention`` node (:class:`FusedSelfAttention`).

Every step is the same arithmetic per element as :meth:`VRDModel.dream_step` up to the order of a few float sums;
``tests/test_inference_step.py`` checks the two against each other in torch, and the export's parity tests check the
ONNX graphs against :meth:`VRDModel.dream_step` (never against this module).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from vrd_lightning.model.kinematics import BASE_STEP_S
from vrd_lightning.model.layers import NEG_LARGE
from vrd_lightning.model.vectornet import POSITION_SCALE, SPEED_SCALE

#: ``swap(v)`` for a pair of 2-vectors (x0, y0, x1, y1) -> (y0, x0, y1, x1), and for one 2-vector.
_SWAP_PAIR = [1, 0, 3, 2]
_SWAP = [1, 0]


def _rotate(v: torch.Tensor, cos: torch.Tensor, signed_sin: torch.Tensor, swap: list[int]) -> torch.Tensor:
    """``v`` (..., 2k) rotated pairwise: ``v cos + swap(v) signed_sin``; ``signed_sin`` is ``sin * (-1, 1, ...)``.

    Per element this is :func:`vrd_lightning.model.vectornet.rotate`'s ``cos x - sin y`` and ``sin x + cos y``
    (a subtraction of a product is the addition of its negation, exactly).
    """
    return v * cos + v[..., swap] * signed_sin


class FusedSelfAttention(torch.autograd.Function):
    """:class:`~vrd_lightning.model.layers.AttentionBlock`'s attention core (after ``norm1``, before ``proj``) that
    exports as one onnxruntime ``com.microsoft::Attention`` node instead of about fifteen.

    ``forward`` (what torch runs, and what the trace computes values with) is the block's own arithmetic; the ONNX
    node computes the same thing: softmax(q k^T / sqrt(head size) + mask) v over the heads, a masked key adding
    ``mask_filter_value`` = :data:`NEG_LARGE` to its score exactly as the block's bias does.
    """

    @staticmethod
    def forward(ctx, x, weight, bias, key_mask, num_heads: int):  # noqa: D102 (torch's signature)
        b, n, d = x.shape
        q, k, v = F.linear(x, weight, bias).reshape(b, n, 3, num_heads, d // num_heads).permute(2, 0, 3, 1, 4)
        scores = q @ k.transpose(-1, -2) * (d // num_heads) ** -0.5
        masked = torch.where(key_mask, torch.zeros_like(scores[:, 0, 0]), torch.full_like(scores[:, 0, 0], NEG_LARGE))
        return (torch.softmax(scores + masked[:, None, None, :], dim=-1) @ v).transpose(1, 2).reshape(b, n, d)

    @staticmethod
    def symbolic(g, x, weight, bias, key_mask, num_heads):  # noqa: D102
        mask = g.op("Cast", key_mask, to_i=6)  # int32, 1 = a key to attend to
        weight_t = g.op("Transpose", weight, perm_i=[1, 0])  # (D, 3D): q, k, v columns, heads contiguous
        out = g.op(
            "com.microsoft::Attention", x, weight_t, bias, mask, num_heads_i=num_heads, mask_filter_value_f=NEG_LARGE
        )
        out.setType(x.type())  # (B, N, D) like the input: lets the exporter infer the shapes after it
        return out


def recurrent_step(recurrent, h, z, context, agent_mask, fused_attention: bool = True) -> torch.Tensor:
    """:meth:`vrd_lightning.model.rssm.RecurrentModel.forward` as (B A, D) rows, the attention as one node.

    Rows rather than (B, A, D): every linear layer is then one ``Gemm`` with its bias (onnxruntime fuses a
    ``MatMul`` and its bias ``Add`` only for 2-D inputs).
    """
    b, a, d = h.shape
    if not fused_attention:
        return recurrent(h, z, context, agent_mask).reshape(b * a, d)
    inputs = torch.cat([z.reshape(b * a, d), recurrent.context(context.reshape(b * a, -1))], dim=-1)
    h_next = recurrent.cell(inputs, h.reshape(b * a, d))
    block = recurrent.interaction
    if block is None:
        return h_next
    normed = block.norm1(h_next).reshape(b, a, d)
    attended = FusedSelfAttention.apply(normed, block.qkv.weight, block.qkv.bias, agent_mask, block.num_heads)
    x = h_next + block.proj(attended.reshape(b * a, d))
    return x + block.ff(block.norm2(x))


class InferenceStep(nn.Module):
    """``forward`` is :meth:`VRDModel.dream_step` (same inputs, same outputs) for the ONNX export.

    ``fused_attention=False`` keeps the attention as the block's own ops (``benchmarks/bench_inference.py`` measures
    the fused node alone against it).
    """

    def __init__(self, model, fused_attention: bool = True):
        super().__init__()
        self.model = model
        self.fused_attention = fused_attention

    def forward(
        self,
        h: torch.Tensor,
        z: torch.Tensor,
        state: torch.Tensor,
        action: torch.Tensor,
        target: torch.Tensor,
        active: torch.Tensor,
        ego_mask: torch.Tensor,
        remaining: torch.Tensor,
        ego_plan: torch.Tensor,
        use_ego_plan: torch.Tensor,
    ) -> dict[str, torch.Tensor]:
        from vrd_lightning.model.world_model import given_plan_states, replace_rows, select_rows

        model = self.model
        substeps = model.config.substeps
        ego_state = select_rows(state, ego_mask)

        # transition_context: [x, y] / P, cos, sin, v / V, rotate(ego - x, -yaw) / P, rotate(action, -yaw).
        xy = state[..., :2]
        cos, sin = torch.cos(state[..., 2:3]), torch.sin(state[..., 2:3])
        pair = torch.cat([ego_state[:, None, :2] - xy, action[:, None, :].expand_as(xy)], dim=-1)
        rotated = _rotate(pair, cos, sin * pair.new_tensor([1.0, -1.0, 1.0, -1.0]), _SWAP_PAIR)
        scale = pair.new_tensor([POSITION_SCALE, POSITION_SCALE, 1.0, 1.0])
        context = torch.cat([xy / POSITION_SCALE, cos, sin, state[..., 3:4] / SPEED_SCALE, rotated / scale], dim=-1)

        rows = recurrent_step(model.recurrent, h, z, context, active, self.fused_attention)  # (B A, D)
        z_rows = model.predictor(rows)
        head = model.kinematic_head
        controls = (torch.tanh(head.mlp(z_rows) / head.scale) * head.scale).reshape(xy.shape)
        h_next, z_next = rows.reshape(h.shape), z_rows.reshape(h.shape)

        # integrate: v += a dt, yaw += w dt, then x, y += v (cos, sin)(yaw) dt, per 0.1 s substep.
        position, yaw_speed = xy, state[..., 2:4]
        rates = controls[..., _SWAP] * BASE_STEP_S  # (w dt, a dt) against (yaw, v)
        out = []
        for _ in range(substeps):
            yaw_speed = yaw_speed + rates
            yaw, speed = yaw_speed[..., :1], yaw_speed[..., 1:]
            position = position + speed * torch.cat([torch.cos(yaw), torch.sin(yaw)], dim=-1) * BASE_STEP_S
            out.append(torch.cat([position, yaw_speed], dim=-1))
        substates = out[0][..., None, :] if substeps == 1 else torch.stack(out, dim=-2)

        # A given ego future replaces the ego's own dream (as in VRDModel.dream_step).
        plan_states = given_plan_states(ego_state[:, :2], ego_plan, substeps)
        ego_substates = torch.where(use_ego_plan[:, None, None], plan_states, select_rows(substates, ego_mask))
        substates = replace_rows(substates, ego_mask, ego_substates)
        ego_next = ego_substates[:, -1]

        # The replan toward the original target; only its first point (the next action) is read.
        ego_xy = ego_next[:, :2]
        ego_cos, ego_sin = torch.cos(ego_next[:, 2:3]), torch.sin(ego_next[:, 2:3])
        to_local_sign = ego_xy.new_tensor([1.0, -1.0])
        target_local = _rotate(target - ego_xy, ego_cos, ego_sin * to_local_sign, _SWAP)
        inputs = torch.cat([select_rows(z_next, ego_mask), target_local / POSITION_SCALE, remaining[:, None]], dim=-1)
        trajectory = model.planner.trajectory.net
        last = trajectory[-1]
        first_point = F.linear(trajectory[:-1](inputs), last.weight[:2], last.bias[:2]) * POSITION_SCALE
        planned = _rotate(first_point, ego_cos, ego_sin * -to_local_sign, _SWAP) + ego_xy
        planned_action = planned - ego_xy
        given_action = ego_plan[:, 2 * substeps - 1] - ego_xy
        return {
            "h": h_next,
            "z": z_next,
            "controls": controls,
            "state": substates[:, :, -1],
            "substates": substates,
            "action": torch.where(use_ego_plan[:, None], given_action, planned_action),
        }
