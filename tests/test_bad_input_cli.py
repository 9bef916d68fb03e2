"""Bad `--ckpt_path` files and data roots on the command line, and outputs and caches that a killed or repeated
run must not leave half-written or serve stale."""

from __future__ import annotations

import builtins
import json
import os
from pathlib import Path
import pickle
import threading
import warnings

import numpy as np
import pytest
import torch

from vrd_lightning.cli import main as vrd_main
from vrd_lightning.export import main as export_main
from vrd_lightning.precision import Precision

#: The shipped configs.
CONFIGS = Path(__file__).resolve().parents[1] / "configs"


class _RunsCode:
    """A pickle that, if unpickled, creates the file it names (what `weights_only=True` must refuse)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.fixture
def bad_checkpoints(export_checkpoint, tmp_path):
    """name -> (path, the words the error must say)."""
    good = export_checkpoint.read_bytes()
    files = {
        "missing": (tmp_path / "missing.ckpt", "does not exist"),
        "directory": (tmp_path / "folder.ckpt", "is a directory"),
        "empty": (tmp_path / "empty.ckpt", "is empty"),
        "truncated": (tmp_path / "truncated.ckpt", "is truncated: it starts as a zip archive (what torch.save writes) "
                                                   "but its end is missing"),
        "pickle": (tmp_path / "pickle.ckpt", "was not unpickled"),
        "no state_dict": (tmp_path / "tensors.ckpt", "holds no state_dict"),
        "no model class": (tmp_path / "plain.ckpt", "does not name its model class"),
    }
    files["directory"][0].mkdir()
    files["empty"][0].write_bytes(b"")
    files["truncated"][0].write_bytes(good[: len(good) // 2])
    files["pickle"][0].write_bytes(pickle.dumps(_RunsCode(tmp_path / "unpickled")))
    torch.save({"weights": torch.zeros(2)}, files["no state_dict"][0])
    torch.save({"state_dict": {"w": torch.zeros(2)}}, files["no model class"][0])
    return files


CASES = ["missing", "directory", "empty", "truncated", "pickle", "no state_dict", "no model class"]


def test_a_corrupt_checkpoint_says_what_is_wrong_with_the_file_not_torchs_os_error(export_checkpoint, tmp_path):
    """A zip checkpoint missing its last bytes ended "is truncated or not a torch checkpoint: [Errno 22] Invalid
    argument" (torch's memory-map of it); a text file was a KeyError traceback. Each says what the file is."""
    import io
    import zipfile

    from vrd_lightning.checkpoint_config import CheckpointError, read_checkpoint

    good = export_checkpoint.read_bytes()
    legacy = io.BytesIO()
    torch.save({"state_dict": {"w": torch.zeros(1000)}}, legacy, _use_new_zipfile_serialization=False)
    other_zip = io.BytesIO()
    with zipfile.ZipFile(other_zip, "w") as archive:
        archive.writestr("notes.txt", "not a checkpoint")
    entry_offset = good.index(b"data.pkl") + len(b"data.pkl")  # the first entry's data, after its local header
    damaged = bytearray(good)
    damaged[entry_offset + 64] ^= 0xFF
    first_entry = zipfile.ZipFile(export_checkpoint).namelist()[0]
    cases = {
        "tail cut": (good[:-10], "is truncated: it starts as a zip archive (what torch.save writes) but its end is "
                                 "missing"),
        "text": (b"hello world " * 10, "is not a torch checkpoint: it is neither a zip archive (what torch.save "
                                        "writes) nor a pickle"),
        "other zip": (other_zip.getvalue(), "is a zip archive but not a torch checkpoint (it holds no data.pkl)"),
        "legacy cut": (legacy.getvalue()[:-500], "is truncated or damaged: a legacy torch file whose data ends early "
                                                  "or is garbled"),
        "flipped byte": (bytes(damaged), f"is a damaged zip archive: its entry {first_entry} fails its checksum"),
    }
    assert first_entry.endswith("/data.pkl")
    for name, (data, problem) in cases.items():
        path = tmp_path / f"{name.replace(' ', '_')}.ckpt"
        path.write_bytes(data)
        with pytest.raises(CheckpointError) as error:
            read_checkpoint(path)
        assert str(error.value) == f"checkpoint {path} {problem}", name


