"""Where jobs run: the SLURM and Ray launcher configs (conf/hydra/launcher/; tests/test_clusters.py
runs both on real clusters), and models that keep every tensor on their input's device (GPU)."""

from __future__ import annotations

import os
import stat

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from hydra.utils import instantiate
from omegaconf import OmegaConf
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten

from bench.config.paths import config_dir


def hydra_cfg(overrides):
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides), return_hydra_config=True)


def launcher(overrides) -> dict:
    return OmegaConf.to_container(hydra_cfg(overrides).hydra.launcher, resolve=True)


def test_slurm_resources_are_keys_and_reach_sbatch(tmp_path, monkeypatch):
    """hydra/launcher=slurm composes on submitit's SlurmQueueConf (a misspelt key is refused), and
    the sbatch script submitit would submit carries the resources given as keys."""
    submitit = pytest.importorskip("submitit", reason="hydra/launcher=slurm needs `pip install -e '.[slurm]'`")
    node = hydra_cfg(["hydra/launcher=slurm", "hydra.launcher.partition=gpu", "hydra.launcher.gpus_per_node=1", "hydra.launcher.timeout_min=30"]).hydra.launcher
    assert node._target_ == "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"
    with pytest.raises(ConfigCompositionException):
        hydra_cfg(["hydra/launcher=slurm", "hydra.launcher.gpu_per_node=1"])
    params = instantiate(node).params  # as Hydra builds the launcher
    assert params["tasks_per_node"] == 1 and params["partition"] == "gpu"

    # What SlurmLauncher.launch hands to submitit (hydra_submitit_launcher 1.2), rendered without a
    # cluster: submitit only wants to see an `srun` on PATH before it writes the script.
    stub = tmp_path / "bin" / "srun"
    stub.parent.mkdir()
    stub.write_text("#!/bin/sh\nexit 1\n")
    stub.chmod(stub.stat().st_mode | stat.S_IEXEC)
    monkeypatch.setenv("PATH", f"{stub.parent}{os.pathsep}{os.environ['PATH']}")
    from hydra_plugins.hydra_submitit_launcher.config import BaseQueueConf

    executor = submitit.AutoExecutor(cluster="slurm", folder=tmp_path / "submitit", slurm_max_num_timeout=params["max_num_timeout"])
    base = set(OmegaConf.structured(BaseQueueConf).keys())
    executor.update_parameters(
        **{k if k in base else f"slurm_{k}": v for k, v in params.items() if k not in {"submitit_folder", "max_num_timeout"}}
    )
    script = executor._executor._make_submission_file_text("python -u -m submitit.core._submit FOLDER", "0")
    for line in ("#SBATCH --partition=gpu", "#SBATCH --gpus-per-node=1", "#SBATCH --time=30", "#SBATCH --cpus-per-task=4", "#SBATCH --ntasks-per-node=1"):
        assert line in script, script
    assert "export OMP_NUM_THREADS=$((SLURM_CPUS_PER_TASK > 0 ? SLURM_CPUS_PER_TASK : 1))" in script


def test_ray_config_composes():
    """hydra/launcher=ray is a config for an existing cluster (RAY_ADDRESS, else `auto`); the
    launcher itself is built only where hydra-ray-launcher is installed (`.[ray]`)."""
    params = launcher(["hydra/launcher=ray", "hydra.launcher.ray.remote.num_gpus=1"])
    assert params["_target_"] == "hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher"
    assert params["ray"]["init"]["address"] == os.environ.get("RAY_ADDRESS", "auto")
    assert params["ray"]["remote"] == {"num_cpus": 2, "num_gpus": 1, "max_calls": 1}
    try:
        import hydra_plugins.hydra_ray_launcher.ray_launcher  # noqa: F401
    except ImportError:
        return
    built = instantiate(hydra_cfg(["hydra/launcher=ray"]).hydra.launcher)
    assert type(built).__name__ == "RayLauncher" and built.ray_cfg.init.address == params["ray"]["init"]["address"]


class DevicesSeen(TorchDispatchMode):
    """Records the device of every tensor any operation produces, factories included."""

    def __init__(self):
        super().__init__()
        self.devices: dict[str, set[str]] = {}

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for tensor in tree_flatten(out)[0]:
            if isinstance(tensor, torch.Tensor):
                self.devices.setdefault(str(tensor.device), set()).add(str(func))
        return out


@pytest.mark.parametrize("name", ["prednet", "afa", "concat", "convlstm", "copylast"])
def test_models_keep_every_tensor_on_the_input_device(name):
    """What trainer.accelerator=gpu needs from a model, checked without a GPU: moved with .to(), it
    creates no tensor anywhere but on its input's device during forward (no `.cuda()`, no CPU
    states). The 'meta' device stands in for the GPU: any CPU tensor would show up here."""
    cfg = hydra_cfg([f"model={name}"])
    model = instantiate(cfg.model, action_dim=2).to("meta")
    frames, actions = torch.rand(2, 5, 1, 8, 12, device="meta"), torch.rand(2, 5, 2, device="meta")
    seen = DevicesSeen()
    with seen:
        out = model(frames, actions)
        model(frames, actions, extrap_start=3)  # closed loop: its own predictions fed back
    assert out.shape == frames.shape and out.device.type == "meta"
    assert set(seen.devices) <= {"meta"}, {device: sorted(ops) for device, ops in seen.devices.items() if device != "meta"}
