"""Forecasting metrics as torchmetrics, so DDP reduces them: Argoverse 2's multi-world avgMinADE, avgMinFDE and
actorMR, and the joint-consistency overlap and off-road rates."""

from __future__ import annotations

import math

import numpy as np
import torch
from torchmetrics import Metric


class MultiWorldMetrics(Metric):
    """Scene-level forecasting metrics over ``K`` joint worlds, as Argoverse 2 defines them.

    For each scene, each world's mean FDE over the scored agents is computed, and the world with the lowest one is
    the scene's best world. ``minADE`` and ``minFDE`` are that world's mean ADE and FDE over the scored agents,
    averaged over scenes; ``actorMR`` pools the scored agents of all scenes and counts those whose final error in
    the best world exceeds ``miss_threshold_m``. With ``K = 1`` these are the paper's minADE1, minFDE1, actorMR1.

    Edge cases, so that no average is a number that does not mean what it says:

    - An agent is scored only where ``scored_mask`` is set *and* (when ``truth_mask`` is given) it has ground truth
      at every scored step: an error against the zeros of a missing step would be a distance to the scene origin.
      A scene left without a scored agent (every agent invalid at the last step, or none scored) is left out of
      every average and of ``num_scenarios``.
    - With no scored agent at all, ``minADE``, ``minFDE`` and ``actorMR`` are NaN (nothing was measured), not 0.
    - A NaN or infinite forecast (a diverged model) has an infinite error. A world holding one for a scored agent
      at any scored step is never a scene's best world while another world is finite; a scene with no finite
      world has infinite ``minADE`` and ``minFDE`` (so the averages are ``inf``: the model diverged, which no
      finite number would say) and all its scored agents are misses. ``num_nonfinite_agents`` counts the scored
      agents with a non-finite forecast in their scene's best world.

    Parameters
    ----------
    num_steps : horizon prefix to score, in 10 Hz steps (30 for 3 s, 60 for 6 s).
    miss_threshold_m : a miss is a final error above this, in metres (2 m in Argoverse 2).
    """

    full_state_update = False
    STATES = ("sum_ade", "sum_fde", "num_scenes", "num_misses", "num_agents", "num_nonfinite_agents")

    def __init__(self, num_steps: int, miss_threshold_m: float = 2.0):
        super().__init__()
        self.num_steps = num_steps
        self.miss_threshold_m = miss_threshold_m
        for name in self.STATES:
            self.add_state(name, default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, forecasts: torch.Tensor, ground_truth: torch.Tensor, scored_mask: torch.Tensor,
               truth_mask: torch.Tensor | None = None) -> None:  # fmt: skip
        """Add a batch.

        Parameters
        ----------
        forecasts : (B, K, A, H, 2) joint worlds, in any frame shared with the ground truth.
        ground_truth : (B, A, H, 2)
        scored_mask : (B, A) bool -- the agents to score.
        truth_mask : (B, A, H) bool, optional -- steps with ground truth; a scored agent without it at every scored
            step is not scored.
        """
        if forecasts.dim() != 5 or forecasts.shape[-1] != 2:
            raise ValueError(f"forecasts must be (B, K, A, H, 2), got {tuple(forecasts.shape)}")
        steps = self.num_steps
        if forecasts.shape[3] < steps or ground_truth.shape[2] < steps:
            raise ValueError(f"need {steps} steps, got forecasts {forecasts.shape[3]}, truth {ground_truth.shape[2]}")
        if truth_mask is not None:
            scored_mask = scored_mask & truth_mask[:, :, :steps].all(dim=-1)
        errors = torch.linalg.norm(
            forecasts[:, :, :, :steps].double() - ground_truth[:, None, :, :steps].double(), dim=-1
        )  # (B, K, A, steps)
        # NaN (a diverged model) compares as neither larger nor smaller: as an infinite error it ranks and misses.
        errors = torch.nan_to_num(errors, nan=torch.inf)
        scored = scored_mask[:, None, :]
        num_scored = scored_mask.sum(-1).to(errors.dtype)  # (B,)
        has_scored = num_scored > 0
        denominator = num_scored.clamp(min=1)[:, None]
        # where(), not a product with the mask: inf * 0 would be NaN for the agents that are not scored.
        world_ade = torch.where(scored, errors.mean(-1), 0.0).sum(-1) / denominator  # (B, K)
        final = errors[..., -1]  # (B, K, A)
        world_fde = torch.where(scored, final, 0.0).sum(-1) / denominator
        # A world with a non-finite step for a scored agent (its final step may still be finite) ranks last.
        finite_world = ~(torch.isinf(errors) & scored[..., None]).flatten(2).any(-1)  # (B, K)
        best = torch.where(finite_world, world_fde, torch.inf).argmin(dim=1)  # (B,)
        rows = torch.arange(best.shape[0], device=best.device)
        best_finite = finite_world[rows, best]  # (B,): False where every world diverged
        self.sum_ade += torch.where(best_finite, world_ade[rows, best], torch.inf)[has_scored].sum()
        self.sum_fde += torch.where(best_finite, world_fde[rows, best], torch.inf)[has_scored].sum()
        self.num_scenes += has_scored.sum()
        best_final = final[rows, best]  # (B, A)
        missed = (best_final > self.miss_threshold_m) | ~best_finite[:, None]
        self.num_misses += (missed & scored_mask).sum()
        self.num_agents += scored_mask.sum()
        best_errors = errors[rows, best]  # (B, A, steps)
        self.num_nonfinite_agents += (torch.isinf(best_errors).any(-1) & scored_mask).sum()

    def compute(self) -> dict[str, torch.Tensor]:
        """``minADE``, ``minFDE``, ``actorMR`` (NaN when no agent was scored) and the counts."""
        nan = torch.full_like(self.num_scenes, torch.nan)
        return {
            "minADE": self.sum_ade / self.num_scenes if self.num_scenes > 0 else nan,
            "minFDE": self.sum_fde / self.num_scenes if self.num_scenes > 0 else nan,
            "actorMR": self.num_misses / self.num_agents if self.num_agents > 0 else nan,
            "num_scenarios": self.num_scenes,
            "num_scored_agents": self.num_agents,
            "num_nonfinite_agents": self.num_nonfinite_agents,
        }


