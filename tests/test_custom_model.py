"""A model from the user's own package, outside this repository (docs/models.md): a folder on
PYTHONPATH with the module and `conf/model/NAME.yaml`, found through `hydra.searchpath`, trains,
sweeps and gets its row in the report like the models that ship."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap

import pandas as pd

from conftest import JOB_QUICK, store_in

MODEL = '''
import torch
from torch import nn


class NextFrame(nn.Module):
    """x̂_t from x_{t-1} and a_{t-1}: one convolution, the action as a bias per channel."""

    def __init__(self, action_dim: int, channels: int):
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, 3, padding=1)
        self.action = nn.Linear(action_dim, channels)

    def forward(self, frames, actions, extrap_start=None):
        predictions = [torch.zeros_like(frames[:, 0])]   # x̂_0 has nothing to go on and is never scored
        for t in range(1, frames.shape[1]):
            own = extrap_start is not None and t - 1 >= extrap_start   # closed loop: x̂_{t-1} stands in for x_{t-1}
            previous = predictions[t - 1] if own else frames[:, t - 1]
            predictions.append(torch.sigmoid(self.conv(previous) + self.action(actions[:, t - 1])[..., None, None]))
        return torch.stack(predictions, dim=1)
'''

CONFIG = """
_target_: mine.NextFrame
channels: ${oc.select:data.channels,1}   # the frame's channels come from the world; action_dim is passed by the harness
"""


def test_a_model_from_a_folder_outside_the_package_trains_and_gets_its_report_row(tmp_path):
    package = tmp_path / "mylab"
    (package / "conf" / "model").mkdir(parents=True)
    (package / "mine.py").write_text(textwrap.dedent(MODEL))
    (package / "conf" / "model" / "nextframe.yaml").write_text(textwrap.dedent(CONFIG))
    workdir = tmp_path / "work"
    workdir.mkdir()
    store_in(workdir)
    quick = [arg for arg in JOB_QUICK if not arg.startswith("eval.")]
    command = [sys.executable, "-m", "bench", "-m", "model=nextframe,copylast", f"hydra.searchpath=[file://{package}/conf]", *quick]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(package), os.environ.get("PYTHONPATH", "")])}
    result = subprocess.run(command, cwd=workdir, capture_output=True, text=True, timeout=600, env=env)
    assert result.returncode == 0, (result.stdout + result.stderr)[-3000:]
    (report,) = (workdir / "reports").iterdir()
    runs = pd.read_csv(report / "results.csv")
    assert set(runs["model"]) == {"nextframe", "copylast"}, runs
    mine = runs[runs["model"] == "nextframe"].iloc[0]
    assert mine["params"] > 0 and 0 < mine["test/mse"] < 1 and mine["baseline/copylast_mse"] > 0
    assert re.search(r"^\| nextframe +\|", (report / "report.md").read_text(), flags=re.M)
