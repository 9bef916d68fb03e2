"""The batch contract: padding and masks, frame round trips, and a third-party dataset plugged in by one DataModule."""

from __future__ import annotations

import lightning.pytorch as pl
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from datamodules.batch import SceneBatch
from datamodules.scene import (
    SceneArrays,
    make_scene,
    pad_scenes,
    split_polyline,
    states_to_dataset_frame,
    states_to_scene_frame,
)
from model_fixtures import straight_road_scene
from vrd_lightning.forecasting import ConstantVelocity
from vrd_lightning.module import VRD


def test_collate_pads_and_masks():
    scenes = [straight_road_scene(5, 3, seed=0), straight_road_scene(2, 1, seed=1)]
    batch = SceneBatch.collate(scenes)
    assert batch.agent_history.shape == (2, 5, 40, 5) and batch.agent_future.shape == (2, 5, 60, 5)
    assert batch.map_points.shape == (2, 15, 20, 2)
    assert batch.agent_mask.tolist() == [[True] * 5, [True, True, False, False, False]]
    assert batch.map_mask[1].sum() == 5 and not batch.agent_history_mask[1, 2:].any()
    assert batch.track_ids[1] == ["AV", "1"] and batch.ego_mask()[:, 0].all()
    with pytest.raises(ValueError, match="empty"):
        pad_scenes([])


def test_frame_transform_round_trip():
    rng = np.random.default_rng(0)
    states = np.concatenate([rng.normal(scale=500, size=(50, 2)), rng.uniform(-4, 4, (50, 1)), rng.normal(size=(50, 2))], 1)
    origin, rotation = np.array([3000.5, -1200.25]), 2.3
    back = states_to_dataset_frame(states_to_scene_frame(states, origin, rotation), origin, rotation)
    np.testing.assert_allclose(back[:, :2], states[:, :2], atol=1e-9)
    np.testing.assert_allclose(np.cos(back[:, 2]), np.cos(states[:, 2]), atol=1e-12)
    np.testing.assert_allclose(back[:, 3:], states[:, 3:], atol=1e-12)
    # The round trip alone passes for any pair of mutual inverses (velocities left unrotated both ways, say): the
    # scene frame itself by the closed form. An agent 7 m from the origin along the scene's +x axis, heading and
    # moving 0.4 rad left of it at 3 m/s, is (7, 0), heading 0.4, velocity 3 (cos 0.4, sin 0.4) there.
    heading = rotation + 0.4
    city = np.array([[*(origin + 7 * np.array([np.cos(rotation), np.sin(rotation)])), heading,
                      3 * np.cos(heading), 3 * np.sin(heading)]])  # fmt: skip
    np.testing.assert_allclose(states_to_scene_frame(city, origin, rotation),
                               [[7.0, 0.0, 0.4, 3 * np.cos(0.4), 3 * np.sin(0.4)]], atol=1e-9)


