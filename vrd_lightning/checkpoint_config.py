"""Self-describing checkpoints: the model and the DataModule of a checkpoint, as a config for the Lightning CLI.

A checkpoint written through the CLI (``vrd fit``, and ``vrd demo``, which runs ``vrd fit``) holds the model's
``hyper_parameters`` and the DataModule's ``datamodule_hyper_parameters``, each with its ``_class_path``. With
``--ckpt_path CKPT``, :func:`with_checkpoint_config` puts both into the arguments as a config placed after the
user's ``--config`` files and before every other flag. So the checkpoint's settings override a generic config file,
and a flag given on the command line overrides the checkpoint (``--data.data_root``, ``--data.test_split`` ...).
Lightning's own ``_parse_ckpt_path`` (model only, and overriding the command line) is replaced by this.

A ``--ckpt_path`` URL (``s3://``, ``https://``, any fsspec protocol) is downloaded once to a local temporary file
(:func:`local_checkpoint_copy`) that every check and the Trainer then read like any other checkpoint file.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import warnings
from pathlib import Path, PurePosixPath

import yaml

#: DataModule settings that change the encoder's inputs (overriding one prints a warning); INTERACTION's
#: ``num_observed_frames`` is how much of a case's history window is observed.
MODEL_INPUT_DATA_SETTINGS = ("num_history_steps", "map_radius_m", "include_lane_boundaries", "max_polyline_points",
                             "use_map", "num_observed_frames")
#: Model settings that change what the encoder reads from those inputs.
MODEL_INPUT_MODEL_SETTINGS = ("history_stride",)
#: DataModule settings that do not change the run (how many processes load or preprocess the same scenes): a resume
#: that changes them trains the same setup, so they are not warned about.
WORKER_DATA_SETTINGS = ("num_workers", "preprocess_workers")
#: ``--ckpt_path`` values that Lightning resolves itself (no file of that name is expected).
LIGHTNING_CKPT_ALIASES = ("last", "best", "hpc", "registry")


class CheckpointError(ValueError):
    """A ``--ckpt_path`` that is not a readable checkpoint; the message names the file and what is wrong."""


def is_url(ckpt_path: str | Path | None) -> bool:
    """Whether ``ckpt_path`` is a URL (``s3://bucket/x.ckpt``, ``https://...``) rather than a local path."""
    return ckpt_path is not None and "://" in str(ckpt_path)


#: URL -> its local copy, so that the checks and the Trainer of one command download a checkpoint once.
_LOCAL_COPIES: dict[str, Path] = {}


def local_checkpoint_copy(url: str) -> Path:
    """A local copy of the checkpoint at ``url``, downloaded through Lightning's fsspec file systems (the ones its
    Trainer would read the URL with) into a temporary folder removed when the process exits.

    The copy is what gets read: Lightning would load an ``http(s)`` checkpoint with ``weights_only=False``
    (unpickling whatever the server sends), and it would skip the checks that a local file gets.

    Raises
    ------
    CheckpointError
        Naming the URL and why it cannot be read (no file there, no fsspec backend for its protocol, a network
        error ...).
    """
    if url in _LOCAL_COPIES:
        return _LOCAL_COPIES[url]
    import atexit
    import shutil
    import tempfile
    from urllib.parse import urlsplit

    from lightning.fabric.utilities.cloud_io import get_filesystem

    folder = Path(tempfile.mkdtemp(prefix="vrd-ckpt-"))
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    local = folder / (PurePosixPath(urlsplit(url).path).name or "checkpoint.ckpt")
    try:
        with get_filesystem(url).open(url, "rb") as source, local.open("wb") as target:
            shutil.copyfileobj(source, target, 1 << 20)
    except FileNotFoundError:
        shutil.rmtree(folder, ignore_errors=True)
        raise CheckpointError(f"checkpoint not found: {url} does not exist") from None
    except Exception as error:  # each fsspec backend (s3fs, aiohttp, gcsfs ...) raises errors of its own
        shutil.rmtree(folder, ignore_errors=True)
        reason = str(error).split(". ")[0] or type(error).__name__
        raise CheckpointError(f"checkpoint {url} cannot be downloaded: {reason}") from None
    _LOCAL_COPIES[url] = local
    # Lightning's "Restoring states from" line names the copy: this says what it is a copy of.
    print(f"vrd: checkpoint {url} downloaded to {local} (removed when the command ends)", file=sys.stderr)
    return local


def read_checkpoint(ckpt_path: str | Path) -> dict:
    """The checkpoint dict at ``ckpt_path`` (a file, or a URL read from its :func:`local_checkpoint_copy`), read with
    ``weights_only=True`` (a pickle holding code is refused, never unpickled).

    A zip checkpoint (what ``torch.save`` and Lightning write) is memory-mapped: its pickle is read and checked, its
    tensors are read from the file only when used, so checking a checkpoint that the Trainer then loads costs no
    second read of its weights. Copy the tensors (``load_state_dict`` does) before the file may change.

    Raises
    ------
    CheckpointError
        If the path is missing or a folder, or the file is empty, truncated, damaged, not a torch checkpoint, or
        holds no ``state_dict``, or a URL cannot be downloaded; the message names ``ckpt_path`` as given.
    """
    if is_url(ckpt_path):
        return _read_checkpoint_file(local_checkpoint_copy(str(ckpt_path)), shown=str(ckpt_path))
    return _read_checkpoint_file(Path(ckpt_path), shown=Path(ckpt_path))


def _read_checkpoint_file(path: Path, shown: str | Path) -> dict:
    """:func:`read_checkpoint` of the local file ``path``; the messages name it ``shown``."""
    import pickle

    import torch

    if path.is_dir():
        raise CheckpointError(f"checkpoint {shown} is a directory, not a checkpoint file")
    if not path.is_file():
        alias = str(shown) in LIGHTNING_CKPT_ALIASES
        raise CheckpointError(
            f"checkpoint not found: {shown} does not exist"
            + (f" (--ckpt_path {shown} is resolved only by vrd fit, validate, test and predict: give the checkpoint "
               f"file, such as RUN/checkpoints/last.ckpt)" if alias else "")
        )
    if path.stat().st_size == 0:
        raise CheckpointError(f"checkpoint {shown} is empty (0 bytes)")
    container = _container_problem(path)
    if container:
        raise CheckpointError(f"checkpoint {shown} {container}")
    try:
        with warnings.catch_warnings():  # torch warns about the pickle protocol of files it then refuses
            warnings.simplefilter("ignore", UserWarning)
            checkpoint = torch.load(str(path), weights_only=True, map_location="cpu", mmap=_is_zip(path))
    except pickle.UnpicklingError as error:
        damaged = _damaged_entry(path)  # torch checks no checksum: a flipped byte reads as an unknown opcode
        if damaged:
            raise CheckpointError(f"checkpoint {shown} {damaged}") from None
        # torch's message ends in advice to retry with weights_only=False; keep only its reason.
        reasons = [line.strip() for line in str(error).splitlines() if line.strip().startswith("Unsupported")]
        raise CheckpointError(
            f"checkpoint {shown} holds objects that weights_only=True refuses (a plain pickle, or a checkpoint of "
            f"another program), so it was not unpickled" + (f": {reasons[0]}" if reasons else "")
        ) from None
    except (RuntimeError, EOFError, OSError, ValueError, KeyError, IndexError) as error:
        # torch's own words ("[Errno 22] Invalid argument", "PytorchStreamReader failed ...") do not say what is wrong
        # with the file: the container was checked above, so what is left is damage inside it.
        raise CheckpointError(f"checkpoint {shown} {_damage(path, error)}") from None
    if not isinstance(checkpoint, dict) or not isinstance(checkpoint.get("state_dict"), dict):
        raise CheckpointError(f"checkpoint {shown} is not a Lightning checkpoint: it holds no state_dict")
    return checkpoint


#: The first byte of a pickle of protocol 2 or later: a legacy (pre-zip) torch file and a plain pickle start so.
PICKLE_START = b"\x80"


def _container_problem(path: Path) -> str | None:
    """What is wrong with ``path``'s container, read without torch (whose errors name none of these; some of its
    readers fail with a bare ``KeyError`` on a text file), or None where it is a whole zip archive holding a
    ``data.pkl`` (what ``torch.save`` writes) or starts as a pickle (a legacy torch file, read by torch)."""
    import zipfile

    if _is_zip(path):
        if not zipfile.is_zipfile(path):
            return "is truncated: it starts as a zip archive (what torch.save writes) but its end is missing"
        try:
            with zipfile.ZipFile(path) as archive:
                names = archive.namelist()
        except (zipfile.BadZipFile, OSError) as error:
            return f"is a damaged zip archive ({error})"
        if not any(name == "data.pkl" or name.endswith("/data.pkl") for name in names):
            return "is a zip archive but not a torch checkpoint (it holds no data.pkl)"
        return None
    with path.open("rb") as handle:
        start = handle.read(1)
    if start != PICKLE_START:
        return "is not a torch checkpoint: it is neither a zip archive (what torch.save writes) nor a pickle"
    return None


def _damage(path: Path, error: Exception) -> str:
    """What is wrong inside a checkpoint whose container :func:`_container_problem` passed but torch cannot read
    (``error``): an entry of its zip archive that fails its checksum, or a legacy torch file that ends early."""
    if not _is_zip(path):
        return "is truncated or damaged: a legacy torch file whose data ends early or is garbled"
    return _damaged_entry(path) or f"is not a checkpoint torch can read ({type(error).__name__})"


def _damaged_entry(path: Path) -> str | None:
    """``"is a damaged zip archive: ..."`` naming the first entry of the zip ``path`` whose data fails its checksum
    (reading every entry: only on an error path), or None where none does or ``path`` is not a zip archive."""
    import zipfile

    if not _is_zip(path):
        return None
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError) as damaged:
        return f"is a damaged zip archive: {damaged}"
    return None if bad is None else f"is a damaged zip archive: its entry {bad} fails its checksum"


