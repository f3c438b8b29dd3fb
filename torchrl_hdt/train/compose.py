"""Hydra configuration, as TorchRL's own recipes take it: ``key=value`` overrides of a composed
config.

:func:`register_configs` puts the library's presets in Hydra's ``ConfigStore`` (one source of
truth, the Python presets):

* group ``training``: :data:`~torchrl_hdt.train.config.TRAINING_PRESETS` (``paper``, ``small``,
  ``tiny``), at the config's root: ``data``, ``offline``, ``il``, ``lfo``, ``eval``, ``log`` and
  the shared ``context``, ``device``, ``autocast``, ``weight_decay``, ``grad_clip``,
  ``checkpoint_interval``;
* group ``model``: :data:`~torchrl_hdt.presets.MODEL_PRESETS`, each an
  :class:`~torchrl_hdt.modules.HDTSpec` with its ``_target_`` (``hydra.utils.instantiate`` builds
  it), whose backbone comes from the group ``model/backbone`` (YAML files beside the examples'
  configs: ``decision_transformer``, ``torchrl_gpt2``);
* ``pipeline``: a primary config of the training presets alone (the reproduction's).

:func:`compose_config` composes with Hydra's compose API: nothing changes directory and nothing is
written (no ``outputs/``, no ``.hydra/``, no log file), so run directories stay where the config
says. Its errors (an unknown key, a bad value, a missing group option) are ``ValueError``s naming
the key; the values are then checked by :class:`~torchrl_hdt.train.config.PipelineConfig`.

Examples:
    >>> cfg = compose_pipeline("tiny", ["lfo.lr=1e-3", "eval.episodes=3"])
    >>> cfg.lfo.lr, cfg.eval.episodes, cfg.lfo.iterations
    (0.001, 3, 2)
    >>> compose_pipeline("tiny", ["lfo.lrr=1e-3"])
    Traceback (most recent call last):
    ...
    ValueError: Could not override 'lfo.lrr'. To append to your config use +lfo.lrr=1e-3 (did you mean lfo.lr?)
"""
from __future__ import annotations

import difflib
import re
from dataclasses import asdict, fields
from pathlib import Path
from typing import Sequence

from torchrl_hdt.modules.specs import HDTSpec
from torchrl_hdt.presets import MODEL_PRESETS, get_model
from torchrl_hdt.train.config import TRAINING_PRESETS, PipelineConfig

__all__ = ["register_configs", "compose_config", "compose_pipeline", "split_config", "PIPELINE_KEYS"]

#: the root keys that are :class:`PipelineConfig` settings (the others are a script's own)
PIPELINE_KEYS = tuple(f.name for f in fields(PipelineConfig))
DEFAULT_BACKBONE = "decision_transformer"


def register_configs() -> None:
    """Stores the training presets, the model presets and the ``pipeline`` primary config in
    Hydra's ``ConfigStore`` (idempotent)."""
    from hydra.core.config_store import ConfigStore

    store = ConfigStore.instance()
    for name, cfg in TRAINING_PRESETS.items():
        node = cfg.to_dict()
        node.pop("model")  # the model is the group's
        store.store(group="training", name=name, node=node, package="_global_")
    for name, spec in MODEL_PRESETS.items():
        node = asdict(spec)
        backbone = node["backbone"]
        if (backbone.pop("name"), backbone.pop("_target_")) != (DEFAULT_BACKBONE, spec.backbone._target_):
            raise ValueError(f"model preset {name!r}: its backbone has no model/backbone option")
        store.store(group="model", name=name, node={"defaults": [{"backbone": DEFAULT_BACKBONE}, "_self_"], **node})
    store.store(name="pipeline", node={"defaults": [{"training": "small"}, "_self_"]})


def compose_config(config_name: str, overrides: Sequence[str] = (), config_dir: str | Path | None = None):
    """The composed config (an OmegaConf ``DictConfig``, overrides applied) of ``config_name`` in
    ``config_dir`` (default: the ``ConfigStore`` only), and the chosen group options
    (``{"training": "small", "model": "hdt-small", ...}``)."""
    from hydra import compose, initialize, initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf import OmegaConf, open_dict
    from omegaconf.errors import OmegaConfBaseException

    from hydra.core.override_parser.overrides_parser import OverridesParser

    parser = OverridesParser.create()
    for override in overrides:  # a malformed one is named
        try:
            parser.parse_override(override)
        except HydraException as e:
            raise ValueError(f"bad override {override!r}: {_one_line(e)}") from None
    register_configs()
    init = initialize(version_base=None, config_path=None) if config_dir is None else \
        initialize_config_dir(version_base=None, config_dir=str(Path(config_dir).resolve()))
    try:
        with init:
            cfg = compose(config_name, overrides=list(overrides), return_hydra_config=True)
    except (HydraException, OmegaConfBaseException) as e:
        message = _one_line(e)
        unknown = re.match(r"Could not override '([^']+)'", message)
        raise ValueError(message + (_close_settings(unknown.group(1)) if unknown else "")) from None
    choices = OmegaConf.to_container(cfg.hydra.runtime.choices)
    with open_dict(cfg):
        del cfg["hydra"]
    return cfg, {k: v for k, v in choices.items() if not k.startswith("hydra/")}


def _one_line(error: Exception) -> str:
    return " ".join(str(error).split())


def _close_settings(key: str) -> str:
    """`` (did you mean lfo.lr?)`` for a mistyped pipeline setting, else nothing."""
    def names(node: dict, prefix: str = "") -> list[str]:
        return [n for k, v in node.items()
                for n in (names(v, f"{prefix}{k}.") if isinstance(v, dict) else [f"{prefix}{k}"])]

    close = difflib.get_close_matches(key, names(PipelineConfig().to_dict()), n=3, cutoff=0.8)
    return f" (did you mean {' or '.join(close)}?)" if close else ""


def split_config(cfg, choices: dict) -> tuple[PipelineConfig, dict]:
    """``(PipelineConfig, the script's own options)`` of a composed config. The model is the
    preset's name when it is the preset unchanged (its directories and tables keep that name),
    else the composed :class:`~torchrl_hdt.modules.HDTSpec` (named ``<preset>+<backbone>`` when the
    backbone was swapped)."""
    from omegaconf import OmegaConf

    values = OmegaConf.to_container(cfg, resolve=True)
    pipeline = {k: values.pop(k) for k in PIPELINE_KEYS if k in values}
    model = pipeline.get("model")
    if isinstance(model, dict):
        preset, backbone = choices.get("model", ""), choices.get("model/backbone", DEFAULT_BACKBONE)
        spec = HDTSpec.from_dict(model)
        if backbone != DEFAULT_BACKBONE and spec.name == preset:
            spec.name = f"{preset}+{backbone}"
        pipeline["model"] = preset if preset in MODEL_PRESETS and spec == get_model(preset) else spec
    return PipelineConfig.from_dict(pipeline), values


def compose_pipeline(training: str = "small", overrides: Sequence[str] = ()) -> PipelineConfig:
    """A training preset (its model included) with Hydra overrides
    (``["lfo.lr=1e-3", "eval.episodes=20"]``), checked."""
    cfg, choices = compose_config("pipeline", [f"training={training}", *overrides])
    return split_config(cfg, choices)[0].replace(model=TRAINING_PRESETS[training].model)
