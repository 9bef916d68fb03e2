"""Featurizing a ``POST /v1/forecast`` body (``serve.featurize_pool.featurize_forecast``) and its parts, one core.

    python benchmarks/bench_featurize.py                        # 16, 64 and 128 agents, ~1 min
    python benchmarks/bench_featurize.py --agents 64 --repeats 500
    python benchmarks/bench_featurize.py --baseline_ref main    # also the code at main, interleaved (before/after)

The bodies are ``benchmarks/bench_http.py``'s ``request_body(N)`` (N agents of 4 s histories, 12 lanes of 153
points; 199 KB at 64 agents), featurized with the AV2 DataModule's default inputs (its map rule, 150 m, lane
boundaries). Each row is a p50 and p99 over ``--repeats`` calls of: the whole ``featurize_forecast``, and its parts
alone on the same body, each as ``featurize_forecast`` calls it: ``validate`` (``ForecastRequest.model_validate_json``
with the model validators, through ``serve.schemas.validate_forecast_json`` where the code has it),
``unique_keys`` (``check_unique_keys``) and ``request_to_scene`` (given the validator's arrays, where it takes
them); each also as CPU time (``time.thread_time``), which a loaded machine moves less than the wall time.

Every code (this checkout and, with ``--baseline_ref``, the files of that ref, exported as ``bench_train.py`` exports
them) runs in a process of its own, each importing its own ``serve``; the parent sends them the same bodies in
rounds of ``--chunk`` calls, round-robin, so that drifts in the machine's load hit both codes alike.

Prints a table and writes ``benchmarks/results/bench_featurize.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from pinning import add_core_option, apply_core_option
from results_file import save_results

REPO = Path(__file__).resolve().parents[1]
PARTS = ("featurize", "validate", "unique_keys", "request_to_scene")
#: The suffix of a part's CPU times (``time.thread_time``): the time its thread ran, which other processes' load
#: moves far less than the wall time (on a loaded machine a call waits for a core, and the wait is no part of it).
CPU = "_cpu"


def default_inputs() -> dict:
    """The AV2 DataModule's default input settings (what a model trained by ``configs/av2.yaml`` serves with), as
    :class:`serve.runtime.InputSettings` keyword arguments."""
    from datamodules.av2_datamodule import Av2DataModule

    datamodule = Av2DataModule("unused")
    return {"num_history_steps": int(datamodule.num_history_steps),
            "observed_history_steps": int(datamodule.observed_history_steps),
            "map_radius_m": float(datamodule.map_radius_m), "map_rule": datamodule.map_rule,
            "include_lane_boundaries": bool(datamodule.include_lane_boundaries),
            "max_polyline_points": int(datamodule.max_polyline_points), "use_map": True}


# --- the worker: one code's featurizing, timed ------------------------------------------------------------------
def part_functions(raw: bytes, inputs: dict) -> dict:
    """The four timed calls on body ``raw``, with the code this process imported; checks that it is featurized."""
    from serve import schemas
    from serve.featurize import request_to_scene
    from serve.featurize_pool import Featurized, RequestLimits, check_unique_keys, featurize_forecast
    from serve.runtime import InputSettings

    settings = InputSettings(**inputs)
    limits = RequestLimits(settings, horizon_s=6.0, horizon_steps=60, num_targets=6, max_agents=1024,
                           max_polylines=1024, queue_timeout_ms=float("inf"))
    first = featurize_forecast(raw, time.monotonic(), limits)
    if not isinstance(first, Featurized):  # a refusal is not what is being measured
        raise SystemExit(f"the body was refused: {first}")
    # Each part as featurize_forecast calls it: code since validate_forecast_json hands the validator's arrays on.
    handed_on = hasattr(schemas, "validate_forecast_json")

    def validate():
        return schemas.validate_forecast_json(raw) if handed_on else (schemas.ForecastRequest.model_validate_json(raw),)

    body, *histories = validate()

    def scene():
        given = {"histories": histories[0]} if handed_on else {}
        return request_to_scene(body, settings, max_polylines=limits.max_polylines, **given)

    return {"featurize": lambda: featurize_forecast(raw, time.monotonic(), limits), "validate": validate,
            "unique_keys": lambda: check_unique_keys(raw, body), "request_to_scene": scene}


def worker(opts) -> None:
    """Answer each line ``{"body": path, "repeats": n}`` on stdin with one line of the parts' times (ms)."""
    inputs = json.loads(opts.inputs)
    functions = {}
    for line in sys.stdin:
        ask = json.loads(line)
        if ask["body"] not in functions:
            functions[ask["body"]] = part_functions(Path(ask["body"]).read_bytes(), inputs)
        samples = {f"{part}{clock}": [] for part in PARTS for clock in ("", CPU)}
        for _ in range(ask["repeats"]):
            for part, fn in functions[ask["body"]].items():
                t0, c0 = time.perf_counter(), time.thread_time()
                fn()
                c1, t1 = time.thread_time(), time.perf_counter()
                samples[part].append((t1 - t0) * 1e3)
                samples[part + CPU].append((c1 - c0) * 1e3)
        print(json.dumps(samples), flush=True)


