"""``vrd``: the Lightning CLI (fit, validate, test, predict) and the project's own subcommands beside it."""

from __future__ import annotations

import argparse
import json
import re
import sys
import warnings
from pathlib import Path
from typing import Literal

TRAINER_SUBCOMMANDS = {
    "fit": "train a model (Lightning)",
    "validate": "score a model on --data.val_split; --metrics_out FILE writes the metrics as JSON (Lightning)",
    "test": "score a model on --data.test_split; --metrics_out FILE writes the metrics as JSON (Lightning)",
    "predict": "forecast --data.predict_split; --predictions_out FILE writes them: an AV2 submission parquet, or a "
               "forecast table (.parquet or .jsonl) (Lightning)",
}
TOOL_SUBCOMMANDS = {
    "generate": "write simulated traffic in a real dataset's format: av2, ind, round, exid, highd or interaction",
    "demo": "generate data, train VRD, and compare it with constant velocity (README's first command)",
    "plot": "draw dreamed rollouts against the ground truth as PNGs",
    "export": "export a checkpoint's encoder, RSSM step and fused dream to ONNX (--precision fp32|int8|bf16)",
    "serve": "serve exported ONNX graphs over HTTP with onnxruntime",
}


def print_overview() -> None:
    print("usage: vrd SUBCOMMAND [options]   (vrd SUBCOMMAND --help for details)\n")
    print("subcommands:")
    for name, text in {**TRAINER_SUBCOMMANDS, **TOOL_SUBCOMMANDS}.items():
        print(f"  {name:<10} {text}")


