"""levelX (inD, rounD, exiD, highD) recordings to scenes: 25 Hz tracks resampled onto a 10 Hz grid and cut into
split-safe windows. INTERACTION's full recordings (10 Hz) reuse the windowing (:mod:`datamodules.interaction`).

Time grid: step ``k`` of a recording is at ``t = k / 10`` s, i.e. at frame ``k * frameRate / 10`` (2.5 at 25 Hz),
frames renumbered to start where the format's notes start them (0; highD 1), whatever number the file starts at
(:func:`from_first_frame`).
A track is observed at step ``k`` when that frame lies within its first and last frame; its state there is linearly
interpolated between the two neighbouring frames (position and velocity) and on the circle (heading). No frame is
dropped: every raw row contributes to the interpolation.

Splits (:func:`block_splits`): ``"time_blocks"`` cuts each recording's frames into ``num_time_blocks`` equal blocks
and gives each block a split by a seeded, deterministic permutation (``split_fractions`` of the blocks each);
windows are cut inside maximal runs of consecutive blocks of one split and never use a frame of another split's block
(not even as an interpolation neighbour). ``"recordings"`` gives whole recordings to splits
(:func:`recording_splits`).

Windows: ``window_s`` long (11 s, AV2's length), the present step ``window_future_s`` (6 s) before the end, so the
observation (``num_history_steps``) ends at the present and the horizon (``num_future_steps``) follows it.
Consecutive windows start ``window_stride_s`` apart.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datamodules.cache import Source
from datamodules.errors import DataError
from datamodules.ind_map import (
    LaneletMap,
    distance_to_map,
    find_map_file,
    lane_marking_map,
    load_lanelet_map,
    utm_origin_problem,
)
from datamodules.ind_reader import (
    DEFAULT_LOCATION_FOLDERS,
    Tracks,
    check_against_meta,
    check_frame_rate,
    check_recording_files,
    check_track_count,
    check_velocity_signs,
    read_recording_meta,
    read_tracks,
    read_tracks_meta,
    track_bounds,
)
from datamodules.levelx_formats import levelx_format
from datamodules.scene import SceneArrays, make_scene, wrap_angle
from datamodules.vocabulary import DYNAMIC_AGENT_TYPES, AgentType

GRID_HZ = 10.0
#: Bump when this module changes what it extracts from a levelX recording (it keys the cache). 2: frames count from
#: the recording's first frame, whatever number the file gives it.
EXTRACTOR_VERSION = 2
SPLIT_NAMES = ("train", "val", "test")
#: The longest a recording can last. A drone flies well under an hour on one battery (levelX's recordings last about
#: 20 min: rounD 06 is 1249.6 s, LEVELX_FORMAT.md); a day bounds camera recordings too, and keeps the segmenter's
#: grid under a million steps, where a corrupt frame or timestamp would make it billions (gigabytes of windows).
MAX_RECORDING_S = 24 * 3600.0
EGO_TYPES = (int(AgentType.VEHICLE), int(AgentType.BUS))


# --------------------------------------------------------------------------------------------------------------------
# Splits
# --------------------------------------------------------------------------------------------------------------------


def _counts(total: int, fractions: tuple[float, float, float]) -> list[int]:
    """Largest-remainder apportionment of ``total`` items to the three splits."""
    fr = np.asarray(fractions, dtype=np.float64)
    if fr.shape != (3,) or (fr < 0).any() or fr.sum() <= 0:
        raise ValueError(f"split_fractions must be three non-negative numbers, got {fractions}")
    raw = fr / fr.sum() * total
    counts = np.floor(raw).astype(int)
    for i in np.argsort(-(raw - counts), kind="stable")[: total - counts.sum()]:
        counts[i] += 1
    # Every split with a positive fraction gets at least one item when there are enough (3 recordings: 1/1/1).
    for i in np.flatnonzero((fr > 0) & (counts == 0)):
        donor = int(np.argmax(counts))
        if counts[donor] > 1:
            counts[donor] -= 1
            counts[i] += 1
    return counts.tolist()


def block_splits(recording_id: int, num_blocks: int, fractions, seed: int) -> list[str]:
    """The split of each time block of a recording (deterministic in ``seed`` and ``recording_id``)."""
    counts = _counts(num_blocks, tuple(fractions))
    labels = np.repeat(np.arange(3), counts)
    perm = np.random.default_rng([int(seed), int(recording_id)]).permutation(num_blocks)
    out = np.empty(num_blocks, dtype=int)
    out[perm] = labels
    return [SPLIT_NAMES[i] for i in out]


def recording_splits(recording_ids: list[int], fractions, seed: int) -> dict[int, str]:
    """Whole recordings to splits: a seeded permutation, ``split_fractions`` of the recordings each."""
    ids = sorted(int(r) for r in recording_ids)
    counts = _counts(len(ids), tuple(fractions))
    labels = np.repeat(np.arange(3), counts)
    perm = np.random.default_rng([int(seed), 7919]).permutation(len(ids))
    return {ids[p]: SPLIT_NAMES[labels[i]] for i, p in enumerate(perm)}


def split_frame_runs(num_frames: int, block_labels: list[str], split: str) -> list[tuple[int, int]]:
    """Half-open frame ranges ``[a, b)`` of the maximal runs of consecutive blocks that belong to ``split``."""
    n = len(block_labels)
    edges = [int(round(i * num_frames / n)) for i in range(n + 1)]
    runs, start = [], None
    for i, label in enumerate(block_labels + [None]):
        if label == split and start is None:
            start = edges[i]
        elif label != split and start is not None:
            runs.append((start, edges[i]))
            start = None
    return runs


# --------------------------------------------------------------------------------------------------------------------
# Resampling
# --------------------------------------------------------------------------------------------------------------------


@dataclass
class Resampled:
    """Every track of a recording on the 10 Hz grid, concatenated.

    ``states[offset[i] + j]`` is track ``i`` at grid step ``k_first[i] + j``, for ``j`` up to ``k_last - k_first``.
    """

    track_ids: np.ndarray  # (N,) int64
    agent_type: np.ndarray  # (N,) int64
    k_first: np.ndarray  # (N,) int64, first grid step
    k_last: np.ndarray  # (N,) int64, last grid step (inclusive); < k_first when the track covers no grid step
    offset: np.ndarray  # (N,) int64
    states: np.ndarray  # (M, 5) float64: x, y, heading (rad, wrapped), vx, vy


def resample_tracks(tracks, frame_rate: float, grid_hz: float = GRID_HZ, frame_lo=None, frame_hi=None):
    """Interpolate each track at the grid steps inside its frames (and inside ``[frame_lo, frame_hi]``).

    Returns (track ids, first row, k_first, k_last, offsets, states) with ``states`` as in :class:`Resampled`.
    """
    ids, starts, first, last = track_bounds(tracks)
    ratio = frame_rate / grid_hz  # frames per grid step
    lo_f = first if frame_lo is None else np.maximum(first, frame_lo)
    hi_f = last if frame_hi is None else np.minimum(last, frame_hi)
    # k * ratio must lie in [lo_f, hi_f]; a tiny tolerance keeps exact multiples (e.g. 2.5 * 2 = 5).
    k_first = np.ceil(lo_f / ratio - 1e-9).astype(np.int64)
    k_last = np.floor(hi_f / ratio + 1e-9).astype(np.int64)
    n_steps = np.maximum(k_last - k_first + 1, 0)
    offsets = np.r_[0, np.cumsum(n_steps)[:-1]].astype(np.int64)
    total = int(n_steps.sum())
    owner = np.repeat(np.arange(len(ids)), n_steps)
    k = np.arange(total) - np.repeat(offsets, n_steps) + np.repeat(k_first, n_steps)
    pos = k * ratio  # fractional frame
    base = np.floor(pos + 1e-9).astype(np.int64)
    frac = np.clip(pos - base, 0.0, 1.0)
    row0 = starts[owner] + (base - first[owner])
    row1 = np.minimum(row0 + 1, starts[owner] + (last[owner] - first[owner]))
    frac = np.where(row1 == row0, 0.0, frac)

    def lerp(values: np.ndarray) -> np.ndarray:
        return values[row0] * (1.0 - frac) + values[row1] * frac

    heading = np.deg2rad(tracks.heading_deg)
    # On the circle: the shortest signed difference between the two neighbours.
    dh = wrap_angle(heading[row1] - heading[row0])
    states = np.empty((total, 5))
    states[:, 0] = lerp(tracks.x)
    states[:, 1] = lerp(tracks.y)
    states[:, 2] = wrap_angle(heading[row0] + frac * dh)
    states[:, 3] = lerp(tracks.vx)
    states[:, 4] = lerp(tracks.vy)
    return ids, starts, k_first, k_last, offsets, states


# --------------------------------------------------------------------------------------------------------------------
# Windows
# --------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WindowSettings:
    """The windows' lengths (s), always :attr:`IndSettings.windows`: their defaults are IndSettings'."""

    window_s: float
    window_future_s: float
    window_stride_s: float

    @property
    def window_steps(self) -> int:
        return int(round(self.window_s * GRID_HZ))

    @property
    def present_offset(self) -> int:
        """Index of the present step inside a window."""
        return self.window_steps - 1 - int(round(self.window_future_s * GRID_HZ))

    @property
    def stride_steps(self) -> int:
        return max(1, int(round(self.window_stride_s * GRID_HZ)))


def window_starts(frame_a: int, frame_b: int, frame_rate: float, settings: WindowSettings) -> np.ndarray:
    """Grid steps at which windows start inside the frame run ``[frame_a, frame_b)``.

    Every grid step of a window, and both frames it interpolates between, lie in the run.
    """
    ratio = frame_rate / GRID_HZ
    k_min = math.ceil(frame_a / ratio - 1e-9)
    k_max_end = math.floor((frame_b - 1) / ratio + 1e-9)  # last grid step whose frames lie in the run
    last_start = k_max_end - (settings.window_steps - 1)
    if last_start < k_min:
        return np.zeros(0, dtype=np.int64)
    return np.arange(k_min, last_start + 1, settings.stride_steps, dtype=np.int64)


def count_windows(num_frames: int, frame_rate: float, block_labels: list[str], split: str, settings: WindowSettings):
    """How many windows a split of a recording yields (before ego selection drops any)."""
    return sum(
        len(window_starts(a, b, frame_rate, settings)) for a, b in split_frame_runs(num_frames, block_labels, split)
    )


@dataclass(frozen=True)
class IndSettings:
    """Everything the extractor needs; picklable, bound into :func:`extract_recording` by the DataModule.

    ``maps_dir`` is one folder or several (first existing wins); ``dataset`` names the
    :class:`datamodules.levelx_formats.LevelXFormat` that reads the files.
    """

    maps_dir: str | tuple[str, ...]
    dataset: str = "ind"
    num_history_steps: int = 40
    num_future_steps: int = 60
    map_radius_m: float = 150.0
    max_polyline_points: int = 20
    window_s: float = 11.0
    window_future_s: float = 6.0
    window_stride_s: float = 1.0
    split_mode: str = "time_blocks"
    num_time_blocks: int = 10
    split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)
    split_seed: int = 0
    ego_selection: str = "nearest_center"
    center_source: str = "map"
    location_folders: tuple = tuple(sorted((k, tuple(v)) for k, v in DEFAULT_LOCATION_FOLDERS.items()))
    map_file_pattern: str = "*.osm"
    map_backend: str = "auto"
    use_map: bool = True

    @property
    def windows(self) -> WindowSettings:
        return WindowSettings(self.window_s, self.window_future_s, self.window_stride_s)

    def validate(self) -> None:
        w = self.windows
        if self.split_mode not in ("time_blocks", "recordings"):
            raise ValueError(f"split_mode must be 'time_blocks' or 'recordings', got {self.split_mode!r}")
        if self.ego_selection not in ("nearest_center", "each_vehicle"):
            raise ValueError(f"ego_selection must be 'nearest_center' or 'each_vehicle', got {self.ego_selection!r}")
        if self.center_source not in ("map", "tracks"):
            raise ValueError(f"center_source must be 'map' or 'tracks', got {self.center_source!r}")
        if w.present_offset + 1 < self.num_history_steps:
            raise ValueError(
                f"the window has {w.present_offset + 1} steps up to the present, fewer than num_history_steps="
                f"{self.num_history_steps}; increase window_s or decrease window_future_s"
            )
        if w.window_steps - 1 - w.present_offset < self.num_future_steps:
            raise ValueError(
                f"window_future_s={self.window_future_s} is shorter than the horizon ({self.num_future_steps} steps)"
            )


def recording_paths(tracks_path: str | Path) -> tuple[Path, Path, Path, str]:
    """(tracks, tracksMeta, recordingMeta, prefix) of the recording whose tracks file is given."""
    tracks_path = Path(tracks_path)
    prefix = tracks_path.name.split("_")[0]
    data = tracks_path.parent
    return tracks_path, data / f"{prefix}_tracksMeta.csv", data / f"{prefix}_recordingMeta.csv", prefix


@dataclass
class Recording:
    """A recording read and validated, ready to be windowed."""

    prefix: str
    recording_id: int
    frame_rate: float
    num_frames: int  # renumbered frames 0 .. num_frames - 1 (the last frame of any track, plus one)
    tracks: object
    agent_type_per_track: np.ndarray  # in the order of track_bounds(tracks)
    lanelet_map: LaneletMap | None
    meta: object
    dataset: str = "ind"
    agent_size_per_track: np.ndarray | None = None  # (N, 2) length, width (0 where unknown)
    ego_eligible_per_track: np.ndarray | None = None  # (N,) bool; default: vehicles and buses
    track_names: list[str] | None = None  # default: the integer track ids
    first_frame: int = 0  # the file's number of the recording's earliest frame (renumbered by from_first_frame)


def implausible_span(times_s: np.ndarray) -> tuple[int, float] | None:
    """When a recording's row times (seconds) span more than :data:`MAX_RECORDING_S`: the row whose time lies
    farthest from the rows' median (the corrupt one, where all but a few rows agree) and the span; else None."""
    lo, hi = int(np.argmin(times_s)), int(np.argmax(times_s))
    span = float(times_s[hi] - times_s[lo])
    if span <= MAX_RECORDING_S:
        return None
    median = float(np.median(times_s))
    return (hi if times_s[hi] - median >= median - times_s[lo] else lo), span


