"""INTERACTION to scenes, in its two layouts.

- ``recordings`` (layout A): each ``vehicle_tracks_NNN.csv`` (with its pedestrian file) is a recording at the
  file's own rate (10 Hz), cut by inD's segmenter (:func:`datamodules.ind_extractor.window_scenes`): 11 s windows,
  4 s observed, split-safe time blocks, the same ego rule (the car observed over the whole window nearest to the
  map's centre).
- ``cases`` (layout B): each case of a ``<SCENARIO>_{train,val,obs}.csv`` is one scene. Its first
  ``num_observed_frames`` (10, 1 s) frames are observed and the present is the last of them; the model's longer
  history is masked before them. The rest (30 frames, 3 s) is the future; a test file (``_obs.csv``) holds the
  observed frames alone. Ego: the case's ``interesting_agent`` where the file has it and ``track_to_predict`` (test
  files must); otherwise the car observed at the present and over the whole horizon that is nearest to the mean
  position of the case's agents at the present. Scored: ``track_to_predict`` where the file has both (in train and
  val, those with their whole future), otherwise every pedestrian or car observed at the present and over the whole
  horizon.

Maps: ``maps/<SCENARIO>.osm`` in UTM zone 31 about (lat 0, lon 0) (INTERACTION_FORMAT.md), i.e. already in the tracks'
frame, with the lanelet outlines as the drivable area.
"""

from __future__ import annotations

import logging
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datamodules.cache import Source
from datamodules.errors import DataError
from datamodules.ind_extractor import (
    IndSettings,
    Recording,
    check_map_reaches_tracks,
    from_first_frame,
    implausible_span,
    span_problem,
    window_scenes,
)
from datamodules.ind_map import INTERACTION_UTM_ZONE, LaneletMap, interaction_origin, load_lanelet_map
from datamodules.ind_reader import Tracks
from datamodules.interaction_reader import (
    CONDITIONAL_TEST_FOLDER,
    PEDESTRIAN_ID_BASE,
    InteractionTracks,
    find_interaction_map,
    merge_tracks,
    pedestrian_file,
    read_interaction_csv,
)
from datamodules.scene import SceneArrays, make_scene
from datamodules.vocabulary import DYNAMIC_AGENT_TYPES

log = logging.getLogger(__name__)

LAYOUTS = ("recordings", "cases")
#: Bump when this module changes what it extracts (it keys the cache). 2: recordings' steps count from their start.
#: 3: a train or val file with the test columns keeps its future.
EXTRACTOR_VERSION = 3


@dataclass(frozen=True)
class InteractionSettings:
    """What the extractor needs: the layout, the map, and (layout A) inD's segmenter settings."""

    layout: str
    maps_dir: str
    segmenter: IndSettings
    num_observed_frames: int = 10
    use_map: bool = True
    map_backend: str = "auto"

    def validate(self) -> None:
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {self.layout!r}")
        if self.layout == "recordings":
            self.segmenter.validate()
        elif self.num_observed_frames < 1:
            raise ValueError(f"num_observed_frames must be positive, got {self.num_observed_frames}")


def load_map(
    settings: InteractionSettings, scenario: str, tracks_name: str, tracks: InteractionTracks
) -> LaneletMap | None:
    """The scenario's map in the tracks' frame (None without ``use_map``); a DataError where it lies beyond the map
    radius from every position of ``tracks`` (levelX's check): a map of another scenario, or one whose nodes are not
    WGS84 about (lat 0, lon 0), e.g. all at one point or at lat/lon 0 with the positions in ``local_x``/``local_y``
    tags, read without a word and gave scenes without a map line."""
    if not settings.use_map:
        return None
    path = find_interaction_map(Path(settings.maps_dir), scenario)
    x0, y0 = interaction_origin()
    lanelet_map = load_lanelet_map(path, x0, y0, settings.map_backend, INTERACTION_UTM_ZONE)
    check_map_reaches_tracks(
        path, lanelet_map, tracks_name, tracks.x, tracks.y, settings.segmenter.map_radius_m,
        f"it is not the map of scenario {scenario}, or its nodes' lat/lon are not UTM zone {INTERACTION_UTM_ZONE}N "
        f"positions about (lat 0, lon 0) as INTERACTION's are",
    )
    return lanelet_map