def run_lightning_cli(args: list[str] | None = None) -> None:
    """Lightning's CLI on ``[subcommand, *options]`` (default ``sys.argv[1:]``), reading ``--ckpt_path``'s settings."""
    from lightning.pytorch.cli import LightningCLI

    from vrd_lightning.checkpoint_config import (
        LIGHTNING_CKPT_ALIASES,
        check_resolved_checkpoint,
        check_weights_fit,
        is_url,
        load_checkpoint_sections,
        mark_checkpoint_datamodule,
        warn_if_untrained,
        warn_on_changed_inputs,
        with_checkpoint_config,
    )
    from vrd_lightning.checkpoint_io import use_atomic_checkpoint_io

    import datamodules.registry  # noqa: F401  (makes every DataModule selectable by class name)
    import vrd_lightning.registry  # noqa: F401  (likewise every model)
    from datamodules.base import SceneDataModule
    from datamodules.errors import SettingsError
    from vrd_lightning.forecasting import ForecastModule, check_model_fits_data, check_predict_num_worlds
    from vrd_lightning.module import check_step_budget

    args, checkpoint_sections = with_checkpoint_config(list(sys.argv[1:] if args is None else args))

    class VRDCLI(LightningCLI):
        def instantiate_classes(self) -> None:
            from lightning.fabric.utilities.exceptions import MisconfigurationException

            try:
                super().instantiate_classes()
            except ValueError as error:
                settings_error = settings_error_of(error)
                if settings_error is None:
                    raise
                raise settings_error from None
            except MisconfigurationException as error:  # Lightning refusing --trainer.* settings (devices 0 ...)
                raise SettingsError(f"--trainer: {error}") from None
            mark_checkpoint_datamodule(self.datamodule, checkpoint_sections)
            # Settings that contradict each other: refused before any data is read or any step runs.
            subcommand = self.config["subcommand"]
            use_atomic_checkpoint_io(self.trainer)  # no truncated last.ckpt after a kill mid-save
            drop_logging_callbacks_without_logger(self.trainer)
            check_output_options(subcommand, self.config[subcommand])
            check_outputs_have_batches(subcommand, self.config[subcommand], self.trainer)
            check_model_fits_data(self.model, self.datamodule, subcommand)
            if subcommand == "fit":
                check_step_budget(self.model, self.trainer)
            warn_if_untrained(subcommand, self.config[subcommand].get("ckpt_path"), self.model)
            if checkpoint_sections:
                check_weights_fit(
                    self.config[subcommand]["ckpt_path"], checkpoint_sections, self.model, self._model_init(subcommand)
                )
            if subcommand == "predict":
                check_predict_num_worlds(self.model, self.config["predict"]["predict_num_worlds"])
            if subcommand == "predict" and self.config["predict"]["predictions_out"]:
                from vrd_lightning.submission import predictions_format

                config = self.config["predict"]
                self.predictions_format = predictions_format(
                    config["predictions_out"], config["predictions_format"], self.datamodule
                )

        def _model_init(self, subcommand: str) -> dict:
            init = self.config[subcommand]["model"].get("init_args")
            return init.as_dict() if init is not None else {}

        def _data_init(self, subcommand: str) -> dict:
            init = self.config[subcommand]["data"].get("init_args")
            return init.as_dict() if init is not None else {}

        def parse_arguments(self, parser, args) -> None:
            # `args` is always given (the command line with the checkpoint's config inserted, or the demo's list):
            # Lightning's warning against args beside a command line would print on every `vrd` command.
            # A flag or value jsonargparse refuses: one line naming it (parse_error_line), not its usage of every
            # Trainer flag and a screen of the types the option allows. --help and --print_config still print.
            for each in (parser, *self._subcommand_parsers.values()):
                each.exit_on_error = False
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message="LightningCLI's args parameter is intended")
                try:
                    super().parse_arguments(parser, args)
                except argparse.ArgumentError as error:
                    raise SettingsError(parse_error_line(args[0] if args else "", str(error), args)) from None

        def _parse_ckpt_path(self) -> None:
            # The checkpoint's model and DataModule are already in the arguments (with_checkpoint_config), below
            # the command line's flags; Lightning's version would put the model's above them.
            if checkpoint_sections:
                config = self.config[self.config["subcommand"]]
                init = {key: config[key].get("init_args") for key in ("model", "data")}
                warn_on_changed_inputs(
                    checkpoint_sections, *(init[k].as_dict() if init[k] is not None else {} for k in ("model", "data"))
                )

        def _run_subcommand(self, subcommand: str) -> None:
            # A --ckpt_path the Trainer cannot use (best in a new process, a missing or corrupt last.ckpt ...): a
            # CheckpointError here, not Lightning's or torch's traceback in the Trainer. A URL's checked local copy
            # is what the Trainer loads (Lightning would unpickle an https checkpoint with weights_only=False).
            config = self.config_init[subcommand]
            if config.get("ckpt_path") is not None:
                given = str(config["ckpt_path"])
                config["ckpt_path"] = check_resolved_checkpoint(self.trainer, subcommand, config["ckpt_path"])
                # What the forecast table records: the file `last` resolved to; a URL, not its temporary copy.
                self.checkpoint_read = given if is_url(given) else config["ckpt_path"]
                check_outputs_spare_the_checkpoint(config, config["ckpt_path"])
                if not checkpoint_sections and config["ckpt_path"] not in LIGHTNING_CKPT_ALIASES:
                    # The file `last` resolved to (or a ckpt_path of a --config file), which with_checkpoint_config
                    # did not see: model flags its weights no longer fit are one line here, not torch's screen
                    # after preprocessing.
                    sections = load_checkpoint_sections(config["ckpt_path"])
                    check_weights_fit(config["ckpt_path"], sections, self.model, self._model_init(subcommand))
                    # Its settings are not in the arguments: the command runs with the command line's. A fit trains
                    # with them (say where any differs); validate, test and predict score the weights on inputs
                    # other than they were trained on where an input setting differs (say so, as for an override
                    # of a named checkpoint's).
                    warn_on_changed_inputs(sections, self._model_init(subcommand), self._data_init(subcommand),
                                           resumed=config["ckpt_path"] if subcommand == "fit" else None,
                                           given=given)  # fmt: skip
            super()._run_subcommand(subcommand)

        def add_arguments_to_parser(self, parser) -> None:
            parser.add_argument(
                "--metrics_out", type=str | None, default=None, help="test, validate: write metrics JSON here"
            )
            parser.add_argument(
                "--predictions_out", type=str | None, default=None,
                help="predict: write the forecasts here: an AV2 submission for a .parquet of AV2 6 s forecasts, else "
                     "the forecast table, in the container its suffix names (.parquet or .jsonl)",
            )
            parser.add_argument(
                "--predictions_format", type=Literal["av2", "parquet", "jsonl"] | None, default=None,
                help="predict: the format of --predictions_out, instead of its suffix's: av2 (the Argoverse 2 "
                     "challenge's submission), or the forecast table as parquet or jsonl",
            )
            parser.add_argument("--predict_num_worlds", type=int, default=1, help="predict: 1 or 6 worlds")

        def before_predict(self) -> None:
            self.model.predict_num_worlds = self.config["predict"]["predict_num_worlds"]
            out = self.config["predict"]["predictions_out"]
            if out:
                from vrd_lightning.submission import SubmissionWriter, forecast_description

                num_worlds = self.config["predict"]["predict_num_worlds"]
                ckpt_path = getattr(self, "checkpoint_read", None)  # None: no --ckpt_path (an untrained model)
                description = forecast_description(self.model, self.datamodule, num_worlds, ckpt_path)
                self.trainer.callbacks.append(SubmissionWriter(out, self.predictions_format, description))
            check_predictions_are_written(self.trainer)

        def after_test(self) -> None:
            out = self.config["test"]["metrics_out"]
            if out and self.trainer.is_global_zero:
                write_metrics(Path(out), self.model.test_results)

        def after_validate(self) -> None:
            out = self.config["validate"]["metrics_out"]
            if out and self.trainer.is_global_zero:
                write_metrics(Path(out), self.model.validation_results)

    VRDCLI(
        ForecastModule,
        SceneDataModule,
        subclass_mode_model=True,
        subclass_mode_data=True,
        args=args,
        # The fit's config.yaml records how its checkpoints were trained: a later validate, test or predict into
        # the same --trainer.default_root_dir (the demo's, any run without a logger) saves its own beside it.
        save_config_kwargs={"overwrite": True, "config_filename": saved_config_name(args[0] if args else "")},
        auto_configure_optimizers=False,
    )


