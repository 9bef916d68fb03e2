"""One scenario as numpy arrays, before padding: what every extractor produces and every cache stores.

This module imports numpy only, so the torch-free serving process featurizes requests with the very code that the
datasets use (:func:`make_scene`, :func:`pad_scenes`).
"""

from __future__ import annotations

import dataclasses
import os
import re
import socket
import stat
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datamodules.errors import DataError
from datamodules.vocabulary import default_agent_sizes

#: Columns of ``agent_history`` and ``agent_future``.
STATE_FEATURES = ("x", "y", "heading", "vx", "vy")
TIMESTEP_S = 0.1

#: The rules by which a DataModule decides which map polylines a scene keeps (``SceneDataModule.map_rule``); the
#: export records the rule in its manifest, and the server applies the same one.
MAP_RULE_EUCLIDEAN = "euclidean_any_point"
MAP_RULE_AV2_NEARBY = "av2_nearby_linf"
MAP_RULES = {
    MAP_RULE_EUCLIDEAN: "a polyline is kept whole when one of its points lies within map_radius_m of the ego at the "
    "present (Euclidean norm); datamodules.scene.make_scene",
    MAP_RULE_AV2_NEARBY: "a lane (crossing) is kept whole when one of its two boundaries (edges), resampled at 50 "
    "points by arc length, has a point within map_radius_m of the ego at the present by the L-infinity norm: av2's "
    "get_nearby_lane_segments; datamodules.av2_extractor.nearby_map_polylines",
}
#: The frame conventions of the encoder's inputs and of every forecast (recorded in the export's manifest).
FRAME_CONVENTIONS = {
    "scene_origin": "the ego's position at the present step",
    "scene_x_axis": "the ego's heading at the present step",
    "state_features": list(STATE_FEATURES),
    "units": {"position": "m", "heading": "rad", "velocity": "m/s"},
    "timestep_s": TIMESTEP_S,
    "history_order": "oldest first; the last row is the present",
    "forecast": "10 Hz steps after the present, returned in the caller's (dataset) frame",
}


