"""VRD's modules: shapes and masks, the kinematic model, the cosine loss, TNT sampling, and the dream."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from datamodules.batch import SceneBatch
from datamodules.vocabulary import AgentType, PolylineType
from model_fixtures import straight_batch, straight_road_scene
from vrd_lightning.model.layers import PolylineSubgraph
from vrd_lightning.model.kinematics import circle_radius, controls_from_states, integrate
from vrd_lightning.model.rssm import modified_cosine_loss, transition_context
from vrd_lightning.model.tnt import sample_target_candidates, to_local, to_scene
from vrd_lightning.model.world_model import VRDConfig, VRDModel, loss_agent_mask, scene_inputs, select_rows
from vrd_lightning.module import VRD

# dt 0.5 s keeps the dream at 12 steps: these tests are not about the step size.
SMALL = dict(hidden_dim=32, global_layers=1, num_candidates=32, num_targets=4, model_dt_s=0.5)


@pytest.fixture(scope="module")
def model() -> VRDModel:
    torch.manual_seed(0)
    return VRDModel(VRDConfig(**SMALL)).eval()


def test_kinematics_straight_line_matches_closed_form():
    state = torch.tensor([[1.0, 2.0, 0.3, 4.0]], dtype=torch.float64)
    controls = torch.tensor([[1.5, 0.0]], dtype=torch.float64)
    substates, final = integrate(state, controls, num_substeps=20)
    n = torch.arange(1, 21, dtype=torch.float64)
    # Semi-implicit Euler: speeds v0 + a k dt, so the distance is a sum of an arithmetic series.
    distance = 4.0 * n * 0.1 + 1.5 * 0.1**2 * n * (n + 1) / 2
    expected_x = 1.0 + distance * math.cos(0.3)
    expected_y = 2.0 + distance * math.sin(0.3)
    torch.testing.assert_close(substates[0, :, 0], expected_x)
    torch.testing.assert_close(substates[0, :, 1], expected_y)
    torch.testing.assert_close(final[0, 3], torch.tensor(4.0 + 1.5 * 2.0, dtype=torch.float64))
    # and the continuous closed form within the discretisation error a dt t / 2
    t = n * 0.1
    continuous = 4.0 * t + 0.75 * t**2
    assert torch.all((distance - continuous).abs() <= 1.5 * 0.1 * t / 2 + 1e-9)


def test_kinematics_circle_matches_closed_form():
    speed, yaw_rate = 5.0, 0.4
    state = torch.tensor([[0.0, 0.0, 0.0, speed]], dtype=torch.float64)
    substates, _ = integrate(state, torch.tensor([[0.0, yaw_rate]], dtype=torch.float64), num_substeps=200)
    points = substates[0, :, :2].numpy()
    # The discrete points lie on one circle: each step is a chord of length v dt turning by w dt, so the radius is
    # v dt / (2 sin(w dt / 2)) (written out here, not read from kinematics.circle_radius, which is checked against
    # it below); it tends to v / w as dt -> 0.
    radius = speed * 0.1 / (2 * math.sin(yaw_rate * 0.1 / 2))
    assert circle_radius(speed, yaw_rate) == pytest.approx(radius, rel=1e-12)
    centre_offset = radius * math.cos(yaw_rate * 0.1 / 2)
    first_heading = yaw_rate * 0.1
    # The centre lies on the perpendicular to the first chord at its midpoint, left of the motion.
    chord_mid = points[0] / 2
    normal = np.array([-math.sin(first_heading), math.cos(first_heading)])
    centre = chord_mid + normal * centre_offset
    distances = np.linalg.norm(points - centre, axis=1)
    np.testing.assert_allclose(distances, radius, rtol=1e-9)
    assert abs(radius - speed / yaw_rate) < 0.01
    np.testing.assert_allclose(substates[0, :, 2].numpy(), yaw_rate * 0.1 * np.arange(1, 201))


def test_controls_from_states_inverts_integration():
    state = torch.tensor([[0.0, 0.0, 0.2, 6.0]])
    controls = torch.tensor([[0.8, -0.3]])
    substates, _ = integrate(state, controls, num_substeps=5)
    sequence = torch.cat([state[:, None], substates[:, -1:]], dim=1)
    recovered, mask = controls_from_states(sequence, torch.ones(1, 2, dtype=torch.bool), dt=0.5)
    torch.testing.assert_close(recovered[0, 0], controls[0])
    assert mask.all()


def test_modified_cosine_loss_value_zero_and_gradient():
    z = torch.tensor([[3.0, 4.0]])
    z_hat = torch.tensor([[6.0, 8.0]], requires_grad=True)
    mask = torch.ones(1, dtype=torch.bool)
    # 1 - (18 + 32) / max(25, 100) = 0.5: a longer prediction in the same direction is penalised.
    loss = modified_cosine_loss(z_hat, z, mask)
    assert loss.item() == pytest.approx(0.5)
    assert modified_cosine_loss(z.clone(), z, mask).item() == pytest.approx(0.0, abs=1e-7)
    assert modified_cosine_loss(-z, z, mask).item() == pytest.approx(2.0)
    z_target = torch.tensor([[3.0, 4.0]], requires_grad=True)
    modified_cosine_loss(z_hat, z_target, mask).backward()
    assert z_target.grad is None and z_hat.grad is not None and z_hat.grad.abs().sum() > 0


def test_world_model_loss_trains_only_f_and_p():
    torch.manual_seed(0)
    vrd = VRDModel(VRDConfig(**SMALL))
    losses = vrd.open_loop_losses(straight_batch())
    losses["world_model"].backward()
    grads = {name: p.grad for name, p in vrd.named_parameters()}
    touched = {name.split(".")[0] for name, g in grads.items() if g is not None and g.abs().sum() > 0}
    assert touched == {"recurrent", "predictor"}


def test_the_stop_gradient_cuts_g_from_the_world_model_loss_only():
    """g (the encoder) is shaped by every loss but the cosine one: the stop-gradient sits there and nowhere else."""
    torch.manual_seed(0)
    vrd = VRDModel(VRDConfig(**SMALL))
    batch = straight_batch()
    encoder = list(vrd.encoder.parameters())
    reaches_encoder = {}
    for objective in (vrd.open_loop_losses, vrd.dream_losses):
        for name, loss in objective(batch).items():
            grads = torch.autograd.grad(loss, encoder, retain_graph=True, allow_unused=True)
            reaches_encoder[name] = any(g is not None and g.abs().sum() > 0 for g in grads)
    assert reaches_encoder.pop("world_model") is False
    assert all(reaches_encoder.values()), reaches_encoder


def test_the_dream_backpropagates_through_every_step(model):
    """BPTT: the last model step's outputs depend, through the chain of GRU steps, on h_0 and z_0 of the present,
    and the last 10 Hz position on the first step's controls (through the integrated states)."""
    batch = straight_batch()
    inputs = scene_inputs(batch)
    encoded = dict(model.encode_scene(**inputs))
    h0 = encoded["h"].detach().requires_grad_(True)
    z0 = encoded["z"].detach().requires_grad_(True)
    encoded.update(h=h0, z=z0)
    rollout = model.dream(encoded, inputs["ego_mask"])
    active = encoded["active"]
    last_controls = rollout["controls"][:, :, -1][active].abs().sum()
    grad_h0, grad_z0 = torch.autograd.grad(last_controls, [h0, z0], retain_graph=True)
    assert grad_h0[active].abs().sum() > 0 and grad_z0[active].abs().sum() > 0
    # The last position moves with the first step's controls: the kinematic model carries them to the horizon.
    first_step_h = model.recurrent(h0, z0, transition_context(
        encoded["state"], select_rows(encoded["state"], inputs["ego_mask"]), encoded["actions"][:, 0]), active)
    first_controls = model.kinematic_head(model.predictor(first_step_h))
    torch.testing.assert_close(first_controls, rollout["controls"][:, :, 0])
    (grad_last_position,) = torch.autograd.grad(rollout["positions"][:, :, -1][active].sum(), [h0])
    assert grad_last_position[active].abs().sum() > 0


