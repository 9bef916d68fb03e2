"""The `vrd` command line as a user runs it: subcommands, the baseline's metrics file, fit/test on each dataset."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"


def vrd(*args: str, cwd: Path | None = None, timeout: int = 600) -> subprocess.CompletedProcess:
    """Run ``vrd`` in a fresh interpreter, as the console script does."""
    return subprocess.run(
        [sys.executable, "-c", "from vrd_lightning.cli import main; main()", *args],
        cwd=cwd or REPO, capture_output=True, text=True, timeout=timeout,
    )


def test_help_lists_every_subcommand():
    result = vrd("--help")
    assert result.returncode == 0
    for name in ("fit", "validate", "test", "predict", "generate", "demo", "plot", "export", "serve"):
        assert f"  {name} " in result.stdout


def test_unknown_subcommand_fails_clearly():
    result = vrd("tarin")
    assert result.returncode == 2 and "unknown subcommand 'tarin'" in result.stderr


def test_constant_velocity_metrics_file(generated_av2_root, tmp_path):
    out = tmp_path / "m.json"
    result = vrd(
        "test", "--config", str(CONFIGS / "av2.yaml"), "--model=ConstantVelocity",
        "--data.data_root", str(generated_av2_root), "--data.num_workers", "0",
        "--data.cache_dir", str(tmp_path / "cache"), "--metrics_out", str(out),
    )
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = json.loads(out.read_text())
    assert set(metrics) == {
        "minADE1_3s", "minFDE1_3s", "actorMR1_3s", "minADE1_6s", "minFDE1_6s", "actorMR1_6s",
        "num_scenarios", "num_scored_agents",
        "overlapRate1_3s", "overlapRate1_6s", "offRoadRate1_3s", "offRoadRate1_6s",
    }
    assert 0 <= metrics["overlapRate1_3s"] <= metrics["overlapRate1_6s"] <= 1
    assert 0 <= metrics["offRoadRate1_3s"] <= metrics["offRoadRate1_6s"] <= 1
    assert metrics["num_scenarios"] > 0 and metrics["num_scored_agents"] >= metrics["num_scenarios"]
    assert 0 < metrics["minADE1_3s"] < metrics["minADE1_6s"] < metrics["minFDE1_6s"]
    assert 0 <= metrics["actorMR1_3s"] <= metrics["actorMR1_6s"] <= 1
    # The file's numbers, not only their order: av2's metric functions on constant velocity from the parquets.
    for name, value in constant_velocity_by_av2(generated_av2_root / "val").items():
        assert metrics[name] == pytest.approx(value, rel=1e-5), name


def constant_velocity_by_av2(split: Path) -> dict[str, float]:
    """minADE1, minFDE1 and actorMR1 at 3 s and 6 s of constant velocity on every scene of ``split``, by av2's own
    loader and metric functions (tests/test_metrics.py), scene means as `vrd test` reports them."""
    from test_metrics import av2_reference, constant_velocity_from_parquet

    scenes = [constant_velocity_from_parquet(folder) for folder in sorted(p for p in split.iterdir() if p.is_dir())]
    out = {}
    for steps, label in ((30, "3s"), (60, "6s")):
        refs = [av2_reference(forecast[None], truth[None], np.ones((1, len(truth)), bool), steps)
                for forecast, truth in scenes if len(truth)]  # fmt: skip
        out[f"minADE1_{label}"] = float(np.mean([r["minADE"] for r in refs]))
        out[f"minFDE1_{label}"] = float(np.mean([r["minFDE"] for r in refs]))
        out[f"actorMR1_{label}"] = sum(r["actorMR"] * r["agents"] for r in refs) / sum(r["agents"] for r in refs)
    return out


def test_test_refuses_a_split_without_ground_truth(generated_av2_root, tmp_path):
    result = vrd(
        "test", "--config", str(CONFIGS / "av2.yaml"), "--model=ConstantVelocity",
        "--data.data_root", str(generated_av2_root), "--data.test_split", "test", "--data.num_workers", "0",
        "--data.cache_dir", str(tmp_path / "cache"),
    )
    # One line naming the settings and the command (it was a ValueError traceback saying `TrainerFn.TESTING`).
    assert result.returncode == 2, result.stderr[-2000:]
    assert result.stderr.strip().splitlines()[-1] == (
        "vrd test: error: --data.test_split and --data.predict_split are 'test', a split without ground-truth "
        "futures, so `vrd test` cannot score it: choose a split with ground truth (e.g. --data.test_split val) or use "
        "`vrd predict`")


@pytest.mark.parametrize("dataset", ["av2", "ind"])
def test_fast_dev_run_fit_and_test_with_one_model_config(dataset, generated_av2_root, generated_ind_root, tmp_path):
    """The same model config trains on either dataset: only `--data` changes."""
    root = generated_av2_root if dataset == "av2" else generated_ind_root
    data = "Av2DataModule" if dataset == "av2" else "InDDataModule"
    common = [
        "--config", str(CONFIGS / "av2.yaml"), f"--data={data}", "--data.data_root", str(root),
        "--data.num_workers", "0", "--data.batch_size", "2", "--data.cache_dir", str(tmp_path / "cache"),
        "--model.hidden_dim", "32", "--model.model_dt_s", "0.5", "--trainer.default_root_dir", str(tmp_path / "runs"),
    ]
    if dataset == "ind":
        common += ["--data.test_split", "test", "--data.window_stride_s", "4.0"]
    fit = vrd("fit", *common, "--trainer.fast_dev_run", "2")
    assert fit.returncode == 0, fit.stderr[-3000:]
    out = tmp_path / "m.json"
    test = vrd("test", *common, "--trainer.fast_dev_run", "1", "--metrics_out", str(out))
    assert test.returncode == 0, test.stderr[-3000:]
    metrics = json.loads(out.read_text())
    # fast_dev_run 1 tests one batch of --data.batch_size 2, from a split of more scenes: AV2's val folders, or
    # inD's test time block (10 % of the 200 s recording: 20 s) of 11 s windows every 4 s: 3 windows.
    available = (sum(1 for p in (root / "val").iterdir() if p.is_dir()) if dataset == "av2"
                 else int((200.0 * 0.1 - 11.0) / 4.0) + 1)  # fmt: skip
    assert metrics["num_scenarios"] == min(available, 2)
    for key in ("minADE1_6s", "minFDE1_6s", "actorMR1_6s", "avgMinFDE6_6s"):
        assert key in metrics
    assert metrics["avgMinFDE6_6s"] <= metrics["minFDE1_6s"] + 1e-9


def test_predict_writes_an_av2_submission(generated_av2_root, tmp_path):
    from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

    common = [
        "--config", str(CONFIGS / "av2.yaml"), "--data.data_root", str(generated_av2_root),
        "--data.num_workers", "0", "--data.batch_size", "4", "--data.cache_dir", str(tmp_path / "cache"),
        "--model.hidden_dim", "32", "--model.model_dt_s", "0.5", "--trainer.default_root_dir", str(tmp_path / "runs"),
    ]
    fit = vrd("fit", *common, "--trainer.max_steps", "1", "--trainer.limit_val_batches", "1")
    assert fit.returncode == 0, fit.stderr[-3000:]
    checkpoint = next((tmp_path / "runs").rglob("last.ckpt"))
    out = tmp_path / "submission.parquet"
    predict = vrd(
        "predict", *common, "--ckpt_path", str(checkpoint), "--predict_num_worlds", "6",
        "--predictions_out", str(out),
    )
    assert predict.returncode == 0, predict.stderr[-3000:]
    submission = ChallengeSubmission.from_parquet(out)
    test_ids = sorted(p.name for p in (generated_av2_root / "test").iterdir() if p.is_dir())
    assert sorted(submission.predictions) == test_ids
    for scenario_id, (probabilities, tracks) in submission.predictions.items():
        assert probabilities.shape == (6,) and abs(probabilities.sum() - 1) < 1e-6
        # The tracks the challenge scores, by av2's loader: scored and focal tracks observed at the present.
        assert sorted(tracks) == challenge_tracks(generated_av2_root / "test" / scenario_id), scenario_id
        assert all(t.shape == (6, 60, 2) for t in tracks.values())
        assert all(np.isfinite(t).all() for t in tracks.values())


def challenge_tracks(folder: Path) -> list[str]:
    """The ids of the scenario's scored and focal tracks observed at the present (step 49), by av2's own loader."""
    from av2.datasets.motion_forecasting.data_schema import TrackCategory
    from av2.datasets.motion_forecasting.scenario_serialization import load_argoverse_scenario_parquet

    scenario = load_argoverse_scenario_parquet(folder / f"scenario_{folder.name}.parquet")
    return sorted(t.track_id for t in scenario.tracks
                  if t.category in (TrackCategory.SCORED_TRACK, TrackCategory.FOCAL_TRACK)
                  and any(s.timestep == 49 for s in t.object_states))  # fmt: skip


def test_a_checkpoint_describes_its_model_and_data(generated_av2_root, tmp_path):
    """`vrd test --ckpt_path` with no `--config`: both classes and their settings come from the checkpoint, flags
    override it (with a warning when the model would see other inputs), and a generic `--config` does not."""
    import lightning
    import torch

    from vrd_lightning.module import VRD

    module = VRD(hidden_dim=16, history_stride=2, model_dt_s=0.5)
    checkpoint = tmp_path / "vrd.ckpt"
    torch.save(
        {
            "state_dict": module.state_dict(),
            "hyper_parameters": {"_class_path": "vrd_lightning.module.VRD", **dict(module.hparams)},
            "datamodule_hyper_parameters": {
                "_class_path": "datamodules.av2_datamodule.Av2DataModule", "data_root": "elsewhere",
                "map_radius_m": 80.0, "include_lane_boundaries": False, "eval_batch_size": 4,
            },
            "pytorch-lightning_version": lightning.__version__,
        },
        checkpoint,
    )
    common = [
        "--ckpt_path", str(checkpoint), "--data.data_root", str(generated_av2_root),
        "--data.cache_dir", str(tmp_path / "cache"), "--data.preprocess_workers", "1", "--data.num_workers", "0",
        "--trainer.logger", "false",
        "--trainer.limit_test_batches", "1", "--trainer.default_root_dir", str(tmp_path),
    ]
    overridden = vrd("test", *common, "--data.map_radius_m", "60", "--metrics_out", str(tmp_path / "a.json"))
    assert overridden.returncode == 0, overridden.stderr[-3000:]
    assert "data.map_radius_m is 60.0 here but 80.0 in the checkpoint" in overridden.stderr
    # av2.yaml says hidden_dim 128 and boundaries on by default: the checkpoint's 16 and its data settings win.
    generic = vrd("test", "--config", str(CONFIGS / "av2.yaml"), *common, "--metrics_out", str(tmp_path / "b.json"))
    assert generic.returncode == 0, generic.stderr[-3000:]
    assert "in the checkpoint" not in generic.stderr
    radius_80 = json.loads((tmp_path / "b.json").read_text())
    radius_60 = json.loads((tmp_path / "a.json").read_text())
    num_val = sum(1 for p in (generated_av2_root / "val").iterdir() if p.is_dir())
    assert radius_80["num_scenarios"] == radius_60["num_scenarios"] == min(num_val, 4)  # one batch of at most 4
    assert radius_80["minFDE1_6s"] != radius_60["minFDE1_6s"]  # the map the model saw did change


def shipped_config(name: str) -> dict:
    import yaml

    return yaml.safe_load((CONFIGS / name).read_text())


def model_args(config: dict) -> dict:
    return config["model"]["init_args"]


def test_readme_configs_are_what_it_says():
    """README's "Configs" bullet and the demo's budgets: the paper's setup in configs/av2.yaml and configs/ind.yaml,
    the six ablation overlays, the 3 s horizons, the mixture's datasets and the demo's two configs."""
    for name in ("av2.yaml", "ind.yaml"):  # T = 2, dt = 0.1 s, 70 epochs
        config = shipped_config(name)
        assert (model_args(config)["sequence_length"], model_args(config)["model_dt_s"]) == (2, 0.1), name
        assert config["trainer"]["max_epochs"] == 70, name
    # README's `vrd test --ckpt_path runs/av2/lightning_logs/version_0/checkpoints/last.ckpt`: Lightning's default
    # logger writes under <default_root_dir>/lightning_logs/version_N
    assert shipped_config("av2.yaml")["trainer"]["default_root_dir"] == "runs/av2"
    assert "logger" not in shipped_config("av2.yaml")["trainer"]
    ablations = sorted(path.name for path in (CONFIGS / "ablation").glob("*.yaml"))
    assert ablations == [f"T{t}_dt{dt}.yaml" for t in (2, 4) for dt in ("0.1", "0.2", "0.5")]
    for name in ablations:  # 30 epochs, validated on a fixed subset of 7,500 scenes
        overlay = shipped_config(f"ablation/{name}")
        steps, dt = name[1:-len(".yaml")].split("_dt")
        assert (model_args(overlay)["sequence_length"], model_args(overlay)["model_dt_s"]) == (int(steps), float(dt))
        assert overlay["trainer"]["max_epochs"] == 30 and overlay["data"]["init_args"]["limit_eval_scenarios"] == 7500
    for name in ("interaction_cases.yaml", "horizon_3s.yaml"):  # the 3 s horizon, in the model and in the data
        config = shipped_config(name)
        assert model_args(config)["horizon_s"] == config["data"]["init_args"]["horizon_s"] == 3.0, name
    assert model_args(shipped_config("open_loop_only.yaml"))["schedule"] == "open_loop_only"
    mixture = shipped_config("mixed.yaml")["data"]["init_args"]["datasets"]
    assert sorted(d["class_path"] for d in mixture.values()) == [
        "datamodules.av2_datamodule.Av2DataModule", "datamodules.ind_datamodule.InDDataModule"]
    demo, demo_fit = shipped_config("demo.yaml"), shipped_config("demo_fit.yaml")
    assert (demo["fit_config"], demo["num_scenarios"], demo["torch_threads"]) == ("configs/demo_fit.yaml", 1200, 2)
    assert (demo["control_max_epochs"], demo["control_max_minutes"]) == (6, 1.5)  # the control: 6 epochs, 1.5 min
    assert demo_fit["data"]["init_args"]["data_root"] == "data/demo_av2"
    assert (demo_fit["trainer"]["max_epochs"], model_args(demo_fit)["model_dt_s"]) == (46, 0.5)
    assert demo_fit["trainer"]["max_time"] == "00:00:15:00"  # 15 min for VRD
    # README's `vrd export --ckpt_path runs/demo/vrd/checkpoints/last.ckpt`: with no logger, Lightning's checkpoints
    # go to <default_root_dir>/checkpoints
    assert (demo_fit["trainer"]["default_root_dir"], demo_fit["trainer"]["logger"]) == ("runs/demo/vrd", False)


def test_the_demos_split_and_step_count_are_readmes():
    """README: the demo's 1,200 scenarios give a ``val`` split of 180 scenarios, and VRD's 46 epochs are 2,438 steps
    (the control's 6 epochs, 318): 840 training scenes in batches of 16 are 53 steps an epoch."""
    import math
    from collections import Counter

    from datamodules.generate.av2_format import assign_splits

    demo, demo_fit = shipped_config("demo.yaml"), shipped_config("demo_fit.yaml")
    splits = Counter(assign_splits(demo["num_scenarios"], demo["seed"]))
    assert splits == {"train": 840, "val": 180, "test": 180}
    steps_per_epoch = math.ceil(splits["train"] / demo_fit["data"]["init_args"]["batch_size"])
    assert demo_fit["trainer"]["max_epochs"] * steps_per_epoch == 2438
    assert demo["control_max_epochs"] * steps_per_epoch == 318


def user_docs_text() -> str:
    """README and the pages under ``docs/`` it links to, one after the other: what a user reads."""
    return "\n\n".join(path.read_text() for path in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))])


