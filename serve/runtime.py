"""onnxruntime sessions for the exported graphs, and the rollout over the step graph.

The rollout is :func:`vrd_lightning.model.dream_loop.run_dream`, the very loop :meth:`VRDModel.dream` runs in torch.

No torch here: the serving process needs numpy and onnxruntime only.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datamodules.scene import ENCODER_INPUTS, MAP_RULES
from vrd_lightning.model.dream_loop import DreamSchedule, first_action, pad_ego_plan, run_dream

MANIFEST_NAME = "manifest.json"
#: The manifest format ``vrd export`` writes, and the newest this runtime reads.
MANIFEST_FORMAT = 3
GRAPHS = ("encoder", "rssm_step")
#: Graphs a manifest may add: the fused dream (the whole horizon in one call; exports before it lack it), and the
#: fused dream without a given ego plan (its plan arithmetic dropped).
OPTIONAL_GRAPHS = ("dream", "dream_no_plan")
#: What the manifest must state (besides ``graphs``) for the rollout to be well defined.
REQUIRED_KEYS = ("dt_s", "substeps", "num_model_steps", "observation_steps", "horizon_s", "num_targets", "inputs", "graphs")
#: The input contract's settings (``manifest["inputs"]``) that featurizing a request needs.
REQUIRED_INPUTS = ("num_history_steps", "observed_history_steps", "map_radius_m", "map_rule", "include_lane_boundaries",
                   "max_polyline_points", "use_map", "agent_types", "polyline_types")
#: ``Runtime(graph_optimization=...)`` names of onnxruntime's graph optimization levels.
GRAPH_OPTIMIZATION = {"disable": "ORT_DISABLE_ALL", "basic": "ORT_ENABLE_BASIC", "extended": "ORT_ENABLE_EXTENDED", "all": "ORT_ENABLE_ALL"}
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
    inputs = manifest["inputs"]
    missing = [k for k in REQUIRED_INPUTS if not isinstance(inputs, dict) or k not in inputs]
    if missing:
        raise ArtifactError(f"{path}: inputs lacks {missing} (re-export with this version of `vrd export`)")
    if not isinstance(inputs["map_rule"], str) or inputs["map_rule"] not in MAP_RULES:
        raise ArtifactError(f"{path}: unknown inputs.map_rule {inputs['map_rule']!r}; known: {sorted(MAP_RULES)}")
    _check_vocabularies(path, inputs)
    fmt = manifest.get("format")
    if isinstance(fmt, bool) or not isinstance(fmt, int) or fmt > MANIFEST_FORMAT:
        raise ArtifactError(f"{path}: format {fmt!r} is not one this runtime reads (at most {MANIFEST_FORMAT}; a "
                            f"newer `vrd export` wrote it, or it was edited)")
    _check_settings(path, manifest)
    for graph in GRAPHS + OPTIONAL_GRAPHS:
        entry = manifest["graphs"].get(graph) if isinstance(manifest["graphs"], dict) else None
        if entry is None and graph in OPTIONAL_GRAPHS:
            continue
        if not isinstance(entry, dict) or not {"file", "sha256", "inputs", "outputs"} <= set(entry):
            raise ArtifactError(f"{path}: graphs.{graph} must give file, sha256, inputs and outputs")
        _check_graph_entry(path, graph, entry)
    targets = next((e["shape"] for e in manifest["graphs"]["encoder"]["outputs"] if e["name"] == "targets"), None)
    if targets is not None and len(targets) == 3 and targets[1] != manifest["num_targets"]:
        raise ArtifactError(f"{path}: num_targets {manifest['num_targets']} does not match the encoder's targets "
                            f"output {targets} (graphs.encoder.outputs)")
    return manifest


def _check_vocabularies(path: Path, inputs: dict) -> None:
    """The type vocabularies the graphs were trained with (``inputs.agent_types``, ``inputs.polyline_types``, by
    index) against this version's, by which requests are featurized (:mod:`datamodules.vocabulary`): an export of a
    version whose vocabularies differ would get every type's index of this one, read as another type."""
    from datamodules.vocabulary import agent_type_names, polyline_type_names

    for key, ours in (("agent_types", agent_type_names()), ("polyline_types", polyline_type_names())):
        if inputs[key] != ours:
            raise ArtifactError(f"{path}: inputs.{key} {inputs[key]!r} is not this version's vocabulary {ours!r} (the "
                                f"graphs read types by index: serve them with the version that exported them, or "
                                f"re-export)")


