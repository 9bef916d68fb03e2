"""The INTERACTION DataModule, for both layouts of a download (INTERACTION_FORMAT.md).

- ``layout="recordings"``: ``data_root/recorded_trackfiles/<SCENARIO>/vehicle_tracks_NNN.csv`` (+ pedestrian files)
  and ``data_root/maps/<SCENARIO>.osm``; each (file, split) is a cache :class:`Source`, cut into 11 s windows with
  inD's split-safe time blocks.
- ``layout="cases"``: ``data_root/{train,val,test_multi-agent}/<SCENARIO>_{train,val,obs}.csv`` and the same maps;
  each file is a source, each case a scene with 1 s observed and a 3 s horizon (``configs/interaction_cases.yaml``).
  The splits are the release's own; ``test`` has no ground truth (``vrd predict`` only).
- ``layout="auto"`` (default) reads the layout from the folders: ``recorded_trackfiles/`` means recordings,
  ``train/`` or ``val/`` cases; the checkpoint records the layout found, so ``vrd export`` needs no data folder.
"""

from __future__ import annotations

from pathlib import Path

from datamodules.base import SPLITS, SettingsSceneDataModule
from datamodules.cache import Source
from datamodules.errors import DataError, NoSourcesError, SettingsError
from datamodules.ind_extractor import IndSettings, recording_splits
from datamodules.interaction_extractor import EXTRACTOR_VERSION, InteractionSettings, extract
from datamodules.ind_map import resolve_map_backend
from datamodules.interaction_reader import CASE_FOLDERS, case_files, map_candidates, pedestrian_file, recording_files
from datamodules.levelx_datamodule import segmenter_values
from datamodules.nested_root import (
    NestedRootHint,
    holds_layout,
    missing_root_problem,
    nested_root_hint,
    other_dataset_hint,
)

#: The folders of each layout under the data root (layout A's, layout B's that detect_layout reads).
LAYOUT_FOLDERS = {"recordings": ("recorded_trackfiles",), "cases": ("train", "val")}


def detect_layout(root: Path, root_flag: str) -> str:
    """The layout ``root`` holds, or a DataError naming ``root`` and (for a root that is no folder) ``root_flag``."""
    problem = missing_root_problem(root, root_flag)
    if problem:
        raise NoSourcesError(root, problem)
    for layout, folders in LAYOUT_FOLDERS.items():  # recordings first
        if holds_layout(root, folders):
            return layout
    raise DataError(
        root, "neither recorded_trackfiles/ (full recordings) nor train/ or val/ (cases) is here"
        + (nested_root_hint(root, LAYOUT_FOLDERS["recordings"] + LAYOUT_FOLDERS["cases"])
           or other_dataset_hint(root, InteractionDataModule.generated_format, "--data is InteractionDataModule"))
    )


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
        self.layout = detect_layout(root, self.data_root_flag) if layout == "auto" else layout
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
