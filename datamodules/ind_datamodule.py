"""The inD DataModule: real inD downloads (or generated recordings in the same format) as :class:`SceneBatch`.

Layout: ``data_root/data/XX_{tracks,tracksMeta,recordingMeta}.csv`` and ``data_root/maps/lanelets/<location folder>/
*.osm`` (v1.0: ``data_root/lanelets/``). The reader, segmenter and settings are the levelX family's
(:class:`datamodules.levelx_datamodule.LevelXDataModule`); inD is its :data:`datamodules.levelx_formats.IND` format.
"""

from __future__ import annotations

from datamodules.levelx_datamodule import LevelXDataModule
from datamodules.levelx_formats import IND


class InDDataModule(LevelXDataModule):
    """inD, segmented into 11 s windows with split-safe time blocks (see :class:`LevelXDataModule`)."""

    levelx = IND
