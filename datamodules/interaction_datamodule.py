"""The INTERACTION DataModule, for both layouts of a download (INTERACTION_FORMAT.md).

- ``layout="recordings"``: ``data_root/recorded_trackfiles/<SCENARIO>/vehicle_tracks_NNN.csv`` (+ pedestrian files)
  and ``data_root/maps/<SCENARIO>.osm``; each (file, split) is a cache :class:`Source`, cut into 11 s windows with
  inD's split-safe time blocks.
- ``layout="cases"``: ``data_root/{train,val,test_multi-agent}/<SCENARIO>_{train,val,obs}.csv`` and the same maps;
  each file is a source, each case a scene with 1 s observed and a 3 s horizon (``configs/interaction_cases.yaml``).
  The splits are the release's own; ``test`` has no ground truth (``vrd predict`` only).
- ``layout="auto"`` (default) reads the layout from the folders: ``recorded_trackfiles/`` means recordings,
  ``train/``, ``val/``, ``test_multi-agent/`` or ``test_conditional-multi-agent/`` cases; a root that holds both
  layouts (as ``vrd generate interaction`` writes) is refused, naming both, since which one is meant is not known.
  The checkpoint records the layout found, so ``vrd export`` needs no data folder.
"""

from __future__ import annotations

import os
from pathlib import Path

from datamodules.base import SPLITS, SettingsSceneDataModule
from datamodules.cache import Source
from datamodules.errors import DataError, NoSourcesError, SettingsError
from datamodules.ind_extractor import IndSettings, recording_splits
from datamodules.interaction_extractor import EXTRACTOR_VERSION, InteractionSettings, extract
from datamodules.ind_map import resolve_map_backend
from datamodules.interaction_reader import (
    CASE_FOLDERS,
    CONDITIONAL_TEST_FOLDER,
    case_files,
    map_candidates,
    pedestrian_file,
    recording_files,
)
from datamodules.levelx_datamodule import segmenter_values
from datamodules.nested_root import (
    NestedRootHint,
    holds_layout,
    missing_root_problem,
    nested_root,
    nested_root_hint,
    other_dataset_hint,
)

#: The folders of each layout under the data root, any one of which tells the layout (a download of the test set
#: alone holds ``test_multi-agent/``; one of the conditional test set alone is told so that its error says why its
#: cases are not read).
LAYOUT_FOLDERS = {
    "recordings": ("recorded_trackfiles",),
    "cases": tuple(folder for folder, _ in CASE_FOLDERS.values()) + (CONDITIONAL_TEST_FOLDER,),
}
#: How messages name each layout.
LAYOUT_NAMES = {"recordings": "full recordings", "cases": "the challenge's cases"}


def layouts_held(root: Path) -> list[str]:
    """The layouts (of :data:`LAYOUT_FOLDERS`) whose folders ``root`` has."""
    return [layout for layout, folders in LAYOUT_FOLDERS.items() if holds_layout(root, folders)]


def layout_folders_held(root: Path, layout: str) -> str:
    """``"train/ and val/"``: the folders of ``layout`` that ``root`` has, for messages."""
    return " and ".join(f"{name}/" for name in LAYOUT_FOLDERS[layout] if (root / name).is_dir())


def detect_layout(root: Path, root_flag: str, layout_flag: str = "--data.layout") -> str:
    """The layout ``root`` holds.

    Raises
    ------
    DataError
        ``root`` is no folder (naming ``root_flag``), holds neither layout, or holds both (as a generated folder
        does, or a download of both unzipped into one folder): reading the recordings there, without a word, trained
        on other scenes than a user of the cases meant. The error names both layouts' folders, ``layout_flag`` and
        ``root_flag``.
    """
    problem = missing_root_problem(root, root_flag)
    if problem:
        raise NoSourcesError(root, problem)
    held = layouts_held(root)
    if len(held) > 1:
        # The official scripts' repository, which the data is copied into, has recorded_trackfiles/ with only its
        # hidden toy scenario: a release of the cases copied there is no root of both layouts.
        held = [layout for layout in held if _layout_has_entries(root, layout)] or held
    if len(held) == 1:
        return held[0]
    if held:
        both = " and ".join(f"{layout_folders_held(root, layout)} ({LAYOUT_NAMES[layout]}, layout {layout!r})"
                            for layout in held)  # fmt: skip
        raise DataError(
            root, f"holds both INTERACTION layouts: {both}; set {layout_flag} to 'recordings' or 'cases' "
            f"(configs/interaction.yaml and configs/interaction_cases.yaml set it), or point {root_flag} at a folder "
            f"that holds one of them"
        )
    raise DataError(
        root, "neither recorded_trackfiles/ (full recordings) nor train/, val/ or test_multi-agent/ (cases) is here"
        + (nested_layouts_hint(root) or nested_root_hint(root, sum(LAYOUT_FOLDERS.values(), ()))
           or other_dataset_hint(root, InteractionDataModule.generated_format, "--data is InteractionDataModule"))
    )