def test_target_candidates_on_known_map():
    points = torch.zeros(1, 2, 5, 2)
    points[0, 0, :, 0] = torch.tensor([0.0, 10.0, 20.0, 30.0, 40.0])  # centerline along x
    points[0, 1, :, 1] = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0])  # a boundary: never a candidate
    point_mask = torch.ones(1, 2, 5, dtype=torch.bool)
    point_mask[0, 0, 4] = False
    kinds = torch.tensor([[int(PolylineType.LANE_CENTERLINE), int(PolylineType.LANE_BOUNDARY)]])
    candidates, mask = sample_target_candidates(
        points, point_mask, kinds, torch.ones(1, 2, dtype=torch.bool), torch.tensor([[12.0, 0.0]]),
        num_candidates=6, stride=1, max_distance=15.0,
    )
    # within 15 m of x = 12: the points at 10, 20, 0 (nearest first); 30 is too far, 40 is masked
    assert mask[0].tolist() == [True, True, True, False, False, False]
    torch.testing.assert_close(candidates[0, :3], torch.tensor([[10.0, 0.0], [20.0, 0.0], [0.0, 0.0]]))
    strided, strided_mask = sample_target_candidates(
        points, point_mask, kinds, torch.ones(1, 2, dtype=torch.bool), torch.tensor([[12.0, 0.0]]),
        num_candidates=6, stride=2, max_distance=100.0,
    )
    assert sorted(strided[0, strided_mask[0], 0].tolist()) == [0.0, 20.0]