def metrics_for_json(results: dict[str, float | int | None]) -> dict[str, float | int | None]:
    """``results`` with each value that is not a finite number as None (JSON's ``null``).

    ``json.dumps`` writes NaN and infinity as the bare tokens ``NaN`` and ``Infinity``, which are not JSON: strict
    parsers (``jq``, JavaScript's ``JSON.parse``, Go, Rust) reject the whole file. A null metric is NaN (nothing to
    score: no scored agent, or no drivable area) or infinite (a diverged model, whose agents
    ``num_nonfinite_agents*`` counts); :func:`describe_nonfinite` says which.
    """
    return {key: value if value is None or math.isfinite(value) else None for key, value in results.items()}


def describe_nonfinite(results: dict[str, float | int | None]) -> str:
    """The metrics of ``results`` that are NaN or infinite, and what that means, for a person to read
    (``"offRoadRate1_3s, offRoadRate1_6s are NaN (nothing to score)"``); ``""`` when all are finite."""
    groups = {"NaN (nothing to score)": [], "infinite (a diverged model)": []}
    for key, value in results.items():
        if value is not None and math.isnan(value):
            groups["NaN (nothing to score)"].append(key)
        elif value is not None and math.isinf(value):
            groups["infinite (a diverged model)"].append(key)
    return "; ".join(f"{', '.join(keys)} {'is' if len(keys) == 1 else 'are'} {what}"
                     for what, keys in groups.items() if keys)  # fmt: skip


def horizon_label(num_steps: int) -> str:
    """``30`` -> ``"3s"``; ``25`` -> ``"2.5s"``."""
    seconds = num_steps / 10
    return f"{seconds:g}s"


def scored_horizons(num_future_steps: int) -> list[int]:
    """The horizons reported for a dataset horizon: 3 s always (when it fits), and the full horizon."""
    steps = [s for s in (30,) if s < num_future_steps]
    return steps + [num_future_steps]


# --------------------------------------------------------------------------------------------------------------------
# Joint-forecast consistency: overlap and off-road rates (Waymo's sim-agents checks, on one joint world)
# --------------------------------------------------------------------------------------------------------------------


def rollout_headings(trajectories: torch.Tensor, present_xy: torch.Tensor, present_heading: torch.Tensor,
                     min_step_m: float = 0.05) -> torch.Tensor:  # fmt: skip
    """Each step's heading of a forecast: the direction of its last displacement longer than ``min_step_m``.

    A forecast gives positions only; a box needs a heading. Where an agent has not yet moved ``min_step_m`` in a
    step (standing, or a pedestrian shuffling), the heading it last had is kept, starting from ``present_heading``.

    Parameters
    ----------
    trajectories : (..., H, 2) positions after the present.
    present_xy : (..., 2); present_heading : (...).

    Returns
    -------
    (..., H) radians.
    """
    previous = torch.cat([present_xy[..., None, :], trajectories[..., :-1, :]], dim=-2)
    step = trajectories - previous
    moving = torch.linalg.norm(step, dim=-1) > min_step_m
    angle = torch.atan2(step[..., 1], step[..., 0])
    horizon = trajectories.shape[-2]
    index = torch.where(moving, torch.arange(horizon, device=trajectories.device), -1)
    last = torch.cummax(index, dim=-1).values  # the latest moving step so far, -1 if none
    gathered = torch.gather(angle, -1, last.clamp(min=0))
    return torch.where(last >= 0, gathered, present_heading[..., None].to(angle.dtype))


