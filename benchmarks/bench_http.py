"""Bounded HTTP load on a local ``vrd serve``: N concurrent clients for a fixed time, on 127.0.0.1 only.

    python benchmarks/bench_http.py                                   # exports a random-init VRD, 8 clients, 30 s
    python benchmarks/bench_http.py --artifacts DIR --duration 10 --compare-batching   # batched vs unbatched, 8 clients
    python benchmarks/bench_http.py --artifacts DIR --clients 64 --duration 60        # the admission aims
    python benchmarks/bench_http.py --artifacts DIR --no-batching                     # one server, batching off

Each phase reports req/s, client-side p50/p99 of the 200s, the statuses, 503s, the RSS of the server and its
featurizing processes (sampled every
second), and the HTTP overhead (client latency minus the server's own ``timing_ms.total``).

* ``--compare-batching``: the same load on a batched server and on one started with ``--max-batch-size 1``, one
  after the other in this run, and the ratio of their req/s and p99; with the most that ratio could be here
  (``ratio_ceiling``: the batched server's CPU ceiling over the unbatched server's req/s) and the graphs' time per
  scene in each.
* ``--clients`` of 32 or more: a lone client (``--lone-duration``, its p50), then 8 clients
  (``--baseline-duration``), then the N clients (``--duration``), on one server;
  reports the four admission aims: responses other than 200 and 503, the p99 of the 200s against 8x the lone p50,
  the accepted (200) throughput against the 8-client figure, and the RSS drift over the N-client phase.

Clients honour ``Retry-After`` (capped at 1 s), as a well-behaved caller would. The clients run in this process on
the same cores as the server: on a small machine they compete with it. Prints and writes
``benchmarks/results/bench_http.json``. Every server started here is stopped at the end.
"""

from __future__ import annotations

import argparse
import collections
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
import orjson
from results_file import save_results

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from serve.metrics import STAGES  # noqa: E402  (after the path: the repo is not installed here necessarily)


def process_tree(pid: int) -> list[int]:
    """``pid`` and its descendants (the server's featurizing processes)."""
    try:
        children = [int(c) for task in Path(f"/proc/{pid}/task").iterdir() for c in (task / "children").read_text().split()]
    except (FileNotFoundError, ProcessLookupError):
        return []
    return [pid] + [p for child in children for p in process_tree(child)]


def cpu_seconds(pid: int) -> float:
    """User and system CPU time of ``pid`` and its descendants so far (live ones: sample before and after)."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for p in process_tree(pid):
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
        except (FileNotFoundError, ProcessLookupError):
            continue
        total += (int(fields[11]) + int(fields[12])) / tick  # utime, stime
    return total


def rss_mb(pid: int) -> float:
    """Resident memory of ``pid`` and its descendants (the server's featurizing processes), in MB."""
    total = 0.0
    for p in process_tree(pid):
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1]) / 1024
        except (FileNotFoundError, ProcessLookupError):
            continue
    return total if total else float("nan")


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


class Server:
    """``python -m serve`` on 127.0.0.1 with extra flags; a context manager that always stops it."""

    def __init__(self, artifacts: str, extra: list[str]):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = Path(tempfile.mkdtemp(prefix="vrd-bench-http-log-")) / "server.log"
        self.args = [sys.executable, "-m", "serve", "--artifacts", str(artifacts), "--host", "127.0.0.1",
                     "--port", str(self.port), "--log-level", "warning", *extra]

    def __enter__(self):
        import httpx

        self.log_file = open(self.log_path, "w")
        self.process = subprocess.Popen(self.args, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
                                        stdout=self.log_file, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 90
        while True:
            if self.process.poll() is not None:
                raise SystemExit(f"the server exited: {self.log_path.read_text()[-2000:]}")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=1).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                self.__exit__()
                raise SystemExit("the server did not come up within 90 s")
            time.sleep(0.2)

    def __exit__(self, *exc):
        self.process.terminate()
        try:
            self.process.wait(timeout=40)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        self.log_file.close()


