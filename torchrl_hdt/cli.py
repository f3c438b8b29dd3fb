"""The console scripts that ``pip install`` puts on the ``PATH`` (``[project.scripts]`` in
``pyproject.toml``) for the commands whose ``python -m`` form ends through
:func:`~torchrl_hdt.train.pipeline.run_main` (a bad option or an unusable directory in one line on
stderr, not a traceback). ``torchrl-hdt-presets``, ``torchrl-hdt-expert-quality`` and
``torchrl-hdt-policy`` call their module's ``main`` directly."""
from __future__ import annotations

from torchrl_hdt.train.pipeline import run_main

__all__ = ["reproduce", "collect"]


def reproduce() -> None:
    """``torchrl-hdt-reproduce``: ``python -m torchrl_hdt.reproduce``."""
    from torchrl_hdt.reproduce import main

    run_main(main)


def collect() -> None:
    """``torchrl-hdt-collect``: ``python -m torchrl_hdt.data.collect``."""
    from torchrl_hdt.data.collect import main

    run_main(main)