#: The manifest's whole numbers that must be at least 1 (``inputs.`` ones are in its input contract).
POSITIVE_INTEGERS = ("substeps", "num_model_steps", "observation_steps", "num_targets", "inputs.num_history_steps",
                     "inputs.observed_history_steps", "inputs.max_polyline_points")
#: The manifest's numbers that must be finite and above 0.
POSITIVE_NUMBERS = ("dt_s", "horizon_s", "inputs.map_radius_m")
#: The 10 Hz grid every export's substeps and horizon are counted on (``manifest["timestep_s"]``).
TIMESTEP_S = 0.1


def _field(manifest: dict, key: str):
    section, _, name = key.rpartition(".")
    return (manifest[section] if section else manifest)[name]


def _check_settings(path: Path, manifest: dict) -> None:
    """The rollout's settings as ``vrd export`` writes them: whole numbers of at least 1, finite times above 0 that
    agree with each other on the 10 Hz grid. A hand-edited manifest (``num_model_steps`` 1e9, a negative ``dt_s``, a
    string) is refused here, naming the field, instead of a traceback or a service that dreams a horizon its graphs
    were not built for."""
    for key in POSITIVE_INTEGERS:
        value = _field(manifest, key)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ArtifactError(f"{path}: {key} must be a whole number of at least 1, got {value!r}")
    for key in POSITIVE_NUMBERS:
        value = _field(manifest, key)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < float("inf"):
            raise ArtifactError(f"{path}: {key} must be a finite number above 0, got {value!r}")
    inputs = manifest["inputs"]
    if inputs["observed_history_steps"] > inputs["num_history_steps"]:
        raise ArtifactError(f"{path}: inputs.observed_history_steps {inputs['observed_history_steps']} is more than "
                            f"inputs.num_history_steps {inputs['num_history_steps']}")
    for key in ("include_lane_boundaries", "use_map"):
        if not isinstance(manifest["inputs"][key], bool):
            raise ArtifactError(f"{path}: inputs.{key} must be true or false, got {manifest['inputs'][key]!r}")
    if not isinstance(manifest.get("precision", {}), dict):
        raise ArtifactError(f"{path}: precision must be an object, got {manifest['precision']!r}")
    substeps, steps = manifest["substeps"], manifest["num_model_steps"]
    for key, expected in (("dt_s", substeps * TIMESTEP_S), ("horizon_s", steps * substeps * TIMESTEP_S)):
        if abs(manifest[key] - expected) > 1e-6:
            raise ArtifactError(f"{path}: {key} {manifest[key]!r} does not match substeps {substeps} and "
                                f"num_model_steps {steps} on the {TIMESTEP_S} s grid (expected {expected:g})")


def _check_graph_entry(path: Path, graph: str, entry: dict) -> None:
    """A graph's entry as ``vrd export`` writes it: a file name inside the folder, a sha256, and its inputs and
    outputs as lists of ``{name, dtype, shape}``."""
    file = entry["file"]
    if not isinstance(file, str) or not file or Path(file).name != file:
        raise ArtifactError(f"{path}: graphs.{graph}.file must be a file name in the artifacts folder, got {file!r}")
    if not isinstance(entry["sha256"], str):
        raise ArtifactError(f"{path}: graphs.{graph}.sha256 must be a hex string, got {entry['sha256']!r}")
    for kind in ("inputs", "outputs"):
        values = entry[kind]
        for i, value in enumerate(values if isinstance(values, list) else [None]):
            if not (isinstance(value, dict) and isinstance(value.get("name"), str)
                    and isinstance(value.get("dtype"), str) and isinstance(value.get("shape"), list)):
                raise ArtifactError(f"{path}: graphs.{graph}.{kind}[{i}] must give name, dtype and shape, "
                                    f"got {value!r}")


