"""The baselines through the reproduction command (tiny): a row each, meta-LfO only where the
paper's appendix runs it (SiMPL: meta-LfO only, as the main text), all parameters fine-tuned
(SiMPL: its high-level actor and critics), a rerun trains nothing."""
import json

import pytest
from conftest import run_reproduce

ARGS = ["--scale", "tiny", "--episode-steps", "20", "--workers", "1", "--tasks", "s3_2-g1_1", "--seeds", "0",
        "--train-tasks", "1", "--methods", "bc", "cql", "iql", "simpl", "--rules", "reward", "paper",
        "offline.pretrain_iterations=1",
        "offline.hypernet_iterations=1", "--quiet"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("reproduce")
    return run_dir, run_reproduce(run_dir, ARGS)


def test_a_row_per_baseline(run):
    run_dir, proc = run
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads((run_dir / "pointmaze-goal-observable-tiny" / "results-test" / "results.json").read_text())
    rows = {r["method"]: r for r in result["rows"]}
    assert [r["method"] for r in result["rows"]] == ["BC", "CQL", "IQL", "SiMPL"]  # one row each, whatever --rules
    assert rows["BC"]["meta_lfo"] is None and rows["BC"]["rule"] is None  # offline only, as the appendix
    assert rows["SiMPL"]["meta_il"] is None  # meta-LfO only, as the paper
    for r in rows["CQL"], rows["IQL"], rows["SiMPL"]:
        assert 0 <= r["meta_lfo"] <= 1 and r["rule"] == "online RL"  # they select no episodes
    for r in rows.values():
        assert 0 <= r["train"] <= 1 and 0 <= r["no_ft"] <= 1
    for r in rows["BC"], rows["CQL"], rows["IQL"]:
        assert 0 <= r["meta_il"] <= 1 and r["finetuned_percent"] == 100.0
    assert rows["BC"]["finetuned"] < rows["IQL"]["finetuned"]  # BC has no critics
    assert 0 < rows["SiMPL"]["finetuned_percent"] < 100  # the skills and task encoder stay
    table = (run_dir / "pointmaze-goal-observable-tiny" / "results-test" / "table.md").read_text()
    assert "| BC | - |" in table and all(f"| {m} | online RL |" in table for m in ("CQL", "IQL", "SiMPL"))


def test_rerun_trains_nothing(run):
    run_dir, first = run
    out = run_dir / "pointmaze-goal-observable-tiny" / "results-test" / "results.json"
    rows = json.loads(out.read_text())["rows"]
    again = run_reproduce(run_dir, ARGS)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "iterations in" not in again.stderr and json.loads(out.read_text())["rows"] == rows


def test_a_run_of_one_method_keeps_the_others_rows(run):
    """--methods bc on the same run directory: BC's row is replaced (by the same, read back), the
    rows of CQL, IQL and SiMPL from the earlier run stay in the table."""
    run_dir, _ = run
    out = run_dir / "pointmaze-goal-observable-tiny" / "results-test"
    before = json.loads((out / "results.json").read_text())["rows"]
    again = run_reproduce(run_dir, [a for a in ARGS if a not in ("cql", "iql", "simpl")])
    assert again.returncode == 0, again.stderr[-3000:]
    assert json.loads((out / "results.json").read_text())["rows"] == before
    assert all(f"| {m} |" in (out / "table.md").read_text() for m in ("BC", "CQL", "IQL", "SiMPL"))