def _is_zip(path: Path) -> bool:
    """Whether ``path`` starts as a zip file does: torch can memory-map only those (not a legacy torch file, nor a
    plain pickle, which are read whole)."""
    with path.open("rb") as handle:
        return handle.read(4) == b"PK\x03\x04"


def check_resolved_checkpoint(trainer, subcommand: str, ckpt_path: str | None) -> str | None:
    """Resolve ``--ckpt_path`` as the Trainer will, and check the file it names before the Trainer loads it, so that
    a value the Trainer cannot use is a :class:`CheckpointError` (naming the path, and what to do) instead of
    Lightning's or torch's traceback. Returns the ``ckpt_path`` to give the Trainer: the file checked (what ``last``
    resolved to; the :func:`local_checkpoint_copy` of a URL), or ``last`` itself where ``fit`` starts afresh.

    Lightning's own resolution is used (``last``: the newest ``last*.ckpt`` of the run's ``ModelCheckpoint``
    folders), so the file checked is the one the Trainer would load. ``fit --ckpt_path last`` with no last checkpoint
    starts afresh (a resumable command's first run); ``validate``, ``test`` and ``predict`` would run the untrained
    model instead, so for them that is an error.

    Raises
    ------
    CheckpointError
        If the value is empty, or ``best`` (a fresh process has no best checkpoint), or Lightning cannot resolve it,
        or ``last`` finds no checkpoint outside ``fit``, or the file is not a readable checkpoint
        (:func:`read_checkpoint`, which downloads a URL).
    """
    if ckpt_path is None:
        return None
    if str(ckpt_path) == "":
        raise CheckpointError("--ckpt_path is empty: give a checkpoint file, or last")
    resolved = _resolve_ckpt_path(trainer, subcommand, ckpt_path)
    if resolved is None:
        if subcommand == "fit":
            return ckpt_path
        folders = ", ".join(str(folder) for folder in _checkpoint_folders(trainer)) or "no ModelCheckpoint folder"
        raise CheckpointError(
            f"--ckpt_path last found no last checkpoint (last*.ckpt) in {folders}, so `vrd {subcommand}` would run the "
            f"untrained model: give the checkpoint file with --ckpt_path FILE, or the fit run's "
            f"--trainer.default_root_dir" + _listing(trainer)
        )
    if is_url(resolved):  # a URL, or `last` in a --trainer.default_root_dir URL
        read_checkpoint(resolved)
        return str(local_checkpoint_copy(str(resolved)))
    if resolved == ckpt_path and ckpt_path in LIGHTNING_CKPT_ALIASES:  # "registry", without the litmodels package
        raise CheckpointError(f"--ckpt_path {ckpt_path}: Lightning cannot resolve it here: give a checkpoint file")
    try:
        read_checkpoint(resolved)
    except CheckpointError as error:
        if ckpt_path != "last":
            raise
        folder = Path(resolved).parent
        others = _checkpoint_files(folder, exclude=Path(resolved))
        way_out = (
            "delete it and run again to start afresh, or resume from another checkpoint with --ckpt_path FILE"
            if subcommand == "fit"
            else "give another checkpoint with --ckpt_path FILE"
        )
        raise CheckpointError(
            f"{error}; --ckpt_path last picked it (the newest last checkpoint in {folder}): {way_out}"
            + (f" ({folder} also holds {', '.join(others)})" if others else "")
        ) from None
    return str(resolved)


