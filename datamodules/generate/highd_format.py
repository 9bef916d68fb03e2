"""Generated highD recordings (LEVELX_FORMAT.md): a straight two-carriageway highway seen from above, 25 Hz.

``out_dir/data/XX_{tracks,tracksMeta,recordingMeta}.csv`` (XX from 01; no maps folder: the lane markings in
recordingMeta are the map), every column of the real files, on the straight highway of the scenario library
(:data:`~datamodules.generate.networks.NetworkKind.STRAIGHT_HIGHWAY`), one SUMO run per recording with smooth lane
changes. highD's conventions, all from the notes:

- ids and frames count from 1; the tracks file is sorted by frame; ``class`` is ``Car`` or ``Truck`` (SUMO's buses
  are Trucks, its motorcycles Cars);
- the frame is the image's: x along the road from the left edge of the :data:`VISIBLE_ROAD_M` seen, y pointing
  down, the upper carriageway's top edge at :data:`TOP_EDGE_Y_M`; ``(x, y)`` is the box's upper-left corner,
  ``width`` its extent along x (the length) and ``height`` along y (the width);
- ``drivingDirection`` 1 is the upper carriageway, driving towards -x, 2 the lower, towards +x;
- ``upper/lowerLaneMarkings`` are the lane boundaries' y (``;``-separated, road edges first and last);
  ``laneId`` counts the marking intervals top to bottom from 2, the median taking one id;
- neighbours (``preceding``/``following`` on the own lane, ``left``/``right`` ones on the adjacent lanes, left
  being towards the median) come from :func:`~datamodules.generate.lane_neighbours.lane_neighbours`; "none" is id 0
  and ``dhw``/``thw``/``ttc`` 0. ``dhw`` is the bumper-to-bumper gap, ``thw`` = dhw / speed, ``ttc`` = dhw / closing
  speed while closing (0 otherwise); ``front``/``backSightDistance`` the distance from the front (rear) bumper to the
  end (start) of the visible road in the driving direction (their exact meaning in highD: unverified);
- tracksMeta's ``min/max/meanXVelocity`` are of the speed along x (positive); ``minDHW``/``minTHW``/``minTTC`` the
  minimum over the frames that have one, else -1.

speedLimit (m/s), month, weekDay and startTime follow the notes' example rows; their units are unverified.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import polars as pl

from datamodules.generate.demand import DemandLevel
from datamodules.generate.ind_format import (
    DEFAULT_DURATION_S,
    FRAME_RATE,
    WARMUP_S,
    _write_csv,
    recording_settings,
    write_generation_summary,
    recording_files,
    write_recordings,
)
from datamodules.generate.lane_neighbours import lane_neighbours
from datamodules.generate.networks import NetworkKind, NetworkSpec
from datamodules.generate.provenance import finished_part, generating_into, record_finished
from datamodules.generate.recording import AgentClass, RoadMap
from datamodules.generate.simulation import draw_network, run_sumo

#: Length of road the drone sees (highD: about 420 m), centred on the simulated road.
VISIBLE_ROAD_M = 420.0
#: y of the upper carriageway's top edge in the image frame (the notes' example: 8.51).
TOP_EDGE_Y_M = 8.5
#: highD's locationIds (1-6); each gets its own highway (lane counts, median, speed drawn from the seed).
LOCATION_IDS = (1, 2, 3, 4, 5, 6)
HIGHD_CLASSES = {
    AgentClass.CAR: "Car",
    AgentClass.MOTORCYCLE: "Car",
    AgentClass.TRUCK: "Truck",
    AgentClass.BUS: "Truck",
}
HIGHD_DEMAND = DemandLevel(road_vehicles_per_source=(0.4, 0.8))
NONE_ID = 0
WEEKDAYS = ("Mon", "Tue", "Wed", "Thu", "Fri")

TRACKS_COLUMNS = (
    "frame", "id", "x", "y", "width", "height", "xVelocity", "yVelocity", "xAcceleration", "yAcceleration",
    "frontSightDistance", "backSightDistance", "dhw", "thw", "ttc", "precedingXVelocity", "precedingId",
    "followingId", "leftPrecedingId", "leftAlongsideId", "leftFollowingId", "rightPrecedingId", "rightAlongsideId",
    "rightFollowingId", "laneId",
)  # fmt: skip
TRACKS_META_COLUMNS = (
    "id", "width", "height", "initialFrame", "finalFrame", "numFrames", "class", "drivingDirection",
    "traveledDistance", "minXVelocity", "maxXVelocity", "meanXVelocity", "minDHW", "minTHW", "minTTC",
    "numLaneChanges",
)  # fmt: skip
RECORDING_META_COLUMNS = (
    "id", "frameRate", "locationId", "speedLimit", "month", "weekDay", "startTime", "duration",
    "totalDrivenDistance", "totalDrivenTime", "numVehicles", "numCars", "numTrucks", "upperLaneMarkings",
    "lowerLaneMarkings",
)  # fmt: skip


def location_network(location_id: int, seed: int) -> NetworkSpec:
    return draw_network(NetworkKind.STRAIGHT_HIGHWAY, [int(seed), 2000 + int(location_id)])


def lane_markings(road_map: RoadMap) -> tuple[np.ndarray, np.ndarray, float]:
    """(upper, lower) marking y values in the image frame, ascending, and the SUMO y of the image's y = 0.

    The upper carriageway is the westbound one (SUMO y > 0, north, at the top of the image).
    """
    bounds = {"w": set(), "e": set()}
    for lane in road_map.lanes.values():
        if lane.is_intersection:
            continue
        y = float(np.round(lane.centerline[:, 1].mean(), 3))
        bounds[lane.edge[0]] |= {round(y - lane.width / 2, 3), round(y + lane.width / 2, 3)}
    top = max(bounds["w"]) + TOP_EDGE_Y_M
    upper = np.sort(top - np.array(sorted(bounds["w"])))
    lower = np.sort(top - np.array(sorted(bounds["e"])))
    return upper, lower, top


def lane_ids(y: np.ndarray, upper: np.ndarray, lower: np.ndarray) -> np.ndarray:
    """highD's laneId of image-frame centre ``y``: marking intervals counted top to bottom from 2, the median one."""
    in_upper = np.clip(np.searchsorted(upper, y) - 1, 0, len(upper) - 2)
    in_lower = np.clip(np.searchsorted(lower, y) - 1, 0, len(lower) - 2)
    median = 2 + len(upper) - 1
    return np.where(y < 0.5 * (upper[-1] + lower[0]), 2 + in_upper, median + 1 + in_lower)


