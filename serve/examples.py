"""The viewer's example scenes: simulated scenarios from the project's AV2 generator as ``POST /v1/forecast`` bodies.

``python -m serve.examples`` rewrites ``serve/static/examples/`` (a few small JSON files and ``index.json``). The
files are shipped, so the server needs neither the generator nor its time at start-up.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from datamodules.av2_extractor import EGO_TRACK_ID, PRESENT_INDEX
from datamodules.scene import write_atomic

EXAMPLES_DIR = Path(__file__).resolve().parent / "static" / "examples"
#: The map kept around the ego: enough for a 6 s forecast at city speeds, small enough to ship.
MAP_RADIUS_M = 60.0
#: Every step AV2 observes; the service keeps as many of the last ones as its model reads.
MAX_HISTORY_ROWS = PRESENT_INDEX + 1
#: The scenarios of the generator's dataset 0 that ``serve/static/examples/`` ships (``--indices``' default).
SHIPPED_INDICES = (1, 2, 7)


def _xy(points: list[dict]) -> list[list[float]]:
    return [[round(p["x"], 2), round(p["y"], 2)] for p in points]


def example_body(seed: int, index: int, map_radius_m: float = MAP_RADIUS_M) -> dict:
    """Scenario ``index`` of the generator's dataset ``seed``, cut at AV2's present, as a forecast request.

    Every track observed at the present within ``map_radius_m`` of the ego is an agent, with its last contiguous
    run of observed rows (at most :data:`MAX_HISTORY_ROWS`); lanes and crosswalks with a point that near are the
    map. Values are rounded to the centimetre (and the centiradian) to keep the files small.
    """
    from datamodules.generate.av2_format import build_scenario

    scenario, map_json = build_scenario(seed, index)
    agents, ego_xy = [], None
    for track in scenario.tracks:
        by_step = {s.timestep: s for s in track.object_states if s.timestep <= PRESENT_INDEX}
        if PRESENT_INDEX not in by_step:
            continue
        first = PRESENT_INDEX
        while first - 1 in by_step and PRESENT_INDEX - first + 1 < MAX_HISTORY_ROWS:
            first -= 1
        rows = [
            [round(float(v), 2) for v in (*s.position, s.heading, *s.velocity)]
            for s in (by_step[t] for t in range(first, PRESENT_INDEX + 1))
        ]
        is_ego = track.track_id == EGO_TRACK_ID
        if is_ego:
            ego_xy = np.asarray(rows[-1][:2])
        agents.append({"id": track.track_id, "type": track.object_type.value, "is_ego": is_ego, "history": rows})

    def near(points: list[list[float]]) -> bool:
        return bool((np.linalg.norm(np.asarray(points) - ego_xy, axis=1) <= map_radius_m).any())

    agents = [a for a in agents if near([a["history"][-1][:2]])]
    lanes = []
    for lane in map_json["lane_segments"].values():
        entry = {
            "id": str(lane["id"]),
            "centerline": _xy(lane["centerline"]),
            "left_boundary": _xy(lane["left_lane_boundary"]),
            "right_boundary": _xy(lane["right_lane_boundary"]),
        }
        if near(entry["centerline"]):
            lanes.append(entry)
    crosswalks = []
    for crossing in map_json["pedestrian_crossings"].values():
        polygon = _xy(crossing["edge1"]) + _xy(crossing["edge2"])[::-1]
        if near(polygon):
            crosswalks.append({"polygon": polygon})
    return {
        "scenario_id": scenario.scenario_id,
        "agents": agents,
        "lanes": lanes,
        "crosswalks": crosswalks,
        # No horizon_s: the served model's horizon, whatever it was trained over (a fixed 6 s was a 422 from a
        # 3 s model for every example of the viewer).
        "num_worlds": 3,
    }


def write_examples(out_dir: Path, seed: int, indices: list[int]) -> list[dict]:
    """Write one body per index and ``index.json`` (file, title) for the viewer's menu."""
    out_dir.mkdir(parents=True, exist_ok=True)
    entries = []
    for index in indices:
        body = example_body(seed, index)
        name = f"generated_{seed}_{index}.json"
        text = json.dumps(body, separators=(",", ":")).encode()
        write_atomic(out_dir / name, lambda handle, text=text: handle.write(text))
        title = f"generated scene {seed}/{index}: {len(body['agents'])} agents, {len(body['lanes'])} lanes"
        entries.append({"file": name, "title": title})
    index = (json.dumps(entries, indent=1) + "\n").encode()
    write_atomic(out_dir / "index.json", lambda handle: handle.write(index))
    return entries


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m serve.examples", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=EXAMPLES_DIR)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--indices", type=int, nargs="+", default=list(SHIPPED_INDICES))
    opts = parser.parse_args(argv)
    for entry in write_examples(opts.out, opts.seed, opts.indices):
        print(entry["title"])


if __name__ == "__main__":
    main()