def _resolve_ckpt_path(trainer, subcommand: str, ckpt_path: str) -> str | None:
    """The file Lightning's Trainer resolves ``ckpt_path`` to (None: ``last`` found none), or a CheckpointError
    saying why it cannot (Lightning's ValueError would be a traceback)."""
    from lightning.pytorch.trainer.states import TrainerFn

    functions = {"fit": TrainerFn.FITTING, "validate": TrainerFn.VALIDATING, "test": TrainerFn.TESTING,
                 "predict": TrainerFn.PREDICTING}  # fmt: skip
    try:
        with warnings.catch_warnings():  # Lightning warns when there is no last checkpoint; it warns again when it runs
            warnings.simplefilter("ignore")
            return trainer._checkpoint_connector._parse_ckpt_path(
                functions[subcommand], ckpt_path, model_provided=True, model_connected=False
            )
    except ValueError as error:
        if ckpt_path == "best":
            # Lightning's "best" is the best_model_path of a ModelCheckpoint that ran in this process: every vrd
            # command is a new process, so it never has one.
            raise CheckpointError(
                f"--ckpt_path best is the best checkpoint of a fit that ran earlier in the same process, and `vrd "
                f"{subcommand}` is a new process, which has none: give the checkpoint file with --ckpt_path FILE, or "
                f"--ckpt_path last" + _listing(trainer)
            ) from None
        reason = str(error).split(". ")[0]  # the rest is advice for Trainer.fit's caller, not the command line's
        raise CheckpointError(
            f"--ckpt_path {ckpt_path}: Lightning cannot resolve it ({reason}): give a checkpoint file, or last"
        ) from None