def recording_from_tracks(name: str, tracks: InteractionTracks, lanelet_map: LaneletMap | None) -> Recording:
    """Layout A: one recording's tracks as the segmenter's :class:`Recording` (frames are the file's steps)."""
    # The segmenter's frames count from the recording's start: timestamp_ms is only said to be 100 x frame_id in the
    # official test file (INTERACTION_FORMAT.md: unverified for real files), and steps below 0 or far above it would
    # drop rows from the time blocks or make them astronomically long.
    levelx, first_step = from_first_frame(Tracks(
        track_id=tracks.track, frame=tracks.step, x=tracks.x, y=tracks.y, heading_deg=np.rad2deg(tracks.heading),
        vx=tracks.vx, vy=tracks.vy,
    ))  # fmt: skip
    starts = np.flatnonzero(np.r_[True, tracks.track[1:] != tracks.track[:-1]])
    return Recording(
        prefix=name,
        recording_id=zlib.crc32(name.encode()) & 0x7FFFFFFF,
        frame_rate=tracks.frame_rate,
        num_frames=int(levelx.frame.max()) + 1,
        tracks=levelx,
        first_frame=first_step,
        agent_type_per_track=tracks.agent_type[starts],
        lanelet_map=lanelet_map,
        meta=None,
        dataset="interaction",
        # The official reader takes a track's size from its first row.
        agent_size_per_track=np.stack([tracks.length[starts], tracks.width[starts]], axis=-1),
        ego_eligible_per_track=tracks.is_car[starts],
        track_names=[str(n) for n in tracks.name[starts]],
    )


def check_span(paths: list[Path], parts: list[InteractionTracks]) -> None:
    """A DataError naming the file, track and row of a timestamp that would stretch the recording (its files
    together) past :data:`~datamodules.ind_extractor.MAX_RECORDING_S` (a row at 1e12 ms, say)."""
    found = implausible_span(np.concatenate([p.step * (p.step_ms / 1000.0) for p in parts]))
    if found is None:
        return
    i, span = found
    for path, part in zip(paths, parts):
        if i < part.num_rows:
            break
        i -= part.num_rows
    # The reader keeps the file's row order: row i of a part is data row i of its file.
    raise DataError(path, span_problem(i, repr(str(part.name[i])), "timestamp_ms", part.step[i] * part.step_ms, span))


def extract_recording(source: Source, settings: InteractionSettings) -> list[SceneArrays]:
    """Layout A: ``source.path`` is a ``vehicle_tracks_NNN.csv``; its pedestrian file is read beside it."""
    vehicle = Path(source.path)
    number = vehicle.stem.rsplit("_", 1)[-1]
    pedestrian = pedestrian_file(vehicle)
    if not vehicle.exists() and pedestrian.exists():
        raise DataError(vehicle, f"missing (recording {number} has {pedestrian.name} but not this file)")
    parts = [read_interaction_csv(vehicle, "vehicle")]
    if pedestrian.exists():
        parts.append(read_interaction_csv(pedestrian, "pedestrian", id_base=PEDESTRIAN_ID_BASE))
    paths = [vehicle, pedestrian][: len(parts)]
    check_span(paths, parts)
    try:
        tracks = merge_tracks(parts)
    except ValueError as error:
        raise DataError(pedestrian, str(error)) from None
    names = " and ".join(p.name for p in paths)
    lanelet_map = load_map(settings, vehicle.parent.name, names, tracks)
    recording = recording_from_tracks(f"{vehicle.parent.name}_{number}", tracks, lanelet_map)
    try:
        return window_scenes(recording, source.split, settings.segmenter)
    except ValueError as error:
        if isinstance(error, DataError):
            raise
        raise DataError(source.path, str(error)) from None


