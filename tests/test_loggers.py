"""The logger choice: every kind constructs, logs a scalar and the config's hparams; bad kinds fail."""
import glob
from pathlib import Path

import pytest

from torchrl_hdt.record.loggers import LOGGERS, flat_hparams, log_hparams, make_logger, resolve_logger
from torchrl_hdt.train.config import PipelineConfig


@pytest.fixture
def offline_wandb(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_DIR", str(tmp_path / "wandb"))
    monkeypatch.setenv("WANDB_SILENT", "true")


def _written(kind: str, root: Path) -> list[str]:
    """The files each logger writes the scalar into."""
    pattern = {"csv": "logs/scalars/stage/loss.csv", "tensorboard": "logs/**/events.out.tfevents.*",
               "wandb": "**/offline-run-*/*.wandb", "mlflow": "**/metrics/stage/loss"}[kind]
    return glob.glob(str(root / pattern), recursive=True)


@pytest.mark.parametrize("kind", LOGGERS)
def test_every_logger_logs_a_scalar_and_the_config(kind, tmp_path, offline_wandb):
    pytest.importorskip({"csv": "torchrl", "tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}[kind])
    logger = make_logger(kind, tmp_path, "logs")
    hparams = log_hparams(logger, PipelineConfig())
    assert hparams["context"] == PipelineConfig().context and all(
        isinstance(v, (bool, int, float, str)) for v in hparams.values())
    logger.log_scalar("stage/loss", 0.25, step=3)
    if kind == "wandb":
        logger.experiment.finish()
    elif kind == "mlflow":
        import mlflow

        mlflow.end_run()
    assert _written(kind, tmp_path), f"{kind}: nothing written under {tmp_path}"
    if kind == "csv":
        assert (tmp_path / "logs/scalars/stage/loss.csv").read_text().strip() == "3,0.25"
        assert f"context: {PipelineConfig().context}" in (tmp_path / "logs/texts/hparams0.txt").read_text()


def test_unknown_logger_is_refused(tmp_path):
    with pytest.raises(ValueError, match="logger must be one of .*'csv'.*got 'neptune'"):
        make_logger("neptune", tmp_path)
    with pytest.raises(ValueError, match="logger must be one of"):
        resolve_logger("CSV", tmp_path)


def test_resolve_logger_keeps_a_logger_and_builds_from_a_name(tmp_path):
    logger = make_logger("csv", tmp_path / "a")
    assert resolve_logger(logger, tmp_path / "b") is logger and resolve_logger(None, tmp_path) is None
    built = resolve_logger("csv", tmp_path / "b", "run", hparams={"lr": 0.1})
    assert (tmp_path / "b/run/texts/hparams0.txt").read_text() == "lr: 0.1"


def test_flat_hparams_flattens_nested_groups():
    assert flat_hparams({"a": {"b": {"c": 1}}, "d": None, "e": (1, 2)}) == {"a.b.c": 1, "d": "None", "e": "(1, 2)"}
    with pytest.raises(ValueError, match="hparams must be a dataclass or a mapping, got list"):
        flat_hparams([1, 2])
