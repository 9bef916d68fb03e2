"""Overlap and off-road rates against hand-computed cases (boxes and polygons worked out on paper)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from vrd_lightning.metrics import OffRoadRate, OverlapRate, boxes_overlap, box_corners, rollout_headings


def straight(x0: float, y0: float, vx: float, vy: float, steps: int = 30) -> np.ndarray:
    t = np.arange(1, steps + 1) * 0.1
    return np.stack([x0 + vx * t, y0 + vy * t], -1)


def present_state(x0, y0, heading):
    return [x0, y0, heading, 0.0, 0.0]


def test_head_on_boxes_overlap_after_2_5_s():
    # A: 4 x 2 m at (0, 0) driving +x at 1 m/s; B: 4 x 2 m at (9, 0) driving -x at 1 m/s. A's front is at 2 + t and
    # B's rear at 7 - t: they overlap once 2 + t > 7 - t, i.e. after t = 2.5 s (step 25). C stands 10 m aside.
    traj = np.stack([straight(0, 0, 1, 0), straight(9, 0, -1, 0), straight(0, 10, 0, 0)])[None]
    present = torch.tensor([[present_state(0, 0, 0.0), present_state(9, 0, math.pi), present_state(0, 10, 0.3)]])
    size = torch.tensor([[[4.0, 2.0], [4.0, 2.0], [4.5, 1.9]]])
    everyone = torch.ones(1, 3, dtype=torch.bool)
    for steps, expected in ((30, 2 / 3), (25, 0.0), (26, 2 / 3)):
        metric = OverlapRate(steps)
        metric.update(torch.from_numpy(traj), present, everyone, size, everyone)
        assert float(metric.compute()) == pytest.approx(expected), steps
    # Only scored agents count in the rate, but every forecast agent can be hit: score C and B only.
    metric = OverlapRate(30)
    metric.update(torch.from_numpy(traj), present, everyone, size, torch.tensor([[False, True, True]]))
    assert float(metric.compute()) == pytest.approx(0.5)
    # An agent not observed at the present has no forecast box, so B overlaps nobody.
    metric = OverlapRate(30)
    metric.update(torch.from_numpy(traj), present, torch.tensor([[False, True, True]]), size, everyone)
    assert float(metric.compute()) == pytest.approx(0.0)


@pytest.mark.parametrize("gap, expected", [(2.3, True), (2.5, False)])
def test_rotated_box_by_separating_axes(gap, expected):
    # A 2 x 2 square turned 45 deg reaches x = sqrt(2) = 1.414; an axis-aligned 2 x 2 square at x = gap starts at
    # gap - 1: 1.3 (overlap) or 1.5 (apart, though their bounding circles overlap).
    a = box_corners(torch.zeros(2, dtype=torch.float64), torch.tensor(math.pi / 4, dtype=torch.float64),
                    torch.tensor([2.0, 2.0]))  # fmt: skip
    b = box_corners(torch.tensor([gap, 0.0], dtype=torch.float64), torch.tensor(0.0, dtype=torch.float64),
                    torch.tensor([2.0, 2.0]))  # fmt: skip
    assert bool(boxes_overlap(a, b)) is expected
    assert bool(boxes_overlap(b, a)) is expected


def test_rollout_heading_follows_motion_and_keeps_it_when_standing():
    traj = torch.tensor([[[1.0, 1.0], [1.0, 1.0], [1.0, 2.0]]], dtype=torch.float64)
    heading = rollout_headings(traj, torch.zeros(1, 2, dtype=torch.float64), torch.tensor([0.7], dtype=torch.float64))
    np.testing.assert_allclose(heading[0].numpy(), [math.pi / 4, math.pi / 4, math.pi / 2])
    standing = rollout_headings(torch.zeros(1, 3, 2, dtype=torch.float64), torch.zeros(1, 2, dtype=torch.float64),
                                torch.tensor([0.7], dtype=torch.float64))  # fmt: skip
    np.testing.assert_allclose(standing[0].numpy(), [0.7, 0.7, 0.7])


def _polygons(*rings):
    width = max(len(r) for r in rings)
    points = np.zeros((len(rings), width, 2))
    mask = np.zeros((len(rings), width), bool)
    for i, ring in enumerate(rings):
        points[i, : len(ring)] = ring
        mask[i, : len(ring)] = True
    return torch.from_numpy(points)[None], torch.from_numpy(mask)[None], torch.ones(1, len(rings), dtype=torch.bool)


def test_off_road_rate_on_an_l_shaped_road():
    # Drivable: [0, 10] x [-2, 2] and [8, 10] x [-2, 20] (an L). A drives +x from (1, 0) at 1 m/s: inside for 3 s.
    # B drives +y from (1, 0) at 1.05 m/s: leaves y = 2 after 1.9 s. C turns into the second rectangle along
    # x = 9, y from 0 up at 5 m/s (15 m in 3 s): inside the union though outside the first rectangle. D (a
    # pedestrian, not in the vehicle mask) walks off the road and does not count.
    road = _polygons(np.array([[0, -2], [10, -2], [10, 2], [0, 2]]), np.array([[8, -2], [10, -2], [10, 20], [8, 20]]))
    traj = np.stack([straight(1, 0, 1, 0), straight(1, 0, 0, 1.05), straight(9, 0, 0, 5), straight(1, 0, 0, -5)])
    vehicles = torch.tensor([[True, True, True, False]])
    for steps, expected in ((30, 1 / 3), (19, 0.0), (20, 1 / 3)):
        metric = OffRoadRate(steps)
        metric.update(torch.from_numpy(traj)[None], vehicles, *road)
        assert float(metric.compute()) == pytest.approx(expected), steps
    # A scene without any drivable polygon is left out; with nothing to rate, the rate is NaN.
    metric = OffRoadRate(30)
    empty = torch.zeros(1, 0, 1, 2), torch.zeros(1, 0, 1, dtype=torch.bool), torch.zeros(1, 0, dtype=torch.bool)
    metric.update(torch.from_numpy(traj)[None], vehicles, *empty)
    assert math.isnan(float(metric.compute()))
    metric.update(torch.from_numpy(traj)[None], vehicles, *road)
    assert float(metric.compute()) == pytest.approx(1 / 3)


def test_a_scene_keeps_the_drivable_area_near_every_scored_agent():
    """A site wider than the map radius: the road under a scored agent 300 m from the ego is kept, so the agent is
    not off-road for want of map; the road under an unscored agent as far away is not needed and is left out."""
    from datamodules.scene import make_scene

    def square(cx, cy, half=10.0):
        return np.array([[cx - half, cy - half], [cx + half, cy - half], [cx + half, cy + half], [cx - half, cy + half]])

    steps = 5
    states = np.zeros((3, steps, 5))
    states[:, :, 3] = 1.0  # moving along +x in the dataset frame
    states[1, :, 0] = 300.0  # scored, far
    states[2, :, 1] = -300.0  # not scored, as far
    scene = make_scene(
        scenario_id="wide", track_ids=["ego", "far_scored", "far_unscored"], states=states,
        valid=np.ones((3, steps), bool), agent_type=np.zeros(3, np.int64), scored_mask=np.array([True, True, False]),
        ego_index=0, present_index=steps - 1, num_history_steps=steps, num_future_steps=0, polylines=[],
        polyline_types=[], map_radius_m=150.0, has_future=False,
        drivable_polygons=[square(0, 0), square(300, 0), square(0, -300)],
    )
    kept_centres = sorted(tuple(np.round(ring.mean(axis=0)).astype(int)) for ring in scene.drivable_points)
    # The scene frame is centred on the ego, heading +x: the dataset's (300, 0) stays (300, 0).
    assert kept_centres == [(0, 0), (300, 0)]
    rate = OffRoadRate(1)
    trajectories = torch.tensor([[[[0.0, 0.0]], [[300.0, 0.0]], [[0.0, -300.0]]]])
    rate.update(trajectories, torch.tensor([[True, True, False]]), torch.from_numpy(scene.drivable_points)[None],
                torch.from_numpy(scene.drivable_point_mask)[None], torch.ones(1, len(scene.drivable_points), dtype=torch.bool))
    assert float(rate.compute()) == 0.0


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_a_non_finite_forecast_fails_both_checks(bad):
    """A diverged forecast (NaN or inf at one step) is never rated as passing: it overlaps (its NaN distances
    compared as never close, so a diverged model scored a perfect 0 %) and is off-road, as it is a miss in
    MultiWorldMetrics. A step past the checked horizon does not count."""
    # Overlap: A and B head-on as above (apart for the first 25 steps), C alone 10 m aside, bad at step 10.
    traj = np.stack([straight(0, 0, 1, 0), straight(9, 0, -1, 0), straight(0, 10, 0, 0)])[None]
    traj[0, 2, 9] = bad
    present = torch.tensor([[present_state(0, 0, 0.0), present_state(9, 0, math.pi), present_state(0, 10, 0.3)]])
    size = torch.tensor([[[4.0, 2.0], [4.0, 2.0], [4.5, 1.9]]])
    everyone = torch.ones(1, 3, dtype=torch.bool)
    for steps, expected in ((20, 1 / 3), (9, 0.0), (30, 1.0)):  # C only; none (step 10 not checked); all three
        overlap = OverlapRate(steps)
        overlap.update(torch.from_numpy(traj), present, everyone, size, everyone)
        assert float(overlap.compute()) == pytest.approx(expected), steps
    alone = OverlapRate(20)  # a scene of one agent: nothing to overlap, still a failed forecast
    alone.update(torch.from_numpy(traj[:, 2:]), present[:, 2:], everyone[:, 2:], size[:, 2:], everyone[:, 2:])
    assert float(alone.compute()) == 1.0

    # Off-road on the L-shaped road above: A and C inside for 3 s; B inside for its first 19 steps, bad at step 10.
    road = _polygons(np.array([[0, -2], [10, -2], [10, 2], [0, 2]]), np.array([[8, -2], [10, -2], [10, 20], [8, 20]]))
    traj = np.stack([straight(1, 0, 1, 0), straight(1, 0, 0, 1.05), straight(9, 0, 0, 5)])
    traj[1, 9] = bad
    for steps, expected in ((19, 1 / 3), (9, 0.0)):
        offroad = OffRoadRate(steps)
        offroad.update(torch.from_numpy(traj)[None], torch.ones(1, 3, dtype=torch.bool), *road)
        assert float(offroad.compute()) == pytest.approx(expected), steps