def _checkpoint_folders(trainer) -> list[Path]:
    """The folders the Trainer's ModelCheckpoints write to (and ``last`` is looked up in)."""
    from lightning.pytorch.callbacks import ModelCheckpoint

    return [
        Path(callback._ModelCheckpoint__resolve_ckpt_dir(trainer))  # Lightning's own choice of folder
        for callback in trainer.checkpoint_callbacks
        if isinstance(callback, ModelCheckpoint)
    ]


def _checkpoint_files(folder: Path, exclude: Path | None = None) -> list[str]:
    """The names of the ``*.ckpt`` files in ``folder`` (but ``exclude``), sorted."""
    return sorted(p.name for p in folder.glob("*.ckpt") if p != exclude)


def _listing(trainer) -> str:
    """`` (FOLDER holds A, B)`` for each ModelCheckpoint folder that holds checkpoints: files a user can pass."""
    held = [(folder, _checkpoint_files(folder)) for folder in _checkpoint_folders(trainer)]
    return "".join(f" ({folder} holds {', '.join(names)})" for folder, names in held if names)


def _option_value(args: list[str], name: str) -> str | None:
    """The value of ``--name V`` or ``--name=V`` in ``args`` (the last one given), else None."""
    value = None
    for i, token in enumerate(args):
        if token == name and i + 1 < len(args):
            value = args[i + 1]
        elif token.startswith(name + "="):
            value = token.split("=", 1)[1]
    return value


def _section(hparams: dict | None) -> dict | None:
    """``{"_class_path": C, **kwargs}`` (what the CLI stores) -> ``{"class_path": C, "init_args": kwargs}``."""
    if not hparams or "_class_path" not in hparams:
        return None
    init_args = {k: v for k, v in hparams.items() if not k.startswith("_")}
    # JSON round trip: tuples and other containers become plain YAML-safe lists.
    return {"class_path": hparams["_class_path"], "init_args": json.loads(json.dumps(init_args, default=list))}