def test_tied_target_candidates_are_taken_by_index_in_torch_and_onnx():
    """Centerline points at equal distances from the ego (straight parallel lanes of one width either side of it,
    as on highD) are taken nearest first and, among equals, by their index, as ONNX's TopK takes them (the export):
    torch.topk took other ones of a tied pair as the last candidates, and `vrd predict` and the export forecast
    0.2 m apart (``tests/test_parity_datasets.py``)."""
    import io

    import onnxruntime as ort

    x = torch.arange(-60.0, 61.0, 1.0)
    lanes = torch.stack([torch.stack([x, torch.full_like(x, y)], -1) for y in (-3.5, 0.0, 3.5)])  # (3, 121, 2)
    points = lanes.reshape(1, 3 * 11, 11, 2)  # pieces of 11 points, the lanes one after another
    point_mask = torch.ones(points.shape[:3], dtype=torch.bool)
    kinds = torch.full((1, points.shape[1]), int(PolylineType.LANE_CENTERLINE))
    origin = torch.tensor([[0.0, 0.0]])

    def candidates(points, origin):
        return sample_target_candidates(points, point_mask, kinds, torch.ones_like(point_mask[..., 0]), origin,
                                        num_candidates=32, stride=1, max_distance=100.0)[0]

    flat = points.reshape(-1, 2).numpy()
    distance = np.linalg.norm(flat - origin.numpy(), axis=-1).astype(np.float32)
    expected = flat[np.lexsort((np.arange(len(flat)), distance))[:32]]  # by distance, then by index
    np.testing.assert_array_equal(candidates(points, origin)[0].numpy(), expected)

    class Candidates(torch.nn.Module):
        def forward(self, points, origin):
            return candidates(points, origin)

    graph = io.BytesIO()
    torch.onnx.export(Candidates(), (points, origin), graph, opset_version=17, dynamo=False)
    (served,) = ort.InferenceSession(graph.getvalue()).run(None, {"points": points.numpy(), "origin": origin.numpy()})
    np.testing.assert_array_equal(served[0], expected)


def test_shapes_and_padding_do_not_leak(model):
    scenes = [straight_road_scene(5, 3, seed=0), straight_road_scene(3, 2, seed=1)]
    batch = SceneBatch.collate(scenes)
    with torch.no_grad():
        encoded = model.encode_scene(**scene_inputs(batch))
        trajectories, probabilities = model.forecast(scene_inputs(batch), num_worlds=3)
    b, a = batch.agent_mask.shape
    d, m = model.config.hidden_dim, model.config.num_targets
    assert encoded["z"].shape == (b, a, d) and encoded["state"].shape == (b, a, 4)
    assert encoded["targets"].shape == (b, m, 2) and encoded["actions"].shape == (b, m, 2)
    assert trajectories.shape == (b, 3, a, 60, 2)
    torch.testing.assert_close(probabilities.sum(1), torch.ones(b))
    assert torch.all(encoded["world_log_prob"][:, :-1] >= encoded["world_log_prob"][:, 1:])
    assert not encoded["active"][1, 3:].any()
    # the second scene alone gives the same forecast as inside the padded batch
    with torch.no_grad():
        single, _ = model.forecast(scene_inputs(SceneBatch.collate(scenes[1:])), num_worlds=3)
    torch.testing.assert_close(single[0, :, :3], trajectories[1, :, :3], atol=1e-4, rtol=1e-4)


