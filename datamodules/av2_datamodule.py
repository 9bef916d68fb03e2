"""The Argoverse 2 Motion Forecasting DataModule.

Reads AV2's own layout, ``<data_root>/{train,val,test}/<scenario_id>/scenario_<scenario_id>.parquet`` and
``log_map_archive_<scenario_id>.json`` (see :mod:`datamodules.av2_extractor` for what a scene holds). Caching,
loaders and split handling come from :class:`~datamodules.base.SceneDataModule`; AV2's official test split has no
future, so its scenes have ``has_future=False``: ``test`` refuses it (the default ``test_split`` is ``val``) and
``predict`` (default ``predict_split="test"``) works.
"""

from __future__ import annotations

from datamodules.av2_extractor import (
    EXTRACTOR_VERSION,
    MAX_FUTURE_STEPS,
    PRESENT_INDEX,
    Av2Extractor,
)
from datamodules.base import SceneDataModule
from datamodules.cache import Source
from datamodules.nested_root import NestedRootHint
from datamodules.scene import MAP_RULE_AV2_NEARBY


class Av2DataModule(NestedRootHint, SceneDataModule):
    """Argoverse 2 Motion Forecasting scenarios as :class:`~datamodules.batch.SceneBatch` batches.

    Parameters
    ----------
    data_root : the AV2 download (or generated data in the same layout), holding ``train``/``val``/``test``.
    include_lane_boundaries : add each nearby lane's left and right boundaries to its centerline.
    The others are :class:`~datamodules.base.SceneDataModule`'s; for AV2 ``horizon_s`` is at most 6 s and
    ``num_history_steps`` at most 50 (the present is step 49 of 110). ``map_radius_m`` is av2's nearby radius
    (L-infinity norm, see :mod:`datamodules.av2_extractor`).
    """

    cache_name = "av2"
    generated_format = "av2"
    map_rule = MAP_RULE_AV2_NEARBY

    def __init__(self, data_root: str, include_lane_boundaries: bool = True, **kwargs):
        # The base's settings pass through **kwargs; the CLI still lists them (jsonargparse follows super()).
        super().__init__(data_root, **kwargs)
        if self.num_future_steps > MAX_FUTURE_STEPS:
            raise ValueError(f"horizon_s is at most {MAX_FUTURE_STEPS / 10:g} s for AV2, got {self.horizon_s}")
        if not 1 <= self.num_history_steps <= PRESENT_INDEX + 1:
            raise ValueError(
                f"num_history_steps must be in [1, {PRESENT_INDEX + 1}] for AV2, got {self.num_history_steps}"
            )
        self.include_lane_boundaries = include_lane_boundaries

    def list_sources(self, split: str) -> list[Source]:
        """Every scenario folder of the split, sorted by id (an empty list when the split folder is absent)."""
        split_dir = self.data_root / split
        if not split_dir.is_dir():
            return []
        return [
            Source(source_id=entry.name, path=str(entry), split=split)
            for entry in sorted(split_dir.iterdir(), key=lambda p: p.name)
            if entry.is_dir() and not entry.name.startswith(".")
        ]

    def layout_folders(self, split: str) -> tuple[str, ...]:
        return (split,)  # <data_root>/<split>/<scenario_id>/

    def extractor(self) -> Av2Extractor:
        return Av2Extractor(
            num_history_steps=self.num_history_steps,
            num_future_steps=self.num_future_steps,
            map_radius_m=self.map_radius_m,
            max_polyline_points=self.max_polyline_points,
            include_lane_boundaries=self.include_lane_boundaries,
        )

    def extractor_settings(self) -> dict:
        return {
            **super().extractor_settings(),
            "dataset": "av2",
            "av2_extractor_version": EXTRACTOR_VERSION,
            "include_lane_boundaries": self.include_lane_boundaries,
        }