def run_load(server: Server, body: bytes, clients: int, duration_s: float) -> dict:
    """``clients`` threads posting ``body`` back to back for ``duration_s``; the phase's statistics."""
    import http.client

    headers = {"content-type": "application/json"}
    latencies, server_ms, statuses, transport_errors = [], [], collections.Counter(), []
    lock = threading.Lock()
    stop_at = time.monotonic() + duration_s
    rss = []

    def client():
        # The standard library's keep-alive connection, not httpx: the clients share the cores with the server, and
        # with 8 client threads http.client spends about a third of httpx's CPU per request; the server gets the rest.
        connection = http.client.HTTPConnection("127.0.0.1", server.port, timeout=30)
        while time.monotonic() < stop_at:
            t0 = time.perf_counter()
            try:
                connection.request("POST", "/v1/forecast", body=body, headers=headers)
                response = connection.getresponse()
                content = response.read()
                elapsed = (time.perf_counter() - t0) * 1e3
                total = orjson.loads(content)["timing_ms"]["total"] if response.status == 200 else None
            except (http.client.HTTPException, OSError, ValueError, KeyError, orjson.JSONDecodeError) as error:
                with lock:
                    transport_errors.append(repr(error))
                connection.close()  # the next request reconnects
                continue
            with lock:
                statuses[response.status] += 1
                if total is not None:
                    latencies.append(elapsed)
                    server_ms.append(total)
            if response.status == 503:
                time.sleep(min(1.0, float(response.getheader("retry-after", "1"))))
        connection.close()

    def sample_rss():
        while time.monotonic() < stop_at:
            rss.append((round(duration_s - (stop_at - time.monotonic()), 1), round(rss_mb(server.process.pid), 1)))
            time.sleep(1.0)

    before = scrape(server)
    server_cpu_before, client_cpu_before = cpu_seconds(server.process.pid), time.process_time()
    started = time.monotonic()
    threads = [threading.Thread(target=client) for _ in range(clients)] + [threading.Thread(target=sample_rss)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=duration_s + 60)
    wall = time.monotonic() - started
    server_cpu, client_cpu = cpu_seconds(server.process.pid) - server_cpu_before, time.process_time() - client_cpu_before
    after = scrape(server)
    batches = after["vrd_batch_size_count"] - before["vrd_batch_size_count"]
    stage_ms = {
        stage: round(1e3 * (after[f"vrd_stage_seconds_sum/{stage}"] - before[f"vrd_stage_seconds_sum/{stage}"])
                     / max(after[f"vrd_stage_seconds_count/{stage}"] - before[f"vrd_stage_seconds_count/{stage}"], 1), 2)
        for stage in STAGES
    }
    lat = np.asarray(latencies) if latencies else np.full(1, np.nan)
    overhead = lat - np.asarray(server_ms) if server_ms else lat
    rss_values = [v for _, v in rss]
    half = max(1, len(rss_values) // 2)
    return {
        "clients": clients,
        "duration_s": round(wall, 2),
        "statuses": {str(k): v for k, v in sorted(statuses.items())},
        "transport_errors": len(transport_errors),
        "transport_error_samples": transport_errors[:3],
        "ok_per_s": round(statuses[200] / wall, 2),
        "latency_ms_200": {"p50": round(float(np.percentile(lat, 50)), 2), "p99": round(float(np.percentile(lat, 99)), 2)},
        "server_total_ms_p50": round(float(np.median(server_ms)), 2) if server_ms else None,
        "server_total_ms_p99": round(float(np.percentile(server_ms, 99)), 2) if server_ms else None,
        "mean_batch_size": round((after["vrd_batch_size_sum"] - before["vrd_batch_size_sum"]) / max(batches, 1), 2),
        "server_stage_ms_mean": stage_ms,
        "http_overhead_ms_p50": round(float(np.percentile(overhead, 50)), 2),
        # CPU per answered request (503s' cost included): with the clients on the same cores, the cores / (server +
        # client CPU per request) is the most requests per second this machine can answer, batched or not.
        "cpu_ms_per_200": {
            "server": round(1e3 * server_cpu / max(statuses[200], 1), 2),
            "clients": round(1e3 * client_cpu / max(statuses[200], 1), 2),
            "ceiling_req_per_s": round((os.cpu_count() or 1) * statuses[200] / max(server_cpu + client_cpu, 1e-9), 1),
        },
        "server_rss_mb": {
            "start": rss_values[0] if rss_values else None,
            "end": rss_values[-1] if rss_values else None,
            "max": max(rss_values) if rss_values else None,
            "mean_first_half": round(float(np.mean(rss_values[:half])), 1) if rss_values else None,
            "mean_second_half": round(float(np.mean(rss_values[half:] or rss_values)), 1) if rss_values else None,
            "drift_second_half": round(rss_values[-1] - rss_values[half - 1], 1) if rss_values else None,
            "samples": rss,
        },
    }


def graphs_ms_per_scene(phase: dict) -> float:
    """The encoder's and the dream's mean time per served scene in a phase (a batch's time shared by its scenes)."""
    stages = phase["server_stage_ms_mean"]
    return round((stages["encode"] + stages["dream"]) / max(phase["mean_batch_size"], 1.0), 2)


def batching_bound(batched: dict, unbatched: dict) -> dict:
    """What batching could give at most in this run, from the two phases' own figures.

    At the CPU per answer it used in the run (batching's savings at the batch sizes it reached included), the batched
    server can answer no more than its CPU ceiling (the cores over the server's and the clients' CPU per answer), so
    the ceiling over the unbatched server's measured req/s bounds the ratio that run could reach. Batching saves only
    what a batch costs less per scene than a lone request: the graphs' times per scene say how much that was.
    """
    ceiling = batched["cpu_ms_per_200"]["ceiling_req_per_s"]
    return {
        "ratio_ceiling": round(ceiling / max(unbatched["ok_per_s"], 1e-9), 3),
        "graphs_ms_per_scene": {"batched": graphs_ms_per_scene(batched), "unbatched": graphs_ms_per_scene(unbatched)},
        "cpu_ms_per_200": {name: round(phase["cpu_ms_per_200"]["server"] + phase["cpu_ms_per_200"]["clients"], 2)
                           for name, phase in (("batched", batched), ("unbatched", unbatched))},
    }


def scrape(server: Server) -> collections.defaultdict:
    """The server's Prometheus counters, ``name`` or ``name/stage``."""
    import httpx
    from prometheus_client.parser import text_string_to_metric_families

    values = collections.defaultdict(float)
    for family in text_string_to_metric_families(httpx.get(f"{server.url}/metrics", timeout=30).text):
        for sample in family.samples:
            key = sample.name + (f"/{sample.labels['stage']}" if "stage" in sample.labels else "")
            if "le" not in sample.labels:
                values[key] = sample.value
    return values


def warm(server: Server, body: bytes) -> None:
    import httpx

    with httpx.Client(timeout=30) as client:
        for _ in range(5):
            client.post(f"{server.url}/v1/forecast", content=body, headers={"content-type": "application/json"}
                        ).raise_for_status()


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--artifacts", default=None, help="a `vrd export` folder (default: export a random-init VRD)")
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--duration", type=float, default=30.0, help="seconds of load per phase (bounded)")
    parser.add_argument("--agents", type=int, default=64)
    parser.add_argument("--num_worlds", type=int, default=1)
    parser.add_argument("--intra_op_threads", type=int, default=1)
    parser.add_argument("--no-batching", action="store_true", help="serve with --max-batch-size 1")
    parser.add_argument("--compare-batching", action="store_true",
                        help="the same load on a batched and an unbatched server, in this run")
    parser.add_argument("--lone-duration", type=float, default=5.0, help="seconds of the lone-client phase")
    parser.add_argument("--baseline-duration", type=float, default=15.0, help="seconds of the 8-client phase")
    parser.add_argument("--server-args", default="", help="extra `vrd serve` flags, e.g. '--max-queue 16'")
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "bench_http.json"))
    opts = parser.parse_args(argv)
    if not 0 < opts.duration <= 600 or not 1 <= opts.clients <= 64:
        parser.error("--duration must be in (0, 600] s and --clients in 1..64")

    artifacts = opts.artifacts
    if artifacts is None:
        from bench_inference import random_model_artifacts

        artifacts = random_model_artifacts("vrd-bench-http-")

    body = json.dumps(request_body(opts.agents, num_worlds=opts.num_worlds)).encode()
    common = ["--intra-op-threads", str(opts.intra_op_threads), *opts.server_args.split()]
    unbatched = ["--max-batch-size", "1"]
    summary = {
        "benchmark": "POST /v1/forecast, one full joint forecast per request",
        "agents": opts.agents,
        "num_worlds": opts.num_worlds,
        "request_bytes": len(body),
        "intra_op_threads": opts.intra_op_threads,
        "server_args": common,
        "machine": {"cpu_count": os.cpu_count(), "load_avg_1min_at_start": round(os.getloadavg()[0], 2)},
        "phases": {},
    }
    phases = summary["phases"]

    if opts.compare_batching:
        for name, extra in (("batched", []), ("unbatched", unbatched)):
            with Server(artifacts, common + extra) as server:
                warm(server, body)
                phases[name] = run_load(server, body, opts.clients, opts.duration)
        b, u = phases["batched"], phases["unbatched"]
        summary["batching"] = {
            "req_per_s_ratio": round(b["ok_per_s"] / max(u["ok_per_s"], 1e-9), 3),
            "p99_batched_ms": b["latency_ms_200"]["p99"],
            "p99_unbatched_ms": u["latency_ms_200"]["p99"],
            "aim": "ratio >= 1.5 and p99 no worse",
            **batching_bound(b, u),
        }
    else:
        with Server(artifacts, common + (unbatched if opts.no_batching else [])) as server:
            warm(server, body)
            if opts.clients >= 32:
                phases["lone"] = run_load(server, body, 1, opts.lone_duration)
                phases["8_clients"] = run_load(server, body, 8, opts.baseline_duration)
            phases[f"{opts.clients}_clients"] = run_load(server, body, opts.clients, opts.duration)
        if opts.clients >= 32:
            lone, eight, many = phases["lone"], phases["8_clients"], phases[f"{opts.clients}_clients"]
            other = sum(v for k, v in many["statuses"].items() if k not in ("200", "503")) + many["transport_errors"]
            rss = many["server_rss_mb"]
            summary["admission"] = {
                "responses_other_than_200_503": other,
                "p99_200_ms": many["latency_ms_200"]["p99"],
                "lone_p50_ms": lone["latency_ms_200"]["p50"],
                "p99_over_lone_p50": round(many["latency_ms_200"]["p99"] / lone["latency_ms_200"]["p50"], 2),
                "accepted_per_s": many["ok_per_s"],
                "accepted_per_s_8_clients": eight["ok_per_s"],
                "rss_mb_first_half_mean": rss["mean_first_half"],
                "rss_mb_second_half_mean": rss["mean_second_half"],
                "rss_mb_start_end": [rss["start"], rss["end"]],
                "rss_mb_drift_second_half": rss["drift_second_half"],
                "aims": "0 other; p99/lone p50 <= 8; accepted >= 8-client figure; RSS flat",
            }
    summary["machine"]["load_avg_1min_at_end"] = round(os.getloadavg()[0], 2)
    printable = json.loads(json.dumps(summary))
    for phase in printable["phases"].values():
        phase["server_rss_mb"].pop("samples")
    print(json.dumps(printable, indent=2))
    print(f"written to {save_results(summary, opts.out)}")
    return summary


if __name__ == "__main__":
    main()
