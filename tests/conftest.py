import os
import subprocess
import sys

import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")
torch.set_num_threads(min(2, torch.get_num_threads()))


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def make_window(n=4, k=20, obs_dim=6, act_dim=2, batch=None):
    """A random window batch in the DT's layout (raw values)."""
    from tensordict import TensorDict

    batch = list(batch) if batch is not None else [n]
    return TensorDict(
        observation=torch.randn(*batch, k, obs_dim),
        action=torch.rand(*batch, k, act_dim) * 2 - 1,
        return_to_go=torch.rand(*batch, k, 1) * 10,
        timestep=torch.arange(k).expand(*batch, k).clone(),
        mask=torch.ones(*batch, k, dtype=torch.bool),
        batch_size=batch,
    )


def make_demo(n=4, h=30, obs_dim=6, act_dim=2, actions=False):
    from tensordict import TensorDict

    td = TensorDict(
        observation=torch.randn(n, h, obs_dim),
        return_to_go=torch.rand(n, h, 1) * 10,
        timestep=torch.arange(h).expand(n, h).clone(),
        mask=torch.ones(n, h, dtype=torch.bool),
        batch_size=[n],
    )
    if actions:
        td["action"] = torch.rand(n, h, act_dim) * 2 - 1
    return td


def run_reproduce(run_dir, args, timeout=1200) -> subprocess.CompletedProcess:
    """``python -m torchrl_hdt.reproduce --run-dir <run_dir> <args>`` in a fresh process."""
    return subprocess.run([sys.executable, "-m", "torchrl_hdt.reproduce", "--run-dir", str(run_dir), *args],
                          capture_output=True, text=True, timeout=timeout)