#: How a DataModule rebuilt from a checkpoint's settings names itself in messages (``datamodule_origin``).
CHECKPOINT_DATAMODULE = "the checkpoint's DataModule"


def mark_checkpoint_datamodule(datamodule, sections: dict) -> None:
    """Have ``datamodule``'s messages call it the checkpoint's DataModule where it is of the class ``sections``
    (:func:`checkpoint_sections`) names: "it looks like an Argoverse 2 dataset, but the checkpoint's DataModule is
    InDDataModule" says which class read the folder and where that came from."""
    cls = type(datamodule)
    if sections.get("data", {}).get("class_path") == f"{cls.__module__}.{cls.__qualname__}":
        datamodule.datamodule_origin = CHECKPOINT_DATAMODULE


def load_checkpoint_sections(ckpt_path: str | Path) -> dict:
    """``{"model": ..., "data": ...}`` config sections of a checkpoint (those it can describe), read weights-only."""
    return checkpoint_sections(read_checkpoint(ckpt_path))


def checkpoint_sections(checkpoint: dict) -> dict:
    """``{"model": ..., "data": ...}`` config sections of a checkpoint dict (those it can describe)."""
    sections = {
        "model": _section(checkpoint.get("hyper_parameters")),
        "data": _section(checkpoint.get("datamodule_hyper_parameters")),
    }
    return {key: value for key, value in sections.items() if value is not None}


def with_checkpoint_config(args: list[str]) -> tuple[list[str], dict]:
    """``[subcommand, *options]`` with the checkpoint's config inserted; also returns the sections used.

    Arguments without ``--ckpt_path``, or with one of Lightning's own values (``--ckpt_path last``), come back
    unchanged; any other path or URL must be a readable checkpoint (:func:`read_checkpoint`).
    """
    ckpt_path = _option_value(args, "--ckpt_path")
    if not ckpt_path or ckpt_path in LIGHTNING_CKPT_ALIASES:
        return args, {}
    checkpoint = read_checkpoint(ckpt_path)
    sections = checkpoint_sections(checkpoint)
    # Options that name a class (or a config file that may): --model X, --model=X, --model.class_path X ...
    given = {token.split("=", 1)[0].removesuffix(".class_path") for token in args}
    if "model" not in sections and not given & {"--model", "--config", "-c"}:
        raise CheckpointError(
            f"checkpoint {ckpt_path} does not name its model class (not written by `vrd fit`): give --model or --config"
        )
    if "data" not in sections and not given & {"--data", "--config", "-c"}:
        raise CheckpointError(
            f"checkpoint {ckpt_path} holds no DataModule settings (not written by `vrd fit`): give --data or --config"
        )
    if "pytorch-lightning_version" not in checkpoint:
        # The Trainer restores from it too, and needs what Lightning writes (its version, loops, optimizers).
        raise CheckpointError(f"checkpoint {ckpt_path} was not written by Lightning (it has no pytorch-lightning_version)")
    if not sections:
        return args, {}
    check_sections_fit_this_version(ckpt_path, sections)
    subcommand, rest = args[0], args[1:]
    configs, others, i = [], [], 0
    while i < len(rest):
        token = rest[i]
        if token in ("--config", "-c") and i + 1 < len(rest):
            configs += rest[i : i + 2]
            i += 2
            continue
        (configs if token.startswith("--config=") else others).append(token)
        i += 1
    inserted = ["--config", yaml.safe_dump(sections, sort_keys=False)]
    return [subcommand, *configs, *inserted, *others], sections