def readme_command_lines() -> list[str]:
    """Every command README and the pages of ``docs/`` give to run: their bash blocks' commands, and their inline
    ``vrd generate ... --out``, ``vrd demo --config``, ``python benchmarks/...`` and ``python -m serve.examples`` spans
    (optional flags in brackets taken as given, the placeholders N and S as numbers). Spans that only name a command or a flag in
    prose (``vrd test --model=ConstantVelocity``, ``vrd export --precision fp32|int8|bf16``) are not commands."""
    import re

    readme = user_docs_text()
    lines = []
    for block in re.findall(r"```bash\n(.*?)```", readme, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            for command in line.split("  #")[0].split("&&"):
                if command.strip().startswith(("vrd ", "python ", "VRD_")):
                    lines.append(command.strip())
    spans = re.findall(r"`(?:/usr/bin/time -v )?((?:vrd generate \w+ --out|vrd demo --|python benchmarks/|python -m serve)"
                       r"[^`]*)`", readme)
    lines += [s.replace("[", "").replace("]", "") for s in spans if "..." not in s]
    # the flags of bench_http.py's runs in its two tables, each row's first cell ("the same run, `--max-batch-size
    # 1`": the flag of the unbatched `vrd serve` that --compare-batching starts)
    for header in ("| run (defaults unless given) |", "| extra flags |"):
        rows = readme[readme.index(header):].split("\n\n")[0].splitlines()[2:]
        for row in rows:
            first = row.split("|")[1]
            command = "vrd serve --artifacts DIR" if first.strip().startswith("the same run") else "python benchmarks/bench_http.py"
            lines += [f"{command} {flags}" for flags in re.findall(r"`(--[^`]*)`", first)]
    return sorted({re.sub(r"\b[NS]\b", lambda m: {"N": "2", "S": "0"}[m.group()], line) for line in lines})


class Parsed(BaseException):
    """Raised once a command's argparse parser has read its arguments: the command parses, and nothing runs."""


#: README's checkpoints in its commands; a real one stands in for them, since `vrd` reads a checkpoint's settings
#: before it parses the rest.
README_CHECKPOINTS = ("CKPT", "runs/av2/lightning_logs/version_0/checkpoints/last.ckpt")


@pytest.mark.parametrize("line", readme_command_lines())
def test_every_command_line_in_readme_parses(line, export_checkpoint, monkeypatch, tmp_path, capsys):
    """README's commands parse: each flag exists and takes the value given, and each config file named exists. The
    Lightning subcommands (``vrd fit|validate|test|predict``) parse with ``--print_config``, which runs nothing."""
    import argparse
    import importlib
    import runpy
    import shlex

    words = shlex.split(line)
    for word in words:
        if word.endswith(".yaml"):
            assert (REPO / word).is_file(), f"{line}: {word} does not exist"
    if words[0].startswith("VRD_ARTIFACTS="):  # VRD_ARTIFACTS=DIR uvicorn serve.app:create_app --factory ...
        module, _, factory = words[words.index("uvicorn") + 1].partition(":")
        assert callable(getattr(importlib.import_module(module), factory)) and "--factory" in words
        return
    if words[:3] == ["python", "-m", "pytest"]:
        assert (REPO / words[-1]).is_dir()
        return
    if words[0] == "vrd" and words[1] in ("fit", "validate", "test", "predict"):
        monkeypatch.chdir(REPO)  # its config paths are the repository's; --print_config writes nothing
        from vrd_lightning.cli import main

        with pytest.raises(SystemExit) as printed:
            main([str(export_checkpoint) if w in README_CHECKPOINTS else w for w in words[1:]] + ["--print_config"])
        assert printed.value.code == 0, capsys.readouterr().err[-2000:]
        return
    original = argparse.ArgumentParser.parse_args

    def parse_then_stop(self, args=None, namespace=None):
        raise Parsed(original(self, args, namespace))

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_then_stop)
    monkeypatch.syspath_prepend(str(REPO / "benchmarks"))
    if "--server-args" in words:  # bench_http.py passes them to `vrd serve`
        from serve.__main__ import main as serve_main

        with pytest.raises(Parsed):
            serve_main(["--artifacts", "DIR", *shlex.split(words[words.index("--server-args") + 1])])
    for word in words:  # config files are read after parsing, from the repository's root (README's cwd)
        if word.endswith(".yaml"):
            words[words.index(word)] = str(REPO / word)
    monkeypatch.chdir(tmp_path)  # relative output folders are judged (not written) here, not in the repository
    with pytest.raises(Parsed):
        if words[0] == "vrd":
            from vrd_lightning.cli import main

            main(words[1:])
        elif words[:2] == ["python", "-m"]:
            monkeypatch.setattr(sys, "argv", [words[2], *words[3:]])
            runpy.run_module(words[2], run_name="__main__")
        else:
            assert words[0] == "python" and (REPO / words[1]).is_file(), line
            monkeypatch.setattr(sys, "argv", words[1:])
            runpy.run_path(str(REPO / words[1]), run_name="__main__")