def case_scenes(
    path: Path, scenario: str, tracks: InteractionTracks, lanelet_map, settings: InteractionSettings, has_future: bool
):
    """Layout B: every case of one file as a scene (see the module docstring for the ego and scoring rules);
    ``has_future``: the file's cases hold their future (train and val), not their observed frames alone (test)."""
    seg = settings.segmenter
    history, future = seg.num_history_steps, seg.num_future_steps
    observed = settings.num_observed_frames
    polylines = lanelet_map.polylines if lanelet_map is not None else []
    polyline_types = lanelet_map.types if lanelet_map is not None else []
    drivable = lanelet_map.drivable if lanelet_map is not None else []
    dynamic = np.isin(tracks.agent_type, [int(t) for t in DYNAMIC_AGENT_TYPES])
    # The file's marks where it has both columns (test files must); whether a file has its cases' future is told by
    # its split alone: a train file with the test columns was read as a test file, its future masked without a word.
    marks = tracks.to_predict is not None and tracks.interesting is not None
    case_starts = np.flatnonzero(np.r_[True, tracks.case[1:] != tracks.case[:-1]])
    case_ends = np.r_[case_starts[1:], tracks.num_rows]
    seen: set[int] = set()
    scenes = []
    too_short = 0
    for lo, hi in zip(case_starts, case_ends):
        case_id = int(tracks.case[lo])
        if case_id in seen:
            raise DataError(path, f"row {lo + 1} (line {lo + 2}): case {case_id} comes back after another case")
        seen.add(case_id)
        rows = np.arange(lo, hi)
        first_step = int(tracks.step[rows].min())
        t_starts = rows[np.r_[True, tracks.track[rows][1:] != tracks.track[rows][:-1]]]
        t_index = np.searchsorted(t_starts, rows, side="right") - 1
        num_steps = observed + future
        k = tracks.step[rows] - first_step
        if has_future and int(k.max()) + 1 < num_steps:
            too_short += 1  # no agent can have the whole horizon: the case yields no scene
            continue
        if not has_future:
            check_observed_span(path, case_id, lo, k, observed)
        inside = k < num_steps
        states = np.zeros((len(t_starts), num_steps, 5))
        valid = np.zeros((len(t_starts), num_steps), bool)
        r, kk, ti = rows[inside], k[inside], t_index[inside]
        states[ti, kk] = np.stack([tracks.x[r], tracks.y[r], tracks.heading[r], tracks.vx[r], tracks.vy[r]], -1)
        valid[ti, kk] = True
        keep = valid[:, :observed].any(axis=1)
        at_present = valid[:, observed - 1]
        full_future = at_present & valid[:, observed:].all(axis=1)
        if not marks:
            scored = dynamic[t_starts] & full_future
            ego_ok = tracks.is_car[t_starts] & full_future
            candidates = np.flatnonzero(ego_ok & keep)
            if len(candidates) == 0:
                continue
            centre = states[at_present, observed - 1, :2].mean(axis=0)
            ego = int(candidates[np.argmin(np.linalg.norm(states[candidates, observed - 1, :2] - centre, axis=1))])
        else:
            scored = np.logical_or.reduceat(tracks.to_predict[lo:hi], t_starts - lo)
            if has_future:
                scored &= full_future  # a target without its whole future cannot be scored
            marked = np.flatnonzero(np.logical_or.reduceat(tracks.interesting[lo:hi], t_starts - lo))
            if len(marked) != 1:
                raise DataError(path, f"row {lo + 1} (line {lo + 2}): case {case_id} marks {len(marked)} "
                                      f"interesting_agent tracks; exactly one is the ego")  # fmt: skip
            ego = int(marked[0])
            if not at_present[ego]:
                raise DataError(path, f"row {lo + 1} (line {lo + 2}): case {case_id}'s interesting_agent is not "
                                      f"observed at its last observed frame")  # fmt: skip
        kept = np.flatnonzero(keep)
        ego_row = int(np.searchsorted(kept, ego))
        scenes.append(
            make_scene(
                scenario_id=f"interaction-{scenario}-case{case_id:06d}",
                track_ids=[str(tracks.name[t]) for t in t_starts[kept]],
                states=states[kept],
                valid=valid[kept],
                agent_type=tracks.agent_type[t_starts[kept]],
                scored_mask=scored[kept],
                ego_index=ego_row,
                present_index=observed - 1,
                num_history_steps=history,
                num_future_steps=future,
                polylines=polylines,
                polyline_types=polyline_types,
                map_radius_m=seg.map_radius_m,
                max_polyline_points=seg.max_polyline_points,
                has_future=has_future,
                agent_size=np.stack([tracks.length[t_starts[kept]], tracks.width[t_starts[kept]]], -1),
                drivable_polygons=drivable,
            )
        )
    if too_short:
        what = (f"{too_short} of {len(case_starts)} cases span fewer than num_observed_frames + the horizon "
                f"({observed} + {future} frames), so none of their agents can be scored")  # fmt: skip
        if too_short == len(case_starts):
            # Not one scene: a horizon longer than the release's cases (40 frames: 10 observed, 30 to predict).
            raise DataError(path, f"{what}; INTERACTION's cases hold 40 frames, a 3 s horizon after 1 s observed")
        log.warning("%s: %s; they are left out", path, what)
    return scenes


