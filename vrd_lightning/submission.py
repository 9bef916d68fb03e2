"""Writes ``vrd predict`` output as an Argoverse 2 multi-world submission parquet through av2's own class."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from lightning.pytorch.callbacks import BasePredictionWriter

AV2_PREDICTION_STEPS = 60


def check_submission_horizon(datamodule) -> None:
    """Refuse ``--predictions_out`` with a horizon other than Argoverse 2's 6 s before ``predict`` runs (instead of
    after it has forecast the whole split).

    Raises
    ------
    SettingsError
        Naming ``--data.horizon_s`` and its value.
    """
    from datamodules.errors import SettingsError
    from vrd_lightning.forecasting import horizon_flag

    horizon_s = getattr(datamodule, "horizon_s", None)
    if horizon_s is not None and round(horizon_s * 10) != AV2_PREDICTION_STEPS:
        flag = horizon_flag(datamodule)
        raise SettingsError(
            f"{flag} is {horizon_s:g}, but an Argoverse 2 submission (--predictions_out) needs 6 s forecasts "
            f"({AV2_PREDICTION_STEPS} steps): set {flag} 6.0"
        )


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


class SubmissionWriter(BasePredictionWriter):
    """At the end of ``predict``, writes every scene's worlds to ``output_path``: one file, also under DDP, where
    rank 0 writes the parts every process sends it (:func:`gather_to_rank_zero`) once all of them are built.

    No process writes a file of its own: a part written by each rank was left behind wherever some rank failed, and
    read as (part of) the submission beside an earlier run's parts.
    """

    def __init__(self, output_path: str | Path):
        super().__init__(write_interval="epoch")
        self.output_path = Path(output_path)

    def write_on_epoch_end(self, trainer, pl_module, predictions, batch_indices) -> None:
        from datamodules.errors import SettingsError
        from datamodules.scene import remove_stale_temp_files, write_atomic

        path = self.output_path
        if predictions and isinstance(predictions[0], list):
            # One list per dataloader where there are several (a mixture's datasets): every scene goes in.
            predictions = [output for part in predictions for output in part]
        try:
            submission, error = build_submission(predictions), None
        except ValueError as problem:  # forecasts no submission may hold: one line naming the option, not a traceback
            submission, error = None, SettingsError(f"--predictions_out {path}: {problem}")
        except Exception as problem:
            if trainer.world_size == 1:
                raise
            # Raised once this rank has joined the decision: raised now, it would leave the others waiting on it.
            submission, error = None, problem
        if trainer.world_size > 1:
            submission = gathered_submission(trainer, submission, error, path)
            if submission is None:
                return  # not rank 0: its part is written there
        elif error is not None:
            raise error
        # Atomic: a predict killed mid-write never leaves a truncated parquet where the submission goes; the temp
        # files such kills left here go first.
        remove_stale_temp_files(path.parent)
        write_atomic(path, submission.to_parquet)
        print(f"submission written to {path}")
        # Only now that the new submission is whole: a failed predict keeps the earlier one complete.
        for stale in earlier_run_files(path):
            stale.unlink(missing_ok=True)
            print(f"removed {stale}: an earlier predict's output, not part of this submission")


def gathered_submission(trainer, submission, error, path: Path):
    """Under DDP: every process's ``submission`` (or the ``error`` that kept it from being built) decided on
    together; the whole submission on rank 0, None on the others.

    Raises
    ------
    SettingsError
        On the process whose part could not be built, its ``error``; on every other one, that another could not,
        naming ``--predictions_out`` (nothing is written, the file there is kept).
    """
    from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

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
    parts = gather_to_rank_zero(trainer, submission.predictions)
    if trainer.global_rank != 0:
        return None
    merged = {}
    for part in parts:  # each scene is on one rank only (the evaluation sampler does not pad)
        merged.update(part)
    return ChallengeSubmission(merged)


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