def test_dream_matches_manual_rollout(model):
    batch = straight_batch()
    inputs = scene_inputs(batch)
    with torch.no_grad():
        encoded = model.encode_scene(**inputs)
        rollout = model.dream(encoded, inputs["ego_mask"])
        h, z, state = encoded["h"], encoded["z"], encoded["state"]
        action, target = encoded["actions"][:, 0], encoded["targets"][:, 0]
        positions = []
        n, s = model.config.num_model_steps, model.config.substeps
        for k in range(n):
            ego_state = (state * inputs["ego_mask"][..., None]).sum(1)
            h = model.recurrent(h, z, transition_context(state, ego_state, action), encoded["active"])
            z = model.predictor(h)
            sub, state = integrate(state, model.kinematic_head(z), s)
            positions.append(sub[..., :2])
            ego_now = (state * inputs["ego_mask"][..., None]).sum(1)
            plan = model.planner.plan(
                (z * inputs["ego_mask"][..., None]).sum(1), to_local(target[:, None], ego_now),
                torch.full((batch.batch_size,), (n - k - 1) / n),
            )[:, 0]
            action = to_scene(plan[:, :1], ego_now)[:, 0] - ego_now[:, :2]
    torch.testing.assert_close(rollout["positions"], torch.cat(positions, dim=2))


def test_packed_subgraph_is_the_padded_one():
    """The CPU form (valid vectors only, segment maxima) against the padded form: values and gradients."""
    torch.manual_seed(0)
    subgraph = PolylineSubgraph(5, 32, num_layers=3)
    vectors = torch.randn(3, 4, 6, 5)
    mask = torch.rand(3, 4, 6) > 0.4
    mask[0, 1] = False  # an empty polyline gives out(0)
    mask[1, 2] = True
    vectors[1, 2, 3] = vectors[1, 2, 1]  # a tie inside a polyline
    vectors = torch.where(mask[..., None], vectors, torch.full_like(vectors, 7.0))  # padding must not leak
    weights = torch.randn(3, 4, 32)
    results = []
    for form in (subgraph._forward_padded, subgraph._forward_packed):
        subgraph.zero_grad()
        inputs = vectors.clone().requires_grad_()
        out = form(inputs, mask)
        (out * weights).sum().backward()
        results.append((out.detach(), inputs.grad, {n: p.grad.clone() for n, p in subgraph.named_parameters()}))
    (padded, padded_input_grad, padded_grads), (packed, packed_input_grad, packed_grads) = results
    torch.testing.assert_close(packed, padded)
    torch.testing.assert_close(packed[0, 1], subgraph.out.bias.detach())
    # Within the tie amax splits the gradient and the packed form gives it to one row: the same sum, and the same
    # parameter gradients (the inputs are data, so only those train anything).
    for grads in (packed_input_grad, padded_input_grad):
        grads[1, 2, 1] += grads[1, 2, 3]
        grads[1, 2, 3] = 0
    torch.testing.assert_close(packed_input_grad, padded_input_grad, atol=1e-5, rtol=1e-4)
    for name, grad in padded_grads.items():
        torch.testing.assert_close(packed_grads[name], grad, atol=1e-5, rtol=1e-4, msg=name)
    assert torch.all(packed_input_grad[~mask] == 0)