def saved_config_name(subcommand: str) -> str:
    """The file in the run's log folder that ``vrd SUBCOMMAND`` saves its config to: ``config.yaml`` for ``fit``
    (Lightning's name), ``config_SUBCOMMAND.yaml`` for the others, so that none replaces the fit's."""
    return f"config_{subcommand}.yaml" if subcommand in ("validate", "test", "predict") else "config.yaml"


def drop_logging_callbacks_without_logger(trainer) -> None:
    """Remove, with a warning, the callbacks that only log (``LearningRateMonitor``, ``DeviceStatsMonitor``) from a
    Trainer without a logger (``--trainer.logger false`` on a config that has them, as ``configs/av2.yaml``).

    Lightning raises a MisconfigurationException for them when training starts, after the data is preprocessed;
    with no logger they have nothing to do, which is what ``--trainer.logger false`` asks for.
    """
    from lightning.pytorch.callbacks import DeviceStatsMonitor, LearningRateMonitor

    if trainer.loggers:
        return
    dropped = [c for c in trainer.callbacks if isinstance(c, (LearningRateMonitor, DeviceStatsMonitor))]
    if dropped:
        trainer.callbacks = [c for c in trainer.callbacks if c not in dropped]
        names = ", ".join(sorted({type(c).__name__ for c in dropped}))
        warnings.warn(f"--trainer.logger is false: the {names} callback only logs, so it is left out", UserWarning,
                      stacklevel=2)


#: The output options of the trainer subcommands, and the subcommands that write them.
OUTPUT_OPTIONS = {"metrics_out": ("validate", "test"), "predictions_out": ("predict",)}


def check_output_options(subcommand: str, config) -> None:
    """Refuse, before any data is read, an output option that ``subcommand`` would ignore (no file, and no word of
    it) and an output path that cannot be written: found only when the file is written, after the whole run, it
    would lose the run's results.

    Raises
    ------
    SettingsError
        Naming the option, its value and the problem.
    """
    from datamodules.errors import SettingsError

    for option, writers in OUTPUT_OPTIONS.items():
        value = config.get(option)
        if value is None:
            continue
        if subcommand not in writers:
            raise SettingsError(
                f"--{option} is written by vrd {' and '.join(writers)} only; vrd {subcommand} would ignore it"
            )
        if not value:
            raise SettingsError(f"--{option} is empty: give a file")
        problem = output_path_problem(Path(value))
        if problem:
            raise SettingsError(f"--{option} {value} {problem}: the file cannot be written there")
    if config.get("predictions_format") is not None and not config.get("predictions_out"):
        raise SettingsError(
            f"--predictions_format is the format of --predictions_out, which vrd {subcommand} is not given"
            + ("" if subcommand == "predict" else " (vrd predict writes it)")
        )
    if subcommand != "predict" and config.get("predict_num_worlds", 1) != 1:
        raise SettingsError(
            f"--predict_num_worlds is used by vrd predict only; vrd {subcommand} scores "
            f"--model.init_args.eval_num_worlds"
        )


