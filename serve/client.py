"""An Argoverse 2 scenario folder as a ``POST /v1/forecast`` body: what the AV2 route sees, as JSON.

Needs numpy and pyarrow only (no torch, no av2), so a client can copy this file. The body carries the raw data and
the server featurizes it with the manifest's settings, exactly as on ``POST /v1/forecast/av2``:

* every track with a row in the first 50 steps (AV2's observed 5 s), in the parquet's first-appearance order, with
  its AV2 ``object_type`` and 50 history rows ``[x, y, heading, vx, vy]`` (steps 0 to 49, the present last), ``null``
  where the track has no row; the ``AV`` track is the ego;
* every lane segment of the map JSON, in its order, as its left and right boundaries ``[x, y, z]`` (the server
  selects the nearby lanes by av2's rule on the boundaries and computes av2's centerlines from them);
* every pedestrian crossing, in its order, as its two ``edges``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

#: AV2 scenarios: the present is step 49 of 110 (5 s observed at 10 Hz).
PRESENT_INDEX = 49
EGO_TRACK_ID = "AV"
STATE_COLUMNS = ("position_x", "position_y", "heading", "velocity_x", "velocity_y")


def _points(polyline: list[dict]) -> list[list[float]]:
    # The values as the JSON gives them, not float()'s: the request's validation then refuses a string or a boolean
    # where a number goes (float() read "3" as 3.0 and true as 1.0), naming the point.
    return [[p["x"], p["y"], p.get("z", 0.0)] for p in polyline]


class MapEntryError(ValueError):
    """An entry of an AV2 map JSON that is not as AV2 writes it: ``loc`` (its section and key) and ``problem``."""

    def __init__(self, loc: tuple, problem: str):
        super().__init__(f"{'.'.join(map(str, loc))}: {problem}")
        self.loc, self.problem = loc, problem


def _lane(lane: dict) -> dict:
    return {"id": str(lane["id"]), "left_boundary": _points(lane["left_lane_boundary"]),
            "right_boundary": _points(lane["right_lane_boundary"])}


def _crossing(crossing: dict) -> dict:
    return {"edges": [_points(crossing["edge1"]), _points(crossing["edge2"])]}


def _entry(section: str, key, convert, entry):
    """``convert(entry)``, or a :class:`MapEntryError` at the entry (a missing field was a bare KeyError: 'id')."""
    try:
        return convert(entry)
    except KeyError as error:
        raise MapEntryError((section, key), f"no field {error.args[0]!r}") from error
    except (TypeError, AttributeError) as error:
        raise MapEntryError((section, key), f"{type(error).__name__}: {error}") from error


def av2_map_lanes(vector_map: dict) -> tuple[list[dict], list[dict]]:
    """An AV2 map JSON object's lanes (their two boundaries) and crosswalks (their two edges), as request fields, in
    the map's order.

    Raises
    ------
    KeyError
        Without ``lane_segments`` (as av2's ``ArgoverseStaticMap.from_json``).
    MapEntryError
        For a lane segment or crossing without a field it needs, or whose points are not objects of ``x``, ``y``
        (and ``z``), naming its section and key.
    """
    lanes = [_entry("lane_segments", key, _lane, lane) for key, lane in vector_map["lane_segments"].items()]
    crosswalks = [_entry("pedestrian_crossings", key, _crossing, crossing)
                  for key, crossing in vector_map.get("pedestrian_crossings", {}).items()]
    return lanes, crosswalks


def av2_request(scenario_dir: str | Path, horizon_s: float | None = None, num_worlds: int = 1) -> dict:
    """The ``POST /v1/forecast`` body of an AV2 scenario folder (``scenario_<id>.parquet``, ``log_map_archive_<id>.json``).
    ``horizon_s`` None leaves the field out: the server forecasts the served model's horizon.

    Raises
    ------
    FileNotFoundError
        When the folder lacks either file.
    """
    import pyarrow.parquet as pq

    folder = Path(scenario_dir)
    parquet_path = folder / f"scenario_{folder.name}.parquet"
    map_path = folder / f"log_map_archive_{folder.name}.json"
    for path in (parquet_path, map_path):
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found (an AV2 scenario folder holds its parquet and map JSON)")

    table = pq.read_table(parquet_path, columns=["scenario_id", "track_id", "object_type", "timestep", *STATE_COLUMNS])
    ids = table.column("track_id").combine_chunks().dictionary_encode()  # first-appearance order
    track_index = ids.indices.to_numpy(zero_copy_only=False).astype(np.int64)
    track_ids = ids.dictionary.to_pylist()
    timestep = table.column("timestep").to_numpy().astype(np.int64)
    values = np.stack([table.column(c).to_numpy().astype(np.float64) for c in STATE_COLUMNS], axis=-1)
    types = table.column("object_type").to_pylist()
    observed = timestep <= PRESENT_INDEX

    agents = []
    for index, track_id in enumerate(track_ids):
        rows = np.flatnonzero((track_index == index) & observed)
        if len(rows) == 0:
            continue
        history: list = [None] * (PRESENT_INDEX + 1)
        for row in rows:
            history[timestep[row]] = values[row].tolist()
        first = int(np.flatnonzero(track_index == index)[0])
        agents.append(
            {"id": str(track_id), "type": str(types[first]), "is_ego": track_id == EGO_TRACK_ID, "history": history}
        )

    # UTF-8 (JSON's encoding, RFC 8259; not the locale's), after a byte-order mark too, as the server reads the map.
    lanes, crosswalks = av2_map_lanes(json.loads(map_path.read_text(encoding="utf-8-sig")))
    body = {
        "scenario_id": str(table.column("scenario_id")[0].as_py()),
        "agents": agents,
        "lanes": lanes,
        "crosswalks": crosswalks,
        "num_worlds": num_worlds,
    }
    return body if horizon_s is None else {**body, "horizon_s": horizon_s}