def test_every_config_file_readme_names_exists():
    """The config files README names anywhere (``configs/ablation/T{2,4}_dt{0.1,0.2,0.5}.yaml`` expanded)."""
    import itertools
    import re

    readme = user_docs_text()
    named = set()
    for path in re.findall(r"configs/[\w/.{},-]+?\.yaml", readme):
        parts = re.split(r"\{([^}]*)\}", path)
        choices = [[part] if i % 2 == 0 else part.split(",") for i, part in enumerate(parts)]
        named |= {"".join(pick) for pick in itertools.product(*choices)}
    assert len(named) >= 18 and "configs/ablation/T4_dt0.5.yaml" in named
    assert [path for path in sorted(named) if not (REPO / path).is_file()] == []


def test_every_file_of_the_repository_readme_names_exists():
    """README and docs/ point to code, tests and scripts by path (the model table's modules, "tests/test_x.py shows
    it", the benchmarks): each is a file or folder of the repository, so a file moved or renamed is found here. A path
    spelt as a pattern (``av2_*.py``, ``T{2,4}_...``) is left to the test above, and ``benchmarks/results/``, which
    the scripts write, is not in the repository."""
    import re

    named = {match.group(1) for match in re.finditer(
        r"(?<![\w/.])((?:vrd_lightning|datamodules|serve|benchmarks|tests|configs|docs|\.ci)/[\w/.-]*\w)(?![\w{*])",
        user_docs_text())}
    named = {path for path in named if not path.startswith("benchmarks/results")}
    assert len(named) >= 60 and {"vrd_lightning/model/rssm.py", "tests/test_resume.py", ".ci/run"} <= named
    assert [path for path in sorted(named) if not (REPO / path).exists()] == []
    # and the tests they cite by name (`test_sigterm_drains_admitted_requests_and_exits_0` runs a real uvicorn)
    tests = "\n".join(path.read_text() for path in (REPO / "tests").glob("test_*.py"))
    cited = set(re.findall(r"`(test_\w+)`", user_docs_text()))
    assert cited and [name for name in sorted(cited) if f"def {name}(" not in tests] == []


