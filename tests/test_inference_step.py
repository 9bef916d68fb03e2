"""The exported step (:class:`InferenceStep`) against the training path's :meth:`VRDModel.dream_step`, in torch."""

from __future__ import annotations

import pytest
import torch

from vrd_lightning.export import STEP_OUTPUTS, example_inputs
from vrd_lightning.model.inference_step import FusedSelfAttention, InferenceStep
from vrd_lightning.model.layers import AttentionBlock
from vrd_lightning.model.world_model import VRDConfig, VRDModel


@pytest.mark.parametrize("dt", [0.1, 0.5])
@pytest.mark.parametrize("interaction", ["attention", "none"])
@pytest.mark.parametrize("lean", [{}, {"merge_gru": False}, {"fold": False}, {"fused_attention": False},
                                  {"lean_context": False}, {"lean_replan": False}])
def test_inference_step_computes_dream_step(dt, interaction, lean):
    """Every form the export can trace (the default, and each lever of ``bench_inference.py`` off)."""
    torch.manual_seed(0)
    model = VRDModel(VRDConfig(hidden_dim=32, model_dt_s=dt, interaction=interaction)).eval()
    _, inputs = example_inputs(model.config, 40, batch=4, agents=7, seed=3)
    named = dict(zip(("h", "z", "state", "action", "target", "active", "ego_mask"), inputs))
    named["active"][1, 2:4] = False  # agents out of the dream, and rows with and without a given plan
    inputs = (*named.values(), *inputs[7:])
    assert inputs[-1].tolist() == [True, False, True, False]
    with torch.no_grad():
        expected, got = model.dream_step(*inputs), InferenceStep(model, **lean)(*inputs)
    assert set(got) == set(STEP_OUTPUTS)
    for name in STEP_OUTPUTS:
        assert got[name].shape == expected[name].shape, name
        # The same arithmetic up to the order of sums: the merged GRU's and the folded weights', and the planner's
        # cut last layer (its action also skips to_scene's "+ ego_xy - ego_xy").
        tolerance = 1e-4 if name == "action" else 1e-5
        torch.testing.assert_close(got[name], expected[name], atol=tolerance, rtol=0, msg=name)
    # the next action follows the given plan where one is given, the replan elsewhere
    plan_end = inputs[8][:, 2 * model.config.substeps - 1] - got["state"][:, 0, :2]
    torch.testing.assert_close(got["action"][[0, 2]], plan_end[[0, 2]])


def test_fused_attention_is_the_attention_block():
    torch.manual_seed(1)
    block = AttentionBlock(32, 4).eval()
    x = torch.randn(3, 6, 32)
    mask = torch.tensor([[True] * 6, [True, True, False, True, False, False], [False] * 6])
    with torch.no_grad():
        attended = FusedSelfAttention.apply(block.norm1(x), block.qkv.weight, block.qkv.bias, mask, block.num_heads)
        x1 = x + block.proj(attended)
        got = x1 + block.ff(block.norm2(x1))
        torch.testing.assert_close(got, block(x, mask), atol=1e-6, rtol=0)


def test_merged_gru_is_the_gru_cell_after_the_context_layer():
    """The context's last layer folded into the input product, against torch's GRUCell on [z, context(c)] and h."""
    from vrd_lightning.model.inference_step import merged_gru, merged_gru_weights
    from vrd_lightning.model.rssm import RecurrentModel

    torch.manual_seed(2)
    recurrent = RecurrentModel(16, 24)
    z, context, h = torch.randn(5, 16), torch.randn(5, 9), torch.randn(5, 24)
    with torch.no_grad():
        expected = recurrent.cell(torch.cat([z, recurrent.context(context)], -1), h)
        torch.testing.assert_close(merged_gru(recurrent, z, context, h), expected, atol=1e-6, rtol=0)
        weight, bias = merged_gru_weights(recurrent)
        assert weight.shape == (3 * 24, 16 + 24) and bias.shape == (3 * 24,)  # no larger than the cell's own
        recurrent.cell.weight_hh[2 * 24 :] += 0.3  # a change in W_hn must change the output through r * n_h
        assert not torch.allclose(merged_gru(recurrent, z, context, h), expected, atol=1e-3)
        recurrent.context.net[-1].weight += 0.3  # and one in the folded context layer
        moved = recurrent.cell(torch.cat([z, recurrent.context(context)], -1), h)
        torch.testing.assert_close(merged_gru(recurrent, z, context, h), moved, atol=1e-6, rtol=0)