def box_corners(center: torch.Tensor, heading: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
    """(..., 4, 2) corners of boxes with centres (..., 2), headings (...) and (length, width) sizes (..., 2)."""
    half = size / 2
    signs = torch.tensor([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]], device=center.device, dtype=center.dtype)
    local = signs * half[..., None, :].to(center.dtype)  # (..., 4, 2)
    cos, sin = torch.cos(heading)[..., None], torch.sin(heading)[..., None]
    x = local[..., 0] * cos - local[..., 1] * sin
    y = local[..., 0] * sin + local[..., 1] * cos
    return torch.stack([x, y], dim=-1) + center[..., None, :]


def boxes_overlap(corners_a: torch.Tensor, corners_b: torch.Tensor) -> torch.Tensor:
    """Whether two sets of convex quadrilaterals (..., 4, 2) intersect (interiors), by the separating-axis test.

    Two boxes are apart exactly when some edge normal of either separates their projections; touching edges count
    as apart.
    """
    def axes(corners: torch.Tensor) -> torch.Tensor:
        edges = torch.roll(corners, -1, dims=-2) - corners  # (..., 4, 2); two of them suffice for a rectangle
        return torch.stack([-edges[..., :2, 1], edges[..., :2, 0]], dim=-1)  # (..., 2, 2)

    corners_a, corners_b = torch.broadcast_tensors(corners_a, corners_b)
    normals = torch.cat([axes(corners_a), axes(corners_b)], dim=-2)  # (..., 4, 2)
    proj_a = torch.einsum("...kd,...cd->...kc", normals, corners_a)  # (..., 4 axes, 4 corners)
    proj_b = torch.einsum("...kd,...cd->...kc", normals, corners_b)
    separated = (proj_a.max(-1).values <= proj_b.min(-1).values) | (proj_b.max(-1).values <= proj_a.min(-1).values)
    return ~separated.any(dim=-1)


class OverlapRate(Metric):
    """The share of scored agents whose forecast box overlaps another agent's forecast box at some step.

    Every agent observed at the present step is forecast and has a box (its recorded length and width, or the class
    defaults of :data:`datamodules.vocabulary.DEFAULT_AGENT_SIZE`) whose heading follows its forecast
    (:func:`rollout_headings`). A scored agent counts once however many steps or agents it overlaps.

    A scored agent whose forecast is NaN or infinite at some checked step (a diverged model) counts as overlapping:
    its box is nowhere, so it is rated as failing the check, never as passing it (as :class:`MultiWorldMetrics`
    rates it a miss, and :class:`OffRoadRate` off-road). Its box overlaps no other agent's.

    Parameters
    ----------
    num_steps : horizon prefix to check, in 10 Hz steps.
    """

    full_state_update = False

    def __init__(self, num_steps: int):
        super().__init__()
        self.num_steps = num_steps
        for name in ("num_overlapping", "num_agents"):
            self.add_state(name, default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, trajectories: torch.Tensor, present: torch.Tensor, present_mask: torch.Tensor,
               agent_size: torch.Tensor, scored_mask: torch.Tensor) -> None:  # fmt: skip
        """Add a batch.

        Parameters
        ----------
        trajectories : (B, A, H, 2) one joint world.
        present : (B, A, 5) present states (x, y, heading, ...), in the trajectories' frame.
        present_mask : (B, A) bool -- agents that are forecast (observed at the present).
        agent_size : (B, A, 2) length, width.
        scored_mask : (B, A) bool.
        """
        steps = self.num_steps
        scored_mask = scored_mask & present_mask  # an agent without a forecast box is not rated
        traj = trajectories[:, :, :steps].double()
        heading = rollout_headings(traj, present[..., :2].double(), present[..., 2].double())
        corners = box_corners(traj, heading, agent_size[:, :, None, :].double())  # (B, A, H, 4, 2)
        radius = 0.5 * torch.linalg.norm(agent_size.double(), dim=-1)  # (B, A): half the diagonal
        # A non-finite forecast fails the check; otherwise NaN distances would compare as never close, a 0 % rate.
        overlapping = ~torch.isfinite(traj).all(dim=-1).all(dim=-1) & scored_mask  # (B, A)
        # Per scene, only pairs whose bounding circles meet at a step go through the separating-axis test.
        for b in range(traj.shape[0]):
            rows = torch.nonzero(scored_mask[b]).flatten()
            cols = torch.nonzero(present_mask[b]).flatten()
            if len(rows) == 0 or len(cols) < 2:
                continue
            distance = torch.linalg.norm(traj[b, rows][:, None] - traj[b, cols][None], dim=-1)  # (S, C, H)
            close = distance < (radius[b, rows][:, None] + radius[b, cols][None, :])[..., None]
            close &= (rows[:, None] != cols[None, :])[..., None]
            i, j, h = torch.nonzero(close, as_tuple=True)
            if len(i) == 0:
                continue
            hits = boxes_overlap(corners[b, rows[i], h], corners[b, cols[j], h])
            overlapping[b, rows[i[hits]]] = True
        self.num_overlapping += overlapping.sum()
        self.num_agents += scored_mask.sum()

    def compute(self) -> torch.Tensor:
        """The rate; NaN when no agent was scored."""
        return self.num_overlapping / self.num_agents if self.num_agents > 0 else torch.full_like(self.num_agents, torch.nan)


