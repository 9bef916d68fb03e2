"""The one batch contract shared by every dataset, model, metric and exporter."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np
import torch

from datamodules.scene import SceneArrays, pad_scenes


@dataclass
class SceneBatch:
    """A batch of ``B`` scenes as padded tensors and boolean masks, in each scene's own frame.

    The scene frame puts the ego at the present step at the origin with its heading along +x; ``origin`` and
    ``rotation`` map it back to the dataset's frame (:meth:`to_dataset_frame`). ``A`` agents, ``T`` observed steps
    at 10 Hz (the last is the present), ``H`` future steps at 10 Hz, ``P`` polylines of ``L`` points.

    A dataset plugs in by writing one ``LightningDataModule`` whose loaders yield this class, most simply by
    producing :class:`datamodules.scene.SceneArrays` and collating with :meth:`collate`.

    Attributes
    ----------
    agent_history : (B, A, T, 5) float -- x, y, heading, vx, vy (:data:`datamodules.scene.STATE_FEATURES`).
    agent_history_mask : (B, A, T) bool -- observed steps.
    agent_future : (B, A, H, 5) float -- ground truth over the horizon (zeros where there is none).
    agent_future_mask : (B, A, H) bool -- future steps with ground truth.
    agent_type : (B, A) long -- :class:`datamodules.vocabulary.AgentType`.
    agent_mask : (B, A) bool -- real agents (False for padding).
    scored_mask : (B, A) bool -- agents the metrics score.
    ego_index : (B,) long -- the ego's row in each scene.
    map_points : (B, P, L, 2) float
    map_point_mask : (B, P, L) bool
    map_type : (B, P) long -- :class:`datamodules.vocabulary.PolylineType`.
    map_mask : (B, P) bool -- real polylines.
    origin : (B, 2) double -- scene origin in the dataset frame.
    rotation : (B,) double -- scene x axis in the dataset frame, radians.
    has_future : (B,) bool -- the scene has ground truth (False on splits such as AV2 test).
    scenario_id : list[str] of length B
    track_ids : list[list[str]] -- per scene, the track id of each real agent row.
    """

    agent_history: torch.Tensor
    agent_history_mask: torch.Tensor
    agent_future: torch.Tensor
    agent_future_mask: torch.Tensor
    agent_type: torch.Tensor
    agent_mask: torch.Tensor
    scored_mask: torch.Tensor
    ego_index: torch.Tensor
    map_points: torch.Tensor
    map_point_mask: torch.Tensor
    map_type: torch.Tensor
    map_mask: torch.Tensor
    origin: torch.Tensor
    rotation: torch.Tensor
    has_future: torch.Tensor
    scenario_id: list[str]
    track_ids: list[list[str]]

    @classmethod
    def collate(cls, scenes: list[SceneArrays]) -> "SceneBatch":
        """Pad and stack scenes; usable directly as a DataLoader's ``collate_fn``."""
        return cls.from_numpy(pad_scenes(scenes))

    @classmethod
    def from_numpy(cls, arrays: dict) -> "SceneBatch":
        values = {}
        for f in fields(cls):
            value = arrays[f.name]
            values[f.name] = torch.from_numpy(np.ascontiguousarray(value)) if isinstance(value, np.ndarray) else value
        return cls(**values)

    @property
    def batch_size(self) -> int:
        return int(self.agent_history.shape[0])

    @property
    def num_history_steps(self) -> int:
        return int(self.agent_history.shape[2])

    @property
    def num_future_steps(self) -> int:
        return int(self.agent_future.shape[2])

    def _tensors(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self) if isinstance(getattr(self, f.name), torch.Tensor)}

    def to(self, device: torch.device | str) -> "SceneBatch":
        """Move every tensor (Lightning calls this to put the batch on the accelerator).

        Page-locked tensors (:meth:`pin_memory`) are copied asynchronously: the step does not wait for the copy.
        """
        moved = {name: value.to(device, non_blocking=value.is_pinned()) for name, value in self._tensors().items()}
        return replace(self, **moved)

    def pin_memory(self) -> "SceneBatch":
        """Page-locked copies of the tensors; a DataLoader with ``pin_memory=True`` calls this in its pin thread."""
        return replace(self, **{name: value.pin_memory() for name, value in self._tensors().items()})

    def ego_mask(self) -> torch.Tensor:
        """(B, A) bool, True at each scene's ego row."""
        rows = torch.arange(self.agent_mask.shape[1], device=self.agent_mask.device)
        return rows[None, :] == self.ego_index[:, None]

    def to_dataset_frame(self, xy: torch.Tensor) -> torch.Tensor:
        """Scene-frame points (B, ..., 2) to the dataset frame, in double precision."""
        cos, sin = torch.cos(self.rotation), torch.sin(self.rotation)
        rot = torch.stack([torch.stack([cos, -sin], -1), torch.stack([sin, cos], -1)], -2)  # (B, 2, 2)
        flat = xy.double().reshape(xy.shape[0], -1, 2)
        out = flat @ rot.transpose(1, 2) + self.origin[:, None, :]
        return out.reshape(xy.shape)