# --- vrd predict --predictions_out: the file against the forecasts computed in-process ---------------------------
def _predict_in_process(checkpoint: Path, tmp_path: Path, *flags: str) -> None:
    """`vrd predict --ckpt_path checkpoint` in this process, 3 worlds, no logger or progress bar."""
    from vrd_lightning.cli import main as vrd_main

    vrd_main(["predict", "--ckpt_path", str(checkpoint), "--data.cache_dir", str(tmp_path / "cache"),
              "--data.num_workers", "0", "--data.preprocess_workers", "1", "--trainer.logger", "false",
              "--trainer.enable_progress_bar", "false", "--trainer.default_root_dir", str(tmp_path / "run"),
              "--predict_num_worlds", "3", *flags])  # fmt: skip


def _reference_forecasts(checkpoint: Path, tmp_path: Path, num_scenes: int) -> dict:
    """``{scenario_id: (track_ids, scored, trajectories (K, A, H, 2), probabilities (K,))}`` of the first
    ``num_scenes`` scenes of the checkpoint's predict split: its DataModule and model rebuilt from the checkpoint,
    ``predict_step`` on each scene alone (no Trainer, no writer), worlds most probable first."""
    import torch

    from datamodules.batch import SceneBatch
    from vrd_lightning.checkpoint_config import load_datamodule, load_vrd_module

    # The scenes vrd predict cached (the same settings): the reference reads them without extracting them again.
    datamodule = load_datamodule(checkpoint, cache_dir=str(tmp_path / "cache"), preprocess_workers=1)
    dataset = datamodule.dataset(datamodule.splits["predict"], evaluation=True)
    module = load_vrd_module(checkpoint).eval()
    module.predict_num_worlds = 3
    out = {}
    for index in range(min(num_scenes, len(dataset))):
        batch = SceneBatch.collate([dataset[index]])
        with torch.no_grad():
            predicted = module.predict_step(batch, 0)
        order = np.argsort(-predicted["probabilities"][0].numpy(), kind="stable")
        tracks = list(batch.track_ids[0])
        out[batch.scenario_id[0]] = (tracks, batch.scored_mask[0, : len(tracks)].numpy(),
                                     predicted["trajectories"][0, order, : len(tracks)].numpy(),
                                     predicted["probabilities"][0, order].numpy())  # fmt: skip
    return out


