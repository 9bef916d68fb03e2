"""The multi-world metrics against av2's own functions, and their reduction across DDP-style shards."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from av2.datasets.motion_forecasting.eval.metrics import compute_world_ade, compute_world_fde, compute_world_misses

from datamodules.batch import SceneBatch
from vrd_lightning.forecasting import ConstantVelocity
from vrd_lightning.metrics import MultiWorldMetrics


def av2_reference(forecasts: np.ndarray, truth: np.ndarray, scored: np.ndarray, steps: int) -> dict:
    """The metrics through av2's functions, scene by scene: (B, K, A, H, 2), (B, A, H, 2), (B, A)."""
    ades, fdes, misses, agents = [], [], 0, 0
    for b in range(forecasts.shape[0]):
        if not scored[b].any():
            continue
        pred = forecasts[b][:, scored[b], :steps].transpose(1, 0, 2, 3)  # (M, K, N, 2)
        gt = truth[b][scored[b], :steps]
        world_fde = compute_world_fde(pred, gt)
        best = int(np.argmin(world_fde))
        ades.append(compute_world_ade(pred, gt)[best])
        fdes.append(world_fde[best])
        misses += int(compute_world_misses(pred, gt)[:, best].sum())
        agents += int(scored[b].sum())
    return {"minADE": np.mean(ades), "minFDE": np.mean(fdes), "actorMR": misses / agents, "agents": agents}


def test_random_worlds_match_av2():
    rng = np.random.default_rng(0)
    truth = rng.normal(size=(5, 7, 60, 2)).cumsum(axis=2)
    forecasts = truth[:, None] + rng.normal(scale=2.0, size=(5, 6, 7, 60, 2))
    scored = rng.random((5, 7)) < 0.6
    scored[3] = False  # a scene with nothing scored counts nowhere
    for steps in (30, 60):
        metric = MultiWorldMetrics(steps)
        metric.update(torch.from_numpy(forecasts), torch.from_numpy(truth), torch.from_numpy(scored))
        ours = metric.compute()
        ref = av2_reference(forecasts, truth, scored, steps)
        assert float(ours["minADE"]) == pytest.approx(ref["minADE"], rel=1e-9)
        assert float(ours["minFDE"]) == pytest.approx(ref["minFDE"], rel=1e-9)
        assert float(ours["actorMR"]) == pytest.approx(ref["actorMR"], rel=1e-12)
        assert int(ours["num_scenarios"]) == 4 and int(ours["num_scored_agents"]) == ref["agents"]


def test_sharded_updates_reduce_like_one_pass():
    """DDP sums each state across ranks; summing shard states must equal one pass over all scenes."""
    rng = np.random.default_rng(1)
    truth = torch.from_numpy(rng.normal(size=(8, 4, 30, 2)))
    forecasts = truth[:, None] + torch.from_numpy(rng.normal(size=(8, 1, 4, 30, 2)))
    scored = torch.from_numpy(rng.random((8, 4)) < 0.7)
    whole = MultiWorldMetrics(30)
    whole.update(forecasts, truth, scored)
    shards = [MultiWorldMetrics(30) for _ in range(2)]
    shards[0].update(forecasts[:5], truth[:5], scored[:5])
    shards[1].update(forecasts[5:], truth[5:], scored[5:])
    merged = MultiWorldMetrics(30)
    for name in ("sum_ade", "sum_fde", "num_scenes", "num_misses", "num_agents"):
        setattr(merged, name, sum(getattr(s, name) for s in shards))
    merged._update_count = 1
    for key, value in whole.compute().items():
        assert float(merged.compute()[key]) == pytest.approx(float(value), rel=1e-12)


