"""The hints of a ``data_root`` where nothing was found: one folder above the dataset (``DIR`` where the download
unzipped to ``DIR/inD-dataset-v1.0/data/...``, ``DIR/INTERACTION-Dataset-DR-v1_1/recorded_trackfiles/...`` or
``DIR/av2/train/...``), or one folder inside it (``DIR/data``, ``DIR/train``), or a folder of another dataset than the
DataModule reads (an AV2 folder given to an inD checkpoint); and the error of a ``data_root`` that is no folder. The
"nothing found" errors were right but did not say where the dataset was. (A ``~`` is expanded where the DataModule
takes its ``data_root``: a config file's path is expanded by no shell.)"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from datamodules.errors import DataError
from datamodules.interaction_reader import CASE_FOLDERS
from datamodules.levelx_formats import EXID, HIGHD, IND, ROUND

#: The most entries of ``data_root`` looked at: an unzip leaves one or a few folders; a folder of thousands (AV2's
#: split folder given as the root) is not scanned on an error path for a hint that cannot apply.
MAX_ENTRIES_SCANNED = 256


def holds_layout(folder: Path, layout_folders: tuple[str, ...]) -> bool:
    """Whether ``folder`` has one of ``layout_folders`` (names of sub-folders) as a folder."""
    return any((folder / name).is_dir() for name in layout_folders)


def nested_root(root: Path, layout_folders: tuple[str, ...]) -> Path | None:
    """The one folder directly under ``root`` that holds the layout, where ``root`` does not; None where none or
    several do (which one is meant is then not known), or ``root`` cannot be listed."""
    if holds_layout(root, layout_folders):
        return None
    found = []
    try:
        with os.scandir(root) as entries:
            for count, entry in enumerate(entries):
                if count >= MAX_ENTRIES_SCANNED:
                    return None
                if entry.is_dir() and not entry.name.startswith(".") and holds_layout(Path(entry.path), layout_folders):
                    found.append(Path(entry.path))
    except OSError:
        return None
    return found[0] if len(found) == 1 else None


def enclosing_root(root: Path, layout_folders: tuple[str, ...]) -> Path | None:
    """``root``'s parent where ``root`` is one of the layout's folders of it (``DIR/data`` given for ``DIR``, AV2's
    ``DIR/train`` or INTERACTION's ``DIR/recorded_trackfiles``), else None."""
    inside = root.name in layout_folders and not holds_layout(root, layout_folders)
    return root.parent if inside and holds_layout(root.parent, layout_folders) else None


def nested_root_hint(root: Path, layout_folders: tuple[str, ...]) -> str:
    """``"; did you mean data_root DIR/child (it holds data/)?"`` for :func:`nested_root`, or ``"; did you mean
    data_root DIR (data_root is its data/ folder)?"`` for :func:`enclosing_root`, else ``""``.

    Parameters
    ----------
    root : the ``data_root`` given.
    layout_folders : the sub-folders a dataset root has (any one of them), e.g. ``("data",)`` for levelX.
    """
    parent = enclosing_root(root, layout_folders)
    if parent is not None:
        return f"; did you mean data_root {parent} (data_root is its {root.name}/ folder)?"
    nested = nested_root(root, layout_folders)
    if nested is None:
        return ""
    held = " or ".join(f"{name}/" for name in layout_folders if (nested / name).is_dir())
    return f"; did you mean data_root {nested} (it holds {held})?"


def missing_root_problem(root: Path, flag: str) -> str | None:
    """Why ``root`` (the ``data_root``, set by ``flag``) is no folder to read a dataset from, or None where it is
    one: a split of a folder that is not there had "no scenarios found", as if it were another dataset's."""
    if root.is_dir():
        return None
    return f"the {flag} folder {'is a file, not a folder' if root.exists() else 'does not exist'}"


def _first_entries(folder: Path, limit: int = MAX_ENTRIES_SCANNED) -> list[os.DirEntry]:
    """Up to ``limit`` entries of ``folder`` (none where it cannot be listed), hidden ones left out."""
    try:
        with os.scandir(folder) as entries:
            return [entry for _, entry in zip(range(limit), entries) if not entry.name.startswith(".")]
    except OSError:
        return []


def _holds_av2_scenarios(root: Path) -> bool:
    """A split folder of ``root`` whose first scenario folders hold a ``scenario_*.parquet`` (AV2's layout)."""
    for split in ("train", "val", "test"):
        folders = [entry for entry in _first_entries(root / split, 8) if entry.is_dir()]
        if any(next(Path(entry.path).glob("scenario_*.parquet"), None) for entry in folders):
            return True
    return False


def _holds_levelx_recordings(root: Path) -> bool:
    """``root/data/XX_tracks.csv`` (the levelX layout)."""
    return any(entry.name.endswith("_tracks.csv") for entry in _first_entries(root / "data"))


def _holds_interaction(root: Path) -> bool:
    """``root/recorded_trackfiles/`` (INTERACTION's full recordings), or a case file of its challenge layout
    (``train/<SCENARIO>_train.csv``, ``val/..._val.csv``, ``test_multi-agent/..._obs.csv``): a folder of the cases
    given to another DataModule got no hint, as its ``train/`` and ``val/`` are no AV2 scenario folders."""
    if (root / "recorded_trackfiles").is_dir():
        return True
    return any(entry.name.endswith(suffix) for folder, suffix in CASE_FOLDERS.values()
               for entry in _first_entries(root / folder))  # fmt: skip


@dataclass(frozen=True)
class DatasetLayout:
    """A dataset's folder layout that a ``data_root`` is recognised by, cheaply (a few folders listed)."""

    #: as messages name it, with its article: "an Argoverse 2 dataset".
    description: str
    #: the DataModules' ``generated_format`` values of the DataModules that read it.
    formats: tuple[str, ...]
    holds: Callable[[Path], bool]


#: The layouts :func:`recognised_layout` tells apart.
DATASET_LAYOUTS = (
    DatasetLayout("an Argoverse 2", ("av2",), _holds_av2_scenarios),
    DatasetLayout("a levelX (inD, rounD, exiD or highD)", tuple(f.name for f in (IND, ROUND, EXID, HIGHD)),
                  _holds_levelx_recordings),
    DatasetLayout("an INTERACTION", ("interaction",), _holds_interaction),
)


def recognised_layout(root: Path) -> DatasetLayout | None:
    """The first of :data:`DATASET_LAYOUTS` that ``root`` holds, or None."""
    return next((layout for layout in DATASET_LAYOUTS if layout.holds(root)), None)


def other_dataset_hint(root: Path, own_format: str | None, datamodule: str) -> str:
    """``"; it looks like an Argoverse 2 dataset, but the checkpoint's DataModule is InDDataModule"`` where ``root``
    holds another dataset's layout than the DataModule's (``own_format``, its ``generated_format``), else ``""``.

    Parameters
    ----------
    root : the ``data_root`` given.
    own_format : the DataModule's ``generated_format``.
    datamodule : how the message names the DataModule: ``"--data is InDDataModule"``.
    """
    layout = recognised_layout(root)
    if layout is None or own_format in layout.formats:
        return ""
    return f"; it looks like {layout.description} dataset, but {datamodule}"


class NestedRootHint:
    """DataModule mixin: the error for a split without sources ends with :func:`nested_root_hint`.

    Subclasses say which sub-folders a dataset root has (:meth:`layout_folders`).
    """

    def layout_folders(self, split: str) -> tuple[str, ...]:
        """The sub-folders (any one of them) a root of this dataset holds, for ``split``."""
        raise NotImplementedError

    #: How messages name where the DataModule's class came from (None: the flag that chose it, ``--data``); a
    #: command that rebuilds a checkpoint's DataModule sets "the checkpoint's DataModule".
    datamodule_origin: str | None = None

    def datamodule_named(self) -> str:
        """``"--data is InDDataModule"`` (a mixture's dataset: ``"--data.datasets.NAME is ..."``), or ``"the
        checkpoint's DataModule is InDDataModule"``, for messages."""
        flag = self.data_flag_prefix.removesuffix(".").removesuffix(".init_args")
        return f"{self.datamodule_origin or flag} is {type(self).__name__}"

    def with_nested_root_hint(self, error: DataError, split: str) -> DataError:
        """``error`` (of the same class, path and problem) with the hint added, where there is one: the folder
        above or below that holds the layout, else the other dataset ``data_root`` looks like."""
        hint = nested_root_hint(self.data_root, self.layout_folders(split)) or other_dataset_hint(
            self.data_root, self.generated_format, self.datamodule_named()
        )
        return type(error)(error.path, error.problem + hint) if hint else error

    def no_sources_error(self, split: str) -> DataError:
        return self.with_nested_root_hint(super().no_sources_error(split), split)