@dataclass
class SceneArrays:
    """One scenario in its scene frame (the ego at the present step is the origin, its heading the x axis).

    ``A`` agents, ``T`` observed steps (oldest first, the last is the present), ``H`` future steps at 10 Hz,
    ``P`` map polylines of at most ``L`` points. Padded and masked to common sizes by :func:`pad_scenes`.

    Attributes
    ----------
    scenario_id : str
    track_ids : (A,) str
    agent_history : (A, T, 5) float32 -- x, y, heading, vx, vy in the scene frame.
    agent_history_mask : (A, T) bool -- the step was observed.
    agent_future : (A, H, 5) float32 -- as ``agent_history``, for the steps after the present.
    agent_future_mask : (A, H) bool -- the future step has ground truth.
    agent_type : (A,) int64 -- :class:`datamodules.vocabulary.AgentType`.
    scored_mask : (A,) bool -- the agent counts in the metrics.
    ego_index : int -- the ego's row.
    map_points : (P, L, 2) float32 -- polyline points in the scene frame.
    map_point_mask : (P, L) bool
    map_type : (P,) int64 -- :class:`datamodules.vocabulary.PolylineType`.
    origin : (2,) float64 -- the scene origin in the dataset frame.
    rotation : float -- the scene's x axis in the dataset frame, radians.
    has_future : bool -- False for splits without ground truth (AV2 test).
    agent_size : (A, 2) float32 -- box length and width in metres: the dataset's where it records them, else the
        class defaults of :data:`datamodules.vocabulary.DEFAULT_AGENT_SIZE` (filled in when omitted).
    drivable_points : (Q, M, 2) float32 -- the drivable area as ``Q`` polygons (AV2 drivable areas, lanelet
        outlines, highD carriageways) in the scene frame, each a ring of up to ``M`` points; (0, 1, 2) when the
        dataset has no map.
    drivable_point_mask : (Q, M) bool
    """

    scenario_id: str
    track_ids: np.ndarray
    agent_history: np.ndarray
    agent_history_mask: np.ndarray
    agent_future: np.ndarray
    agent_future_mask: np.ndarray
    agent_type: np.ndarray
    scored_mask: np.ndarray
    ego_index: int
    map_points: np.ndarray
    map_point_mask: np.ndarray
    map_type: np.ndarray
    origin: np.ndarray
    rotation: float
    has_future: bool = True
    agent_size: np.ndarray | None = None
    drivable_points: np.ndarray | None = None
    drivable_point_mask: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.agent_size is None:
            self.agent_size = default_agent_sizes(self.agent_type)
        if self.drivable_points is None:
            self.drivable_points = np.zeros((0, 1, 2), np.float32)
            self.drivable_point_mask = np.zeros((0, 1), bool)

    @property
    def num_agents(self) -> int:
        return int(self.agent_history.shape[0])

    @property
    def num_polylines(self) -> int:
        return int(self.map_points.shape[0])

    def save(self, path: str | Path) -> None:
        """Write an ``.npz`` atomically: a temporary file in the same folder, then a rename.

        Not fsynced: a scene file is the cache's, one per scene on preprocessing's hot path (the fsyncs would add
        about 2 ms to each), and rebuildable; the cache extracts again a scene file a power loss left empty or
        missing (:class:`datamodules.cache.SceneCache`).
        """
        fields = {f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)}
        write_atomic(path, lambda handle: np.savez(handle, **fields), durable=False)

    @classmethod
    def load(cls, path: str | Path) -> "SceneArrays":
        """Read an ``.npz`` written by :meth:`save` (no pickle is ever loaded).

        Raises
        ------
        DataError
            The file is missing, truncated or not such an ``.npz``.
        """
        try:
            with np.load(path, allow_pickle=False) as data:
                values = {f.name: data[f.name] for f in dataclasses.fields(cls) if f.name in data.files}
        except (OSError, EOFError, ValueError, zipfile.BadZipFile) as error:
            raise DataError(path, f"unreadable scene file ({type(error).__name__}: {error}); delete it and its cache "
                                  f"marker under _done/ to extract it again") from None  # fmt: skip
        if "scenario_id" not in values:
            raise DataError(path, "not a scene file (no scenario_id)")
        # An .npz with a scenario_id but not this version's fields (another tool's, an older cache's) used to fail
        # with a KeyError or a TypeError from the constructor.
        missing = [f.name for f in dataclasses.fields(cls) if f.name not in values and f.default is dataclasses.MISSING]
        redo = "delete it and its cache marker under _done/ to extract it again"
        if missing:
            raise DataError(path, f"not a scene file of this version: it lacks {missing}; {redo}")
        try:
            values["scenario_id"] = str(values["scenario_id"].item())
            values["ego_index"] = int(values["ego_index"].item())
            values["rotation"] = float(values["rotation"].item())
            if "has_future" in values:
                values["has_future"] = bool(values["has_future"].item())
        except (TypeError, ValueError) as error:
            raise DataError(path, f"not a scene file: a scalar field holds an array ({error}); {redo}") from None
        return cls(**values)