def check_predictions_are_written(trainer) -> None:
    """Refuse a ``vrd predict`` that nothing writes (no ``--predictions_out``, no ``BasePredictionWriter`` among the
    Trainer's callbacks), before any data is read: Lightning returns the forecasts to its caller, which on the
    command line has no use for them, so the whole split would be forecast and lost, with exit status 0.

    Raises
    ------
    SettingsError
        Saying how to write them.
    """
    from lightning.pytorch.callbacks import BasePredictionWriter

    from datamodules.errors import SettingsError

    if not any(isinstance(callback, BasePredictionWriter) for callback in trainer.callbacks):
        raise SettingsError(
            "vrd predict writes its forecasts only with --predictions_out FILE (or a BasePredictionWriter in "
            "--trainer.callbacks): without one they would be computed and lost"
        )


def check_outputs_spare_the_checkpoint(config, ckpt_path: str) -> None:
    """Refuse an output option that names the checkpoint file the command reads (``ckpt_path``, resolved): the
    metrics or the submission written there after the run would replace the trained weights.

    Raises
    ------
    SettingsError
        Naming the option and the checkpoint.
    """
    import os

    from datamodules.errors import SettingsError

    for option in OUTPUT_OPTIONS:
        value = config.get(option)
        if value and Path(value).is_file() and Path(ckpt_path).is_file() and os.path.samefile(value, ckpt_path):
            raise SettingsError(
                f"--{option} {value} is the checkpoint the command reads (--ckpt_path {ckpt_path}): writing there "
                f"would replace it"
            )


#: The Trainer setting that limits the batches each subcommand with an output option runs.
BATCH_LIMITS = {"validate": "limit_val_batches", "test": "limit_test_batches", "predict": "limit_predict_batches"}


def check_outputs_have_batches(subcommand: str, config, trainer) -> None:
    """Refuse an output option of a run that the Trainer's batch limit (``--trainer.limit_test_batches 0``) keeps
    from running any batch: ``vrd test`` would replace the metrics file by ``{}`` and ``vrd predict`` write no
    submission, each with exit status 0.

    Raises
    ------
    SettingsError
        Naming the output option, its value and the limit.
    """
    from datamodules.errors import SettingsError

    limit = BATCH_LIMITS.get(subcommand)
    for option, writers in OUTPUT_OPTIONS.items():
        value = config.get(option)
        if limit is None or subcommand not in writers or not value or getattr(trainer, limit) != 0:
            continue
        raise SettingsError(
            f"--{option} {value}: --trainer.{limit} is {float(getattr(trainer, limit)):g}, so vrd {subcommand} runs no "
            f"batch and has nothing to write: give it a positive number of batches (or a fraction), or leave it out"
        )


def output_path_problem(path: Path) -> str | None:
    """Why a file cannot be written at ``path``, as the end of a sentence naming it (``"is a directory"``), or None;
    the missing parent folders are made when it is written."""
    import os

    if path.is_dir():
        return "is a directory"
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        return f"is under {parent}, which is a file"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"is in {parent}, a folder this user cannot write in"
    return None


def write_metrics(path: Path, results: dict[str, float | int]) -> None:
    """Write ``vrd test``'s ``results`` to ``path`` as JSON (atomically), a metric that is not a finite number as
    ``null`` (:func:`~vrd_lightning.metrics.metrics_for_json`), and print where, naming those metrics and why.

    First the temp files that killed writers left in ``path``'s folder go
    (:func:`datamodules.scene.remove_stale_temp_files`), as before a checkpoint save."""
    from datamodules.cache import write_json_atomic
    from datamodules.scene import remove_stale_temp_files
    from vrd_lightning.metrics import describe_nonfinite, metrics_for_json

    remove_stale_temp_files(path.parent)
    write_json_atomic(path, metrics_for_json(results), indent=2)
    nonfinite = describe_nonfinite(results)
    print(f"metrics written to {path}" + (f" (null there: {nonfinite})" if nonfinite else ""))