def _small_checkpoint(path: Path, data: dict, **model) -> Path:
    """A random-init VRD (hidden_dim 16, dt 0.5 s, ``model`` settings) saved as `vrd fit` saves it with ``data``."""
    import lightning
    import torch

    from vrd_lightning.module import VRD

    torch.manual_seed(0)
    module = VRD(hidden_dim=16, model_dt_s=0.5, **model)
    torch.save({"state_dict": module.state_dict(),
                "hyper_parameters": {"_class_path": "vrd_lightning.module.VRD", **dict(module.hparams)},
                "datamodule_hyper_parameters": data,
                "pytorch-lightning_version": lightning.__version__}, path)  # fmt: skip
    return path


def _read_forecast_file(path: Path) -> tuple[dict, list[dict]]:
    """(description, rows) of a forecast table, read with pyarrow or json alone (not the project's reader)."""
    import json

    if path.suffix == ".jsonl":
        lines = path.read_text().splitlines()
        return json.loads(lines[0])["vrd_forecasts"], [json.loads(line) for line in lines[1:]]
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    return json.loads(table.schema.metadata[b"vrd_forecasts"]), table.to_pylist()


@pytest.mark.parametrize("data, path, asked, written", [
    ("av2", "out.parquet", None, "av2"),
    ("av2", "out.csv", None, "av2"),  # AV2 6 s forecasts: the submission whatever the suffix ...
    ("av2", "out", None, "av2"),
    ("av2", "out.jsonl", None, "jsonl"),  # ... but .jsonl
    ("av2", "out.parquet", "parquet", "parquet"),  # any model's with --predictions_format parquet|jsonl
    ("av2", "out.parquet", "jsonl", "jsonl"),
    ("av2 3 s", "out.parquet", None, "parquet"),  # another horizon: the table, in the suffix's container
    ("av2 3 s", "out.jsonl", None, "jsonl"),
    ("ind", "out.parquet", None, "parquet"),
    ("ind", "out.JSONL", None, "jsonl"),
])  # fmt: skip
def test_the_predictions_format_is_docs_rule(data, path, asked, written):
    """docs/cli.md: ``--predictions_out`` of AV2 6 s forecasts is the Argoverse 2 submission whatever the suffix, but
    ``.jsonl``; the forecasts of any other model, or any model's with ``--predictions_format parquet|jsonl``, are a
    forecast table in the container the suffix names (another suffix: one line, ``tests/test_bad_input_cli.py``)."""
    from datamodules.av2_datamodule import Av2DataModule
    from datamodules.ind_datamodule import InDDataModule
    from vrd_lightning.submission import predictions_format

    datamodule = {"av2": lambda: Av2DataModule("unused"), "av2 3 s": lambda: Av2DataModule("unused", horizon_s=3.0),
                  "ind": lambda: InDDataModule("unused")}[data]()
    assert predictions_format(path, asked, datamodule) == written