@pytest.mark.parametrize("subcommand", ["test", "predict", "validate"])
@pytest.mark.parametrize("case", CASES)
def test_trainer_subcommands_name_the_bad_checkpoint(subcommand, case, bad_checkpoints, tmp_path, capsys):
    path, words = bad_checkpoints[case]
    with pytest.raises(SystemExit) as exit_info:
        vrd_main([subcommand, "--ckpt_path", str(path), "--data.num_workers", "0"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    # The error is the last thing written (in-process runs share logging handlers, so stderr may hold their noise).
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"vrd {subcommand}: error: ") and str(path) in last and words in last
    assert "weights_only` set to `False`" not in err
    assert not (tmp_path / "unpickled").exists()


@pytest.mark.parametrize("case", CASES)
def test_export_names_the_bad_checkpoint(case, bad_checkpoints, tmp_path, capsys):
    path, words = bad_checkpoints[case]
    with pytest.raises(SystemExit) as exit_info:
        export_main(["--ckpt_path", str(path), "--out_dir", str(tmp_path / "out"), "--no-check"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert str(path) in err and words in err
    assert not (tmp_path / "unpickled").exists() and not (tmp_path / "out").exists()


def test_export_refuses_a_checkpoint_of_another_model(tmp_path, capsys):
    path = tmp_path / "cv.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": {"_class_path": "vrd_lightning.forecasting.ConstantVelocity"}}, path)
    with pytest.raises(SystemExit) as exit_info:
        export_main(["--ckpt_path", str(path), "--out_dir", str(tmp_path / "out")])
    assert exit_info.value.code == 2
    assert "is a ConstantVelocity checkpoint; a VRD checkpoint is needed" in capsys.readouterr().err


@pytest.mark.parametrize("section, edit, words", [
    ("datamodule_hyper_parameters", {"_class_path": "datamodules.ind_datamodule.IndDataModule"},
     "its DataModule datamodules.ind_datamodule.IndDataModule cannot be rebuilt from its settings: module "
     "'datamodules.ind_datamodule' has no attribute 'IndDataModule'"),
    ("datamodule_hyper_parameters", {"_class_path": "datamodules.gone.GoneDataModule"},
     "No module named 'datamodules.gone'"),
    ("hyper_parameters", {"hidden_dim": "wide"}, "hidden_dim: Expected a <class 'int'>. Got value: wide"),
], ids=["misspelt datamodule class", "missing datamodule module", "model setting of a wrong type"])
def test_export_of_a_checkpoint_whose_classes_cannot_be_rebuilt_is_one_line(export_checkpoint, tmp_path, capsys,
                                                                             section, edit, words):
    """A checkpoint whose DataModule class path is wrong, or whose model setting has a wrong type, is one line and
    exit 2 naming the file and the reason: jsonargparse's argparse.ArgumentError (pages of nested union alternatives)
    went out as a traceback."""
    checkpoint = torch.load(export_checkpoint, weights_only=True)
    checkpoint[section] = {**checkpoint[section], **edit}
    path = tmp_path / "edited.ckpt"
    torch.save(checkpoint, path)
    with pytest.raises(SystemExit) as exit_info:
        export_main(["--ckpt_path", str(path), "--out_dir", str(tmp_path / "out"), "--no-check"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    line = err.strip().splitlines()[-1]
    assert line.startswith(f"vrd export: error: {path}: its ") and words in line, err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("where, reason", [("file", "a file of that name is there"),
                                           ("file/sub", "Not a directory")], ids=["a file", "under a file"])
def test_export_into_an_out_dir_that_cannot_be_a_folder_is_one_line(export_checkpoint, tmp_path, capsys, where,
                                                                     reason):
    """An --out_dir that is a file, or under one, is one line and exit 2 naming it (it was mkdir's traceback)."""
    (tmp_path / "file").write_text("not a folder")
    out = tmp_path / where
    with pytest.raises(SystemExit) as exit_info:
        export_main(["--ckpt_path", str(export_checkpoint), "--out_dir", str(out), "--no-check"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err == f"vrd export: --out_dir {out} cannot be made a folder: {reason}\n"
    assert (tmp_path / "file").read_text() == "not a folder"


@pytest.mark.parametrize("count", ["0", "-3"])
def test_export_refuses_validation_scenarios_below_one(export_checkpoint, tmp_path, capsys, count):
    """--validation_scenarios 0 was taken as not given (48 generated scenarios measured a reduced precision, which
    the command line never asked for), and a negative count was accepted; both are a usage error, before any work."""
    with pytest.raises(SystemExit) as exit_info:
        export_main(["--ckpt_path", str(export_checkpoint), "--out_dir", str(tmp_path / "out"), "--no-check",
                     "--validation_scenarios", count])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        f"vrd export: error: argument --validation_scenarios/--validation-scenarios: must be positive, got '{count}'")
    assert not (tmp_path / "out").exists()


def test_export_refuses_validation_scenarios_of_an_fp32_export(export_checkpoint, tmp_path, capsys):
    """`vrd export --validation_scenarios 100` (fp32, the default precision) ignored the count without a word, as if
    the export had been validated; it is a usage error naming both options, before any work."""
    with pytest.raises(SystemExit) as exit_info:
        export_main(["--ckpt_path", str(export_checkpoint), "--out_dir", str(tmp_path / "out"), "--no-check",
                     "--validation_scenarios", "100"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        "vrd export: error: --validation_scenarios measures a reduced precision; --precision fp32 is not measured "
        "(give --precision int8)")
    assert not (tmp_path / "out").exists()


def test_a_checkpoint_without_datamodule_settings_asks_for_data(tmp_path, capsys):
    path = tmp_path / "cv.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": {"_class_path": "vrd_lightning.forecasting.ConstantVelocity"}}, path)
    with pytest.raises(SystemExit) as exit_info:
        vrd_main(["test", "--ckpt_path", str(path)])
    assert exit_info.value.code == 2
    assert "holds no DataModule settings (not written by `vrd fit`): give --data or --config" in capsys.readouterr().err


class _HalfWriter:
    """A submission whose writing dies halfway (as a kill would leave it)."""

    def to_parquet(self, handle):
        handle.write(b"PAR1 half")
        raise KeyboardInterrupt


def test_a_predict_interrupted_mid_write_keeps_the_previous_submission(monkeypatch, tmp_path):
    from vrd_lightning import submission

    out = tmp_path / "submission.parquet"
    out.write_bytes(b"previous")
    monkeypatch.setattr(submission, "build_submission", lambda predictions: _HalfWriter())
    trainer = type("Trainer", (), {"world_size": 1, "global_rank": 0})()
    with pytest.raises(KeyboardInterrupt):
        submission.SubmissionWriter(out).write_on_epoch_end(trainer, None, [], [])
    assert out.read_bytes() == b"previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["submission.parquet"]


class _WholeWriter:
    """A submission that writes ``new``."""

    def to_parquet(self, handle):
        handle.write(b"new")


def _scene_output(scenario_id: str, value: float = 1.0) -> dict:
    """``predict_step``'s output for one scene of two worlds: track ``a`` scored (at x = y = ``value``), ``b`` not."""
    return {"scenario_id": [scenario_id], "track_ids": [["a", "b"]], "scored_mask": torch.tensor([[True, False]]),
            "trajectories": torch.full((1, 2, 2, 60, 2), value, dtype=torch.float64),
            "probabilities": torch.tensor([[0.7, 0.3]], dtype=torch.float64)}


class _Ranks:
    """The processes of a DDP predict, as threads: each collective the writer runs meets at a barrier."""

    def __init__(self, world_size: int):
        self.world_size = world_size
        self.barrier = threading.Barrier(world_size, timeout=20)
        self.slots = [None] * world_size

    def collect(self, rank: int, value) -> list:
        self.slots[rank] = value
        self.barrier.wait()
        values = list(self.slots)
        self.barrier.wait()  # every rank has read them before the next collective fills the slots
        return values

    def trainer(self, rank: int):
        ranks = self

        class Strategy:
            def reduce_boolean_decision(self, decision: bool, all: bool = True) -> bool:
                decisions = ranks.collect(rank, bool(decision))
                return builtins.all(decisions) if all else any(decisions)

        return type("Trainer", (), {"world_size": self.world_size, "global_rank": rank, "strategy": Strategy(),
                                    "ranks": self})()


def _ddp_predict(monkeypatch, out: Path, outputs_by_rank: list[list[dict]]) -> list[BaseException | None]:
    """A DDP predict to ``--predictions_out out`` whose rank r forecast ``outputs_by_rank[r]``: each rank's writer in
    a thread; returns what each raised."""
    from vrd_lightning import submission

    def gather(trainer, payload):
        values = trainer.ranks.collect(trainer.global_rank, payload)
        return values if trainer.global_rank == 0 else None

    monkeypatch.setattr(submission, "gather_to_rank_zero", gather, raising=False)
    ranks = _Ranks(len(outputs_by_rank))
    raised = [None] * ranks.world_size

    def run(rank):
        try:
            submission.SubmissionWriter(out).write_on_epoch_end(ranks.trainer(rank), None, outputs_by_rank[rank], [])
        except BaseException as error:  # noqa: BLE001 (what the rank raised is the result)
            raised[rank] = error

    threads = [threading.Thread(target=run, args=(rank,)) for rank in range(ranks.world_size)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=30)
    return raised


def test_a_predict_removes_the_rank_files_of_an_earlier_ddp_predict_to_the_same_output(monkeypatch, tmp_path):
    """The per-process parts an earlier DDP predict left (out.rank0.parquet ...) would be taken for part of the new
    out.parquet; they go, and files of other names (another output's rank files, near names) stay."""
    out = tmp_path / "out.parquet"
    kept = ["other.rank0.parquet", "out.rank0.parquet.bak", "out.rankx.parquet", "out.rank1.csv", "xout.rank0.parquet"]
    for name in [*kept, "out.rank0.parquet", "out.rank1.parquet", "out.rank12.parquet"]:
        (tmp_path / name).write_bytes(b"earlier")
    from vrd_lightning import submission

    monkeypatch.setattr(submission, "build_submission", lambda predictions: _WholeWriter())
    trainer = type("Trainer", (), {"world_size": 1, "global_rank": 0})()
    submission.SubmissionWriter(out).write_on_epoch_end(trainer, None, [], [])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([*kept, "out.parquet"])
    assert out.read_bytes() == b"new"


def test_a_predict_of_several_dataloaders_writes_every_scene(tmp_path):
    """A mixture predicts one dataloader per dataset, and Lightning hands the writer one list of outputs per
    dataloader: build_submission took each list for an output (a TypeError traceback after the whole predict)."""
    from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

    from vrd_lightning.submission import SubmissionWriter

    out = tmp_path / "out.parquet"
    trainer = type("Trainer", (), {"world_size": 1, "global_rank": 0})()
    SubmissionWriter(out).write_on_epoch_end(trainer, None, [[_scene_output("s0")], [_scene_output("s1"),
                                                                                     _scene_output("s2")]], [])
    assert sorted(ChallengeSubmission.from_parquet(out).predictions) == ["s0", "s1", "s2"]


def test_a_ddp_predict_writes_one_submission_of_every_ranks_scenes(monkeypatch, tmp_path):
    """Each DDP rank wrote its own out.rankN.parquet (left behind where another rank failed); now rank 0 writes one
    out.parquet holding every rank's scenes, and no per-rank file is left, an earlier run's included."""
    from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

    out = tmp_path / "out.parquet"
    for name in ("out.parquet", "out.rank0.parquet", "out.rank2.parquet"):
        (tmp_path / name).write_bytes(b"earlier")
    raised = _ddp_predict(monkeypatch, out, [[_scene_output("s0", 1.0)], [_scene_output("s1", 2.0),
                                                                            _scene_output("s2", 3.0)]])
    assert raised == [None, None]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.parquet"]
    predictions = ChallengeSubmission.from_parquet(out).predictions
    assert sorted(predictions) == ["s0", "s1", "s2"]
    for scenario_id, value in (("s0", 1.0), ("s1", 2.0), ("s2", 3.0)):
        _, tracks = predictions[scenario_id]
        assert list(tracks) == ["a"] and (tracks["a"] == value).all()


def test_a_ddp_predict_with_a_failed_rank_leaves_no_part_and_keeps_the_previous_submission(monkeypatch, tmp_path):
    """Rank 0 built and wrote its part, rank 1's forecasts were NaN: out.rank0.parquet was left behind (and the
    previous out.parquet removed as an earlier run's). Now nothing is written: the previous submission stays, rank 1
    says why, rank 0 that another process failed."""
    out = tmp_path / "out.parquet"
    out.write_bytes(b"previous")
    raised = _ddp_predict(monkeypatch, out, [[_scene_output("s0")], [_scene_output("s1", float("nan"))]])
    assert str(raised[1]) == (f"--predictions_out {out}: scenario s1: the forecasts of 1 scored track(s), first a, "
                              f"hold NaN or infinite positions (a diverged model?); no submission written")
    assert str(raised[0]) == (f"--predictions_out {out}: another process of this predict could not build its part "
                              f"of the submission (its error says why); no submission written")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.parquet"] and out.read_bytes() == b"previous"


def test_a_ddp_rank_failing_otherwise_still_joins_the_decision(monkeypatch, tmp_path):
    """A rank whose part fails with something else than a refused forecast (a KeyError from a malformed output) must
    still take part in the collective, or every other rank waits on it until the process group times out; it raises
    its own error, the others that it failed."""
    out = tmp_path / "out.parquet"
    broken = _scene_output("s1")
    del broken["track_ids"]
    raised = _ddp_predict(monkeypatch, out, [[_scene_output("s0")], [broken]])
    assert isinstance(raised[1], KeyError) and raised[1].args == ("track_ids",)
    assert "another process of this predict could not build its part" in str(raised[0])
    assert list(tmp_path.iterdir()) == []


def test_a_predict_of_non_finite_forecasts_is_one_line_keeping_the_previous_submission(export_checkpoint,
                                                                                       generated_av2_root, tmp_path,
                                                                                       capsys):
    """A diverged checkpoint (NaN weights): the writer's refusal of its forecasts went out as a ValueError traceback
    after the whole predict. One line naming --predictions_out and the scenario, exit 2; the file there is kept."""
    checkpoint = torch.load(export_checkpoint, weights_only=True)
    for weight in checkpoint["state_dict"].values():
        if weight.is_floating_point():
            weight.fill_(float("nan"))
    diverged = tmp_path / "diverged.ckpt"
    torch.save(checkpoint, diverged)
    out = tmp_path / "submission.parquet"
    out.write_bytes(b"previous")
    with pytest.raises(SystemExit) as exit_info:
        vrd_main([
            "predict", "--ckpt_path", str(diverged), "--data.data_root", str(generated_av2_root), "--data.cache_dir",
            str(tmp_path / "cache"), "--data.num_workers", "0", "--data.preprocess_workers", "1",
            "--data.eval_batch_size", "1", "--trainer.limit_predict_batches", "1", "--trainer.logger", "false",
            "--trainer.enable_progress_bar", "false", "--trainer.default_root_dir", str(tmp_path / "run"),
            "--predictions_out", str(out),
        ])
    assert exit_info.value.code == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    scenario = sorted(p.name for p in (generated_av2_root / "test").iterdir())[0]
    assert line == (f"vrd predict: error: --predictions_out {out}: scenario {scenario}: the world probabilities [nan] "
                    f"are not all finite (a diverged model?); no submission written")
    assert out.read_bytes() == b"previous" and sorted(p.name for p in tmp_path.glob("*.parquet*")) == [out.name]


@pytest.mark.parametrize("data", ["Av2DataModule", "InDDataModule"])
def test_a_data_root_without_the_dataset_is_a_clear_error(data, tmp_path, capsys):
    """An empty folder (or one of another dataset) is an error naming the folder, not a traceback."""
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit) as exit_info:
        vrd_main([
            "test", "--model=ConstantVelocity", f"--data={data}", "--data.data_root", str(tmp_path / "empty"),
            "--data.num_workers", "0", "--data.cache_dir", str(tmp_path / "cache"),
        ])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines()[-1].startswith(f"vrd test: error: {tmp_path / 'empty'}")


def test_plot_of_a_mixture_names_its_datasets_and_plots_flags(datamodule_checkpoint, tmp_path, capsys):
    """`vrd plot` of a mixture's checkpoint put --data_root into the mixture (which has none): "cannot be rebuilt:
    unexpected keyword argument 'data_root'", whatever was asked. The dataset to plot is chosen with --dataset (the
    message names the mixture's datasets), and its errors name plot's own flags, not --data.* ones."""
    from datamodules.av2_datamodule import Av2DataModule
    from datamodules.ind_datamodule import InDDataModule
    from datamodules.mixed import MixedDataModule

    checkpoint = datamodule_checkpoint(MixedDataModule({"av2": Av2DataModule("a"), "ind": InDDataModule("b")}))
    (tmp_path / "empty").mkdir()
    plot = ["plot", "--ckpt_path", str(checkpoint), "--data_root", str(tmp_path / "empty"), "--out_dir",
            str(tmp_path / "plots")]  # fmt: skip
    expected = {
        (): f"--dataset is not given, but {checkpoint} was trained on a mixture of the datasets 'av2', 'ind': choose "
            f"the one to plot with --dataset NAME, its folder with --data_root",
        ("--dataset", "round"): f"--dataset is 'round', but {checkpoint} was trained on a mixture of the datasets "
                                f"'av2', 'ind': choose the one to plot with --dataset NAME, its folder with --data_root",
        ("--dataset", "av2"): f"{tmp_path / 'empty'}: no scenarios found for split 'val' (--split is 'val'; is "
                              f"--data_root an Av2DataModule dataset?)",
    }
    for flags, message in expected.items():
        with pytest.raises(SystemExit) as exit_info:
            vrd_main([*plot, *flags])
        assert exit_info.value.code == 2
        assert capsys.readouterr().err.strip().splitlines()[-1] == f"vrd plot: error: {message}"
    assert not (tmp_path / "plots").exists()


def test_plot_refuses_a_dataset_its_checkpoint_would_ignore(export_checkpoint, tmp_path, capsys):
    """`vrd plot --dataset ind` of a checkpoint trained with one (AV2) DataModule read --data_root as AV2 anyway,
    the flag ignored without a word; it is refused, naming the checkpoint's DataModule."""
    with pytest.raises(SystemExit) as exit_info:
        vrd_main(["plot", "--ckpt_path", str(export_checkpoint), "--data_root", str(tmp_path), "--dataset", "ind",
                  "--out_dir", str(tmp_path / "plots")])  # fmt: skip
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        f"vrd plot: error: --dataset is 'ind', but {export_checkpoint} was trained with one DataModule "
        f"(datamodules.av2_datamodule.Av2DataModule), which reads --data_root: --dataset chooses a mixture's "
        f"dataset, or the format of a checkpoint without DataModule settings")
    assert not (tmp_path / "plots").exists()


@pytest.mark.parametrize("case", CASES)
def test_plot_names_the_bad_checkpoint(case, bad_checkpoints, tmp_path, capsys):
    path, words = bad_checkpoints[case]
    with pytest.raises(SystemExit) as exit_info:
        vrd_main(["plot", "--ckpt_path", str(path), "--data_root", str(tmp_path), "--out_dir", str(tmp_path / "plots")])
    assert exit_info.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert str(path) in last and words in last
    assert not (tmp_path / "unpickled").exists() and not (tmp_path / "plots").exists()


def test_readmes_plot_command_writes_one_png_per_scene(export_checkpoint, generated_av2_root, tmp_path, capsys):
    """README's ``vrd plot --ckpt_path CKPT --data_root data/av2_gen --num_scenes 4 --out_dir plots``: one PNG a
    scene of the ``val`` split (the default), its paths printed (only failures were tested)."""
    import shutil

    data_root = tmp_path / "av2_gen"
    shutil.copytree(generated_av2_root / "val", data_root / "val")  # its cache is written beside the data
    num_scenes = min(2, len(list((data_root / "val").iterdir())))
    vrd_main(["plot", "--ckpt_path", str(export_checkpoint), "--data_root", str(data_root),
              "--num_scenes", str(num_scenes), "--out_dir", str(tmp_path / "plots")])
    printed = capsys.readouterr().out.split()
    written = sorted(str(path) for path in (tmp_path / "plots").iterdir())
    assert len(written) == num_scenes == 2 and sorted(printed) == written
    assert all(Path(path).read_bytes().startswith(b"\x89PNG") for path in written)


def test_plot_of_a_data_root_without_scenarios_is_a_clear_error(export_checkpoint, tmp_path, capsys):
    """`vrd plot` on an empty folder was a NoSourcesError traceback."""
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit) as exit_info:
        vrd_main(["plot", "--ckpt_path", str(export_checkpoint), "--data_root", str(tmp_path / "empty"),
                  "--out_dir", str(tmp_path / "plots")])  # fmt: skip
    assert exit_info.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith(f"vrd plot: error: {tmp_path / 'empty'}: no scenarios found for split 'val'")


def test_plot_of_a_split_without_scenarios_names_plots_own_flags(export_checkpoint, tmp_path, capsys):
    """`vrd plot --split bogus` named --data.data_root (a flag of the LightningCLI, not of plot) and said "a
    Av2DataModule"; the line names --split and --data_root, with the article the class name takes."""
    from vrd_lightning.checkpoint_config import load_datamodule

    class_name = type(load_datamodule(export_checkpoint, data_root=str(tmp_path))).__name__
    article = "an" if class_name[0] in "AEIOU" else "a"
    with pytest.raises(SystemExit) as exit_info:
        vrd_main(["plot", "--ckpt_path", str(export_checkpoint), "--data_root", str(tmp_path), "--split", "bogus",
                  "--out_dir", str(tmp_path / "plots")])  # fmt: skip
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        f"vrd plot: error: {tmp_path}: no scenarios found for split 'bogus' (--split is 'bogus'; is --data_root "
        f"{article} {class_name} dataset?)"
    )


