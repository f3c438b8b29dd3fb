"""Packaging: one version, console scripts that resolve, extras as promised, no module-name clash."""
import importlib
import importlib.util
from pathlib import Path

import pytest

import torchrl_hdt

tomllib = pytest.importorskip("tomllib")
ROOT = Path(__file__).resolve().parents[1]
PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def test_version_is_the_package_attribute():
    assert PROJECT["dynamic"] == ["version"] and torchrl_hdt.__version__.count(".") == 2
    assert (ROOT / PROJECT["readme"]).is_file() and all((ROOT / f).is_file() for f in PROJECT["license-files"])


@pytest.mark.parametrize("script", sorted(PROJECT["scripts"]))
def test_console_scripts_resolve(script):
    module, _, attr = PROJECT["scripts"][script].partition(":")
    assert callable(getattr(importlib.import_module(module), attr)), script


def test_test_extra_has_no_transformers_and_bench_keeps_it():
    extras = PROJECT["optional-dependencies"]
    assert not [r for r in extras["test"] if r.startswith("transformers")]
    assert [r for r in extras["bench"] if r.startswith("transformers")]
    assert any(r.startswith("torch>=") and "<2.15" in r for r in PROJECT["dependencies"])  # 2.13.0 fits


def test_our_benchmarks_do_not_shadow_torchrls_top_level_benchmarks():
    assert not (ROOT / "benchmarks").exists()
    spec = importlib.util.find_spec("hdt_benchmarks")
    assert spec is not None and Path(spec.origin).parent == ROOT / "hdt_benchmarks"
