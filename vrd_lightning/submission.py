"""Writes ``vrd predict`` output: an Argoverse 2 multi-world submission parquet through av2's own class, or, for
any model (another dataset, another horizon), a self-describing table of the forecasts (parquet or JSON lines)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
from lightning.pytorch.callbacks import BasePredictionWriter

AV2_PREDICTION_STEPS = 60

#: ``--predictions_format``: ``av2`` is the Argoverse 2 challenge's submission parquet; ``parquet`` and ``jsonl`` hold
#: the forecast table (:data:`FORECAST_COLUMNS`) of any model.
PREDICTION_FORMATS = ("av2", "parquet", "jsonl")
#: The suffix of ``--predictions_out`` that chooses the forecast table's container when no format is given.
TABLE_SUFFIXES = {".parquet": "parquet", ".jsonl": "jsonl"}
#: The forecast table: one row per scene, track, world (0 the most probable) and future step (1 is 0.1 s after the
#: present), positions in the dataset's frame, in metres.
FORECAST_COLUMNS = ("scenario_id", "track_id", "scored", "world", "probability", "step", "time_s", "x", "y")
#: The forecasts' step, in seconds (every dataset's scenes are at 10 Hz; :class:`datamodules.batch.SceneBatch`).
STEP_S = 0.1
#: The key of the table's description: the parquet schema's metadata, and the one field of a JSON lines file's
#: first line.
DESCRIPTION_KEY = "vrd_forecasts"


def predictions_format(path: str | Path, asked: str | None, datamodule) -> str:
    """The format ``vrd predict --predictions_out path`` writes: ``asked`` (``--predictions_format``) if given, else
    the Argoverse 2 submission for AV2 6 s forecasts (to any file but a ``.jsonl``), else the forecast table in the
    container the suffix names (:data:`TABLE_SUFFIXES`).

    Raises
    ------
    SettingsError
        Where ``av2`` is asked for data that cannot make a submission (:func:`check_av2_submission`), or neither a
        format nor the suffix names one.
    """
    from datamodules.errors import SettingsError

    if asked == "av2":
        check_av2_submission(datamodule)
        return asked
    if asked is not None:
        return asked
    suffix = Path(path).suffix.lower()
    if TABLE_SUFFIXES.get(suffix, "parquet") == "parquet" and av2_submission_problem(datamodule) is None:
        return "av2"  # as every earlier version wrote AV2 6 s forecasts, whatever the suffix (but .jsonl)
    if suffix in TABLE_SUFFIXES:
        return TABLE_SUFFIXES[suffix]
    raise SettingsError(
        f"--predictions_out {path}: its suffix {suffix or '(none)'} names no format: end it with "
        f"{' or '.join(TABLE_SUFFIXES)}, or give --predictions_format ({', '.join(PREDICTION_FORMATS)})"
    )


def forecast_description(model, datamodule, num_worlds: int, ckpt_path: str | None) -> dict:
    """What a forecast table's file says of itself: its columns, frame and units, the forecasts' step, horizon and
    worlds, and the model (its class, the horizon and step it was built with: the checkpoint's) and data that made
    them."""

    def class_path(instance) -> str:
        return f"{type(instance).__module__}.{type(instance).__qualname__}"

    return {
        "columns": list(FORECAST_COLUMNS),
        "frame": "dataset",
        "units": {"x": "m", "y": "m", "time_s": "s after the present"},
        "step_s": STEP_S,
        "horizon_s": getattr(datamodule, "horizon_s", None),
        "num_worlds": num_worlds,
        "model": class_path(model),
        "model_horizon_s": model.horizon_s,
        "model_dt_s": getattr(model, "hparams", {}).get("model_dt_s"),
        "data": class_path(datamodule),
        "ckpt_path": None if ckpt_path is None else str(ckpt_path),
    }


def av2_submission_problem(datamodule) -> str | None:
    """Why ``datamodule``'s forecasts cannot make an Argoverse 2 submission (as a sentence naming the setting), or
    None: the scenes must be AV2's (no mixture, no other dataset) and the horizon 6 s."""
    from datamodules.av2_datamodule import Av2DataModule
    from vrd_lightning.forecasting import horizon_flag

    if not isinstance(datamodule, Av2DataModule):
        return (f"--data is {type(datamodule).__name__}, but an Argoverse 2 submission (--predictions_format av2) "
                f"holds Argoverse 2 scenes only: write the forecast table (--predictions_format parquet or jsonl)")
    horizon_s = getattr(datamodule, "horizon_s", None)
    if horizon_s is not None and round(horizon_s * 10) != AV2_PREDICTION_STEPS:
        flag = horizon_flag(datamodule)
        return (f"{flag} is {horizon_s:g}, but an Argoverse 2 submission (--predictions_format av2) needs 6 s "
                f"forecasts ({AV2_PREDICTION_STEPS} steps): set {flag} 6.0, or write the forecast table "
                f"(--predictions_format parquet or jsonl)")
    return None


def check_av2_submission(datamodule) -> None:
    """Refuse ``--predictions_format av2`` for forecasts no Argoverse 2 submission can hold before ``predict`` runs
    (instead of after it has forecast the whole split).

    Raises
    ------
    SettingsError
        Naming ``--data`` or its horizon flag and the value (:func:`av2_submission_problem`).
    """
    from datamodules.errors import SettingsError

    problem = av2_submission_problem(datamodule)
    if problem is not None:
        raise SettingsError(problem)


def build_submission(predictions: list[dict]):
    """Turn ``predict_step`` outputs into an ``av2`` ``ChallengeSubmission`` of the scored tracks.

    Raises
    ------
    ValueError
        If the forecasts are not 6 s long (60 steps), which the Argoverse 2 challenge requires, or if a scored
        track's forecast or a scene's probabilities are NaN or infinite (a diverged model): av2's class accepts NaN
        trajectories, and a submission of them would be scored as if they were forecasts.
    """
    from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

    scenarios = {}
    for output in predictions:
        trajectories = output["trajectories"].numpy()  # (B, K, A, H, 2)
        if trajectories.shape[3] != AV2_PREDICTION_STEPS:
            raise ValueError(
                f"an Argoverse 2 submission needs 6 s forecasts ({AV2_PREDICTION_STEPS} steps), got "
                f"{trajectories.shape[3]}; set --data.horizon_s 6.0"
            )
        probabilities = output["probabilities"].numpy()
        for b, scenario_id in enumerate(output["scenario_id"]):
            scored = output["scored_mask"][b].numpy()
            check_finite(scenario_id, output["track_ids"][b], trajectories[b], probabilities[b], scored)
            order, world_probabilities = distinct_descending(probabilities[b])
            tracks = {
                track_id: trajectories[b, order, a].astype(np.float64)
                for a, track_id in enumerate(output["track_ids"][b])
                if scored[a]
            }
            scenarios[scenario_id] = (world_probabilities, tracks)
    return ChallengeSubmission(scenarios)


def check_finite(scenario_id: str, track_ids: list[str], trajectories: np.ndarray, probabilities: np.ndarray,
                 scored: np.ndarray) -> None:  # fmt: skip
    """Raise ``ValueError`` naming the scenario and the first scored track whose forecast (K, A, H, 2) is not finite,
    or the scenario whose world probabilities are not."""
    if not np.isfinite(probabilities).all():
        raise ValueError(f"scenario {scenario_id}: the world probabilities {probabilities.tolist()} are not all "
                         f"finite (a diverged model?); no submission written")  # fmt: skip
    bad = [a for a in np.flatnonzero(scored) if not np.isfinite(trajectories[:, a]).all()]
    if bad:
        raise ValueError(f"scenario {scenario_id}: the forecasts of {len(bad)} scored track(s), first {track_ids[bad[0]]}, "
                         f"hold NaN or infinite positions (a diverged model?); no submission written")  # fmt: skip


#: The step by which :func:`distinct_descending` separates tied probabilities (far below any that matters).
TIE_BREAK = 1e-9


def distinct_descending(probabilities: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The worlds' order (most probable first, ties in their given order) and their probabilities in that order,
    normalized to sum 1 and strictly decreasing.

    av2's ``ChallengeSubmission.from_parquet`` (what the challenge's evaluation reads) sorts the rows by probability
    with an unstable sort and stacks each track's worlds in that order, so worlds of equal probability (softmax
    scores that underflow to 0, a model in reduced precision) come back paired differently for each track: world k
    of one track with world j of another, which breaks the joint worlds. Adding ``TIE_BREAK`` times the number of
    worlds after each one makes every probability distinct without reordering them.
    """
    probabilities = np.asarray(probabilities, dtype=np.float64)
    order = np.argsort(-probabilities, kind="stable")
    ranked = probabilities[order] + TIE_BREAK * np.arange(len(order) - 1, -1, -1)
    return order, ranked / ranked.sum()


def build_forecast_table(predictions: list[dict]) -> dict[str, np.ndarray]:
    """Turn ``predict_step`` outputs into the forecast table: :data:`FORECAST_COLUMNS` as arrays, one row per scene,
    track (every real agent, ``scored`` marking those the metrics score), world (most probable first) and step.

    Raises
    ------
    ValueError
        If a scored track's forecast or a scene's probabilities are NaN or infinite (:func:`check_finite`).
    """
    parts = []
    for output in predictions:
        trajectories = output["trajectories"].numpy()  # (B, K, A, H, 2)
        probabilities = output["probabilities"].numpy()
        for b, scenario_id in enumerate(output["scenario_id"]):
            track_ids = list(output["track_ids"][b])
            scored = output["scored_mask"][b].numpy()[: len(track_ids)]
            check_finite(scenario_id, track_ids, trajectories[b], probabilities[b], scored)
            order = distinct_descending(probabilities[b])[0]
            parts.append(scene_rows(scenario_id, track_ids, scored, trajectories[b, order, : len(track_ids)],
                                    probabilities[b, order]))  # fmt: skip
    return concatenate_tables(parts)


def scene_rows(scenario_id: str, track_ids: list[str], scored: np.ndarray, trajectories: np.ndarray,
               probabilities: np.ndarray) -> dict[str, np.ndarray]:  # fmt: skip
    """One scene's rows of the forecast table, by track, then world, then step; ``trajectories`` (K, A, H, 2) and
    ``probabilities`` (K,) with the worlds in the order they are written."""
    num_worlds, num_tracks, num_steps, _ = trajectories.shape
    per_track = num_worlds * num_steps
    xy = trajectories.transpose(1, 0, 2, 3).astype(np.float64)  # (A, K, H, 2)
    steps = np.tile(np.arange(1, num_steps + 1, dtype=np.int32), num_tracks * num_worlds)
    return {
        "scenario_id": np.full(num_tracks * per_track, scenario_id, dtype=object),
        "track_id": np.repeat(np.asarray(track_ids, dtype=object), per_track),
        "scored": np.repeat(scored.astype(bool), per_track),
        "world": np.tile(np.repeat(np.arange(num_worlds, dtype=np.int32), num_steps), num_tracks),
        "probability": np.tile(np.repeat(np.asarray(probabilities, dtype=np.float64), num_steps), num_tracks),
        "step": steps,
        "time_s": np.round(steps * STEP_S, 6),
        "x": xy[..., 0].reshape(-1),
        "y": xy[..., 1].reshape(-1),
    }


def concatenate_tables(tables: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The rows of ``tables`` (forecast tables, or parts of one) one after the other; an empty table of none."""
    if not tables:
        empty = {"scenario_id": object, "track_id": object, "scored": bool, "world": np.int32,
                 "probability": np.float64, "step": np.int32, "time_s": np.float64, "x": np.float64, "y": np.float64}
        return {name: np.zeros(0, dtype=empty[name]) for name in FORECAST_COLUMNS}
    return {name: np.concatenate([table[name] for table in tables]) for name in FORECAST_COLUMNS}


