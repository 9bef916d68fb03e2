"""The one definition of VRD's dream loop, free of any array library: torch and onnxruntime both run it.

:meth:`vrd_lightning.model.world_model.VRDModel.dream` runs it over :meth:`VRDModel.dream_step` in torch, and
:meth:`serve.runtime.Runtime.dream` over the exported step graph in numpy; each passes its own step function and
its array operations (:class:`ArrayOps`). Everything that decides *what* is dreamed lives here once: the order of
the steps, ``remaining`` (the share of the horizon left after each step), the window of a given ego plan that each
step reads, and how a plan shorter than the horizon is padded. This module imports nothing but the standard
library, so the serving process (which never imports torch) can use it; the loop is a plain Python loop over the
steps, so ``torch.onnx.export`` can trace it unrolled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Protocol

#: What one step carries to the next (the step's inputs that are not recomputed by the loop).
CARRIED = ("h", "z", "state", "action")
#: The step inputs that stay the same over the whole dream.
FIXED = ("target", "active", "ego_mask", "use_ego_plan")


class ArrayOps(Protocol):
    """The few array operations the loop needs, from the backend that runs it."""

    def cat(self, arrays: list, axis: int) -> Any:
        """Concatenate along ``axis``."""

    def repeat_last(self, plan: Any, count: int) -> Any:
        """(B, n, 2) -> (B, count, 2): the last point of ``plan`` repeated."""

    def full(self, batch_like: Any, value: float) -> Any:
        """A (B,) float32 array of ``value``; B is the first axis of ``batch_like``."""


@dataclass(frozen=True)
class DreamSchedule:
    """The model's time grid: ``num_model_steps`` steps of ``substeps`` 10 Hz substeps each."""

    num_model_steps: int
    substeps: int

    @property
    def horizon_steps(self) -> int:
        return self.num_model_steps * self.substeps

    @property
    def plan_length(self) -> int:
        """10 Hz points of ego plan the loop reads: the horizon, plus one model step that the last replan sees."""
        return (self.num_model_steps + 1) * self.substeps

    def num_steps_for(self, horizon_steps: int) -> int:
        """Model steps that cover ``horizon_steps`` 10 Hz steps (rounded up to whole model steps)."""
        return min(self.num_model_steps, max(1, math.ceil(horizon_steps / self.substeps)))

    def remaining(self, k: int) -> float:
        """Share of the model's full horizon left after step ``k``.

        Always against the full horizon, whatever number of steps is dreamed: the ego's target was chosen for the
        full horizon, so dreaming fewer steps gives exactly the first steps of the full dream.
        """
        return (self.num_model_steps - k - 1) / self.num_model_steps

    def plan_window(self, k: int) -> slice:
        """The ego-plan points step ``k`` reads: its own substeps and the next step's (for the next action)."""
        return slice(k * self.substeps, (k + 2) * self.substeps)


def pad_ego_plan(plan: Any, schedule: DreamSchedule, ops: ArrayOps) -> Any:
    """(B, n, 2) given ego future at 10 Hz -> (B, plan_length, 2): cut to the horizon, then held at its last point."""
    plan = plan[:, : schedule.plan_length]
    missing = schedule.plan_length - plan.shape[1]
    return plan if missing == 0 else ops.cat([plan, ops.repeat_last(plan, missing)], axis=1)


def first_action(schedule: DreamSchedule, planned_action: Any, padded_plan: Any | None, ego_xy: Any) -> Any:
    """The ego's displacement over the first step: the planner's, or the given plan's end of the first step."""
    if padded_plan is None:
        return planned_action
    return padded_plan[:, schedule.substeps - 1] - ego_xy


def run_dream(
    step: Callable[..., dict],
    initial: dict,
    padded_plan: Any,
    num_steps: int,
    schedule: DreamSchedule,
    ops: ArrayOps,
) -> tuple[list, list]:
    """Dream ``num_steps`` model steps from ``initial`` with the backend's ``step`` function.

    Parameters
    ----------
    step : the closed-loop step, called with keyword arguments ``h, z, state, action, target, active, ego_mask,
        remaining, ego_plan, use_ego_plan`` (those of :meth:`VRDModel.dream_step`); returns a dict with at least
        ``h, z, state, action, substates, controls``.
    initial : the carried inputs (``CARRIED``: the first action from :func:`first_action`) and the fixed ones
        (``FIXED``).
    padded_plan : (B, plan_length, 2) from :func:`pad_ego_plan` (zeros where no plan is given).

    Returns
    -------
    The per-step ``substates`` (B, A, S, 4) and ``controls`` (B, A, 2) lists, in step order.
    """
    if not 1 <= num_steps <= schedule.num_model_steps:
        raise ValueError(f"num_steps must be in 1..{schedule.num_model_steps}, got {num_steps}")
    carried = {name: initial[name] for name in CARRIED}
    fixed = {name: initial[name] for name in FIXED}
    substates, controls = [], []
    for k in range(num_steps):
        out = step(
            **carried,
            **fixed,
            remaining=ops.full(carried["state"], schedule.remaining(k)),
            ego_plan=padded_plan[:, schedule.plan_window(k)],
        )
        carried = {name: out[name] for name in CARRIED}
        substates.append(out["substates"])
        controls.append(out["controls"])
    return substates, controls