def _graph_dims(manifest: dict) -> list[tuple[str, str, int, int]]:
    """``(graph, input, axis, size)`` that the manifest's settings fix in the graphs' inputs: the history the
    encoder reads, the plan window of one step, and the whole plan of the fused dream."""
    substeps, steps = manifest["substeps"], manifest["num_model_steps"]
    return [
        ("encoder", "agent_history", 2, manifest["observation_steps"]),
        ("rssm_step", "ego_plan", 1, 2 * substeps),
        ("dream", "ego_plan", 1, (steps + 1) * substeps),
    ]


def check_graph_inputs(path: Path, graph: str, entry: dict, manifest: dict, session) -> None:
    """The graph's inputs as onnxruntime reads them against the manifest: each fixed size the manifest declares,
    and the sizes its settings imply (:func:`_graph_dims`), so settings edited apart from the graphs are refused."""
    actual = {a.name: a.shape for a in session.get_inputs()}
    for declared in entry["inputs"]:
        shape = actual[declared["name"]]
        fixed = [(i, d, s) for i, (d, s) in enumerate(zip(declared["shape"], shape)) if isinstance(s, int)]
        if len(declared["shape"]) != len(shape) or any(d != s for _, d, s in fixed):
            raise ArtifactError(f"{path}: graph input {declared['name']} has shape {shape}, the manifest's "
                                f"graphs.{graph} says {declared['shape']}")
    for name, input_name, axis, size in _graph_dims(manifest):
        shape = actual.get(input_name) if name == graph else None
        if shape is not None and len(shape) > axis and isinstance(shape[axis], int) and shape[axis] != size:
            raise ArtifactError(f"{path}: graph input {input_name} has {shape[axis]} on axis {axis}, where the "
                                f"manifest's settings (substeps, num_model_steps, observation_steps) give {size}")


