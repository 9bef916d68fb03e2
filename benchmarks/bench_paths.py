"""What the three paths give for the same scenes and checkpoint: `vrd test`, `POST /v1/forecast/av2`, and
`POST /v1/forecast` with `serve.client.av2_request`.

    python benchmarks/bench_paths.py --ckpt_path CKPT [--scenarios ../shared/data/av2]

`vrd test` scores through the checkpoint's DataModule; the two routes run on `vrd export`'s graphs (the service
in-process, FastAPI's TestClient), and their world 0 is scored with av2's `compute_world_*` against the ground truth
that av2's loader reads from the parquet. Prints one row per path and saves JSON under benchmarks/results/.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from results_file import save_results

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"


def vrd(*args: str) -> None:
    subprocess.run([sys.executable, "-c", "from vrd_lightning.cli import main; main()", *args], cwd=REPO, check=True,
                   capture_output=True, text=True)


def ground_truth(folder: Path) -> tuple[dict, list]:
    from av2.datasets.motion_forecasting.data_schema import TrackCategory
    from av2.datasets.motion_forecasting.scenario_serialization import load_argoverse_scenario_parquet

    scenario = load_argoverse_scenario_parquet(folder / f"scenario_{folder.name}.parquet")
    futures, scored = {}, []
    for track in scenario.tracks:
        steps = {s.timestep: s.position for s in track.object_states}
        if all(t in steps for t in range(50, 110)):
            futures[track.track_id] = np.array([steps[t] for t in range(50, 110)])
            if track.category in (TrackCategory.SCORED_TRACK, TrackCategory.FOCAL_TRACK) and 49 in steps:
                scored.append(track.track_id)
    return futures, scored


def score(answers: dict, truths: dict) -> dict:
    """minADE1, minFDE1, actorMR1 at 6 s of world 0, scene by scene with av2's functions, as `vrd test` averages."""
    from av2.datasets.motion_forecasting.eval.metrics import compute_world_ade, compute_world_fde, compute_world_misses

    ades, fdes, misses, agents = [], [], 0, 0
    for scenario_id, tracks in answers.items():
        futures, scored = truths[scenario_id]
        if not scored:
            continue
        pred = np.stack([tracks[t][:1] for t in scored])  # (N, 1, 60, 2)
        gt = np.stack([futures[t] for t in scored])
        ades.append(float(compute_world_ade(pred, gt)[0]))
        fdes.append(float(compute_world_fde(pred, gt)[0]))
        misses += int(compute_world_misses(pred, gt)[:, 0].sum())
        agents += len(scored)
    return {"minADE1_6s": float(np.mean(ades)), "minFDE1_6s": float(np.mean(fdes)), "actorMR1_6s": misses / agents,
            "num_scored_agents": agents}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ckpt_path", required=True)
    parser.add_argument("--scenarios", default=str(REPO / ".." / "shared" / "data" / "av2"),
                        help="a folder of AV2 scenario folders (with ground truth)")
    parser.add_argument("--out", default=str(RESULTS / "bench_paths.json"))
    opts = parser.parse_args()
    from fastapi.testclient import TestClient

    from serve.app import create_app
    from serve.client import av2_request

    folders = sorted(p for p in Path(opts.scenarios).resolve().iterdir() if p.is_dir())
    work = Path(tempfile.mkdtemp(prefix="vrd-bench-paths-"))
    (work / "data" / "val").mkdir(parents=True)
    for folder in folders:
        (work / "data" / "val" / folder.name).symlink_to(folder)
    vrd("test", "--ckpt_path", opts.ckpt_path, "--data.data_root", str(work / "data"), "--data.cache_dir",
        str(work / "cache"), "--trainer.logger", "false", "--trainer.enable_progress_bar", "false",
        "--trainer.default_root_dir", str(work), "--metrics_out", str(work / "metrics.json"))
    rows = {"vrd test": json.loads((work / "metrics.json").read_text())}
    vrd("export", "--ckpt_path", opts.ckpt_path, "--out_dir", str(work / "artifacts"))

    truths = {f.name: ground_truth(f) for f in folders}
    answers: dict[str, dict] = {"POST /v1/forecast/av2": {}, "POST /v1/forecast (av2_request)": {}}
    with TestClient(create_app(work / "artifacts")) as client:
        for folder in folders:
            files = {"scenario": (folder / f"scenario_{folder.name}.parquet").read_bytes(),
                     "map": (folder / f"log_map_archive_{folder.name}.json").read_bytes()}
            for path, response in (
                ("POST /v1/forecast/av2", client.post("/v1/forecast/av2", files=files)),
                ("POST /v1/forecast (av2_request)", client.post("/v1/forecast", json=av2_request(folder))),
            ):
                response.raise_for_status()
                worlds = response.json()["worlds"]
                answers[path][folder.name] = {
                    a["id"]: np.array([[w["agents"][j]["trajectory"] for w in worlds]])[0]
                    for j, a in enumerate(worlds[0]["agents"])
                }
    for path, per_scene in answers.items():
        rows[path] = score(per_scene, truths)
    print(f"{len(folders)} scenario(s) from {opts.scenarios}, checkpoint {opts.ckpt_path}")
    print(f"{'path':<34}{'minADE1_6s':>12}{'minFDE1_6s':>12}{'actorMR1_6s':>12}{'scored':>8}")
    for path, m in rows.items():
        print(f"{path:<34}{m['minADE1_6s']:12.4f}{m['minFDE1_6s']:12.4f}{m['actorMR1_6s']:12.4f}{m['num_scored_agents']:8d}")
    out = save_results({"ckpt_path": opts.ckpt_path, "scenarios": [f.name for f in folders], "paths": rows}, opts.out)
    print(f"written to {out}")


if __name__ == "__main__":
    main()