def write_recording(out_dir: Path, index: int, location_id: int, seed: int, duration_s: float, level=None) -> dict:
    """Simulate and write recording ``index + 1``; returns its summary. One an earlier run of the same settings
    finished is not simulated again (:func:`~datamodules.generate.provenance.finished_part`)."""
    recording_id = index + 1
    prefix, files = recording_files(out_dir, recording_id)
    finished = finished_part(out_dir, prefix)
    if finished is not None:
        return finished
    rng = np.random.default_rng([int(seed), int(recording_id), 7])
    spec = location_network(location_id, seed)
    num_frames = int(round(duration_s * FRAME_RATE))
    run = run_sumo(
        spec, [int(seed), int(recording_id), 2], end_s=WARMUP_S + duration_s, step_s=1.0 / FRAME_RATE,
        level=level or HIGHD_DEMAND, lanes=True, drone_motion=True,
    )  # fmt: skip
    sim = run.recording.window(int(round(WARMUP_S * FRAME_RATE)), num_frames)
    upper, lower, top = lane_markings(run.road_map)
    x_left = -VISIBLE_ROAD_M / 2
    # What the drone sees: box centres over the visible stretch; a vehicle is one track per stretch of frames.
    seen = sim.valid & (np.abs(sim.positions[..., 0]) <= VISIBLE_ROAD_M / 2)
    agent, step = np.nonzero(seen)
    new = np.r_[True, (agent[1:] != agent[:-1]) | (step[1:] != step[:-1] + 1)]
    run_id = np.cumsum(new) - 1
    keep = np.bincount(run_id)[run_id] >= 2
    agent, step, new = agent[keep], step[keep], new[keep]
    track = np.cumsum(new)  # ids from 1
    classes = np.array([HIGHD_CLASSES[c] for c in sim.agent_classes], dtype=object)
    length, width = sim.lengths[agent], sim.widths[agent]
    cx = sim.positions[agent, step, 0] - x_left
    cy = top - sim.positions[agent, step, 1]
    vx, vy = sim.velocities[agent, step, 0], -sim.velocities[agent, step, 1]
    dt = 1.0 / FRAME_RATE
    starts = np.flatnonzero(np.r_[True, track[1:] != track[:-1]])
    counts = np.diff(np.r_[starts, len(track)])
    ax, ay = np.zeros_like(vx), np.zeros_like(vy)
    for a, n in zip(starts, counts):
        ax[a : a + n] = np.gradient(vx[a : a + n], dt)
        ay[a : a + n] = np.gradient(vy[a : a + n], dt)
    lane = lane_ids(cy, upper, lower)
    median = 2 + len(upper) - 1
    upper_side = lane < median
    direction = np.where(upper_side, 1, 2)
    # Along the driving direction: +x for the lower carriageway, -x for the upper one.
    sign = np.where(upper_side, -1.0, 1.0)
    front = sign * cx + 0.5 * length
    frame = step + 1
    same = lane_neighbours(frame, lane, front, length, 0)
    plus = lane_neighbours(frame, lane, front, length, +1)
    minus = lane_neighbours(frame, lane, front, length, -1)
    # Left is towards the median: larger laneIds on the upper carriageway, smaller on the lower.
    left = {k: np.where(upper_side, getattr(plus, k), getattr(minus, k)) for k in ("lead", "rear", "alongside")}
    right = {k: np.where(upper_side, getattr(minus, k), getattr(plus, k)) for k in ("lead", "rear", "alongside")}

    def ids(rows: np.ndarray) -> np.ndarray:
        return np.where(rows >= 0, track[np.maximum(rows, 0)], NONE_ID)

    speed = np.abs(vx)
    has_lead = same.lead >= 0
    lead = np.maximum(same.lead, 0)
    dhw = np.where(has_lead, front[lead] - length[lead] - front, 0.0)
    thw = np.where(has_lead & (speed > 0.1), dhw / np.maximum(speed, 0.1), 0.0)
    closing_speed = speed - speed[lead]
    closing = has_lead & (closing_speed > 1e-3)
    ttc = np.where(closing, dhw / np.where(closing, closing_speed, 1.0), 0.0)
    end = VISIBLE_ROAD_M
    sight_front = np.where(upper_side, cx - 0.5 * length, end - (cx + 0.5 * length))
    sight_back = np.where(upper_side, end - (cx + 0.5 * length), cx - 0.5 * length)
    tracks = pl.DataFrame({
        "frame": frame, "id": track, "x": cx - 0.5 * length, "y": cy - 0.5 * width, "width": length,
        "height": width, "xVelocity": vx, "yVelocity": vy, "xAcceleration": ax, "yAcceleration": ay,
        "frontSightDistance": sight_front, "backSightDistance": sight_back, "dhw": dhw, "thw": thw, "ttc": ttc,
        "precedingXVelocity": np.where(has_lead, vx[lead], 0.0), "precedingId": ids(same.lead),
        "followingId": ids(same.rear), "leftPrecedingId": ids(left["lead"]), "leftAlongsideId": ids(left["alongside"]),
        "leftFollowingId": ids(left["rear"]), "rightPrecedingId": ids(right["lead"]),
        "rightAlongsideId": ids(right["alongside"]), "rightFollowingId": ids(right["rear"]), "laneId": lane,
    }).sort(["frame", "id"])  # fmt: skip

    step_length = np.r_[0.0, np.hypot(np.diff(cx), np.diff(cy))]
    step_length[starts] = 0.0
    lane_change = np.r_[False, lane[1:] != lane[:-1]]
    lane_change[starts] = False

    def per_track(values: np.ndarray, ufunc) -> np.ndarray:
        return ufunc.reduceat(values, starts)

    def positive_min(values: np.ndarray) -> np.ndarray:
        masked = np.where(values > 0, values, np.inf)
        out = np.minimum.reduceat(masked, starts)
        return np.where(np.isfinite(out), out, -1.0)

    track_class = classes[agent[starts]]
    meta = pl.DataFrame({
        "id": track[starts], "width": np.round(length[starts], 5), "height": np.round(width[starts], 5),
        "initialFrame": frame[starts], "finalFrame": frame[starts + counts - 1], "numFrames": counts,
        "class": track_class.astype(str), "drivingDirection": direction[starts],
        "traveledDistance": per_track(step_length, np.add), "minXVelocity": per_track(speed, np.minimum),
        "maxXVelocity": per_track(speed, np.maximum), "meanXVelocity": per_track(speed, np.add) / counts,
        "minDHW": positive_min(dhw), "minTHW": positive_min(thw), "minTTC": positive_min(ttc),
        "numLaneChanges": per_track(lane_change.astype(np.int64), np.add),
    })  # fmt: skip
    speed_limit = max(lane.speed_limit for lane in run.road_map.lanes.values())
    num_trucks = int(np.sum(track_class == "Truck"))
    rec = pl.DataFrame({
        "id": [recording_id], "frameRate": [FRAME_RATE], "locationId": [location_id],
        "speedLimit": [round(float(speed_limit), 2)], "month": [f"{int(rng.integers(1, 13)):02d}.2017"],
        "weekDay": [WEEKDAYS[int(rng.integers(0, 5))]],
        "startTime": [f"{int(rng.integers(7, 19)):02d}:{int(rng.integers(0, 60)):02d}"],
        "duration": [round(num_frames / FRAME_RATE, 2)], "totalDrivenDistance": [round(float(step_length.sum()), 2)],
        "totalDrivenTime": [round(len(track) / FRAME_RATE, 2)], "numVehicles": [len(starts)],
        "numCars": [len(starts) - num_trucks], "numTrucks": [num_trucks],
        "upperLaneMarkings": [";".join(f"{v:.2f}" for v in upper)],
        "lowerLaneMarkings": [";".join(f"{v:.2f}" for v in lower)],
    })  # fmt: skip
    files[0].parent.mkdir(parents=True, exist_ok=True)
    _write_csv(meta, files[0], float_precision=5)
    _write_csv(rec, files[1])
    _write_csv(tracks, files[2], float_precision=5)
    summary = {"recording_id": recording_id, "location_id": location_id, "num_frames": num_frames,
               "num_tracks": len(starts), "num_rows": tracks.height}  # fmt: skip
    return record_finished(out_dir, prefix, summary, files)


def generate_highd_dataset(
    out_dir: str | Path,
    num_recordings: int,
    seed: int,
    *,
    duration_s: float = DEFAULT_DURATION_S,
    num_workers: int | None = None,
    progress: bool = True,
    level: DemandLevel | None = None,
) -> dict:
    """Write ``num_recordings`` highD recordings (``01``..; locations cycling 1-6); returns (and writes to
    ``out_dir/generation.json``) a summary. A folder generated with other settings is refused with a ``DataError``
    (:func:`~datamodules.generate.provenance.claim_folder`)."""
    start = time.perf_counter()
    out = Path(out_dir)
    with generating_into(out, recording_settings("highd", num_recordings, seed, duration_s, level)):
        jobs = [(out, i, LOCATION_IDS[i % len(LOCATION_IDS)], seed, duration_s, level) for i in range(num_recordings)]
        recordings = write_recordings(
            write_recording, jobs, desc="highD recordings", num_workers=num_workers, progress=progress
        )
        return write_generation_summary(out, "highd", seed, duration_s, recordings, start)