def test_bad_shapes_are_refused():
    metric = MultiWorldMetrics(30)
    with pytest.raises(ValueError, match="B, K, A, H, 2"):
        metric.update(torch.zeros(2, 3, 30, 2), torch.zeros(2, 3, 30, 2), torch.ones(2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="need 30 steps"):
        metric.update(torch.zeros(2, 1, 3, 20, 2), torch.zeros(2, 3, 20, 2), torch.ones(2, 3, dtype=torch.bool))


def constant_velocity_from_parquet(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """Constant velocity straight from the raw scenario, by av2's loader: each scored track (scored or focal,
    observed at step 49, with all 60 future steps) keeps its recorded velocity at step 49. (1, N, 60, 2) forecasts
    and ground truth in the city frame."""
    from av2.datasets.motion_forecasting.data_schema import TrackCategory
    from av2.datasets.motion_forecasting.scenario_serialization import load_argoverse_scenario_parquet

    scenario = load_argoverse_scenario_parquet(folder / f"scenario_{folder.name}.parquet")
    forecasts, truths = [], []
    for track in scenario.tracks:
        if track.category not in (TrackCategory.SCORED_TRACK, TrackCategory.FOCAL_TRACK):
            continue
        states = {s.timestep: s for s in track.object_states}
        if 49 not in states or not all(t in states for t in range(50, 110)):
            continue
        present = states[49]
        steps = np.arange(1, 61)[:, None] * 0.1
        forecasts.append(np.asarray(present.position) + np.asarray(present.velocity) * steps)
        truths.append(np.array([states[t].position for t in range(50, 110)]))
    return np.array(forecasts).reshape(1, -1, 60, 2), np.array(truths).reshape(-1, 60, 2)


def constant_velocity_against_av2(datamodule, split: str) -> None:
    """ConstantVelocity through the DataModule and our metric against av2's metric of the parquet's own numbers."""
    dataset = datamodule.dataset(split)
    scenes = [dataset[i] for i in range(len(dataset))]
    batch = SceneBatch.collate(scenes)
    metric = MultiWorldMetrics(60)
    metric.update(ConstantVelocity().forecast(batch).trajectories, batch.agent_future[..., :2], batch.scored_mask)
    ours = metric.compute()
    ades, fdes, misses, agents = [], [], 0.0, 0
    for scene in scenes:
        forecast, truth = constant_velocity_from_parquet(datamodule.data_root / split / scene.scenario_id)
        assert forecast.shape[1] == int(scene.scored_mask.sum())
        if not forecast.shape[1]:
            continue
        ref = av2_reference(forecast[None], truth[None], np.ones((1, truth.shape[0]), bool), 60)
        ades.append(ref["minADE"])
        fdes.append(ref["minFDE"])
        misses += ref["actorMR"] * ref["agents"]
        agents += ref["agents"]
    assert agents > 0 and int(ours["num_scored_agents"]) == agents
    assert float(ours["minFDE"]) == pytest.approx(np.mean(fdes), rel=1e-5)
    assert float(ours["minADE"]) == pytest.approx(np.mean(ades), rel=1e-5)
    assert float(ours["actorMR"]) == pytest.approx(misses / agents)


def test_constant_velocity_on_real_scene_matches_av2(real_av2_dir, tmp_path):
    from datamodules.av2_datamodule import Av2DataModule

    split = tmp_path / "data" / "val"
    split.mkdir(parents=True)
    for scenario in real_av2_dir.iterdir():
        (split / scenario.name).symlink_to(scenario)
    datamodule = Av2DataModule(str(tmp_path / "data"), cache_dir=str(tmp_path / "cache"), preprocess_workers=1)
    constant_velocity_against_av2(datamodule, "val")


def test_constant_velocity_on_generated_scenes_matches_av2(generated_av2_root, tmp_path):
    from datamodules.av2_datamodule import Av2DataModule

    datamodule = Av2DataModule(str(generated_av2_root), cache_dir=str(tmp_path / "cache"), preprocess_workers=1)
    constant_velocity_against_av2(datamodule, "val")


def test_no_scored_agent_is_nan_not_a_perfect_zero():
    metric = MultiWorldMetrics(30)
    metric.update(torch.ones(2, 1, 3, 30, 2), torch.zeros(2, 3, 30, 2), torch.zeros(2, 3, dtype=torch.bool))
    values = metric.compute()
    assert all(np.isnan(float(values[name])) for name in ("minADE", "minFDE", "actorMR"))
    assert int(values["num_scenarios"]) == 0 and int(values["num_scored_agents"]) == 0


def test_agents_without_truth_at_a_scored_step_are_not_scored():
    """Scene 1's agents all lose their track at the last step (truth zeros there): scored against those zeros they
    would add their distance to the origin. Only the agents with truth at every step count, as av2 scores them."""
    rng = np.random.default_rng(2)
    truth = 10 + rng.normal(size=(3, 4, 30, 2)).cumsum(axis=2)
    forecasts = truth[:, None] + rng.normal(size=(3, 2, 4, 30, 2))
    scored = np.ones((3, 4), bool)
    truth_mask = np.ones((3, 4, 30), bool)
    truth_mask[1, :, -1] = False  # every agent of scene 1 is invalid at the last future step
    truth_mask[2, 0, 10] = False  # and one agent of scene 2 midway
    truth[~truth_mask] = 0.0
    metric = MultiWorldMetrics(30)
    metric.update(*map(torch.from_numpy, (forecasts, truth, scored, truth_mask)))
    values = metric.compute()
    ref = av2_reference(forecasts, truth, scored & truth_mask.all(-1), 30)
    assert float(values["minADE"]) == pytest.approx(ref["minADE"], rel=1e-9)
    assert float(values["minFDE"]) == pytest.approx(ref["minFDE"], rel=1e-9)
    assert float(values["actorMR"]) == pytest.approx(ref["actorMR"], rel=1e-12)
    assert int(values["num_scenarios"]) == 2 and int(values["num_scored_agents"]) == ref["agents"] == 7


def test_a_diverged_world_is_never_the_best_and_a_diverged_scene_is_infinite():
    rng = np.random.default_rng(3)
    truth = rng.normal(size=(3, 4, 30, 2)).cumsum(axis=2)
    forecasts = truth[:, None] + rng.normal(scale=3.0, size=(3, 3, 4, 30, 2))
    scored = np.ones((3, 4), bool)
    forecasts[1, 2, 0, 5] = np.nan  # scene 1: world 2 diverged for one agent
    forecasts[2, 0, 3, 7] = np.inf  # scene 2: world 0 blew up
    metric = MultiWorldMetrics(30)
    metric.update(*map(torch.from_numpy, (forecasts, truth, scored)))
    values = metric.compute()
    # av2 on each scene's finite worlds only.
    finite_worlds = {0: [0, 1, 2], 1: [0, 1], 2: [1, 2]}
    refs = [av2_reference(forecasts[b : b + 1, ks], truth[b : b + 1], scored[b : b + 1], 30)
            for b, ks in finite_worlds.items()]  # fmt: skip
    assert float(values["minADE"]) == pytest.approx(np.mean([r["minADE"] for r in refs]), rel=1e-9)
    assert float(values["minFDE"]) == pytest.approx(np.mean([r["minFDE"] for r in refs]), rel=1e-9)
    assert float(values["actorMR"]) == pytest.approx(np.mean([r["actorMR"] for r in refs]), rel=1e-12)
    assert int(values["num_nonfinite_agents"]) == 0

    # A scene whose every world diverged: minADE and minFDE are inf, not NaN and not a finite number; its agents miss.
    forecasts[0, :, 1, 3] = np.nan
    metric = MultiWorldMetrics(30)
    metric.update(*map(torch.from_numpy, (forecasts, truth, scored)))
    values = metric.compute()
    assert float(values["minADE"]) == float(values["minFDE"]) == np.inf
    misses = sum(r["actorMR"] * r["agents"] for r in refs[1:]) + 4  # every scored agent of scene 0 misses
    assert float(values["actorMR"]) == pytest.approx(misses / 12, rel=1e-12)
    assert int(values["num_nonfinite_agents"]) == 1 and int(values["num_scenarios"]) == 3


def test_metrics_out_is_strict_json_with_null_for_nan_and_infinite_metrics(monkeypatch, tmp_path, capsys):
    """`vrd test --metrics_out` wrote the bare tokens NaN and Infinity (not JSON: strict parsers reject the file) for
    a split with no scored agent, or a diverged model; such a metric is now null, and the printed line says why."""
    import json

    from vrd_lightning.cli import write_metrics

    module = ConstantVelocity()
    monkeypatch.setattr(module, "log", lambda *args, **kwargs: None)  # no Trainer to log to here
    nothing_scored = MultiWorldMetrics(30)  # 3 s: no agent scored
    nothing_scored.update(torch.ones(1, 1, 2, 30, 2), torch.zeros(1, 2, 30, 2), torch.zeros(1, 2, dtype=torch.bool))
    diverged = MultiWorldMetrics(60)  # 6 s: agent 0 forecast NaN, agent 1 exactly right
    forecasts = torch.zeros(1, 1, 2, 60, 2)
    forecasts[0, 0, 0, 10] = torch.nan
    diverged.update(forecasts, torch.zeros(1, 2, 60, 2), torch.ones(1, 2, dtype=torch.bool))
    module.metrics["test____multi__1__30"] = nothing_scored
    module.metrics["test____multi__1__60"] = diverged
    with pytest.warns(UserWarning, match="1 scored agents have NaN or infinite forecasts"):
        results = module._log_metrics("test")
    path = tmp_path / "m.json"
    write_metrics(path, results)

    def refuse(token):
        raise AssertionError(f"{token} is not JSON")

    written = json.loads(path.read_text(), parse_constant=refuse)
    assert written == {
        "minADE1_3s": None, "minFDE1_3s": None, "actorMR1_3s": None, "num_scenarios": 1, "num_scored_agents": 2,
        "minADE1_6s": None, "minFDE1_6s": None, "actorMR1_6s": 1.0, "num_nonfinite_agents1_6s": 1,
    }
    assert capsys.readouterr().out.strip().splitlines()[-1] == (
        f"metrics written to {path} (null there: minADE1_3s, minFDE1_3s, actorMR1_3s are NaN (nothing to score); "
        f"minADE1_6s, minFDE1_6s are infinite (a diverged model))"
    )