def test_a_checkpoint_not_written_by_lightning_is_refused_before_the_trainer_reads_it(tmp_path, capsys):
    path = tmp_path / "torch_only.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": {"_class_path": "vrd_lightning.forecasting.ConstantVelocity"},
                "datamodule_hyper_parameters": {"_class_path": "datamodules.av2_datamodule.Av2DataModule",
                                                "data_root": str(tmp_path)}}, path)
    with pytest.raises(SystemExit) as exit_info:
        vrd_main(["test", "--ckpt_path", str(path)])
    assert exit_info.value.code == 2
    assert "was not written by Lightning (it has no pytorch-lightning_version)" in capsys.readouterr().err


def test_a_source_rewritten_in_place_is_extracted_again(tmp_path):
    """A dataset regenerated into the same folder (same source ids, new content) must not be served stale scenes."""
    from datamodules.cache import SceneCache, Source
    from tests.model_fixtures import straight_road_scene

    source_file = tmp_path / "data" / "00_tracks.csv"
    source_file.parent.mkdir()
    source_file.write_text("old\n")
    calls = []

    def extract(source):
        calls.append(Path(source.path).read_text())
        return [straight_road_scene(seed=len(calls))]

    cache = SceneCache(tmp_path / "cache", "scenes", {"k": 1})
    source = [Source("00-val", str(source_file), "val")]
    first = [f.read_bytes() for f in cache.build("val", source, extract, num_workers=0)]
    cache.build("val", source, extract, num_workers=0)
    assert calls == ["old\n"]  # unchanged: read from the cache
    source_file.write_text("new content\n")
    second = [f.read_bytes() for f in cache.build("val", source, extract, num_workers=0)]
    assert calls == ["old\n", "new content\n"] and second != first


@pytest.mark.parametrize("case", ["empty", "truncated", "pickle"])
def test_fit_resuming_from_a_corrupt_last_checkpoint_names_it(case, bad_checkpoints, tmp_path, capsys):
    """`--ckpt_path last` resolves to the run's last.ckpt: a corrupt one is a clear error before the Trainer reads it,
    naming the file and the way out (delete it to start afresh, or resume from another checkpoint)."""
    source, words = bad_checkpoints[case]
    folder = tmp_path / "run" / "checkpoints"
    folder.mkdir(parents=True)
    last = folder / "last.ckpt"
    last.write_bytes(source.read_bytes())
    (folder / "epoch=0-step=2.ckpt").write_bytes(b"")
    with pytest.raises(SystemExit) as exit_info:
        vrd_main([
            "fit", "--model=VRD", "--model.hidden_dim", "16", "--data=Av2DataModule",
            "--data.data_root", str(tmp_path / "unused"), "--data.num_workers", "0", "--trainer.logger", "false",
            "--trainer.default_root_dir", str(tmp_path / "run"), "--ckpt_path", "last",
        ])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    line = err.strip().splitlines()[-1]
    assert line.startswith(f"vrd fit: error: checkpoint {last} ") and words in line
    assert f"--ckpt_path last picked it (the newest last checkpoint in {folder})" in line
    assert "delete it and run again to start afresh" in line and f"{folder} also holds epoch=0-step=2.ckpt" in line
    # Exit 2 with that last line is the CheckpointError path; torch's own refusal would have said this. (Not "no
    # Traceback": a logging handler of an earlier in-process test can print a "--- Logging error ---" traceback.)
    assert "weights_only` set to `False`" not in err
    assert not (tmp_path / "unpickled").exists()


def test_write_atomic_flushes_the_data_before_the_rename_and_the_folder_after(monkeypatch, tmp_path):
    """Without the fsyncs a power loss can leave the renamed file empty: the data must be on disk (fsync of the full
    temp file) before the rename, and the rename itself (fsync of the folder) after it."""
    from datamodules.scene import write_atomic

    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", os.fstat(fd).st_ino, os.fstat(fd).st_size))
        real_fsync(fd)

    def replace(source, destination):
        events.append(("replace", Path(destination).name))
        real_replace(source, destination)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    data = b"x" * 100_000  # more than the file object's buffer holds
    target = tmp_path / "out" / "scene.npz"
    write_atomic(target, lambda handle: handle.write(data))
    folder = target.parent.stat()
    assert events == [("fsync", target.stat().st_ino, len(data)), ("replace", "scene.npz"),
                      ("fsync", folder.st_ino, folder.st_size)]
    assert target.read_bytes() == data and sorted(p.name for p in target.parent.iterdir()) == ["scene.npz"]


EXPORT_FILES = ["dream.onnx", "dream_no_plan.onnx", "encoder.onnx", "manifest.json", "rssm_step.onnx"]


def test_an_export_removes_what_a_killed_export_left(export_checkpoint, tmp_path):
    """A SIGKILLed export leaves its temporary folder (no `finally` runs); the next export into the folder removes it."""
    from serve.runtime import Runtime

    out = tmp_path / "out"
    stale = out / ".export.killed" / "fp32"
    stale.mkdir(parents=True)
    (stale / "encoder.onnx").write_bytes(b"half a graph")
    export_main(["--ckpt_path", str(export_checkpoint), "--out_dir", str(out), "--no-check"])
    assert sorted(p.name for p in out.iterdir()) == EXPORT_FILES
    Runtime(out)  # every graph matches the manifest's sha256


def test_an_export_interrupted_while_installing_never_looks_complete(export_checkpoint, export_artifacts, monkeypatch,
                                                                     tmp_path):
    """Interrupted after some new graphs replaced the old ones, the folder holds no manifest: never old and new
    graphs under a manifest that looks complete (a later export completes it, as above)."""
    import shutil

    from serve.runtime import ArtifactError, Runtime

    out = tmp_path / "out"
    shutil.copytree(export_artifacts, out)  # a previous, complete export
    real_replace, installed = os.replace, []

    def replace(source, destination):
        if Path(destination).parent == out and Path(destination).suffix == ".onnx":
            if installed:
                raise KeyboardInterrupt  # as a Ctrl-C after the first graph is in place
            installed.append(Path(destination).name)
        real_replace(source, destination)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(KeyboardInterrupt):
        export_main(["--ckpt_path", str(export_checkpoint), "--out_dir", str(out), "--no-check"])
    assert installed == ["encoder.onnx"]
    assert sorted(p.name for p in out.iterdir()) == sorted(set(EXPORT_FILES) - {"manifest.json"})
    with pytest.raises(ArtifactError, match="manifest.json is missing"):
        Runtime(out)