def check_observed_span(path: Path, case_id: int, first_row: int, k: np.ndarray, observed: int) -> None:
    """A DataError where a test case (``k``: its rows' steps from the case's first, ``first_row`` its first row) does
    not span ``observed`` frames (``num_observed_frames``).

    A test file holds the observed frames alone (10, INTERACTION_FORMAT.md). Frames past them (a conditional test
    file's given rows, or ``num_observed_frames`` below the file's) were put in the scene's future, which a test
    scene masks: observed data was thrown away and the prediction began before the file's last frame. Fewer frames
    (``num_observed_frames`` above the file's) said that the interesting agent was not observed at the present."""
    span = int(k.max()) + 1
    if span == observed:
        return
    fix = (f"INTERACTION's test cases hold their 10 observed frames alone: set num_observed_frames to the file's "
           f"(conditional test cases, of {CONDITIONAL_TEST_FOLDER}/, are not read)")  # fmt: skip
    if span > observed:
        row = first_row + int(np.argmax(k >= observed))
        raise DataError(
            path, f"row {row + 1} (line {row + 2}): case {case_id} has a frame {int(k[row - first_row])} frames after "
            f"its first, past num_observed_frames ({observed}); {fix}"
        )
    raise DataError(
        path, f"row {first_row + 1} (line {first_row + 2}): case {case_id} spans {span} frames, fewer than "
        f"num_observed_frames ({observed}), so it has no frame at the present; {fix}"
    )


def extract_cases(source: Source, settings: InteractionSettings) -> list[SceneArrays]:
    """Layout B: ``source.path`` is one case file; its scenario names the map."""
    path = Path(source.path)
    suffix = {"train": "_train", "val": "_val", "test": "_obs"}[source.split]
    scenario = path.stem[: -len(suffix)] if path.stem.endswith(suffix) else path.stem
    tracks = read_interaction_csv(path, "test" if source.split == "test" else "case")
    if tracks.step_ms != 100:
        raise DataError(path, f"cases must be at 10 Hz (100 ms, INTERACTION_FORMAT.md); this file steps {tracks.step_ms} ms")
    lanelet_map = load_map(settings, scenario, path.name, tracks)
    try:
        return case_scenes(path, scenario, tracks, lanelet_map, settings, has_future=source.split != "test")
    except ValueError as error:
        if isinstance(error, DataError):
            raise
        raise DataError(path, str(error)) from None


def extract(source: Source, settings: InteractionSettings) -> list[SceneArrays]:
    """The extractor the cache runs, for either layout."""
    if settings.layout == "recordings":
        return extract_recording(source, settings)
    return extract_cases(source, settings)