@pytest.mark.parametrize("suffix", [".jsonl", ".parquet"])
def test_predict_writes_a_3s_ind_models_forecasts_as_a_self_describing_table(suffix, generated_ind_root, tmp_path):
    """An inD model of a 3 s horizon had no file it could write (--predictions_out was the AV2 submission only:
    "needs 6 s forecasts"). Its forecasts are a table of one row per scene, track, world and step, with the
    checkpoint's horizon and step; each row is what the checkpoint's model forecasts for that scene in-process."""
    data = {"_class_path": "datamodules.ind_datamodule.InDDataModule", "data_root": str(generated_ind_root),
            "horizon_s": 3.0, "window_stride_s": 8.0, "eval_batch_size": 2}
    checkpoint = _small_checkpoint(tmp_path / "ind.ckpt", data, horizon_s=3.0)
    out = tmp_path / f"forecasts{suffix}"
    _predict_in_process(checkpoint, tmp_path, "--trainer.limit_predict_batches", "1", "--predictions_out", str(out))
    description, rows = _read_forecast_file(out)
    assert {key: description[key] for key in ("horizon_s", "model_horizon_s", "model_dt_s", "num_worlds", "step_s",
                                              "frame", "data", "ckpt_path")} == {
        "horizon_s": 3.0, "model_horizon_s": 3.0, "model_dt_s": 0.5, "num_worlds": 3, "step_s": 0.1,
        "frame": "dataset", "data": "datamodules.ind_datamodule.InDDataModule", "ckpt_path": str(checkpoint)}
    reference = _reference_forecasts(checkpoint, tmp_path, num_scenes=2)  # one predict batch: eval_batch_size 2
    assert sorted({row["scenario_id"] for row in rows}) == sorted(reference)
    expected_rows = sum(len(tracks) * 3 * 30 for tracks, *_ in reference.values())
    assert len(rows) == expected_rows
    for row in rows:
        tracks, scored, trajectories, probabilities = reference[row["scenario_id"]]
        agent, world, step = tracks.index(row["track_id"]), row["world"], row["step"]
        assert row["scored"] == bool(scored[agent])
        assert row["time_s"] == pytest.approx(step * 0.1, abs=1e-9)
        assert row["probability"] == pytest.approx(probabilities[world], abs=1e-6)
        np.testing.assert_allclose([row["x"], row["y"]], trajectories[world, agent, step - 1], atol=1e-4)


