"""The levelX DataModules: inD's reader and segmenter for rounD, exiD and highD, their differences as data.

Layout: ``data_root/data/XX_{tracks,tracksMeta,recordingMeta}.csv`` and, except highD, ``data_root/<maps dir>/
<location folder>/<map file>``. Each (recording, split) is one cache :class:`Source`; the extractor is
:func:`datamodules.ind_extractor.extract_recording` with the settings bound.
"""

from __future__ import annotations

from pathlib import Path

from datamodules.base import SPLITS, SceneDataModule, SettingsSceneDataModule
from datamodules.cache import Source
from datamodules.errors import DataError, SettingsError
from datamodules.ind_extractor import EXTRACTOR_VERSION, IndSettings, extract_recording, recording_splits
from datamodules.ind_map import map_search_paths, resolve_map_backend
from datamodules.ind_reader import RecordingFiles, read_recording_meta, recording_files
from datamodules.levelx_formats import EXID, HIGHD, IND, ROUND, LevelXFormat
from datamodules.nested_root import NestedRootHint


#: The segmenter's settings (fields of :class:`IndSettings`) that a DataModule of recordings holds as attributes.
SEGMENTER_FIELDS = (
    "num_history_steps", "num_future_steps", "map_radius_m", "max_polyline_points", "window_s", "window_future_s",
    "window_stride_s", "split_mode", "num_time_blocks", "split_fractions", "split_seed", "ego_selection",
    "center_source",
)  # fmt: skip


def segmenter_values(datamodule: SceneDataModule) -> dict:
    """The :data:`SEGMENTER_FIELDS` of a DataModule, for :class:`IndSettings` (levelX and INTERACTION recordings)."""
    return {name: getattr(datamodule, name) for name in SEGMENTER_FIELDS}


