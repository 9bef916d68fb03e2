"""The training order a loader draws in an epoch, as Lightning's fit loop sets it up (shared by the resume tests)."""

from __future__ import annotations


def epoch_draws(loader, epoch: int) -> list[int]:
    """The indices ``loader``'s sampler draws in ``epoch``, after what Lightning's fit loop does at the start of an
    epoch (``set_epoch`` on the sampler, through any wrapper)."""
    from lightning.fabric.utilities.data import _set_sampler_epoch

    _set_sampler_epoch(loader, epoch)
    return list(iter(loader.sampler))


def resumed_batches(loader, state: dict | None, epoch: int) -> list[list[str]]:
    """The scenario ids of each batch ``loader`` gives in ``epoch`` of a resumed fit, in Lightning's order: it loads
    the loader's saved ``state`` (None: none saved), makes the epoch's iterator, and only then sets the epoch."""
    from lightning.fabric.utilities.data import _set_sampler_epoch

    if state is not None:
        loader.load_state_dict(state)
    batches = iter(loader)
    _set_sampler_epoch(loader, epoch)
    return [list(batch.scenario_id) for batch in batches]


def batches_of(ids: list[str], batch_size: int) -> list[list[str]]:
    """``ids`` cut into batches of ``batch_size`` (the last one shorter), as a loader without ``drop_last`` gives."""
    return [ids[start : start + batch_size] for start in range(0, len(ids), batch_size)]
