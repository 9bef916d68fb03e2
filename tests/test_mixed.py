"""``configs/mixed.yaml``: train on generated AV2 and inD at once, then validate and test each dataset separately."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from epoch_draws import batches_of, epoch_draws, resumed_batches
import torch
import yaml

from datamodules.mixed import MixedDataModule

REPO = Path(__file__).resolve().parents[1]
#: tiny_mixed_config's trainer and data settings, which the exact step and scene counts below follow from.
TRAIN_BATCHES, TEST_BATCHES, BATCH_SIZE, MAX_SCENES = 3, 2, 4, 8


def tiny_mixed_config(tmp_path: Path, av2_root: Path, ind_root: Path) -> Path:
    """configs/mixed.yaml with the generated roots, a small model and a few steps."""
    config = yaml.safe_load((REPO / "configs" / "mixed.yaml").read_text())
    config["trainer"].update(
        max_epochs=1, limit_train_batches=TRAIN_BATCHES, limit_val_batches=1, limit_test_batches=TEST_BATCHES, default_root_dir=str(tmp_path / "runs"),
        enable_progress_bar=False, logger=False, accelerator="cpu", devices=1, num_sanity_val_steps=0,
    )  # fmt: skip
    for callback in config["trainer"]["callbacks"]:  # the best and the latest checkpoints
        callback["init_args"]["dirpath"] = str(tmp_path / "ckpt")
    config["model"]["init_args"].update(hidden_dim=32, num_candidates=16, global_layers=1, eval_num_worlds=[1], model_dt_s=0.5)
    config["data"]["init_args"].update(batch_size=BATCH_SIZE, num_workers=0)
    children = config["data"]["init_args"]["datasets"]
    for name, root in (("av2", av2_root), ("ind", ind_root)):
        children[name]["init_args"].update(
            data_root=str(root), cache_dir=str(tmp_path / "cache" / name), batch_size=BATCH_SIZE, preprocess_workers=1,
            max_scenes_per_split=MAX_SCENES,
        )  # fmt: skip
    path = tmp_path / "mixed.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def test_mixed_fit_trains_and_tests_each_dataset(generated_av2_root, generated_ind_root, tmp_path):
    from vrd_lightning.cli import main

    config = tiny_mixed_config(tmp_path, generated_av2_root, generated_ind_root)
    main(["fit", "--config", str(config)])
    last = tmp_path / "ckpt" / "last.ckpt"
    assert last.exists()
    checkpoint = torch.load(last, weights_only=True, map_location="cpu")
    assert checkpoint["global_step"] == TRAIN_BATCHES  # one epoch of 3 batches, one optimizer step each
    # The checkpoint names both datasets' settings (so their inputs can be rebuilt).
    children = checkpoint["datamodule_hyper_parameters"]["datasets"]
    assert set(children) == {"av2", "ind"} and children["ind"]["init_args"]["data_root"] == str(generated_ind_root)
    # Validation scored AV2 on its own: the checkpoint callback monitors val/av2/minFDE1_6s (and fails without it).
    state = next(v for k, v in checkpoint["callbacks"].items() if k.startswith("ModelCheckpoint") and v["monitor"])
    assert state["monitor"] == "val/av2/minFDE1_6s" and state["best_model_score"] is not None
    out = tmp_path / "m.json"
    main(["test", "--config", str(config), "--ckpt_path", str(last), "--metrics_out", str(out)])
    metrics = json.loads(out.read_text())
    # Each dataset is tested on its own loader, TEST_BATCHES batches of BATCH_SIZE at most, from its first
    # MAX_SCENES scenes: AV2's test split is val (one folder a scene); inD's is the recording's test time block
    # (10 % of 200 s: 20 s), whose 11 s windows start every 1 s: 10 windows.
    num_av2 = sum(1 for p in (generated_av2_root / "val").iterdir() if p.is_dir())
    num_ind = int((200.0 * 0.1 - 11.0) / 1.0) + 1
    for name, available in (("av2", num_av2), ("ind", num_ind)):
        assert metrics[f"{name}/num_scenarios"] == min(available, MAX_SCENES, TEST_BATCHES * BATCH_SIZE), name
        assert metrics[f"{name}/minFDE1_6s"] > 0
        assert {f"{name}/overlapRate1_6s", f"{name}/offRoadRate1_6s", f"{name}/actorMR1_3s"} <= set(metrics)
    assert not any("/" not in key for key in metrics)  # every metric belongs to one dataset


def test_mixed_sampling_follows_the_weights(generated_av2_root, generated_ind_root, tmp_path):
    from datamodules.av2_datamodule import Av2DataModule
    from datamodules.ind_datamodule import InDDataModule

    av2 = Av2DataModule(str(generated_av2_root), cache_dir=str(tmp_path / "a"), preprocess_workers=1)
    ind = InDDataModule(str(generated_ind_root), cache_dir=str(tmp_path / "i"), preprocess_workers=1)
    mixed = MixedDataModule({"av2": av2, "ind": ind}, weights={"av2": 0.25, "ind": 0.75}, epoch_size=4000)
    mixed.trainer = None
    loader = mixed.train_dataloader()
    sizes = [len(d) for d in loader.dataset.datasets]
    drawn = torch.tensor(list(iter(loader.sampler)))
    share_ind = float((drawn >= sizes[0]).double().mean())
    assert share_ind == pytest.approx(0.75, abs=0.03)  # 4000 draws: 3 sigma is about 0.02
    with pytest.raises(ValueError, match="share history and horizon"):
        MixedDataModule({"av2": av2, "ind": InDDataModule(str(generated_ind_root), horizon_s=3.0)})
    with pytest.raises(ValueError, match="does not have"):
        MixedDataModule({"av2": av2}, weights={"waymo": 1.0})


def test_a_resumed_mixture_draws_the_epoch_it_resumes_at(generated_av2_root, tmp_path):
    """The fit loop calls the sampler's ``set_epoch`` before each epoch: a run resumed at epoch 1 (a new loader)
    must draw epoch 1's scenes, not epoch 0's again (the sampler's generator was seeded once per loader)."""

    from datamodules.av2_datamodule import Av2DataModule

    def loader():
        av2 = Av2DataModule(str(generated_av2_root), cache_dir=str(tmp_path / "a"), preprocess_workers=1)
        mixed = MixedDataModule({"av2": av2}, epoch_size=64, seed=5)
        mixed.trainer = None
        return mixed.train_dataloader()

    run = loader()
    epoch0, epoch1 = epoch_draws(run, 0), epoch_draws(run, 1)
    assert epoch0 != epoch1  # each epoch its own draws
    assert epoch_draws(loader(), 1) == epoch1  # resumed at epoch 1
    assert epoch_draws(run, 0) == epoch0  # a function of seed and epoch only
    expected = torch.multinomial(torch.full((len(run.dataset),), 1.0 / len(run.dataset), dtype=torch.double), 64,
                                 replacement=True, generator=torch.Generator().manual_seed(5 + 1))
    assert epoch1 == expected.tolist()


def test_a_mixture_resumed_mid_epoch_goes_on_with_the_next_batch(generated_av2_root, tmp_path):
    """A mixture's training loader is resumable as every DataModule's: Lightning loads its saved state (3 batches
    of epoch 1 given) and the resumed epoch goes on with its draw's fourth batch, not its first."""
    from datamodules.av2_datamodule import Av2DataModule

    def loader():
        av2 = Av2DataModule(str(generated_av2_root), cache_dir=str(tmp_path / "a"), preprocess_workers=1)
        mixed = MixedDataModule({"av2": av2}, batch_size=4, epoch_size=20, seed=5, num_workers=0)
        mixed.trainer = None
        return mixed.train_dataloader()

    run = loader()
    epoch1 = batches_of([run.dataset[i].scenario_id for i in epoch_draws(run, 1)], 4)
    assert resumed_batches(loader(), {"epoch": 1, "batches": 3}, 1) == epoch1[3:]


def test_a_mixed_checkpoint_exports_the_input_settings_its_datasets_share(datamodule_checkpoint, tmp_path):
    from datamodules.av2_datamodule import Av2DataModule
    from datamodules.ind_datamodule import InDDataModule
    from datamodules.scene import MAP_RULE_EUCLIDEAN
    from vrd_lightning.export import main as export_main

    shared = dict(map_radius_m=80.0, max_polyline_points=12)
    av2 = Av2DataModule(str(tmp_path / "av2"), include_lane_boundaries=True, **shared)
    ind = InDDataModule(str(tmp_path / "ind"), **shared)
    # Built from Python, as the CLI builds it; the export then reads only the checkpoint (no data folders exist).
    checkpoint = datamodule_checkpoint(MixedDataModule({"av2": av2, "ind": ind}, weights={"av2": 0.3, "ind": 0.7}))
    export_main(["--ckpt_path", str(checkpoint), "--out_dir", str(tmp_path / "out"), "--no-check"])
    inputs = json.loads((tmp_path / "out" / "manifest.json").read_text())["inputs"]
    assert inputs["datamodule"] == "datamodules.mixed.MixedDataModule"
    assert (inputs["map_radius_m"], inputs["max_polyline_points"], inputs["num_history_steps"]) == (80.0, 12, 40)
    assert inputs["include_lane_boundaries"] is True and inputs["use_map"] is True
    assert inputs["map_rule"] == MAP_RULE_EUCLIDEAN  # inD's: the dataset with the larger weight


def test_a_mixture_refuses_datasets_whose_input_settings_differ(tmp_path):
    from datamodules.av2_datamodule import Av2DataModule
    from datamodules.ind_datamodule import InDDataModule

    av2 = Av2DataModule(str(tmp_path / "av2"), map_radius_m=150.0)
    ind = InDDataModule(str(tmp_path / "ind"), map_radius_m=80.0)
    with pytest.raises(ValueError, match=r"share the model's input settings, got map_radius_m \{'av2': 150.0, 'ind': 80.0\}$"):
        MixedDataModule({"av2": av2, "ind": ind})
    # INTERACTION's cases observe 1 s of the 4 s window, inD all of it: one service could not read both as trained.
    from datamodules.interaction_datamodule import InteractionDataModule

    cases = InteractionDataModule(str(tmp_path / "cases"), layout="cases", map_radius_m=80.0)
    with pytest.raises(ValueError, match=r"got observed_history_steps \{'cases': 10, 'ind': 40\}$"):
        MixedDataModule({"cases": cases, "ind": ind})


def test_a_mixtures_dataset_names_the_flags_that_set_it_within_the_mixture(tmp_path):
    """A split without scenarios in one of a mixture's datasets named --data.val_split and --data.data_root, which a
    mixture does not have; it names that dataset's own flags (--data.datasets.av2.init_args.val_split ...)."""
    from datamodules.av2_datamodule import Av2DataModule
    from datamodules.errors import NoSourcesError
    from datamodules.ind_datamodule import InDDataModule

    (tmp_path / "av2").mkdir()
    mixed = MixedDataModule({"av2": Av2DataModule(str(tmp_path / "av2"), val_split="bogus"),
                             "ind": InDDataModule(str(tmp_path / "ind"), val_split="val", test_split="val")})
    with pytest.raises(NoSourcesError) as error:
        mixed.children["av2"].check_split_exists("bogus")
    prefix = "--data.datasets.av2.init_args."
    assert str(error.value) == (f"{tmp_path / 'av2'}: no scenarios found for split 'bogus' ({prefix}val_split is "
                                f"'bogus'; is {prefix}data_root an Av2DataModule dataset?)")
    assert mixed.children["ind"].split_settings("val") == (
        "--data.datasets.ind.init_args.val_split and --data.datasets.ind.init_args.test_split are 'val'")
    # On its own, a DataModule's flags are the LightningCLI's --data.* ones.
    assert Av2DataModule(str(tmp_path / "av2")).split_settings("val") == "--data.val_split and --data.test_split are 'val'"


def test_an_input_setting_changed_in_a_mixtures_dataset_is_warned_about():
    """`vrd validate --ckpt_path MIXED --data.datasets.ind.init_args.map_radius_m 50` scored the weights on other
    inputs than they were trained on without a word (the mixture has no map_radius_m of its own to compare)."""
    from vrd_lightning.checkpoint_config import warn_on_changed_inputs

    def mixture(radius_ind: float, workers: int | None = None) -> dict:
        return {"batch_size": 4, "datasets": {
            "av2": {"class_path": "A", "init_args": {"data_root": "a", "map_radius_m": 150.0}},
            "ind": {"class_path": "I", "init_args": {"data_root": "i", "map_radius_m": radius_ind,
                                                     "num_workers": workers}}}}

    sections = {"data": {"class_path": "datamodules.mixed.MixedDataModule", "init_args": mixture(150.0)}}
    with pytest.warns(UserWarning, match=r"^data\.datasets\.ind\.map_radius_m is 50\.0 here but 150\.0 in the "
                                         r"checkpoint: the model was trained on other inputs than it will see now$"):
        assert warn_on_changed_inputs(sections, {}, mixture(50.0)) == ["data.datasets.ind.map_radius_m"]
    # Resuming with the command line's settings: each dataset's differences are named, its worker counts are not.
    with pytest.warns(UserWarning, match=r"data\.datasets\.ind\.map_radius_m is 50\.0 here but 150\.0 in the "
                                         r"checkpoint; give"):
        assert warn_on_changed_inputs(sections, {}, mixture(50.0, workers=3), resumed="last.ckpt") == [
            "data.datasets.ind.map_radius_m"]


def test_a_mixtures_horizon_errors_name_its_datasets_flags(tmp_path):
    """`vrd fit --config configs/mixed.yaml --model.horizon_s 3` said to set --data.horizon_s, which a mixture
    does not have (jsonargparse refuses it); the messages name each dataset's horizon flag."""
    from types import SimpleNamespace

    from datamodules.av2_datamodule import Av2DataModule
    from datamodules.errors import SettingsError
    from datamodules.ind_datamodule import InDDataModule
    from vrd_lightning.forecasting import check_model_fits_data
    from vrd_lightning.submission import check_av2_submission

    mixed = MixedDataModule({"av2": Av2DataModule(str(tmp_path), horizon_s=3.0),
                             "ind": InDDataModule(str(tmp_path), horizon_s=3.0)})
    flags = "--data.datasets.av2.init_args.horizon_s and --data.datasets.ind.init_args.horizon_s"
    with pytest.raises(SettingsError) as error:
        check_model_fits_data(SimpleNamespace(horizon_s=6.0), mixed, "fit")
    assert str(error.value) == f"--model.horizon_s is 6 but {flags} is 3: `vrd fit` needs them equal"
    with pytest.raises(SettingsError) as error:  # a mixture's scenes are no AV2 submission, whatever the horizon
        check_av2_submission(mixed)
    assert str(error.value) == ("--data is MixedDataModule, but an Argoverse 2 submission (--predictions_format av2) "
                                "holds Argoverse 2 scenes only: write the forecast table (--predictions_format parquet "
                                "or jsonl)")
    with pytest.raises(SettingsError, match=r"^--model\.horizon_s is 6 but --data\.horizon_s is 3"):  # one: its own
        check_model_fits_data(SimpleNamespace(horizon_s=6.0), Av2DataModule(str(tmp_path), horizon_s=3.0), "fit")