def _layout_has_entries(root: Path, layout: str) -> bool:
    """Whether a folder of ``layout`` under ``root`` holds an entry that is not hidden."""
    for name in LAYOUT_FOLDERS[layout]:
        try:
            with os.scandir(root / name) as entries:
                if any(not entry.name.startswith(".") for entry in entries):
                    return True
        except OSError:  # absent, or not a folder
            continue
    return False


def nested_layouts_hint(root: Path) -> str:
    """``"; did you mean data_root DIR/A (full recordings) or DIR/B (the challenge's cases)?"`` where one folder
    under ``root`` holds each layout (both downloads unzipped side by side), else ``""``; the hint of one folder for
    both found none there, as two folders held "the layout"."""
    found = {layout: nested_root(root, folders) for layout, folders in LAYOUT_FOLDERS.items()}
    if None in found.values() or len(set(found.values())) != len(found):
        return ""
    choices = " or ".join(f"{path} ({LAYOUT_NAMES[layout]})" for layout, path in found.items())
    return f"; did you mean data_root {choices}?"


class InteractionDataModule(NestedRootHint, SettingsSceneDataModule):
    """INTERACTION as :class:`SceneBatch` (see the module docstring for the layouts, and
    :mod:`datamodules.interaction_extractor` for the ego and scoring rules).

    Parameters (beyond :class:`datamodules.base.SceneDataModule`'s)
    ----------
    layout : ``"auto"``, ``"recordings"`` or ``"cases"``.
    window_s, window_future_s, window_stride_s, split_mode, num_time_blocks, split_fractions, split_seed,
    ego_selection, center_source : layout A's segmenter, as :class:`datamodules.levelx_datamodule.LevelXDataModule`.
    num_observed_frames : layout B: observed frames per case (the challenge's 10, i.e. 1 s).
    maps_dir : the maps folder, relative to ``data_root`` (or absolute).
    map_backend, use_map : as inD's.
    scenarios : keep only these scenarios (default all).
    """

    extract_function = staticmethod(extract)

    cache_name = "interaction"
    generated_format = "interaction"
    # The layout found for "auto": a checkpoint is rebuilt (by `vrd export`) where the data folder may not be.
    #: ``map_backend`` as resolved here, as inD's (:func:`datamodules.ind_map.resolve_map_backend`).
    resolved_settings = ("layout", "map_backend")

    def __init__(
        self,
        data_root: str,
        *,
        layout: str = "auto",
        # The extractor's settings default to its settings classes' (IndSettings, InteractionSettings), their one
        # definition.
        window_s: float = IndSettings.window_s,
        window_future_s: float = IndSettings.window_future_s,
        window_stride_s: float = IndSettings.window_stride_s,
        split_mode: str = IndSettings.split_mode,
        num_time_blocks: int = IndSettings.num_time_blocks,
        split_fractions: tuple[float, float, float] | list[float] = IndSettings.split_fractions,
        split_seed: int = IndSettings.split_seed,
        ego_selection: str = IndSettings.ego_selection,
        center_source: str = IndSettings.center_source,
        num_observed_frames: int = InteractionSettings.num_observed_frames,
        maps_dir: str = "maps",
        map_backend: str = InteractionSettings.map_backend,
        use_map: bool = InteractionSettings.use_map,
        scenarios: list[str] | None = None,
        test_split: str | None = None,
        **kwargs,
    ):
        root = Path(data_root).expanduser()
        if layout == "auto":
            layout = detect_layout(root, self.data_root_flag, self.setting_flag("layout"))
        self.layout = layout
        self.map_backend = resolve_map_backend(map_backend)
        # Cases have ground truth in train and val only; recordings in every split.
        default_test = "val" if self.layout == "cases" else "test"
        super().__init__(data_root, test_split=test_split or default_test, **kwargs)
        self.window_s = window_s
        self.window_future_s = window_future_s
        self.window_stride_s = window_stride_s
        self.split_mode = split_mode
        self.num_time_blocks = num_time_blocks
        self.split_fractions = tuple(float(f) for f in split_fractions)
        self.split_seed = split_seed
        self.ego_selection = ego_selection
        self.center_source = center_source
        self.num_observed_frames = num_observed_frames
        if self.layout == "cases":  # a case observes its first frames only: older history steps are always masked
            self.observed_history_steps = min(num_observed_frames, self.num_history_steps)
        self.maps_dir = maps_dir
        self.use_map = use_map
        self.scenarios = None if scenarios is None else sorted(scenarios)
        self.settings.validate()

    @property
    def settings(self) -> InteractionSettings:
        maps = Path(self.maps_dir)
        segmenter = IndSettings(maps_dir="", dataset="interaction", **segmenter_values(self))
        return InteractionSettings(
            layout=self.layout,
            maps_dir=str(maps if maps.is_absolute() else self.data_root / maps),
            segmenter=segmenter,
            num_observed_frames=self.num_observed_frames,
            use_map=self.use_map,
            map_backend=self.map_backend,
        )


    def extractor_settings(self) -> dict:
        return {**super().extractor_settings(), "interaction_extractor_version": EXTRACTOR_VERSION}

    def layout_folders(self, split: str) -> tuple[str, ...]:
        if self.layout == "cases":
            return (CASE_FOLDERS[split][0],) if split in CASE_FOLDERS else LAYOUT_FOLDERS["cases"]
        return LAYOUT_FOLDERS["recordings"]

    def no_sources_error(self, split: str) -> DataError:
        """The base's error, saying which files the layout reads for ``split`` and what else ``data_root`` holds (the
        other layout; the conditional test cases, which are not read), then :class:`NestedRootHint`'s hint: a
        download of the conditional test set alone said "no scenarios found", which named neither."""
        error = super(NestedRootHint, self).no_sources_error(split)  # the hint goes last, after what is added here
        problem = error.problem + f"; {self._expected_files(split)}"
        if self.data_root.is_dir():
            problem += self._other_folders_note(split)
        return self.with_nested_root_hint(type(error)(error.path, problem), split)

    def _expected_files(self, split: str) -> str:
        if self.layout == "recordings":
            return "the recordings are read from recorded_trackfiles/<SCENARIO>/vehicle_tracks_NNN.csv"
        folder, suffix = CASE_FOLDERS[split]
        return f"the {split} cases are read from {folder}/<SCENARIO>{suffix}"

    def _other_folders_note(self, split: str) -> str:
        """What ``data_root`` holds that this layout does not read, for :meth:`no_sources_error`."""
        other = [layout for layout in layouts_held(self.data_root) if layout != self.layout]
        if other:
            return (f"; it holds {layout_folders_held(self.data_root, other[0])} ({LAYOUT_NAMES[other[0]]}): set "
                    f"{self.setting_flag('layout')} {other[0]!r} to read them")  # fmt: skip
        if self.layout != "cases" or split != "test":
            return ""
        if (self.data_root / CONDITIONAL_TEST_FOLDER).is_dir():
            return (f"; {CONDITIONAL_TEST_FOLDER}/ is here, but its cases are not read: what they give as the "
                    f"condition is unverified (INTERACTION_FORMAT.md), and read as {CASE_FOLDERS['test'][0]}/'s cases "
                    f"its rows would become observed or future frames without a word")
        # Another release's test folder (the single-agent one's, say), which the format notes do not describe.
        others = sorted(f"{p.name}/" for p in self.data_root.glob("test*") if p.is_dir())
        if others:
            return (f"; {' and '.join(others)} {'is' if len(others) == 1 else 'are'} here, but INTERACTION_FORMAT.md "
                    f"describes no such test folder, so {'it is' if len(others) == 1 else 'they are'} not read")
        return ""

    def _keep(self, scenario: str) -> bool:
        return self.scenarios is None or scenario in self.scenarios or scenario.rsplit("_", 1)[0] in self.scenarios

    def list_sources(self, split: str) -> list[Source]:
        if split not in SPLITS:
            raise SettingsError(f"{self.split_settings(split)}, but INTERACTION has splits {SPLITS}")
        self._check_scenarios_exist()
        if self.layout == "cases":
            return [
                Source(source_id=f"{name}-{split}", path=str(path), split=split, inputs=self._map_inputs(name))
                for name, path in case_files(self.data_root, split)
                if self._keep(name)
            ]
        files = [f for f in recording_files(self.data_root) if self._keep(f[0])]
        if self.split_mode == "recordings":
            index = {name: i for i, (name, _, _) in enumerate(files)}
            assignment = recording_splits(list(index.values()), self.split_fractions, self.split_seed)
            files = [f for f in files if assignment[index[f[0]]] == split]
        return [
            Source(
                source_id=f"{name}-{split}", path=str(vehicle), split=split,
                inputs=(str(pedestrian_file(vehicle)), *self._map_inputs(vehicle.parent.name)),
            )
            for name, vehicle, _ in files
        ]

    def _check_scenarios_exist(self) -> None:
        """A SettingsError for ``scenarios`` naming one that no file of the layout (in any split) belongs to: it was
        left out without a word (a misspelt name), or, named alone, the split had "no scenarios"."""
        if self.scenarios is None:
            return
        if self.layout == "cases":
            names = {name for split in SPLITS for name, _ in case_files(self.data_root, split)}
            held = names
        else:
            recordings = recording_files(self.data_root)
            names = {name for name, _, _ in recordings}
            held = {vehicle.parent.name for _, vehicle, _ in recordings}
        missing = [s for s in self.scenarios if not any(n == s or n.rsplit("_", 1)[0] == s for n in names)]
        if missing:
            raise SettingsError(
                f"{self.setting_flag('scenarios')} is {self.scenarios}, but {self.data_root} holds no "
                f"{'scenario' if len(missing) == 1 else 'scenarios'} {', '.join(map(repr, missing))} (it holds "
                f"scenarios {sorted(held)})"
            )

    def _map_inputs(self, scenario: str) -> tuple[str, ...]:
        """The files besides the tracks that a scenario's extraction may read (:attr:`Source.inputs`): its map
        candidates, present or not, so that a map added or fixed later re-extracts the scenario's sources."""
        return tuple(str(p) for p in map_candidates(Path(self.settings.maps_dir), scenario)) if self.use_map else ()