@dataclass(frozen=True)
class InputSettings:
    """How raw tracks and maps become the encoder's inputs: the manifest's ``inputs`` (the training DataModule's)."""

    num_history_steps: int
    map_radius_m: float
    map_rule: str
    include_lane_boundaries: bool
    max_polyline_points: int
    #: False: the model was trained on scenes without map polylines, so a request's map is not part of its input.
    use_map: bool = True
    #: The last history steps a training scene could observe; older ones are not read (:func:`observed_window`).
    #: Always in a manifest; built in Python without it, every step of the window.
    observed_history_steps: int | None = None

    def __post_init__(self):
        if self.observed_history_steps is None:
            object.__setattr__(self, "observed_history_steps", self.num_history_steps)

    @classmethod
    def from_manifest(cls, manifest: dict) -> "InputSettings":
        inputs = manifest["inputs"]
        return cls(
            num_history_steps=int(inputs["num_history_steps"]),
            observed_history_steps=int(inputs["observed_history_steps"]),
            map_radius_m=float(inputs["map_radius_m"]),
            map_rule=str(inputs["map_rule"]),
            include_lane_boundaries=bool(inputs["include_lane_boundaries"]),
            max_polyline_points=int(inputs["max_polyline_points"]),
            use_map=bool(inputs["use_map"]),
        )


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
    graph_optimization : onnxruntime's graph optimization level (:data:`GRAPH_OPTIMIZATION` names).
    memory_arena : onnxruntime's CPU memory arena (reuses allocations across calls).
    fused : dream with the fused graph (the whole horizon in one call) when the export has one (``None``), always
        (``True``: an export without it is an error) or never (``False``: one step-graph call per model step).
    plan_free : dream without a given ego plan with ``dream_no_plan`` when the export has it (``False``: always with
        ``dream``, whose plan inputs are then zeros and off).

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
        graph_optimization: str = "all",
        memory_arena: bool = True,
        fused: bool | None = None,
        plan_free: bool = True,
    ):
        import onnxruntime as ort

        self.artifacts_dir = Path(artifacts_dir)
        self.manifest = manifest = load_manifest(self.artifacts_dir)
        self.dt_s = float(manifest["dt_s"])
        self.substeps = int(manifest["substeps"])
        self.num_model_steps = int(manifest["num_model_steps"])
        self.observation_steps = int(manifest["observation_steps"])
        self.inputs = InputSettings.from_manifest(manifest)
        if self.inputs.num_history_steps != self.observation_steps:
            raise ArtifactError(
                f"{self.artifacts_dir}: inputs.num_history_steps {self.inputs.num_history_steps} != "
                f"observation_steps {self.observation_steps}"
            )
        self.horizon_s = float(manifest["horizon_s"])
        self.horizon_steps = self.num_model_steps * self.substeps
        self.num_targets = int(manifest["num_targets"])
        self.schedule = DreamSchedule(self.num_model_steps, self.substeps)

        options = ort.SessionOptions()
        if graph_optimization not in GRAPH_OPTIMIZATION:
            raise ValueError(f"graph_optimization must be one of {sorted(GRAPH_OPTIMIZATION)}, got {graph_optimization!r}")
        options.graph_optimization_level = getattr(ort.GraphOptimizationLevel, GRAPH_OPTIMIZATION[graph_optimization])
        options.enable_cpu_mem_arena = bool(memory_arena)
        options.intra_op_num_threads = int(intra_op_threads)
        options.inter_op_num_threads = int(inter_op_threads)
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        # Idle intra-op threads sleep instead of spinning unless asked: a spinning thread holds a core that the
        # server's featurizing process and event loop need.
        options.add_session_config_entry("session.intra_op.allow_spinning", "1" if allow_spinning else "0")
        self.sessions = {}
        present = [g for g in OPTIONAL_GRAPHS if g in manifest["graphs"]]
        if fused and "dream" not in present:
            raise ArtifactError(f"{self.artifacts_dir}: no fused dream graph in the manifest (re-export with `vrd export`)")
        if fused is False or "dream" not in present:
            present = []
        elif not plan_free:
            present = ["dream"]
        for graph in GRAPHS + tuple(present):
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
            check_graph_inputs(path, graph, entry, manifest, session)
            self.sessions[graph] = session
        self.step_output_names = [e["name"] for e in manifest["graphs"]["rssm_step"]["outputs"]]
        self.fused = "dream" in self.sessions
        self.dream_input_names = {
            graph: [e["name"] for e in manifest["graphs"][graph]["inputs"]] for graph in OPTIONAL_GRAPHS if graph in self.sessions
        }
        self.precision = str(manifest.get("precision", {}).get("name", "fp32"))

    # --- graphs -------------------------------------------------------------------------------------------------
    def encode(self, scene: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The encoder graph on the numpy batch of :func:`datamodules.scene.pad_scenes` plus ``ego_mask``, with the
        history older than the training scenes could observe masked (:func:`observed_window`)."""
        feeds = observed_window({name: scene[name] for name in ENCODER_INPUTS}, self.inputs.observed_history_steps)
        names = [e["name"] for e in self.manifest["graphs"]["encoder"]["outputs"]]
        return dict(zip(names, self.sessions["encoder"].run(names, feeds)))

    def step(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = self.sessions["rssm_step"].run(self.step_output_names, feeds)
        return {name.removesuffix("_next"): value for name, value in zip(self.step_output_names, out)}

    # --- the rollout ----------------------------------------------------------------------------------------------
    def num_steps_for(self, horizon_steps: int) -> int:
        """Model steps that cover ``horizon_steps`` 10 Hz steps (the next whole step when not a multiple)."""
        return self.schedule.num_steps_for(horizon_steps)

    def dream(
        self,
        encoded: dict[str, np.ndarray],
        ego_mask: np.ndarray,
        worlds: np.ndarray,
        ego_plan: np.ndarray | None = None,
        num_steps: int | None = None,
    ) -> np.ndarray:
        """:meth:`VRDModel.dream` over the step graph, for a batch whose row ``i`` dreams world ``worlds[i]``.

        The loop is :func:`vrd_lightning.model.dream_loop.run_dream`, the one torch runs: traced unrolled in the
        fused graph (one call for the whole horizon, cut to ``num_steps``: ``remaining`` is against the full horizon,
        so the first steps of the full dream are the shorter dream), or run here over the step graph. Returns
        positions (B, A, num_steps * S, 2).
        """
        schedule = self.schedule
        steps = schedule.num_model_steps if num_steps is None else int(num_steps)
        batch = encoded["z"].shape[0]
        rows = np.arange(batch)
        if ego_plan is None:
            plan = np.zeros((batch, schedule.plan_length, 2), np.float32)
        else:
            plan = pad_ego_plan(np.asarray(ego_plan, np.float32), schedule, _NUMPY_OPS)
        ego_xy = (encoded["state"] * ego_mask[..., None]).sum(axis=1)[:, :2]
        initial = {
            "h": encoded["h"],
            "z": encoded["z"],
            "state": encoded["state"],
            "action": np.ascontiguousarray(
                first_action(schedule, encoded["actions"][rows, worlds], None if ego_plan is None else plan, ego_xy),
                np.float32,
            ),
            "target": np.ascontiguousarray(encoded["targets"][rows, worlds], np.float32),
            "active": encoded["active"],
            "ego_mask": ego_mask,
            "use_ego_plan": np.full(batch, ego_plan is not None, dtype=bool),
        }
        if self.fused:
            graph = "dream_no_plan" if ego_plan is None and "dream_no_plan" in self.sessions else "dream"
            feeds = {name: np.ascontiguousarray(initial.get(name, plan)) for name in self.dream_input_names[graph]}
            positions = self.sessions[graph].run(["positions"], feeds)[0]
            return positions[:, :, : steps * schedule.substeps]
        substates, _ = run_dream(self._step_kwargs, initial, plan, steps, schedule, _NUMPY_OPS)
        return np.concatenate([s[..., :2] for s in substates], axis=2)

    def _step_kwargs(self, **feeds: np.ndarray) -> dict[str, np.ndarray]:
        return self.step({name: np.ascontiguousarray(value) for name, value in feeds.items()})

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


def observable_steps(num_steps: int, observed_steps: int) -> np.ndarray:
    """(T,) bool: which of a history window's ``num_steps`` steps (oldest first) lie in its last ``observed_steps``."""
    return np.arange(num_steps) >= num_steps - observed_steps


def observed_window(feeds: dict[str, np.ndarray], observed_steps: int) -> dict[str, np.ndarray]:
    """``feeds`` with the history before its last ``observed_steps`` steps masked and zeroed, as in training scenes
    that observe only those (INTERACTION's cases), and the agents observed only before them left out as the
    DataModules leave out agents unobserved in the window; unchanged when every step can be observed."""
    num_steps = feeds["agent_history"].shape[2]
    if observed_steps >= num_steps:  # every dataset but INTERACTION's cases: nothing to mask, nothing copied
        return feeds
    observable = observable_steps(num_steps, observed_steps)
    mask = feeds["agent_history_mask"] & observable
    history = np.where(mask[..., None], feeds["agent_history"], np.float32(0))
    agents = feeds["agent_mask"] & mask.any(axis=2)
    return {**feeds, "agent_history": history.astype(np.float32), "agent_history_mask": mask, "agent_mask": agents}


def world_probabilities(world_log_prob: np.ndarray, num_worlds: int) -> np.ndarray:
    """(B, M) world log-probabilities -> (B, K) float32 probabilities of the first ``num_worlds``, renormalised."""
    logits = np.asarray(world_log_prob)[:, :num_worlds].astype(np.float64)
    probabilities = np.exp(logits - logits.max(axis=1, keepdims=True))
    probabilities /= probabilities.sum(axis=1, keepdims=True)
    return probabilities.astype(np.float32)


class _NumpyOps:
    """:class:`vrd_lightning.model.dream_loop.ArrayOps` in numpy."""

    @staticmethod
    def cat(arrays, axis):
        return np.concatenate(arrays, axis=axis)

    @staticmethod
    def repeat_last(plan, count):
        return np.repeat(plan[:, -1:], count, axis=1)

    @staticmethod
    def full(batch_like, value):
        return np.full(batch_like.shape[0], value, np.float32)


_NUMPY_OPS = _NumpyOps()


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
