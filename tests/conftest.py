"""Fixtures shared by the test suite (keep them small and generic)."""

from __future__ import annotations

from pathlib import Path

import pytest

#: ``<repo>/../shared/data``: real data files shared by the project, never copied into the repository.
SHARED_DATA_DIR = (Path(__file__).resolve().parent / ".." / ".." / "shared" / "data").resolve()


@pytest.fixture(scope="session")
def shared_data_dir() -> Path:
    """The shared data folder; skips the test when it is absent.

    A skip even in CI: the folder is provided from outside the project (never copied into it), so its absence is
    not a broken install of ours, unlike a missing dependency (:func:`ci.skip_or_fail_in_ci`)."""
    if not SHARED_DATA_DIR.is_dir():
        pytest.skip(f"shared data folder {SHARED_DATA_DIR} is absent (it lives beside the repository)")
    return SHARED_DATA_DIR


@pytest.fixture(scope="session")
def real_av2_dir(shared_data_dir: Path) -> Path:
    """``../shared/data/av2``: real Argoverse 2 scenario folders (``<scenario_id>/scenario_<id>.parquet`` ...)."""
    path = shared_data_dir / "av2"
    if not path.is_dir() or not any(p.is_dir() for p in path.iterdir()):
        pytest.skip(f"real Argoverse 2 scenarios are absent: expected folders under {path}")
    return path


# --- ONNX export and serving (tests/test_export.py, tests/test_serve.py) ------------------------------------------
@pytest.fixture(scope="session")
def export_checkpoint(tmp_path_factory) -> Path:
    """A small random-init VRD (hidden_dim 32, dt 0.5 s) saved as ``vrd fit`` saves it: model and DataModule
    settings, each with its class path (the DataModule's are the AV2 defaults)."""
    import lightning
    import torch

    from vrd_lightning.module import VRD

    torch.manual_seed(0)
    module = VRD(hidden_dim=32, model_dt_s=0.5)
    path = tmp_path_factory.mktemp("export_ckpt") / "vrd-small.ckpt"
    torch.save(
        {
            "state_dict": module.state_dict(),
            "hyper_parameters": {"_class_path": "vrd_lightning.module.VRD", **dict(module.hparams)},
            "datamodule_hyper_parameters": {"_class_path": "datamodules.av2_datamodule.Av2DataModule", "data_root": "unused"},
            "pytorch-lightning_version": lightning.__version__,
        },
        path,
    )
    return path


@pytest.fixture
def datamodule_checkpoint(export_checkpoint, tmp_path):
    """``save(datamodule)``: :func:`export_checkpoint` with ``datamodule``'s settings, written as ``vrd fit`` writes
    them (Lightning saves ``dict(datamodule.hparams)``, to which the CLI adds the ``_class_path``), without a fit."""
    import torch

    def save(datamodule) -> Path:
        checkpoint = torch.load(export_checkpoint, weights_only=True)
        cls = type(datamodule)
        checkpoint["datamodule_hyper_parameters"] = {"_class_path": f"{cls.__module__}.{cls.__qualname__}",
                                                     **dict(datamodule.hparams)}  # fmt: skip
        path = tmp_path / f"{cls.__name__}.ckpt"
        torch.save(checkpoint, path)
        return path

    return save


@pytest.fixture(scope="module")
def torch_model(export_checkpoint):
    """:func:`export_checkpoint` loaded in torch: the reference the ONNX graphs and the service must match."""
    import torch

    from vrd_lightning.export import load_model

    # One thread: the reference is small, and on a busy 2-core machine more threads only contend.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield load_model(export_checkpoint)
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def export_artifacts(export_checkpoint, tmp_path_factory) -> Path:
    """``vrd export`` of :func:`export_checkpoint`, once per session."""
    from vrd_lightning.export import main as export_main

    out = tmp_path_factory.mktemp("export_artifacts")
    export_main(["--ckpt_path", str(export_checkpoint), "--out_dir", str(out)])
    return out


@pytest.fixture(scope="session")
def eight_world_artifacts(tmp_path_factory) -> Path:
    """``vrd export`` of a tiny random-init VRD of 8 targets (hidden_dim 16, dt 0.5 s): a model that dreams more
    worlds than the default 6, once per session (about 3 s)."""
    import lightning
    import torch

    from vrd_lightning.export import main as export_main
    from vrd_lightning.module import VRD

    torch.manual_seed(0)
    module = VRD(hidden_dim=16, model_dt_s=0.5, num_targets=8, num_candidates=32)
    folder = tmp_path_factory.mktemp("eight_worlds")
    checkpoint = folder / "vrd-8-worlds.ckpt"
    torch.save({"state_dict": module.state_dict(),
                "hyper_parameters": {"_class_path": "vrd_lightning.module.VRD", **dict(module.hparams)},
                "datamodule_hyper_parameters": {"_class_path": "datamodules.av2_datamodule.Av2DataModule",
                                                "data_root": "unused"},
                "pytorch-lightning_version": lightning.__version__}, checkpoint)
    export_main(["--ckpt_path", str(checkpoint), "--out_dir", str(folder / "artifacts"), "--no-check"])
    return folder / "artifacts"


# --- generated datasets, shared by the CLI, metric and training tests -----------------------------------------------
#: The length of :func:`generated_drone_root`'s recordings.
GENERATED_DRONE_DURATION_S = 40.0


@pytest.fixture(scope="session")
def generated_drone_root(tmp_path_factory):
    """``get(name)``: ``vrd generate <name> --out DIR --num-recordings 1 --seed 0`` (rounD, exiD, highD or
    INTERACTION, :data:`GENERATED_DRONE_DURATION_S` long), written once per session on first use; read only."""
    from vrd_lightning.cli import main as vrd_main

    roots: dict[str, Path] = {}

    def get(name: str) -> Path:
        if name not in roots:
            root = tmp_path_factory.mktemp(name)
            vrd_main(["generate", name, "--out", str(root), "--num-recordings", "1", "--seed", "0",
                      "--duration-s", str(GENERATED_DRONE_DURATION_S), "--workers", "1"])  # fmt: skip
            roots[name] = root
        return roots[name]

    return get


@pytest.fixture
def failing_sumo(tmp_path, monkeypatch) -> None:
    """Every ``sumo`` run of the test fails (given a route file that does not exist), as a real failure would: SUMO
    itself says why, netconvert and the other tools run as they do."""
    from datamodules.generate import sumo_engine

    real_run_tool = sumo_engine.run_tool

    def run_tool(tool, arguments, cwd):
        if tool == "sumo":
            arguments = [*arguments, "--route-files", str(tmp_path / "missing.rou.xml")]
        return real_run_tool(tool, arguments, cwd)

    monkeypatch.setattr(sumo_engine, "run_tool", run_tool)


@pytest.fixture(scope="session")
def generated_av2_root(tmp_path_factory) -> Path:
    """A small generated Argoverse 2 dataset (train/val/test), written once per session."""
    from datamodules.generate.av2_format import generate_av2_dataset

    root = tmp_path_factory.mktemp("generated_av2")
    generate_av2_dataset(root, 24, seed=7, num_workers=2, progress=False)
    return root


@pytest.fixture(scope="session")
def generated_ind_root(tmp_path_factory) -> Path:
    """One generated inD recording of 200 s (ten 20 s time blocks, so every split has windows)."""
    from datamodules.generate.ind_format import generate_ind_dataset

    root = tmp_path_factory.mktemp("generated_ind")
    generate_ind_dataset(root, 1, seed=3, duration_s=200.0, num_workers=1, progress=False)
    return root
