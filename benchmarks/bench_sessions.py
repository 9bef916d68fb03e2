"""A streaming session's frame against a stateless request, on the shared real AV2 scene: bytes and server time.

    python benchmarks/bench_sessions.py                    # exports a random-init VRD; ../shared/data/av2
    python benchmarks/bench_sessions.py --artifacts DIR --repeats 20

The session is opened with the scene's AV2 map JSON and fed the scene's 50 observed frames (10 Hz); then each
repeat sends the last frame again to ``POST /v1/sessions/{id}/observe`` and the same scene to the stateless
``POST /v1/forecast/av2`` (parquet + map JSON). Reports request bytes and the server's own ``timing_ms.total``
(p50) of both; in-process (no network), so the times are the handler's. Prints and writes
``benchmarks/results/bench_sessions.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
from results_file import save_results

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
DEFAULT_DATA = REPO / ".." / "shared" / "data" / "av2"


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--artifacts", default=None, help="a `vrd export` folder (default: export a random-init VRD)")
    parser.add_argument("--data", default=str(DEFAULT_DATA), help="folder of AV2 scenario folders")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "bench_sessions.json"))
    opts = parser.parse_args(argv)

    from fastapi.testclient import TestClient

    from datamodules.av2_extractor import PRESENT_INDEX, read_tracks, scenario_files
    from datamodules.vocabulary import AgentType
    from serve.app import Settings, create_app

    artifacts = opts.artifacts
    if artifacts is None:
        from bench_inference import random_model_artifacts

        artifacts = random_model_artifacts("vrd-bench-sessions-")

    folder = next(p for p in sorted(Path(opts.data).iterdir()) if p.is_dir())
    parquet, map_json = scenario_files(folder)
    tracks = read_tracks(parquet)

    def frame(k: int) -> dict:
        present = np.flatnonzero(tracks.valid[:, k])
        return {"agents": [{"id": str(tracks.track_ids[i]), "type": AgentType(int(tracks.object_type[i])).name.lower(),
                            "is_ego": tracks.track_ids[i] == "AV", "state": tracks.states[i, k].tolist()}
                           for i in present]}

    stateless_files = {"scenario": parquet.read_bytes(), "map": map_json.read_bytes()}
    with TestClient(create_app(artifacts, Settings(), api_key="")) as client:
        created = client.post("/v1/sessions", content=json.dumps({"av2_map": json.loads(map_json.read_text())}),
                              headers={"content-type": "application/json"})
        created.raise_for_status()
        session_id = created.json()["session_id"]
        for k in range(PRESENT_INDEX):
            client.post(f"/v1/sessions/{session_id}/observe", json=frame(k)).raise_for_status()
        last = json.dumps(frame(PRESENT_INDEX)).encode()
        frame_ms, stateless_ms = [], []
        for _ in range(opts.repeats):
            # Re-sending the last frame appends it again; the window then holds the 40 newest frames as before but
            # shifted by one, which costs the server the same.
            r = client.post(f"/v1/sessions/{session_id}/observe", content=last, headers={"content-type": "application/json"})
            r.raise_for_status()
            frame_ms.append(r.json()["timing_ms"]["total"])
            r = client.post("/v1/forecast/av2", files=stateless_files)
            r.raise_for_status()
            stateless_ms.append(r.json()["timing_ms"]["total"])
    stateless_bytes = sum(len(v) for v in stateless_files.values())
    summary = {
        "benchmark": "session frame vs stateless POST /v1/forecast/av2, real AV2 scene",
        "scenario_id": folder.name,
        "agents_in_frame": int(tracks.valid[:, PRESENT_INDEX].sum()),
        "frame_bytes": len(last),
        "stateless_bytes": stateless_bytes,
        "bytes_ratio": round(len(last) / stateless_bytes, 4),
        "server_total_ms_p50": {"frame": round(float(np.median(frame_ms)), 2),
                                "stateless": round(float(np.median(stateless_ms)), 2)},
        "repeats": opts.repeats,
        "machine": {"cpu_count": os.cpu_count(), "load_avg_1min": round(os.getloadavg()[0], 2)},
    }
    print(json.dumps(summary, indent=2))
    print(f"written to {save_results(summary, opts.out)}")
    return summary


if __name__ == "__main__":
    main()