def test_make_scene_centres_on_the_ego_and_crops_the_map():
    steps = 110
    t = np.arange(steps) * 0.1
    states = np.zeros((2, steps, 5))
    states[0, :, 0], states[0, :, 1], states[0, :, 2] = 100 + 5 * t, 50 + 5 * t, np.pi / 4
    states[0, :, 3:] = 5 / np.sqrt(2) * np.array([1, 1])
    states[1, :, 0], states[1, :, 1] = 120.0, 50.0
    near = np.stack([np.linspace(80, 200, 61), np.full(61, 70.0)], 1)
    far = near + 1000
    scene = make_scene(
        scenario_id="s", track_ids=["AV", "7"], states=states, valid=np.ones((2, steps), bool),
        agent_type=np.zeros(2), scored_mask=[False, True], ego_index=0, present_index=49,
        num_history_steps=40, num_future_steps=60, polylines=[near, far], polyline_types=[0, 0],
    )
    np.testing.assert_allclose(scene.agent_history[0, -1, :3], 0.0, atol=1e-5)
    np.testing.assert_allclose(scene.agent_future[0, :, 1], 0.0, atol=1e-4)  # the ego drives along +x
    assert scene.map_points.shape == (4, 20, 2)  # 61 points -> 4 pieces of <= 20 that share end points
    assert len(split_polyline(near, 20)) == 4 and split_polyline(near, 20)[1][0].tolist() == near[19].tolist()
    bad = states.copy()
    bad[1, 45, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite state for track '7' at step 45"):
        make_scene(
            scenario_id="s", track_ids=["AV", "7"], states=bad, valid=np.ones((2, steps), bool),
            agent_type=np.zeros(2), scored_mask=[False, True], ego_index=0, present_index=49,
            num_history_steps=40, num_future_steps=60, polylines=[], polyline_types=[],
        )


def test_scene_save_load_round_trip(tmp_path):
    scene = straight_road_scene(4, 2)
    scene.save(tmp_path / "s.npz")
    loaded = SceneArrays.load(tmp_path / "s.npz")
    assert loaded.scenario_id == scene.scenario_id and loaded.ego_index == 0 and loaded.has_future
    np.testing.assert_array_equal(loaded.agent_history, scene.agent_history)
    np.testing.assert_array_equal(loaded.track_ids, scene.track_ids)
    assert [p.name for p in tmp_path.iterdir()] == ["s.npz"]  # the temporary file is gone


class TinyDataModule(pl.LightningDataModule):
    """A third-party dataset: one DataModule that yields the contract, and nothing else."""

    def __init__(self, num_scenes: int = 6):
        super().__init__()
        self.scenes = [straight_road_scene(3 + i % 3, 2, seed=i) for i in range(num_scenes)]

    def _loader(self) -> DataLoader:
        return DataLoader(self.scenes, batch_size=3, collate_fn=SceneBatch.collate)

    train_dataloader = val_dataloader = test_dataloader = _loader


def test_a_third_party_datamodule_plugs_in(tmp_path):
    torch.manual_seed(0)
    trainer = pl.Trainer(fast_dev_run=2, logger=False, enable_progress_bar=False, default_root_dir=tmp_path)
    model = VRD(hidden_dim=32, num_candidates=16, global_layers=1, model_dt_s=0.5)
    datamodule = TinyDataModule()
    trainer.fit(model, datamodule)
    assert trainer.global_step == 2
    # The batches of scenes of 3, 4 and 5 agents are padded: every scene's forecast must be the one it gets alone
    # (a collate that misaligned rows, or masks that let padding in, would change it).
    model.eval()
    with torch.no_grad():
        batch = next(iter(datamodule.test_dataloader()))
        assert batch.agent_mask.sum(1).tolist() == [3, 4, 5]
        together = model.forecast(batch, num_worlds=2).trajectories
        for b, scene in enumerate(datamodule.scenes[:3]):
            alone = model.forecast(SceneBatch.collate([scene]), num_worlds=2).trajectories[0]
            n = scene.num_agents
            torch.testing.assert_close(together[b, :, :n], alone, atol=1e-4, rtol=0)
    # Through the test loop: every scene and scored agent is counted once, and constant velocity is exact on
    # constant-speed straight lines -- in the dataset frame the metrics use, which a wrong transform would break.
    trainer = pl.Trainer(logger=False, enable_progress_bar=False)
    trainer.test(model, datamodule)
    scored = sum(int(s.scored_mask.sum()) for s in datamodule.scenes)
    assert model.test_results["num_scenarios"] == 6 and model.test_results["num_scored_agents"] == scored
    baseline = ConstantVelocity()
    pl.Trainer(logger=False, enable_progress_bar=False).test(baseline, TinyDataModule())
    assert baseline.test_results["minFDE1_6s"] == pytest.approx(0.0, abs=1e-4)
    assert baseline.test_results["num_scenarios"] == 6


@pytest.mark.filterwarnings("ignore:This DataLoader will create")  # no worker starts: the loader is only built
@pytest.mark.parametrize("cores, processes, workers", [
    (2, 1, 1), (16, 1, 8), (64, 1, 8), (32, 4, 7), (8, 2, 3), (1, 1, 0), (4, 8, 0),
])
def test_loaders_default_to_the_cores_per_process_less_one_at_most_8(cores, processes, workers, monkeypatch):
    """README: loaders keep their workers, pin memory only on CUDA, and default ``--data.num_workers`` to the cores
    per process less one (at most 8)."""
    from types import SimpleNamespace

    import datamodules.base
    from datamodules.av2_datamodule import Av2DataModule

    monkeypatch.setattr(datamodules.base.os, "cpu_count", lambda: cores)
    datamodule = Av2DataModule("unused")
    datamodule.trainer = SimpleNamespace(num_devices=processes, distributed_sampler_kwargs=None,
                                         strategy=SimpleNamespace(root_device=torch.device("cpu")))
    loader = datamodule._loader(list(range(4)), shuffle=False, batch_size=2)
    assert (loader.num_workers, loader.persistent_workers, loader.pin_memory) == (workers, workers > 0, False)
    given = Av2DataModule("unused", num_workers=3)
    given.trainer = datamodule.trainer
    assert given._loader(list(range(4)), shuffle=False, batch_size=2).num_workers == 3


def test_the_default_test_split_is_the_first_with_ground_truth():
    """README: ``--data.test_split`` is ``val`` by default on AV2 and INTERACTION's challenge cases (their test
    splits have no ground truth) and ``test`` on the segmented datasets, every split of which has it."""
    from datamodules.av2_datamodule import Av2DataModule
    from datamodules.ind_datamodule import InDDataModule
    from datamodules.interaction_datamodule import InteractionDataModule
    from datamodules.levelx_datamodule import ExiDDataModule, HighDDataModule, RounDDataModule

    defaults = {
        "AV2": Av2DataModule("unused"),
        "INTERACTION's cases": InteractionDataModule("unused", layout="cases"),
        **{d.__name__: d("unused") for d in (InDDataModule, RounDDataModule, ExiDDataModule, HighDDataModule)},
        "INTERACTION's recordings": InteractionDataModule("unused", layout="recordings"),
    }
    assert {name: d.splits["test"] for name, d in defaults.items()} == {
        "AV2": "val", "INTERACTION's cases": "val", "InDDataModule": "test", "RounDDataModule": "test",
        "ExiDDataModule": "test", "HighDDataModule": "test", "INTERACTION's recordings": "test"}
