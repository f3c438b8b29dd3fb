import json
import subprocess
import sys

import pytest

from torchrl_hdt.presets import PAPER_SIZES, MODEL_PRESETS, count_parameters, get_model


@pytest.mark.parametrize("name,bottleneck,layers,dim", [
    ("hdt", 16, 4, 512), ("hdt-medium", 16, 6, 128), ("hdt-small", 16, 3, 128),
    ("hdt-hidden-8", 8, 4, 512), ("hdt-hidden-4", 4, 4, 512), ("hdt-hidden-2", 2, 4, 512)])
def test_adapter_counts_equal_the_formula(name, bottleneck, layers, dim):
    assert count_parameters(name)["finetuned"] == layers * (2 * dim * bottleneck + 2 * dim)


def test_hdt_is_69632():
    assert count_parameters("hdt")["finetuned"] == 69_632


@pytest.mark.parametrize("name", ["hdt", "hdt-medium", "hdt-small", "hdt-ia3", "pdt", "dt"])
def test_dt_sizes_within_5_percent_of_the_paper(name):
    paper_dt = PAPER_SIZES[name][0]
    assert abs(count_parameters(name)["dt"] - paper_dt) / paper_dt < 0.05


def test_ia3_pdt_dt_counts():
    assert count_parameters("hdt-ia3")["finetuned"] == 3 * 512 * 4
    assert count_parameters("pdt")["finetuned"] == 150 * 40
    c = count_parameters("dt")
    assert c["finetuned"] == c["dt"]


def test_unknown_model_preset():
    with pytest.raises(ValueError, match="unknown model preset"):
        get_model("hdt-huge")


def test_cli_json_has_every_model_preset():
    out = subprocess.run([sys.executable, "-m", "torchrl_hdt.presets", "--json"], capture_output=True,
                         text=True, check=True).stdout
    data = json.loads(out)
    assert set(data["models"]) == set(MODEL_PRESETS)
    assert data["models"]["hdt"]["finetuned"] == 69_632
