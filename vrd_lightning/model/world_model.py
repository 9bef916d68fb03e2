"""VRD: the world model (g, f, p), the kinematic head, the TNT planner, and the dream that ties them together."""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass, replace

import torch
import torch.nn.functional as F
from torch import nn

from datamodules.scene import ENCODER_INPUTS
from datamodules.vocabulary import DYNAMIC_AGENT_TYPES
from vrd_lightning.model.dream_loop import DreamSchedule, first_action, pad_ego_plan, run_dream
from vrd_lightning.model.kinematics import (
    BASE_STEP_S,
    KinematicHead,
    controls_from_states,
    integrate,
    states_from_features,
)
from vrd_lightning.model.rssm import RecurrentModel, TransitionPredictor, modified_cosine_loss, transition_context
from vrd_lightning.model.tnt import (
    TNTPlanner,
    max_displacement_target,
    sample_target_candidates,
    to_local,
    to_scene,
)
from vrd_lightning.model.vectornet import VectorNetEncoder


@dataclass
class VRDConfig:
    """Every architectural setting of VRD (the paper's ablation axes are ``model_dt_s`` and ``sequence_length``).

    Attributes
    ----------
    hidden_dim : width of z, h and the MLPs.
    history_stride : the encoder reads every n-th observed step (ending at the present); 1 reads all 40.
    model_dt_s : the RSSM step; 0.1, 0.2 or 0.5 s in the paper. Steps between are filled at 10 Hz.
    horizon_s : the dream's horizon (3 or 6 s); it fixes the planner's output length.
    sequence_length : T, how many teacher steps the open-loop phase trains the RSSM over.
    num_candidates : N, TNT target candidates sampled on lane centerlines.
    num_targets : M, the targets kept (and the most worlds a forecast can have).
    interaction : ``"attention"`` across agents in the transition, or ``"none"`` (per-agent GRU only).
    """

    hidden_dim: int = 64
    subgraph_layers: int = 3
    global_layers: int = 2
    num_heads: int = 4
    history_stride: int = 1
    model_dt_s: float = 0.1
    horizon_s: float = 6.0
    sequence_length: int = 2
    num_candidates: int = 128
    candidate_stride: int = 2
    max_target_distance_m: float = 120.0
    num_targets: int = 6
    interaction: str = "attention"
    score_temperature_m: float = 1.0

    def __post_init__(self) -> None:
        substeps = self.model_dt_s / BASE_STEP_S
        if abs(substeps - round(substeps)) > 1e-6 or round(substeps) < 1:
            raise ValueError(f"model_dt_s must be a multiple of {BASE_STEP_S} s, got {self.model_dt_s}")
        if abs(self.horizon_s / self.model_dt_s - round(self.horizon_s / self.model_dt_s)) > 1e-6:
            raise ValueError(f"horizon_s {self.horizon_s} is not a whole number of model steps of {self.model_dt_s}")
        if self.sequence_length < 1:
            raise ValueError(f"sequence_length must be at least 1 model step, got {self.sequence_length}")
        if self.sequence_length * self.substeps > self.horizon_steps:
            raise ValueError("sequence_length model steps must fit within the horizon")

    @property
    def substeps(self) -> int:
        return int(round(self.model_dt_s / BASE_STEP_S))

    @property
    def num_model_steps(self) -> int:
        return int(round(self.horizon_s / self.model_dt_s))

    @property
    def horizon_steps(self) -> int:
        return int(round(self.horizon_s / BASE_STEP_S))

    def to_dict(self) -> dict:
        return asdict(self)


class _TorchOps:
    """:class:`vrd_lightning.model.dream_loop.ArrayOps` in torch (traceable by ``torch.onnx.export``)."""

    @staticmethod
    def cat(arrays, axis):
        return torch.cat(arrays, dim=axis)

    @staticmethod
    def repeat_last(plan, count):
        return plan[:, -1:].expand(-1, count, -1)

    @staticmethod
    def full(batch_like, value):
        return torch.full_like(batch_like[:, 0, 0], value)


