"""The test that the learning works: VRD overfits a few generated scenes far below constant velocity."""

from __future__ import annotations

import lightning.pytorch as pl
import torch
from torch.utils.data import DataLoader

from datamodules.av2_datamodule import Av2DataModule
from datamodules.batch import SceneBatch
from vrd_lightning.forecasting import ConstantVelocity
from vrd_lightning.module import VRD

NUM_SCENES = 8
STEPS = 450


class FixedScenes(pl.LightningDataModule):
    def __init__(self, scenes):
        super().__init__()
        self.scenes = scenes

    def train_dataloader(self):
        return DataLoader(self.scenes, batch_size=len(self.scenes), shuffle=True, collate_fn=SceneBatch.collate)

    def test_dataloader(self):
        return DataLoader(self.scenes, batch_size=len(self.scenes), collate_fn=SceneBatch.collate)


def test_vrd_overfits_eight_scenes_well_below_constant_velocity(generated_av2_root, tmp_path):
    datamodule = Av2DataModule(
        str(generated_av2_root), cache_dir=str(tmp_path / "cache"), include_lane_boundaries=False,
        map_radius_m=60.0, preprocess_workers=1,
    )
    train = datamodule.dataset("train")
    data = FixedScenes([train[i] for i in range(NUM_SCENES)])
    torch.manual_seed(0)
    model = VRD(hidden_dim=64, global_layers=1, num_candidates=64, model_dt_s=0.5, learning_rate=3e-3)
    trainer = pl.Trainer(
        max_steps=STEPS, logger=False, enable_checkpointing=False, enable_progress_bar=False,
        gradient_clip_val=5.0, default_root_dir=tmp_path,
    )
    trainer.fit(model, data)
    evaluator = pl.Trainer(logger=False, enable_progress_bar=False)
    evaluator.test(model, data)
    evaluator.test(baseline := ConstantVelocity(), data)
    learned, reference = model.test_results["minFDE1_6s"], baseline.test_results["minFDE1_6s"]
    assert model.test_results["num_scenarios"] == baseline.test_results["num_scenarios"] == NUM_SCENES
    assert learned < 0.6 * reference, f"VRD minFDE1 {learned:.2f} m vs constant velocity {reference:.2f} m"