def test_a_second_export_into_a_folder_being_exported_into_is_refused(export_checkpoint, tmp_path, capsys):
    import fcntl

    out = tmp_path / "out"
    out.mkdir()
    fd = os.open(out, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # what a running export holds
        with pytest.raises(SystemExit) as exit_info:
            export_main(["--ckpt_path", str(export_checkpoint), "--out_dir", str(out), "--no-check"])
    finally:
        os.close(fd)
    assert exit_info.value.code == 2
    assert f"vrd export: another vrd export is writing into {out}: wait for it, or export elsewhere" in capsys.readouterr().err
    assert list(out.iterdir()) == []


def _trainer_command(subcommand, tmp_path, *options):
    """``vrd SUBCOMMAND`` of a small VRD whose checkpoints are in ``tmp_path/run/checkpoints`` (its data root is
    empty: a run that gets past the checkpoint checks stops at the data)."""
    (tmp_path / "unused").mkdir(exist_ok=True)
    return [
        subcommand, "--model=VRD", "--model.hidden_dim", "16", "--data=Av2DataModule",
        "--data.data_root", str(tmp_path / "unused"), "--data.num_workers", "0", "--trainer.logger", "false",
        "--trainer.default_root_dir", str(tmp_path / "run"), *options,
    ]


def _output(subcommand, tmp_path):
    """The output option of ``vrd predict`` (which refuses to run without one), for a command that gets past it."""
    return ["--predictions_out", str(tmp_path / "submission.parquet")] if subcommand == "predict" else []


def _error_line(command, capsys):
    """The one-line error of ``vrd COMMAND`` (exit status 2, not an exception), the last thing it wrote to stderr
    (in-process runs share logging handlers, so stderr may hold their noise before it)."""
    with pytest.raises(SystemExit) as exit_info:
        vrd_main(command)
    assert exit_info.value.code == 2
    return capsys.readouterr().err.strip().splitlines()[-1]


#: A flag or value jsonargparse refuses on `vrd predict --config configs/mixed.yaml` (a mixture of AV2 and inD), and
#: the line that names it.
REFUSED_FLAGS = {
    "unknown top-level flag": (["--bogus", "3"], "unrecognized arguments: --bogus 3 (`vrd predict --help` lists the "
                                                 "options)"),
    "unknown mixture setting": (["--data.bogus", "3"], "--data.bogus: MixedDataModule has no setting 'bogus' "
                                                       "(`vrd predict --data.help MixedDataModule` lists its settings)"),
    "unknown setting of a mixture's dataset": (
        ["--data.datasets.ind.init_args.bogus", "3"],
        "--data.datasets.ind.init_args.bogus: InDDataModule has no setting 'bogus' (`vrd predict --data.help "
        "InDDataModule` lists its settings)"),
    "unknown model setting": (["--model.init_args.bogus", "1"], "--model.init_args.bogus: VRD has no setting 'bogus' "
                                                                "(`vrd predict --model.help VRD` lists its settings)"),
    "unknown model class": (["--model=Nope"], "--model: no class 'Nope': give a class name or its import path "
                                              "(module.Class)"),
    "a value of the wrong type": (["--data.weights.ind", "x"], "--data.weights.ind: Expected a <class 'float'>. Got "
                                                               "value: x"),
    "a trainer value of the wrong type": (["--trainer.max_epochs", "x"],
                                          "--trainer.max_epochs: Expected a <class 'int'>, got x"),
}


@pytest.mark.parametrize("case", REFUSED_FLAGS)
def test_a_refused_flag_of_a_mixture_config_is_one_line_naming_it(case, capsys):
    """`vrd predict --config configs/mixed.yaml --bogus 3` printed Lightning's usage of every Trainer flag (50 lines)
    and, for a setting of the mixture or of one of its datasets, a screen of every type the option allows; now one
    line naming the flag as given and why, exit 2, and `--help` still prints the options."""
    flags, message = REFUSED_FLAGS[case]
    with pytest.raises(SystemExit) as exit_info:
        vrd_main(["predict", "--config", str(CONFIGS / "mixed.yaml"), *flags])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines()[-1] == f"vrd predict: error: {message}"
    assert "usage:" not in err and "Does not validate" not in err


def test_a_config_file_that_is_not_yaml_is_one_line_naming_it(tmp_path, capsys):
    """A second --config whose YAML does not parse was the usage of every Trainer flag and "Problems parsing config:
    while parsing a flow sequence", naming neither the file nor the line; now one line naming both."""
    broken = tmp_path / "broken.yaml"
    broken.write_text("model: [unclosed\n")
    line = _error_line(["test", "--config", str(CONFIGS / "mixed.yaml"), "--config", str(broken)], capsys)
    assert line == f"vrd test: error: --config {broken} is not valid YAML: expected ',' or ']', but got '<stream end>' " \
                   f"at line 2, column 1"


def test_help_of_a_mixture_config_still_lists_the_options(capsys):
    with pytest.raises(SystemExit) as exit_info:
        vrd_main(["predict", "--config", str(CONFIGS / "mixed.yaml"), "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert "--predictions_out" in out and "--predictions_format" in out and "--trainer.max_epochs" in out


@pytest.mark.parametrize("subcommand", ["test", "validate", "predict", "fit"])
def test_best_in_a_new_process_says_what_to_pass_instead(subcommand, tmp_path, capsys):
    """Lightning's "best" is a ModelCheckpoint's best of this process: a new `vrd` process has none (was
    Lightning's ValueError traceback)."""
    folder = tmp_path / "run" / "checkpoints"
    folder.mkdir(parents=True)
    (folder / "epoch=3-step=8.ckpt").write_bytes(b"")
    line = _error_line(_trainer_command(subcommand, tmp_path, "--ckpt_path", "best"), capsys)
    assert line.startswith(f"vrd {subcommand}: error: --ckpt_path best is the best checkpoint of a fit that ran ")
    assert f"`vrd {subcommand}` is a new process, which has none" in line
    assert "give the checkpoint file with --ckpt_path FILE, or --ckpt_path last" in line
    assert line.endswith(f"({folder} holds epoch=3-step=8.ckpt)")


@pytest.mark.parametrize("subcommand", ["test", "validate", "predict"])
def test_last_without_a_last_checkpoint_refuses_to_score_an_untrained_model(subcommand, tmp_path, capsys):
    """Lightning warns and goes on with the untrained weights; the user asked for a checkpoint."""
    folder = tmp_path / "run" / "checkpoints"
    folder.mkdir(parents=True)
    (folder / "epoch=0-step=2.ckpt").write_bytes(b"")
    line = _error_line(_trainer_command(subcommand, tmp_path, "--ckpt_path", "last"), capsys)
    assert line.startswith(f"vrd {subcommand}: error: --ckpt_path last found no last checkpoint (last*.ckpt) in "
                           f"{folder}, so `vrd {subcommand}` would run the untrained model")
    assert line.endswith(f"({folder} holds epoch=0-step=2.ckpt)")


def test_fit_with_last_and_no_checkpoint_still_starts_afresh(tmp_path, capsys):
    """The documented first run of a resumable command (the demo's): past the checkpoint check, on to the data."""
    line = _error_line(_trainer_command("fit", tmp_path, "--ckpt_path", "last"), capsys)
    assert line.startswith(f"vrd fit: error: {tmp_path / 'unused'}: no scenarios found for split 'train'")


def test_a_readable_last_checkpoint_passes_the_check(export_checkpoint, tmp_path, capsys):
    folder = tmp_path / "run" / "checkpoints"
    folder.mkdir(parents=True)
    (folder / "last.ckpt").write_bytes(export_checkpoint.read_bytes())
    # The checkpoint's own model settings: the file `last` resolves to is checked against the model's weights too.
    fitting = ("--model.hidden_dim", "32", "--model.model_dt_s", "0.5")
    line = _error_line(_trainer_command("test", tmp_path, *fitting, "--ckpt_path", "last"), capsys)
    assert line.startswith(f"vrd test: error: {tmp_path / 'unused'}: no scenarios found for split 'val'")


@pytest.mark.parametrize("given", ["last", "config file"])
@pytest.mark.parametrize("subcommand", ["test", "validate", "predict"])
def test_scoring_a_checkpoint_on_other_inputs_warns_naming_each_before_data_is_read(subcommand, given,
                                                                                  export_checkpoint, tmp_path, capsys):
    """`vrd test --ckpt_path last` (or a ckpt_path of a --config file) runs with the command line's settings, not the
    checkpoint's (only a checkpoint named on the command line brings its own): a map radius or history length other
    than the weights were trained on gave wrong metrics with no word of it. It is warned about as an override of a
    named checkpoint's is, naming each input setting with both values, before any data is read."""
    checkpoint = torch.load(export_checkpoint, weights_only=True)
    checkpoint["datamodule_hyper_parameters"].update(map_radius_m=30.0, num_history_steps=20, batch_size=4)
    folder = tmp_path / "run" / "checkpoints"
    folder.mkdir(parents=True)
    torch.save(checkpoint, folder / "last.ckpt")
    if given == "last":
        options = ["--ckpt_path", "last"]
    else:
        config = tmp_path / "score.yaml"
        config.write_text(f"ckpt_path: {folder / 'last.ckpt'}\n")
        options = ["--config", str(config)]
    fitting = ("--model.hidden_dim", "32", "--model.model_dt_s", "0.5")
    with pytest.warns(UserWarning) as warned:  # batch_size differs too, but it changes no input: not warned about
        line = _error_line(_trainer_command(subcommand, tmp_path, *fitting, "--data.map_radius_m", "40",
                                            "--data.num_history_steps", "30", *options, *_output(subcommand, tmp_path)),
                           capsys)  # fmt: skip
    split = {"predict": "test"}.get(subcommand, "val")
    assert line.startswith(f"vrd {subcommand}: error: {tmp_path / 'unused'}: no scenarios found for split '{split}'")
    assert [str(w.message) for w in warned if "in the checkpoint" in str(w.message)] == [
        f"data.{name} is {here!r} here but {there!r} in the checkpoint: the model was trained on other inputs than it "
        f"will see now" for name, here, there in (("num_history_steps", 30, 20), ("map_radius_m", 40.0, 30.0))
    ]


@pytest.mark.parametrize("subcommand", ["test", "validate", "predict"])
def test_scoring_a_trainable_model_without_a_checkpoint_warns_before_data_is_read(subcommand, tmp_path, capsys):
    """`vrd test --config configs/av2.yaml --metrics_out m.json`, --ckpt_path forgotten, scored VRD's random initial
    weights and wrote their metrics with no word of it (`--ckpt_path last` that finds none is refused for that). A
    warning says so, before any data is read; a model without weights (ConstantVelocity) is scored without one."""
    with pytest.warns(UserWarning) as warned:
        line = _error_line(_trainer_command(subcommand, tmp_path, *_output(subcommand, tmp_path)), capsys)
    split = {"predict": "test"}.get(subcommand, "val")
    assert line.startswith(f"vrd {subcommand}: error: {tmp_path / 'unused'}: no scenarios found for split '{split}'")
    assert [str(w.message) for w in warned if "--ckpt_path" in str(w.message)] == [
        f"vrd {subcommand} has no --ckpt_path: it runs VRD with its untrained (random) weights; give --ckpt_path FILE, "
        f"or last, to run a trained one"
    ]
    with warnings.catch_warnings(record=True) as constant_velocity:
        warnings.simplefilter("always")
        _error_line([subcommand, "--model=ConstantVelocity", *_trainer_command(subcommand, tmp_path)[4:],
                     *_output(subcommand, tmp_path)], capsys)  # fmt: skip
    assert not [w for w in constant_velocity if "--ckpt_path" in str(w.message)]


def test_a_predict_that_writes_nothing_is_refused_before_data_is_read(export_checkpoint, tmp_path, capsys):
    """`vrd predict --ckpt_path CKPT` without --predictions_out forecast the whole split, wrote nothing and said
    nothing (Lightning returns the forecasts to a caller the command line does not have), exit 0."""
    line = _error_line(["predict", "--ckpt_path", str(export_checkpoint), *_trainer_command("predict", tmp_path)[4:]],
                       capsys)  # fmt: skip
    assert line == ("vrd predict: error: vrd predict writes its forecasts only with --predictions_out FILE (or a "
                    "BasePredictionWriter in --trainer.callbacks): without one they would be computed and lost")


@pytest.mark.parametrize(("value", "words"), [
    ("", "--ckpt_path is empty: give a checkpoint file, or last"),
    ("hpc", '--ckpt_path hpc: Lightning cannot resolve it (`.test(ckpt_path="hpc")` is set but no HPC checkpoint '
            'was found): give a checkpoint file, or last'),
])
def test_a_ckpt_path_lightning_cannot_resolve_is_one_line(value, words, tmp_path, capsys):
    assert _error_line(_trainer_command("test", tmp_path, "--ckpt_path", value), capsys) == f"vrd test: error: {words}"


def test_a_missing_checkpoint_named_in_a_config_file_is_named(tmp_path, capsys):
    """A ``ckpt_path`` from ``--config`` (not the command line) is checked too, before the Trainer reads it."""
    config = tmp_path / "test.yaml"
    config.write_text(f"ckpt_path: {tmp_path / 'gone.ckpt'}\n")
    line = _error_line(_trainer_command("test", tmp_path, "--config", str(config)), capsys)
    assert line == f"vrd test: error: checkpoint not found: {tmp_path / 'gone.ckpt'} does not exist"


@pytest.mark.parametrize("alias", ["last", "best"])
def test_export_says_that_only_the_trainer_subcommands_resolve_last_and_best(alias, monkeypatch, tmp_path, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_info:
        export_main(["--ckpt_path", alias, "--out_dir", str(tmp_path / "out")])
    assert exit_info.value.code == 2
    assert (f"checkpoint not found: {alias} does not exist (--ckpt_path {alias} is resolved only by vrd fit, "
            f"validate, test and predict: give the checkpoint file") in capsys.readouterr().err


def test_checking_a_checkpoint_maps_its_tensors_instead_of_reading_them(export_checkpoint, monkeypatch, tmp_path):
    """A zip checkpoint's weights are memory-mapped (the Trainer reads them after the check, once); a legacy torch
    file, which cannot be mapped, is still read, weights-only."""
    from vrd_lightning.checkpoint_config import read_checkpoint

    legacy = tmp_path / "legacy.ckpt"
    torch.save({"state_dict": {"w": torch.arange(3.0)}}, legacy, _use_new_zipfile_serialization=False)
    real_load, calls = torch.load, []

    def load(*args, **kwargs):
        calls.append((Path(args[0]).name, kwargs.get("mmap"), kwargs.get("weights_only")))
        return real_load(*args, **kwargs)

    monkeypatch.setattr(torch, "load", load)
    assert read_checkpoint(export_checkpoint)["pytorch-lightning_version"]
    assert torch.equal(read_checkpoint(legacy)["state_dict"]["w"], torch.arange(3.0))
    assert calls == [(export_checkpoint.name, True, True), ("legacy.ckpt", False, True)]


def test_test_on_a_corrupt_last_checkpoint_asks_for_another(bad_checkpoints, tmp_path, capsys):
    """Outside fit, deleting the corrupt last.ckpt does not help (there is nothing to start afresh): the way out is
    another checkpoint."""
    source, words = bad_checkpoints["truncated"]
    folder = tmp_path / "run" / "checkpoints"
    folder.mkdir(parents=True)
    (folder / "last.ckpt").write_bytes(source.read_bytes())
    (folder / "epoch=0-step=2.ckpt").write_bytes(b"")
    line = _error_line(_trainer_command("test", tmp_path, "--ckpt_path", "last"), capsys)
    assert line.startswith(f"vrd test: error: checkpoint {folder / 'last.ckpt'} {words}")
    assert line.endswith(f"--ckpt_path last picked it (the newest last checkpoint in {folder}): give another "
                         f"checkpoint with --ckpt_path FILE ({folder} also holds epoch=0-step=2.ckpt)")


# --- settings that contradict each other or the data: one line naming the setting, exit 2, before any data is read --
CONTRADICTORY_SETTINGS = {
    "AV2 horizon beyond its 6 s future": (
        ["fit", "--data.horizon_s", "7.0"], "--data Av2DataModule: horizon_s is at most 6 s for AV2, got 7.0"),
    "model and data horizons differ in fit": (
        ["fit", "--model.horizon_s", "3.0"], "--model.horizon_s is 3 but --data.horizon_s is 6: `vrd fit` needs them equal"),
    "data horizon beyond the model's in test": (
        ["test", "--model.horizon_s", "3.0"],
        "--data.horizon_s is 6 but the model (--model.horizon_s) forecasts 3 s: the data's horizon must be at most the "
        "model's"),
    "model step not a multiple of 0.1 s": (
        ["fit", "--model.model_dt_s", "0.15"], "--model VRD: model_dt_s must be a multiple of 0.1 s, got 0.15"),
    "model step that does not divide the horizon": (
        ["fit", "--model.model_dt_s", "0.4", "--model.horizon_s", "3.0", "--data.horizon_s", "3.0"],
        "--model VRD: horizon_s 3.0 is not a whole number of model steps of 0.4"),
    "sequence length 0": (
        ["fit", "--model.sequence_length", "0"], "--model VRD: sequence_length must be at least 1 model step, got 0"),
    "batch size 0": (["fit", "--data.batch_size", "0"], "--data.batch_size must be at least 1, got 0"),
    "negative loader workers": (
        ["fit", "--data.num_workers", "-1"],
        "--data.num_workers must be at least 0 (0 loads in the training process), got -1"),
    "eval batch size 0": (["test", "--data.eval_batch_size", "0"], "--data.eval_batch_size must be at least 1, got 0"),
    "more evaluation worlds than targets": (
        ["validate", "--model.eval_num_worlds", "[1, 7]"],
        "--model VRD: eval_num_worlds must be in 1..num_targets (6), got [1, 7]"),
    "more predicted worlds than targets": (
        ["predict", "--predict_num_worlds", "7"],
        "--predict_num_worlds is 7, but must be 1 to 6 (the model's --model.num_targets)"),
    "no predicted world": (
        ["predict", "--predict_num_worlds", "0"],
        "--predict_num_worlds is 0, but must be 1 to 6 (the model's --model.num_targets)"),
    "a submission of 3 s forecasts": (
        ["predict", "--model.horizon_s", "3.0", "--data.horizon_s", "3.0", "--predictions_out", "out.parquet",
         "--predictions_format", "av2"],
        "--data.horizon_s is 3, but an Argoverse 2 submission (--predictions_format av2) needs 6 s forecasts (60 "
        "steps): set --data.horizon_s 6.0, or write the forecast table (--predictions_format parquet or jsonl)"),
    "a submission of inD forecasts": (
        ["predict", "--data=InDDataModule", "--predictions_out", "out.parquet", "--predictions_format", "av2"],
        "--data is InDDataModule, but an Argoverse 2 submission (--predictions_format av2) holds Argoverse 2 scenes "
        "only: write the forecast table (--predictions_format parquet or jsonl)"),
    "a forecast file of no format": (
        ["predict", "--data=InDDataModule", "--predictions_out", "out.csv"],
        "--predictions_out out.csv: its suffix .csv names no format: end it with .parquet or .jsonl, or give "
        "--predictions_format (av2, parquet, jsonl)"),
}


@pytest.mark.parametrize("case", CONTRADICTORY_SETTINGS)
def test_contradictory_settings_are_one_line_naming_the_setting(case, tmp_path, capsys):
    """Refused while the classes are built: the data root does not exist, so reading any data would fail otherwise."""
    (subcommand, *flags), message = CONTRADICTORY_SETTINGS[case]
    with pytest.raises(SystemExit) as exit_info:
        vrd_main([
            subcommand, "--model=VRD", "--model.hidden_dim", "16", "--data=Av2DataModule",
            "--data.data_root", str(tmp_path / "absent"), "--data.num_workers", "0", "--trainer.logger", "false",
            "--trainer.default_root_dir", str(tmp_path / "run"), *flags,
        ])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines()[-1] == f"vrd {subcommand}: error: {message}"
    # (In-process runs share logging handlers, so stderr may hold a logging error of an earlier test: no "Traceback"
    # check here; the subprocess tests of test_cli.py see the whole stderr.)
    assert "Does not validate against any of the Union subtypes" not in err


def test_a_validation_split_that_does_not_exist_is_refused_before_the_training_split_is_preprocessed(
    generated_av2_root, tmp_path, capsys
):
    with pytest.raises(SystemExit) as exit_info:
        vrd_main([
            "fit", "--model=VRD", "--model.hidden_dim", "16", "--data=Av2DataModule",
            "--data.data_root", str(generated_av2_root), "--data.val_split", "valid", "--data.num_workers", "0",
            "--data.cache_dir", str(tmp_path / "cache"), "--trainer.logger", "false",
            "--trainer.default_root_dir", str(tmp_path / "run"), "--trainer.fast_dev_run", "1",
        ])
    assert exit_info.value.code == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line == (
        f"vrd fit: error: {generated_av2_root}: no scenarios found for split 'valid' (--data.val_split is 'valid'; "
        f"is --data.data_root an Av2DataModule dataset?)"
    )
    assert not list(tmp_path.glob("cache/**/*.npz"))  # the training split was not preprocessed first


@pytest.mark.parametrize("data", ["InDDataModule", "InteractionDataModule"])
def test_a_split_name_the_dataset_does_not_have_names_the_setting(data, generated_ind_root, tmp_path, capsys):
    from datamodules.generate.interaction_format import generate_interaction_dataset

    root, layout = generated_ind_root, []
    if data == "InteractionDataModule":
        root = tmp_path / "interaction"
        generate_interaction_dataset(root, 1, seed=0, num_workers=1, progress=False)
        layout = ["--data.layout", "recordings"]  # the generator writes both layouts, which "auto" refuses to guess
    with pytest.raises(SystemExit) as exit_info:
        vrd_main([
            "test", "--model=ConstantVelocity", f"--data={data}", "--data.data_root", str(root), *layout,
            "--data.test_split", "testing", "--data.num_workers", "0", "--data.cache_dir", str(tmp_path / "cache"),
            "--trainer.logger", "false", "--trainer.default_root_dir", str(tmp_path / "run"),
        ])
    assert exit_info.value.code == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    title = "inD" if data == "InDDataModule" else "INTERACTION"
    assert line == f"vrd test: error: --data.test_split is 'testing', but {title} has splits ('train', 'val', 'test')"


def test_a_plot_of_a_diverged_dream_is_drawn_and_says_so(tmp_path, monkeypatch):
    """A NaN dream (a diverged checkpoint) framed the axes with NaN limits: matplotlib's ValueError traceback in
    `vrd plot`, and at the end of `vrd demo`, before its results.json was written. The scene is drawn (map,
    histories, ground truth), framed on what is finite, and its title says the dream is not."""
    import matplotlib.image

    from tests.model_fixtures import straight_batch
    from vrd_lightning.plotting import plot_scene

    from matplotlib.axes import Axes

    titles, set_title = [], Axes.set_title
    monkeypatch.setattr(Axes, "set_title", lambda axes, text, **kw: (titles.append(text), set_title(axes, text, **kw))[1])
    batch = straight_batch()
    forecast = torch.full((batch.batch_size, batch.agent_history.shape[1], 60, 2), float("nan"))
    path = plot_scene(batch, 0, forecast, tmp_path / "diverged.png")
    image = matplotlib.image.imread(path)
    assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100
    assert titles == [f"{batch.scenario_id[0]}\nthe dream is not finite (a diverged model?)"]


def test_a_plot_measures_only_agents_with_ground_truth(tmp_path, monkeypatch):
    """`vrd plot --split test` (AV2's test split has no futures) titled each scene with errors against the zero
    padding where the truth would be (minADE1 30.85 m). The title errors count only scored agents with ground truth
    at every step, as the metrics do, and say so where none has any."""
    from matplotlib.axes import Axes

    from tests.model_fixtures import straight_batch
    from vrd_lightning.plotting import plot_scene, scene_errors

    titles, set_title = [], Axes.set_title
    monkeypatch.setattr(Axes, "set_title", lambda axes, text, **kw: (titles.append(text), set_title(axes, text, **kw))[1])
    batch = straight_batch()
    forecast = batch.agent_future[..., :60, :2].clone()
    forecast[:, :, :, 0] += 1.0  # 1 m off the truth at every step
    batch.agent_future_mask[0] = False
    plot_scene(batch, 0, forecast, tmp_path / "no_truth.png")
    assert titles == [f"{batch.scenario_id[0]}\nno scored agent has ground truth here: nothing to measure"]
    truth = np.zeros((2, 3, 2))
    dream = truth + [[[1.0, 0.0]]]
    mask = np.array([[True, True, True], [True, True, False]])
    assert scene_errors(dream, truth, np.array([True, True]), mask) == (1.0, 1.0)
    dream[1] = 40.0  # the agent without truth at its last step is not measured
    assert scene_errors(dream, truth, np.array([True, True]), mask) == (1.0, 1.0)


def test_a_plot_killed_while_written_keeps_the_previous_png(tmp_path, monkeypatch):
    """savefig wrote the PNG in place: a kill (or a full disk) mid-write left a truncated picture where the last
    one was. It is written beside it and renamed over it."""
    from matplotlib.figure import Figure

    from tests.model_fixtures import straight_batch
    from vrd_lightning.plotting import plot_scene

    def killed_mid_write(figure, target, **kwargs):
        handle = target if hasattr(target, "write") else open(target, "wb")
        handle.write(b"\x89PNG half")
        raise KeyboardInterrupt

    monkeypatch.setattr(Figure, "savefig", killed_mid_write)
    path = tmp_path / "scene.png"
    path.write_bytes(b"the previous picture")
    batch = straight_batch()
    with pytest.raises(KeyboardInterrupt):
        plot_scene(batch, 0, torch.zeros(batch.batch_size, batch.agent_history.shape[1], 60, 2), path)
    assert path.read_bytes() == b"the previous picture" and [p.name for p in tmp_path.iterdir()] == ["scene.png"]


@pytest.mark.parametrize("probabilities", [[0.3, 0.1, 0.2, 0.1, 0.2, 0.1], [0.5, 0.5, 0.0, 0.0, 0.0, 0.0], [1 / 6] * 6])
def test_submission_worlds_stay_joint_through_av2s_reader(probabilities, tmp_path):
    """Read back by av2's own ChallengeSubmission.from_parquet (which sorts rows by probability), world k of every
    track is still the same joint world, also when probabilities tie; probabilities sum to 1, most probable first."""
    from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

    from vrd_lightning.submission import build_submission

    num_scenes, num_worlds, num_agents = 2, 6, 25
    trajectories = torch.zeros(num_scenes, num_worlds, num_agents, 60, 2, dtype=torch.float64)
    trajectories[..., 0] = torch.arange(num_worlds, dtype=torch.float64)[:, None, None]  # x = the world's index
    trajectories[..., 1] = torch.arange(num_agents, dtype=torch.float64)[:, None]  # y = the agent's row
    scored = torch.ones(num_scenes, num_agents, dtype=torch.bool)
    scored[1, 3] = False
    output = {
        "scenario_id": ["s0", "s1"], "track_ids": [[f"t{a}" for a in range(num_agents)]] * num_scenes,
        "scored_mask": scored, "trajectories": trajectories,
        "probabilities": torch.tensor([probabilities] * num_scenes, dtype=torch.float64),
    }
    path = tmp_path / "submission.parquet"
    build_submission([output]).to_parquet(path)
    submission = ChallengeSubmission.from_parquet(path)
    expected_order = np.argsort(-np.asarray(probabilities), kind="stable")
    for scenario_id, (read_probabilities, tracks) in submission.predictions.items():
        assert read_probabilities == pytest.approx(np.asarray(probabilities)[expected_order], abs=1e-8)
        assert read_probabilities.sum() == pytest.approx(1.0, abs=1e-12)
        assert len(tracks) == (num_agents if scenario_id == "s0" else num_agents - 1)
        for track_id, worlds in tracks.items():
            assert worlds.shape == (num_worlds, 60, 2)
            assert (worlds[:, :, 0] == expected_order[:, None]).all(), track_id  # the same world for every track
            assert (worlds[:, :, 1] == int(track_id[1:])).all()


def test_model_flags_the_checkpoints_weights_do_not_fit_are_refused_before_data_is_read(export_checkpoint, tmp_path,
                                                                                        capsys):
    """`--ckpt_path` with a `--model.hidden_dim` other than the checkpoint's: one line naming the setting, both
    values and a weight that does not fit, instead of torch's size-mismatch screen after the data is preprocessed."""
    with pytest.raises(SystemExit) as exit_info:
        vrd_main([
            "test", "--ckpt_path", str(export_checkpoint), "--model.hidden_dim", "16",
            "--data.data_root", str(tmp_path / "absent"), "--data.num_workers", "0", "--trainer.logger", "false",
            "--trainer.default_root_dir", str(tmp_path / "run"),
        ])
    assert exit_info.value.code == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    weights = torch.load(export_checkpoint, weights_only=True)["state_dict"]
    name = "model.encoder.agent_subgraph.layers.0.0.weight"
    assert line == (
        f"vrd test: error: checkpoint {export_checkpoint}: its weights do not fit the model of these settings "
        f"(--model.hidden_dim is 16 here but 32 in the checkpoint): {name} {tuple(weights[name].shape)} in the "
        f"checkpoint, ({weights[name].shape[0] // 2}, {weights[name].shape[1]}) here; drop those flags to use the "
        f"checkpoint's"
    )


def test_a_data_root_of_another_dataset_names_the_split_settings(generated_ind_root, tmp_path, capsys):
    """Av2DataModule on an inD folder: the line names the folder, the split and the settings that chose it."""
    with pytest.raises(SystemExit) as exit_info:
        vrd_main([
            "test", "--model=ConstantVelocity", "--data=Av2DataModule", "--data.data_root", str(generated_ind_root),
            "--data.num_workers", "0", "--data.cache_dir", str(tmp_path / "cache"), "--trainer.logger", "false",
            "--trainer.default_root_dir", str(tmp_path / "run"),
        ])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        f"vrd test: error: {generated_ind_root}: no scenarios found for split 'val' (--data.val_split and "
        f"--data.test_split are 'val'; is --data.data_root an Av2DataModule dataset?); it looks like a levelX (inD, "
        f"rounD, exiD or highD) dataset, but --data is Av2DataModule"
    )


@pytest.mark.parametrize("data", ["Av2DataModule", "InDDataModule", "RounDDataModule", "InteractionDataModule"])
@pytest.mark.parametrize("root", ["absent", "a file"])
def test_a_data_root_that_is_no_folder_says_so_naming_it(data, root, tmp_path, capsys):
    """A --data.data_root that does not exist said "no scenarios found for split 'val' (...; is --data.data_root an
    Av2DataModule dataset?)" (inD: "data_root/data: not found"), as if it held another dataset; every DataModule says
    the folder is not there (or is a file), naming it."""
    path = tmp_path / root.replace(" ", "_")
    if root == "a file":
        path.write_text("not a dataset")
    line = _error_line(["test", "--model=ConstantVelocity", f"--data={data}", "--data.data_root", str(path),
                        "--data.num_workers", "0", "--trainer.logger", "false",
                        "--trainer.default_root_dir", str(tmp_path / "run")], capsys)  # fmt: skip
    problem = "is a file, not a folder" if root == "a file" else "does not exist"
    # INTERACTION finds its layout when it is built: jsonargparse's error names the class.
    prefix = "--data InteractionDataModule: " if data == "InteractionDataModule" else ""
    assert line == f"vrd test: error: {prefix}{path}: the --data.data_root folder {problem}"


def test_a_mixtures_and_plots_data_root_that_does_not_exist_names_their_flags(export_checkpoint, tmp_path, capsys):
    from datamodules.av2_datamodule import Av2DataModule
    from datamodules.errors import NoSourcesError
    from datamodules.ind_datamodule import InDDataModule
    from datamodules.mixed import MixedDataModule

    mixed = MixedDataModule({"av2": Av2DataModule(str(tmp_path / "gone")), "ind": InDDataModule(str(tmp_path))})
    with pytest.raises(NoSourcesError) as error:
        mixed.children["av2"].check_split_exists("val")
    assert str(error.value) == f"{tmp_path / 'gone'}: the --data.datasets.av2.init_args.data_root folder does not exist"
    line = _error_line(["plot", "--ckpt_path", str(export_checkpoint), "--data_root", str(tmp_path / "gone"),
                        "--out_dir", str(tmp_path / "plots")], capsys)  # fmt: skip
    assert line == f"vrd plot: error: {tmp_path / 'gone'}: the --data_root folder does not exist"
    assert not (tmp_path / "plots").exists()


def test_a_leading_tilde_of_a_config_files_data_root_is_the_home_folder(tmp_path, monkeypatch, capsys):
    """``data_root: ~/datasets/av2`` in a YAML config reached the DataModule unexpanded (no shell reads a config):
    a folder named "~" that is not there. It is the home folder, as in a shell (the cache beside it too)."""
    monkeypatch.setenv("HOME", str(tmp_path))
    (tmp_path / "datasets" / "av2").mkdir(parents=True)
    monkeypatch.chdir(tmp_path / "datasets")  # where no folder named "~" is
    config = tmp_path / "test.yaml"
    config.write_text("data:\n  class_path: Av2DataModule\n  init_args:\n    data_root: ~/datasets/av2\n"
                      "    cache_dir: ~/cache\n")
    line = _error_line(["test", "--model=ConstantVelocity", "--config", str(config), "--data.num_workers", "0",
                        "--trainer.logger", "false", "--trainer.default_root_dir", str(tmp_path / "run")], capsys)
    root = tmp_path / "datasets" / "av2"
    assert line == (f"vrd test: error: {root}: no scenarios found for split 'val' (--data.val_split and "
                    f"--data.test_split are 'val'; is --data.data_root an Av2DataModule dataset?)")
    from datamodules.ind_datamodule import InDDataModule

    datamodule = InDDataModule("~/datasets/ind", cache_dir="~/cache")
    assert (datamodule.data_root, datamodule.cache_dir) == (tmp_path / "datasets" / "ind", tmp_path / "cache")


def test_plot_and_export_expand_a_leading_tilde_of_their_paths(export_checkpoint, tmp_path, monkeypatch, capsys):
    """`vrd plot --data_root=~/data` (no shell expands a ~ after =) read a folder named "~"; --ckpt_path and
    --out_dir likewise, of plot and of export: each is the home folder's."""
    import shutil

    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.chdir(tmp_path / "..")
    shutil.copy(export_checkpoint, tmp_path / "model.ckpt")
    (tmp_path / "data").mkdir()
    line = _error_line(["plot", "--ckpt_path=~/model.ckpt", "--data_root=~/data", "--out_dir=~/plots"], capsys)
    assert line == (f"vrd plot: error: {tmp_path / 'data'}: no scenarios found for split 'val' (--split is 'val'; "
                    f"is --data_root an Av2DataModule dataset?)")
    (tmp_path / "afile").write_text("x")
    line = _error_line(["export", "--ckpt_path=~/model.ckpt", "--out_dir=~/afile", "--no-check"], capsys)
    assert line == f"vrd export: --out_dir {tmp_path / 'afile'} cannot be made a folder: a file of that name is there"


def test_a_checkpoint_run_on_another_datasets_folder_says_which_it_looks_like(datamodule_checkpoint,
                                                                              generated_av2_root, export_checkpoint,
                                                                              generated_ind_root, tmp_path, capsys):
    """An inD checkpoint run on an AV2 folder said only "av2/data: not found (expected data_root/data/XX_tracks.csv,
    ...)"; an AV2 one on an inD folder "no scenarios found". Each adds the dataset the folder looks like and the
    checkpoint's DataModule; INTERACTION's recordings are told too."""
    from datamodules.ind_datamodule import InDDataModule

    ind_checkpoint = datamodule_checkpoint(InDDataModule(str(generated_ind_root)))
    line = _error_line(["test", "--ckpt_path", str(ind_checkpoint), "--data.data_root", str(generated_av2_root),
                        "--data.num_workers", "0", "--trainer.logger", "false",
                        "--trainer.default_root_dir", str(tmp_path / "run")], capsys)  # fmt: skip
    assert line == (f"vrd test: error: {generated_av2_root / 'data'}: not found (expected data_root/data/XX_tracks.csv, "
                    f"...); it looks like an Argoverse 2 dataset, but the checkpoint's DataModule is InDDataModule")
    line = _error_line(["plot", "--ckpt_path", str(export_checkpoint), "--data_root", str(generated_ind_root),
                        "--out_dir", str(tmp_path / "plots")], capsys)  # fmt: skip
    assert line == (f"vrd plot: error: {generated_ind_root}: no scenarios found for split 'val' (--split is 'val'; is "
                    f"--data_root an Av2DataModule dataset?); it looks like a levelX (inD, rounD, exiD or highD) "
                    f"dataset, but the checkpoint's DataModule is Av2DataModule")
    interaction = tmp_path / "interaction"
    (interaction / "recorded_trackfiles" / "DR_USA_Roundabout_FT").mkdir(parents=True)
    line = _error_line(["plot", "--ckpt_path", str(export_checkpoint), "--data_root", str(interaction),
                        "--out_dir", str(tmp_path / "plots")], capsys)  # fmt: skip
    assert line.endswith("; it looks like an INTERACTION dataset, but the checkpoint's DataModule is Av2DataModule")
    assert not (tmp_path / "plots").exists()


def test_a_submission_of_nan_forecasts_is_refused_naming_the_scenario_and_track():
    """av2's ChallengeSubmission takes NaN trajectories; the writer refuses them (a track that is not scored may
    hold anything: it is not written)."""
    from vrd_lightning.submission import build_submission

    trajectories = torch.zeros(1, 2, 3, 60, 2, dtype=torch.float64)
    trajectories[0, 1, 2, 30, 0] = float("nan")
    output = {"scenario_id": ["s0"], "track_ids": [["a", "b", "c"]], "trajectories": trajectories.clone(),
              "scored_mask": torch.tensor([[True, True, False]]), "probabilities": torch.tensor([[0.6, 0.4]])}
    assert sorted(build_submission([output]).predictions["s0"][1]) == ["a", "b"]
    output["scored_mask"] = torch.tensor([[True, True, True]])
    with pytest.raises(ValueError, match=r"^scenario s0: the forecasts of 1 scored track\(s\), first c, hold NaN or "
                                         r"infinite positions \(a diverged model\?\); no submission written$"):
        build_submission([output])


def test_the_caches_scene_files_are_atomic_but_not_fsynced(monkeypatch, tmp_path):
    """A scene file is rebuildable and on preprocessing's hot path: renamed into place whole, without the fsyncs
    that every other atomic write makes (the cache extracts an empty or missing one again)."""
    import datamodules.scene as scene_module
    from tests.model_fixtures import straight_road_scene

    fsyncs = []
    monkeypatch.setattr(scene_module.os, "fsync", lambda fd: fsyncs.append(fd))
    scene = straight_road_scene(seed=0)
    scene.save(tmp_path / "s.npz")
    assert fsyncs == [] and not list(tmp_path.glob(".*.tmp"))
    assert type(scene).load(tmp_path / "s.npz").scenario_id == scene.scenario_id
    scene_module.write_atomic(tmp_path / "m.json", lambda handle: handle.write(b"{}"))
    assert len(fsyncs) == 2  # the file, then its folder


@pytest.fixture
def remote_checkpoints(bad_checkpoints, export_checkpoint):
    """name -> (a memory:// URL: fsspec's in-process file system stands for s3:// or https://, the words the error
    must say); "good" is :func:`export_checkpoint`."""
    import fsspec

    memory = fsspec.filesystem("memory")
    files = {"good": (export_checkpoint, "")} | {case: bad_checkpoints[case] for case in ("truncated", "pickle")}
    urls = {}
    for case, (path, words) in files.items():
        url = f"memory://bucket/{case.replace(' ', '_')}/{path.name}"
        memory.pipe(url, path.read_bytes())
        urls[case] = (url, words)
    urls["missing"] = ("memory://bucket/absent/x.ckpt", "does not exist")
    yield urls
    memory.rm("memory://bucket", recursive=True)


@pytest.mark.parametrize("case", ["missing", "truncated", "pickle"])
def test_a_bad_remote_checkpoint_is_one_line_naming_the_url(case, remote_checkpoints, tmp_path, capsys):
    """A URL went unchecked to the Trainer (which unpickles an https:// checkpoint with weights_only=False), after
    preprocessing, and failed with a traceback; now it is downloaded and checked as a file is, before any data."""
    url, words = remote_checkpoints[case]
    with pytest.raises(SystemExit) as exit_info:
        vrd_main(["test", "--ckpt_path", url, "--data.data_root", str(tmp_path / "absent"), "--data.num_workers", "0"])
    assert exit_info.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith("vrd test: error: ") and url in last and words in last
    assert not (tmp_path / "unpickled").exists()


def test_a_remote_checkpoint_without_its_fsspec_backend_names_the_url(tmp_path, capsys):
    import importlib.util

    if importlib.util.find_spec("s3fs") is not None:
        pytest.skip("s3fs is installed: s3:// would reach the network")
    with pytest.raises(SystemExit) as exit_info:
        vrd_main(["test", "--ckpt_path", "s3://nope/x.ckpt", "--data.data_root", str(tmp_path / "absent")])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        "vrd test: error: checkpoint s3://nope/x.ckpt cannot be downloaded: Install s3fs to access S3"
    )


def test_a_remote_checkpoint_describes_its_model_and_the_trainer_loads_the_checked_copy(remote_checkpoints,
                                                                                        export_checkpoint, tmp_path):
    """The URL's checkpoint gives the config as a file's does, and the Trainer is handed the local copy that
    weights_only=True read, not the URL."""
    import yaml
    from lightning.pytorch import Trainer

    from vrd_lightning.checkpoint_config import check_resolved_checkpoint, with_checkpoint_config

    url, _ = remote_checkpoints["good"]
    args, sections = with_checkpoint_config(["test", "--ckpt_path", url])
    saved = torch.load(export_checkpoint, weights_only=True)
    assert sections["model"]["init_args"]["hidden_dim"] == saved["hyper_parameters"]["hidden_dim"] == 32
    assert yaml.safe_load(args[args.index("--config") + 1]) == sections
    trainer = Trainer(logger=False, default_root_dir=tmp_path, enable_progress_bar=False)
    local = Path(check_resolved_checkpoint(trainer, "test", url))
    assert "://" not in str(local) and local.read_bytes() == export_checkpoint.read_bytes()


def _output_cases(tmp_path: Path) -> dict:
    """name -> (subcommand and flags, the error line's message)."""
    folder = tmp_path / "out"
    folder.mkdir()
    a_file = tmp_path / "m.json"
    a_file.write_text("{}")
    return {
        "metrics into a folder": (["test", "--metrics_out", str(folder)],
                                  f"--metrics_out {folder} is a directory: the file cannot be written there"),
        "metrics under a file": (["test", "--metrics_out", str(a_file / "x.json")],
                                 f"--metrics_out {a_file / 'x.json'} is under {a_file}, which is a file: the file "
                                 f"cannot be written there"),
        "empty metrics path": (["test", "--metrics_out="], "--metrics_out is empty: give a file"),
        "submission into a folder": (["predict", "--predictions_out", str(folder)],
                                     f"--predictions_out {folder} is a directory: the file cannot be written there"),
        "metrics of fit": (["fit", "--metrics_out", str(a_file)],
                           "--metrics_out is written by vrd validate and test only; vrd fit would ignore it"),
        "submission of test": (["test", "--predictions_out", "s.parquet"],
                               "--predictions_out is written by vrd predict only; vrd test would ignore it"),
        "predicted worlds of test": (["test", "--predict_num_worlds", "6"],
                                     "--predict_num_worlds is used by vrd predict only; vrd test scores "
                                     "--model.init_args.eval_num_worlds"),
        "prediction format of test": (["test", "--predictions_format", "jsonl"],
                                      "--predictions_format is the format of --predictions_out, which vrd test is not "
                                      "given (vrd predict writes it)"),
        "prediction format without a file": (["predict", "--predictions_format", "parquet"],
                                             "--predictions_format is the format of --predictions_out, which vrd "
                                             "predict is not given"),
    }  # fmt: skip


@pytest.mark.parametrize("case", ["metrics into a folder", "metrics under a file", "empty metrics path",
                                  "submission into a folder", "metrics of fit", "submission of test",
                                  "predicted worlds of test", "prediction format of test",
                                  "prediction format without a file"])  # fmt: skip
def test_an_output_option_that_cannot_be_written_or_would_be_ignored_is_refused_first(case, tmp_path, capsys):
    """A --metrics_out folder was an IsADirectoryError traceback after the whole test run, its results lost; an
    output option of another subcommand was ignored without a word. Both are refused before any data is read (the
    data root does not exist)."""
    (subcommand, *flags), message = _output_cases(tmp_path)[case]
    with pytest.raises(SystemExit) as exit_info:
        vrd_main([
            subcommand, "--model=ConstantVelocity", "--data=Av2DataModule", "--data.data_root", str(tmp_path / "absent"),
            "--data.num_workers", "0", "--trainer.logger", "false", "--trainer.default_root_dir", str(tmp_path / "run"),
            *flags,
        ])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == f"vrd {subcommand}: error: {message}"


@pytest.mark.parametrize("subcommand, option, limit", [
    ("test", "metrics_out", "0"), ("validate", "metrics_out", "0.0"), ("predict", "predictions_out", "0"),
])
def test_an_output_of_a_run_limited_to_no_batch_is_refused_first(subcommand, option, limit, tmp_path, capsys):
    """`vrd test --trainer.limit_test_batches 0 --metrics_out m.json` ran no batch and replaced m.json by `{}`
    ("metrics written"), exit 0; `vrd predict` so limited wrote no submission at all, without a word. Refused before
    any data is read (the data root does not exist), the file there left as it was."""
    out = tmp_path / "earlier.out"
    out.write_text("an earlier run's results")
    limit_flag = {"validate": "limit_val_batches"}.get(subcommand, f"limit_{subcommand}_batches")
    with pytest.raises(SystemExit) as exit_info:
        vrd_main([
            subcommand, "--model=ConstantVelocity", "--data=Av2DataModule", "--data.data_root", str(tmp_path / "absent"),
            "--data.num_workers", "0", "--trainer.logger", "false", "--trainer.default_root_dir", str(tmp_path / "run"),
            f"--trainer.{limit_flag}", limit, f"--{option}", str(out),
        ])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        f"vrd {subcommand}: error: --{option} {out}: --trainer.{limit_flag} is {float(limit):g}, so vrd {subcommand} "
        f"runs no batch and has nothing to write: give it a positive number of batches (or a fraction), or leave it "
        f"out"
    )
    assert out.read_text() == "an earlier run's results"


@pytest.mark.parametrize("subcommand", ["fit", "test"])
def test_trainer_settings_lightning_refuses_are_one_line(subcommand, tmp_path, capsys):
    """`--trainer.devices 0` (and any Trainer setting Lightning refuses while building the Trainer) was Lightning's
    MisconfigurationException traceback; it is one line naming --trainer and Lightning's reason, exit 2."""
    line = _error_line([subcommand, "--model=ConstantVelocity", *_trainer_command(subcommand, tmp_path)[4:],
                        "--trainer.accelerator", "cpu", "--trainer.devices", "0"], capsys)  # fmt: skip
    assert line == (f"vrd {subcommand}: error: --trainer: `Trainer(devices='0')` value is not a valid input using cpu "
                    f"accelerator.")


@pytest.mark.parametrize("subcommand, option, given", [
    ("test", "metrics_out", "file"), ("predict", "predictions_out", "file"), ("validate", "metrics_out", "last"),
])
def test_an_output_that_is_the_checkpoint_read_is_refused_first(subcommand, option, given, export_checkpoint,
                                                               tmp_path, capsys):
    """`vrd test --ckpt_path run/last.ckpt --metrics_out run/last.ckpt` (a slip of tab completion) replaced the
    trained checkpoint by the metrics JSON after the run. Refused before any data is read, the checkpoint kept."""
    folder = tmp_path / "run" / "checkpoints"
    folder.mkdir(parents=True)
    checkpoint = folder / "last.ckpt"
    checkpoint.write_bytes(export_checkpoint.read_bytes())
    fitting = ("--model.hidden_dim", "32", "--model.model_dt_s", "0.5")
    line = _error_line(_trainer_command(subcommand, tmp_path, *fitting, "--ckpt_path",
                                        "last" if given == "last" else str(checkpoint), f"--{option}", str(checkpoint)),
                       capsys)  # fmt: skip
    assert line == (f"vrd {subcommand}: error: --{option} {checkpoint} is the checkpoint the command reads "
                    f"(--ckpt_path {checkpoint}): writing there would replace it")
    assert checkpoint.read_bytes() == export_checkpoint.read_bytes()


def test_scoring_into_the_fits_folder_keeps_the_fits_config(generated_av2_root, tmp_path):
    """`vrd test --trainer.default_root_dir RUN` (as the demo scores each of its runs) replaced the config.yaml that
    `vrd fit` saved there, the record of how the checkpoints were trained, by the test's. The test's config is saved
    beside it, as config_test.yaml."""
    import yaml

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text("the fit's config\n")
    out = tmp_path / "m.json"
    vrd_main(["test", "--model=ConstantVelocity", "--data=Av2DataModule", "--data.data_root", str(generated_av2_root),
              "--data.cache_dir", str(tmp_path / "cache"), "--data.num_workers", "0", "--data.preprocess_workers", "1",
              "--trainer.limit_test_batches", "1", "--trainer.logger", "false", "--trainer.enable_progress_bar",
              "false", "--trainer.default_root_dir", str(run), "--metrics_out", str(out)])  # fmt: skip
    assert (run / "config.yaml").read_text() == "the fit's config\n"
    assert yaml.safe_load((run / "config_test.yaml").read_text())["metrics_out"] == str(out)


def test_validate_writes_its_metrics_out(generated_av2_root, tmp_path):
    """`vrd validate --metrics_out` wrote nothing (only test wrote the file); it writes the validation split's
    metrics, the same as `vrd test` of that split."""
    import json

    common = ["--model=ConstantVelocity", "--data=Av2DataModule", "--data.data_root", str(generated_av2_root),
              "--data.num_workers", "0", "--data.cache_dir", str(tmp_path / "cache"), "--trainer.logger", "false",
              "--trainer.enable_progress_bar", "false", "--trainer.default_root_dir", str(tmp_path / "run")]  # fmt: skip
    vrd_main(["validate", *common, "--metrics_out", str(tmp_path / "val.json")])
    vrd_main(["test", *common, "--data.test_split", "val", "--metrics_out", str(tmp_path / "test.json")])
    validation = json.loads((tmp_path / "val.json").read_text())
    assert validation == json.loads((tmp_path / "test.json").read_text())
    assert validation["num_scenarios"] == len([p for p in (generated_av2_root / "val").iterdir() if p.is_dir()])
    # README: validate, test and predict save their configs as config_validate.yaml and so on; fit's is config.yaml
    assert sorted(p.name for p in (tmp_path / "run").glob("*.yaml")) == ["config_test.yaml", "config_validate.yaml"]


def test_logging_callbacks_are_left_out_of_a_fit_without_logger(tmp_path):
    """`vrd fit --config configs/av2.yaml --trainer.logger false` preprocessed the data and then died with Lightning's
    MisconfigurationException traceback (its LearningRateMonitor needs a logger); the callbacks that only log are
    left out, with a warning, and every other callback is kept."""
    from types import SimpleNamespace

    from lightning.fabric.utilities.exceptions import MisconfigurationException
    from lightning.pytorch.callbacks import DeviceStatsMonitor, LearningRateMonitor, ModelCheckpoint

    from vrd_lightning.cli import drop_logging_callbacks_without_logger

    checkpoint = ModelCheckpoint(dirpath=tmp_path)
    # The two Trainer attributes involved (a real Trainer costs seconds to build).
    trainer = SimpleNamespace(loggers=[], callbacks=[LearningRateMonitor(), checkpoint, DeviceStatsMonitor()])
    with pytest.raises(MisconfigurationException, match="has no logger"):
        LearningRateMonitor().on_train_start(trainer)  # what training start did
    with pytest.warns(UserWarning, match=r"^--trainer.logger is false: the DeviceStatsMonitor, LearningRateMonitor "
                                         r"callback only logs, so it is left out$"):
        drop_logging_callbacks_without_logger(trainer)
    assert not [c for c in trainer.callbacks if isinstance(c, (LearningRateMonitor, DeviceStatsMonitor))]
    assert checkpoint in trainer.callbacks
    logged = SimpleNamespace(loggers=[object()], callbacks=[LearningRateMonitor()])
    drop_logging_callbacks_without_logger(logged)  # a Trainer with a logger keeps it
    assert any(isinstance(c, LearningRateMonitor) for c in logged.callbacks)


def test_a_command_line_run_does_not_warn_against_its_own_arguments(monkeypatch, tmp_path, recwarn):
    """Every `vrd fit|validate|test|predict` from a shell printed Lightning's "To prevent mistakes it is not
    recommended to provide both args and command line arguments" (vrd passes the command line on as args)."""
    argv = ["test", "--model=ConstantVelocity", "--data.data_root", str(tmp_path / "absent"), "--trainer.logger", "false"]
    monkeypatch.setattr("sys.argv", ["vrd", *argv])
    with pytest.raises(SystemExit):
        vrd_main()  # as the console script runs it: the arguments from sys.argv
    assert not [w for w in recwarn if "args parameter is intended" in str(w.message)]


@pytest.mark.parametrize("case", ["no scenes", "negative scenes", "out_dir is a file"])
def test_bad_plot_arguments_are_usage_errors_naming_the_argument(case, export_checkpoint, tmp_path, capsys):
    """`vrd plot --num_scenes 0` was a "cannot batch an empty list of scenes" traceback after loading the model and
    the data, and an --out_dir that is a file a FileExistsError traceback."""
    a_file = tmp_path / "notes.txt"
    a_file.write_text("mine")
    flags, message = {
        "no scenes": (["--num_scenes", "0"], "argument --num_scenes: must be positive, got '0'"),
        "negative scenes": (["--num_scenes", "-2"], "argument --num_scenes: must be positive, got '-2'"),
        "out_dir is a file": (["--out_dir", str(a_file)], f"argument --out_dir: {a_file} is a file, not a folder"),
    }[case]
    with pytest.raises(SystemExit) as exit_info:
        vrd_main(["plot", "--ckpt_path", str(export_checkpoint), "--data_root", str(tmp_path), *flags])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == f"vrd plot: error: {message}"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"] and a_file.read_text() == "mine"


@pytest.mark.parametrize("command, flags, message", [
    ("plot", ["--num_scenes", "0"], "argument --num_scenes: must be positive, got '0'"),
    ("plot", [], "the following arguments are required: --ckpt_path, --data_root (`vrd plot --help` lists the "
                 "options)"),
    ("export", ["--ckpt_path", "x.ckpt", "--out_dir", "out", "--bogus"],
     "unrecognized arguments: --bogus (`vrd export --help` lists the options)"),
    ("export", ["--ckpt_path", "x.ckpt", "--out_dir", "out", "--precision", "fp8"],
     "argument --precision: invalid choice: 'fp8' (choose from " + ", ".join(repr(p.value) for p in Precision) + ")"),
    ("generate av2", ["--out", "out", "--num-scenarios", "0"], "argument --num-scenarios: must be positive, got '0'"),
], ids=["plot bad value", "plot missing", "export unknown", "export bad choice", "generate bad value"])
def test_plot_and_export_usage_errors_are_one_line_without_argparses_usage(command, flags, message, capsys):
    """`vrd plot`, `vrd export` and `vrd generate` printed argparse's usage (2-3 lines) above their error line; the
    Lightning subcommands print the one line. Exit status 2; --help still prints the usage."""
    with pytest.raises(SystemExit) as exit_info:
        vrd_main([*command.split(), *flags])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err == f"vrd {command}: error: {message}\n"
    with pytest.raises(SystemExit) as exit_info:
        vrd_main([*command.split(), "--help"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.startswith(f"usage: vrd {command} [-h] ")


def test_a_model_class_the_checkpoints_weights_do_not_fit_is_refused_before_data_is_read(export_checkpoint, tmp_path,
                                                                                         capsys):
    """`--ckpt_path VRD.ckpt --model=ConstantVelocity` preprocessed the data and then died with torch's
    "Unexpected key(s) in state_dict" screen of every weight name; one line names both classes and a weight."""
    with pytest.raises(SystemExit) as exit_info:
        vrd_main([
            "test", "--ckpt_path", str(export_checkpoint), "--model=ConstantVelocity",
            "--data.data_root", str(tmp_path / "absent"), "--data.num_workers", "0", "--trainer.logger", "false",
            "--trainer.default_root_dir", str(tmp_path / "run"),
        ])
    assert exit_info.value.code == 2
    first_weight = sorted(torch.load(export_checkpoint, weights_only=True)["state_dict"])[0]
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        f"vrd test: error: checkpoint {export_checkpoint}: its weights do not fit the model of these settings "
        f"(--model is 'ConstantVelocity' here but 'vrd_lightning.module.VRD' in the checkpoint): {first_weight} is in "
        f"only one of them; drop those flags to use the checkpoint's"
    )


def test_resuming_last_with_model_flags_its_weights_do_not_fit_is_refused_before_data_is_read(export_checkpoint,
                                                                                              tmp_path, capsys):
    """`vrd fit --ckpt_path last --model.hidden_dim 16` on a run of hidden_dim 32 preprocessed the data and then died
    with torch's size-mismatch screen: `last` is resolved by Lightning, so the check of a named checkpoint never saw
    it. The file `last` resolves to is checked the same way: one line naming it, both values and a weight."""
    folder = tmp_path / "run" / "checkpoints"
    folder.mkdir(parents=True)
    last = folder / "last.ckpt"
    last.write_bytes(export_checkpoint.read_bytes())
    with pytest.raises(SystemExit) as exit_info:
        vrd_main([
            "fit", "--model=VRD", "--model.hidden_dim", "16", "--model.model_dt_s", "0.5", "--data=Av2DataModule",
            "--data.data_root", str(tmp_path / "unused"), "--data.num_workers", "0", "--trainer.logger", "false",
            "--trainer.default_root_dir", str(tmp_path / "run"), "--ckpt_path", "last",
        ])
    assert exit_info.value.code == 2
    weights = torch.load(export_checkpoint, weights_only=True)["state_dict"]
    name = "model.encoder.agent_subgraph.layers.0.0.weight"
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        f"vrd fit: error: checkpoint {last}: its weights do not fit the model of these settings (--model.hidden_dim "
        f"is 16 here but 32 in the checkpoint): {name} {tuple(weights[name].shape)} in the checkpoint, "
        f"({weights[name].shape[0] // 2}, {weights[name].shape[1]}) here; drop those flags to use the checkpoint's"
    )


@pytest.mark.parametrize("case", ["unknown model setting", "model class gone", "unknown data setting"])
def test_a_checkpoint_of_another_version_is_one_line_naming_it(case, export_checkpoint, tmp_path, capsys):
    """A checkpoint whose class cannot be imported or whose settings the class no longer takes was jsonargparse's
    usage text and a screen of every type the option allows, with the whole settings dict, never naming the file."""
    checkpoint = torch.load(export_checkpoint, weights_only=True)
    if case == "unknown model setting":
        checkpoint["hyper_parameters"]["retired_setting"] = 1
        message = ("its model settings retired_setting are not settings of vrd_lightning.module.VRD in this version "
                   "(a checkpoint of another version?)")
    elif case == "model class gone":
        checkpoint["hyper_parameters"]["_class_path"] = "vrd_lightning.retired.VRD"
        message = "its model class vrd_lightning.retired.VRD cannot be imported (a checkpoint of another version?)"
    else:
        checkpoint["datamodule_hyper_parameters"]["old_radius"] = 50.0
        message = ("its data settings old_radius are not settings of datamodules.av2_datamodule.Av2DataModule in "
                   "this version (a checkpoint of another version?)")
    path = tmp_path / "old.ckpt"
    torch.save(checkpoint, path)
    with pytest.raises(SystemExit) as exit_info:
        vrd_main(["test", "--ckpt_path", str(path), "--data.data_root", str(tmp_path / "absent")])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == f"vrd test: error: checkpoint {path}: {message}"


def test_overriding_use_map_warns_that_the_model_sees_other_inputs():
    """use_map changes the encoder's inputs (scenes with or without map polylines) as the other input settings do, so
    overriding a checkpoint's is warned about, naming it (it was not: a model trained without maps was scored with
    them, silently)."""
    from vrd_lightning.checkpoint_config import warn_on_changed_inputs

    sections = {"data": {"class_path": "datamodules.ind_datamodule.InDDataModule", "init_args": {"use_map": False}}}
    with pytest.warns(UserWarning, match=r"data\.use_map is True here but False in the checkpoint: the model was "
                                         r"trained on other inputs"):
        assert warn_on_changed_inputs(sections, {}, {"use_map": True}) == ["data.use_map"]


def test_overriding_the_observed_frames_of_interaction_cases_warns():
    """num_observed_frames is how much of a case's history the model observes (the manifest's
    inputs.observed_history_steps): overriding it scores the model on other inputs, and is warned about."""
    from vrd_lightning.checkpoint_config import warn_on_changed_inputs

    sections = {"data": {"class_path": "datamodules.interaction_datamodule.InteractionDataModule",
                         "init_args": {"layout": "cases", "num_observed_frames": 10}}}
    with pytest.warns(UserWarning, match=r"data\.num_observed_frames is 20 here but 10 in the checkpoint"):
        assert warn_on_changed_inputs(sections, {}, {"num_observed_frames": 20}) == ["data.num_observed_frames"]


def test_resuming_a_ckpt_path_of_a_config_file_says_where_it_came_from(export_checkpoint, tmp_path, capsys):
    """`vrd fit --config resume.yaml` whose ckpt_path names a file resumes it with the command line's settings, as
    `last` does, and the warning said "--ckpt_path last resumes FILE" though no `last` was given."""
    checkpoint = tmp_path / "epoch=3.ckpt"
    checkpoint.write_bytes(export_checkpoint.read_bytes())
    config = tmp_path / "resume.yaml"
    config.write_text(f"ckpt_path: {checkpoint}\n")
    saved = torch.load(export_checkpoint, weights_only=True)["hyper_parameters"]["learning_rate"]
    with pytest.warns(UserWarning) as warned:
        _error_line(_trainer_command("fit", tmp_path, "--model.hidden_dim", "32", "--model.model_dt_s", "0.5",
                                     "--model.learning_rate", str(saved / 2), "--config", str(config)), capsys)
    assert [str(w.message) for w in warned if "resumes" in str(w.message)] == [
        f"the ckpt_path of --config resumes {checkpoint} with this command line's settings, not the checkpoint's: "
        f"data.data_root is {str(tmp_path / 'unused')!r} here but 'unused' in the checkpoint, model.learning_rate is {saved / 2!r} here but {saved!r} in the checkpoint; give the checkpoint's values to "
        f"resume the same run"
    ]


def test_an_endless_vrd_fit_is_refused_before_the_data_is_read(tmp_path, capsys):
    """`vrd fit --trainer.max_epochs -1` with no max_steps (Lightning's endless training) gave VRD's one-cycle LR
    schedule an infinite total: OverflowError ("cannot convert float infinity to integer") after preprocessing."""
    with pytest.raises(SystemExit) as exit_info:
        vrd_main([
            "fit", "--model=VRD", "--model.hidden_dim", "16", "--data=Av2DataModule",
            "--data.data_root", str(tmp_path / "unread"), "--trainer.logger", "false",
            "--trainer.default_root_dir", str(tmp_path / "run"), "--trainer.max_epochs", "-1",
        ])
    assert exit_info.value.code == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("vrd fit: error: --trainer.max_epochs is -1 (endless) and --trainer.max_steps is not set")


def test_resuming_last_with_other_settings_warns_naming_each_before_data_is_read(generated_av2_root, tmp_path, capsys):
    """`vrd fit --ckpt_path last` resumes with the command line's settings (`last` brings none of its own, unlike a
    checkpoint file), and nothing said where they differ from the checkpoint's: a resume with another --data.* or
    --model.* value silently trained another setup. One warning names each differing setting with both values (the
    worker counts, which do not change the run, are left out), before any data is read."""
    run = tmp_path / "run"
    common = ["--model=VRD", "--model.hidden_dim", "16", "--model.global_layers", "1", "--model.model_dt_s", "0.5",
              "--data=Av2DataModule", "--data.cache_dir", str(tmp_path / "cache"), "--data.max_scenes_per_split", "1",
              "--trainer.logger", "false", "--trainer.default_root_dir", str(run), "--trainer.accelerator", "cpu",
              "--trainer.enable_progress_bar", "false", "--trainer.num_sanity_val_steps", "0",
              "--trainer.limit_val_batches", "0", "--trainer.callbacks+=ModelCheckpoint",
              "--trainer.callbacks.save_last=true"]  # fmt: skip
    vrd_main(["fit", *common, "--data.data_root", str(generated_av2_root), "--data.batch_size", "2",
              "--data.num_workers", "0", "--data.preprocess_workers", "1", "--trainer.max_steps", "1"])  # fmt: skip
    last = run / "checkpoints" / "last.ckpt"
    saved = torch.load(last, weights_only=True)
    model, data = saved["hyper_parameters"], saved["datamodule_hyper_parameters"]
    unread = tmp_path / "moved"  # a data_root with no data: the resume stops where it would first read some
    with pytest.warns(UserWarning) as warned, pytest.raises(SystemExit) as exit_info:
        vrd_main(["fit", *common, "--data.data_root", str(unread), "--data.batch_size", "1", "--data.num_workers", "1",
                  "--data.preprocess_workers", "2", "--model.learning_rate", str(model["learning_rate"] / 2),
                  "--trainer.max_steps", "2", "--ckpt_path", "last"])  # fmt: skip
    assert exit_info.value.code == 2
    assert str(unread) in capsys.readouterr().err.strip().splitlines()[-1]  # the data error: no data was read before
    resumed = [str(w.message) for w in warned if "--ckpt_path last resumes" in str(w.message)]
    assert resumed == [
        f"--ckpt_path last resumes {last} with this command line's settings, not the checkpoint's: data.data_root is "
        f"{str(unread)!r} here but {data['data_root']!r} in the checkpoint, data.batch_size is 1 here but "
        f"{data['batch_size']!r} in the checkpoint, model.learning_rate is {model['learning_rate'] / 2!r} here but "
        f"{model['learning_rate']!r} in the checkpoint; give the checkpoint's values to resume the same run"
    ]


def test_a_ddp_predict_of_fewer_scenes_than_processes_is_one_line(tmp_path):
    """`vrd predict --trainer.devices 2` of a one-scene split died in Lightning's predict sampler with a bare
    AssertionError traceback on a rank; it is refused naming the split, its scenes and the processes."""
    from types import SimpleNamespace

    from datamodules.av2_datamodule import Av2DataModule
    from datamodules.errors import SettingsError

    datamodule = Av2DataModule(str(tmp_path), predict_split="val", test_split="test", num_workers=0)
    datamodule.dataset = lambda split, evaluation=False: ["one scene"]
    datamodule.trainer = SimpleNamespace(distributed_sampler_kwargs={"num_replicas": 2, "rank": 1},
                                         _accelerator_connector=SimpleNamespace(use_distributed_sampler=True),
                                         strategy=SimpleNamespace(root_device=torch.device("cpu")))
    with pytest.raises(SettingsError) as error:
        datamodule.predict_dataloader()
    assert str(error.value) == ("--data.val_split and --data.predict_split are 'val', a split of 1 scene(s), but the "
                                "predict runs 2 processes and each needs at least one: run it on at most 1 device(s) "
                                "(--trainer.devices)")
    datamodule.dataset = lambda split, evaluation=False: ["one scene", "another"]
    assert len(datamodule.predict_dataloader().sampler) == 1  # each process its own scene


def test_export_defaults_to_fp32_and_measures_a_reduced_precision_on_48_scenarios(export_checkpoint, tmp_path,
                                                                                  monkeypatch):
    """README: ``vrd export --precision fp32|int8|bf16`` (fp32 is the default) measures a reduced precision on
    ``--validation_scenarios`` generated scenarios, default 48. Only what the command line hands the export is
    checked (the export itself is ``tests/test_export.py``'s and ``tests/test_precision.py``'s)."""
    import vrd_lightning.export

    given = []

    def export_model(model, out_dir, inputs, **options):
        given.append(options)
        return {"graphs": {}, "dt_s": 0.5, "horizon_s": 6.0, "num_targets": 6, "precision": {"name": "fp32"}}

    monkeypatch.setattr(vrd_lightning.export, "export_model", export_model)
    out = str(tmp_path / "out")
    export_main(["--ckpt_path", str(export_checkpoint), "--out_dir", out])
    export_main(["--ckpt_path", str(export_checkpoint), "--out_dir", out, "--precision", "int8"])
    assert [(o["precision"], o["validation_scenarios"], o["check"]) for o in given] == [("fp32", 48, True),
                                                                                        ("int8", 48, True)]


def test_a_split_that_yields_no_scenes_is_a_data_error_naming_the_folder_and_split(tmp_path):
    """Sources that yield no scene with the settings (windows longer than the recordings) raised a bare ValueError:
    a traceback from every command. It is a DataError (one line, exit 2) naming the folder and the split settings."""
    from datamodules.av2_datamodule import Av2DataModule
    from datamodules.errors import DataError

    datamodule = Av2DataModule(str(tmp_path))
    datamodule.scene_files = lambda split: []
    with pytest.raises(DataError) as error:
        datamodule.dataset("val")
    assert str(error.value) == (f"{tmp_path}: split 'val' yields no scenes with these settings (--data.val_split and "
                                f"--data.test_split are 'val'; skipped as bad: 0)")


def test_an_export_whose_graphs_disagree_with_torch_is_one_line_and_keeps_the_folder(export_checkpoint, tmp_path,
                                                                                       capsys, monkeypatch):
    """A failed parity check is the exporter's fault: ``vrd export`` says so in one line naming the graph, exit 2,
    and the folder keeps the export it held (it was a RuntimeError traceback)."""
    import vrd_lightning.export as export_module

    out = tmp_path / "out"
    out.mkdir()
    (out / "manifest.json").write_text('{"kept": true}')

    def disagree(model, artifacts, num_history_steps):
        raise export_module.ParityError("encoder.onnx: output 'agent_tokens' differs from torch (0.5)")

    monkeypatch.setattr(export_module, "check_parity", disagree)
    with pytest.raises(SystemExit) as exit_info:
        export_main(["--ckpt_path", str(export_checkpoint), "--out_dir", str(out)])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert "the exported graphs disagree with torch (encoder.onnx: output 'agent_tokens' differs" in err
    assert f"so {out} is left as it was" in err
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json"] and json.loads((out / "manifest.json").read_text())