#: ``vrd generate NAME`` of the recording formats: (help, what the output folder gets).
RECORDING_GENERATORS = {
    "ind": ("inD recordings (tracks CSVs + Lanelet2 maps)", "data/ and maps/lanelets/"),
    "round": ("rounD recordings on a roundabout (tracks CSVs + Lanelet2 maps)", "data/ and maps/lanelets/"),
    "exid": ("exiD recordings on a highway with an exit and an entry (tracks CSVs with lane columns + Lanelet2 "
             "maps)", "data/ and maps/lanelet2/"),
    "highd": ("highD recordings on a straight highway (tracks CSVs, lane markings in recordingMeta)", "data/"),
    "interaction": ("INTERACTION recordings and challenge cases on a roundabout, a junction and a merge (10 Hz)",
                    "recorded_trackfiles/, train/, val/ and maps/"),
}  # fmt: skip


def recording_generator(name: str):
    """The ``generate_*_dataset(out_dir, num_recordings, seed, **options)`` function of a recording format."""
    if name == "highd":
        from datamodules.generate.highd_format import generate_highd_dataset

        return generate_highd_dataset
    if name == "interaction":
        from datamodules.generate.interaction_format import generate_interaction_dataset

        return generate_interaction_dataset
    import functools

    from datamodules.generate.ind_format import IND_GENERATOR, generate_levelx_dataset

    if name == "round":
        from datamodules.generate.round_format import ROUND_GENERATOR as generator
    elif name == "exid":
        from datamodules.generate.exid_format import EXID_GENERATOR as generator
    else:
        generator = IND_GENERATOR
    return functools.partial(generate_levelx_dataset, generator)


class OneLineErrorParser(argparse.ArgumentParser):
    """An ``argparse.ArgumentParser`` whose usage errors are one line, ``PROG: error: MESSAGE`` and exit status 2,
    as the Lightning subcommands' are (:func:`parse_error_line`): argparse put its usage above the line, two or
    three lines that said nothing of what was wrong. ``--help`` prints the usage as before."""

    def error(self, message: str):
        unknown = message.startswith(("unrecognized arguments", "the following arguments are required"))
        hint = f" (`{self.prog} --help` lists the options)" if unknown else ""
        self.exit(2, f"{self.prog}: error: {message}{hint}\n")


def positive(kind):
    """An argparse type: ``kind`` (int or float) above zero, else a usage error naming the value."""

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {kind.__name__}, got {text!r}") from None
        if not value > 0:
            raise argparse.ArgumentTypeError(f"must be positive, got {text!r}")
        return value

    return parse


def expanded_path(text: str) -> str:
    """An argparse type: a local path with a leading ``~`` expanded (``--data_root=~/data`` reaches the program
    unexpanded: a shell expands no ``~`` after ``=``); a URL as given."""
    from vrd_lightning.checkpoint_config import is_url

    return text if is_url(text) else str(Path(text).expanduser())


def output_folder(text: str) -> str:
    """An argparse type: a folder to write into (made if missing, a leading ``~`` expanded: :func:`expanded_path`),
    else a usage error naming the path and why not (a file there, or a file where a parent folder would be), instead
    of a traceback once generation starts."""
    text = expanded_path(text)
    path = Path(text)
    if path.is_dir():
        return text
    problem = "is a file, not a folder" if path.exists() else output_path_problem(path)
    if problem:
        raise argparse.ArgumentTypeError(f"{text} {problem}")
    return text


