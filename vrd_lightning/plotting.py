"""Pictures of dreamed rollouts against the ground truth, like the paper's Figure 3."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display is needed, on a server or in CI
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from datamodules.batch import SceneBatch  # noqa: E402
from datamodules.scene import write_atomic  # noqa: E402
from datamodules.vocabulary import PolylineType  # noqa: E402

MAP_STYLE = {
    int(PolylineType.LANE_CENTERLINE): dict(color="#b0b0b0", lw=0.8, ls="--", zorder=1),
    int(PolylineType.LANE_BOUNDARY): dict(color="#d8d8d8", lw=0.8, zorder=0),
    int(PolylineType.CROSSWALK): dict(color="#e0a050", lw=1.2, zorder=1),
}


def scene_errors(forecast: np.ndarray, truth: np.ndarray, scored: np.ndarray,
                 truth_mask: np.ndarray | None = None) -> tuple[float, float]:  # fmt: skip
    """Scene minADE1 and minFDE1 over its scored agents: forecast (A, H, 2), truth (A, H, 2), scored (A,); with
    ``truth_mask`` (A, H), only those with ground truth at every step, as the metrics score them (the others' truth
    is padding: a split without futures would be measured against zeros). NaN where no agent is left."""
    if truth_mask is not None:
        scored = scored & truth_mask.all(axis=-1)
    if not scored.any():
        return float("nan"), float("nan")
    errors = np.linalg.norm(forecast[scored] - truth[scored], axis=-1)
    return float(errors.mean()), float(errors[:, -1].mean())


def plot_scene(batch: SceneBatch, index: int, forecast: torch.Tensor, path: str | Path, title: str = "") -> Path:
    """Draw scene ``index`` of a batch: map, histories, ground truth, and the dream coloured by time.

    ``forecast`` is (B, A, H, 2) in the scene frame (world 0 of a :class:`vrd_lightning.forecasting.Forecast`).
    """
    history = batch.agent_history[index].numpy()
    history_mask = batch.agent_history_mask[index].numpy()
    future = batch.agent_future[index, :, : forecast.shape[2], :2].numpy()
    future_mask = batch.agent_future_mask[index, :, : forecast.shape[2]].numpy()
    active = (batch.agent_mask[index] & batch.agent_history_mask[index, :, -1]).numpy()
    scored = batch.scored_mask[index].numpy()
    ego = int(batch.ego_index[index])
    dream = forecast[index].detach().cpu().numpy()
    ade, fde = scene_errors(dream, future, scored, future_mask)

    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    points, point_mask = batch.map_points[index].numpy(), batch.map_point_mask[index].numpy()
    for p in np.flatnonzero(batch.map_mask[index].numpy()):
        line = points[p][point_mask[p]]
        ax.plot(line[:, 0], line[:, 1], **MAP_STYLE.get(int(batch.map_type[index, p]), MAP_STYLE[0]))
    times = np.arange(1, dream.shape[1] + 1) * 0.1
    for a in np.flatnonzero(active):
        is_ego = a == ego
        past = history[a][history_mask[a]]
        ax.plot(
            past[:, 0], past[:, 1], color="#d62728" if is_ego else "#1f77b4", lw=2.5 if is_ego else 1.2,
            zorder=7 if is_ego else 3,
        )
        truth = future[a][future_mask[a]]
        if len(truth):
            ax.plot(truth[:, 0], truth[:, 1], color="#2ca02c", lw=1.8, ls=(0, (3, 2)), zorder=6)
        dots = ax.scatter(
            dream[a, :, 0], dream[a, :, 1], c=times, cmap="plasma", s=12 if is_ego else 4,
            marker="s" if is_ego else "o", zorder=4, vmin=0, vmax=times[-1], alpha=0.85, linewidths=0,
        )
        if scored[a]:
            ax.plot(*history[a, -1, :2], marker="o", mfc="none", mec="black", ms=7, zorder=5)
    fig.colorbar(dots, ax=ax, fraction=0.04, label="dream time (s)")
    # Frame the ego and the scored agents: they are what the errors in the title are about.
    keep = active & (scored | (np.arange(len(active)) == ego))
    extent = np.concatenate([history[keep, -1, :2], dream[keep].reshape(-1, 2), future[keep & future_mask[:, -1], -1]])
    extent = extent[np.isfinite(extent).all(axis=1)]  # a diverged dream's NaN would make the axis limits NaN
    lo, hi = extent.min(0) - 15, extent.max(0) + 15
    centre, half = (lo + hi) / 2, max(hi - lo) / 2
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_aspect("equal")
    ax.plot([], [], color="#d62728", lw=2, label="ego history")
    ax.plot([], [], color="#1f77b4", label="agent history")
    ax.plot([], [], color="#2ca02c", ls="--", label="ground truth")
    ax.scatter([], [], c="#f0a030", s=8, label="dream (colour = time)")
    ax.plot([], [], marker="o", mfc="none", mec="black", ls="", label="scored agent")
    ax.legend(loc="upper left", fontsize=8)
    if not np.isfinite(dream[active]).all():
        errors = "the dream is not finite (a diverged model?)"
    elif np.isnan(ade):
        errors = "no scored agent has ground truth here: nothing to measure"
    else:
        errors = f"minADE1 {ade:.2f} m   minFDE1 {fde:.2f} m"
    ax.set_title(f"{title}{batch.scenario_id[index]}\n{errors}", fontsize=10)
    ax.set_xlabel("x (m, ego frame)")
    ax.set_ylabel("y (m, ego frame)")
    path = Path(path)
    try:
        # Atomic: a kill or a full disk mid-write leaves the previous picture, not a truncated one.
        write_atomic(path, lambda handle: fig.savefig(handle, format=path.suffix[1:] or "png", bbox_inches="tight"))
    finally:
        plt.close(fig)
    return path


@torch.no_grad()
def plot_rollouts(model, datamodule, split: str, num_scenes: int, out_dir: str | Path, title: str = "") -> list[Path]:
    """Forecast the first ``num_scenes`` scenes of ``split`` and write one PNG each."""
    model.eval()
    dataset = datamodule.dataset(split)
    scenes = [dataset[i] for i in range(min(num_scenes, len(dataset)))]
    batch = SceneBatch.collate(scenes)
    forecast = model.forecast(batch.to(model.device), num_worlds=1).trajectories[:, 0].cpu()
    return [
        plot_scene(batch, i, forecast, Path(out_dir) / f"{batch.scenario_id[i]}.png", title)
        for i in range(batch.batch_size)
    ]


#: The DataModules ``--dataset`` chooses for a checkpoint without DataModule settings.
DEFAULT_DATASETS = {"av2": "datamodules.av2_datamodule.Av2DataModule", "ind": "datamodules.ind_datamodule.InDDataModule"}


def main(argv: list[str]) -> None:
    from vrd_lightning.cli import OneLineErrorParser, expanded_path, output_folder, positive

    parser = OneLineErrorParser(prog="vrd plot", description="draw dreamed rollouts against the ground truth")
    parser.add_argument("--ckpt_path", type=expanded_path, required=True, help="a VRD checkpoint")
    parser.add_argument("--data_root", type=expanded_path, required=True, help="dataset folder (of --dataset's format)")
    parser.add_argument(
        "--dataset", default=None,
        help="which dataset of a mixture's checkpoint to plot (--data_root is its folder); for a checkpoint without "
             "DataModule settings, its format: av2 (default) or ind",
    )
    parser.add_argument("--split", default="val")
    parser.add_argument("--num_scenes", type=positive(int), default=4)
    parser.add_argument("--out_dir", type=output_folder, default="plots")
    opts = parser.parse_args(argv)
    from vrd_lightning.checkpoint_config import CheckpointError, load_vrd_module

    try:
        model = load_vrd_module(opts.ckpt_path)
    except CheckpointError as error:
        parser.error(str(error))
    datamodule = plot_datamodule(opts.ckpt_path, opts.dataset, opts.data_root, model.config.horizon_s)
    # Its errors (no scenarios for the split...) name this command's flags, not the LightningCLI's --data.* ones
    # (which a mixture's datasets do not even have: their settings are under --data.datasets).
    datamodule.data_root_flag, datamodule.split_flag = "--data_root", "--split"
    for path in plot_rollouts(model, datamodule, opts.split, opts.num_scenes, opts.out_dir):
        print(path)


def plot_datamodule(ckpt_path: str, dataset: str | None, data_root: str, horizon_s: float):
    """The DataModule ``vrd plot`` reads ``data_root`` with: the checkpoint's own (the one it was trained with, and
    its settings: map radius, boundaries...), for a mixture that of its dataset ``dataset``; for a checkpoint
    without DataModule settings, :data:`DEFAULT_DATASETS`'s ``dataset`` (default av2) with its defaults.

    Raises
    ------
    SettingsError
        Naming ``--dataset`` and the names it may take: missing for a mixture of several datasets, or not one of them;
        given for a checkpoint of one DataModule, which it would not choose.
    """
    from lightning.pytorch.cli import instantiate_module
    import lightning.pytorch as pl

    from datamodules.errors import SettingsError
    from vrd_lightning.checkpoint_config import (
        CHECKPOINT_DATAMODULE,
        load_checkpoint_sections,
        load_datamodule,
        mixture_datasets,
    )

    sections = load_checkpoint_sections(ckpt_path)
    if "data" not in sections:
        name = dataset or "av2"
        if name not in DEFAULT_DATASETS:
            raise SettingsError(f"--dataset is {name!r}, but {ckpt_path} holds no DataModule settings: give "
                                f"{' or '.join(DEFAULT_DATASETS)}")  # fmt: skip
        datamodule = instantiate_module(pl.LightningDataModule, {"_class_path": DEFAULT_DATASETS[name],
                                                                 "data_root": data_root, "horizon_s": horizon_s})
        datamodule.datamodule_origin = f"--dataset {name}'s DataModule"
        return datamodule
    names = mixture_datasets(sections)
    if not names:
        if dataset is not None:  # it would be ignored: the checkpoint's own DataModule reads --data_root
            raise SettingsError(
                f"--dataset is {dataset!r}, but {ckpt_path} was trained with one DataModule "
                f"({sections['data']['class_path']}), which reads --data_root: --dataset chooses a mixture's dataset, "
                f"or the format of a checkpoint without DataModule settings"
            )
        datamodule = load_datamodule(ckpt_path, data_root=data_root, horizon_s=horizon_s)
        datamodule.datamodule_origin = CHECKPOINT_DATAMODULE
        return datamodule
    if dataset is None and len(names) == 1:
        dataset = names[0]
    if dataset not in names:
        given = "not given" if dataset is None else f"{dataset!r}"
        raise SettingsError(
            f"--dataset is {given}, but {ckpt_path} was trained on a mixture of the datasets "
            f"{', '.join(map(repr, names))}: choose the one to plot with --dataset NAME, its folder with --data_root"
        )
    datamodule = load_datamodule(ckpt_path, dataset=dataset, data_root=data_root, horizon_s=horizon_s)
    datamodule.datamodule_origin = f"the DataModule of the checkpoint's dataset {dataset!r}"
    return datamodule
