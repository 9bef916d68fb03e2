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
* the cross-agent attention as onnxruntime's fused ``Attention`` node (:class:`FusedSelfAttention`);
* the context MLP's last layer folded into the GRU cell's input product (:func:`merged_gru`);
* constant scales folded into the weights they multiply (the context's feature scales, the controls' bound and
  order, the planner's position scale), and the replan's action without ``to_scene``'s ``+ ego_xy - ego_xy``;
* a given plan writes the ego's row only where ``use_ego_plan``, so the plan-free fused dream has no row replace;
* (``lean_context``) the context's rotations in the context layer's weight: it reads ``[state, cos, sin,
  pair cos, pair sin]`` (``pair`` = ``(ego - state, action)``) through a constant map (:data:`LEAN_CONTEXT_MAP`)
  instead of the rotated features, and the ego's row is one product with the one-hot mask (:func:`ego_rows`), the
  same product the previous step's replan makes of the same state;
* (``lean_replan``) the replan's two rotations in the planner's first and last layers
  (:meth:`InferenceStep.lean_replan_action`);
* ``state`` is the integrator's last state itself, not a gather of ``substates``, and the carried ``h`` and ``z``
  are read as rows with a constant ``(-1, width)`` shape (what lets :mod:`vrd_lightning.fused_graph` skip the
  reshape round trip between steps).

Every step is the same function as :meth:`VRDModel.dream_step` up to the order of float sums and products;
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


def _lean_context_map() -> list[list[float]]:
    """(9, 18): the folded context's features ``[x/P, y/P, cos, sin, v/V, rotate(ego - xy, -yaw)/P,
    rotate(action, -yaw)]`` from ``[state, cos, sin, pair cos, pair sin]``, ``pair`` = ``(ego - state, action)``
    (6 columns: the yaw's and the speed's differences get no weight).

    ``rotate(u, -yaw)_j`` is ``u_j cos + sign_j u_swap(j) sin`` (:func:`_rotate` with ``sin * (1, -1, 1, -1)``)."""
    p, v = 1.0 / POSITION_SCALE, 1.0 / SPEED_SCALE
    scale = [p, p, 1.0, 1.0, v, p, p, 1.0, 1.0]
    rows = [[0.0] * 18 for _ in range(9)]
    for feature, column in enumerate([0, 1, 4, 5, 3]):  # x, y, cos, sin, v
        rows[feature][column] = scale[feature]
    in_pair = [0, 1, 4, 5]  # (ego - x, ego - y, action x, action y) among pair's six columns
    for j, sign in enumerate([1.0, -1.0, 1.0, -1.0]):
        rows[5 + j][6 + in_pair[j]] = scale[5 + j]  # pair_j cos
        rows[5 + j][12 + in_pair[_SWAP_PAIR[j]]] = sign * scale[5 + j]  # sign_j pair_swap(j) sin
    return rows


LEAN_CONTEXT_MAP = _lean_context_map()


def ego_rows(values: torch.Tensor, ego_mask: torch.Tensor) -> torch.Tensor:
    """(B, A, F) -> (B, 1, F): the ego's row as one product with the one-hot ``ego_mask`` (B, A), exactly
    :func:`~vrd_lightning.model.world_model.select_rows` (the other rows add zeros) in one node instead of three."""
    return ego_mask.to(values.dtype)[:, None, :] @ values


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


def merged_gru_weights(recurrent) -> tuple[torch.Tensor, torch.Tensor]:
    """The GRU cell's input product with the context MLP's last layer folded in: one linear layer over
    ``[z, c]`` (``c`` the context MLP's last hidden activations) instead of two. ``W_c (W_3 c + b_3) + b`` is
    ``(W_c W_3) c + (W_c b_3 + b)``: the same linear map, up to the order of the sums, and no larger than the
    cell's own input product."""
    cell, last = recurrent.cell, recurrent.context.net[-1]
    # Python ints, not traced shapes: the export folds the weight into one constant
    latent = cell.input_size - last.out_features
    w_ih = cell.weight_ih
    weight = torch.cat([w_ih[:, :latent], w_ih[:, latent:] @ last.weight], dim=1)
    return weight, cell.bias_ih + w_ih[:, latent:] @ last.bias


def context_hidden(recurrent, context_rows, context_scale=None) -> torch.Tensor:
    """The context MLP's last hidden activations; ``context_scale`` (F,) multiplies the context's features first,
    folded into the first layer's weight columns (``x_i s_i w_i`` as ``x_i (s_i w_i)``); a (F, G) matrix maps
    ``context_rows``' G features to the F the layer reads (``W (M x)`` as ``(W M) x``)."""
    net = recurrent.context.net
    if context_scale is None:
        return net[:-1](context_rows)
    weight = net[0].weight * context_scale if context_scale.dim() == 1 else net[0].weight @ context_scale
    return net[1:-1](F.linear(context_rows, weight, net[0].bias))


def merged_gru(recurrent, z_rows, context_rows, h_rows, context_scale=None) -> torch.Tensor:
    """:class:`torch.nn.GRUCell` on ``[z, context MLP(context)]`` and ``h``, the context's last layer folded into
    the input product (:func:`merged_gru_weights`), both gates' sums as one ``Add`` and one ``Sigmoid``:
    ``h' = n + u (h - n)``, ``n = tanh(n_x + r n_h)``."""
    hidden = context_hidden(recurrent, context_rows, context_scale)
    weight, bias = merged_gru_weights(recurrent)
    cell = recurrent.cell
    d = cell.hidden_size
    x_gates, n_x = F.linear(torch.cat([z_rows, hidden], dim=-1), weight, bias).split([2 * d, d], -1)
    h_gates, n_h = F.linear(h_rows, cell.weight_hh, cell.bias_hh).split([2 * d, d], -1)
    reset, update = torch.sigmoid(x_gates + h_gates).split([d, d], -1)
    n = torch.tanh(n_x + reset * n_h)
    return n + update * (h_rows - n)


def recurrent_step(
    recurrent, h, z, context, agent_mask, fused_attention: bool = True, merge_gru: bool = True, context_scale=None
):
    """:meth:`vrd_lightning.model.rssm.RecurrentModel.forward` as (B A, D) rows, the attention as one node.

    Rows rather than (B, A, D): every linear layer is then one ``Gemm`` with its bias (onnxruntime fuses a
    ``MatMul`` and its bias ``Add`` only for 2-D inputs). ``merge_gru``: the cell as :func:`merged_gru`.
    ``context_scale``: see :func:`context_hidden`.
    """
    b, a, d = h.shape
    if not fused_attention:
        if context_scale is None:
            scaled = context
        else:
            scaled = context * context_scale if context_scale.dim() == 1 else context @ context_scale.T
        return recurrent(h, z, scaled, agent_mask).reshape(b * a, d)
    context_rows = context.reshape(b * a, -1)
    # (-1, width) with the width a Python int: a constant shape, so the fused dream can see that these read back
    # the rows the previous step wrote (vrd_lightning.fused_graph._skip_reshape_round_trips)
    h_rows = h.reshape(-1, recurrent.cell.hidden_size)
    z_rows = z.reshape(-1, recurrent.cell.input_size - recurrent.context.net[-1].out_features)
    if merge_gru:
        h_next = merged_gru(recurrent, z_rows, context_rows, h_rows, context_scale)
    else:
        hidden = context_hidden(recurrent, context_rows, context_scale)
        h_next = recurrent.cell(torch.cat([z_rows, recurrent.context.net[-1](hidden)], dim=-1), h_rows)
    block = recurrent.interaction
    if block is None:
        return h_next
    return attention_block_rows(block, h_next, agent_mask)


def attention_block_rows(block, rows: torch.Tensor, key_mask: torch.Tensor) -> torch.Tensor:
    """:class:`~vrd_lightning.model.layers.AttentionBlock` on (B N, D) rows with a (B, N) key mask, the attention
    as one :class:`FusedSelfAttention` node and every linear layer one ``Gemm`` with its bias."""
    b, n = key_mask.shape
    normed = block.norm1(rows).reshape(b, n, -1)
    attended = FusedSelfAttention.apply(normed, block.qkv.weight, block.qkv.bias, key_mask, block.num_heads)
    x = rows + block.proj(attended.reshape(b * n, -1))
    return x + block.ff(block.norm2(x))


class InferenceStep(nn.Module):
    """``forward`` is :meth:`VRDModel.dream_step` (same inputs, same outputs) for the ONNX export.

    ``fused_attention=False`` keeps the attention as the block's own ops, ``merge_gru=False`` the GRU cell as
    torch exports it after the context MLP, ``fold=False`` the feature scales, the controls' swap and the replan's
    round trip through the scene frame as separate ops (``benchmarks/bench_inference.py`` measures each alone);
    ``lean_context=False`` and ``lean_replan=False`` keep the context's and the replan's rotations as ops of
    their own (both need ``fold``).
    """

    def __init__(
        self, model, fused_attention: bool = True, merge_gru: bool = True, fold: bool = True,
        lean_context: bool = True, lean_replan: bool = True,
    ):
        super().__init__()
        self.model = model
        self.fused_attention = fused_attention
        self.merge_gru = merge_gru
        self.fold = fold
        self.lean_context = lean_context
        self.lean_replan = lean_replan

    def replan_action(self, ego_next, ego_z, target, remaining) -> torch.Tensor:
        """The replan toward the original target from the ego's state after the step (B, 4); only its first point
        (the next action) is read."""
        trajectory = self.model.planner.trajectory.net
        last = trajectory[-1]
        ego_xy = ego_next[:, :2]
        ego_cos, ego_sin = torch.cos(ego_next[:, 2:3]), torch.sin(ego_next[:, 2:3])
        to_local_sign = ego_xy.new_tensor([1.0, -1.0])
        target_local = _rotate(target - ego_xy, ego_cos, ego_sin * to_local_sign, _SWAP)
        if self.fold:
            # 1 / P into the first layer's target columns and P into the last layer; the action is the first point
            # rotated back (to_scene's "+ ego_xy" then "- ego_xy" cancel).
            inputs = torch.cat([ego_z, target_local, remaining[:, None]], dim=-1)
            first = trajectory[0]
            columns = inputs.new_tensor([1.0] * (first.in_features - 3) + [1.0 / POSITION_SCALE] * 2 + [1.0])
            hidden = trajectory[1:-1](F.linear(inputs, first.weight * columns, first.bias))
            first_point = F.linear(hidden, last.weight[:2] * POSITION_SCALE, last.bias[:2] * POSITION_SCALE)
            return _rotate(first_point, ego_cos, ego_sin * -to_local_sign, _SWAP)
        inputs = torch.cat([ego_z, target_local / POSITION_SCALE, remaining[:, None]], dim=-1)
        first_point = F.linear(trajectory[:-1](inputs), last.weight[:2], last.bias[:2]) * POSITION_SCALE
        planned = _rotate(first_point, ego_cos, ego_sin * -to_local_sign, _SWAP) + ego_xy
        return planned - ego_xy

    def lean_replan_action(self, ego_next, ego_z, target, remaining) -> torch.Tensor:
        """:meth:`replan_action` (folded) with both rotations in the planner's weights: ``rotate(u, -yaw)_j`` is
        ``u_j cos + sign_j u_swap(j) sin``, so the first layer reads ``delta cos`` and ``delta sin`` (``delta`` =
        target - ego) with its target columns mapped, and the last layer writes the first point and its swapped,
        signed copy, which the action adds times cos and times sin."""
        trajectory = self.model.planner.trajectory.net
        first, last = trajectory[0], trajectory[-1]
        ego_cos, ego_sin = torch.cos(ego_next[:, 2:3]), torch.sin(ego_next[:, 2:3])
        delta = target - ego_next[:, :2]
        inputs = torch.cat([ego_z, delta * ego_cos, delta * ego_sin, remaining[:, None]], dim=-1)
        d = first.in_features - 3  # Python ints: the weights' arithmetic folds into constants at export
        w = first.weight
        to_local = w[:, d : d + 2] / POSITION_SCALE  # target_local's columns, sign (1, -1) on the swapped sin
        weight = torch.cat([w[:, :d], to_local, to_local[:, _SWAP] * w.new_tensor([-1.0, 1.0]), w[:, d + 2 :]], 1)
        hidden = trajectory[1:-1](F.linear(inputs, weight, first.bias))
        to_scene = w.new_tensor([-1.0, 1.0])[:, None]  # rotate back: sign (-1, 1) on the swapped sin
        point_w, point_b = last.weight[:2] * POSITION_SCALE, last.bias[:2] * POSITION_SCALE
        weight = torch.cat([point_w, point_w[_SWAP] * to_scene])
        both = F.linear(hidden, weight, torch.cat([point_b, point_b[_SWAP] * to_scene[:, 0]]))
        return both[:, :2] * ego_cos + both[:, 2:] * ego_sin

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
        from vrd_lightning.model.world_model import given_plan_states, select_rows

        model = self.model
        substeps = model.config.substeps
        ego_state = select_rows(state, ego_mask)

        # transition_context: [x, y] / P, cos, sin, v / V, rotate(ego - x, -yaw) / P, rotate(action, -yaw).
        xy = state[..., :2]
        cos, sin = torch.cos(state[..., 2:3]), torch.sin(state[..., 2:3])
        if self.fold and self.lean_context:
            # The rotations' swap and signs, and the scales, are a linear map into the context layer's weight:
            # its features are the state, cos, sin and (ego - state, action) times cos and times sin.
            ego_row = ego_rows(state, ego_mask)  # (B, 1, 4)
            pair = torch.cat([ego_row - state, action[:, None, :].expand(*state.shape[:2], 2)], dim=-1)
            context = torch.cat([state, cos, sin, pair * cos, pair * sin], dim=-1)
            context_scale = state.new_tensor(LEAN_CONTEXT_MAP)
        elif self.fold:
            pair = torch.cat([ego_state[:, None, :2] - xy, action[:, None, :].expand_as(xy)], dim=-1)
            rotated = _rotate(pair, cos, sin * pair.new_tensor([1.0, -1.0, 1.0, -1.0]), _SWAP_PAIR)
            # the scales multiply the context layer's weight columns instead (one Gemm, no divisions)
            context = torch.cat([xy, cos, sin, state[..., 3:4], rotated], dim=-1)
            p, v = 1.0 / POSITION_SCALE, 1.0 / SPEED_SCALE
            context_scale = context.new_tensor([p, p, 1.0, 1.0, v, p, p, 1.0, 1.0])
        else:
            pair = torch.cat([ego_state[:, None, :2] - xy, action[:, None, :].expand_as(xy)], dim=-1)
            rotated = _rotate(pair, cos, sin * pair.new_tensor([1.0, -1.0, 1.0, -1.0]), _SWAP_PAIR)
            scale = pair.new_tensor([POSITION_SCALE, POSITION_SCALE, 1.0, 1.0])
            context = torch.cat([xy / POSITION_SCALE, cos, sin, state[..., 3:4] / SPEED_SCALE, rotated / scale], dim=-1)
            context_scale = None

        rows = recurrent_step(
            model.recurrent, h, z, context, active, self.fused_attention, self.merge_gru, context_scale
        )  # (B A, D)
        z_rows = model.predictor(rows)
        head = model.kinematic_head
        if self.fold:
            # (w, a) in the integrator's order straight from the head's last layer, its 1 / scale folded in:
            # tanh(x / s) s dt as tanh((W / s) h + b / s) (s dt).
            last, scale = head.mlp.net[-1], head.scale[_SWAP]
            unit = torch.tanh(F.linear(head.mlp.net[:-1](z_rows), last.weight[_SWAP] / scale[:, None], last.bias[_SWAP] / scale))
            rates = (unit * (scale * BASE_STEP_S)).reshape(xy.shape)
            controls = (unit * scale)[..., _SWAP].reshape(xy.shape)
        else:
            controls = (torch.tanh(head.mlp(z_rows) / head.scale) * head.scale).reshape(xy.shape)
            rates = controls[..., _SWAP] * BASE_STEP_S  # (w dt, a dt) against (yaw, v)
        h_next, z_next = rows.reshape(h.shape), z_rows.reshape(h.shape)

        # integrate: v += a dt, yaw += w dt, then x, y += v (cos, sin)(yaw) dt, per 0.1 s substep.
        position, yaw_speed = xy, state[..., 2:4]
        out = []
        for _ in range(substeps):
            yaw_speed = yaw_speed + rates
            yaw, speed = yaw_speed[..., :1], yaw_speed[..., 1:]
            position = position + speed * torch.cat([torch.cos(yaw), torch.sin(yaw)], dim=-1) * BASE_STEP_S
            out.append(torch.cat([position, yaw_speed], dim=-1))
        substates = out[0][..., None, :] if substeps == 1 else torch.stack(out, dim=-2)

        # A given ego future replaces the ego's own dream (as in VRDModel.dream_step): only the ego's row of a
        # row with a plan is written, so without a plan (the fused no-plan dream) nothing is.
        plan_states = given_plan_states(ego_state[:, :2], ego_plan, substeps)
        planned = (use_ego_plan[:, None] & ego_mask)[:, :, None]
        substates = torch.where(planned[..., None], plan_states[:, None], substates)
        # substates[:, :, -1] without the gather: in the plan-free dream, the integrator's last state itself
        state_next = torch.where(planned, plan_states[:, None, -1], out[-1])
        if self.fold and self.lean_replan:
            # the ego's row as the product the next step's context makes of the same state (one node for both)
            ego_next = ego_rows(state_next, ego_mask).reshape(-1, state_next.shape[-1])
            planned_action = self.lean_replan_action(ego_next, select_rows(z_next, ego_mask), target, remaining)
        else:
            ego_next = select_rows(state_next, ego_mask)
            planned_action = self.replan_action(ego_next, select_rows(z_next, ego_mask), target, remaining)
        ego_xy = ego_next[:, :2]
        given_action = ego_plan[:, 2 * substeps - 1] - ego_xy
        return {
            "h": h_next,
            "z": z_next,
            "controls": controls,
            "state": state_next,
            "substates": substates,
            "action": torch.where(use_ego_plan[:, None], given_action, planned_action),
        }