def run_generate(args: list[str]) -> None:
    parser = OneLineErrorParser(prog="vrd generate", description=TOOL_SUBCOMMANDS["generate"])
    sub = parser.add_subparsers(dest="format", required=True)
    av2 = sub.add_parser("av2", help="Argoverse 2 motion-forecasting scenarios (parquet + map JSON)")
    av2.add_argument("--out", required=True, type=output_folder, help="output folder; train/val/test are written inside")
    av2.add_argument("--num-scenarios", type=positive(int), default=2000)
    av2.add_argument("--seed", type=int, default=0)
    av2.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    for name, (text, folders) in RECORDING_GENERATORS.items():
        recordings = sub.add_parser(name, help=text)
        recordings.add_argument(
            "--out", required=True, type=output_folder, help=f"output folder; {folders} are written inside"
        )
        recordings.add_argument("--num-recordings", type=positive(int), default=4)
        recordings.add_argument("--seed", type=int, default=0)
        recordings.add_argument("--duration-s", type=positive(float), default=None, help="length of each recording")
        recordings.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    opts = parser.parse_args(args)
    if opts.format == "av2":
        from datamodules.generate.av2_format import generate_av2_dataset

        summary = generate_av2_dataset(opts.out, opts.num_scenarios, opts.seed, num_workers=opts.workers)
    else:
        extra = {} if opts.duration_s is None else {"duration_s": opts.duration_s}
        generate = recording_generator(opts.format)
        summary = generate(opts.out, opts.num_recordings, opts.seed, num_workers=opts.workers, **extra)
    print(json.dumps(summary, indent=2, default=str))


def exit_on_bad_input(command: str, run, args: list[str]) -> None:
    """``run(args)``; a :class:`CheckpointError`, :class:`DataError` or :class:`SettingsError` (bad input, whose
    message names the file or setting and the problem) becomes one line on stderr and exit status 2 instead of a
    traceback."""
    from datamodules.errors import DataError, SettingsError
    from vrd_lightning.checkpoint_config import CheckpointError

    try:
        run(args)
    except (CheckpointError, DataError, SettingsError) as error:
        print(f"vrd {command}: error: {error}", file=sys.stderr)
        raise SystemExit(2) from None


def settings_error_of(error: ValueError):
    """The :class:`SettingsError` for a ``ValueError`` that jsonargparse raised while building the model or the
    DataModule, or None when the error did not come from their ``__init__``.

    jsonargparse wraps what a class's ``__init__`` raises (``horizon_s is at most 6 s for AV2``) in a screenful
    listing every type the option allows; the original is its cause. The section (``model`` or ``data``) is read
    from the traceback: the outermost ``__init__`` of a LightningModule or LightningDataModule.
    """
    import lightning.pytorch as pl

    from datamodules.errors import SettingsError

    cause = error.__cause__
    while cause is not None and not isinstance(cause, ValueError):
        cause = cause.__cause__
    if cause is None:
        return None
    if isinstance(cause, SettingsError):
        return cause
    frame = cause.__traceback__
    while frame is not None:
        owner = frame.tb_frame.f_locals.get("self") if frame.tb_frame.f_code.co_name == "__init__" else None
        for section, base in (("model", pl.LightningModule), ("data", pl.LightningDataModule)):
            if isinstance(owner, base):
                return SettingsError(f"--{section} {type(owner).__name__}: {cause}")
        frame = frame.tb_next
    return None


#: A jsonargparse error's line that gives the value of a nested flag: ``Given value: NestedArg(key='a.b', ...)``.
_NESTED_KEY = re.compile(r"Given value: NestedArg\(key='([^']*)'")


