"""Device selection and placement: CPU-only here; the CUDA test runs where torch sees a GPU."""
import pytest
import torch
from tensordict import TensorDict

from torchrl_hdt.device import module_device, resolve_device, to_device
from torchrl_hdt.train import PipelineConfig, get_training_preset

CUDA = torch.cuda.is_available()


def test_auto_is_the_cpu_without_a_gpu():
    assert resolve_device("auto") == torch.device("cuda" if CUDA else "cpu")
    assert resolve_device("cpu") == torch.device("cpu") == resolve_device(torch.device("cpu"))


@pytest.mark.skipif(CUDA, reason="this machine has a GPU")
def test_an_absent_gpu_is_refused_by_name():
    with pytest.raises(ValueError, match="no CUDA device"):
        resolve_device("cuda")


@pytest.mark.parametrize("bad", ["tpu", "gpu", "cuda:x", "mps"])
def test_unknown_devices_are_refused(bad):
    with pytest.raises(ValueError, match="device must be"):
        resolve_device(bad)


@pytest.mark.parametrize("bad", ["gpu", "", 0])
def test_the_config_refuses_unknown_devices(bad):
    with pytest.raises(ValueError, match="device (must be|takes a str)"):
        PipelineConfig(device=bad)
    assert PipelineConfig(device="cuda:1").device == "cuda:1"  # named: checked where it runs


def test_to_device_leaves_a_batch_in_place():
    td = TensorDict(x=torch.zeros(2), batch_size=[2], device="cpu")
    assert to_device(td, torch.device("cpu")) is td
    mixed = TensorDict(x=torch.zeros(2), batch_size=[2])  # no device of its own
    assert to_device(mixed, torch.device("cpu"))["x"].device.type == "cpu"


def test_module_device():
    assert module_device(torch.nn.Linear(2, 2)) == torch.device("cpu")
    assert module_device(torch.nn.Identity(), torch.device("cpu")) == torch.device("cpu")
    assert module_device(torch.nn.Linear(2, 2).to("meta")).type == "meta"


@pytest.mark.skipif(not CUDA, reason="needs a CUDA GPU")
def test_pipeline_runs_on_the_gpu(tmp_path):
    from torchrl_hdt.train.pipeline import run_offline
    from torchrl_hdt.train.runner import run_adaptation

    cfg = get_training_preset("tiny").replace(device="cuda")
    off = run_offline("pointmaze", cfg, tmp_path, tmp_path / "data", workers=1, progress=False,
                      suite_kwargs={"max_episode_steps": 20})
    assert module_device(off.backbone).type == "cuda" and module_device(off.hypernet).type == "cuda"
    for setting in ("meta-il", "meta-lfo"):
        (r,) = run_adaptation(off, cfg, setting, ["s3_2-g1_1"], [0], tmp_path / setting, progress=False)
        assert 0.0 <= r.after <= 1.0
