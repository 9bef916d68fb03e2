"""Training on a mixture of datasets, validating and testing each on its own.

It works because every DataModule yields the same :class:`datamodules.batch.SceneBatch` at 10 Hz in the same
ego-centred frame; the mixture checks that their windows (history and horizon) and the settings that shape the
encoder's inputs (:data:`datamodules.base.INPUT_SETTINGS`) agree: the model is trained on one input contract.
"""

from __future__ import annotations

import lightning.pytorch as pl
import torch
from torch.utils.data import ConcatDataset, DataLoader, WeightedRandomSampler

from datamodules.base import INPUT_SETTINGS, CachedSceneDataset, EpochSeeded, SceneDataModule
from datamodules.cache import Extractor, Source


class EpochSeededSampler(EpochSeeded, WeightedRandomSampler):
    """Weighted draws with replacement whose epoch ``e`` is seeded by ``seed + e`` (:class:`EpochSeeded`)."""

    def __init__(self, weights: torch.Tensor, num_samples: int, seed: int):
        super().__init__(weights, num_samples=num_samples, replacement=True, generator=torch.Generator())
        self.seed = seed
        self.set_epoch(0)


class MixedDataModule(SceneDataModule):
    """Several DataModules at once: training draws scenes by per-dataset weights; validation and test give one
    dataloader per dataset, so that the metrics come out per dataset, prefixed with its name
    (``val/ind/minFDE1_6s``, and ``ind/minFDE1_6s`` in ``--metrics_out``).

    Parameters
    ----------
    datasets : ``{name: DataModule}``; in a config, each is a ``class_path``/``init_args`` entry.
    weights : ``{name: weight}``: the share of training scenes drawn from each dataset (with replacement);
        default equal shares. A weight of 0 trains without that dataset but still validates and tests it.
        The dataset of largest weight gives the mixture its ``map_rule`` (what ``vrd export`` records).
    batch_size, num_workers : of the training loader (evaluation uses each dataset's own loader); ``num_workers``
        defaults to the CPU count's share, as every DataModule's.
    epoch_size : training scenes per epoch; default the total number of training scenes.
    seed : of the training sampler; epoch ``e`` draws with ``seed + e``, so a resumed run draws as the
        uninterrupted one.
    """

    def __init__(
        self,
        datasets: dict[str, SceneDataModule],
        weights: dict[str, float] | None = None,
        batch_size: int = 16,
        num_workers: int | None = None,
        epoch_size: int | None = None,
        seed: int = 0,
    ):
        # Not SceneDataModule.__init__: a mixture has no data_root or cache of its own. (``__class__`` is named so
        # that Lightning's save_hyperparameters finds this frame's arguments, as it does after a zero-argument super.)
        _ = __class__
        pl.LightningDataModule.__init__(self)
        if not datasets:
            raise ValueError("a mixture needs at least one dataset")
        self.children = dict(datasets)
        weights = {name: 1.0 for name in self.children} if weights is None else dict(weights)
        unknown = set(weights) - set(self.children)
        if unknown:
            raise ValueError(f"weights name datasets {sorted(unknown)} that the mixture does not have")
        self.weights = {name: float(weights.get(name, 0.0)) for name in self.children}
        if any(w < 0 for w in self.weights.values()) or sum(self.weights.values()) <= 0:
            raise ValueError(f"weights must be non-negative with a positive sum, got {self.weights}")
        windows = {name: (dm.num_history_steps, dm.num_future_steps) for name, dm in self.children.items()}
        if len(set(windows.values())) > 1:
            raise ValueError(f"the datasets of a mixture must share history and horizon steps, got {windows}")
        self.num_history_steps, _ = next(iter(windows.values()))
        self.horizon_s = next(iter(self.children.values())).horizon_s
        for name, value in self._shared_input_settings().items():
            setattr(self, name, value)
        self.map_rule = self._primary_dataset().map_rule
        self.batch_size = batch_size
        self.num_workers = num_workers
        self.epoch_size = epoch_size
        self.seed = seed
        self.num_skipped = {}
        # Checkpoints carry every child's settings, so the data a model was trained on can be rebuilt. From the CLI,
        # the saved arguments are the config (class_path/init_args per dataset); from Python, the DataModules
        # themselves, which are replaced by their own saved arguments. Either way with the settings each child
        # resolved when built (INTERACTION's layout "auto" becomes the layout found).
        self.save_hyperparameters()
        if any(isinstance(v, SceneDataModule) for v in self.hparams["datasets"].values()):
            self.hparams["datasets"] = {
                name: {"class_path": f"{type(dm).__module__}.{type(dm).__qualname__}", "init_args": dict(dm.hparams)}
                for name, dm in self.children.items()
            }
        for name, dm in self.children.items():
            self.hparams["datasets"][name].setdefault("init_args", {}).update(dm.resolved_hparams())
        for name, dm in self.children.items():
            # Its errors (a split without scenarios...) name the flags that set it within the mixture.
            dm.data_flag_prefix = f"--data.datasets.{name}.init_args."
            dm.data_root_flag = f"{dm.data_flag_prefix}data_root"

    def _shared_input_settings(self) -> dict:
        """The settings that shape the encoder's inputs (:data:`INPUT_SETTINGS`), which every dataset must share:
        the model is trained on one input contract, which its export records and its server applies.

        Raises
        ------
        ValueError
            Naming each setting the datasets disagree on, with every dataset's value.
        """
        values = {
            setting: {name: getattr(dm, setting, default) for name, dm in self.children.items()}
            for setting, default in INPUT_SETTINGS.items()
        }
        differing = {setting: by_dataset for setting, by_dataset in values.items() if len(set(by_dataset.values())) > 1}
        if differing:
            detail = "; ".join(f"{setting} {by_dataset}" for setting, by_dataset in differing.items())
            raise ValueError(f"the datasets of a mixture must share the model's input settings, got {detail}")
        return {setting: next(iter(by_dataset.values())) for setting, by_dataset in values.items()}

    def _primary_dataset(self) -> SceneDataModule:
        """The dataset with the largest training weight (the first such): its map rule is the export's, since the
        rule follows each dataset's map format (AV2's lanes, the drone datasets' lanelets) and a server applies one."""
        return self.children[max(self.weights, key=self.weights.get)]

    def setting_flag(self, name: str) -> str:
        """The flags that set ``name`` in every dataset (``"--data.datasets.av2.init_args.horizon_s and
        --data.datasets.ind.init_args.horizon_s"``): a setting the datasets share, such as the horizon, is not the
        mixture's own."""
        return " and ".join(child.setting_flag(name) for child in self.children.values())

    @property
    def eval_dataset_names(self) -> list[str]:
        """The dataset of each validation/test dataloader, in order (read by the model to prefix its metrics)."""
        return list(self.children)

    def list_sources(self, split: str) -> list[Source]:
        raise NotImplementedError("a mixture lists no sources of its own; see its datasets")

    def extractor(self) -> Extractor:
        raise NotImplementedError("a mixture extracts nothing itself; see its datasets")

    def _attach(self) -> None:
        for child in self.children.values():
            child.trainer = self.trainer

    def setup(self, stage: str) -> None:
        self._attach()
        for child in self.children.values():
            child.setup(stage)

    def train_dataloader(self) -> DataLoader:
        self._attach()
        parts, item_weights = [], []
        for name, child in self.children.items():
            train = child.dataset(child.splits["fit"])
            if child.max_train_agents:
                train = CachedSceneDataset(train.files, child.max_train_agents)
            parts.append(train)
            item_weights.append(torch.full((len(train),), self.weights[name] / max(len(train), 1), dtype=torch.double))
        weights = torch.cat(item_weights)
        sampler = EpochSeededSampler(weights, num_samples=self.epoch_size or len(weights), seed=self.seed)
        return self._loader(ConcatDataset(parts), True, self.batch_size, sampler=sampler)

    def val_dataloader(self) -> list[DataLoader]:
        self._attach()
        return [child.val_dataloader() for child in self.children.values()]

    def test_dataloader(self) -> list[DataLoader]:
        self._attach()
        return [child.test_dataloader() for child in self.children.values()]

    def predict_dataloader(self) -> list[DataLoader]:
        self._attach()
        return [child.predict_dataloader() for child in self.children.values()]
