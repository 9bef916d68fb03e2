"""What a turned-away request costs the server: its CPU per 503 while the queue is full, for a request told at
arrival (before its body is read: the default) and for one told once its body is here (the routing before).

    python benchmarks/bench_rejections.py                          # exports a random-init VRD; 400 requests x 3
    python benchmarks/bench_rejections.py --artifacts DIR --requests 1000 --rounds 4

The app runs in this process under uvicorn (its default HTTP parser and event loop) with every queue place held,
so that each ``POST /v1/forecast`` of a 64-agent body (``bench_http.py``'s) is a 503 ``queue_full``. A client
process sends the requests one after another on one keep-alive connection, as a caller that honours no
``Retry-After`` would. This process's CPU time over the requests is the server's; the client's is its own. The two
ways alternate, ``--rounds`` times each, in one run. Prints and writes ``benchmarks/results/bench_rejections.json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from results_file import save_results

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

CLIENT = """
import http.client, json, sys, time
port, count, path = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
body = open(path, "rb").read()
connection = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
statuses, started = {}, time.perf_counter()
for _ in range(count):
    connection.request("POST", "/v1/forecast", body=body, headers={"content-type": "application/json"})
    response = connection.getresponse()
    response.read()
    statuses[response.status] = statuses.get(response.status, 0) + 1
print(json.dumps({"statuses": statuses, "wall_s": time.perf_counter() - started, "cpu_s": time.process_time()}))
"""


def serve_full(artifacts: str, arrival: bool):
    """The app with every queue place held, under uvicorn on a free port in a thread; (server, thread, port)."""
    import uvicorn

    import serve.app as app_module
    from bench_http import free_port

    routes = app_module.ARRIVAL_ADMISSION_ROUTES
    if not arrival:  # the routing before the arrival check: the body read, then the 503
        app_module.ARRIVAL_ADMISSION_ROUTES = frozenset()
    try:
        app = app_module.create_app(artifacts, app_module.Settings(featurize_processes=0), api_key="")
    finally:
        app_module.ARRIVAL_ADMISSION_ROUTES = routes
    batcher = app.state.batcher
    held = [batcher.admit() for _ in range(batcher.settings.max_queue)]
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", access_log=False))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.05)
    return server, thread, port, held


def one_round(artifacts: str, arrival: bool, body_path: str, requests: int) -> dict:
    server, thread, port, held = serve_full(artifacts, arrival)
    try:
        subprocess.run([sys.executable, "-c", CLIENT, str(port), "20", body_path], check=True, capture_output=True)
        cpu_before = time.process_time()
        out = subprocess.run([sys.executable, "-c", CLIENT, str(port), str(requests), body_path], check=True,
                             capture_output=True, text=True).stdout
        server_cpu = time.process_time() - cpu_before
    finally:
        for place in held:
            place.release()
        server.should_exit = True
        thread.join(30)
    client = json.loads(out)
    return {
        "statuses": client["statuses"],  # JSON's keys: the statuses as strings
        "server_cpu_ms_per_request": round(1e3 * server_cpu / requests, 3),
        "client_cpu_ms_per_request": round(1e3 * client["cpu_s"] / requests, 3),
        "wall_ms_per_request": round(1e3 * client["wall_s"] / requests, 3),
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--artifacts", default=None, help="a `vrd export` folder (default: export a random-init VRD)")
    parser.add_argument("--requests", type=int, default=400)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--agents", type=int, default=64)
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "bench_rejections.json"))
    opts = parser.parse_args(argv)
    if not 1 <= opts.requests <= 100_000 or not 1 <= opts.rounds <= 20:
        parser.error("--requests must be in 1..100000 and --rounds in 1..20")

    from bench_http import request_body

    artifacts = opts.artifacts
    if artifacts is None:
        from bench_inference import random_model_artifacts

        artifacts = random_model_artifacts("vrd-bench-rejections-")
    body_path = Path(tempfile.mkdtemp(prefix="vrd-bench-rejections-")) / "body.json"
    body_path.write_bytes(json.dumps(request_body(opts.agents)).encode())

    rounds = {"at_arrival": [], "after_body": []}
    for _ in range(opts.rounds):
        for name, arrival in (("at_arrival", True), ("after_body", False)):
            rounds[name].append(one_round(artifacts, arrival, str(body_path), opts.requests))
    summary = {
        "benchmark": "server CPU per 503 queue_full, POST /v1/forecast, the queue held full",
        "agents": opts.agents,
        "request_bytes": body_path.stat().st_size,
        "requests_per_round": opts.requests,
        "rounds": rounds,
        "median": {
            name: {key: round(float(np.median([r[key] for r in runs])), 3)
                   for key in ("server_cpu_ms_per_request", "client_cpu_ms_per_request", "wall_ms_per_request")}
            for name, runs in rounds.items()
        },
    }
    print(json.dumps(summary, indent=2))
    print(f"written to {save_results(summary, opts.out)}")
    return summary


if __name__ == "__main__":
    main()