_TORCH_OPS = _TorchOps()


def select_rows(values: torch.Tensor, one_hot: torch.Tensor) -> torch.Tensor:
    """(B, A, ...) -> (B, ...) at the rows where ``one_hot`` (B, A) is 1: a gather that exports everywhere."""
    weights = one_hot.to(values.dtype).reshape(one_hot.shape + (1,) * (values.dim() - 2))
    return (values * weights).sum(dim=1)


def replace_rows(values: torch.Tensor, one_hot: torch.Tensor, new_rows: torch.Tensor) -> torch.Tensor:
    """``values`` (B, A, ...) with the ``one_hot`` rows replaced by ``new_rows`` (B, ...)."""
    mask = one_hot.reshape(one_hot.shape + (1,) * (values.dim() - 2))
    return torch.where(mask, new_rows[:, None].expand_as(values), values)


def given_plan_states(ego_xy: torch.Tensor, ego_plan: torch.Tensor, substeps: int) -> torch.Tensor:
    """(B, S, 4) ego states of a step that follows a given plan: its first S points (of ``ego_plan`` (B, >= S, 2)),
    with the heading and speed of each point's move from the one before (``ego_xy`` (B, 2) before the first)."""
    plan_now = ego_plan[:, :substeps]
    start = ego_xy[:, None]
    previous = start if substeps == 1 else torch.cat([start, ego_plan[:, : substeps - 1]], dim=1)
    delta = plan_now - previous
    return torch.cat(
        [
            plan_now,
            torch.atan2(delta[..., 1], delta[..., 0])[..., None],
            torch.linalg.norm(delta, dim=-1, keepdim=True) / BASE_STEP_S,
        ],
        dim=-1,
    )