def write_atomic(path: Path, write, durable: bool = True) -> None:
    """Write a file so that a reader finds the old one or the whole new one, even after a crash or a power loss:
    ``write(handle)`` fills a temporary file in the same folder, which is flushed to disk (fsync), renamed over
    ``path``, and then the folder is flushed too, so the rename itself survives (:func:`fsync_directory`).

    Every atomic writer of the project goes through here (scenes, cache markers, metrics, submissions, generated
    data, the export's manifest). The two fsyncs cost about 2 ms a file on a local SSD; ``durable=False`` skips them
    for a file that can be rebuilt and whose reader treats an empty one as unwritten (the cache's scene files): it is
    still atomic against a crash of the process, not against a power loss.

    The temporary file is named for its writer (``.NAME.HOST-PID.RANDOM.tmp``) and locked (``flock``) until it is
    renamed, so that one a killed writer left behind can be told from one being written
    (:func:`remove_stale_temp_files`).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.{_writer_tag()}.", suffix=".tmp")
    _give_plain_mode(fd, path)
    lock = _hold_writer_lock(fd)
    try:
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            if durable:
                handle.flush()
                # Without it the rename can reach the disk before the data: after a power loss, an empty file at path.
                os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    finally:
        if lock is not None:
            os.close(lock)
    if durable:
        fsync_directory(path.parent)


def _give_plain_mode(fd: int, path: Path) -> None:
    """Give the temporary file ``fd`` the mode a plain write of ``path`` would leave: the mode of the file it
    replaces, or 0666 less the umask for a new one. mkstemp's 0600, renamed into place, would keep every checkpoint,
    submission and generated file from the group and other users (the host's user, of what a container wrote)."""
    if not hasattr(os, "fchmod"):  # Windows: no POSIX modes to give
        return
    try:
        mode = stat.S_IMODE(os.stat(path).st_mode)
    except FileNotFoundError:
        mode = 0o666 & ~_umask()
    os.fchmod(fd, mode)


def _umask() -> int:
    """This process's umask, read without changing it (Linux's /proc), else by setting it back at once."""
    try:
        with open("/proc/self/status") as status:
            return next(int(line.split()[1], 8) for line in status if line.startswith("Umask:"))
    except (OSError, StopIteration, ValueError):
        mask = os.umask(0o022)
        os.umask(mask)
        return mask


#: The name :func:`write_atomic` gives a temporary file: ``.NAME.HOST-PID.RANDOM.tmp`` (mkstemp's RANDOM has no dot).
_TEMP_FILE_NAME = re.compile(r"^\..+\.(?P<host>[^.]*)-(?P<pid>[0-9]+)\.[^.]+\.tmp$")


def _writer_tag() -> str:
    """``HOST-PID`` of this process, as a temporary file's name holds it (no dot, so the name can be parsed back)."""
    return f"{socket.gethostname().replace('.', '_')[:32]}-{os.getpid()}"


def _hold_writer_lock(fd: int) -> int | None:
    """An exclusive ``flock`` on the file of ``fd``, held by a duplicate descriptor (returned; closing it releases
    the lock) so that it lasts past the file's closing until its rename; None where there is no ``flock``.

    It marks the file as being written to a cleaner that cannot see the writer's process (another PID namespace on
    the same host); the kernel releases it when the writer dies, even by SIGKILL.
    """
    try:
        import fcntl
    except ImportError:
        return None
    lock = os.dup(fd)
    try:
        fcntl.flock(lock, fcntl.LOCK_EX)
    except OSError:  # a filesystem without locks (ENOLCK on an NFS mount without lockd): the pid still tells
        os.close(lock)
        return None
    return lock


def remove_stale_temp_files(folder: str | Path) -> list[Path]:
    """Remove the temporary files of :func:`write_atomic` in ``folder`` whose writer is dead (a SIGKILL or a power
    loss mid-write leaves one, which nothing would ever rename or remove), and return them.

    A file is removed only when its name says this host wrote it, that process is gone, and no one holds its writer's
    lock: a live concurrent writer's file (of this process, another, or another PID namespace), one of another host
    (a shared folder) and every file of another name (a real checkpoint) are kept. POSIX only: elsewhere a process
    cannot be probed safely, and nothing is removed.
    """
    folder = Path(folder)
    if os.name != "posix" or not folder.is_dir():
        return []
    host = _writer_tag().rsplit("-", 1)[0]
    removed = []
    for entry in os.scandir(folder):
        match = _TEMP_FILE_NAME.match(entry.name)
        if match is None or match["host"] != host or _process_is_alive(int(match["pid"])):
            continue
        if _remove_unless_locked(Path(entry.path)):
            removed.append(Path(entry.path))
    return removed


def _process_is_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this host (one of another user counts; a reused pid keeps a stale file)."""
    if pid == os.getpid():
        return True  # another thread of this process may be writing
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # PermissionError: it exists, as another user's
        return True
    return True


def _remove_unless_locked(path: Path) -> bool:
    """Remove ``path`` unless a writer holds its lock (:func:`_hold_writer_lock`); whether it was removed."""
    import fcntl

    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # gone already, or another user's
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:  # BlockingIOError: its writer is alive
        return False
    else:
        path.unlink(missing_ok=True)
        return True
    finally:
        os.close(fd)


def fsync_file(path: str | Path) -> None:
    """Flush a file that another library wrote (``onnx.save``) to disk, before it is renamed into place."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_directory(folder: str | Path) -> None:
    """Flush a folder's entries (renames, new and removed names) to disk; POSIX only (a no-op elsewhere, where a
    folder cannot be opened)."""
    if os.name != "posix":
        return
    fsync_file(folder)


def limit_agents(scene: SceneArrays, max_agents: int) -> SceneArrays:
    """Keep at most ``max_agents`` agents: the ego, then the scored agents, then the nearest to the ego.

    Distances are taken at each agent's last observed step; the order of the kept rows is preserved.
    """
    if scene.num_agents <= max_agents:
        return scene
    last = np.where(scene.agent_history_mask.any(1), scene.agent_history.shape[1] - 1 - np.argmax(scene.agent_history_mask[:, ::-1], 1), 0)
    positions = scene.agent_history[np.arange(scene.num_agents), last, :2]
    distance = np.linalg.norm(positions, axis=1)  # the ego sits at the scene origin
    priority = np.where(np.arange(scene.num_agents) == scene.ego_index, -2.0, np.where(scene.scored_mask, -1.0, 0.0))
    keep = np.sort(np.lexsort((distance, priority))[:max_agents])
    # Every per-agent field, as the padding knows them, so a field added to the contract is never left uncut.
    per_agent = ["track_ids", *(name for name, axes in PADDED_FIELDS.items() if axes[0] == "agents")]
    rows = {name: getattr(scene, name)[keep] for name in per_agent}
    return dataclasses.replace(scene, ego_index=int(np.flatnonzero(keep == scene.ego_index)[0]), **rows)


def rotation_matrix(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def to_scene_frame(points: np.ndarray, origin: np.ndarray, rotation: float) -> np.ndarray:
    """Dataset-frame points (..., 2) to the scene frame: p_scene = R(-rotation) (p - origin)."""
    return (np.asarray(points, dtype=np.float64) - origin) @ rotation_matrix(rotation)


def to_dataset_frame(points: np.ndarray, origin: np.ndarray, rotation: float) -> np.ndarray:
    """Inverse of :func:`to_scene_frame`: p = R(rotation) p_scene + origin."""
    return np.asarray(points, dtype=np.float64) @ rotation_matrix(rotation).T + origin


def states_to_scene_frame(states: np.ndarray, origin: np.ndarray, rotation: float) -> np.ndarray:
    """(..., 5) x, y, heading, vx, vy from the dataset frame into the scene frame."""
    out = np.empty(states.shape, dtype=np.float64)
    out[..., :2] = to_scene_frame(states[..., :2], origin, rotation)
    out[..., 2] = wrap_angle(states[..., 2] - rotation)
    out[..., 3:5] = states[..., 3:5] @ rotation_matrix(rotation)
    return out


def states_to_dataset_frame(states: np.ndarray, origin: np.ndarray, rotation: float) -> np.ndarray:
    """Inverse of :func:`states_to_scene_frame`."""
    out = np.empty(states.shape, dtype=np.float64)
    out[..., :2] = to_dataset_frame(states[..., :2], origin, rotation)
    out[..., 2] = wrap_angle(states[..., 2] + rotation)
    out[..., 3:5] = states[..., 3:5] @ rotation_matrix(rotation).T
    return out


def split_polyline(points: np.ndarray, max_points: int) -> list[np.ndarray]:
    """Cut a polyline into pieces of at most ``max_points`` points that share their end points."""
    points = np.asarray(points)
    if len(points) <= max_points:
        return [points]
    step = max_points - 1
    return [points[i : i + max_points] for i in range(0, len(points) - 1, step)]


def make_scene(
    *,
    scenario_id: str,
    track_ids: list[str] | np.ndarray,
    states: np.ndarray,
    valid: np.ndarray,
    agent_type: np.ndarray,
    scored_mask: np.ndarray,
    ego_index: int,
    present_index: int,
    num_history_steps: int,
    num_future_steps: int,
    polylines: list[np.ndarray],
    polyline_types: list[int],
    map_radius_m: float = 150.0,
    max_polyline_points: int = 20,
    has_future: bool = True,
    agent_size: np.ndarray | None = None,
    drivable_polygons: list[np.ndarray] | None = None,
) -> SceneArrays:
    """Build a :class:`SceneArrays` from tracks on the 10 Hz grid, all in the dataset frame.

    Parameters
    ----------
    states : (A, S, 5) x, y, heading, vx, vy on the 10 Hz grid of the whole scenario (S steps).
    valid : (A, S) bool, the step was observed.
    present_index : index into S of the present step; the ego must be valid there.
    num_history_steps : steps up to and including the present that form the observation window.
    num_future_steps : steps after the present that form the horizon (missing steps are masked).
    polylines : map polylines (N_i, 2) in the dataset frame; cropped to ``map_radius_m`` around the ego and split
        into pieces of at most ``max_polyline_points`` points.
    agent_size : (A, 2) length, width in metres; rows that are not positive (inD's pedestrians record 0) and a
        missing array take the class defaults.
    drivable_polygons : rings (N_i, 2) in the dataset frame whose union is the drivable area; those whose bounding
        box comes within ``map_radius_m`` of the ego or of a scored agent at the present are kept whole (a polygon
        cannot be cut like a polyline).

    Raises
    ------
    ValueError
        If the ego is not observed at the present step, or positions are not finite where they are valid.
    """
    states = np.asarray(states, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    if not valid[ego_index, present_index]:
        raise ValueError(f"scenario {scenario_id}: the ego is not observed at the present step {present_index}")
    bad = valid & ~np.isfinite(states).all(axis=-1)
    if bad.any():
        agent, step = np.argwhere(bad)[0]
        raise ValueError(
            f"scenario {scenario_id}: non-finite state for track {track_ids[agent]!r} at step {step}"
        )
    origin = states[ego_index, present_index, :2].copy()
    rotation = float(states[ego_index, present_index, 2])

    start = present_index - num_history_steps + 1
    stop = present_index + 1 + num_future_steps
    window = np.zeros((states.shape[0], num_history_steps + num_future_steps, 5))
    window_valid = np.zeros(window.shape[:2], dtype=bool)
    src_lo, src_hi = max(start, 0), min(stop, states.shape[1])
    window[:, src_lo - start : src_hi - start] = states[:, src_lo:src_hi]
    window_valid[:, src_lo - start : src_hi - start] = valid[:, src_lo:src_hi]
    window = np.where(window_valid[..., None], states_to_scene_frame(window, origin, rotation), 0.0)

    map_points, map_point_mask, map_type = crop_and_split_polylines(
        polylines, polyline_types, origin, rotation, map_radius_m, max_polyline_points
    )

    sizes = default_agent_sizes(agent_type)
    if agent_size is not None:
        given = np.asarray(agent_size, dtype=np.float32).reshape(-1, 2)
        sizes = np.where((given > 0).all(axis=1, keepdims=True), given, sizes)
    # The drivable area near the ego and near every scored agent: the off-road rate needs it wherever a scored
    # agent drives, and a site can be wider than the map radius (an agent 200 m away is not off-road for want of map).
    present = num_history_steps - 1
    scored_now = np.asarray(scored_mask, dtype=bool) & window_valid[:, present]
    centres = np.concatenate([np.zeros((1, 2)), window[scored_now, present, :2]])
    drivable_points, drivable_mask = _crop_polygons(drivable_polygons or [], origin, rotation, map_radius_m, centres)

    return SceneArrays(
        scenario_id=str(scenario_id),
        track_ids=np.asarray(track_ids, dtype=str),
        agent_history=window[:, :num_history_steps].astype(np.float32),
        agent_history_mask=window_valid[:, :num_history_steps],
        agent_future=window[:, num_history_steps:].astype(np.float32),
        agent_future_mask=window_valid[:, num_history_steps:] & has_future,
        agent_type=np.asarray(agent_type, dtype=np.int64),
        scored_mask=np.asarray(scored_mask, dtype=bool),
        ego_index=int(ego_index),
        map_points=map_points,
        map_point_mask=map_point_mask,
        map_type=map_type,
        origin=origin,
        rotation=rotation,
        has_future=has_future,
        agent_size=sizes,
        drivable_points=drivable_points,
        drivable_point_mask=drivable_mask,
    )


def _crop_polygons(
    polygons: list[np.ndarray], origin: np.ndarray, rotation: float, radius_m: float, centres: np.ndarray
):
    """Polygons into the scene frame, those whose bounding box meets a disc of ``radius_m`` about one of ``centres``
    (K, 2) (scene frame), padded."""
    kept = []
    for ring in polygons:
        ring = to_scene_frame(np.asarray(ring, dtype=np.float64).reshape(-1, 2), origin, rotation)
        if len(ring) < 3:
            continue
        nearest = np.clip(centres, ring.min(axis=0), ring.max(axis=0))  # each box's point nearest to each centre
        if float(((nearest - centres) ** 2).sum(axis=1).min()) <= radius_m**2:
            kept.append(ring)
    width = max([len(r) for r in kept], default=1)
    points = np.zeros((len(kept), width, 2), np.float32)
    mask = np.zeros((len(kept), width), bool)
    for i, ring in enumerate(kept):
        points[i, : len(ring)] = ring
        mask[i, : len(ring)] = True
    return points, mask


def _no_polylines(max_points: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return np.zeros((0, max_points, 2), np.float32), np.zeros((0, max_points), bool), np.zeros(0, np.int64)


def polyline_pieces(lengths: np.ndarray, max_points: int) -> np.ndarray:
    """How many polylines of at most ``max_points`` points :func:`make_scene` cuts each line of ``lengths`` (> 0)
    points into: a line of n points becomes ceil((n - 1) / (L - 1)) pieces sharing their end points."""
    lengths = np.asarray(lengths, dtype=np.int64)
    return np.where(lengths <= max_points, 1, -(-(lengths - 1) // (max_points - 1)))


def crop_and_split_polylines(
    polylines: list[np.ndarray],
    polyline_types: list[int],
    origin: np.ndarray,
    rotation: float,
    radius_m: float,
    max_points: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Polylines into the scene frame, keeping those with a point within ``radius_m``, cut like
    :func:`split_polyline`; all lines at once, since real maps hold hundreds of them."""
    lines = [np.asarray(line, dtype=np.float64).reshape(-1, 2) for line in polylines]
    lengths = np.array([len(line) for line in lines], dtype=np.int64)
    keep_nonempty = lengths > 0
    if not keep_nonempty.any():
        return _no_polylines(max_points)
    lines = [line for line, ok in zip(lines, keep_nonempty) if ok]
    kinds = np.asarray(polyline_types, dtype=np.int64)[keep_nonempty]
    lengths = lengths[keep_nonempty]
    points = to_scene_frame(np.concatenate(lines), origin, rotation)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    nearest_sq = np.minimum.reduceat(np.einsum("ij,ij->i", points, points), starts)
    kept = nearest_sq <= radius_m**2
    if not kept.any():  # no line near the ego (a small radius, a sparse map): a scene without map, not an error
        return _no_polylines(max_points)
    starts, lengths, kinds = starts[kept], lengths[kept], kinds[kept]
    step = max_points - 1
    num_pieces = polyline_pieces(lengths, max_points)
    line_of_piece = np.repeat(np.arange(len(lengths)), num_pieces)
    first_piece = np.concatenate([[0], np.cumsum(num_pieces)[:-1]])
    piece_rank = np.arange(len(line_of_piece)) - np.repeat(first_piece, num_pieces)
    piece_start = starts[line_of_piece] + piece_rank * step
    piece_length = np.minimum(max_points, starts[line_of_piece] + lengths[line_of_piece] - piece_start)
    offsets = np.arange(max_points)
    mask = offsets[None, :] < piece_length[:, None]
    index = np.where(mask, piece_start[:, None] + offsets[None, :], 0)
    map_points = np.where(mask[..., None], points[index], 0.0).astype(np.float32)
    return map_points, mask, kinds[line_of_piece]


#: What the encoder (in torch and in ONNX) reads: padded scene fields, then ``ego_mask`` (one-hot of ``ego_index``).
ENCODER_INPUTS = (
    "agent_history",
    "agent_history_mask",
    "agent_type",
    "agent_mask",
    "map_points",
    "map_point_mask",
    "map_type",
    "map_mask",
    "ego_mask",
)

#: The array fields of :class:`SceneArrays` that :func:`pad_scenes` stacks, with the axes that are padded.
PADDED_FIELDS = {
    "agent_history": ("agents",),
    "agent_history_mask": ("agents",),
    "agent_future": ("agents",),
    "agent_future_mask": ("agents",),
    "agent_type": ("agents",),
    "scored_mask": ("agents",),
    "map_points": ("polylines", "points"),
    "map_point_mask": ("polylines", "points"),
    "map_type": ("polylines",),
    "agent_size": ("agents",),
    "drivable_points": ("drivable", "drivable_points"),
    "drivable_point_mask": ("drivable", "drivable_points"),
}


def pad_scenes(scenes: list[SceneArrays], min_polylines: int = 1) -> dict[str, np.ndarray | list]:
    """Pad scenes to common sizes and stack them: the numpy form of :class:`datamodules.batch.SceneBatch`.

    Adds ``agent_mask`` (B, A), ``map_mask`` (B, P) and ``drivable_mask`` (B, Q). At least ``min_polylines`` polyline slots exist even for
    map-less scenes, so that attention always has a key.
    """
    if not scenes:
        raise ValueError("cannot batch an empty list of scenes")
    num_agents = max(s.num_agents for s in scenes)
    num_polylines = max(max(s.num_polylines for s in scenes), min_polylines)
    num_points = max(s.map_points.shape[1] for s in scenes)
    sizes = {
        "agents": num_agents,
        "polylines": num_polylines,
        "points": num_points,
        "drivable": max(s.drivable_points.shape[0] for s in scenes),
        "drivable_points": max(s.drivable_points.shape[1] for s in scenes),
    }
    out: dict[str, np.ndarray | list] = {}
    for name, axes in PADDED_FIELDS.items():
        first = getattr(scenes[0], name)
        shape = [len(scenes), *[sizes[a] for a in axes], *first.shape[len(axes) :]]
        stacked = np.zeros(shape, dtype=first.dtype)
        for b, scene in enumerate(scenes):
            value = getattr(scene, name)
            stacked[(b, *[slice(0, n) for n in value.shape[: len(axes)]])] = value
        out[name] = stacked
    out["agent_mask"] = np.arange(num_agents) < np.array([s.num_agents for s in scenes])[:, None]
    out["map_mask"] = np.arange(num_polylines) < np.array([s.num_polylines for s in scenes])[:, None]
    out["drivable_mask"] = np.arange(sizes["drivable"]) < np.array([s.drivable_points.shape[0] for s in scenes])[:, None]
    out["ego_index"] = np.array([s.ego_index for s in scenes], dtype=np.int64)
    out["origin"] = np.stack([np.asarray(s.origin, dtype=np.float64) for s in scenes])
    out["rotation"] = np.array([s.rotation for s in scenes], dtype=np.float64)
    out["has_future"] = np.array([s.has_future for s in scenes], dtype=bool)
    out["scenario_id"] = [s.scenario_id for s in scenes]
    out["track_ids"] = [list(map(str, s.track_ids)) for s in scenes]
    return out
