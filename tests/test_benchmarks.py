"""The benchmark runner's smoke run: it works, and its JSON carries every field (not a timed test)."""
from __future__ import annotations

import importlib
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from hdt_benchmarks import run as runner
from hdt_benchmarks.common import check, interleaved, ratio
from hdt_benchmarks.train_step import NO_PEER, has_peer

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def smoke(tmp_path_factory) -> dict:
    saved = tmp_path_factory.mktemp("bench") / "smoke.json"
    proc = subprocess.run([sys.executable, "-m", "hdt_benchmarks.run", "--smoke", "--json", "--save",
                           str(saved)], cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout)
    assert json.loads(saved.read_text()) == out  # --save writes the same object
    return out


def test_smoke_runs_every_benchmark_without_error(smoke):
    assert smoke["smoke"] is True
    assert list(smoke["benchmarks"]) == list(runner.BENCHMARKS)
    for name, res in smoke["benchmarks"].items():
        assert "error" not in res, f"{name}: {res.get('error')}"
        for field in runner.COMMON_FIELDS:
            assert field in res, (name, field)
        assert res["seconds"] > 0


@pytest.mark.parametrize("name", list(runner.BENCHMARKS))
def test_smoke_json_has_every_field(smoke, name):
    module = importlib.import_module(runner.BENCHMARKS[name])
    res = smoke["benchmarks"][name]
    missing = [f for f in module.FIELDS if f not in res]
    assert not missing, f"{name} misses {missing}"
    # per-size / per-suite rows carry their own fields
    for rows_key, fields_attr in (("sizes", "SIZE_FIELDS"), ("suites", "SUITE_FIELDS")):
        fields = getattr(module, fields_attr, None)
        if fields is None:
            continue
        assert res[rows_key], f"{name} has no {rows_key}"
        for row_name, row in res[rows_key].items():
            assert not [f for f in fields if f not in row], (name, row_name)


def test_smoke_figures_are_finite_and_checks_consistent(smoke):
    n_checks = 0
    for name, res in smoke["benchmarks"].items():
        for c in res["checks"]:
            n_checks += 1
            assert set(c) == {"metric", "value", "target", "op", "pass", "skipped"}, (name, c)
            if c["skipped"]:  # the peers without transformers; else only the bf16 peer where bf16 is not fast
                if c["skipped"] != NO_PEER:
                    assert not smoke["machine"]["bf16_is_fast"] and "bf16" in c["metric"], c
                else:
                    assert not has_peer() and "peer" in c["metric"], c
                assert c["value"] is None and c["pass"] is None
                continue
            assert math.isfinite(c["value"]) and c["value"] >= 0, (name, c)
            if c["op"] == ">=":  # speed-ups and utilisations: something was measured
                assert c["value"] > 0, (name, c)
            expected = c["value"] >= c["target"] if c["op"] == ">=" else c["value"] <= c["target"]
            assert c["pass"] == expected, (name, c)
    # train_step 2 sizes x 2 peers + loss, mfu, finetune 2, rollout 2 suites, collection 1 suite, ddp 3,
    # multisync 1 suite
    assert n_checks == 5 + 1 + 2 + 2 + 1 + 3 + 1
    assert smoke["all_pass"] == all(c["pass"] for r in smoke["benchmarks"].values()
                                    for c in r["checks"] if not c["skipped"])


def test_smoke_machine_info(smoke):
    m = smoke["machine"]
    assert m["cpu_model"] and m["logical_cpus"] >= 1 and m["torch_threads"] >= 1
    assert isinstance(m["amx_bf16"], bool)


