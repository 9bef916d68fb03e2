"""Bounded HTTP load on a local ``vrd serve``: N concurrent clients for a fixed time, on 127.0.0.1 only.

    python benchmarks/bench_http.py                         # exports a random-init VRD, 8 clients, 30 s, 64 agents
    python benchmarks/bench_http.py --artifacts DIR --duration 10 --clients 4

Reports req/s, client-side p50/p99, errors, the server's RSS at start and end, and the HTTP overhead (client
latency minus the server's own featurize + model time, from each response's ``timing_ms``); prints and writes
``benchmarks/results/bench_http.json``. The server is started here and always stopped at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def request_body(num_agents: int, num_lanes: int = 12, num_worlds: int = 1) -> dict:
    rng = np.random.default_rng(0)
    t = (np.arange(40) - 39) * 0.1
    agents = []
    for a in range(num_agents):
        speed = 8.0 if a == 0 else float(rng.uniform(2, 14))
        x0 = 0.0 if a == 0 else float(rng.uniform(-80, 80))
        y0 = 0.0 if a == 0 else 3.5 * float(rng.integers(-3, 4))
        history = [[x0 + speed * tt, y0, 0.0, speed, 0.0] for tt in t]
        agents.append({"id": "AV" if a == 0 else f"car{a}", "type": "vehicle", "is_ego": a == 0, "history": history})
    lanes = [{"centerline": [[float(x), 3.5 * (k - num_lanes // 2)] for x in np.linspace(-140, 140, 153)]}
             for k in range(num_lanes)]
    return {"agents": agents, "lanes": lanes, "horizon_s": 6.0, "num_worlds": num_worlds}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--artifacts", default=None, help="a `vrd export` folder (default: export a random-init VRD)")
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--duration", type=float, default=30.0, help="seconds of load (bounded)")
    parser.add_argument("--agents", type=int, default=64)
    parser.add_argument("--num_worlds", type=int, default=1)
    parser.add_argument("--intra_op_threads", type=int, default=1)
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "bench_http.json"))
    opts = parser.parse_args(argv)
    if not 0 < opts.duration <= 600 or not 1 <= opts.clients <= 64:
        parser.error("--duration must be in (0, 600] s and --clients in 1..64")

    import httpx

    artifacts = opts.artifacts
    if artifacts is None:
        import torch

        from datamodules.av2_datamodule import Av2DataModule
        from vrd_lightning.export import export_model, input_contract
        from vrd_lightning.model.world_model import VRDModel

        torch.manual_seed(0)
        artifacts = tempfile.mkdtemp(prefix="vrd-bench-http-")
        model = VRDModel().eval()
        # A random model has no training data: the AV2 DataModule's default settings stand in for them.
        export_model(model, artifacts, input_contract(Av2DataModule("unused"), model.config))

    port = free_port()
    url = f"http://127.0.0.1:{port}"
    log_path = Path(tempfile.mkdtemp(prefix="vrd-bench-http-log-")) / "server.log"
    log_file = open(log_path, "w")
    server = subprocess.Popen(
        [sys.executable, "-m", "serve", "--artifacts", str(artifacts), "--host", "127.0.0.1", "--port", str(port),
         "--intra-op-threads", str(opts.intra_op_threads), "--log-level", "warning"],
        cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=log_file, stderr=subprocess.STDOUT,
    )
    try:
        deadline = time.monotonic() + 60
        while True:
            if server.poll() is not None:
                raise SystemExit(f"the server exited: {log_path.read_text()[-2000:]}")
            try:
                if httpx.get(f"{url}/healthz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise SystemExit("the server did not come up within 60 s")
            time.sleep(0.2)

        body = json.dumps(request_body(opts.agents, num_worlds=opts.num_worlds)).encode()
        headers = {"content-type": "application/json"}
        with httpx.Client(timeout=30) as warm:
            for _ in range(5):
                warm.post(f"{url}/v1/forecast", content=body, headers=headers).raise_for_status()
        rss_start = rss_mb(server.pid)

        latencies, server_ms, model_ms, errors = [], [], [], []
        lock = threading.Lock()
        stop_at = time.monotonic() + opts.duration

        def client():
            with httpx.Client(timeout=30) as session:
                while time.monotonic() < stop_at:
                    t0 = time.perf_counter()
                    try:
                        response = session.post(f"{url}/v1/forecast", content=body, headers=headers)
                        elapsed = (time.perf_counter() - t0) * 1e3
                        ok = response.status_code == 200
                        timing = response.json()["timing_ms"] if ok else None
                    except (httpx.HTTPError, ValueError) as error:
                        with lock:
                            errors.append(repr(error))
                        continue
                    with lock:
                        if ok:
                            latencies.append(elapsed)
                            server_ms.append(timing["total"])
                            model_ms.append(timing["model"])
                        else:
                            errors.append(f"HTTP {response.status_code}")

        started = time.monotonic()
        threads = [threading.Thread(target=client) for _ in range(opts.clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=opts.duration + 60)
        wall = time.monotonic() - started
        rss_end = rss_mb(server.pid)
    finally:
        server.terminate()
        try:
            server.wait(timeout=15)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
        log_file.close()

    lat = np.asarray(latencies)
    overhead = lat - np.asarray(server_ms)
    summary = {
        "benchmark": "POST /v1/forecast, one full joint forecast per request",
        "agents": opts.agents,
        "num_worlds": opts.num_worlds,
        "clients": opts.clients,
        "duration_s": round(wall, 2),
        "requests": int(len(lat)),
        "errors": len(errors),
        "error_samples": errors[:5],
        "req_per_s": round(len(lat) / wall, 2),
        "latency_ms": {"p50": round(float(np.percentile(lat, 50)), 2), "p99": round(float(np.percentile(lat, 99)), 2)},
        "server_handler_ms_p50": round(float(np.median(server_ms)), 2),
        "model_ms_p50": round(float(np.median(model_ms)), 2),
        "http_overhead_ms": {
            "p50": round(float(np.percentile(overhead, 50)), 2),
            "p99": round(float(np.percentile(overhead, 99)), 2),
            "note": "client latency minus the handler's own time (validation, featurize, model, response build): "
                    "network, JSON parsing/encoding in FastAPI, queueing behind other requests",
        },
        "server_rss_mb": {"start": round(rss_start, 1), "end": round(rss_end, 1)},
        "intra_op_threads": opts.intra_op_threads,
        "machine": {"cpu_count": os.cpu_count(), "load_avg_1min": os.getloadavg()[0]},
        "request_bytes": len(body),
    }
    print(json.dumps(summary, indent=2))
    out = Path(opts.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(summary, indent=2))
    print(f"written to {out}")
    if errors:
        raise SystemExit(f"{len(errors)} requests failed, e.g. {errors[:3]}")
    return summary


if __name__ == "__main__":
    main()