def parse_error_line(subcommand: str, message: str, args: list[str]) -> str:
    """One line for what jsonargparse refused on ``vrd SUBCOMMAND``'s command line (``message``, its error):
    the flag as the command line spelled it (``--data.datasets.ind.bogus``), and the innermost reason, a setting
    the class does not have named with the class, instead of a screen listing every type the option allows.

    ``args`` is the command line, to find the flag's spelling (``--data.init_args.x`` or ``--data.x``).
    """
    lines = [line for line in message.splitlines() if line.strip()]
    hint = f" (`vrd {subcommand} --help` lists the options)"
    first = lines[0] if lines else message
    if first.startswith("Problems parsing config"):  # a --config file (or value) that is not YAML
        return unparsable_config(args) or "--config: " + " ".join(line.strip() for line in lines)
    if len(lines) <= 1:
        top = re.fullmatch(r'Parser key "([^"]+)": (.*)', first)
        if top:  # a --config file that does not exist, a value of the wrong type ...
            return f"--{top.group(1)}: {top.group(2)}"
        unknown = first.startswith("unrecognized arguments") or "does not accept option" in first
        return first + (hint if unknown else "")
    top = re.fullmatch(r'Parser key "([^"]+)":', first)
    key = top.group(1) if top else ""
    nested = [m.group(1) for m in map(_NESTED_KEY.search, lines) if m]
    flag = flag_as_given(f"{key}.{nested[-1]}" if nested else key, args)
    reason, class_path = innermost_reason(lines)
    accepted = re.fullmatch(r"Option '([^']+)' is not accepted", reason)
    if accepted and class_path:
        name = class_path.rpartition(".")[2]
        return (f"{flag}: {name} has no setting {accepted.group(1)!r} (`vrd {subcommand} --{key}.help {name}` lists "
                f"its settings)")
    dotted = re.fullmatch(r"Expected a dot import path string: (.*)", reason)
    if dotted:
        return f"{flag}: no class {dotted.group(1)!r}: give a class name or its import path (module.Class)"
    given = [m.group(1) for m in (re.match(r"\s*Given value: (.*)", line) for line in lines) if m]
    if given and "Got value" not in reason and not given[-1].startswith("NestedArg("):
        reason = f"{reason}, got {given[-1]}"
    return f"{flag}: {reason}" if flag != "--" else first


def unparsable_config(args: list[str]) -> str | None:
    """Why the first ``--config FILE`` of ``args`` that is not YAML is not (naming it, and the line and column), or
    None where each parses (:func:`vrd_lightning.demo.read_settings_file`, which reads the demo's config)."""
    from datamodules.errors import SettingsError
    from vrd_lightning.demo import read_settings_file

    for option, value in zip(args, args[1:]):
        if option in ("--config", "-c") and Path(value).is_file():
            try:
                read_settings_file(value, f"{option} {value}")
            except SettingsError as error:
                if "is not valid YAML" in str(error):
                    return str(error)
    return None


def innermost_reason(lines: list[str]) -> tuple[str, str | None]:
    """The deepest line of the first alternative of a jsonargparse error (``Option 'x' is not accepted``), and the
    class path of the innermost ``Problem with given class_path`` above it (None where there is none)."""
    skipped = ("Does not validate", "Subtypes:", "Errors:", "Given value", "Parser key", "Problem with given")
    reason, depth, class_path = lines[0].strip(), -1, None
    for line in lines[1:]:
        text = line.strip().removeprefix("- ")
        indent = len(line) - len(line.lstrip())
        problem = re.match(r"Problem with given class_path '([^']+)'", text)
        if problem and indent > depth:
            class_path = problem.group(1)
        if text.startswith(skipped) or "<class 'NoneType'>" in text:
            continue
        if indent > depth:
            reason, depth = text, indent
    return reason, class_path


def flag_as_given(key: str, args: list[str]) -> str:
    """``--KEY`` as the command line spells it: ``--data.init_args.x`` for the key ``data.x`` where it was given
    so; ``--KEY`` where no flag names it (a key of a --config file)."""
    for token in args:
        if not token.startswith("--"):
            continue
        name = token[2:].split("=", 1)[0]
        if name.replace(".init_args.", ".") == key:
            return f"--{name}"
    return f"--{key}"


def main(argv: list[str] | None = None) -> None:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print_overview()
        return
    command, rest = args[0], args[1:]
    if command in TRAINER_SUBCOMMANDS:
        exit_on_bad_input(command, run_lightning_cli, args)
    elif command == "generate":
        exit_on_bad_input(command, run_generate, rest)  # a folder generated with other settings, say
    elif command == "demo":
        from vrd_lightning.demo import main as demo_main

        # The demo runs `vrd fit --ckpt_path last` and `vrd test`: their bad input (a corrupt last.ckpt) is as clear.
        exit_on_bad_input(command, demo_main, rest)
    elif command == "plot":
        from vrd_lightning.plotting import main as plot_main

        exit_on_bad_input(command, plot_main, rest)  # a --data_root without scenarios, say
    elif command == "export":
        from vrd_lightning.export import main as export_main

        export_main(rest)
    elif command == "serve":
        from serve.__main__ import main as serve_main

        serve_main(rest)
    else:
        print(f"vrd: unknown subcommand {command!r}\n", file=sys.stderr)
        print_overview()
        raise SystemExit(2)


if __name__ == "__main__":
    main()
