"""The hint for a ``data_root`` one folder above the dataset: ``DIR`` where the download unzipped to
``DIR/inD-dataset-v1.0/data/...``, ``DIR/INTERACTION-Dataset-DR-v1_1/recorded_trackfiles/...`` or
``DIR/av2/train/...``; or one folder inside it (``DIR/data``, ``DIR/train``); or ``~/...`` from a config file, which
no shell expanded. The "nothing found" errors were right but did not say where the dataset was."""

from __future__ import annotations

import os
from pathlib import Path

from datamodules.errors import DataError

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
    data_root DIR (data_root is its data/ folder)?"`` for :func:`enclosing_root`, the home folder for a ``~`` that
    no shell expanded, else ``""``.

    Parameters
    ----------
    root : the ``data_root`` given.
    layout_folders : the sub-folders a dataset root has (any one of them), e.g. ``("data",)`` for levelX.
    """
    home = root.expanduser()
    if home != root and not root.exists() and home.exists():
        # A config file's path is not expanded by a shell: "~/data" is a folder named "~".
        return f"; data_root starts with '~', which is not expanded: did you mean {home}?"
    parent = enclosing_root(root, layout_folders)
    if parent is not None:
        return f"; did you mean data_root {parent} (data_root is its {root.name}/ folder)?"
    nested = nested_root(root, layout_folders)
    if nested is None:
        return ""
    held = " or ".join(f"{name}/" for name in layout_folders if (nested / name).is_dir())
    return f"; did you mean data_root {nested} (it holds {held})?"


class NestedRootHint:
    """DataModule mixin: the error for a split without sources ends with :func:`nested_root_hint`.

    Subclasses say which sub-folders a dataset root has (:meth:`layout_folders`).
    """

    def layout_folders(self, split: str) -> tuple[str, ...]:
        """The sub-folders (any one of them) a root of this dataset holds, for ``split``."""
        raise NotImplementedError

    def with_nested_root_hint(self, error: DataError, split: str) -> DataError:
        """``error`` (of the same class, path and problem) with the hint added, where there is one."""
        hint = nested_root_hint(self.data_root, self.layout_folders(split))
        return type(error)(error.path, error.problem + hint) if hint else error

    def no_sources_error(self, split: str) -> DataError:
        return self.with_nested_root_hint(super().no_sources_error(split), split)
