"""VRD's modules: shapes and masks, the kinematic model, the cosine loss, TNT sampling, and the dream."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from datamodules.batch import SceneBatch
from datamodules.vocabulary import PolylineType
from model_fixtures import straight_batch, straight_road_scene
from vrd_lightning.model.kinematics import circle_radius, controls_from_states, integrate
from vrd_lightning.model.rssm import modified_cosine_loss, transition_context
from vrd_lightning.model.tnt import sample_target_candidates, to_local, to_scene
from vrd_lightning.model.world_model import VRDConfig, VRDModel, scene_inputs
from vrd_lightning.module import VRD

SMALL = dict(hidden_dim=32, global_layers=1, num_candidates=32, num_targets=4)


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
    # The discrete points lie on one circle; its radius tends to v / w as dt -> 0.
    radius = circle_radius(speed, yaw_rate)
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


def test_ego_plan_replaces_the_ego_dream(model):
    batch = straight_batch()
    inputs = scene_inputs(batch)
    plan = torch.zeros(batch.batch_size, 60, 2)
    plan[..., 0] = torch.arange(1, 61) * 0.1 * 3.0  # 3 m/s straight ahead
    with torch.no_grad():
        trajectories, _ = model.forecast(inputs, num_worlds=1, ego_plan=plan)
    ego = trajectories[torch.arange(batch.batch_size), 0, batch.ego_index]
    torch.testing.assert_close(ego, plan)


def test_lightning_module_rejects_bad_settings():
    with pytest.raises(ValueError, match="schedule"):
        VRD(schedule="sometimes")
    with pytest.raises(ValueError, match="model_dt_s"):
        VRD(model_dt_s=0.25)
    with pytest.raises(ValueError, match="num_worlds"):
        VRDModel(VRDConfig(**SMALL)).forecast(scene_inputs(straight_batch()), num_worlds=7)
