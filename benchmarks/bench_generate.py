"""Benchmark of the SUMO-backed generators: AV2 scenarios per second on N worker processes.

Generates ``--num-scenarios`` Argoverse 2-format scenarios (the bar: 2,000 in at most 2 minutes on 2 cores) into a
temporary folder, and reports wall seconds, scenarios per second, and the CPU seconds of this process and all its
children (the workers and the SUMO processes they start), whose ratio to wall time says how busy the cores were.

Run: ``python benchmarks/bench_generate.py [--num-scenarios 2000] [--workers 2]``; prints JSON and writes
``benchmarks/results/generate.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path
from results_file import save_results

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

RESULTS = Path(__file__).resolve().parent / "results"


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-scenarios", type=int, default=2000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    opts = parser.parse_args(argv)

    from datamodules.generate.av2_format import SCENES_PER_RUN, generate_av2_dataset
    from datamodules.generate.sumo_engine import SUMO_VERSION

    work = Path(tempfile.mkdtemp(prefix="bench-generate-"))
    try:
        before = os.times()
        started = time.perf_counter()
        summary = generate_av2_dataset(work, opts.num_scenarios, opts.seed, num_workers=opts.workers, progress=False)
        wall = time.perf_counter() - started
        after = os.times()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    cpu = (after.user - before.user) + (after.system - before.system)
    cpu += (after.children_user - before.children_user) + (after.children_system - before.children_system)
    result = {
        "num_scenarios": opts.num_scenarios,
        "workers": opts.workers,
        "sumo_runs": -(-opts.num_scenarios // SCENES_PER_RUN),
        "wall_s": round(wall, 2),
        "scenarios_per_s": round(opts.num_scenarios / wall, 2),
        "cpu_s": round(cpu, 2),
        "cpu_s_per_scenario": round(cpu / opts.num_scenarios, 4),
        "written": summary["written"],
        "sumo_version": SUMO_VERSION,
        "cpu_count": os.cpu_count(),
        "load_average_1min_at_end": round(os.getloadavg()[0], 2),
        "python": platform.python_version(),
    }
    print(json.dumps(result, indent=2))
    save_results(result, RESULTS / "generate.json")
    return result


if __name__ == "__main__":
    main()