def test_smoke_measures_what_it_says(smoke):
    b = smoke["benchmarks"]
    ft = b["finetune"]
    # adapters only: far fewer trainable parameters and optimiser state than full fine-tuning
    assert ft["trainable"]["adapter"] < ft["trainable"]["full"]
    assert ft["optimizer_state_ratio"] == pytest.approx(
        ft["memory_bytes"]["adapter"]["optimizer_state"] / ft["memory_bytes"]["full"]["optimizer_state"])
    assert b["mfu"]["flops_per_step"] > 0
    assert b["mfu"]["flops_per_step"] <= b["mfu"]["dense_flops_per_step"] * 1.5
    for row in b["train_step"]["sizes"].values():
        expected = set(b["train_step"]["variants"]) - (set() if row["bf16"] else {"peer_bf16"})
        expected -= set() if has_peer() else {"peer_fp32", "peer_bf16"}
        assert set(row["seq_per_s"]) == expected
    assert b["mfu"]["peak"] == ("bf16" if smoke["machine"]["bf16_is_fast"] else "fp32")
    for row in b["rollout"]["suites"].values():
        if row["skipped"] is None:
            assert row["sequential_bound"] <= min(row["env_steps_per_s"], row["policy_steps_per_s"])


def test_table_lists_every_check(smoke):
    text = runner.table(smoke["benchmarks"])
    for res in smoke["benchmarks"].values():
        for c in res["checks"]:
            assert c["metric"] in text
    levers = runner.levers_table(smoke["benchmarks"]["levers"])
    assert "fused_adamw" in levers and "hypernet_first_conv_once" in levers


def test_train_step_without_transformers_skips_the_peer(monkeypatch):
    """The test extra has no transformers: the DTActor peer and its checks are skipped, ours still run."""
    from hdt_benchmarks import train_step

    monkeypatch.setitem(sys.modules, "transformers", None)  # import transformers now fails
    assert not has_peer()
    res = train_step.run(smoke=True)
    for row in res["sizes"].values():
        assert set(row["seq_per_s"]) == {"ours_fp32", "ours_eager", "ours_best"} and row["params_peer"] is None
        assert row["best_vs_ours_fp32"] > 0
    peer_checks = [c for c in res["checks"] if "peer" in c["metric"]]
    assert len(peer_checks) == 4 and all(c["skipped"] == NO_PEER and c["pass"] is None for c in peer_checks)
    assert NO_PEER in runner.table({"train_step": res})


def test_unknown_benchmark_is_refused(capsys):
    with pytest.raises(SystemExit) as err:
        runner.main(["--only", "nope"])
    assert err.value.code == 2
    assert "unknown benchmark" in capsys.readouterr().err


def test_table_reports_errors():
    text = runner.table({"x": {"error": "Traceback\nValueError: boom", "checks": []}})
    assert "ERROR" in text and "boom" in text


def test_interleaved_rotates_and_ratio_is_median_of_rounds():
    calls = []
    times = interleaved({"a": lambda: calls.append("a"), "b": lambda: calls.append("b")},
                        repeats=3, warmup=1)
    assert calls == ["a", "b", "a", "b", "b", "a", "a", "b"]
    assert [len(v) for v in times.values()] == [3, 3]
    assert ratio([2.0, 4.0, 9.0], [1.0, 1.0, 1.0]) == 4.0


def test_check_ops():
    assert check("m", 3.0, 2.0)["pass"] and not check("m", 1.0, 2.0)["pass"]
    assert check("m", 0.5, 0.7, "<=")["pass"] and not check("m", 0.8, 0.7, "<=")["pass"]
    skipped = check("m", None, 2.0, skipped="no bf16")
    assert skipped["pass"] is None and "skipped: no bf16" in runner.table({"x": {"checks": [skipped]}})


def test_gpu_check_code_path_runs_tiny_on_the_cpu():
    """The GPU check's every step (matmul peak, both training steps, MFU, real pre-training) on
    tiny sizes; its numbers mean nothing here, its code must run where a GPU is lent."""
    pytest.importorskip("transformers")  # its peer is TorchRL's DTActor (the bench extra)
    proc = subprocess.run([sys.executable, "-m", "hdt_benchmarks.gpu_check", "--smoke", "--device", "cpu"], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout)
    assert out["train_step"]["ours_step_s"] > 0 and out["mfu"] > 0
    assert out["pretraining"]["updates"] == 10 and math.isfinite(out["pretraining"]["loss_last"])
    assert {c["metric"] for c in out["checks"]} == {"paper: ours / DTActor windows/s", "MFU (of the bf16 matmul rate)"}