def span_problem(row: int, track: str, column: str, value, span_s: float) -> str:
    """The message of a DataError for the row that :func:`implausible_span` found (``track`` as it is to be shown)."""
    return (
        f"row {row + 1} (line {row + 2}): track {track} at {column} {value}: the recording would span "
        f"{span_s / 3600:.4g} h, more than the {MAX_RECORDING_S / 3600:g} h a recording can last; the value is "
        f"corrupt (correct or delete the row)"
    )


def from_first_frame(tracks: Tracks, first_frame: int = 0) -> tuple[Tracks, int]:
    """``tracks`` renumbered so that the earliest frame is ``first_frame``, and that frame's number in the file.

    Time blocks, the 10 Hz grid and scenario names count from a recording's start. Counted from the file's numbers
    instead, a recording whose frames start at 100000 was cut into other blocks and windows than the same recording
    numbered from 0, and looped over every empty window before its first frame. ``first_frame`` is where the format
    starts (highD at 1), so that a file numbered as its notes say is read as it always was.
    """
    first = int(tracks.frame.min())
    return dataclasses.replace(tracks, frame=tracks.frame - first + first_frame), first


def check_map_reaches_tracks(
    map_path: Path, lanelet_map: LaneletMap, tracks_name: str, x: np.ndarray, y: np.ndarray, radius_m: float,
    causes: str,
) -> None:
    """A DataError naming the map and the gap when it lies farther than ``radius_m`` from every track position.

    No scene could see a line of such a map (another site's, a wrong origin, nodes all at one point): the run went
    on with map-less scenes without a word.

    Parameters
    ----------
    map_path : the map file, which the error names.
    lanelet_map : the map as read, in the tracks' frame.
    tracks_name : the file (or files) the positions come from, for the message.
    x, y : the track positions, in the map's frame.
    radius_m : the scenes' map radius.
    causes : what is likely wrong, ending the message.
    """
    if len(x) == 0:
        return  # no positions to place it against (a recording without tracks is refused elsewhere)
    gap = distance_to_map(lanelet_map, x, y)
    if gap > radius_m:
        raise DataError(map_path, f"lies {gap:.0f} m from every position in {tracks_name}: {causes}")