def points_in_polygons(points: np.ndarray, polygons: np.ndarray, polygon_mask: np.ndarray,
                       valid: np.ndarray) -> np.ndarray:  # fmt: skip
    """Whether each point (N, 2) lies inside any valid ring of ``polygons`` (Q, M, 2) with point mask (Q, M)."""
    from matplotlib.path import Path as MplPath

    inside = np.zeros(len(points), dtype=bool)
    for ring, mask, ok in zip(polygons, polygon_mask, valid):
        if not ok or mask.sum() < 3:
            continue
        todo = ~inside
        if not todo.any():
            break
        inside[todo] |= MplPath(ring[mask]).contains_points(points[todo])
    return inside


class OffRoadRate(Metric):
    """The share of scored road vehicles whose forecast centre leaves the drivable area at some step.

    The drivable area is the union of the scene's drivable polygons (AV2's drivable areas, the lanelet outlines of
    the Lanelet2 datasets, highD's carriageways). Scenes without any polygon are left out. Road vehicles are
    :data:`datamodules.vocabulary.ROAD_VEHICLE_TYPES`.

    A scored vehicle whose forecast is NaN or infinite at some checked step (a diverged model) counts as off-road,
    never as on it, as :class:`OverlapRate` counts it overlapping and :class:`MultiWorldMetrics` a miss.
    """

    full_state_update = False

    def __init__(self, num_steps: int):
        super().__init__()
        self.num_steps = num_steps
        for name in ("num_offroad", "num_vehicles"):
            self.add_state(name, default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, trajectories: torch.Tensor, vehicle_mask: torch.Tensor, drivable_points: torch.Tensor,
               drivable_point_mask: torch.Tensor, drivable_mask: torch.Tensor) -> None:  # fmt: skip
        """Add a batch: trajectories (B, A, H, 2), vehicle_mask (B, A) bool (scored road vehicles), drivable
        polygons (B, Q, M, 2) with masks (B, Q, M) and (B, Q), in the trajectories' frame."""
        traj = trajectories[:, :, : self.num_steps].detach().double().cpu().numpy()
        vehicles = vehicle_mask.cpu().numpy()
        polygons = drivable_points.detach().double().cpu().numpy()
        point_mask = drivable_point_mask.cpu().numpy()
        polygon_mask = drivable_mask.cpu().numpy()
        offroad = count = 0
        for b in range(traj.shape[0]):
            rows = np.flatnonzero(vehicles[b])
            if len(rows) == 0 or not polygon_mask[b].any():
                continue
            points = traj[b, rows].reshape(-1, 2)
            inside = points_in_polygons(points, polygons[b], point_mask[b], polygon_mask[b]).reshape(len(rows), -1)
            # Said here, not left to matplotlib's point test (which rates a NaN point as outside today).
            finite = np.isfinite(traj[b, rows]).all(axis=(1, 2))
            offroad += int(((~inside).any(axis=1) | ~finite).sum())
            count += len(rows)
        self.num_offroad += offroad
        self.num_vehicles += count

    def compute(self) -> torch.Tensor:
        """The rate; NaN when no scored vehicle had a drivable area (e.g. a dataset read without its map)."""
        return self.num_offroad / self.num_vehicles if self.num_vehicles > 0 else torch.full_like(self.num_vehicles, torch.nan)
