"""The experiment logger: one of TorchRL's loggers, chosen by name, and the config as hparams.

:func:`make_logger` is the one place that builds a logger for the stages (their scalars go to
``logger.log_scalar("<stage>/<metric>", value, step)``, see :class:`~torchrl_hdt.train.stage.Stage`)
and for the rollout videos (:mod:`torchrl_hdt.record.videos`). It calls TorchRL's
``torchrl.record.loggers.get_logger``, except for ``"csv"``, whose video format depends on what
is installed:

* ``"csv"`` (the default, nothing to install): ``<log_dir>/<exp_name>/scalars/<name>.csv``,
  ``texts/hparams0.txt``, and ``videos/<tag>_<step>.mp4`` (needs ``torchcodec``; without it the
  frames are saved as ``<tag>_<step>.pt``, a ``uint8 [1, T, C, H, W]`` tensor);
* ``"tensorboard"``: event files in ``<log_dir>/<exp_name>/`` (``pip install torchrl_hdt[tensorboard]``);
* ``"wandb"``: a W&B run of project ``torchrl_hdt`` with its files in ``<log_dir>``
  (``torchrl_hdt[wandb]``; ``WANDB_MODE=offline`` runs without an account);
* ``"mlflow"``: an MLflow experiment ``exp_name`` in a ``file:`` store at ``<log_dir>``
  (``torchrl_hdt[mlflow]``; MLflow 3 keeps that store in maintenance mode behind
  ``MLFLOW_ALLOW_FILE_STORE=true``, which is set unless already set), or at
  ``$MLFLOW_TRACKING_URI`` when that is set (e.g. a server or ``sqlite:///mlflow.db``).

:func:`log_hparams` writes a config (a dataclass such as
:class:`~torchrl_hdt.train.config.PipelineConfig`, or a dict, nested or not) as flat
``{"group.field": value}`` hyper-parameters, the form every one of these loggers accepts.

Examples:
    >>> import tempfile
    >>> root = tempfile.mkdtemp()
    >>> logger = make_logger("csv", root, "logs")
    >>> logger.log_scalar("pretrain/loss", 0.5, step=1)
    >>> log_hparams(logger, {"lr": 1e-4, "model": {"kind": "hdt", "layers": 3}})
    {'lr': 0.0001, 'model.kind': 'hdt', 'model.layers': 3}
    >>> sorted(p.name for p in (Path(root) / "logs").iterdir())
    ['scalars', 'texts', 'videos']
    >>> flat_hparams({"lr": 1e-4, "model": {"kind": "hdt", "sizes": [1, 2]}})
    {'lr': 0.0001, 'model.kind': 'hdt', 'model.sizes': '[1, 2]'}
"""
from __future__ import annotations

import dataclasses
import importlib.util
import os
from pathlib import Path
from typing import Any, Mapping

from torchrl.record.loggers import Logger, get_logger
from torchrl.record.loggers.csv import CSVLogger
from torchrl.record.loggers.mlflow import MLFlowLogger

__all__ = ["LOGGERS", "make_logger", "resolve_logger", "flat_hparams", "log_hparams"]

LOGGERS = ("csv", "tensorboard", "wandb", "mlflow")
_EXTRAS = {"tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}  # the module each one imports


def make_logger(kind: str = "csv", log_dir: str | Path = ".", exp_name: str = "logs") -> Logger:
    """A TorchRL logger of ``kind`` (one of :data:`LOGGERS`) writing under ``log_dir`` (see the
    module docstring for where each writes).

    Raises:
        ValueError: for an unknown ``kind``.
        ImportError: when the package ``kind`` needs is not installed, naming the extra to install.
    """
    if kind not in LOGGERS:
        raise ValueError(f"logger must be one of {LOGGERS}, got {kind!r}")
    module = _EXTRAS.get(kind)
    if module is not None and importlib.util.find_spec(module) is None:
        raise ImportError(f"logger={kind!r} needs the {module!r} package: pip install 'torchrl_hdt[{kind}]'")
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    if kind == "csv":
        mp4 = importlib.util.find_spec("torchcodec") is not None  # TorchRL writes mp4 with torchcodec
        return CSVLogger(exp_name=exp_name, log_dir=str(log_dir), video_format="mp4" if mp4 else "pt")
    if kind == "mlflow":
        if os.environ.get("MLFLOW_TRACKING_URI"):
            return MLFlowLogger(exp_name=exp_name, tracking_uri=os.environ["MLFLOW_TRACKING_URI"])
        os.environ.setdefault("MLFLOW_ALLOW_FILE_STORE", "true")
    kwargs = {"wandb_kwargs": {"project": "torchrl_hdt"}} if kind == "wandb" else {}
    return get_logger(kind, str(log_dir), exp_name, **kwargs)


def resolve_logger(logger: Logger | str | None, log_dir: str | Path, exp_name: str = "logs",
                   hparams: Any = None) -> Logger | None:
    """``logger`` itself when it is a logger (or ``None``); for a kind name, a new
    :func:`make_logger` under ``log_dir`` with ``hparams`` (if given) logged: what the library
    functions that take ``logger=`` do with it."""
    if logger is None or not isinstance(logger, str):
        return logger
    logger = make_logger(logger, log_dir, exp_name)
    if hparams is not None:
        log_hparams(logger, hparams)
    return logger


def flat_hparams(cfg: Any, prefix: str = "") -> dict[str, Any]:
    """A config (dataclass, mapping, or an OmegaConf config) as ``{"a.b": value}`` with values
    that are ``bool``, ``int``, ``float`` or ``str`` (anything else, ``None`` included, is written
    with ``str``)."""
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        cfg = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    elif not isinstance(cfg, Mapping) and hasattr(cfg, "items"):  # an OmegaConf DictConfig
        cfg = dict(cfg.items())
    if not isinstance(cfg, Mapping):
        raise ValueError(f"hparams must be a dataclass or a mapping, got {type(cfg).__name__}")
    out = {}
    for key, value in cfg.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) or (dataclasses.is_dataclass(value) and not isinstance(value, type)):
            out.update(flat_hparams(value, f"{name}."))
        else:
            out[name] = value if isinstance(value, (bool, int, float, str)) else str(value)
    return out


def log_hparams(logger: Logger, cfg: Any) -> dict[str, Any]:
    """Logs ``cfg`` flattened (:func:`flat_hparams`) with ``logger.log_hparams``; returns it."""
    hparams = flat_hparams(cfg)
    logger.log_hparams(hparams)
    return hparams
