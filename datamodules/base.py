"""The DataModule machinery every dataset shares: cached preprocessing, loaders, and split handling."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import logging
import os
from abc import abstractmethod
from pathlib import Path

import lightning.pytorch as pl
from lightning.pytorch.overrides.distributed import UnrepeatedDistributedSampler
import torch
from torch.utils.data import DataLoader, Dataset, RandomSampler, Sampler

from datamodules.batch import SceneBatch
from datamodules.cache import Extractor, SceneCache, Source
from datamodules.errors import DataError, NoSourcesError, SettingsError
from datamodules.nested_root import missing_root_problem
from datamodules.scene import MAP_RULE_EUCLIDEAN, SceneArrays, limit_agents

log = logging.getLogger(__name__)

SPLITS = ("train", "val", "test")


def default_loader_workers(processes_per_node: int = 1) -> int:
    """Loader worker processes per training process: its share of the cores, less one for the process itself.

    At most 8: a worker reads and collates ``.npz`` scenes, and a few keep a GPU step fed.
    """
    share = (os.cpu_count() or 1) // max(1, processes_per_node)
    return max(0, min(8, share - 1))


def with_article(noun: str) -> str:
    """``noun`` after the indefinite article its first letter takes: ``"an Av2DataModule"``, ``"a LevelXDataModule"``."""
    return f"{'an' if noun[:1].lower() in 'aeiou' else 'a'} {noun}"


def eval_subset(files: list[Path], limit: int | None) -> list[Path]:
    """A fixed subset of ``limit`` scenes: those whose scenario id has the smallest SHA-256, in the files' order.

    The rule depends on the ids alone (not on the listing order, the machine or a seed), so every run, rank and
    ablation scores the same scenes, spread over the whole split.
    """
    if limit is None or len(files) <= limit:
        return list(files)
    keep = set(sorted(files, key=lambda f: hashlib.sha256(f.stem.encode()).hexdigest())[:limit])
    return [f for f in files if f in keep]


def check_at_least_one(**settings: int | None) -> None:
    """Refuse a count setting (``batch_size=0``) below 1; None (unset) passes.

    Raises
    ------
    SettingsError
        Naming the first such setting and its value.
    """
    for name, value in settings.items():
        if value is not None and value < 1:
            raise SettingsError(f"--data.{name} must be at least 1, got {value}")


class CachedSceneDataset(Dataset):
    """Scenes read back from the cache, one ``.npz`` per item, optionally cut to ``max_agents`` agents."""

    def __init__(self, files: list[Path], max_agents: int | None = None):
        self.files = list(files)
        self.max_agents = max_agents

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, index: int) -> SceneArrays:
        scene = SceneArrays.load(self.files[index])
        return scene if self.max_agents is None else limit_agents(scene, self.max_agents)


class EpochSeeded:
    """A sampler mixin whose epoch ``e`` draws with its generator seeded ``seed + e``.

    Lightning's fit loop calls :meth:`set_epoch` before each training epoch (through its DDP wrapper too). So a run
    resumed at epoch ``e``, a new process with a new loader, draws what the uninterrupted run drew in that epoch; a
    generator seeded once per loader (or the global RNG, which only ``seed_everything`` sets) would replay epoch 0.
    """

    seed: int
    generator: torch.Generator
    #: The epoch last set (``DistributedSampler`` names it the same): :class:`ResumableTrainLoader` reads it.
    epoch: int = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch
        self.generator.manual_seed(self.seed + epoch)


class EpochSeededShuffle(EpochSeeded, RandomSampler):
    """A training epoch's order: a permutation of ``data_source`` drawn with ``seed + epoch`` (:class:`EpochSeeded`).

    Still a ``RandomSampler``, so under DDP Lightning replaces it with its ``DistributedSampler``, which follows the
    same rule with the same seed (``PL_GLOBAL_SEED``).
    """

    def __init__(self, data_source, seed: int):
        super().__init__(data_source, generator=torch.Generator())
        self.seed = seed
        self.set_epoch(0)


class SkipFirstBatches:
    """A loader's batches of indices, less the first :attr:`skip` of each index iterator made while it is set.

    Skipped as indices, so no scene of a skipped batch is read: resuming half an epoch in costs no loading.
    """

    def __init__(self, batches):
        self.batches = batches
        self.skip = 0

    def __iter__(self):
        return itertools.islice(iter(self.batches), self.skip, None)

    def __len__(self) -> int:
        # The epoch's full length: Lightning counts the resumed epoch's batches from the number already done.
        return len(self.batches)


class ResumableTrainLoader(DataLoader):
    """The training loader, resumable mid-epoch: a fit resumed from a checkpoint saved part-way through an epoch (a
    ``ModelCheckpoint(every_n_train_steps=N)``) goes on with the batch the uninterrupted fit would have taken next,
    where a plain ``DataLoader`` starts the epoch over (Lightning warns "your dataloader is not resumable").

    Lightning saves :meth:`state_dict` (the epoch and the batches given in it) in every checkpoint and loads it back
    on ``--ckpt_path`` before the resumed epoch starts; that epoch, drawn by its sampler as the uninterrupted one was
    (:class:`EpochSeeded`, or Lightning's ``DistributedSampler`` under DDP), then skips the batches already trained.
    Under DDP every rank loads rank 0's state: all ranks give the same number of batches per epoch, and each skips
    them in its own share. Batches are counted, not optimizer steps, so gradient accumulation resumes alike.

    ``resume_state``: a state to load at once (a constructor argument, so that it is kept when Lightning rebuilds
    the loader with its distributed sampler). :class:`SceneDataModule` keeps the state in its own checkpoint section
    too and hands it over (:meth:`SceneDataModule.load_state_dict`): Lightning's own hand-over misses a loader built
    before it restores the checkpoint's loops, which a ``configure_optimizers`` reading
    ``trainer.estimated_stepping_batches`` (VRD's one-cycle schedule) does.
    """

    _epoch: int | None = None
    _batches_given = 0
    _skipping: SkipFirstBatches | None = None

    def __init__(self, dataset: Dataset, *args, resume_state: dict | None = None, **kwargs):
        super().__init__(dataset, *args, **kwargs)
        self.resume_state = resume_state
        self._state_to_load = resume_state

    @property
    def _index_sampler(self):
        # Where torch's iterators take each batch's indices from (a persistent workers' iterator keeps this object).
        if self._skipping is None:
            self._skipping = SkipFirstBatches(super()._index_sampler)
        return self._skipping

    def state_dict(self) -> dict:
        """``{"epoch": e, "batches": n}``: ``n`` batches of epoch ``e`` given so far (its sampler's epoch)."""
        epoch = self._epoch if self._epoch is not None else getattr(self.sampler, "epoch", 0)
        return {"epoch": epoch, "batches": self._batches_given}

    def load_state_dict(self, state_dict: dict) -> None:
        """Resume epoch ``state_dict["epoch"]`` after its first ``state_dict["batches"]`` batches, if that is the
        next epoch drawn (a checkpoint saved at an epoch's end resumes at the next epoch, from its first batch)."""
        self._state_to_load = dict(state_dict)

    def __iter__(self):
        return self._epoch_batches()

    def _epoch_batches(self):
        """The epoch's batches, drawn from the first ``next`` on: Lightning makes a resumed run's first iterator
        before it sets the sampler's epoch, and torch's worker iterator draws indices as soon as it is made, so drawn
        at once (with workers) a resumed epoch came out in epoch 0's order."""
        epoch = getattr(self.sampler, "epoch", None)
        resume, self._state_to_load = self._state_to_load, None
        skip = int(resume.get("batches", 0)) if resume is not None and resume.get("epoch") == epoch else 0
        self._epoch, self._batches_given = epoch, skip
        self._index_sampler.skip = skip
        try:
            batches = super().__iter__()  # makes (or resets) the iterator, which takes its index iterator now
        finally:
            self._index_sampler.skip = 0
        for batch in batches:
            self._batches_given += 1
            yield batch


def training_seed() -> int:
    """The seed of the training order: ``seed_everything``'s (``PL_GLOBAL_SEED``, the one Lightning's DDP sampler
    reads), or the torch RNG's initial seed in a process that never called it."""
    seed = os.environ.get("PL_GLOBAL_SEED")
    return int(seed) if seed is not None else torch.initial_seed()


#: The settings (besides the history window) that shape the encoder's inputs, each with the value of a DataModule
#: that has no such switch (inD always keeps its lane boundaries; AV2 always has its map); the export records them.
#: ``observed_history_steps``: how many of the history's last steps a scene can have observed (all of them but for
#: INTERACTION's cases, which observe 1 s: the rest of the window is always masked).
INPUT_SETTINGS = {"map_radius_m": None, "max_polyline_points": None, "include_lane_boundaries": True, "use_map": True,
                  "observed_history_steps": None}


class SceneDataModule(pl.LightningDataModule):
    """Base of every dataset: a subclass lists its raw sources and extracts scenes; this class does the rest.

    Parameters
    ----------
    data_root : folder of the raw download (or of generated data in the same format).
    cache_dir : where preprocessed scenes go; default ``<data_root>/.vrd_cache``.
    horizon_s : prediction horizon, 3.0 or 6.0 in the paper.
    num_history_steps : observation window at 10 Hz, ending at the present (40 = 4 s).
    test_split : the split that ``vrd test`` scores (``predict`` uses ``predict_split``).
    num_workers : loader worker processes per training process; default (None) from the CPU count
        (:func:`default_loader_workers`).
    skip_bad : skip bad sources (counted, and listed with their reasons in ``skipped_<split>.json`` beside the
        cache) instead of stopping at the first with its :class:`~datamodules.errors.DataError`.
    max_scenes_per_split : keep only the first N sources per split (quick experiments).
    limit_eval_scenarios : validate and test on a fixed subset of N scenes of their split (:func:`eval_subset`);
        the paper's ablations use 7,500 of AV2's validation scenarios.
    max_train_agents : in training only, keep the ego, the scored agents, then the nearest, up to this many per
        scene; evaluation always sees every agent.
    """

    #: Name of the cache folder; subclasses override.
    cache_name = "scenes"
    #: Which map polylines a scene keeps (:data:`datamodules.scene.MAP_RULES`); the export records it.
    map_rule = MAP_RULE_EUCLIDEAN
    #: The ``vrd generate`` format whose files this DataModule reads (None: no generator writes them): a
    #: reduced-precision export validates on data of this format (:func:`vrd_lightning.precision.validation_data`).
    generated_format: str | None = None
    #: Settings whose value the DataModule works out when built (from the data folder, say): the checkpoint records
    #: the value found, so that `vrd export` rebuilds the DataModule without the data.
    resolved_settings: tuple[str, ...] = ()
    #: The flags that messages name: the LightningCLI's ``--data.*``. A command with flags of its own sets them on
    #: the instance (`vrd plot`: ``--data_root``, and ``--split`` for every split), so its errors name its flags; a
    #: mixture gives each of its datasets the prefix of that dataset's own flags
    #: (``--data.datasets.NAME.init_args.``: a mixture has no ``--data.data_root``).
    data_flag_prefix = "--data."
    data_root_flag = "--data.data_root"
    split_flag: str | None = None

    def __init__(
        self,
        data_root: str,
        cache_dir: str | None = None,
        batch_size: int = 16,
        eval_batch_size: int | None = None,
        num_workers: int | None = None,
        preprocess_workers: int | None = None,
        horizon_s: float = 6.0,
        num_history_steps: int = 40,
        map_radius_m: float = 150.0,
        max_polyline_points: int = 20,
        train_split: str = "train",
        val_split: str = "val",
        test_split: str = "val",
        predict_split: str = "test",
        skip_bad: bool = False,
        max_scenes_per_split: int | None = None,
        max_train_agents: int | None = None,
        limit_eval_scenarios: int | None = None,
    ):
        super().__init__()
        # Stored in checkpoints, so `vrd plot` and `vrd export` can rebuild the data exactly as it was trained on.
        self.save_hyperparameters()
        self.hparams.update(self.resolved_hparams())
        if round(horizon_s * 10) != horizon_s * 10 or horizon_s <= 0:
            raise ValueError(f"horizon_s must be a positive multiple of 0.1 s, got {horizon_s}")
        check_at_least_one(batch_size=batch_size, eval_batch_size=eval_batch_size, num_history_steps=num_history_steps,
                           max_scenes_per_split=max_scenes_per_split, max_train_agents=max_train_agents)
        if num_workers is not None and num_workers < 0:
            raise SettingsError(f"--data.num_workers must be at least 0 (0 loads in the training process), got {num_workers}")
        # "~/datasets/av2" of a config file reached here unexpanded (no shell reads it) and named a folder "~".
        self.data_root = Path(data_root).expanduser()
        self.cache_dir = Path(cache_dir).expanduser() if cache_dir else self.data_root / ".vrd_cache"
        self.batch_size = batch_size
        self.eval_batch_size = eval_batch_size or batch_size
        self.num_workers = num_workers
        self.preprocess_workers = preprocess_workers
        self.horizon_s = horizon_s
        self.num_history_steps = num_history_steps
        # Every step of the history window can be observed (a dataset whose scenes observe fewer sets it lower).
        self.observed_history_steps = num_history_steps
        self.map_radius_m = map_radius_m
        self.max_polyline_points = max_polyline_points
        self.splits = {"fit": train_split, "validate": val_split, "test": test_split, "predict": predict_split}
        self.skip_bad = skip_bad
        self.max_scenes_per_split = max_scenes_per_split
        self.max_train_agents = max_train_agents
        if limit_eval_scenarios is not None and limit_eval_scenarios < 1:
            raise ValueError(f"limit_eval_scenarios must be at least 1, got {limit_eval_scenarios}")
        self.limit_eval_scenarios = limit_eval_scenarios
        self.datasets: dict[tuple[str, bool], CachedSceneDataset] = {}
        #: split -> scenarios skipped as bad by the last build of that split (with ``skip_bad``).
        self.num_skipped: dict[str, int] = {}

    @property
    def num_future_steps(self) -> int:
        return int(round(self.horizon_s * 10))

    # --- what a dataset implements -------------------------------------------------------------------------
    def resolved_hparams(self) -> dict:
        """``{setting: value}`` of the :attr:`resolved_settings` as this DataModule resolved them (set before
        ``SceneDataModule.__init__`` runs), which replace the values given (such as ``"auto"``) in checkpoints."""
        return {name: getattr(self, name) for name in self.resolved_settings}

    @abstractmethod
    def list_sources(self, split: str) -> list[Source]:
        """The raw sources of a split, in a deterministic order."""

    @abstractmethod
    def extractor(self) -> Extractor:
        """A picklable callable from a :class:`Source` to its scenes, with the settings bound."""

    def extractor_settings(self) -> dict:
        """Everything that changes the extracted content; it keys the cache."""
        return {
            "num_history_steps": self.num_history_steps,
            "num_future_steps": self.num_future_steps,
            "map_radius_m": self.map_radius_m,
            "max_polyline_points": self.max_polyline_points,
        }

    # --- shared machinery ----------------------------------------------------------------------------------
    @property
    def cache(self) -> SceneCache:
        return SceneCache(self.cache_dir, self.cache_name, self.extractor_settings())

    def scene_files(self, split: str) -> list[Path]:
        """Preprocess a split (cached, parallel, resumable) and return its scene files."""
        self.check_data_root()
        self.warn_if_generation_unfinished()
        sources = self.list_sources(split)
        if self.max_scenes_per_split is not None:
            sources = sources[: self.max_scenes_per_split]
        if not sources:
            raise self.no_sources_error(split)
        cache = self.cache
        files = cache.build(
            split, sources, self.extractor(), num_workers=self.preprocess_workers, skip_bad=self.skip_bad
        )
        self.num_skipped[split] = cache.num_skipped
        return files

    def check_split_exists(self, split: str) -> None:
        """Raise :class:`NoSourcesError` (naming the setting) when ``split`` has no sources, reading nothing else."""
        self.check_data_root()
        if not self.list_sources(split):
            raise self.no_sources_error(split)

    def check_data_root(self) -> None:
        """Raise :class:`NoSourcesError` naming ``data_root`` and its flag where it is no folder (a typo, an unmounted
        disk): every split of it would have "no scenarios found", as if it held another dataset."""
        problem = missing_root_problem(self.data_root, self.data_root_flag)
        if problem:
            raise NoSourcesError(self.data_root, problem)

    def warn_if_generation_unfinished(self) -> None:
        """Warn, once, where ``data_root`` is a folder that ``vrd generate`` began and did not finish (killed): its
        splits hold part of the data, each scenario whole, and a run would read them as if they were all of it."""
        from datamodules.generate.provenance import unfinished_generation

        if getattr(self, "_generation_checked", False):
            return
        self._generation_checked = True
        problem = unfinished_generation(self.data_root)
        if problem:
            log.warning("%s", problem)

    def no_sources_error(self, split: str) -> NoSourcesError:
        """The error for a split with nothing to read, naming the folder and the setting that chose the split."""
        return NoSourcesError(
            self.data_root,
            f"no scenarios found for split {split!r} ({self.split_settings(split)}; is {self.data_root_flag} "
            f"{with_article(type(self).__name__)} dataset?)",
        )

    def setting_flag(self, name: str) -> str:
        """The flag that sets ``name`` (``"--data.horizon_s"``), for messages; a mixture names its datasets' flags."""
        return f"{self.data_flag_prefix}{name}"

    def split_settings(self, split: str) -> str:
        """The settings that name ``split``, for messages: ``"--data.test_split is 'val'"`` (``"--split is 'val'"``
        where a command names the split with one flag of its own, :attr:`split_flag`)."""
        if self.split_flag is not None:
            return f"{self.split_flag} is {split!r}"
        settings = {"fit": "train_split", "validate": "val_split", "test": "test_split", "predict": "predict_split"}
        names = [f"{self.data_flag_prefix}{settings[stage]}" for stage, name in self.splits.items() if name == split]
        return f"{' and '.join(names) or 'split'} {'are' if len(names) > 1 else 'is'} {split!r}"

    def dataset(self, split: str, evaluation: bool = False) -> CachedSceneDataset:
        """The scenes of ``split``; for ``evaluation`` (validate, test), limited by ``limit_eval_scenarios``."""
        key = (split, evaluation and self.limit_eval_scenarios is not None)
        if key not in self.datasets:
            files = self.scene_files(split)
            if not files:
                # A DataError (one line from the command, not a traceback): a window longer than the recordings, say.
                raise DataError(
                    self.data_root,
                    f"split {split!r} yields no scenes with these settings ({self.split_settings(split)}; skipped as "
                    f"bad: {self.num_skipped.get(split, 0)})",
                )
            if key[1]:
                files = eval_subset(files, self.limit_eval_scenarios)
            self.datasets[key] = CachedSceneDataset(files)
        return self.datasets[key]

    def prepare_data(self) -> None:
        # Lightning calls this on one process per node: the cache is built once, then every rank reads it.
        pass

    def setup(self, stage: str) -> None:
        if stage == "fit":
            # Both splits must exist before the training split is preprocessed (minutes on a full download).
            for split in (self.splits["fit"], self.splits["validate"]):
                self.check_split_exists(split)
            self.dataset(self.splits["fit"])
            self.dataset(self.splits["validate"], evaluation=True)
        elif stage in ("validate", "test"):
            command = getattr(stage, "value", stage)  # Lightning passes a TrainerFn, whose str() is its enum name
            split = self.splits[stage]
            dataset = self.dataset(split, evaluation=True)
            if len(dataset) and not SceneArrays.load(dataset.files[0]).has_future:
                setting = self.setting_flag("val_split" if command == "validate" else "test_split")
                raise SettingsError(
                    f"{self.split_settings(split)}, a split without ground-truth futures, so `vrd {command}` cannot "
                    f"score it: choose a split with ground truth (e.g. {setting} val) or use `vrd predict`"
                )
        elif stage == "predict":
            self.dataset(self.splits["predict"])

    def _eval_sampler(self, dataset: Dataset) -> Sampler | None:
        """Under DDP, a sampler that gives each scene to exactly one rank (for validate, test and predict).

        Lightning's default ``DistributedSampler`` pads the dataset to a multiple of the world size by repeating
        scenes, so the metrics, reduced across ranks, would count those scenes twice. This one leaves the ranks a
        batch apart instead, which evaluation allows (no collective runs per step); Lightning keeps a sampler that
        already is a ``DistributedSampler``. ``None`` outside DDP, or where ``use_distributed_sampler`` is off.
        """
        trainer = getattr(self, "trainer", None)
        kwargs = trainer.distributed_sampler_kwargs if trainer is not None else None
        if not kwargs or kwargs.get("num_replicas", 1) <= 1:
            return None
        if not trainer._accelerator_connector.use_distributed_sampler:
            return None
        if len(dataset) < kwargs["num_replicas"]:
            log.warning(
                "%d scene(s) for %d processes: some rank would get none, so Lightning's padding sampler is used and "
                "repeated scenes are counted twice in the metrics",
                len(dataset),
                kwargs["num_replicas"],
            )
            return None
        return UnrepeatedDistributedSampler(dataset, num_replicas=kwargs["num_replicas"], rank=kwargs["rank"])

    def loader_workers(self) -> int:
        if self.num_workers is not None:
            return self.num_workers
        trainer = getattr(self, "trainer", None)
        per_node = getattr(trainer, "num_devices", 1) if trainer is not None else 1
        return default_loader_workers(per_node)

    def _pin_memory(self) -> bool:
        """Page-locked batches (copied to the GPU asynchronously) when training on CUDA."""
        trainer = getattr(self, "trainer", None)
        if trainer is None:
            return False
        return trainer.strategy.root_device.type == "cuda" and torch.cuda.is_available()

    def state_dict(self) -> dict:
        """The training loader's state (:class:`ResumableTrainLoader`), which Lightning saves in checkpoints."""
        trainer = getattr(self, "trainer", None)
        loader = trainer.train_dataloader if trainer is not None else None
        return {"train_loader": loader.state_dict()} if isinstance(loader, ResumableTrainLoader) else {}

    def load_state_dict(self, state_dict: dict) -> None:
        """Hand the checkpoint's training loader state to the training loader: to the one built already (VRD builds
        it when it restores its LR schedule, before Lightning restores the DataModule), else to the next
        :meth:`train_dataloader`."""
        state = state_dict.get("train_loader")
        trainer = getattr(self, "trainer", None)
        loader = trainer.train_dataloader if trainer is not None else None
        if state is not None and isinstance(loader, ResumableTrainLoader):
            loader.load_state_dict(state)
        else:
            self._train_loader_state = state

    def _loader(self, dataset: Dataset, shuffle: bool, batch_size: int, sampler: Sampler | None = None) -> DataLoader:
        """A loader of ``dataset``: for training (``shuffle``), a :class:`ResumableTrainLoader` drawing with
        ``sampler`` (default :class:`EpochSeededShuffle`); for evaluation, a ``DataLoader`` in order."""
        workers = self.loader_workers()
        settings = dict(batch_size=batch_size, num_workers=workers, collate_fn=SceneBatch.collate,
                        pin_memory=self._pin_memory(), persistent_workers=workers > 0)  # fmt: skip
        if not shuffle:
            return DataLoader(dataset, sampler=self._eval_sampler(dataset), **settings)
        sampler = EpochSeededShuffle(dataset, training_seed()) if sampler is None else sampler
        resume_state, self._train_loader_state = getattr(self, "_train_loader_state", None), None
        return ResumableTrainLoader(dataset, sampler=sampler, resume_state=resume_state, **settings)

    def train_dataloader(self) -> DataLoader:
        train = self.dataset(self.splits["fit"])
        if self.max_train_agents:
            train = CachedSceneDataset(train.files, self.max_train_agents)
        return self._loader(train, True, self.batch_size)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.dataset(self.splits["validate"], evaluation=True), False, self.eval_batch_size)

    def test_dataloader(self) -> DataLoader:
        return self._loader(self.dataset(self.splits["test"], evaluation=True), False, self.eval_batch_size)

    def predict_dataloader(self) -> DataLoader:
        dataset = self.dataset(self.splits["predict"])
        self.check_every_process_predicts(dataset)
        return self._loader(dataset, False, self.eval_batch_size)

    def check_every_process_predicts(self, dataset: Dataset) -> None:
        """Refuse a DDP predict of fewer scenes than processes: Lightning's predict sampler gives each scene to one
        process and fails with a bare ``AssertionError`` (a traceback on every rank) when one would get none.

        Raises
        ------
        SettingsError
            Naming the split, its number of scenes and the processes.
        """
        trainer = getattr(self, "trainer", None)
        kwargs = trainer.distributed_sampler_kwargs if trainer is not None else None
        processes = kwargs.get("num_replicas", 1) if kwargs else 1
        if processes > len(dataset) and trainer._accelerator_connector.use_distributed_sampler:
            raise SettingsError(
                f"{self.split_settings(self.splits['predict'])}, a split of {len(dataset)} scene(s), but the predict "
                f"runs {processes} processes and each needs at least one: run it on at most {len(dataset)} "
                f"device(s) (--trainer.devices)"
            )


class SettingsSceneDataModule(SceneDataModule):
    """A dataset whose extraction is one module-level function of one settings dataclass.

    A subclass sets ``extract_function`` (called as ``extract_function(source, settings=...)``) and defines the
    ``settings`` property; the settings key the cache and are bound into the picklable extractor.
    """

    extract_function = None

    @property
    @abstractmethod
    def settings(self):
        """The frozen dataclass of everything the extraction reads."""

    def extractor_settings(self) -> dict:
        return {**super().extractor_settings(), **dataclasses.asdict(self.settings)}

    def extractor(self) -> Extractor:
        return functools.partial(type(self).extract_function, settings=self.settings)