def test_a_forecast_table_names_the_checkpoint_file_last_resolved_to(generated_av2_root, tmp_path):
    """`vrd predict --ckpt_path last --predictions_out x.parquet` recorded ``ckpt_path: last`` in the table, which
    says nothing of which weights made it once the run has saved another last.ckpt; it records the file read. The
    run's folder gets the command's config as config_predict.yaml."""
    import lightning
    import torch
    import yaml

    from vrd_lightning.cli import main as vrd_main

    folder = tmp_path / "run" / "checkpoints"
    folder.mkdir(parents=True)
    checkpoint = folder / "last.ckpt"  # a ConstantVelocity's (it has no weights): no model to build or run
    torch.save({"state_dict": {}, "pytorch-lightning_version": lightning.__version__}, checkpoint)
    out = tmp_path / "forecasts.jsonl"
    vrd_main(["predict", "--model=ConstantVelocity", "--data=Av2DataModule", "--data.data_root", str(generated_av2_root),
              "--data.max_scenes_per_split", "1", "--data.cache_dir", str(tmp_path / "cache"), "--data.num_workers", "0",
              "--data.preprocess_workers", "1", "--trainer.logger", "false", "--trainer.enable_progress_bar", "false",
              "--trainer.default_root_dir", str(tmp_path / "run"), "--ckpt_path", "last",
              "--predictions_out", str(out)])  # fmt: skip
    description, _ = _read_forecast_file(out)
    assert description["ckpt_path"] == str(checkpoint)
    # docs/cli.md: `vrd predict` saves its config in the run's log folder as config_predict.yaml
    assert sorted(p.name for p in (tmp_path / "run").glob("*.yaml")) == ["config_predict.yaml"]
    assert yaml.safe_load((tmp_path / "run" / "config_predict.yaml").read_text())["predictions_out"] == str(out)


