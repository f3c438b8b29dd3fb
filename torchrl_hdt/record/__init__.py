"""What a run writes besides its checkpoints: logs (:mod:`~torchrl_hdt.record.loggers`) and rollout
videos (:mod:`~torchrl_hdt.record.videos`)."""
from torchrl_hdt.record.loggers import LOGGERS, flat_hparams, log_hparams, make_logger, resolve_logger

__all__ = ["LOGGERS", "make_logger", "resolve_logger", "flat_hparams", "log_hparams"]
