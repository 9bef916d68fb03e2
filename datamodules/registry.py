"""Imports every DataModule, so that the CLI selects them by name (``--data=Argoverse2DataModule``)."""

from datamodules.av2_datamodule import Av2DataModule  # noqa: F401
from datamodules.ind_datamodule import InDDataModule  # noqa: F401
from datamodules.levelx_datamodule import ExiDDataModule, HighDDataModule, RounDDataModule  # noqa: F401
from datamodules.interaction_datamodule import InteractionDataModule  # noqa: F401
from datamodules.mixed import MixedDataModule  # noqa: F401