def load_recording(tracks_path: str | Path, settings: IndSettings) -> Recording:
    fmt = levelx_format(settings.dataset)
    tracks_path, meta_path, rec_path, prefix = recording_paths(tracks_path)
    check_recording_files((tracks_path, meta_path, rec_path))
    rec = read_recording_meta(rec_path, fmt)
    tmeta = read_tracks_meta(meta_path, fmt)
    tracks = read_tracks(tracks_path, fmt)
    rows = check_against_meta(tracks_path, tracks, meta_path, tmeta)
    check_track_count(rec_path, rec, meta_path, tmeta, fmt)
    # Before the span: a wrong frameRate would make it name a row as corrupt.
    check_frame_rate(rec_path, rec, tracks_path, tracks)
    check_velocity_signs(tracks_path, tracks, rec.frame_rate, fmt)
    found = implausible_span(tracks.frame / rec.frame_rate)
    if found is not None:
        i, span = found
        row = tracks.file_row(i)
        raise DataError(tracks_path, span_problem(row, str(tracks.track_id[i]), "frame", tracks.frame[i], span))
    tracks, first_frame = from_first_frame(tracks, fmt.first_frame)
    lanelet_map = None
    if fmt.lane_markings:
        # highD's map is in its recordingMeta; the road spans the tracks' x range (LEVELX_FORMAT.md).
        lanelet_map = lane_marking_map(
            rec.upper_lane_markings, rec.lower_lane_markings, float(tracks.x.min()), float(tracks.x.max())
        )
    elif settings.use_map:
        folders = {int(k): tuple(v) for k, v in settings.location_folders}
        dirs = [settings.maps_dir] if isinstance(settings.maps_dir, str) else list(settings.maps_dir)
        osm = find_map_file([Path(d) for d in dirs], rec.location_id, folders, settings.map_file_pattern)
        problem = utm_origin_problem(rec.x_utm_origin, rec.y_utm_origin, fmt.utm_zone)
        if problem:
            raise DataError(
                rec_path, f"row 1 (line 2): xUtmOrigin, yUtmOrigin ({rec.x_utm_origin}, {rec.y_utm_origin}) is no "
                f"position in UTM zone {fmt.utm_zone}N ({problem}), so the map cannot be placed"
            )
        lanelet_map = load_lanelet_map(osm, rec.x_utm_origin, rec.y_utm_origin, settings.map_backend, fmt.utm_zone)
        check_map_reaches_tracks(
            osm, lanelet_map, tracks_path.name, tracks.x, tracks.y, settings.map_radius_m,
            f"it is not the map of locationId {rec.location_id}, or xUtmOrigin/yUtmOrigin in {rec_path.name} are wrong",
        )
    return Recording(
        prefix=prefix,
        recording_id=rec.recording_id,
        frame_rate=rec.frame_rate,
        num_frames=int(tracks.frame.max()) + 1,
        tracks=tracks,
        first_frame=first_frame,
        agent_type_per_track=tmeta.agent_type[rows],
        lanelet_map=lanelet_map,
        meta=rec,
        dataset=fmt.name,
        agent_size_per_track=np.stack([tmeta.length[rows], tmeta.width[rows]], axis=-1),
        ego_eligible_per_track=np.isin(tmeta.class_name[rows], fmt.ego_classes),
    )


