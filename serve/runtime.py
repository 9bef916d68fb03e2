"""onnxruntime sessions for the exported graphs, and the numpy rollout that mirrors :meth:`VRDModel.dream`.

No torch here: the serving process needs numpy and onnxruntime only.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datamodules.scene import ENCODER_INPUTS

MANIFEST_NAME = "manifest.json"
GRAPHS = ("encoder", "rssm_step")
#: What the manifest must state (besides ``graphs``) for the rollout to be well defined.
REQUIRED_KEYS = ("dt_s", "substeps", "num_model_steps", "observation_steps", "horizon_s", "num_targets", "graphs")
_NP_DTYPES = {"float32": np.float32, "bool": np.bool_, "int64": np.int64}


class ArtifactError(RuntimeError):
    """The artifact folder cannot be served: missing or corrupt graph, or a manifest that does not match."""


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def load_manifest(artifacts_dir: str | Path) -> dict:
    folder = Path(artifacts_dir)
    if not folder.is_dir():
        raise ArtifactError(f"artifacts folder {folder} does not exist (run `vrd export --ckpt_path CKPT --out_dir DIR`)")
    path = folder / MANIFEST_NAME
    if not path.is_file():
        raise ArtifactError(f"{path} is missing (run `vrd export` to write it)")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ArtifactError(f"{path} is not valid JSON: {error}") from error
    if not isinstance(manifest, dict):
        raise ArtifactError(f"{path}: expected a JSON object")
    missing = [k for k in REQUIRED_KEYS if k not in manifest]
    if missing:
        raise ArtifactError(f"{path}: missing key(s) {missing}")
    for graph in GRAPHS:
        entry = manifest["graphs"].get(graph) if isinstance(manifest["graphs"], dict) else None
        if not isinstance(entry, dict) or not {"file", "sha256", "inputs", "outputs"} <= set(entry):
            raise ArtifactError(f"{path}: graphs.{graph} must give file, sha256, inputs and outputs")
    return manifest


@dataclass
class Forecast:
    trajectories: np.ndarray  # (B, K, A, H, 2) scene frame, 10 Hz after the present
    probabilities: np.ndarray  # (B, K)
    timing_ms: dict


class Runtime:
    """Both graphs in onnxruntime sessions (one each, shared by all threads: ``run`` is thread-safe).

    Parameters
    ----------
    artifacts_dir : what ``vrd export`` wrote.
    intra_op_threads : onnxruntime's intra-op threads per ``run`` (0 = onnxruntime's default, all cores).
    verify : check each graph's sha256 against the manifest.
    allow_spinning : let idle intra-op threads spin (lower latency on an idle machine, wasted cores under load).

    Raises
    ------
    ArtifactError
        On a missing or corrupt file, a sha256 mismatch, or graph inputs/outputs other than the manifest's.
    """

    def __init__(
        self,
        artifacts_dir: str | Path,
        intra_op_threads: int = 1,
        inter_op_threads: int = 1,
        verify: bool = True,
        allow_spinning: bool = False,
    ):
        import onnxruntime as ort

        self.artifacts_dir = Path(artifacts_dir)
        self.manifest = manifest = load_manifest(self.artifacts_dir)
        self.dt_s = float(manifest["dt_s"])
        self.substeps = int(manifest["substeps"])
        self.num_model_steps = int(manifest["num_model_steps"])
        self.observation_steps = int(manifest["observation_steps"])
        self.horizon_s = float(manifest["horizon_s"])
        self.horizon_steps = self.num_model_steps * self.substeps
        self.num_targets = int(manifest["num_targets"])

        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.intra_op_num_threads = int(intra_op_threads)
        options.inter_op_num_threads = int(inter_op_threads)
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        # Idle intra-op threads sleep instead of spinning: requests run concurrently in the server's thread pool,
        # and spinning workers would steal the cores those requests need.
        options.add_session_config_entry("session.intra_op.allow_spinning", "1" if allow_spinning else "0")
        self.sessions = {}
        for graph in GRAPHS:
            entry = manifest["graphs"][graph]
            path = self.artifacts_dir / entry["file"]
            if not path.is_file():
                raise ArtifactError(f"{path} is missing (the manifest lists it for the {graph} graph)")
            if verify:
                digest = _sha256(path)
                if digest != entry["sha256"]:
                    raise ArtifactError(
                        f"{path}: sha256 {digest} does not match the manifest's {entry['sha256']} "
                        "(the file was changed or the manifest belongs to another export)"
                    )
            try:
                session = ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])
            except Exception as error:  # onnxruntime raises its own exception types for unreadable graphs
                raise ArtifactError(f"{path}: onnxruntime cannot load the graph: {error}") from error
            for kind, declared, actual in (
                ("inputs", entry["inputs"], session.get_inputs()),
                ("outputs", entry["outputs"], session.get_outputs()),
            ):
                want = [e["name"] for e in declared]
                have = [a.name for a in actual]
                if want != have:
                    raise ArtifactError(f"{path}: graph {kind} {have} do not match the manifest's {want}")
            self.sessions[graph] = session
        self.step_output_names = [e["name"] for e in manifest["graphs"]["rssm_step"]["outputs"]]

    # --- graphs -------------------------------------------------------------------------------------------------
    def encode(self, scene: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The encoder graph on the numpy batch of :func:`datamodules.scene.pad_scenes` plus ``ego_mask``."""
        feeds = {name: scene[name] for name in ENCODER_INPUTS}
        names = [e["name"] for e in self.manifest["graphs"]["encoder"]["outputs"]]
        return dict(zip(names, self.sessions["encoder"].run(names, feeds)))

    def step(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = self.sessions["rssm_step"].run(self.step_output_names, feeds)
        return {name.removesuffix("_next"): value for name, value in zip(self.step_output_names, out)}

    # --- the rollout ----------------------------------------------------------------------------------------------
    def num_steps_for(self, horizon_steps: int) -> int:
        """Model steps that cover ``horizon_steps`` 10 Hz steps (the next whole step when not a multiple)."""
        return min(self.num_model_steps, max(1, math.ceil(horizon_steps / self.substeps)))

    def dream(
        self,
        encoded: dict[str, np.ndarray],
        ego_mask: np.ndarray,
        worlds: np.ndarray,
        ego_plan: np.ndarray | None = None,
        num_steps: int | None = None,
    ) -> np.ndarray:
        """:meth:`VRDModel.dream` in numpy for a batch whose row ``i`` dreams world ``worlds[i]``.

        ``remaining`` is computed against the model's full horizon, so stopping after ``num_steps`` (< full) gives
        exactly the first steps of the full dream. Returns positions (B, A, num_steps * S, 2).
        """
        s, n_full = self.substeps, self.num_model_steps
        steps = n_full if num_steps is None else int(num_steps)
        batch = encoded["z"].shape[0]
        rows = np.arange(batch)
        ego_state = (encoded["state"] * ego_mask[..., None]).sum(axis=1)
        plan_len = (n_full + 1) * s
        if ego_plan is None:
            plan = np.zeros((batch, plan_len, 2), np.float32)
            use_plan = np.zeros(batch, dtype=bool)
            action = encoded["actions"][rows, worlds]
        else:
            ego_plan = np.asarray(ego_plan, np.float32)[:, :plan_len]
            last = np.repeat(ego_plan[:, -1:], plan_len - ego_plan.shape[1], axis=1)
            plan = np.concatenate([ego_plan, last], axis=1)
            use_plan = np.ones(batch, dtype=bool)
            action = plan[:, s - 1] - ego_state[:, :2]
        feeds = {
            "h": encoded["h"],
            "z": encoded["z"],
            "state": encoded["state"],
            "action": np.ascontiguousarray(action, np.float32),
            "target": np.ascontiguousarray(encoded["targets"][rows, worlds], np.float32),
            "active": encoded["active"],
            "ego_mask": ego_mask,
            "use_ego_plan": use_plan,
        }
        substates = []
        for k in range(steps):
            feeds["remaining"] = np.full(batch, (n_full - k - 1) / n_full, np.float32)
            feeds["ego_plan"] = np.ascontiguousarray(plan[:, k * s : (k + 2) * s])
            out = self.step(feeds)
            feeds["h"], feeds["z"], feeds["state"], feeds["action"] = out["h"], out["z"], out["state"], out["action"]
            substates.append(out["substates"][..., :2])
        return np.concatenate(substates, axis=2)

    def forecast(
        self,
        scene: dict[str, np.ndarray],
        num_worlds: int = 1,
        ego_plan: np.ndarray | None = None,
        horizon_steps: int | None = None,
    ) -> Forecast:
        """Joint forecasts of ``num_worlds`` worlds: :meth:`VRDModel.forecast`, with the worlds in one batch.

        ``scene`` holds the encoder inputs (B, ...); ``ego_plan`` (B, H, 2) in the scene frame.
        """
        if not 1 <= num_worlds <= self.num_targets:
            raise ValueError(f"num_worlds must be in 1..{self.num_targets}, got {num_worlds}")
        horizon_steps = self.horizon_steps if horizon_steps is None else int(horizon_steps)
        if not 1 <= horizon_steps <= self.horizon_steps:
            raise ValueError(f"horizon must be 1..{self.horizon_steps} steps of 0.1 s, got {horizon_steps}")
        t0 = time.perf_counter()
        encoded = self.encode(scene)
        t1 = time.perf_counter()
        batch, num_agents = scene["ego_mask"].shape
        k = num_worlds
        # Row b * K + w dreams world w of scene b.
        tiled = {name: np.repeat(value, k, axis=0) for name, value in encoded.items()}
        ego_mask = np.repeat(scene["ego_mask"], k, axis=0)
        worlds = np.tile(np.arange(k), batch)
        plan = None if ego_plan is None else np.repeat(np.asarray(ego_plan, np.float32), k, axis=0)
        positions = self.dream(tiled, ego_mask, worlds, plan, self.num_steps_for(horizon_steps))
        t2 = time.perf_counter()
        positions = positions[:, :, :horizon_steps].reshape(batch, k, num_agents, horizon_steps, 2)
        return Forecast(
            positions,
            world_probabilities(encoded["world_log_prob"], k),
            {"encode": (t1 - t0) * 1e3, "dream": (t2 - t1) * 1e3},
        )


def world_probabilities(world_log_prob: np.ndarray, num_worlds: int) -> np.ndarray:
    """(B, M) world log-probabilities -> (B, K) float32 probabilities of the first ``num_worlds``, renormalised."""
    logits = np.asarray(world_log_prob)[:, :num_worlds].astype(np.float64)
    probabilities = np.exp(logits - logits.max(axis=1, keepdims=True))
    probabilities /= probabilities.sum(axis=1, keepdims=True)
    return probabilities.astype(np.float32)


def ego_mask_from_index(ego_index: np.ndarray, num_agents: int) -> np.ndarray:
    """(B,) ego rows -> (B, A) one-hot bool, as :meth:`SceneBatch.ego_mask`."""
    mask = np.zeros((len(ego_index), num_agents), dtype=bool)
    mask[np.arange(len(ego_index)), np.asarray(ego_index)] = True
    return mask


def encoder_inputs(batch: dict) -> dict[str, np.ndarray]:
    """The encoder feeds from :func:`datamodules.scene.pad_scenes`'s output (as :func:`scene_inputs` in torch)."""
    feeds = {name: np.ascontiguousarray(batch[name]) for name in ENCODER_INPUTS[:-1]}
    feeds["agent_history"] = feeds["agent_history"].astype(np.float32)
    feeds["map_points"] = feeds["map_points"].astype(np.float32)
    feeds["ego_mask"] = ego_mask_from_index(batch["ego_index"], batch["agent_mask"].shape[1])
    return feeds