def test_split_subgraph_is_the_padded_one():
    """The exported form (each layer's linear split into a per-point and a per-polyline half) against the padded
    form, which concatenates and repeats: the same values, empty polylines and padding included."""
    torch.manual_seed(0)
    subgraph = PolylineSubgraph(5, 32, num_layers=3)
    vectors = torch.randn(3, 4, 6, 5)
    mask = torch.rand(3, 4, 6) > 0.4
    mask[0, 1] = False
    mask[2, 3] = True
    vectors = torch.where(mask[..., None], vectors, torch.full_like(vectors, 7.0))
    with torch.no_grad():
        padded, split = subgraph._forward_padded(vectors, mask), subgraph._forward_split(vectors, mask)
    torch.testing.assert_close(split, padded, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(split[0, 1], subgraph.out.bias)
    # a change in the per-polyline half of a layer's weights must show (the split reads both halves)
    with torch.no_grad():
        subgraph.layers[1][0].weight[:, 16:] += torch.randn(16, 16)  # (not a constant: LayerNorm removes a shift)
        assert not torch.allclose(subgraph._forward_split(vectors, mask), split, atol=1e-3)
        torch.testing.assert_close(subgraph._forward_split(vectors, mask), subgraph._forward_padded(vectors, mask),
                                   atol=1e-6, rtol=1e-5)


def test_dream_step_without_a_plan_and_the_planners_first_point(model):
    """``may_use_ego_plan=False`` skips only unused work; ``plan_first_point`` is ``plan``'s first point."""
    batch = straight_batch()
    inputs = scene_inputs(batch)
    with torch.no_grad():
        encoded = model.encode_scene(**inputs)
        b = batch.batch_size
        s = model.config.substeps
        step_inputs = dict(
            h=encoded["h"], z=encoded["z"], state=encoded["state"], action=encoded["actions"][:, 0],
            target=encoded["targets"][:, 0], active=encoded["active"], ego_mask=inputs["ego_mask"],
            remaining=torch.full((b,), 0.5), ego_plan=torch.randn(b, 2 * s, 2),
            use_ego_plan=torch.zeros(b, dtype=torch.bool),
        )
        full = model.dream_step(**step_inputs)
        skipped = model.dream_step(**step_inputs, may_use_ego_plan=False)
        for name, value in full.items():
            torch.testing.assert_close(skipped[name], value, msg=name)
        z_ego = encoded["z"][torch.arange(b), batch.ego_index]
        targets = torch.randn(b, 3, 2) * 20
        remaining = torch.rand(b)
        first = model.planner.plan_first_point(z_ego, targets, remaining)
        torch.testing.assert_close(first, model.planner.plan(z_ego, targets, remaining)[:, :, 0])


def test_ego_plan_replaces_the_ego_dream(model):
    batch = straight_batch()
    inputs = scene_inputs(batch)
    plan = torch.zeros(batch.batch_size, 60, 2)
    plan[..., 0] = torch.arange(1, 61) * 0.1 * 3.0  # 3 m/s straight ahead
    with torch.no_grad():
        trajectories, _ = model.forecast(inputs, num_worlds=1, ego_plan=plan)
    ego = trajectories[torch.arange(batch.batch_size), 0, batch.ego_index]
    torch.testing.assert_close(ego, plan)


def test_phases_alternate_in_blocks_of_optimizer_steps_after_the_warmup():
    """docs/paper_mapping.md's schedule: open loop through the warmup epochs; then blocks of
    ``alternate_every_n_steps`` optimizer steps, open loop on even blocks (global step // n even), dream on odd."""
    vrd = VRD(alternate_every_n_steps=3, open_loop_warmup_epochs=2, **SMALL)
    for epoch in (0, 1):
        assert {vrd.phase(step, epoch) for step in range(12)} == {"open_loop"}
    assert [vrd.phase(step, 2) for step in range(12)] == ["open_loop"] * 3 + ["dream"] * 3 + ["open_loop"] * 3 + [
        "dream"
    ] * 3
    control = VRD(schedule="open_loop_only", **SMALL)
    assert {control.phase(step, epoch) for step in range(8) for epoch in range(3)} == {"open_loop"}


def test_lightning_module_rejects_bad_settings():
    with pytest.raises(ValueError, match="schedule"):
        VRD(schedule="sometimes")
    with pytest.raises(ValueError, match="model_dt_s"):
        VRD(model_dt_s=0.25)
    with pytest.raises(ValueError, match="num_worlds"):
        VRDModel(VRDConfig(**SMALL)).forecast(scene_inputs(straight_batch()), num_worlds=7)


def partially_observed_batch() -> SceneBatch:
    """Agents first seen mid-window, after a gap, and seen only in the past (not at the present)."""
    scenes = [straight_road_scene(6, 3, seed=0), straight_road_scene(4, 2, seed=1)]
    scenes[0].agent_history_mask[1, :25] = False  # first seen at step 25 of 40
    scenes[0].agent_history_mask[2, 10:30] = False  # a gap
    scenes[0].agent_history_mask[3, 20:] = False  # gone before the present
    scenes[1].agent_history_mask[2, :39] = False  # seen at the present only
    return SceneBatch.collate(scenes)


def test_forecast_ignores_what_unobserved_slots_hold(model):
    """Every feature of a history step depends on observed steps only: fill the rest with noise, same forecast."""
    batch = partially_observed_batch()
    inputs = scene_inputs(batch)
    unobserved = ~(batch.agent_history_mask & batch.agent_mask[..., None])
    assert unobserved[batch.agent_mask].any(dim=-1).sum() >= 4
    noisy = dict(inputs)
    generator = torch.Generator().manual_seed(1)
    noise = torch.randn(inputs["agent_history"].shape, generator=generator) * 80.0
    noisy["agent_history"] = torch.where(unobserved[..., None], noise, inputs["agent_history"])
    assert not torch.equal(noisy["agent_history"], inputs["agent_history"])
    with torch.no_grad():
        clean_z = model.encode_scene(**inputs)["z"]
        noisy_z = model.encode_scene(**noisy)["z"]
        clean, _ = model.forecast(inputs, num_worlds=2)
        dirty, _ = model.forecast(noisy, num_worlds=2)
    torch.testing.assert_close(noisy_z, clean_z, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(dirty, clean, atol=1e-4, rtol=1e-4)


def test_every_parameter_takes_part_in_both_phases():
    """What plain DDP needs: each phase's loss reaches every parameter (the scorer heads in the dream too)."""
    torch.manual_seed(0)
    vrd = VRDModel(VRDConfig(**SMALL))
    batch = straight_batch()
    for objective in (vrd.open_loop_losses, vrd.dream_losses):
        vrd.zero_grad(set_to_none=True)
        sum(objective(batch).values()).backward()
        missing = [name for name, p in vrd.named_parameters() if p.grad is None]
        assert not missing, (objective.__name__, missing)


def test_dream_loss_covers_dynamic_agents_by_default():
    torch.manual_seed(0)
    vrd = VRDModel(VRDConfig(**SMALL))
    scenes = [straight_road_scene(5, 3, seed=0), straight_road_scene(3, 2, seed=1)]
    scenes[0].agent_type[3] = int(AgentType.STATIC)
    scenes[1].agent_type[2] = int(AgentType.BACKGROUND)
    batch = SceneBatch.collate(scenes)
    assert loss_agent_mask(batch, "dynamic").tolist() == [[True, True, True, False, True], [True, True, False, False, False]]
    assert torch.equal(loss_agent_mask(batch, "all"), batch.agent_mask)
    # Moving the static agents' ground truth changes the loss over all tracks, not the default one.
    moved = SceneBatch.collate(scenes)
    moved.agent_future[0, 3, :, :2] += 7.0
    moved.agent_future[1, 2, :, :2] -= 5.0
    with torch.no_grad():
        for agents, same in (("dynamic", True), ("all", False)):
            torch.manual_seed(0)
            before = vrd.dream_losses(batch, agents)
            torch.manual_seed(0)
            after = vrd.dream_losses(moved, agents)
            assert torch.equal(before["dream_position"], after["dream_position"]) is same, agents
    with pytest.raises(ValueError, match="loss_agents"):
        loss_agent_mask(batch, "some")


def test_bf16_autocast_training_is_finite_and_learns():
    """bf16-mixed on the CPU: the cosine loss, the softmaxes and the integrator stay in fp32; the loss goes down."""
    torch.manual_seed(0)
    vrd = VRDModel(VRDConfig(**SMALL))
    batch = straight_batch()
    optimizer = torch.optim.AdamW(vrd.parameters(), lr=3e-3)
    totals = {"open_loop": [], "dream": []}
    for step in range(16):
        phase = "open_loop" if step % 2 == 0 else "dream"
        with torch.autocast("cpu", dtype=torch.bfloat16):
            losses = (vrd.open_loop_losses if phase == "open_loop" else vrd.dream_losses)(batch)
            encoded = vrd.encode_scene(**scene_inputs(batch))
        assert all(value.dtype == torch.float32 for value in losses.values())
        assert encoded["world_log_prob"].dtype == torch.float32 and encoded["state"].dtype == torch.float32
        total = sum(losses.values())
        assert torch.isfinite(total), (step, {k: v.item() for k, v in losses.items()})
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        assert all(torch.isfinite(p.grad).all() for p in vrd.parameters() if p.grad is not None)
        optimizer.step()
        totals[phase].append(total.item())
    for phase, values in totals.items():
        assert values[-1] < 0.7 * values[0], (phase, values)


def test_semi_implicit_order_fits_av2_recorded_velocities_best(real_av2_dir):
    """The integrator's order (speed and yaw first, then the position with the new speed) is the one whose one-step
    moves agree best with the velocities Argoverse 2 records: x_{t+1} - x_t against v dt, for moving agents."""
    from datamodules.av2_extractor import extract_scenario

    folder = next(p for p in sorted(real_av2_dir.iterdir()) if p.is_dir())
    scene = extract_scenario(folder, num_history_steps=40, num_future_steps=60)
    states = np.concatenate([scene.agent_history, scene.agent_future], axis=1).astype(np.float64)
    valid = np.concatenate([scene.agent_history_mask, scene.agent_future_mask], axis=1)
    move = states[:, 1:, :2] - states[:, :-1, :2]
    velocity = states[..., 3:5]
    pairs = valid[:, 1:] & valid[:, :-1] & (np.linalg.norm(velocity[:, 1:], axis=-1) > 1.0)
    assert pairs.sum() > 100

    def mean_error(v):
        return np.linalg.norm(move - v * 0.1, axis=-1)[pairs].mean()

    semi_implicit, explicit = mean_error(velocity[:, 1:]), mean_error(velocity[:, :-1])
    assert semi_implicit < 0.9 * explicit, (semi_implicit, explicit)


def smooth_l1(diff: np.ndarray) -> np.ndarray:
    """Smooth-L1 with beta 1, summed over the last axis."""
    absolute = np.abs(diff)
    return np.where(absolute < 1.0, 0.5 * diff**2, absolute - 0.5).sum(-1)


def test_dream_loss_is_the_documented_sum(model):
    """docs/paper_mapping.md's L_dream, computed here from the rollout and the raw ground truth: smooth-L1 on x, y at
    every 10 Hz step and on (a, w) at every model step (backward differences of speed and yaw over one model step,
    clipped to the head's bounds), each averaged over the (agent, step) pairs with ground truth of the dynamic agents
    observed at the present."""
    scenes = [straight_road_scene(5, 3, seed=0), straight_road_scene(4, 2, seed=1)]
    t = np.arange(1, 61) * 0.1
    turning = scenes[0].agent_future[2]  # a turn with braking: nonzero controls to recover
    speed, yaw = 9.0 - 1.2 * t, 0.25 * t
    turning[:, 0] = turning[0, 0] + np.cumsum(speed * np.cos(yaw)) * 0.1
    turning[:, 1] = turning[0, 1] + np.cumsum(speed * np.sin(yaw)) * 0.1
    turning[:, 2], turning[:, 3], turning[:, 4] = yaw, speed * np.cos(yaw), speed * np.sin(yaw)
    scenes[0].agent_future_mask[1, 37:] = False  # a partial future
    scenes[0].agent_type[3] = int(AgentType.STATIC)  # not a dynamic object
    scenes[1].agent_history_mask[3, -1] = False  # not observed at the present: not in the dream
    batch = SceneBatch.collate(scenes)
    with torch.no_grad():
        losses = model.dream_losses(batch)
        rollout = model.dream(model.encode_scene(**scene_inputs(batch)), batch.ego_mask())

    cfg = model.config
    s, dt = cfg.substeps, cfg.model_dt_s
    agent_mask = batch.agent_mask.numpy()
    dynamic = np.isin(batch.agent_type.numpy(), [int(k) for k in (AgentType.VEHICLE, AgentType.PEDESTRIAN,
                                                                   AgentType.MOTORCYCLIST, AgentType.CYCLIST,
                                                                   AgentType.BUS)])
    covered = agent_mask & dynamic & batch.agent_history_mask[:, :, -1].numpy()
    valid = batch.agent_future_mask.numpy() & covered[..., None]
    position = smooth_l1(rollout["positions"].numpy() - batch.agent_future[..., :2].numpy())[valid].mean()

    full = np.concatenate([batch.agent_history.numpy(), batch.agent_future.numpy()], axis=2)
    full_mask = np.concatenate([batch.agent_history_mask.numpy(), batch.agent_future_mask.numpy()], axis=2)
    index = 39 + s * np.arange(cfg.num_model_steps + 1)
    x = full[:, :, index]
    v = np.hypot(x[..., 3], x[..., 4])
    heading = np.where(v > 1.0, np.arctan2(x[..., 4], x[..., 3]), x[..., 2])
    accel = np.clip(np.diff(v, axis=-1) / dt, -8.0, 8.0)
    turn = np.diff(heading, axis=-1)
    yaw_rate = np.clip(np.arctan2(np.sin(turn), np.cos(turn)) / dt, -1.5, 1.5)
    pairs = full_mask[:, :, index][..., 1:] & full_mask[:, :, index][..., :-1] & covered[..., None]
    controls = smooth_l1(rollout["controls"].numpy() - np.stack([accel, yaw_rate], axis=-1))[pairs].mean()

    assert np.abs(np.stack([accel, yaw_rate], -1)[pairs]).max() > 0.5  # the turn is in the sum
    assert losses["dream_position"].item() == pytest.approx(position, rel=1e-5)
    assert losses["dream_kinematic"].item() == pytest.approx(controls, rel=1e-5)


def test_training_losses_ignore_what_unobserved_and_padded_slots_hold():
    """Both phases' losses read ground truth only where a mask says there is some: noise in the unobserved history
    and future steps and in the padded agents' rows leaves every loss as it was."""
    torch.manual_seed(0)
    vrd = VRDModel(VRDConfig(**SMALL))
    batch = partially_observed_batch()
    batch.agent_future_mask[0, 4, 20:] = False  # a partial future
    generator = torch.Generator().manual_seed(2)

    def noisy(batch):
        real = batch.agent_mask[..., None]
        history, future = batch.agent_history_mask & real, batch.agent_future_mask & real
        return dataclasses.replace(
            batch,
            agent_history=torch.where(history[..., None], batch.agent_history,
                                      torch.randn(batch.agent_history.shape, generator=generator) * 60),
            agent_future=torch.where(future[..., None], batch.agent_future,
                                     torch.randn(batch.agent_future.shape, generator=generator) * 60),
        )  # fmt: skip

    with torch.no_grad():
        for objective in (vrd.open_loop_losses, vrd.dream_losses):
            first, second = objective(noisy(batch)), objective(noisy(batch))
            for name, value in first.items():
                torch.testing.assert_close(second[name], value, atol=1e-5, rtol=1e-5, msg=name)


def ego_future_with_gaps(scenes, fill: float) -> SceneBatch:
    """The scenes with scene 0's ego unobserved at model steps 1 and 3 of its future, those rows set to ``fill``."""
    batch = SceneBatch.collate(scenes)
    substeps = VRDConfig(**SMALL).substeps
    missing = [substeps - 1, 3 * substeps - 1]
    batch.agent_future_mask[0, 0, missing] = False
    batch.agent_future[0, 0, missing] = fill
    return batch


def test_open_loop_losses_count_only_the_steps_where_the_ego_is_observed():
    """An ego unobserved at teacher steps (its rows NaN, or anything) supervises nothing there: the losses do not
    depend on what those rows hold; the trajectory loss is the mean, over the teacher starts that supervise
    something, of the smooth-L1 mean over the observed steps (a hand loop); and a scene whose ego action is
    unknown leaves the world-model loss (it equals the other scene's alone)."""
    torch.manual_seed(0)
    vrd = VRDModel(VRDConfig(**SMALL))
    cfg = vrd.config
    scenes = [straight_road_scene(6, 3, seed=0), straight_road_scene(4, 2, seed=1)]
    with torch.no_grad():
        by_fill = [vrd.open_loop_losses(ego_future_with_gaps(scenes, fill)) for fill in (0.0, 1e3, math.nan)]
        alone = vrd.open_loop_losses(SceneBatch.collate(scenes[1:]))
        single = ego_future_with_gaps(scenes[:1], math.nan)
        losses = vrd.open_loop_losses(single)
    for name in by_fill[0]:
        assert all(torch.isfinite(losses[name]) for losses in by_fill), name
        for other in by_fill[1:]:
            torch.testing.assert_close(other[name], by_fill[0][name], atol=1e-6, rtol=1e-6, msg=name)
    torch.testing.assert_close(by_fill[0]["world_model"], alone["world_model"], atol=1e-5, rtol=1e-5)

    # The hand loop over the one scene: plans from each teacher start j where the ego is observed, scored on the
    # observed steps after it, in the ego's frame at j.
    s, n, obs = cfg.substeps, cfg.num_model_steps, single.num_history_steps
    full_mask = torch.cat([single.agent_history_mask, single.agent_future_mask], dim=2)
    full = torch.where(full_mask[..., None], torch.cat([single.agent_history, single.agent_future], dim=2), 0.0)
    ego = full[0, 0, obs - 1 :: s].numpy()  # (n + 1, 5) the ego at the model steps
    observed = full_mask[0, 0, obs - 1 :: s].numpy()
    speed = np.hypot(ego[:, 3], ego[:, 4])
    yaw = np.where(speed > 1.0, np.arctan2(ego[:, 4], ego[:, 3]), ego[:, 2])
    with torch.no_grad():
        map_tokens = vrd.encoder.encode_map(single.map_points, single.map_point_mask, single.map_type)
    per_start = []
    for j in range(cfg.sequence_length + 1):
        if not observed[j]:
            continue
        rotation = np.array([[np.cos(yaw[j]), np.sin(yaw[j])], [-np.sin(yaw[j]), np.cos(yaw[j])]])
        local = (ego[:, :2] - ego[j, :2]) @ rotation.T
        with torch.no_grad():
            z = vrd.encoder(full[:, :, j * s : j * s + obs], full_mask[:, :, j * s : j * s + obs], single.agent_type,
                            map_tokens, single.map_mask)[0][:, 0]  # fmt: skip
            plan = vrd.planner.plan(z, torch.from_numpy(local[None, -1:]).float(), torch.tensor([(n - j) / n]))
        plan = plan[0, 0].numpy()
        steps = [k for k in range(j + 1, n + 1) if observed[k]]
        per_start.append(np.mean([smooth_l1(plan[k - j - 1] - local[k]) for k in steps]))
    assert len(per_start) == 2  # start 1 is unobserved: it supervises nothing, and is no 0 in the mean
    assert losses["trajectory"].item() == pytest.approx(np.mean(per_start), rel=1e-5)