def frame_runs_for(recording: Recording, split: str, settings: IndSettings) -> list[tuple[int, int]]:
    if settings.split_mode == "recordings":
        return [(0, recording.num_frames)]
    labels = block_splits(recording.recording_id, settings.num_time_blocks, settings.split_fractions, settings.split_seed)
    return split_frame_runs(recording.num_frames, labels, split)


def scenario_name(prefix: str, present_step: int, suffix: str = "", dataset: str = "ind") -> str:
    """``<dataset>-<recording>-<present step on the 10 Hz grid, i.e. the present time in 0.1 s>[-<ego track id>]``."""
    return f"{dataset}-{prefix}-{present_step:06d}{suffix}"


def parse_scenario_name(name: str) -> tuple[str, int, str | None]:
    """Inverse of :func:`scenario_name`: (recording prefix, present step, ego track id or None)."""
    parts = name.split("-")
    return parts[1], int(parts[2]), parts[3] if len(parts) > 3 else None


def window_scenes(recording: Recording, split: str, settings: IndSettings) -> list[SceneArrays]:
    """The scenes of one split of a recording."""
    w = settings.windows
    polylines = recording.lanelet_map.polylines if recording.lanelet_map is not None else []
    polyline_types = recording.lanelet_map.types if recording.lanelet_map is not None else []
    drivable = recording.lanelet_map.drivable if recording.lanelet_map is not None else []
    types_all = recording.agent_type_per_track
    dynamic = np.array([int(t) in {int(d) for d in DYNAMIC_AGENT_TYPES} for t in types_all])
    is_ego_type = (
        np.isin(types_all, EGO_TYPES) if recording.ego_eligible_per_track is None else recording.ego_eligible_per_track
    )
    sizes_all = recording.agent_size_per_track
    names_all = recording.track_names
    scenes: list[SceneArrays] = []
    center = None
    if settings.center_source == "map" and recording.lanelet_map is not None and recording.lanelet_map.polylines:
        center = recording.lanelet_map.center()
    elif recording.tracks.num_rows:
        center = np.array([recording.tracks.x.mean(), recording.tracks.y.mean()])
    history = settings.num_history_steps
    future = settings.num_future_steps
    present = w.present_offset
    for frame_a, frame_b in frame_runs_for(recording, split, settings):
        starts = window_starts(frame_a, frame_b, recording.frame_rate, w)
        if len(starts) == 0:
            continue
        # Resample only inside this run: no frame of another split's block is ever read.
        ids, _, k_first, k_last, offsets, states = resample_tracks(
            recording.tracks, recording.frame_rate, frame_lo=frame_a, frame_hi=frame_b - 1
        )
        for k0 in starts:
            k_end = k0 + w.window_steps - 1
            k_present = k0 + present
            hist_lo = k_present - history + 1
            # Agents observed at least once in the observation window.
            rows = np.flatnonzero((k_first <= k_present) & (k_last >= hist_lo) & (k_last >= k_first))
            if len(rows) == 0:
                continue
            full = (k_first[rows] <= k0) & (k_last[rows] >= k_end)
            candidates = np.flatnonzero(full & is_ego_type[rows])
            if len(candidates) == 0:
                continue
            win = np.zeros((len(rows), w.window_steps, 5))
            valid = np.zeros((len(rows), w.window_steps), dtype=bool)
            for j, r in enumerate(rows):
                a, b = max(k_first[r], k0), min(k_last[r], k_end)
                win[j, a - k0 : b - k0 + 1] = states[offsets[r] + a - k_first[r] : offsets[r] + b - k_first[r] + 1]
                valid[j, a - k0 : b - k0 + 1] = True
            scored = dynamic[rows] & valid[:, present : present + future + 1].all(axis=1)
            if settings.ego_selection == "nearest_center":
                ref = center if center is not None else np.zeros(2)
                dist = np.linalg.norm(win[candidates, present, :2] - ref, axis=1)
                egos = [int(candidates[int(np.argmin(dist))])]
            else:
                egos = [int(c) for c in candidates]
            track_ids = (
                [str(int(t)) for t in ids[rows]] if names_all is None else [names_all[int(r)] for r in rows]
            )
            for ego in egos:
                suffix = "" if settings.ego_selection == "nearest_center" else f"-{track_ids[ego]}"
                scenes.append(
                    make_scene(
                        scenario_id=scenario_name(recording.prefix, int(k_present), suffix, recording.dataset),
                        track_ids=track_ids,
                        states=win,
                        valid=valid,
                        agent_type=types_all[rows],
                        scored_mask=scored,
                        ego_index=ego,
                        present_index=present,
                        num_history_steps=history,
                        num_future_steps=future,
                        polylines=polylines,
                        polyline_types=polyline_types,
                        map_radius_m=settings.map_radius_m,
                        max_polyline_points=settings.max_polyline_points,
                        agent_size=None if sizes_all is None else sizes_all[rows],
                        drivable_polygons=drivable,
                    )
                )
    return scenes


def extract_recording(source: Source, settings: IndSettings) -> list[SceneArrays]:
    """The extractor: a :class:`Source` (one recording's tracks file and a split) to its scenes."""
    recording = load_recording(source.path, settings)
    try:
        return window_scenes(recording, source.split, settings)
    except ValueError as error:
        if isinstance(error, DataError):
            raise
        raise DataError(source.path, str(error)) from None
