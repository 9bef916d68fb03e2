"""Hand-made recordings in the real layouts of rounD, exiD, inD, highD and INTERACTION, written by the tests.

They are written here with pandas and pyproj, from the format notes (``shared/data/*_FORMAT.md``), not with the
project's generators or projection code, so that the readers are not checked against their own writers. Every
vehicle drives a known circle or a straight line (highD: straight, at a known constant acceleration), so constant
velocity's errors have a closed form (:func:`circle_cv_error`, :func:`acceleration_cv_error`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from pyproj import Transformer

#: rounD recording 06's real origin (LEVELX_FORMAT.md); the same for every levelX test file.
X_UTM_ORIGIN, Y_UTM_ORIGIN = 301221.3650, 5641501.3410
RADIUS_M, SPEED_MPS = 20.0, 8.0
#: Circle centres (levelX frames have x > 0, y < 0) and the straight car's and pedestrian's lines.
CIRCLES = ((100.0, -100.0), (200.0, -100.0))
STRAIGHT_CAR = dict(x0=10.0, y=-250.0, v=2.0)
PEDESTRIAN = dict(x0=0.0, y=-20.0, v=1.0)
#: The drivable lanelet: x in [-50, 450], y in [-300, 50] (everything above stays inside it).
ROAD = dict(x0=-50.0, x1=450.0, y_left=50.0, y_right=-300.0)


def circle_cv_error(t: np.ndarray, radius: float = RADIUS_M, speed: float = SPEED_MPS) -> np.ndarray:
    """Distance after ``t`` s between a car on a circle and its constant-velocity extrapolation along the tangent.

    In the tangent frame at the present the car is at (R sin wt, R (1 - cos wt)) with w = v / R; the forecast at
    (v t, 0).
    """
    w = speed / radius
    return np.hypot(speed * t - radius * np.sin(w * t), radius * (1.0 - np.cos(w * t)))


def acceleration_cv_error(t: np.ndarray, acceleration: float) -> np.ndarray:
    """A straight line at constant acceleration: constant velocity misses a t^2 / 2."""
    return 0.5 * acceleration * t**2


def expected_cv_metrics(errors_per_agent: list, steps: int) -> dict:
    """minADE1/minFDE1/actorMR1 over ``steps`` for scenes that all score the same agents with these error curves."""
    t = np.arange(1, steps + 1) * 0.1
    curves = [np.zeros(steps) if e is None else e(t) for e in errors_per_agent]
    return {
        "minADE": float(np.mean([c.mean() for c in curves])),
        "minFDE": float(np.mean([c[-1] for c in curves])),
        "actorMR": float(np.mean([c[-1] > 2.0 for c in curves])),
    }


# --------------------------------------------------------------------------------------------------------------------
# Motions
# --------------------------------------------------------------------------------------------------------------------


def circle_motion(t: np.ndarray, centre, phase: float, radius: float = RADIUS_M, speed: float = SPEED_MPS):
    """Counter-clockwise circle: x, y, heading (rad), vx, vy."""
    angle = phase + speed / radius * t
    x = centre[0] + radius * np.cos(angle)
    y = centre[1] + radius * np.sin(angle)
    heading = angle + np.pi / 2
    return x, y, heading, speed * np.cos(heading), speed * np.sin(heading)


def line_motion(t: np.ndarray, x0: float, y: float, v: float):
    return x0 + v * t, np.full_like(t, y), np.zeros_like(t), np.full_like(t, v), np.zeros_like(t)


# --------------------------------------------------------------------------------------------------------------------
# Lanelet2 OSM (one wide lanelet), projected with pyproj
# --------------------------------------------------------------------------------------------------------------------


def write_osm(path: Path, zone: int, x_origin: float, y_origin: float, road=ROAD) -> None:
    """One ``subtype=road`` lanelet from x0 to x1 between y_left (left bound) and y_right; nodes in WGS84."""
    to_wgs84 = Transformer.from_crs(f"EPSG:326{zone:02d}", "EPSG:4326", always_xy=True)
    xs = np.linspace(road["x0"], road["x1"], 11)
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', '<osm version="0.6" generator="test">']
    node_id = 1
    ways = {}
    for way_id, y in ((1001, road["y_left"]), (1002, road["y_right"])):
        refs = []
        for x in xs:
            lon, lat = to_wgs84.transform(x + x_origin, y + y_origin)
            lines.append(f'  <node id="{node_id}" visible="true" version="1" lat="{lat:.12f}" lon="{lon:.12f}"/>')
            refs.append(node_id)
            node_id += 1
        ways[way_id] = refs
    for way_id, refs in ways.items():
        lines.append(f'  <way id="{way_id}" visible="true" version="1">')
        lines += [f'    <nd ref="{r}"/>' for r in refs]
        lines += ['    <tag k="type" v="line_thin"/>', '    <tag k="subtype" v="solid"/>', "  </way>"]
    lines += [
        '  <relation id="2001" visible="true" version="1">',
        '    <member type="way" ref="1001" role="left"/>',
        '    <member type="way" ref="1002" role="right"/>',
        '    <tag k="type" v="lanelet"/>', '    <tag k="subtype" v="road"/>', '    <tag k="location" v="urban"/>',
        '    <tag k="one_way" v="yes"/>', "  </relation>", "</osm>",
    ]  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


# --------------------------------------------------------------------------------------------------------------------
# levelX: inD, rounD, exiD
# --------------------------------------------------------------------------------------------------------------------

LEVELX_SITES = {
    # dataset: (class of cars, class of the pedestrian, map path under the root, locationId)
    "ind": ("car", "pedestrian", "maps/lanelets/04_aseag/04_aseag.osm", 4),
    "round": ("car", "pedestrian", "maps/lanelets/0_neuweiler/location0.osm", 0),
    "exid": ("car", "motorcycle", "maps/lanelet2/0_cologne_butzweiler/location0.osm", 0),
}
EXID_EXTRA_COLUMNS = (
    "traveledDistance", "latLaneCenterOffset", "laneWidth", "laneletId", "laneChange", "lonLaneletPos",
    "laneletLength", "leadDHW", "leadDV", "leadTHW", "leadTTC", "leadId", "rearId", "leftLeadId", "leftRearId",
    "leftAlongsideId", "rightLeadId", "rightRearId", "rightAlongsideId",
)  # fmt: skip


def levelx_agents(duration_s: float, frame_rate: float, second_class: str):
    """(class, width, length, x, y, heading_rad, vx, vy) per agent over every frame of the recording."""
    t = np.arange(int(round(duration_s * frame_rate))) / frame_rate
    agents = []
    for centre, phase in zip(CIRCLES, (0.0, 1.0)):
        agents.append(("car", 1.9, 4.6, *circle_motion(t, centre, phase)))
    agents.append(("car", 2.0, 4.8, *line_motion(t, STRAIGHT_CAR["x0"], STRAIGHT_CAR["y"], STRAIGHT_CAR["v"])))
    size = (0.0, 0.0) if second_class == "pedestrian" else (0.9, 2.1)
    agents.append((second_class, *size, *line_motion(t, PEDESTRIAN["x0"], PEDESTRIAN["y"], PEDESTRIAN["v"])))
    return agents


def write_levelx(root: Path, dataset: str, duration_s: float = 120.0, frame_rate: float = 25.0) -> Path:
    """One recording ``00`` of ``dataset`` (ind, round or exid) with every column of the real files, and its map."""
    car_class, second_class, map_path, location = LEVELX_SITES[dataset]
    data = root / "data"
    data.mkdir(parents=True, exist_ok=True)
    agents = levelx_agents(duration_s, frame_rate, second_class)
    num_frames = len(agents[0][3])
    rows, meta = [], []
    for tid, (cls, width, length, x, y, heading, vx, vy) in enumerate(agents):
        frames = np.arange(num_frames)
        deg = np.rad2deg(heading) % 360.0
        ax, ay = np.gradient(vx, 1 / frame_rate), np.gradient(vy, 1 / frame_rate)
        c, s = np.cos(heading), np.sin(heading)
        track = {
            "recordingId": 0, "trackId": tid, "frame": frames, "trackLifetime": frames, "xCenter": x, "yCenter": y,
            "heading": deg, "width": width, "length": length, "xVelocity": vx, "yVelocity": vy,
            "xAcceleration": ax, "yAcceleration": ay, "lonVelocity": vx * c + vy * s, "latVelocity": -vx * s + vy * c,
            "lonAcceleration": ax * c + ay * s, "latAcceleration": -ax * s + ay * c,
        }  # fmt: skip
        if dataset == "exid":
            track.update({name: 0.0 for name in EXID_EXTRA_COLUMNS})
            track.update(laneletId="1001;1002", latLaneCenterOffset="0.1;-3.4", leftAlongsideId="-1;-1")
        rows.append(pd.DataFrame(track))
        meta.append(dict(recordingId=0, trackId=tid, initialFrame=0, finalFrame=num_frames - 1, numFrames=num_frames,
                         width=width, length=length, **{"class": cls}))  # fmt: skip
    pd.concat(rows).to_csv(data / "00_tracks.csv", index=False)
    pd.DataFrame(meta).to_csv(data / "00_tracksMeta.csv", index=False)
    recording = dict(
        recordingId=0, locationId=location, frameRate=frame_rate, speedLimit=13.8889, weekday="thursday",
        startTime=10, duration=duration_s, numTracks=len(agents), numVehicles=3, numVRUs=1, latLocation=50.8905,
        lonLocation=6.1747, xUtmOrigin=X_UTM_ORIGIN, yUtmOrigin=Y_UTM_ORIGIN, orthoPxToMeter=0.01016015136165888,
    )  # fmt: skip
    if dataset == "exid":
        recording.update(speedLimit="", exportVersion="2.1")  # "no limit": its encoding is unverified
    pd.DataFrame([recording]).to_csv(data / "00_recordingMeta.csv", index=False)
    write_osm(root / map_path, 32, X_UTM_ORIGIN, Y_UTM_ORIGIN)
    return root


# --------------------------------------------------------------------------------------------------------------------
# highD
# --------------------------------------------------------------------------------------------------------------------

HIGHD_UPPER = (8.51, 12.59, 16.43)
HIGHD_LOWER = (21.00, 24.96, 28.80)
HIGHD_ACCELERATION = 1.0
HIGHD_ROAD_M = 420.0


def write_highd(root: Path, duration_s: float = 150.0, frame_rate: float = 25.0, spawn_every_s: float = 4.0) -> Path:
    """Recording ``01``: cars entering every ``spawn_every_s``, alternating carriageways and lanes, each at 20 m/s
    and accelerating at :data:`HIGHD_ACCELERATION`; positions are box corners in the image frame (y down)."""
    data = root / "data"
    data.mkdir(parents=True, exist_ok=True)
    lanes = [(2, 0.5 * (HIGHD_LOWER[i] + HIGHD_LOWER[i + 1])) for i in range(2)]
    lanes += [(1, 0.5 * (HIGHD_UPPER[i] + HIGHD_UPPER[i + 1])) for i in range(2)]
    order = [lanes[0], lanes[2], lanes[1], lanes[3]]
    num_frames = int(round(duration_s * frame_rate))
    rows, meta = [], []
    tid = 1
    for k, start in enumerate(np.arange(0.0, duration_s, spawn_every_s)):
        direction, y_centre = order[k % 4]
        first = int(np.ceil(start * frame_rate)) + 1
        t = (np.arange(first, num_frames + 1) - first) / frame_rate
        s = 20.0 * t + 0.5 * HIGHD_ACCELERATION * t**2
        keep = s <= HIGHD_ROAD_M
        t, s = t[keep], s[keep]
        if len(t) < 2:
            continue
        sign = 1.0 if direction == 2 else -1.0
        x_centre = s if direction == 2 else HIGHD_ROAD_M - s
        v = sign * (20.0 + HIGHD_ACCELERATION * t)
        length, width = (4.5, 2.0) if k % 3 else (12.0, 2.5)
        frames = first + np.arange(len(t))
        rows.append(pd.DataFrame({
            "frame": frames, "id": tid, "x": x_centre - length / 2, "y": y_centre - width / 2, "width": length,
            "height": width, "xVelocity": v, "yVelocity": 0.0, "xAcceleration": sign * HIGHD_ACCELERATION,
            "yAcceleration": 0.0, "frontSightDistance": 100.0, "backSightDistance": 100.0, "dhw": 0.0, "thw": 0.0,
            "ttc": 0.0, "precedingXVelocity": 0.0, "precedingId": 0, "followingId": 0, "leftPrecedingId": 0,
            "leftAlongsideId": 0, "leftFollowingId": 0, "rightPrecedingId": 0, "rightAlongsideId": 0,
            "rightFollowingId": 0, "laneId": 2,
        }))  # fmt: skip
        meta.append({
            "id": tid, "width": length, "height": width, "initialFrame": frames[0], "finalFrame": frames[-1],
            "numFrames": len(frames), "class": "Car" if k % 3 else "Truck", "drivingDirection": direction,
            "traveledDistance": s[-1], "minXVelocity": abs(v).min(), "maxXVelocity": abs(v).max(),
            "meanXVelocity": abs(v).mean(), "minDHW": -1, "minTHW": -1, "minTTC": -1, "numLaneChanges": 0,
        })  # fmt: skip
        tid += 1
    # highD's files are sorted by frame, not by track.
    pd.concat(rows).sort_values(["frame", "id"]).to_csv(data / "01_tracks.csv", index=False)
    pd.DataFrame(meta).to_csv(data / "01_tracksMeta.csv", index=False)
    pd.DataFrame([{
        "id": 1, "frameRate": frame_rate, "locationId": 2, "speedLimit": -1, "month": "09.2017", "weekDay": "Tue",
        "startTime": "08:38", "duration": duration_s, "totalDrivenDistance": 1.0, "totalDrivenTime": 1.0,
        "numVehicles": len(meta), "numCars": len(meta), "numTrucks": 0,
        "upperLaneMarkings": ";".join(f"{v:.2f}" for v in HIGHD_UPPER),
        "lowerLaneMarkings": ";".join(f"{v:.2f}" for v in HIGHD_LOWER),
    }]).to_csv(data / "01_recordingMeta.csv", index=False)  # fmt: skip
    return root


# --------------------------------------------------------------------------------------------------------------------
# INTERACTION
# --------------------------------------------------------------------------------------------------------------------

#: INTERACTION's map origin: UTM zone 31 of (0, 0) (INTERACTION_FORMAT.md), computed here with pyproj.
INTERACTION_X0 = Transformer.from_crs("EPSG:4326", "EPSG:32631", always_xy=True).transform(0.0, 0.0)[0]
SCENARIO = "DR_DEU_Roundabout_OF"


def _interaction_rows(t: np.ndarray, with_pedestrian: bool = True):
    """The levelX motions (seconds ``t``) as INTERACTION tracks: vehicles 1-3, pedestrian ``P1``."""
    vehicles, pedestrians = [], []
    for tid, (centre, phase) in enumerate(zip(CIRCLES, (0.0, 1.0)), start=1):
        vehicles.append((tid, "car", 4.6, 1.9, circle_motion(t, centre, phase)))
    vehicles.append((3, "car", 4.8, 2.0, line_motion(t, STRAIGHT_CAR["x0"], STRAIGHT_CAR["y"], STRAIGHT_CAR["v"])))
    if with_pedestrian:
        pedestrians.append(("P1", "pedestrian/bicycle", line_motion(t, PEDESTRIAN["x0"], PEDESTRIAN["y"], PEDESTRIAN["v"])))
    return vehicles, pedestrians


def write_interaction_recording(root: Path, duration_s: float = 120.0) -> Path:
    """Layout A: ``recorded_trackfiles/<SCENARIO>/{vehicle,pedestrian}_tracks_000.csv`` and ``maps/<SCENARIO>.osm``."""
    frames = np.arange(1, int(round(duration_s * 10)) + 1)
    t_ms = frames * 100
    vehicles, pedestrians = _interaction_rows((frames - 1) * 0.1)
    folder = root / "recorded_trackfiles" / SCENARIO
    folder.mkdir(parents=True, exist_ok=True)
    pd.concat([
        pd.DataFrame({"track_id": tid, "frame_id": frames, "timestamp_ms": t_ms, "agent_type": cls, "x": m[0],
                      "y": m[1], "vx": m[3], "vy": m[4], "psi_rad": m[2], "length": length, "width": width})
        for tid, cls, length, width, m in vehicles
    ]).to_csv(folder / "vehicle_tracks_000.csv", index=False)  # fmt: skip
    pd.concat([
        pd.DataFrame({"track_id": tid, "frame_id": frames, "timestamp_ms": t_ms, "agent_type": cls, "x": m[0],
                      "y": m[1], "vx": m[3], "vy": m[4]})
        for tid, cls, m in pedestrians
    ]).to_csv(folder / "pedestrian_tracks_000.csv", index=False)  # fmt: skip
    write_osm(root / "maps" / f"{SCENARIO}.osm", 31, INTERACTION_X0, 0.0)
    return root


def write_interaction_cases(root: Path, num_cases: int = 6) -> Path:
    """Layout B: ``train``/``val`` files of 40-frame cases (case_id as a float), ``test_multi-agent`` of 10-frame
    cases with ``track_to_predict`` and ``interesting_agent``; the same motions start anew in every case."""
    for split, folder, suffix, frames_per_case in (("train", "train", "_train", 40), ("val", "val", "_val", 40),
                                                    ("test", "test_multi-agent", "_obs", 10)):  # fmt: skip
        parts = []
        for case in range(1, num_cases + 1):
            frames = np.arange(1, frames_per_case + 1)
            # Each case starts at a different time on the same motions.
            vehicles, _ = _interaction_rows((frames + 37 * case) * 0.1, with_pedestrian=False)
            for tid, cls, length, width, m in vehicles:
                part = pd.DataFrame({
                    "case_id": float(case), "track_id": tid, "frame_id": frames, "timestamp_ms": frames * 100,
                    "agent_type": cls, "x": m[0], "y": m[1], "vx": m[3], "vy": m[4], "psi_rad": m[2],
                    "length": length, "width": width,
                })  # fmt: skip
                if split == "test":
                    part["track_to_predict"] = 1.0 if tid != 3 else 0.0
                    part["interesting_agent"] = 1.0 if tid == 1 else 0.0
                parts.append(part)
        path = root / folder / f"{SCENARIO}{suffix}.csv"
        path.parent.mkdir(parents=True, exist_ok=True)
        pd.concat(parts).to_csv(path, index=False)
    write_osm(root / "maps" / f"{SCENARIO}.osm", 31, INTERACTION_X0, 0.0)
    return root
