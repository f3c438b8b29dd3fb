"""torchrl_hdt: the Hyper-Decision Transformer as TorchRL components (see README.md)."""

__version__ = "0.1.0"