def test_predict_writes_an_av2_6s_models_submission_of_its_forecasts(export_checkpoint, generated_av2_root, tmp_path):
    """AV2 6 s forecasts still make the Argoverse 2 submission (read back by av2's own loader): each scored
    track's worlds, most probable first, are what the checkpoint's model forecasts in-process."""
    from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

    out = tmp_path / "submission.parquet"
    _predict_in_process(export_checkpoint, tmp_path, "--data.data_root", str(generated_av2_root),
                        "--predictions_out", str(out))
    submission = ChallengeSubmission.from_parquet(out).predictions
    datamodule_root = generated_av2_root / "test"
    num_scenes = sum(1 for p in datamodule_root.iterdir() if p.is_dir())
    import torch

    checkpoint = tmp_path / "av2.ckpt"  # the same checkpoint, pointing at the generated data for the reference
    saved = torch.load(export_checkpoint, weights_only=True)
    saved["datamodule_hyper_parameters"]["data_root"] = str(generated_av2_root)
    torch.save(saved, checkpoint)
    reference = _reference_forecasts(checkpoint, tmp_path, num_scenes)
    assert sorted(submission) == sorted(reference) and len(reference) == num_scenes
    for scenario_id, (probabilities, tracks) in submission.items():
        track_ids, scored, trajectories, want_probabilities = reference[scenario_id]
        assert sorted(tracks) == sorted(t for t, s in zip(track_ids, scored) if s)
        np.testing.assert_allclose(probabilities, want_probabilities / want_probabilities.sum(), atol=1e-6)
        for track_id, worlds in tracks.items():
            np.testing.assert_allclose(worlds, trajectories[:, track_ids.index(track_id)], atol=1e-4)