class VRDModel(nn.Module):
    """The whole of VRD as a plain module: :meth:`encode_scene` and :meth:`dream_step` are also the ONNX graphs."""

    def __init__(self, config: VRDConfig | None = None):
        super().__init__()
        self.config = config = config or VRDConfig()
        dim = config.hidden_dim
        self.encoder = VectorNetEncoder(
            dim, config.subgraph_layers, config.global_layers, config.num_heads, config.history_stride
        )
        self.recurrent = RecurrentModel(dim, dim, config.interaction, config.num_heads)
        self.predictor = TransitionPredictor(dim, dim)
        self.kinematic_head = KinematicHead(dim, dim)
        self.planner = TNTPlanner(dim, dim, config.num_model_steps)

    # --- the two exported graphs ---------------------------------------------------------------------------------
    def encode_scene(
        self,
        agent_history: torch.Tensor,
        agent_history_mask: torch.Tensor,
        agent_type: torch.Tensor,
        agent_mask: torch.Tensor,
        map_points: torch.Tensor,
        map_point_mask: torch.Tensor,
        map_type: torch.Tensor,
        map_mask: torch.Tensor,
        ego_mask: torch.Tensor,
    ) -> dict[str, torch.Tensor]:
        """Encode the present and plan the ego's first step for each of the M worlds, best world first.

        Returns
        -------
        dict with ``z`` (B, A, D), ``h`` (B, A, D), ``state`` (B, A, 4), ``active`` (B, A) agents observed at the
        present, ``targets`` (B, M, 2), ``world_log_prob`` (B, M) and ``actions`` (B, M, 2), all in the scene frame.
        """
        return self._encode_scene(
            agent_history, agent_history_mask, agent_type, agent_mask, map_points, map_point_mask, map_type, map_mask,
            ego_mask,
        )[0]

    def _encode_scene(
        self, agent_history, agent_history_mask, agent_type, agent_mask, map_points, map_point_mask, map_type,
        map_mask, ego_mask,
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """:meth:`encode_scene`'s outputs, and the planner's work at the present (:meth:`plan_present`)."""
        history_mask = agent_history_mask & agent_mask[..., None]
        map_tokens = self.encoder.encode_map(map_points, map_point_mask, map_type)
        z, _ = self.encoder(agent_history, history_mask, agent_type, map_tokens, map_mask)
        active = history_mask[..., -1]
        state = states_from_features(agent_history[:, :, -1]) * active[..., None].to(agent_history.dtype)
        ego_state = select_rows(state, ego_mask)
        z_ego = select_rows(z, ego_mask)
        present = self.plan_present(map_points, map_point_mask, map_type, map_mask, z_ego, ego_state)
        world_log_prob, order = torch.sort(present["log_phi"], dim=1, descending=True)
        targets_local = torch.gather(present["targets_local"], 1, order[..., None].expand(-1, -1, 2))
        first_steps = torch.gather(present["plans"][:, :, 0], 1, order[..., None].expand(-1, -1, 2))
        actions = to_scene(first_steps, ego_state) - ego_state[:, None, :2]
        encoded = {
            "z": z,
            "h": self.recurrent.initial_state(z),
            "state": state,
            "active": active,
            "targets": to_scene(targets_local, ego_state),
            "world_log_prob": world_log_prob,
            "actions": actions,
        }
        return encoded, present

    def plan_present(self, map_points, map_point_mask, map_type, map_mask, z_ego, ego_state) -> dict[str, torch.Tensor]:
        """TNT at the present from the ego's latent ``z_ego`` (B, D) and state ``ego_state`` (B, 4).

        Returns (ego frame, in the planner's candidate order) ``candidates_local`` (B, N, 2), ``candidate_mask``,
        the target scores ``log_u`` (B, N) and ``offsets`` (B, N, 2), ``targets_local`` (B, M, 2) the top M
        targets, ``plans`` (B, M, S, 2) towards them, and ``log_phi`` (B, M) the scorer's log-probabilities of the
        plans. φ scores the plans as given (detached): its loss trains the scorer, not the plans.
        """
        cfg = self.config
        candidates, candidate_mask = sample_target_candidates(
            map_points, map_point_mask, map_type, map_mask, ego_state[:, :2],
            cfg.num_candidates, cfg.candidate_stride, cfg.max_target_distance_m,
        )
        candidates_local = to_local(candidates, ego_state)
        log_u, offsets = self.planner.score_targets(z_ego, candidates_local, candidate_mask)
        _, top = torch.topk(log_u, cfg.num_targets, dim=1)
        targets_local = torch.gather(candidates_local + offsets, 1, top[..., None].expand(-1, -1, 2))
        plans = self.planner.plan(z_ego, targets_local, torch.ones_like(ego_state[:, 0]))
        return {
            "candidates_local": candidates_local,
            "candidate_mask": candidate_mask,
            "log_u": log_u,
            "offsets": offsets,
            "targets_local": targets_local,
            "plans": plans,
            "log_phi": self.planner.score_trajectories(z_ego, plans.detach()),
        }

    def dream_step(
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
        *,
        may_use_ego_plan: bool = True,
    ) -> dict[str, torch.Tensor]:
        """One closed-loop step: f, p, the kinematic head for every agent, integration, and the ego's replan.

        Parameters
        ----------
        h, z : (B, A, D) the recurrent state and the latent of the current step.
        state : (B, A, 4) x, y, yaw, v now; action (B, 2) the ego's displacement for this step.
        target : (B, 2) the ego's original target; remaining (B,) share of the horizon left after this step.
        active : (B, A) agents in the dream; ego_mask (B, A) one-hot.
        ego_plan : (B, 2 S, 2) a given ego future at 10 Hz for this step and the next (S = substeps), used where
            ``use_ego_plan`` (B,) is True instead of the ego's dreamed motion and its planner.
        may_use_ego_plan : False promises that ``use_ego_plan`` is all False (training, forecasts without a plan):
            the plan's branch, whose value would be unused, is skipped. The outputs are the same either way.

        Returns
        -------
        dict with ``h``, ``z`` (the predicted ẑ), ``controls`` (B, A, 2), ``state`` (B, A, 4), ``substates``
        (B, A, S, 4) at 10 Hz, and ``action`` (B, 2) for the next step.
        """
        substeps = self.config.substeps
        ego_weights = ego_mask.to(state.dtype)  # one conversion for the step's row selections
        ego_state = select_rows(state, ego_weights)
        context = transition_context(state, ego_state, action)
        h_next = self.recurrent(h, z, context, active)
        z_next = self.predictor(h_next)
        controls = self.kinematic_head(z_next)
        substates, state_next = integrate(state, controls, substeps)

        if may_use_ego_plan:
            # A given ego future replaces the ego's own dream: its positions, and the heading and speed they imply.
            plan_states = given_plan_states(ego_state[:, :2], ego_plan, substeps)
            dreamed_ego = select_rows(substates, ego_weights)
            ego_substates = torch.where(use_ego_plan[:, None, None], plan_states, dreamed_ego)
            substates = replace_rows(substates, ego_mask, ego_substates)
            state_next = substates[:, :, -1]

        ego_next = select_rows(state_next, ego_weights)
        target_local = to_local(target[:, None], ego_next)
        # Only the replan's first point becomes the action: the planner evaluates that point alone.
        first_point = self.planner.plan_first_point(select_rows(z_next, ego_weights), target_local, remaining)
        next_action = to_scene(first_point, ego_next)[:, 0] - ego_next[:, :2]
        if may_use_ego_plan:
            given_action = ego_plan[:, 2 * substeps - 1] - ego_next[:, :2]
            next_action = torch.where(use_ego_plan[:, None], given_action, next_action)
        return {
            "h": h_next,
            "z": z_next,
            "controls": controls,
            "state": state_next,
            "substates": substates,
            "action": next_action,
        }

    # --- rollouts -------------------------------------------------------------------------------------------------
    @property
    def schedule(self) -> DreamSchedule:
        return DreamSchedule(self.config.num_model_steps, self.config.substeps)

    def dream(
        self,
        encoded: dict[str, torch.Tensor],
        ego_mask: torch.Tensor,
        world: int = 0,
        ego_plan: torch.Tensor | None = None,
        num_steps: int | None = None,
    ) -> dict[str, torch.Tensor]:
        """Roll the world model forward from :meth:`encode_scene`'s output in world ``world``.

        The loop itself is :func:`vrd_lightning.model.dream_loop.run_dream` (shared with the ONNX runtime).
        ``ego_plan`` (B, H, 2) at 10 Hz, scene frame, conditions the dream on a given ego future; ``num_steps``
        (default: the full horizon) stops early, giving the first steps of the full dream.

        Returns ``positions`` (B, A, num_steps S, 2) and ``yaw_speed`` (B, A, num_steps S, 2) at 10 Hz, and
        ``controls`` (B, A, num_steps, 2) at the model step.
        """
        schedule = self.schedule
        batch = encoded["z"].shape[0]
        if ego_plan is None:
            plan = encoded["z"].new_zeros(batch, schedule.plan_length, 2)
        else:
            plan = pad_ego_plan(ego_plan, schedule, _TORCH_OPS)
        use_plan = torch.full((batch,), ego_plan is not None, dtype=torch.bool, device=plan.device)
        ego_xy = select_rows(encoded["state"], ego_mask)[:, :2]
        action = first_action(schedule, encoded["actions"][:, world], None if ego_plan is None else plan, ego_xy)
        return self.dream_from(
            encoded["h"], encoded["z"], encoded["state"], action, encoded["targets"][:, world], encoded["active"],
            ego_mask, plan, use_plan, num_steps, may_use_ego_plan=ego_plan is not None,
        )

    def dream_from(
        self,
        h: torch.Tensor,
        z: torch.Tensor,
        state: torch.Tensor,
        action: torch.Tensor,
        target: torch.Tensor,
        active: torch.Tensor,
        ego_mask: torch.Tensor,
        ego_plan: torch.Tensor,
        use_ego_plan: torch.Tensor,
        num_steps: int | None = None,
        may_use_ego_plan: bool = True,
    ) -> dict[str, torch.Tensor]:
        """:func:`run_dream` over :meth:`dream_step` from the first step's inputs; also the fused ONNX dream graph.

        ``ego_plan`` is already padded (:func:`pad_ego_plan`, (B, plan_length, 2)) and ``action`` is the first
        step's (:func:`first_action`); the other inputs are :meth:`dream_step`'s (``may_use_ego_plan`` too).
        Exported with the default ``num_steps`` (the full horizon), the loop is unrolled into one graph that dreams
        the whole horizon.
        """
        schedule = self.schedule
        steps = schedule.num_model_steps if num_steps is None else int(num_steps)
        initial = {
            "h": h, "z": z, "state": state, "action": action, "target": target,
            "active": active, "ego_mask": ego_mask, "use_ego_plan": use_ego_plan,
        }
        step = functools.partial(self.dream_step, may_use_ego_plan=may_use_ego_plan)
        substates, controls = run_dream(step, initial, ego_plan, steps, schedule, _TORCH_OPS)
        substates_all = torch.cat(substates, dim=2)
        return {
            "positions": substates_all[..., :2],
            "yaw_speed": substates_all[..., 2:],
            "controls": torch.stack(controls, dim=2),
        }

    def forecast(
        self,
        scene: dict[str, torch.Tensor],
        num_worlds: int = 1,
        ego_plan: torch.Tensor | None = None,
        horizon_steps: int | None = None,
    ):
        """Joint forecasts (B, K, A, H, 2) and world probabilities (B, K) for ``num_worlds`` ≤ M worlds.

        ``horizon_steps`` (default: the model's horizon) 10 Hz steps are returned; the dream stops at the first
        whole model step that covers them.
        """
        if not 1 <= num_worlds <= self.config.num_targets:
            raise ValueError(f"num_worlds must be in 1..{self.config.num_targets}, got {num_worlds}")
        schedule = self.schedule
        horizon_steps = schedule.horizon_steps if horizon_steps is None else int(horizon_steps)
        if not 1 <= horizon_steps <= schedule.horizon_steps:
            raise ValueError(f"horizon_steps must be in 1..{schedule.horizon_steps}, got {horizon_steps}")
        encoded = self.encode_scene(**scene)
        ego_mask = scene["ego_mask"]
        steps = schedule.num_steps_for(horizon_steps)
        worlds = []
        for k in range(num_worlds):
            positions = self.dream(encoded, ego_mask, world=k, ego_plan=ego_plan, num_steps=steps)["positions"]
            worlds.append(positions[:, :, :horizon_steps])
        probabilities = torch.softmax(encoded["world_log_prob"][:, :num_worlds], dim=1)
        return torch.stack(worlds, dim=1), probabilities

    # --- training objectives ----------------------------------------------------------------------------------
    def teacher_sequence(self, batch, num_steps: int) -> dict[str, torch.Tensor]:
        """Ground truth at the model step from the present: states (B, A, n+1, 4) and their mask."""
        full = torch.cat([batch.agent_history, batch.agent_future], dim=2)
        full_mask = torch.cat([batch.agent_history_mask, batch.agent_future_mask], dim=2) & batch.agent_mask[..., None]
        present = batch.num_history_steps - 1
        index = [present + j * self.config.substeps for j in range(num_steps + 1)]
        return {
            "full": full,
            "full_mask": full_mask,
            "states": states_from_features(full[:, :, index]),
            "mask": full_mask[:, :, index],
        }

    def open_loop_losses(self, batch, loss_agents: str = "dynamic") -> dict[str, torch.Tensor]:
        """TNT's losses, the kinematic reconstruction, and the RSSM's world-model loss over T teacher steps.

        ``loss_agents`` (:data:`LOSS_AGENTS`) chooses the agents of the kinematic reconstruction: ``"dynamic"``
        (the paper's "all dynamic objects", :data:`datamodules.vocabulary.DYNAMIC_AGENT_TYPES`) or ``"all"`` kept
        tracks. The world-model loss covers every agent: each one's latent is part of the dreamed world.
        """
        cfg = self.config
        batch = ground_truth_only(batch)
        covered = loss_agent_mask(batch, loss_agents)
        s, seq_len = cfg.substeps, cfg.sequence_length
        ego_mask = batch.ego_mask()
        teacher = self.teacher_sequence(batch, cfg.num_model_steps)
        full, full_mask = teacher["full"], teacher["full_mask"]
        num_obs = batch.num_history_steps
        map_tokens = self.encoder.encode_map(batch.map_points, batch.map_point_mask, batch.map_type)

        # Teacher latents: the observation window slides forward over the ground truth, one model step at a time.
        # The T + 1 windows go through g as one batch (windows major): a few large ops instead of T + 1 rounds of
        # small ones, which is what a GPU needs; the map tokens are shared by the windows of a scene.
        windows = seq_len + 1
        latents = self.encoder(
            torch.cat([full[:, :, j * s : j * s + num_obs] for j in range(windows)]),
            torch.cat([full_mask[:, :, j * s : j * s + num_obs] for j in range(windows)]),
            batch.agent_type.repeat(windows, 1),
            map_tokens.repeat(windows, 1, 1),
            batch.map_mask.repeat(windows, 1),
        )[0].unflatten(0, (windows, -1)).unbind(0)

        # Kinematic reconstruction: each teacher latent decodes the controls of the step into it.
        present = num_obs - 1
        recon_losses = []
        for j, z in enumerate(latents):
            now, before = present + j * s, present + (j - 1) * s
            if before < 0:
                continue
            pair = states_from_features(full[:, :, [before, now]])
            target, mask = controls_from_states(pair, full_mask[:, :, [before, now]], cfg.model_dt_s)
            pairs = mask[:, :, 0] & covered
            recon_losses.append((masked_smooth_l1(self.kinematic_head(z), target[:, :, 0], pairs), pairs))
        kinematic = mean_over_supervised(recon_losses)

        # World model: h follows the teacher latents and actions; p must predict the next teacher latent.
        states, mask = teacher["states"], teacher["mask"]
        ego_valid = select_rows(mask.to(states.dtype), ego_mask) > 0.5  # (B, n + 1)
        ego_states = select_rows(states, ego_mask)
        h = self.recurrent.initial_state(latents[0].detach())
        world = []
        # The ego's action (and where every agent sees the ego) is known only while the ego is observed at both
        # ends of each step so far: a transition fed a made-up action, or an h that went through one, teaches p
        # nothing true, so such a scene's steps leave the world-model loss from there on.
        action_known = torch.ones_like(ego_valid[:, 0])
        for j in range(1, seq_len + 1):
            action_known = action_known & ego_valid[:, j - 1] & ego_valid[:, j]
            prev_state = states[:, :, j - 1] * mask[:, :, j - 1, None]
            action = (ego_states[:, j, :2] - ego_states[:, j - 1, :2]) * action_known[:, None]
            context = transition_context(prev_state, select_rows(prev_state, ego_mask), action)
            h = self.recurrent(h, latents[j - 1].detach(), context, mask[:, :, j - 1])
            pairs = mask[:, :, j] & mask[:, :, j - 1] & action_known[:, None]
            world.append((modified_cosine_loss(self.predictor(h), latents[j], pairs), pairs))
        world_model = mean_over_supervised(world)

        # TNT on the ego: targets and the scorer at the present, trajectories from every teacher start.
        has_end = ego_valid[:, -1] & ego_valid[:, 0]
        present = self.planner_losses(batch, select_rows(latents[0], ego_mask), ego_states, ego_valid)

        trajectory_losses = []
        for j in range(seq_len + 1):
            pose = ego_states[:, j]
            future_local = to_local(ego_states[:, j + 1 :, :2], pose)  # (B, n - j, 2)
            goal = to_local(ego_states[:, -1:, :2], pose)
            remaining = torch.full_like(pose[:, 0], (cfg.num_model_steps - j) / cfg.num_model_steps)
            plan = self.planner.plan(select_rows(latents[j], ego_mask), goal, remaining)[:, 0, : future_local.shape[1]]
            step_mask = ego_valid[:, j + 1 :] & ego_valid[:, j : j + 1] & has_end[:, None]
            trajectory_losses.append((masked_smooth_l1(plan, future_local, step_mask), step_mask))
        trajectory = mean_over_supervised(trajectory_losses)

        return {**present, "trajectory": trajectory, "kinematic": kinematic, "world_model": world_model}

    def planner_losses(
        self,
        batch,
        z_ego: torch.Tensor,
        ego_states: torch.Tensor,
        ego_valid: torch.Tensor,
        present: dict[str, torch.Tensor] | None = None,
    ) -> dict[str, torch.Tensor]:
        """TNT at the present from the ego's latent: target cross-entropy, offset, and the max-entropy scorer.

        Both phases train these on the present's latent: the open loop, and the dream, which follows the worlds
        this planner chooses (so every parameter takes part in every step, and plain DDP works).

        Parameters
        ----------
        z_ego : (B, D) the ego's latent at the present.
        ego_states : (B, n + 1, 4) the ego's ground truth at the model steps from the present; ego_valid (B, n + 1).
        present : :meth:`plan_present` from ``z_ego`` at the ego's present state, if already computed (the dream
            phase's :meth:`encode_scene` did); scenes whose ego is unobserved at the present carry no weight here.
        """
        cfg = self.config
        has_end = ego_valid[:, -1] & ego_valid[:, 0]
        pose0 = ego_states[:, 0]
        if present is None:
            present = self.plan_present(
                batch.map_points, batch.map_point_mask, batch.map_type, batch.map_mask, z_ego, pose0
            )
        candidates_local, candidate_mask = present["candidates_local"], present["candidate_mask"]
        log_u, offsets = present["log_u"], present["offsets"]
        end_local = to_local(ego_states[:, -1:, :2], pose0)[:, 0]
        distance = torch.linalg.norm(candidates_local - end_local[:, None], dim=-1).masked_fill(~candidate_mask, 1e6)
        closest = distance.argmin(dim=1)
        has_target = has_end & candidate_mask.any(dim=1)
        weights = has_target.to(log_u.dtype)
        picked_log_u = torch.gather(log_u, 1, closest[:, None])[:, 0]
        target_ce = -(picked_log_u * weights).sum() / weights.sum().clamp(min=1)
        picked_offset = torch.gather(offsets, 1, closest[:, None, None].expand(-1, 1, 2))[:, 0]
        picked_candidate = torch.gather(candidates_local, 1, closest[:, None, None].expand(-1, 1, 2))[:, 0]
        offset = masked_smooth_l1(picked_offset, end_local - picked_candidate, has_target)

        # The scorer learns which of the planner's own top-M plans is closest to the truth (plans as given).
        plans = present["plans"].detach()
        truth_local = to_local(ego_states[:, 1:, :2], pose0)
        score_target = max_displacement_target(plans, truth_local, ego_valid[:, 1:], cfg.score_temperature_m)
        log_phi = present["log_phi"]
        has_end_w = has_end.to(log_phi.dtype)
        score = -((score_target * log_phi).sum(-1) * has_end_w).sum() / has_end_w.sum().clamp(min=1)
        return {"target": target_ce, "offset": offset, "score": score}

    def dream_losses(self, batch, loss_agents: str = "dynamic") -> dict[str, torch.Tensor]:
        """Closed loop to the horizon from the planner's top world, and TNT's present losses (:meth:`planner_losses`).

        ``dream_position``: smooth-L1 on x, y at 10 Hz; ``dream_kinematic``: smooth-L1 on a, w at the model step;
        each averaged over the (agent, step) pairs with ground truth, of the agents observed at the present that
        ``loss_agents`` covers (see :meth:`open_loop_losses`), backpropagated through every step of the dream.
        """
        cfg = self.config
        batch = ground_truth_only(batch)
        scene = scene_inputs(batch)
        encoded, present_plan = self._encode_scene(**scene)
        rollout = self.dream(encoded, scene["ego_mask"])
        covered = encoded["active"] & loss_agent_mask(batch, loss_agents)
        horizon = rollout["positions"].shape[2]
        valid = batch.agent_future_mask[:, :, :horizon] & covered[..., None]
        position = masked_smooth_l1(rollout["positions"], batch.agent_future[:, :, :horizon, :2], valid)
        teacher = self.teacher_sequence(batch, cfg.num_model_steps)
        target_controls, control_mask = controls_from_states(teacher["states"], teacher["mask"], cfg.model_dt_s)
        control_mask = control_mask & covered[..., None]
        controls = masked_smooth_l1(rollout["controls"], target_controls, control_mask)
        ego_mask = scene["ego_mask"]
        ego_valid = select_rows(teacher["mask"].to(teacher["states"].dtype), ego_mask) > 0.5
        present = self.planner_losses(
            batch, select_rows(encoded["z"], ego_mask), select_rows(teacher["states"], ego_mask), ego_valid,
            present_plan,
        )
        return {"dream_position": position, "dream_kinematic": controls, **present}


#: Which agents the kinematic reconstruction and the dream losses cover (``loss_agents``).
LOSS_AGENTS = ("dynamic", "all")


def loss_agent_mask(batch, loss_agents: str) -> torch.Tensor:
    """(B, A) bool: the agents ``loss_agents`` covers, ``"dynamic"`` (the paper's reading) or ``"all"`` kept tracks."""
    if loss_agents == "all":
        return batch.agent_mask
    if loss_agents != "dynamic":
        raise ValueError(f"loss_agents must be one of {LOSS_AGENTS}, got {loss_agents!r}")
    # Comparisons with Python scalars: no index tensor copied to the device in every step.
    dynamic = torch.zeros_like(batch.agent_mask)
    for agent_type in sorted(int(t) for t in DYNAMIC_AGENT_TYPES):
        dynamic = dynamic | (batch.agent_type == agent_type)
    return batch.agent_mask & dynamic


def masked_smooth_l1(prediction: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Smooth-L1 summed over the last axis, averaged over ``mask`` (prediction's shape less the last axis)."""
    # fp32 under mixed precision: the errors are metres summed over thousands of (agent, step) pairs.
    loss = F.smooth_l1_loss(prediction.float(), target.float(), reduction="none").sum(-1)
    weights = mask.to(loss.dtype)
    return (loss * weights).sum() / weights.sum().clamp(min=1.0)


def mean_over_supervised(terms: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
    """The mean of per-step losses over the steps that supervise something.

    ``terms`` holds each step's masked mean and its mask. A step without one valid pair (the ego unobserved at a
    teacher start, say) has a loss of 0 that means "nothing measured": counted, it would pull the mean towards 0.
    """
    losses = torch.stack([loss for loss, _ in terms])
    supervised = torch.stack([mask.any() for _, mask in terms]).to(losses.dtype)
    return (losses * supervised).sum() / supervised.sum().clamp(min=1.0)


def ground_truth_only(batch):
    """``batch`` with zeros in every history and future slot that no mask marks as observed (padded agents too).

    The batch contract promises zeros there, but a dataset plugged in by hand may leave NaN (or anything):
    a loss that weights such a slot by 0 still reads it, and NaN * 0 is NaN, in the loss and in its gradient.
    """
    real = batch.agent_mask[..., None]
    history = batch.agent_history_mask & real
    future = batch.agent_future_mask & real
    return replace(
        batch,
        agent_history=torch.where(history[..., None], batch.agent_history, torch.zeros_like(batch.agent_history)),
        agent_future=torch.where(future[..., None], batch.agent_future, torch.zeros_like(batch.agent_future)),
    )


def scene_inputs(batch) -> dict[str, torch.Tensor]:
    """The encoder's inputs from a :class:`datamodules.batch.SceneBatch`."""
    inputs = {name: getattr(batch, name) for name in ENCODER_INPUTS[:-1]}
    inputs["ego_mask"] = batch.ego_mask()
    return inputs