class LevelXDataModule(NestedRootHint, SettingsSceneDataModule):
    """A levelX dataset (its :attr:`levelx` format), segmented into 11 s windows with split-safe time blocks.

    The files carry what reading them needs: the frame rate, the UTM origin and the location come from each
    recording's ``recordingMeta``; the settings below only choose how to cut and which map folder to prefer.

    Ego rule (``ego_selection="nearest_center"``): per window, of the agents whose class may be an ego
    (:attr:`datamodules.levelx_formats.LevelXFormat.ego_classes`: cars, vans, trucks and buses) and that are
    observed over the whole window, the one nearest at the present step to the site's centre (the mean of the map's
    centerline points, or of the track positions).

    Parameters (beyond :class:`datamodules.base.SceneDataModule`'s)
    ----------
    window_s : window length (AV2's 11 s).
    window_future_s : part of the window after the present step (6 s, so the present is at 4.9 s as in AV2); the
        observation is the ``num_history_steps`` up to the present, the horizon ``horizon_s`` after it.
    window_stride_s : time between the starts of consecutive windows.
    split_mode : ``"time_blocks"`` (each recording cut into ``num_time_blocks`` blocks given to the splits by a
        seeded permutation) or ``"recordings"`` (whole recordings to splits).
    num_time_blocks, split_fractions, split_seed : the split assignment (80/10/10 of 10 blocks by default).
    ego_selection : ``"nearest_center"`` (one scene per window, the vehicle present over the whole window nearest to
        the intersection centre) or ``"each_vehicle"`` (one scene per such vehicle).
    center_source : ``"map"`` (mean of the lanelet centerline points) or ``"tracks"`` (mean of track positions).
    maps_dir : folder(s) of the location folders, relative to ``data_root`` (or absolute); default the format's
        (e.g. ``maps/lanelets`` for inD and rounD, ``maps/lanelet2`` for exiD).
    location_folders : ``{locationId: folder or [folders, first existing wins]}``; default per the format notes.
    map_file_pattern : glob of the map inside its folder.
    map_backend : ``"auto"`` (lanelet2 when it imports, else XML), ``"lanelet2"`` or ``"xml"``.
    use_map : load the maps (False: scenes without polylines).
    recordings : keep only these recording ids (default all under ``data_root/data``).
    """

    extract_function = staticmethod(extract_recording)
    #: The map back end as resolved here ("auto": lanelet2 or XML, which build other centerlines), so a checkpoint
    #: reads its maps with the back end it was trained with (:func:`datamodules.ind_map.resolve_map_backend`).
    resolved_settings = ("map_backend",)

    #: The dataset's file conventions; subclasses set it.
    levelx: LevelXFormat = IND

    def __init__(
        self,
        data_root: str,
        *,
        # The extractor's settings default to IndSettings', their one definition.
        window_s: float = IndSettings.window_s,
        window_future_s: float = IndSettings.window_future_s,
        window_stride_s: float = IndSettings.window_stride_s,
        split_mode: str = IndSettings.split_mode,
        num_time_blocks: int = IndSettings.num_time_blocks,
        split_fractions: tuple[float, float, float] | list[float] = IndSettings.split_fractions,
        split_seed: int = IndSettings.split_seed,
        ego_selection: str = IndSettings.ego_selection,
        center_source: str = IndSettings.center_source,
        maps_dir: str | list[str] | None = None,
        location_folders: dict[int, str | list[str]] | None = None,
        map_file_pattern: str = IndSettings.map_file_pattern,
        map_backend: str = IndSettings.map_backend,
        use_map: bool = IndSettings.use_map,
        recordings: list[int] | None = None,
        test_split: str = "test",
        **kwargs,
    ):
        # Resolved before the base records the settings (resolved_settings): "auto" is this machine's back end.
        self.map_backend = resolve_map_backend(map_backend)
        super().__init__(data_root, test_split=test_split, **kwargs)
        self.window_s = window_s
        self.window_future_s = window_future_s
        self.window_stride_s = window_stride_s
        self.split_mode = split_mode
        self.num_time_blocks = num_time_blocks
        self.split_fractions = tuple(float(f) for f in split_fractions)
        self.split_seed = split_seed
        self.ego_selection = ego_selection
        self.center_source = center_source
        self.maps_dir = list(self.levelx.maps_dirs) if maps_dir is None else maps_dir
        folders = self.levelx.folders if location_folders is None else location_folders
        self.location_folders = tuple(
            sorted((int(k), (v,) if isinstance(v, str) else tuple(v)) for k, v in folders.items())
        )
        self.map_file_pattern = map_file_pattern
        self.use_map = use_map
        self.recordings = None if recordings is None else sorted(int(r) for r in recordings)
        self.settings.validate()

    @property
    def cache_name(self) -> str:
        return self.levelx.name

    @property
    def generated_format(self) -> str:
        return self.levelx.name  # `vrd generate ind|round|exid|highd`

    @property
    def settings(self) -> IndSettings:
        dirs = [self.maps_dir] if isinstance(self.maps_dir, str) else list(self.maps_dir)
        return IndSettings(
            maps_dir=tuple(str(p if p.is_absolute() else self.data_root / p) for p in map(Path, dirs)),
            dataset=self.levelx.name,
            **segmenter_values(self),
            location_folders=self.location_folders,
            map_file_pattern=self.map_file_pattern,
            map_backend=self.map_backend,
            use_map=self.use_map,
        )

    def extractor_settings(self) -> dict:
        return {**super().extractor_settings(), "levelx_extractor_version": EXTRACTOR_VERSION}

    def list_sources(self, split: str) -> list[Source]:
        if split not in SPLITS:
            raise SettingsError(f"{self.split_settings(split)}, but {self.levelx.title} has splits {SPLITS}")
        data_dir = self.data_root / "data"
        if not data_dir.is_dir():
            error = DataError(data_dir, "not found (expected data_root/data/XX_tracks.csv, ...)")
            raise self.with_nested_root_hint(error, split)
        files = recording_files(data_dir)
        if self.recordings is not None:
            self._check_recordings_exist(data_dir, [f.recording_id for f in files])
            files = [f for f in files if f.recording_id in self.recordings]
        if self.split_mode == "recordings":
            assignment = recording_splits([f.recording_id for f in files], self.split_fractions, self.split_seed)
            files = [f for f in files if assignment[f.recording_id] == split]
        settings = self.settings
        return [
            Source(
                source_id=f"{f.tracks.name.split('_')[0]}-{split}", path=str(f.tracks), split=split,
                # a fixed metadata file, or an edited or added map, re-extracts the recording
                inputs=(str(f.tracks_meta), str(f.recording_meta), *self._map_inputs(f, settings)),
            )
            for f in files
        ]

    def layout_folders(self, split: str) -> tuple[str, ...]:
        return ("data",)  # data_root/data/XX_tracks.csv

    def _check_recordings_exist(self, data_dir: Path, held: list[int]) -> None:
        """A SettingsError for ``recordings`` naming one that ``data_dir`` does not hold: it was left out without a
        word (the others were read), or, named alone, the split had "no scenarios", as if of another dataset."""
        missing = sorted(set(self.recordings) - set(held))
        if missing:
            raise SettingsError(
                f"{self.setting_flag('recordings')} is {self.recordings}, but {data_dir} holds no "
                f"{'recording' if len(missing) == 1 else 'recordings'} {', '.join(map(str, missing))} (it holds "
                f"recordings {sorted(set(held))})"
            )

    def _map_inputs(self, files: RecordingFiles, settings: IndSettings) -> tuple[str, ...]:
        """The map folders and the map a recording's extraction may read (:func:`datamodules.ind_map.map_search_paths`
        of its ``locationId``), for :attr:`Source.inputs`; none where it reads no Lanelet2 map."""
        if not settings.use_map or self.levelx.lane_markings:
            return ()  # highD's map is in its recordingMeta, an input already
        try:
            location_id = read_recording_meta(files.recording_meta, self.levelx).location_id
        except DataError:
            # Its extraction refuses the recording for the same reason; fixing the file changes the fingerprint.
            return ()
        paths = map_search_paths(settings.maps_dir, location_id, dict(settings.location_folders), settings.map_file_pattern)
        return tuple(str(p) for p in paths)


class RounDDataModule(LevelXDataModule):
    """rounD (roundabouts): inD's files with rounD's classes, locationIds 0-2 and map folders (LEVELX_FORMAT.md)."""

    levelx = ROUND


class ExiDDataModule(LevelXDataModule):
    """exiD (highway entries and exits): inD's columns plus lane columns (not read), Lanelet2 maps under
    ``maps/lanelet2`` (LEVELX_FORMAT.md)."""

    levelx = EXID


class HighDDataModule(LevelXDataModule):
    """highD (highways): ``id`` columns, corner positions in a y-down frame (read as centres, y up), no heading
    (from the velocity), and a map of straight lanes from recordingMeta's lane markings (LEVELX_FORMAT.md).

    The dataset frame of its scenes is the file's frame with y negated: ``to_dataset_frame`` gives ``(x, -y)`` of
    the box centres in the file.
    """

    levelx = HIGHD