class Worker:
    """A worker process running the code under ``code_root``."""

    def __init__(self, code_root: Path, inputs: dict, core: int | None):
        command = [sys.executable, str(Path(__file__).resolve()), "--worker", "--inputs", json.dumps(inputs)]
        command += [] if core is None else ["--core", str(core)]
        self.process = subprocess.Popen(command, cwd=code_root, env={**os.environ, "PYTHONPATH": str(code_root)},
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def time(self, body: Path, repeats: int) -> dict:
        self.process.stdin.write(json.dumps({"body": str(body), "repeats": repeats}) + "\n")
        self.process.stdin.flush()
        line = self.process.stdout.readline()
        if not line:
            raise SystemExit(f"a worker exited (rc {self.process.wait()}); its error is above")
        return json.loads(line)

    def close(self) -> None:
        self.process.stdin.close()
        self.process.wait(timeout=60)


# --- the parent ---------------------------------------------------------------------------------------------------
def percentiles(samples_ms: list[float]) -> dict:
    a = np.asarray(samples_ms)
    return {"p50_ms": round(float(np.percentile(a, 50)), 3), "p99_ms": round(float(np.percentile(a, 99)), 3),
            "n": len(a)}


def measure(workers: dict, bodies: dict, repeats: int, chunk: int, warmup: int) -> list[dict]:
    """Every (code, agents) timed ``repeats`` times, in rounds of ``chunk`` calls, round-robin over both."""
    samples = {(code, agents): {} for code in workers for agents in bodies}
    for agents, path in bodies.items():
        for w in workers.values():
            w.time(path, warmup)
    done = 0
    while done < repeats:
        n = min(chunk, repeats - done)
        for agents, path in bodies.items():
            for code, w in workers.items():
                for part, times in w.time(path, n).items():
                    samples[(code, agents)].setdefault(part, []).extend(times)
        done += n
    rows = []
    for (code, agents), parts in samples.items():
        rows.append({"code": code, "agents": agents, "body_bytes": bodies[agents].stat().st_size,
                     **{part: percentiles(times) for part, times in parts.items()}})
    return rows


def table(rows: list[dict]) -> str:
    """Per code and body: each part's wall p50 / p99 and CPU p50 (ms)."""
    lines = ["| code | agents | body KB | " + " | ".join(f"{part} p50 / p99 (CPU p50) ms" for part in PARTS) + " |",
             "|---|---|---|" + "---|" * len(PARTS)]
    for r in sorted(rows, key=lambda r: (r["agents"], r["code"] != "current")):
        lines.append(f"| {r['code']} | {r['agents']} | {r['body_bytes'] / 1e3:.0f} | " + " | ".join(
            f"{r[p]['p50_ms']:.2f} / {r[p]['p99_ms']:.2f} ({r[p + CPU]['p50_ms']:.2f})" for p in PARTS) + " |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agents", type=int, nargs="+", default=[16, 64, 128])
    parser.add_argument("--repeats", type=int, default=200, help="timed calls of each part per code and body")
    parser.add_argument("--chunk", type=int, default=10, help="calls per round of the round-robin")
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--baseline_ref", default=None,
                        help="also time the code at this git ref in the same run, interleaved (before/after)")
    add_core_option(parser)
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "bench_featurize.json"))
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--inputs", default=None, help=argparse.SUPPRESS)
    opts = parser.parse_args(argv)
    apply_core_option(opts)
    if opts.worker:
        worker(opts)
        return {}

    from bench_http import request_body
    from bench_train import export_ref

    started = time.perf_counter()
    inputs = default_inputs()
    with tempfile.TemporaryDirectory(prefix="vrd-bench-featurize-") as tmp:
        bodies = {}
        for agents in opts.agents:
            bodies[agents] = Path(tmp) / f"body-{agents}.json"
            bodies[agents].write_bytes(json.dumps(request_body(agents)).encode())
        codes, commits = {"current": REPO}, {}
        if opts.baseline_ref:
            codes[opts.baseline_ref] = Path(tmp) / "baseline"
            commits[opts.baseline_ref] = export_ref(opts.baseline_ref, codes[opts.baseline_ref])
        workers = {code: Worker(root, inputs, opts.core) for code, root in codes.items()}
        try:
            rows = measure(workers, bodies, opts.repeats, opts.chunk, opts.warmup)
        finally:
            for w in workers.values():
                w.close()
    summary = {
        "benchmark": "serve.featurize_pool.featurize_forecast of bench_http.request_body(N) and its parts, one "
                     "process per code, interleaved",
        "inputs": inputs, "repeats": opts.repeats, "chunk": opts.chunk, "baseline_commits": commits, "rows": rows,
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "core": opts.core, "load_avg_1min_at_end": os.getloadavg()[0]},
        "seconds": round(time.perf_counter() - started, 1),
    }
    out = save_results(summary, opts.out)
    print(table(rows))
    print(f"load average {os.getloadavg()[0]:.1f}; {summary['seconds']} s; written to {out}")
    return summary


if __name__ == "__main__":
    main()