def check_sections_fit_this_version(ckpt_path: str | Path, sections: dict) -> None:
    """Refuse a checkpoint whose model or DataModule class cannot be imported, or whose settings that class no
    longer takes (a checkpoint of another version of the code): jsonargparse would print its usage and a screen
    listing every type the option allows, with the whole settings dict, instead of naming the checkpoint.

    Raises
    ------
    CheckpointError
        Naming the checkpoint, the section, the class and the settings it does not take.
    """
    import importlib

    for key, section in sections.items():
        class_path = section["class_path"]
        module_name, _, class_name = class_path.rpartition(".")
        try:
            cls = getattr(importlib.import_module(module_name), class_name)
        except (ImportError, AttributeError, ValueError):
            raise CheckpointError(
                f"checkpoint {ckpt_path}: its {key} class {class_path} cannot be imported (a checkpoint of another "
                f"version?)"
            ) from None
        accepted = _init_settings(cls)
        unknown = sorted(set(section["init_args"]) - accepted) if accepted is not None else []
        if unknown:
            raise CheckpointError(
                f"checkpoint {ckpt_path}: its {key} settings {', '.join(unknown)} are not settings of {class_path} in "
                f"this version (a checkpoint of another version?)"
            )


def _init_settings(cls) -> set[str] | None:
    """The keyword settings ``cls(...)`` takes, following ``**kwargs`` up to the base classes' ``__init__`` as
    jsonargparse does (``Av2DataModule`` passes the base DataModule's through); None where any name is taken."""
    import inspect

    names: set[str] = set()
    for base in cls.__mro__:
        if "__init__" not in vars(base) or base is object:
            continue
        parameters = inspect.signature(base.__init__).parameters.values()
        names |= {p.name for p in parameters if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
        if not any(p.kind is p.VAR_KEYWORD for p in parameters):
            return names
    return None


def warn_on_changed_inputs(sections: dict, model_init: dict, data_init: dict,
                           resumed: str | Path | None = None, given: str = "last") -> list[str]:
    """Warn for every setting that differs from the checkpoint's and changes what the model sees.

    Parameters
    ----------
    sections : the checkpoint's ``{"model": ..., "data": ...}`` sections (:func:`checkpoint_sections`).
    model_init, data_init : the model's and the DataModule's settings the command will run with.
    resumed : the checkpoint ``fit --ckpt_path last`` resolved to. Its settings are not put into the arguments (only a
        named checkpoint's are), so the run trains with the command line's: then every model and DataModule setting
        that differs, but the worker counts (:data:`WORKER_DATA_SETTINGS`), is named in one warning, with both values.
        A ``ckpt_path`` of a ``--config`` file (``given`` is that path, not ``last``) is resumed the same way.

    Returns
    -------
    list of str
        The settings warned about, as ``data.NAME`` and ``model.NAME``.
    """
    changed = {}
    for key, final in (("data", data_init), ("model", model_init)):
        saved = sections.get(key, {}).get("init_args", {})
        for prefix, saved_part, final_part in _setting_groups(key, saved, final):
            if resumed is None:
                names = MODEL_INPUT_DATA_SETTINGS if key == "data" else MODEL_INPUT_MODEL_SETTINGS
            else:
                names = [name for name in saved_part if not (key == "data" and name in WORKER_DATA_SETTINGS)]
            for name in names:
                # The saved settings went through JSON (tuples are lists): the command line's are compared the same
                # way.
                if (name in saved_part and name in final_part
                        and json.loads(json.dumps(final_part[name], default=list)) != saved_part[name]):
                    changed[f"{prefix}{name}"] = (final_part[name], saved_part[name])
    if resumed is None:
        for name, (here, there) in changed.items():
            warnings.warn(
                f"{name} is {here!r} here but {there!r} in the checkpoint: the model was trained on other inputs than "
                f"it will see now",
                UserWarning,
                stacklevel=2,
            )
    elif changed:
        differences = ", ".join(f"{name} is {here!r} here but {there!r} in the checkpoint"
                                for name, (here, there) in changed.items())  # fmt: skip
        warnings.warn(
            f"{'--ckpt_path last' if given == 'last' else 'the ckpt_path of --config'} resumes {resumed} with this "
            f"command line's settings, not the checkpoint's: "
            f"{differences}; give the checkpoint's values to resume the same run",
            UserWarning,
            stacklevel=2,
        )
    return list(changed)


def _setting_groups(key: str, saved: dict, final: dict) -> list[tuple[str, dict, dict]]:
    """``(name prefix, saved settings, final settings)`` of a section: the section itself, and for a mixture's
    DataModule each of its datasets (``data.datasets.ind.``), whose settings are what its model sees; the mixture's
    own ``datasets`` entry is compared through them, not as one value."""
    saved_children, final_children = saved.get("datasets"), final.get("datasets")
    if key != "data" or not isinstance(saved_children, dict) or not isinstance(final_children, dict):
        return [(f"{key}.", saved, final)]
    groups = [(f"{key}.", {k: v for k, v in saved.items() if k != "datasets"}, final)]
    for name in saved_children.keys() & final_children.keys():
        saved_child, final_child = saved_children[name], final_children[name]
        if isinstance(saved_child, dict) and isinstance(final_child, dict):
            groups.append((f"{key}.datasets.{name}.", saved_child.get("init_args") or {},
                           final_child.get("init_args") or {}))  # fmt: skip
    return groups[:1] + sorted(groups[1:], key=lambda group: group[0])


def warn_if_untrained(subcommand: str, ckpt_path: str | None, model) -> bool:
    """Warn that ``vrd validate``, ``test`` or ``predict`` with no ``--ckpt_path`` runs ``model`` with its untrained
    (random) weights, where it has any: a forgotten ``--ckpt_path`` wrote metrics or a submission of an untrained
    model without a word (``--ckpt_path last`` that finds no checkpoint is refused for the same reason). A model
    without weights (``ConstantVelocity``) needs no checkpoint. Returns whether it warned."""
    if subcommand == "fit" or ckpt_path is not None or not any(True for _ in model.parameters()):
        return False
    warnings.warn(
        f"vrd {subcommand} has no --ckpt_path: it runs {type(model).__name__} with its untrained (random) weights; "
        f"give --ckpt_path FILE, or last, to run a trained one",
        UserWarning,
        stacklevel=2,
    )
    return True


def check_weights_fit(ckpt_path: str | Path, sections: dict, model, model_init: dict) -> None:
    """Refuse a model class or model settings other than the checkpoint's where its weights no longer fit
    (``--model=ConstantVelocity`` or ``--model.hidden_dim`` given with ``--ckpt_path``), before any data is read: the
    Trainer would load them only after preprocessing, and fail with torch's screenful of weight names.

    The checkpoint is read again only when the model's class or some model setting differs from its own.

    Raises
    ------
    CheckpointError
        Naming the checkpoint, the class or settings that differ (here and in the checkpoint) and a weight that does
        not fit.
    """
    saved = sections.get("model", {}).get("init_args", {})
    saved_class = sections.get("model", {}).get("class_path")
    changed = {f"--model.{name}": (model_init[name], value) for name, value in saved.items()
               if name in model_init and model_init[name] != value}  # fmt: skip
    if saved_class not in (None, f"{type(model).__module__}.{type(model).__qualname__}"):
        changed = {"--model": (type(model).__name__, saved_class), **changed}
    if not changed:
        return
    weights = read_checkpoint(ckpt_path)["state_dict"]
    expected = model.state_dict()
    misfits = [f"{name} {tuple(weights[name].shape)} in the checkpoint, {tuple(value.shape)} here"
               for name, value in expected.items() if name in weights and weights[name].shape != value.shape]  # fmt: skip
    missing = sorted(set(expected) - set(weights)) + sorted(set(weights) - set(expected))
    if misfits or missing:
        settings = ", ".join(f"{flag} is {here!r} here but {there!r} in the checkpoint"
                             for flag, (here, there) in changed.items())  # fmt: skip
        detail = misfits[0] if misfits else f"{missing[0]} is in only one of them"
        raise CheckpointError(
            f"checkpoint {ckpt_path}: its weights do not fit the model of these settings ({settings}): {detail}; "
            f"drop those flags to use the checkpoint's"
        )


def load_model_module(ckpt_path: str | Path):
    """The checkpoint's LightningModule (its own class, from ``_class_path``), read with ``weights_only=True``."""
    from lightning.pytorch.cli import instantiate_module

    checkpoint = read_checkpoint(ckpt_path)
    section = _section(checkpoint.get("hyper_parameters"))
    if section is None:
        raise CheckpointError(f"{ckpt_path}: the checkpoint does not name its model class (not written by `vrd fit`)")
    from vrd_lightning.forecasting import ForecastModule

    try:
        module = instantiate_module(ForecastModule, {"_class_path": section["class_path"], **section["init_args"]})
        module.load_state_dict(checkpoint["state_dict"])
    except _REBUILD_ERRORS as error:
        raise CheckpointError(
            f"{ckpt_path}: its {section['class_path']} cannot be rebuilt from its settings and weights (a checkpoint "
            f"of another version?): {_rebuild_reason(error)}"
        ) from None
    return module.eval()


#: What rebuilding a checkpoint's class from its settings raises for a bad one: jsonargparse wraps a wrong class path
#: or a setting of the wrong type in ``argparse.ArgumentError``, which is none of the others.
_REBUILD_ERRORS = (ImportError, TypeError, ValueError, RuntimeError, argparse.ArgumentError)


def _rebuild_reason(error: BaseException, limit: int = 400) -> str:
    """One line saying why a checkpoint's class could not be rebuilt: the innermost error of the chain (jsonargparse
    nests the reason under pages of its union alternatives), with the setting it names, on one line."""
    keys = []
    while True:
        keys += re.findall(r'Parser key "([^"]+)"', str(error).split("\n", 1)[0])
        inner = error.__cause__ or error.__context__
        if inner is None:
            break
        error = inner
    lines = [line.strip(" \t-") for line in str(error).splitlines() if line.strip(" \t-")] or [type(error).__name__]
    # load_state_dict's "Error(s) in loading state_dict for VRD:" says nothing without the first error under it.
    reason = " ".join(lines[:2]) if lines[0].endswith(":") and len(lines) > 1 else lines[0]
    setting = next((key for key in reversed(keys) if key not in ("module", "data", "model")), None)
    if setting and setting not in reason:
        reason = f"{setting}: {reason}"
    return reason if len(reason) <= limit else reason[: limit - 3] + "..."


def load_vrd_module(ckpt_path: str | Path):
    """:func:`load_model_module` of a checkpoint that must hold a :class:`~vrd_lightning.module.VRD`."""
    from vrd_lightning.module import VRD

    module = load_model_module(ckpt_path)
    if not isinstance(module, VRD):
        from datamodules.base import with_article

        raise CheckpointError(f"{ckpt_path} is {with_article(type(module).__name__)} checkpoint; a VRD checkpoint is needed")
    return module


def load_datamodule(ckpt_path: str | Path, dataset: str | None = None, **overrides):
    """The checkpoint's DataModule with its stored settings, ``overrides`` replacing some (warned as in the CLI); with
    ``dataset``, the DataModule of that dataset of a mixture's (:func:`mixture_datasets`), ``overrides`` applied to it.

    Raises
    ------
    CheckpointError
        If the checkpoint holds no DataModule settings, ``dataset`` is not one of its mixture's, or the DataModule
        cannot be rebuilt.
    """
    import lightning.pytorch as pl
    from lightning.pytorch.cli import instantiate_module

    sections = load_checkpoint_sections(ckpt_path)
    if "data" not in sections:
        raise CheckpointError(f"{ckpt_path}: the checkpoint holds no DataModule settings (not written by `vrd fit`)")
    if dataset is not None:
        names = mixture_datasets(sections)
        if dataset not in names:
            raise CheckpointError(f"{ckpt_path}: its DataModule {sections['data']['class_path']} has no dataset "
                                  f"{dataset!r} (its datasets: {', '.join(map(repr, names)) or 'none'})")  # fmt: skip
        sections = {**sections, "data": sections["data"]["init_args"]["datasets"][dataset]}
    init_args = {**sections["data"]["init_args"], **overrides}
    warn_on_changed_inputs(sections, {}, init_args)
    try:
        return instantiate_module(pl.LightningDataModule, {"_class_path": sections["data"]["class_path"], **init_args})
    except _REBUILD_ERRORS as error:
        raise CheckpointError(
            f"{ckpt_path}: its DataModule {sections['data']['class_path']} cannot be rebuilt from its settings: "
            f"{_rebuild_reason(error)}"
        ) from None


def mixture_datasets(sections: dict) -> list[str]:
    """The names of the datasets of a checkpoint's mixture (``MixedDataModule``), in order; empty for a single
    DataModule or none (``sections`` as :func:`checkpoint_sections` gives them)."""
    datasets = sections.get("data", {}).get("init_args", {}).get("datasets")
    return list(datasets) if isinstance(datasets, dict) else []
