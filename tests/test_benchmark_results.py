"""The benchmarks' one JSON writer records the CPU that measured them."""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from results_file import cpu_description, save_results  # noqa: E402

CPUINFO = """processor\t: 0
vendor_id\t: AuthenticAMD
cpu family\t: 25
model\t\t: 17
model name\t: AMD EPYC 9R14
flags\t\t: fpu sse2 avx2 avx512f avx512_vnni avx512_bf16 avx512bw
processor\t: 1
model name\t: AMD EPYC 9R14
flags\t\t: fpu sse2 avx2 avx512f avx512_vnni avx512_bf16 avx512bw
"""


def test_the_cpu_is_read_from_cpuinfo():
    assert cpu_description(CPUINFO) == {"vendor": "AuthenticAMD", "model": "AMD EPYC 9R14", "family": "25",
                                        "model_number": "17",
                                        "flags": ["avx2", "avx512_bf16", "avx512_vnni", "avx512f"]}
    assert cpu_description("") == {"vendor": None, "model": None, "family": None, "model_number": None, "flags": []}


def test_every_saved_result_names_its_cpu(tmp_path):
    path = save_results({"p50_ms": 1.5}, tmp_path / "r.json")
    saved = json.loads(path.read_text())
    assert saved["p50_ms"] == 1.5 and saved["cpu"] == cpu_description()
    kept = json.loads(save_results({"cpu": {"model": "given"}}, tmp_path / "k.json").read_text())
    assert kept["cpu"] == {"model": "given"}


def test_bench_preprocess_saves_its_json_with_the_cpu(tmp_path, monkeypatch, capsys):
    """README: each benchmark saves its JSON with the CPU that ran it; bench_preprocess.py wrote its own file, with
    no ``cpu`` entry (and not atomically). Its measurement is replaced by a fixed figure: only the saving is tested."""
    import bench_preprocess

    measured = {"ms_per_scenario": 12.5}
    monkeypatch.setattr(bench_preprocess, "bench_av2", lambda *args: measured)
    out = tmp_path / "results" / "bench_preprocess.json"
    bench_preprocess.main(["--skip-ind", "--out", str(out)])
    saved = json.loads(out.read_text())
    assert saved["av2"] == measured and saved["cpu"] == cpu_description()
    assert json.loads(capsys.readouterr().out)["av2"] == measured