def write_forecast_parquet(table: dict[str, np.ndarray], description: dict, handle) -> None:
    """The forecast table as parquet, ``description`` (JSON) in the schema's metadata under :data:`DESCRIPTION_KEY`."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrow = pa.table({name: table[name] for name in FORECAST_COLUMNS})
    pq.write_table(arrow.replace_schema_metadata({DESCRIPTION_KEY: json.dumps(description)}), handle)


def write_forecast_jsonl(table: dict[str, np.ndarray], description: dict, handle) -> None:
    """The forecast table as JSON lines: first ``{DESCRIPTION_KEY: description}``, then one object a row (a position
    that is not finite, of a track no metric scores, as ``null``: strict JSON has no NaN)."""
    handle.write((json.dumps({DESCRIPTION_KEY: description}) + "\n").encode())
    columns = [table[name].tolist() for name in FORECAST_COLUMNS]
    for row in zip(*columns):
        record = dict(zip(FORECAST_COLUMNS, row))
        for axis in ("x", "y"):
            if not np.isfinite(record[axis]):
                record[axis] = None
        handle.write((json.dumps(record) + "\n").encode())


def read_forecast_table(path: str | Path) -> tuple[dict, dict[str, np.ndarray]]:
    """``(description, table)`` of a forecast table ``vrd predict`` wrote, parquet or JSON lines (by its first byte:
    parquet files start with ``PAR1``)."""
    path = Path(path)
    with path.open("rb") as handle:
        is_parquet = handle.read(4) == b"PAR1"
    if is_parquet:
        import pyarrow.parquet as pq

        arrow = pq.read_table(path)
        description = json.loads(arrow.schema.metadata[DESCRIPTION_KEY.encode()])
        return description, {name: arrow.column(name).to_numpy(zero_copy_only=False) for name in FORECAST_COLUMNS}
    with path.open() as lines:
        description = json.loads(next(lines))[DESCRIPTION_KEY]
        rows = [json.loads(line) for line in lines]
    return description, {name: np.array([np.nan if row[name] is None else row[name] for row in rows])
                         for name in FORECAST_COLUMNS}  # fmt: skip


class SubmissionWriter(BasePredictionWriter):
    """At the end of ``predict``, writes every scene's worlds to ``output_path`` in ``file_format``
    (:data:`PREDICTION_FORMATS`; a forecast table's file holds ``description``): one file, also under DDP, where
    rank 0 writes the parts every process sends it (:func:`gather_to_rank_zero`) once all of them are built.

    No process writes a file of its own: a part written by each rank was left behind wherever some rank failed, and
    read as (part of) the submission beside an earlier run's parts.
    """

    def __init__(self, output_path: str | Path, file_format: str = "av2", description: dict | None = None):
        super().__init__(write_interval="epoch")
        self.output_path = Path(output_path)
        self.file_format = file_format
        self.description = dict(description or {})

    def build(self, predictions: list[dict]):
        """This process's part: an av2 ``ChallengeSubmission``, or the rows of the forecast table."""
        return build_submission(predictions) if self.file_format == "av2" else build_forecast_table(predictions)

    def payload(self, part):
        """What a process sends rank 0 of its ``part`` (picklable): a submission's scenes, or the table's rows."""
        return part.predictions if self.file_format == "av2" else part

    def merge(self, payloads: list):
        """The whole file's content from every process's :meth:`payload` (each scene is on one rank only: the
        evaluation sampler does not pad)."""
        if self.file_format != "av2":
            return concatenate_tables(payloads)
        from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

        merged = {}
        for payload in payloads:
            merged.update(payload)
        return ChallengeSubmission(merged)

    def writer(self, content):
        """``write(handle)`` of ``content`` in the file's format (for :func:`datamodules.scene.write_atomic`)."""
        if self.file_format == "av2":
            return content.to_parquet
        write = write_forecast_parquet if self.file_format == "parquet" else write_forecast_jsonl
        return lambda handle: write(content, self.description, handle)

    def write_on_epoch_end(self, trainer, pl_module, predictions, batch_indices) -> None:
        from datamodules.errors import SettingsError
        from datamodules.scene import remove_stale_temp_files, write_atomic

        path = self.output_path
        if predictions and isinstance(predictions[0], list):
            # One list per dataloader where there are several (a mixture's datasets): every scene goes in.
            predictions = [output for part in predictions for output in part]
        try:
            content, error = self.build(predictions), None
        except ValueError as problem:  # forecasts no file may hold: one line naming the option, not a traceback
            content, error = None, SettingsError(f"--predictions_out {path}: {problem}")
        except Exception as problem:
            if trainer.world_size == 1:
                raise
            # Raised once this rank has joined the decision: raised now, it would leave the others waiting on it.
            content, error = None, problem
        if trainer.world_size > 1:
            payloads = gathered_payloads(trainer, None if error else self.payload(content), error, path)
            if payloads is None:
                return  # not rank 0: its part is written there
            content = self.merge(payloads)
        elif error is not None:
            raise error
        # Atomic: a predict killed mid-write never leaves a truncated file where the forecasts go; the temp files
        # such kills left here go first.
        remove_stale_temp_files(path.parent)
        write_atomic(path, self.writer(content))
        what = "submission" if self.file_format == "av2" else f"forecast table ({self.file_format})"
        print(f"{what} written to {path}")
        # Only now that the new file is whole: a failed predict keeps the earlier one complete.
        for stale in earlier_run_files(path):
            stale.unlink(missing_ok=True)
            print(f"removed {stale}: an earlier predict's output, not part of this submission")


def gathered_payloads(trainer, payload, error, path: Path) -> list | None:
    """Under DDP: every process's ``payload`` (or the ``error`` that kept its part from being built) decided on
    together; the payloads by rank on rank 0, None on the others.

    Raises
    ------
    SettingsError
        On the process whose part could not be built, its ``error``; on every other one, that another could not,
        naming ``--predictions_out`` (nothing is written, the file there is kept).
    """
    from datamodules.errors import SettingsError

    # Every process takes part in both collectives whatever happened to it: one skipping them would hang the others.
    all_built = trainer.strategy.reduce_boolean_decision(error is None, all=True)
    if error is not None:
        raise error
    if not all_built:
        raise SettingsError(
            f"--predictions_out {path}: another process of this predict could not build its part of the submission "
            f"(its error says why); no submission written"
        )
    return gather_to_rank_zero(trainer, payload)


def gather_to_rank_zero(trainer, payload) -> list | None:
    """Every process's ``payload`` (picklable), by rank, on rank 0; None on the others (``gather_object`` over the
    default process group, which the Trainer's DDP strategy set up)."""
    import torch.distributed as dist

    gathered = [None] * trainer.world_size if trainer.global_rank == 0 else None
    dist.gather_object(payload, gathered, dst=0)
    return gathered


def earlier_run_files(path: Path) -> list[Path]:
    """The files an earlier predict to ``--predictions_out path`` left that a reader would take for part of the
    submission: the per-process parts (``out.rank1.parquet`` for ``out.parquet``, of any rank) that DDP predicts wrote
    before the parts were gathered into ``path``. Files of any other name are never listed."""
    rank_name = re.compile(rf"{re.escape(path.stem)}\.rank(?:0|[1-9][0-9]*){re.escape(path.suffix)}")
    if not path.parent.is_dir():
        return []
    return sorted(entry for entry in path.parent.iterdir() if rank_name.fullmatch(entry.name) and entry.is_file())
