"""Expert datasets (memory-mapped TensorDicts), their collection, and the multi-task sampler."""
from torchrl_hdt.data.dataset import ExpertDataset
from torchrl_hdt.data.sampler import MultiTaskSampler, demo_batch, gather_windows

__all__ = ["ExpertDataset", "MultiTaskSampler", "demo_batch", "gather_windows"]
